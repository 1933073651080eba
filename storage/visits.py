"""Repository functions of study visits: enrolment with its assignment (atomic across booths),
consent, answers, step changes, the end of a visit, and the assignment audit.

Every change of a visit is one conditional ``UPDATE visits ... WHERE id = :id AND step_index =
:step AND status IN (...)`` (as :func:`storage.repo.transition_status` for sessions): of two
pages or booths acting on the same step at once exactly one wins, the other gets
:class:`StepConflict`. The assignment rule itself is pure (services/studies/assignment.py).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from datetime import datetime
from typing import Any

from sqlalchemy import delete, select, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from storage.models import (
    VISIT_ACTIVE,
    VISIT_ENDED_EARLY,
    VISIT_FINAL,
    Answer,
    Assignment,
    AuditEntry,
    Consent,
    Participant,
    Study,
    StudySession,
    Visit,
    utcnow,
)
from storage.repo import create_participant, get_participant_by_code, new_join_code


class StepConflict(ValueError):
    """The visit is not at the step (or in the status) the request was made for."""

    def __init__(self, visit_id: int, status: str, step_index: int, wanted: str) -> None:
        super().__init__(f"visit {visit_id} is {status} at step {step_index}; {wanted}")
        self.visit_id, self.status, self.step_index = visit_id, status, step_index


class VisitExists(ValueError):
    """The participant has a visit in this study already."""


def ensure_study(db: Session, *, name: str) -> Study:
    """The ``studies`` row of ``name``, created if missing (two booths at once: one creates)."""
    row = db.scalar(select(Study).where(Study.name == name))
    if row is not None:
        return row
    db.add(Study(name=name))
    try:
        db.commit()
    except IntegrityError:
        db.rollback()
    row = db.scalar(select(Study).where(Study.name == name))
    assert row is not None
    return row


def get_study_row(db: Session, *, name: str) -> Study | None:
    return db.scalar(select(Study).where(Study.name == name))


def enrol_visit(db: Session, *, study: Any, source: str, sha256: str, code: str,
                kind: str = "real", station: str | None = None, actor: str = "",
                now: datetime | None = None) -> Visit:
    """Enrol participant ``code`` (created if new) into ``study`` (a validated
    services.studies Study whose file text is ``source``): assign a condition by the study's
    rule and write the visit and its audit row, in one transaction.

    Atomic across booths and server processes: the transaction's first statement bumps
    ``studies.assignment_seq``, which takes SQLite's write lock (BEGIN, then an UPDATE: other
    writers wait on the busy timeout) or PostgreSQL's lock of the study's row (a second
    enrolment waits, then reads the first one's visit, READ COMMITTED); the rule then reads
    the visits, so no two enrolments see the same counts. :class:`VisitExists` if the
    participant has a visit in the study; services.studies.assignment.StudyFull when every
    condition is at its cap."""
    from services.studies.assignment import VisitFact, assign, specs_of

    row = ensure_study(db, name=study.name)
    participant = get_participant_by_code(db, code=code)
    if participant is None:
        try:
            participant = create_participant(db, code=code, study_id=row.id, kind=kind)
        except ValueError:
            participant = get_participant_by_code(db, code=code)  # another booth created it
            if participant is None:
                raise
    if db.scalar(select(Visit.id).where(Visit.study_id == row.id,
                                        Visit.participant_id == participant.id)) is not None:
        raise VisitExists(f"participant {code!r} has a visit in study {study.name!r} already")
    pid, study_id = participant.id, row.id
    db.commit()  # end the read transaction: the lock UPDATE must be the next one's first
    when = now or utcnow()
    conditions, spec = specs_of(study)
    try:
        db.execute(update(Study).where(Study.id == study_id)
                   .values(assignment_seq=Study.assignment_seq + 1, version=study.version,
                           sha256=sha256, source=source)
                   .execution_options(synchronize_session=False))
        facts = [VisitFact(c, s, e, slot) for c, s, e, slot in db.execute(
            select(Visit.condition, Visit.status, Visit.enrolled_at, Visit.slot)
            .where(Visit.study_id == study_id))]
        decision = assign(conditions, spec, facts, when)
        visit = Visit(study_id=study_id, participant_id=pid, condition=decision.condition,
                      slot=decision.slot, station=station, join_code=new_join_code(),
                      status="enrolled", step_index=0,
                      steps=study.resolved_steps(decision.condition),
                      study_version=study.version, study_sha256=sha256, enrolled_at=when,
                      updated_at=when)
        db.add(visit)
        db.flush()
        db.add(Assignment(at=when, study_id=study_id, visit_id=visit.id, event="assigned",
                          rule=spec.rule, counts=decision.counts, result=decision.condition,
                          slot=decision.slot, reason=decision.reason, actor=actor[:128]))
        db.commit()
    except IntegrityError:
        db.rollback()
        raise VisitExists(f"participant {code!r} has a visit in study {study.name!r} "
                          "already") from None
    except BaseException:
        db.rollback()
        raise
    return visit


def get_visit(db: Session, *, visit_id: int) -> Visit | None:
    if isinstance(visit_id, bool) or not isinstance(visit_id, int) or not 1 <= visit_id < 2**31:
        return None
    return db.get(Visit, visit_id, populate_existing=True)


def get_visit_by_join_code(db: Session, *, join_code: str) -> Visit | None:
    if not isinstance(join_code, str) or len(join_code) != 8:
        return None
    return db.scalar(select(Visit).where(Visit.join_code == join_code)
                     .execution_options(populate_existing=True))


def list_visits(db: Session, *, study_id: int, status: str | None = None) -> list[Visit]:
    query = select(Visit).where(Visit.study_id == study_id).order_by(Visit.id)
    if status is not None:
        query = query.where(Visit.status == status)
    return list(db.scalars(query.execution_options(populate_existing=True)))


def list_assignments(db: Session, *, study_id: int) -> list[Assignment]:
    return list(db.scalars(select(Assignment).where(Assignment.study_id == study_id)
                           .order_by(Assignment.id)))


def visit_sessions(db: Session, *, visit_id: int) -> list[StudySession]:
    return list(db.scalars(select(StudySession).where(StudySession.visit_id == visit_id)
                           .order_by(StudySession.created_at, StudySession.id)
                           .execution_options(populate_existing=True)))


def study_session_ids(db: Session, *, study: str) -> list[str]:
    """Every session a visit of ``study`` ran (the ``--study NAME`` selection of the offline
    jobs), in creation order; [] for an unknown study."""
    return list(db.scalars(
        select(StudySession.id).join(Visit, Visit.id == StudySession.visit_id)
        .join(Study, Study.id == Visit.study_id).where(Study.name == study)
        .order_by(StudySession.created_at, StudySession.id)))


def _move(db: Session, visit: Visit, *, step: int, statuses: Sequence[str],
          values: Mapping[str, Any], wanted: str, now: datetime) -> bool:
    """The one conditional UPDATE of a visit (not committed); False if it was not at ``step``
    in one of ``statuses``."""
    result = db.execute(update(Visit).where(Visit.id == visit.id, Visit.step_index == step,
                                            Visit.status.in_(list(statuses)))
                        .values(updated_at=now, **values)
                        .execution_options(synchronize_session=False))
    return bool(result.rowcount == 1)  # type: ignore[attr-defined]


def _conflict(db: Session, visit_id: int, wanted: str) -> StepConflict:
    db.rollback()
    v = db.get(Visit, visit_id, populate_existing=True)
    return StepConflict(visit_id, v.status if v else "gone", v.step_index if v else -1, wanted)


def _freed(db: Session, visit: Visit, *, rule: str, reason: str, actor: str,
           now: datetime) -> None:
    db.add(Assignment(at=now, study_id=visit.study_id, visit_id=visit.id, event="freed",
                      rule=rule, counts={}, result=visit.condition, slot=visit.slot,
                      reason=reason[:256], actor=actor[:128]))


def give_consent(db: Session, *, visit: Visit, step: int, version: str, text_sha256: str,
                 next_kind: str, now: datetime | None = None) -> Visit:
    """Record the consent given at ``step`` (the visit's consent step) and move on."""
    when = now or utcnow()
    done = next_kind == "end"
    values: dict[str, Any] = {"status": "completed" if done else "in_progress",
                              "step_index": step + 1, "consented_at": when}
    if done:
        values["ended_at"] = when
    if not _move(db, visit, step=step, statuses=("enrolled",), values=values,
                 wanted="consent needs the consent step of an enrolled visit", now=when):
        raise _conflict(db, visit.id, "consent needs the consent step of an enrolled visit")
    assert visit.participant_id is not None
    db.add(Consent(visit_id=visit.id, participant_id=visit.participant_id,
                   consent_version=version, text_sha256=text_sha256, given_at=when))
    db.commit()
    return _fresh(db, visit.id)


def refuse_consent(db: Session, *, visit: Visit, step: int, rule: str, actor: str = "tablet",
                   now: datetime | None = None) -> Visit:
    """The participant refused: the visit ends ``refused``; nothing about them is recorded
    but an audit row (no consent row) and the freed slot."""
    when = now or utcnow()
    if not _move(db, visit, step=step, statuses=("enrolled",),
                 values={"status": "refused", "ended_at": when},
                 wanted="consent needs the consent step", now=when):
        raise _conflict(db, visit.id, "consent needs the consent step of an enrolled visit")
    db.add(AuditEntry(at=when, actor=actor, action="consent_refused",
                      detail={"visit_id": visit.id, "study_id": visit.study_id}))
    _freed(db, visit, rule=rule, reason="consent refused", actor=actor, now=when)
    db.commit()
    return _fresh(db, visit.id)


def save_answers(db: Session, *, visit: Visit, step: int, questionnaire: str,
                 answers: Mapping[str, Any], next_kind: str,
                 now: datetime | None = None) -> Visit:
    """Store a questionnaire step's answers, one row per item (all or none), and move on."""
    when = now or utcnow()
    if not _move(db, visit, step=step, statuses=("in_progress",),
                 values=_next(step, next_kind, when), wanted="answers need this step",
                 now=when):
        raise _conflict(db, visit.id, f"answers for step {step} need the visit at it")
    assert visit.participant_id is not None
    db.add_all([Answer(visit_id=visit.id, participant_id=visit.participant_id,
                       step_index=step, questionnaire=questionnaire, item=item, value=value,
                       answered_at=when) for item, value in answers.items()])
    db.commit()
    return _fresh(db, visit.id)


def _next(step: int, next_kind: str, when: datetime) -> dict[str, Any]:
    values: dict[str, Any] = {"step_index": step + 1}
    if next_kind == "end":
        values.update(status="completed", ended_at=when)
    return values


def advance(db: Session, *, visit: Visit, step: int, next_kind: str,
            station: str | None = None, now: datetime | None = None) -> Visit:
    """Move an in-progress visit from ``step`` to the next one (a finished run, a break the
    experimenter continued); reaching ``end`` completes it. :class:`StepConflict` if it was
    not at ``step`` (someone else moved it first)."""
    when = now or utcnow()
    values = _next(step, next_kind, when)
    if station is not None:
        values["station"] = station
    if not _move(db, visit, step=step, statuses=("in_progress",), values=values,
                 wanted="advance", now=when):
        raise _conflict(db, visit.id, f"it is no longer at step {step}")
    db.commit()
    return _fresh(db, visit.id)


def set_station(db: Session, *, visit: Visit, station: str) -> Visit:
    db.execute(update(Visit).where(Visit.id == visit.id)
               .values(station=station, updated_at=utcnow())
               .execution_options(synchronize_session=False))
    db.commit()
    return _fresh(db, visit.id)


def end_visit(db: Session, *, visit: Visit, status: str, rule: str, reason: str, actor: str,
              now: datetime | None = None) -> Visit:
    """Abandon or withdraw a visit under way (or withdraw a completed one): its slot is freed
    (an ``assignments`` row). :class:`StepConflict` when it has ended already (a completed
    visit may still be withdrawn)."""
    if status not in ("abandoned", "withdrawn"):
        raise ValueError(f"status {status!r}: abandoned or withdrawn")
    when = now or utcnow()
    allowed = VISIT_ACTIVE + (("completed",) if status == "withdrawn" else ())
    result = db.execute(update(Visit).where(Visit.id == visit.id,
                                            Visit.status.in_(list(allowed)))
                        .values(status=status, ended_at=when, updated_at=when)
                        .execution_options(synchronize_session=False))
    if result.rowcount != 1:  # type: ignore[attr-defined]
        raise _conflict(db, visit.id, f"it cannot become {status}")
    _freed(db, visit, rule=rule, reason=reason or status, actor=actor, now=when)
    db.commit()
    return _fresh(db, visit.id)


def delete_visit_records(db: Session, *, participant_id: int, actor: str) -> dict[str, int]:
    """Inside a participant's deletion (storage.withdrawal.delete_participant, not committed here):
    delete their answers and consents; their visits stay as shells (``participant_id``
    NULL, status ``withdrawn``) so the participant flow still counts them, and a visit that
    counted frees its slot (an ``assignments`` row)."""
    now = utcnow()
    counts = {"answers": db.execute(delete(Answer).where(
        Answer.participant_id == participant_id)).rowcount,  # type: ignore[attr-defined]
        "consents": db.execute(delete(Consent).where(
            Consent.participant_id == participant_id)).rowcount,  # type: ignore[attr-defined]
        "visits": 0}
    for v in db.scalars(select(Visit).where(Visit.participant_id == participant_id)):
        counts["visits"] += 1
        if v.status not in VISIT_ENDED_EARLY:
            _freed(db, v, rule=assigned_rule(db, visit_id=v.id), reason="participant deleted",
                   actor=actor, now=now)
        ended = v.ended_at or now
        db.execute(update(Visit).where(Visit.id == v.id)
                   .values(participant_id=None, status="withdrawn", ended_at=ended,
                           updated_at=now)
                   .execution_options(synchronize_session=False))
    return counts


def assigned_rule(db: Session, *, visit_id: int) -> str:
    """The rule that assigned the visit (its latest ``assigned`` / ``reassigned`` row)."""
    return db.scalar(select(Assignment.rule).where(
        Assignment.visit_id == visit_id, Assignment.event != "freed")
        .order_by(Assignment.id.desc()).limit(1)) or ""


def _fresh(db: Session, visit_id: int) -> Visit:
    v = db.get(Visit, visit_id, populate_existing=True)
    assert v is not None
    return v


def answers_of(db: Session, *, visit_id: int) -> list[Answer]:
    return list(db.scalars(select(Answer).where(Answer.visit_id == visit_id)
                           .order_by(Answer.step_index, Answer.id)))


def consents_of(db: Session, *, visit_id: int) -> list[Consent]:
    return list(db.scalars(select(Consent).where(Consent.visit_id == visit_id)
                           .order_by(Consent.id)))


def participant_of(db: Session, visit: Visit) -> Participant | None:
    return db.get(Participant, visit.participant_id) if visit.participant_id else None


__all__ = ["StepConflict", "VISIT_FINAL", "VisitExists", "advance", "answers_of",
           "assigned_rule", "consents_of", "delete_visit_records", "end_visit", "enrol_visit",
           "ensure_study", "get_study_row", "get_visit", "get_visit_by_join_code",
           "give_consent", "list_assignments", "list_visits", "participant_of",
           "reassign_visit", "refuse_consent", "run_session", "save_answers", "set_station",
           "study_session_ids", "visit_sessions"]


def run_session(db: Session, *, visit: Visit, step: int, protocol: str, variant: str,
                seed: int) -> StudySession:
    """The session of the visit's run step ``step`` that is not stopped: the one made before
    (created, running, paused or finished), else a new one (status ``created``) at the
    visit's station. Atomic: the transaction first touches the visit's row (at ``step``, in
    progress; else :class:`StepConflict`), so two Begin taps at once make one session."""
    from services.common.keys import new_session_id

    assert visit.participant_id is not None
    db.commit()
    now = utcnow()
    try:
        if not _move(db, visit, step=step, statuses=("in_progress",), values={},
                     wanted="run", now=now):
            raise _conflict(db, visit.id, f"its run needs the visit at step {step}")
        existing = db.scalar(select(StudySession).where(
            StudySession.visit_id == visit.id, StudySession.visit_step == step,
            StudySession.status != "stopped")
            .order_by(StudySession.created_at.desc()).limit(1)
            .execution_options(populate_existing=True))
        if existing is not None:
            db.commit()
            return existing
        s = StudySession(id=new_session_id(), participant_id=visit.participant_id,
                         protocol=protocol, variant=variant, seed=seed, status="created",
                         join_code=new_join_code(), last_seq=0, station=visit.station,
                         visit_id=visit.id, visit_step=step, created_at=now)
        db.add(s)
        db.commit()
    except BaseException:
        db.rollback()
        raise
    return s


def reassign_visit(db: Session, *, visit: Visit, study: Any, reason: str, actor: str,
                   now: datetime | None = None) -> Visit:
    """Give a visit that has run nothing yet a condition again by the study's rule (the
    experimenter's correction, e.g. a visit enrolled in the wrong study file version), as if
    it were enrolled now: its own slot is left out of the counts. An ``assignments`` row
    ``reassigned`` records the counts and the result (also when the condition stays).
    Serialised with enrolments by the same lock; :class:`StepConflict` once a run of the
    visit has a session, or when it has ended."""
    from services.studies.assignment import VisitFact, assign, specs_of

    db.commit()
    when = now or utcnow()
    conditions, spec = specs_of(study)
    try:
        db.execute(update(Study).where(Study.id == visit.study_id)
                   .values(assignment_seq=Study.assignment_seq + 1)
                   .execution_options(synchronize_session=False))
        fresh = db.get(Visit, visit.id, populate_existing=True)
        started = db.scalar(select(StudySession.id).where(StudySession.visit_id == visit.id)
                            .limit(1))
        if fresh is None or fresh.status not in VISIT_ACTIVE or started is not None:
            raise StepConflict(visit.id, fresh.status if fresh else "gone",
                               fresh.step_index if fresh else -1,
                               "only a visit under way that has run nothing can be reassigned")
        facts = [VisitFact(c, s, e, slot) for c, s, e, slot in db.execute(
            select(Visit.condition, Visit.status, Visit.enrolled_at, Visit.slot)
            .where(Visit.study_id == visit.study_id, Visit.id != visit.id))]
        decision = assign(conditions, spec, facts, when)
        steps = study.resolved_steps(decision.condition)
        db.execute(update(Visit).where(Visit.id == visit.id)
                   .values(condition=decision.condition, slot=decision.slot, steps=steps,
                           updated_at=when)
                   .execution_options(synchronize_session=False))
        db.add(Assignment(at=when, study_id=visit.study_id, visit_id=visit.id,
                          event="reassigned", rule=spec.rule, counts=decision.counts,
                          result=decision.condition, slot=decision.slot,
                          reason=f"{reason or 'reassigned'}: {decision.reason}"[:256],
                          actor=actor[:128]))
        db.commit()
    except BaseException:
        db.rollback()
        raise
    return _fresh(db, visit.id)
