"""The study server's visit state machine: where a visit is (its step and the step's state),
moving it on when its run's session has finished, and what the experimenter and the
participant's tablet see of it (docs/STUDY_SERVER.md, "Studies").

All state is in the database (storage.visits): a reload or a dropped connection finds the
same step. A run step's session finishing is noticed on the next read of the visit (every
read checks), so no event has to reach this module for the visit to move on.
"""

from __future__ import annotations

import functools
import logging
from pathlib import Path
from typing import Any

from sqlalchemy.orm import Session

from services.studies import Study, load_study, parse_study, study_text
from services.studies.models import study_sha256
from storage import visits as vrepo
from storage.models import (
    ACTIVE_STATUSES,
    VISIT_ACTIVE,
    VISIT_ENDED_EARLY,
    VISIT_FINAL,
    VISIT_STATUSES,
    StudySession,
    Visit,
)

log = logging.getLogger("services.study_server")

ENDED_TEXT = "This visit has ended. Thank you for your time."
#: Step states in which the visit waits for the experimenter (Continue): a break, and a run
#: whose session was stopped. The tablet's visit page asks again while it waits (``waits``).
WAITING_STATES = ("waiting", "interrupted")


@functools.lru_cache(maxsize=32)
def _parsed(text: str, source: str) -> Study:
    return parse_study(text, source, check_names=False)


def study_file(name: str, study_dir: Path | None, protocol_dir: Path | None
               ) -> tuple[Study, str, str]:
    """(the study, its file text, its SHA-256) from the files (lab directory first)."""
    text, _source = study_text(name, study_dir)
    return load_study(name, study_dir, protocol_dir), text, study_sha256(text)


def study_of(db: Session, visit: Visit, study_dir: Path | None) -> Study:
    """The study as the visit was enrolled with it: the text kept in ``studies.source`` when
    its hash is the visit's, else the file as it is now."""
    row = visit.study
    if row.source is not None and row.sha256 == visit.study_sha256:
        return _parsed(row.source, f"{row.name}.yaml")
    text, source = study_text(row.name, study_dir)
    return _parsed(text, source)


def current_step(visit: Visit) -> dict[str, Any] | None:
    if visit.status in VISIT_ENDED_EARLY:
        return None
    steps = visit.steps
    return steps[min(visit.step_index, len(steps) - 1)]


def step_session(db: Session, visit: Visit) -> StudySession | None:
    """The latest session of the visit's current step (a run step), if any."""
    mine = [s for s in vrepo.visit_sessions(db, visit_id=visit.id)
            if s.visit_step == visit.step_index]
    return mine[-1] if mine else None


def step_state(visit: Visit, step: dict[str, Any] | None, session: StudySession | None) -> str:
    if visit.status in VISIT_FINAL or step is None:
        return "done"
    kind = step["kind"]
    if kind == "consent":
        return "consent"
    if kind == "questionnaire":
        return "questionnaire"
    if kind == "break":
        return "waiting"
    if kind == "end":
        return "done"
    if session is None or session.status == "created":
        return "ready"
    if session.status == "stopped":
        return "interrupted"
    return str(session.status)  # running, paused (finished: moved on by sync)


def sync(db: Session, visit: Visit) -> Visit:
    """Move the visit past run steps whose session has finished (another request may have
    done it first: then the visit is read again)."""
    for _ in range(len(visit.steps)):
        step = current_step(visit)
        if visit.status != "in_progress" or step is None or step["kind"] != "run":
            return visit
        s = step_session(db, visit)
        if s is None or s.status != "finished":
            return visit
        nxt = visit.steps[visit.step_index + 1]["kind"]
        try:
            visit = vrepo.advance(db, visit=visit, step=visit.step_index, next_kind=nxt)
        except vrepo.StepConflict:
            fresh = vrepo.get_visit(db, visit_id=visit.id)
            assert fresh is not None
            visit = fresh
    return visit


def commands(visit: Visit, state: str, has_sessions: bool = True) -> list[str]:
    """What the experimenter may do with the visit now (the dashboard's buttons)."""
    out = []
    if state in WAITING_STATES:
        out.append("continue")
    if visit.status in VISIT_ACTIVE and not has_sessions:
        out.append("reassign")
    if visit.status in VISIT_ACTIVE:
        out.append("abandon")
    if visit.status not in VISIT_ENDED_EARLY:
        out.append("withdraw")
    return out


def _session_public(s: StudySession, root: str, visit: Visit) -> dict[str, Any]:
    return {"id": s.id, "status": s.status, "join_code": s.join_code,
            "tablet_url": f"{root}{tablet_path(s, visit)}"}


def tablet_path(s: StudySession, visit: Visit) -> str:
    return f"/tablet/{s.join_code}?visit={visit.join_code}"


