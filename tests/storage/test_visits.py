"""Study visits in the database (storage.visits) on SQLite and PostgreSQL: concurrent
enrolments from several booths take distinct, balanced slots; consent, answers, steps; the
audit of every assignment and freed slot; a participant's deletion."""

from __future__ import annotations

import threading
from collections import Counter

import pytest
from sqlalchemy import Engine, select
from sqlalchemy.orm import Session, sessionmaker

from services.studies import load_study, study_text
from services.studies.models import study_sha256
from storage import visits, withdrawal
from storage.models import Answer, Assignment, AuditEntry, Consent, Visit


def _study(name: str = "variant-comparison"):  # type: ignore[no-untyped-def]
    text, _src = study_text(name)
    return load_study(name), text, study_sha256(text)


def test_ten_booths_enrolling_at_once_get_ten_distinct_balanced_slots(
        engine: Engine, factory: sessionmaker[Session]) -> None:
    """10 enrolments released at the same instant from 10 threads (each its own connection):
    10 visits, each with its own audit row whose counts saw every earlier one, 4 conditions
    held 3/3/2/2 (as one booth after the other would give)."""
    study, text, sha = _study()
    with factory() as db:
        visits.ensure_study(db, name=study.name)
    n = 10
    barrier = threading.Barrier(n)
    errors: list[BaseException] = []

    def enrol(i: int) -> None:
        with factory() as db:
            barrier.wait()
            try:
                visits.enrol_visit(db, study=study, source=text, sha256=sha, code=f"B{i:02d}",
                                   station=f"booth-{i % 2}", actor="test")
            except BaseException as err:  # noqa: BLE001 - reported below
                errors.append(err)

    threads = [threading.Thread(target=enrol, args=(i,)) for i in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert errors == []
    with factory() as db:
        row = visits.get_study_row(db, name=study.name)
        assert row is not None and row.assignment_seq == n and row.sha256 == sha
        vs = visits.list_visits(db, study_id=row.id)
        assert len(vs) == n and len({v.join_code for v in vs}) == n
        assert sorted(Counter(v.condition for v in vs).values()) == [2, 2, 3, 3]
        audit = visits.list_assignments(db, study_id=row.id)
        assert [a.event for a in audit] == ["assigned"] * n
        assert sorted(a.visit_id for a in audit) == sorted(v.id for v in vs)
        # serialised: the k-th assignment saw k-1 visits under way, never the same counts
        seen = sorted(sum(c["counted"] for c in a.counts.values()) for a in audit)
        assert seen == list(range(n))


def test_a_visit_from_consent_to_end_and_its_records(factory: sessionmaker[Session]) -> None:
    study, text, sha = _study("lunaa-2022")
    with factory() as db:
        v = visits.enrol_visit(db, study=study, source=text, sha256=sha, code="V1",
                               actor="test")
        assert v.status == "enrolled" and v.condition == "paper" and v.step_index == 0
        assert [s["kind"] for s in v.steps] == ["consent", "questionnaire", "run", "run", "run",
                                                "end"]
        with pytest.raises(visits.VisitExists):
            visits.enrol_visit(db, study=study, source=text, sha256=sha, code="V1")
        with pytest.raises(visits.StepConflict):  # a stale page: answers before consent
            visits.save_answers(db, visit=v, step=1, questionnaire="background",
                                answers={"robot_contact": "never"}, next_kind="run")
        assert db.scalars(select(Answer)).all() == []
        v = visits.give_consent(db, visit=v, step=0, version=study.consent.version,
                                text_sha256=study.consent.sha256, next_kind="questionnaire")
        assert v.status == "in_progress" and v.step_index == 1 and v.consented_at is not None
        v = visits.save_answers(db, visit=v, step=1, questionnaire="background",
                                answers={"robot_contact": "once", "age_band": "25-34",
                                         "gender": "prefer_not"}, next_kind="run")
        assert v.step_index == 2
        for step, kind in ((2, "run"), (3, "run"), (4, "end")):
            v = visits.advance(db, visit=v, step=step, next_kind=kind)
        assert v.status == "completed" and v.ended_at is not None
        with pytest.raises(visits.StepConflict):
            visits.advance(db, visit=v, step=4, next_kind="end")
        rows = db.scalars(select(Answer).order_by(Answer.item)).all()
        assert [(a.item, a.value) for a in rows] == [("age_band", "25-34"),
                                                     ("gender", "prefer_not"),
                                                     ("robot_contact", "once")]
        (c,) = db.scalars(select(Consent)).all()
        assert c.consent_version == "template-1" and c.text_sha256 == study.consent.sha256
        # withdrawal: answers and consent go, the visit's shell and the audit stay
        pid = v.participant_id
        assert pid is not None
        counts = withdrawal.delete_participant(db, participant_id=pid, actor="cli test")
        assert counts is not None and counts["answers"] == 3 and counts["consents"] == 1
        assert db.scalars(select(Answer)).all() == [] and db.scalars(select(Consent)).all() == []
        shell = db.get(Visit, v.id, populate_existing=True)
        assert shell is not None and shell.participant_id is None
        assert shell.status == "withdrawn"
        events = [(a.event, a.reason) for a in db.scalars(select(Assignment)
                                                           .order_by(Assignment.id))]
        assert events == [("assigned", events[0][1]), ("freed", "participant deleted")]
        (audit,) = db.scalars(select(AuditEntry)).all()
        assert audit.action == "participant_deleted" and audit.detail["answers"] == 3


def test_refusal_records_no_consent_and_frees_the_slot(factory: sessionmaker[Session]) -> None:
    study, text, sha = _study()
    with factory() as db:
        v = visits.enrol_visit(db, study=study, source=text, sha256=sha, code="R1")
        v = visits.refuse_consent(db, visit=v, step=0, rule="balanced")
        assert v.status == "refused" and v.ended_at is not None
        assert db.scalars(select(Consent)).all() == []
        assert [a.event for a in db.scalars(select(Assignment))] == ["assigned", "freed"]
        assert [a.action for a in db.scalars(select(AuditEntry))] == ["consent_refused"]
        # the freed slot goes to the next visit: the same condition again (all at 0)
        w = visits.enrol_visit(db, study=study, source=text, sha256=sha, code="R2")
        assert w.condition == v.condition
        w = visits.end_visit(db, visit=w, status="abandoned", rule="balanced", reason="test",
                             actor="test")
        with pytest.raises(visits.StepConflict):
            visits.end_visit(db, visit=w, status="abandoned", rule="balanced", reason="again",
                             actor="test")


def test_participant_delete_from_the_shell_deletes_answers_and_consents(
        db_url: str, factory: sessionmaker[Session], capsys: pytest.CaptureFixture[str]) -> None:
    from services.cli import main

    study, text, sha = _study("lunaa-2022")
    with factory() as db:
        v = visits.enrol_visit(db, study=study, source=text, sha256=sha, code="CLI-1")
        v = visits.give_consent(db, visit=v, step=0, version="template-1",
                                text_sha256=study.consent.sha256, next_kind="questionnaire")
        visits.save_answers(db, visit=v, step=1, questionnaire="background",
                            answers={"robot_contact": "never", "age_band": "18-24",
                                     "gender": "male"}, next_kind="run")
    assert main(["participant", "delete", "CLI-1", "--db", db_url]) == 0
    out = capsys.readouterr().out
    assert "3 questionnaire answer(s), 1 consent(s); 1 study visit(s) kept as withdrawn" in out
    with factory() as db:
        assert db.scalars(select(Answer)).all() == [] and db.scalars(select(Consent)).all() == []
        assert [(a.event, a.reason, a.actor.startswith("cli ")) for a in db.scalars(
            select(Assignment).order_by(Assignment.id))][1:] == [
            ("freed", "participant deleted", True)]
        (audit,) = db.scalars(select(AuditEntry)).all()
        assert audit.detail["answers"] == 3 and audit.detail["consents"] == 1
