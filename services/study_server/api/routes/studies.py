"""Experimenter REST of studies: enrolment per condition, enrolling a participant into a
visit, the visits with their step, continuing, abandoning and withdrawing a visit, and the
assignment audit (docs/STUDY_SERVER.md, "Studies")."""

from __future__ import annotations

import logging
from typing import Annotated, Any

from fastapi import APIRouter, Path, Query, Request, status

from services.common.messages import INT64_MAX
from services.studies import StudyError, list_studies
from services.studies.assignment import StudyFull
from services.study_server import visits as vsm
from services.study_server.api.routes import sessions as session_routes
from services.study_server.deps import (
    BridgeDep,
    DbDep,
    Experimenter,
    RosterDep,
    SettingsDep,
    client_address,
)
from services.study_server.errors import ApiError, ApiErrorCode, unprocessable
from services.study_server.schemas import (
    VisitContinue,
    VisitCreate,
    VisitEnd,
    VisitWithdraw,
)
from storage import visits as vrepo
from storage import withdrawal
from storage.models import OPEN_STATUSES, VISIT_STATUSES, Visit

log = logging.getLogger("services.study_server")
router = APIRouter(tags=["studies"], dependencies=[Experimenter])
StudyPath = Annotated[str, Path(pattern=r"^[a-z0-9][a-z0-9_-]{0,63}$", max_length=64)]
VisitIdPath = Annotated[int, Path(ge=1, le=INT64_MAX)]


def root_url(request: Request, settings: Any) -> str:
    return (settings.public_url or str(request.base_url)).rstrip("/")


def load(name: str, settings: Any) -> tuple[Any, str, str]:
    try:
        return vsm.study_file(name, settings.study_dir, settings.protocol_dir)
    except LookupError as err:
        raise ApiError(status.HTTP_404_NOT_FOUND, str(err).splitlines()[0]) from None
    except StudyError as err:  # a lab's file that does not validate
        raise ApiError(status.HTTP_409_CONFLICT, str(err), ApiErrorCode.ERROR) from None


@router.get("/api/studies")
def list_all(db: DbDep, settings: SettingsDep) -> list[dict[str, Any]]:
    """Every study file (built-in and the lab's) with its enrolment per condition; a lab file
    that does not validate is listed with its ``error``."""
    out = []
    for name in list_studies(settings.study_dir):
        try:
            study, _text, _sha = vsm.study_file(name, settings.study_dir, settings.protocol_dir)
        except (StudyError, OSError) as err:
            out.append({"name": name, "error": str(err)})
            continue
        out.append(vsm.summary(db, study))
    return out


@router.get("/api/studies/{name}")
def get_study(name: StudyPath, db: DbDep, settings: SettingsDep) -> dict[str, Any]:
    study, _text, _sha = load(name, settings)
    return vsm.summary(db, study, detail=True)


@router.post("/api/studies/{name}/visits", status_code=status.HTTP_201_CREATED)
def enrol(name: StudyPath, body: VisitCreate, db: DbDep, request: Request,
          settings: SettingsDep, roster: RosterDep) -> dict[str, Any]:
    """Enrol ``code`` (a new participant, or one without a visit in this study) at
    ``station``: the study's rule assigns the condition, atomically across booths."""
    study, text, sha = load(name, settings)
    if body.station is not None:
        _check_station(roster, body.station)
    elif roster.live_stations():  # its runs could start nowhere
        raise unprocessable("station", "this lab has stations ("
                            + ", ".join(sorted(roster.live_stations()))
                            + "): name the one the visit runs at")
    try:
        visit = vrepo.enrol_visit(db, study=study, source=text, sha256=sha, code=body.code,
                                  kind=body.kind, station=body.station,
                                  actor=f"api {client_address(request)}")
    except vrepo.VisitExists as err:
        raise ApiError(status.HTTP_409_CONFLICT, str(err), ApiErrorCode.DUPLICATE) from None
    except StudyFull as err:
        raise ApiError(status.HTTP_409_CONFLICT, f"study {name!r}: {err}",
                       ApiErrorCode.STUDY_FULL) from None
    except ValueError as err:  # e.g. the code belongs to a participant of another kind
        raise ApiError(status.HTTP_409_CONFLICT, str(err), ApiErrorCode.DUPLICATE) from None
    return vsm.public(db, visit, root_url(request, settings))