def public(db: Session, visit: Visit, root: str) -> dict[str, Any]:
    """The experimenter's view of a visit (REST ``Visit``)."""
    step = current_step(visit)
    sessions = vrepo.visit_sessions(db, visit_id=visit.id)
    session = next((s for s in reversed(sessions) if s.visit_step == visit.step_index), None) \
        if step is not None and step["kind"] == "run" else None
    state = step_state(visit, step, session)
    participant = vrepo.participant_of(db, visit)
    steps = []
    for s in visit.steps:
        done = s["index"] < visit.step_index or visit.status == "completed"
        current = s["index"] == visit.step_index and visit.status not in VISIT_FINAL
        steps.append({**s, "state": "done" if done else "current" if current else "todo"})
    return {
        "id": visit.id, "study": visit.study.name, "participant_id": visit.participant_id,
        "participant_code": participant.code if participant else None,
        "participant_kind": participant.kind if participant else None,
        "condition": visit.condition, "slot": visit.slot, "station": visit.station,
        "status": visit.status, "final": visit.status in VISIT_FINAL,
        "ended_early": visit.status in VISIT_ENDED_EARLY,
        "step_index": visit.step_index, "step_state": state, "step": step, "steps": steps,
        "session": _session_public(session, root, visit) if session else None,
        "sessions": [{"step_index": s.visit_step, "id": s.id, "status": s.status}
                     for s in sessions],
        "join_code": visit.join_code, "visit_url": f"{root}/visit/{visit.join_code}",
        "commands": commands(visit, state, bool(sessions)),
        "enrolled_at": visit.enrolled_at, "consented_at": visit.consented_at,
        "updated_at": visit.updated_at, "ended_at": visit.ended_at,
        "study_version": visit.study_version,
    }


def tablet_view(db: Session, visit: Visit, study: Study, protocol_dir: Path | None
                ) -> dict[str, Any]:
    """The participant's view (``GET /api/visit/{join_code}``): no condition, no variant."""
    step = current_step(visit)
    session = step_session(db, visit) if step is not None and step["kind"] == "run" else None
    state = step_state(visit, step, session)
    out: dict[str, Any] = {"study_title": study.title, "status": visit.status,
                           "final": visit.status in VISIT_FINAL,
                           "step_index": visit.step_index, "steps": len(visit.steps),
                           "step_state": state, "waits": state in WAITING_STATES, "step": None,
                           "ended_text": ENDED_TEXT if step is None else None}
    if step is None:
        return out
    view: dict[str, Any] = {"index": step["index"], "id": step["id"], "kind": step["kind"],
                            "title": step["title"]}
    kind = step["kind"]
    if kind == "consent":
        c = study.consent
        view["consent"] = {"version": c.version, "title": c.title, "text": c.text,
                           "template": c.template}
    elif kind == "questionnaire":
        q = study.questionnaire(step["questionnaire"])
        view["questionnaire"] = q.model_dump(mode="json")
    elif kind == "run":
        view["run"] = {"title": step["title"],
                       "instructions": step.get("instructions") or _instructions(
                           step["protocol"], protocol_dir),
                       "session": None if session is None else {
                           "status": session.status,
                           "active": session.status in ACTIVE_STATUSES,
                           "tablet_path": tablet_path(session, visit)}}
    elif kind == "break":
        view["break"] = {"text": step.get("text") or ""}
    elif kind == "end":
        view["end"] = {"text": step.get("text") or ""}
    out["step"] = view
    return out


def _instructions(protocol: str, protocol_dir: Path | None) -> str:
    from services.protocols import load_protocol_cached

    try:
        return load_protocol_cached(protocol, protocol_dir).instructions
    except (LookupError, ValueError, OSError):
        log.exception("protocol %r of a visit's run step", protocol)
        return ""


def summary(db: Session, study: Study, *, detail: bool = False) -> dict[str, Any]:
    """The experimenter's ``StudySummary``: enrolment against target per condition."""
    from datetime import UTC, datetime

    from services.studies.assignment import VisitFact, counts, specs_of

    row = vrepo.get_study_row(db, name=study.name)
    vs = vrepo.list_visits(db, study_id=row.id) if row is not None else []
    conds, spec = specs_of(study)
    tallies = counts(conds, [VisitFact(v.condition, v.status, v.enrolled_at, v.slot)
                             for v in vs], datetime.now(UTC), spec.cutoff_minutes)
    by_status = dict.fromkeys(VISIT_STATUSES, 0)
    for v in vs:
        by_status[v.status] = by_status.get(v.status, 0) + 1
    conditions = []
    for c in study.conditions:
        t = tallies[c.name]
        mine = [v for v in vs if v.condition == c.name]
        conditions.append({
            "name": c.name, "variant": c.variant,
            "order": c.order or [s.id for s in study.steps if s.kind == "run"],
            "target": c.target, "cap": c.cap, "completed": t.completed, "active": t.active,
            "counted": t.counted,
            **{k: sum(1 for v in mine if v.status == k)
               for k in sorted(VISIT_ENDED_EARLY, key=VISIT_STATUSES.index)}})
    out: dict[str, Any] = {
        "name": study.name, "title": study.title, "version": study.version,
        "ethics_reference": study.ethics_reference, "rule": study.assignment.rule,
        "cutoff_minutes": study.assignment.cutoff_minutes, "conditions": conditions,
        "visits": by_status,
        "steps": [{"index": i, "id": s.id, "kind": s.kind, "title": s.title or s.id}
                  for i, s in enumerate(study.steps)],
        "consent_template": study.consent.template}
    if detail:
        out["detail"] = study.model_dump(mode="json")
    return out
