"""The participant's visit on the tablet: the page at /visit/{join_code} and its REST (the
visit's join code is the credential, as a session's is for /tablet/): the current step with
its content, consent, questionnaire answers, a run's start (docs/STUDY_SERVER.md, "Studies")."""

from __future__ import annotations

import logging
import re
from typing import Annotated, Any

from fastapi import APIRouter, Path, Request, status
from fastapi.responses import FileResponse

from services.studies.answers import check_answers
from services.study_server import visits as vsm
from services.study_server.api.routes import sessions as session_routes
from services.study_server.deps import (
    BridgeDep,
    DbDep,
    RosterDep,
    SettingsDep,
    client_address,
    too_many_failures,
)
from services.study_server.errors import ApiError, ApiErrorCode, unprocessable
from services.study_server.schemas import (
    JOIN_CODE_PATTERN,
    ConsentAnswer,
    QuestionnaireAnswers,
    RunBegin,
)
from storage import visits as vrepo
from storage.models import VISIT_FINAL, Visit

log = logging.getLogger("services.study_server")
router = APIRouter(tags=["visit (tablet)"])
CodePath = Annotated[str, Path(pattern=JOIN_CODE_PATTERN, description="The visit's join code")]


def _by_code(db: DbDep, request: Request, join_code: str) -> Visit:
    """The visit of ``join_code`` (moved past a finished run); 404 counted as a failure of
    the client's address, 429 above the limit (as the tablet page's join codes)."""
    limiter, addr = request.app.state.join_limiter, client_address(request)
    blocked = too_many_failures(limiter, addr)
    if blocked is not None:
        raise blocked
    v = vrepo.get_visit_by_join_code(db, join_code=join_code)
    if v is None:
        limiter.fail(addr)
        raise ApiError(status.HTTP_404_NOT_FOUND, "no visit with this code")
    return vsm.sync(db, v)


@router.get("/visit/{join_code}", include_in_schema=False)
def visit_page(join_code: str, db: DbDep, settings: SettingsDep,
               request: Request) -> FileResponse:
    limiter, addr = request.app.state.join_limiter, client_address(request)
    blocked = too_many_failures(limiter, addr)
    if blocked is not None:
        raise blocked
    page = settings.web_dir / "visit.html"
    known = re.match(JOIN_CODE_PATTERN, join_code) and \
        vrepo.get_visit_by_join_code(db, join_code=join_code)
    if not known:
        limiter.fail(addr)
    if not known or not page.is_file():
        return FileResponse(settings.web_dir / "no-session.html", media_type="text/html",
                            status_code=status.HTTP_404_NOT_FOUND)
    return FileResponse(page, media_type="text/html")


def _view(db: DbDep, v: Visit, settings: Any) -> dict[str, Any]:
    return vsm.tablet_view(db, v, vsm.study_of(db, v, settings.study_dir),
                           settings.protocol_dir)


@router.get("/api/visit/{join_code}")
def get_view(join_code: CodePath, db: DbDep, request: Request,
             settings: SettingsDep) -> dict[str, Any]:
    """The step the participant is at, with what the page shows of it."""
    return _view(db, _by_code(db, request, join_code), settings)


def _at(v: Visit, step_index: int, kind: str) -> dict[str, Any]:
    step = vsm.current_step(v)
    if step is None or v.status in VISIT_FINAL \
            or step["index"] != step_index or step["kind"] != kind:
        raise ApiError(status.HTTP_409_CONFLICT,
                       f"the visit is {v.status} at step {v.step_index}, not at {kind} step "
                       f"{step_index}: read it again", ApiErrorCode.STEP_CONFLICT)
    return step


@router.post("/api/visit/{join_code}/consent")
def consent(join_code: CodePath, body: ConsentAnswer, db: DbDep, request: Request,
            settings: SettingsDep) -> dict[str, Any]:
    """Consent given (recorded with the text's version and hash) or refused (the visit ends:
    no consent row, an audit row, its slot freed)."""
    v = _by_code(db, request, join_code)
    _at(v, body.step_index, "consent")
    study = vsm.study_of(db, v, settings.study_dir)
    if body.version != study.consent.version:
        raise unprocessable("version", f"the consent shown is version "
                                       f"{study.consent.version!r}, not {body.version!r}")
    try:
        if body.given:
            v = vrepo.give_consent(db, visit=v, step=body.step_index,
                                   version=study.consent.version,
                                   text_sha256=study.consent.sha256,
                                   next_kind=v.steps[body.step_index + 1]["kind"])
        else:
            v = vrepo.refuse_consent(db, visit=v, step=body.step_index,
                                     rule=study.assignment.rule)
    except vrepo.StepConflict as err:
        raise ApiError(status.HTTP_409_CONFLICT, str(err), ApiErrorCode.STEP_CONFLICT) from None
    return _view(db, v, settings)


@router.post("/api/visit/{join_code}/answers")
def answers(join_code: CodePath, body: QuestionnaireAnswers, db: DbDep, request: Request,
            settings: SettingsDep) -> dict[str, Any]:
    """A questionnaire step's answers, all at once: stored one row per item, or (any item
    missing, out of range, not an option) nothing and a 422 naming each bad item."""
    v = _by_code(db, request, join_code)
    step = _at(v, body.step_index, "questionnaire")
    q = vsm.study_of(db, v, settings.study_dir).questionnaire(step["questionnaire"])
    clean, errors = check_answers(q, body.answers)
    if errors:
        raise ApiError(status.HTTP_422_UNPROCESSABLE_CONTENT,
                       [{"loc": ["body", "answers", item], "msg": msg, "type": "value_error"}
                        for item, msg in errors])
    try:
        v = vrepo.save_answers(db, visit=v, step=body.step_index, questionnaire=q.id,
                               answers=clean,
                               next_kind=v.steps[body.step_index + 1]["kind"])
    except vrepo.StepConflict as err:
        raise ApiError(status.HTTP_409_CONFLICT, str(err), ApiErrorCode.STEP_CONFLICT) from None
    return _view(db, v, settings)


@router.post("/api/visit/{join_code}/run")
def begin_run(join_code: CodePath, body: RunBegin, db: DbDep, request: Request,
              settings: SettingsDep, bridge: BridgeDep, roster: RosterDep) -> dict[str, Any]:
    """The participant's Begin of a run step: its session (made now, or the one made before
    and not stopped) for the visit's participant at the visit's station, with the step's
    protocol and the condition's variant, started; then the page goes to
    ``step.run.session.tablet_path``. Idempotent while the run lasts."""
    from services.study_server.api.routes.studies import _new_run

    v = _by_code(db, request, join_code)
    step = _at(v, body.step_index, "run")
    try:
        s = _new_run(db, v, step, settings.protocol_dir)
    except vrepo.StepConflict as err:
        raise ApiError(status.HTTP_409_CONFLICT, str(err), ApiErrorCode.STEP_CONFLICT) from None
    if s.status == "created":
        try:
            session_routes.control(s.id, "start", db, bridge, roster, request, settings, None)
        except ApiError as err:
            if err.code != ApiErrorCode.STATUS_CONFLICT:  # another Begin started it: fine
                raise
    return _view(db, vsm.sync(db, v), settings)