def _check_station(roster: Any, station: str) -> None:
    """422 for a station the lab does not have (a busy one is fine: the visit's runs wait)."""
    known = roster.live_stations()
    if station not in known:
        raise unprocessable("station", f"unknown station {station!r} (live stations: "
                                       + (", ".join(sorted(known)) or "none") + ")")


@router.get("/api/studies/{name}/visits")
def list_visits(name: StudyPath, db: DbDep, request: Request, settings: SettingsDep,
                status_: Annotated[str | None, Query(alias="status", max_length=16)] = None
                ) -> list[dict[str, Any]]:
    if status_ is not None and status_ not in VISIT_STATUSES:
        raise unprocessable("status", f"one of {', '.join(VISIT_STATUSES)}")
    row = vrepo.get_study_row(db, name=name)
    if row is None:
        load(name, settings)  # 404 for an unknown study; a known one has no visits yet
        return []
    root = root_url(request, settings)
    return [vsm.public(db, vsm.sync(db, v), root)
            for v in vrepo.list_visits(db, study_id=row.id, status=status_)]


@router.get("/api/studies/{name}/assignments")
def list_assignments(name: StudyPath, db: DbDep, settings: SettingsDep) -> list[dict[str, Any]]:
    row = vrepo.get_study_row(db, name=name)
    if row is None:
        load(name, settings)
        return []
    return [{"id": a.id, "at": a.at, "visit_id": a.visit_id, "event": a.event, "rule": a.rule,
             "counts": a.counts, "result": a.result, "slot": a.slot, "reason": a.reason,
             "actor": a.actor} for a in vrepo.list_assignments(db, study_id=row.id)]


def _visit(db: DbDep, visit_id: int) -> Visit:
    v = vrepo.get_visit(db, visit_id=visit_id)
    if v is None:
        raise ApiError(status.HTTP_404_NOT_FOUND, f"no visit {visit_id}")
    return vsm.sync(db, v)


@router.get("/api/visits/{visit_id}")
def get_visit(visit_id: VisitIdPath, db: DbDep, request: Request,
              settings: SettingsDep) -> dict[str, Any]:
    return vsm.public(db, _visit(db, visit_id), root_url(request, settings))


@router.post("/api/visits/{visit_id}/continue")
def continue_visit(visit_id: VisitIdPath, db: DbDep, request: Request, settings: SettingsDep,
                   roster: RosterDep, body: VisitContinue | None = None) -> dict[str, Any]:
    """A break: on to the next step. An interrupted run (its session stopped before it
    finished): a new session for the step, started by the participant's Begin."""
    v = _visit(db, visit_id)
    step = vsm.current_step(v)
    session = vsm.step_session(db, v) if step and step["kind"] == "run" else None
    state = vsm.step_state(v, step, session)
    if "continue" not in vsm.commands(v, state):
        raise ApiError(status.HTTP_409_CONFLICT, f"visit {visit_id} is {v.status}, step "
                       f"{v.step_index} {state}: nothing to continue (a break or an "
                       "interrupted run)", ApiErrorCode.STEP_CONFLICT)
    if body is not None and body.station is not None:
        _check_station(roster, body.station)
        v = vrepo.set_station(db, visit=v, station=body.station)
    assert step is not None
    try:
        if state == "waiting":
            v = vrepo.advance(db, visit=v, step=v.step_index,
                              next_kind=v.steps[v.step_index + 1]["kind"])
        else:  # interrupted: the stopped session stays recorded; a fresh one for the step
            _new_run(db, v, step, settings.protocol_dir)
    except vrepo.StepConflict as err:
        raise ApiError(status.HTTP_409_CONFLICT, str(err), ApiErrorCode.STEP_CONFLICT) from None
    return vsm.public(db, _visit(db, visit_id), root_url(request, settings))


def _new_run(db: DbDep, v: Visit, step: dict[str, Any], protocol_dir: Any) -> Any:
    """The step's session (made now, or the one made before and not stopped), its variant the
    condition's or the step's, else its protocol file's (the lab's directory first)."""
    from services.protocols import load_protocol_cached

    variant = step.get("variant") or load_protocol_cached(step["protocol"],
                                                          protocol_dir).default_variant
    return vrepo.run_session(db, visit=v, step=v.step_index, protocol=step["protocol"],
                             variant=variant, seed=_seed(v, db))


def _seed(v: Visit, db: DbDep) -> int:
    """Per visit and step, and per try of the step (a continued run gets a new seed)."""
    tries = sum(1 for s in vrepo.visit_sessions(db, visit_id=v.id)
                if s.visit_step == v.step_index)
    return (v.id * 1000 + v.step_index * 10 + tries) % (2**31)


def _stop_run(db: DbDep, v: Visit, bridge: Any, roster: Any, request: Request,
              settings: Any) -> None:
    for s in vrepo.visit_sessions(db, visit_id=v.id):
        if s.status in OPEN_STATUSES:
            try:
                session_routes.control(s.id, "stop", db, bridge, roster, request, settings,
                                       None)
            except ApiError as err:
                if err.status_code != status.HTTP_409_CONFLICT:  # stopped meanwhile: fine
                    raise


@router.post("/api/visits/{visit_id}/reassign")
def reassign(visit_id: VisitIdPath, db: DbDep, request: Request, settings: SettingsDep,
             body: VisitEnd | None = None) -> dict[str, Any]:
    """The study's rule again for a visit under way that has run nothing yet (an
    ``assignments`` row ``reassigned``, with the counts it saw); 409 otherwise."""
    v = _visit(db, visit_id)
    try:
        v = vrepo.reassign_visit(db, visit=v, study=vsm.study_of(db, v, settings.study_dir),
                                 reason=body.reason if body else "",
                                 actor=f"api {client_address(request)}")
    except vrepo.StepConflict as err:
        raise ApiError(status.HTTP_409_CONFLICT, str(err), ApiErrorCode.STEP_CONFLICT) from None
    except StudyFull as err:
        raise ApiError(status.HTTP_409_CONFLICT, str(err), ApiErrorCode.STUDY_FULL) from None
    return vsm.public(db, v, root_url(request, settings))


@router.post("/api/visits/{visit_id}/abandon")
def abandon(visit_id: VisitIdPath, db: DbDep, request: Request, settings: SettingsDep,
            bridge: BridgeDep, roster: RosterDep, body: VisitEnd | None = None
            ) -> dict[str, Any]:
    """End a visit under way (its data kept, its slot freed); a running run is stopped."""
    return _end(visit_id, "abandoned", body.reason if body else "", False, db, request,
                settings, bridge, roster)


@router.post("/api/visits/{visit_id}/withdraw")
def withdraw(visit_id: VisitIdPath, db: DbDep, request: Request, settings: SettingsDep,
             bridge: BridgeDep, roster: RosterDep, body: VisitWithdraw | None = None
             ) -> dict[str, Any]:
    """The participant withdraws (slot freed); ``delete_data``: their records go too."""
    return _end(visit_id, "withdrawn", body.reason if body else "",
                bool(body and body.delete_data), db, request, settings, bridge, roster)


def _end(visit_id: int, outcome: str, reason: str, delete_data: bool, db: DbDep,
         request: Request, settings: Any, bridge: Any, roster: Any) -> dict[str, Any]:
    v = _visit(db, visit_id)
    actor = f"api {client_address(request)}"
    command = {"abandoned": "abandon", "withdrawn": "withdraw"}[outcome]
    if command not in vsm.commands(v, ""):
        raise ApiError(status.HTTP_409_CONFLICT, f"visit {visit_id} is {v.status}: it cannot "
                       f"be {outcome}", ApiErrorCode.STEP_CONFLICT)
    _stop_run(db, v, bridge, roster, request, settings)
    study_rule = vrepo.assigned_rule(db, visit_id=v.id)
    try:
        v = vrepo.end_visit(db, visit=v, status=outcome, rule=study_rule,
                            reason=reason or outcome, actor=actor)
    except vrepo.StepConflict as err:
        raise ApiError(status.HTTP_409_CONFLICT, str(err), ApiErrorCode.STEP_CONFLICT) from None
    if delete_data and v.participant_id is not None:
        try:
            withdrawal.delete_participant(db, participant_id=v.participant_id, actor=actor)
        except withdrawal.ParticipantBusy as err:
            raise ApiError(status.HTTP_409_CONFLICT, str(err),
                           ApiErrorCode.STATUS_CONFLICT) from None
        v = _visit(db, visit_id)
    return vsm.public(db, v, root_url(request, settings))
