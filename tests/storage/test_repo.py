"""Repository functions on a real SQLite file and PostgreSQL database: participants, sessions,
statuses, the event log."""

from __future__ import annotations

import threading
from collections.abc import Callable
from datetime import UTC, datetime, timedelta

import pytest
from sqlalchemy import func, select
from sqlalchemy.exc import StatementError
from sqlalchemy.orm import Session, sessionmaker

from services.common.keys import is_valid_session_id
from storage import repo, withdrawal
from storage.models import Event, StudySession

Make = Callable[..., StudySession]


def ev(i: int, topic: str = "state") -> tuple[str, dict, int, float]:
    return (topic, {"i": i, "nested": {"x": [i, None, "é"]}}, 1_000 + i, 1.7e12 + i)


# --- participants --------------------------------------------------------------------------------
def test_participants_created_listed_and_duplicates_rejected(db: Session) -> None:
    a = repo.create_participant(db, code="P01")
    b = repo.create_participant(db, code="lab-2_B")
    assert [p.code for p in repo.list_participants(db)] == ["P01", "lab-2_B"]
    assert a.id != b.id and a.created_at.tzinfo is not None
    with pytest.raises(ValueError, match="exists already"):
        repo.create_participant(db, code="P01")
    assert len(repo.list_participants(db)) == 2
    assert repo.get_participant(db, participant_id=b.id).code == "lab-2_B"


@pytest.mark.parametrize("code", ["", "x" * 33, "P 01", "Jane Doe", "p/1", "é", "a;drop", None, 7])
def test_bad_participant_codes_rejected(db: Session, code: object) -> None:
    with pytest.raises(ValueError, match="participant code"):
        repo.create_participant(db, code=code)  # type: ignore[arg-type]
    assert repo.list_participants(db) == []


def test_studies_and_participants_of_a_study(db: Session) -> None:
    study = repo.create_study(db, name="pilot")
    with pytest.raises(ValueError, match="exists already"):
        repo.create_study(db, name="pilot")
    repo.create_participant(db, code="A", study_id=study.id)
    repo.create_participant(db, code="B")
    assert [p.code for p in repo.list_participants(db, study_id=study.id)] == ["A"]
    with pytest.raises(ValueError, match="no study"):
        repo.create_participant(db, code="C", study_id=999)


# --- sessions ------------------------------------------------------------------------------------
def test_create_and_find_sessions(db: Session, make_session: Make) -> None:
    s1 = make_session("P01")
    s2 = make_session("P02", protocol="ex2")
    s3 = make_session("P01", protocol="ex1b")
    for s in (s1, s2, s3):
        assert is_valid_session_id(s.id)
        assert len(s.join_code) == 8 and set(s.join_code) <= set(repo.JOIN_CODE_ALPHABET)
        assert (s.status, s.last_seq, s.seed, s.variant) == ("created", 0, 7, "lunaa-bcr")
        assert s.started_at is None and s.ended_at is None
    assert len({s1.id, s2.id, s3.id}) == 3 and len({s1.join_code, s2.join_code, s3.join_code}) == 3
    assert repo.get_session(db, session_id=s2.id).protocol == "ex2"
    assert repo.get_session(db, session_id="s-missing") is None
    assert repo.get_session_by_join_code(db, join_code=s3.join_code).id == s3.id
    assert repo.get_session_by_join_code(db, join_code="ZZZZZZZZ") is None
    assert repo.get_session_by_join_code(db, join_code="' OR 1=1 --") is None
    assert [s.id for s in repo.list_sessions(db)] == [s1.id, s2.id, s3.id]
    assert [s.id for s in repo.list_sessions(db, participant_id=s1.participant_id)] == [s1.id,
                                                                                         s3.id]
    assert s1.participant.code == "P01"


@pytest.mark.parametrize("kwargs, match", [
    ({"participant_id": 999}, "no participant"),
    ({"protocol": ""}, "protocol"),
    ({"variant": "v" * 65}, "variant"),
    ({"seed": 2**63}, "seed"),
    ({"seed": True}, "seed"),
])
def test_bad_sessions_rejected(db: Session, kwargs: dict, match: str) -> None:
    p = repo.create_participant(db, code="P01")
    args = {"participant_id": p.id, "protocol": "ex1a", "variant": "t-sc", "seed": 0} | kwargs
    with pytest.raises(ValueError, match=match):
        repo.create_session(db, **args)
    assert repo.list_sessions(db) == []


def test_explicit_session_id_and_its_duplicate(db: Session) -> None:
    p = repo.create_participant(db, code="P01")
    s = repo.create_session(db, participant_id=p.id, protocol="ex1a", variant="t-sc",
                            session_id="s-fixed")
    assert s.id == "s-fixed"
    with pytest.raises(ValueError, match="exists already"):
        repo.create_session(db, participant_id=p.id, protocol="ex1a", variant="t-sc",
                            session_id="s-fixed")


def test_status_changes_stamp_times_and_final_states_stay(db: Session, make_session: Make) -> None:
    s = make_session()
    t0 = datetime(2026, 1, 2, 3, 4, 5, tzinfo=UTC)
    repo.set_status(db, session_id=s.id, status="running", at=t0)
    repo.set_status(db, session_id=s.id, status="paused", at=t0 + timedelta(seconds=5))
    repo.set_status(db, session_id=s.id, status="running", at=t0 + timedelta(seconds=9))
    db.expire_all()
    got = repo.get_session(db, session_id=s.id)
    assert got.status == "running" and got.started_at == t0 and got.ended_at is None
    repo.set_status(db, session_id=s.id, status="stopped", at=t0 + timedelta(minutes=1))
    db.expire_all()
    got = repo.get_session(db, session_id=s.id)
    assert got.ended_at == t0 + timedelta(minutes=1) and got.ended_at.tzinfo is not None
    with pytest.raises(ValueError, match="is stopped"):
        repo.set_status(db, session_id=s.id, status="running")
    assert repo.set_status(db, session_id=s.id, status="stopped").status == "stopped"
    with pytest.raises(ValueError, match="status 'done'"):
        repo.set_status(db, session_id=s.id, status="done")
    with pytest.raises(repo.UnknownSession):
        repo.set_status(db, session_id="s-missing", status="running")
    assert [x.id for x in repo.list_sessions(db, status="stopped")] == [s.id]


# --- events --------------------------------------------------------------------------------------
def test_seqs_are_consecutive_per_session(db: Session, make_session: Make) -> None:
    a, b = make_session("P01"), make_session("P02")
    assert repo.append_events(db, session_id=a.id, events=[ev(0), ev(1), ev(2)]) == [1, 2, 3]
    assert repo.append_events(db, session_id=b.id, events=[ev(10)]) == [1]
    assert repo.append_events(db, session_id=a.id, events=[ev(3)]) == [4]
    assert repo.append_events(db, session_id=a.id, events=[]) == []
    both = repo.append_many(db, {a.id: [ev(4), ev(5)], b.id: [ev(11), ev(12)]})
    assert both == {a.id: [5, 6], b.id: [2, 3]}
    db.expire_all()
    assert repo.get_session(db, session_id=a.id).last_seq == 6
    events = repo.list_events(db, session_id=a.id)
    assert [e.seq for e in events] == [1, 2, 3, 4, 5, 6]
    assert [e.payload["i"] for e in events] == [0, 1, 2, 3, 4, 5]
    assert events[0].payload == ev(0)[1] and events[0].mono_ns == 1000
    assert events[0].wall_ms == pytest.approx(1.7e12)
    assert [e.payload["i"] for e in repo.list_events(db, session_id=b.id)] == [10, 11, 12]


def test_concurrent_writers_never_share_a_seq(factory: sessionmaker[Session],
                                              make_session: Make) -> None:
    sid = make_session().id
    n_threads, per_thread, batch = 4, 25, 3
    got: list[list[int]] = []
    errors: list[BaseException] = []
    lock = threading.Lock()

    def writer(t: int) -> None:
        try:
            with factory() as s:
                for k in range(per_thread):
                    seqs = repo.append_events(s, session_id=sid,
                                              events=[ev(t * 1000 + k * 10 + j) for j in
                                                      range(batch)])
                    with lock:
                        got.append(seqs)
        except BaseException as exc:  # noqa: BLE001
            errors.append(exc)

    threads = [threading.Thread(target=writer, args=(t,)) for t in range(n_threads)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    total = n_threads * per_thread * batch
    assert sorted(s for seqs in got for s in seqs) == list(range(1, total + 1))
    for seqs in got:  # each call got a consecutive block
        assert seqs == list(range(seqs[0], seqs[0] + batch))
    with factory() as s:
        rows = repo.list_events(s, session_id=sid)
        assert [e.seq for e in rows] == list(range(1, total + 1))
        # Events of one call are stored in their order, in their block.
        by_seq = {e.seq: e.payload["i"] for e in rows}
        for seqs in got:
            vals = [by_seq[q] for q in seqs]
            assert vals == list(range(vals[0], vals[0] + batch))


def test_failed_append_keeps_nothing(db: Session, make_session: Make) -> None:
    s = make_session()
    repo.append_events(db, session_id=s.id, events=[ev(0)])
    with pytest.raises(repo.UnknownSession):
        repo.append_events(db, session_id="s-missing", events=[ev(1)])
    # a payload that is not JSON (SQLAlchemy's StatementError on SQLite; psycopg dumps JSON
    # itself, so PostgreSQL's is its TypeError): nothing of the batch stays
    with pytest.raises((StatementError, TypeError)):
        repo.append_events(db, session_id=s.id, events=[ev(2), ("state", {"x": object()}, 0, 0)])
    with pytest.raises(repo.UnknownSession):  # one unknown session voids the whole batch
        repo.append_many(db, {s.id: [ev(3)], "s-missing": [ev(4)]})
    db.expire_all()
    assert repo.get_session(db, session_id=s.id).last_seq == 1
    assert db.scalar(select(func.count()).select_from(Event)) == 1
    assert repo.append_events(db, session_id=s.id, events=[ev(5)]) == [2]


def test_list_events_filters(db: Session, make_session: Make) -> None:
    s = make_session()
    topics = ["state", "advice", "action", "transition"] * 5
    repo.append_events(db, session_id=s.id, events=[ev(i, t) for i, t in enumerate(topics)])
    assert [e.seq for e in repo.list_events(db, session_id=s.id, after_seq=17)] == [18, 19, 20]
    assert [e.seq for e in repo.list_events(db, session_id=s.id, after_seq=2, limit=3)] == [3, 4,
                                                                                          5]
    adv = repo.list_events(db, session_id=s.id, topics=["advice", "action"])
    assert [e.seq for e in adv] == [2, 3, 6, 7, 10, 11, 14, 15, 18, 19]
    assert repo.list_events(db, session_id=s.id, limit=0) == []
    assert repo.list_events(db, session_id="s-missing") == []
    assert [e.seq for e in repo.latest_events(db, session_id=s.id, n=3)] == [18, 19, 20]
    assert [e.seq for e in repo.latest_events(db, session_id=s.id, n=3,
                                              skip_topics=["transition", "state"])] == [15, 18, 19]


@pytest.mark.parametrize("chunk", [1, 7, 1000])
def test_export_rows_in_order_across_chunks(db: Session, make_session: Make,
                                          chunk: int) -> None:
    s, other = make_session("P01"), make_session("P02")
    repo.append_events(db, session_id=s.id, events=[ev(i) for i in range(23)])
    repo.append_events(db, session_id=other.id, events=[ev(99)])
    rows = list(repo.iter_export_rows(db, session_id=s.id, chunk=chunk))
    assert [r["seq"] for r in rows] == list(range(1, 24))
    assert set(rows[0]) == set(repo.EXPORT_COLUMNS)
    assert rows[5] == {"seq": 6, "mono_ns": 1005, "wall_ms": pytest.approx(1.7e12 + 5),
                       "topic": "state", "payload": ev(5)[1]}


def test_session_objects_see_last_seq_after_append(db: Session, make_session: Make) -> None:
    s = make_session()
    repo.append_events(db, session_id=s.id, events=[ev(0), ev(1)])
    fresh = db.get(StudySession, s.id)
    db.refresh(fresh)
    assert fresh.last_seq == 2


def test_live_only_appends_refuse_an_ended_session(
        make_session: Make, db: Session, factory: sessionmaker[Session]) -> None:
    """``live_only`` (the recorder's): the UPDATE that reserves the seqs checks the status, so a
    session stopped by another connection meanwhile takes nothing."""
    sid = make_session().id
    with factory() as writer:
        repo.add_events(writer, session_id=sid, events=[("state", {}, 0, 0.0)], live_only=True)
        writer.commit()
        repo.set_status(db, session_id=sid, status="stopped")
        with pytest.raises(repo.SessionEnded, match="is stopped"):
            repo.add_events(writer, session_id=sid, events=[("state", {}, 1, 1.0)],
                            live_only=True)
        writer.rollback()
        with pytest.raises(repo.UnknownSession):
            repo.add_events(writer, session_id="s-missing", events=[("state", {}, 1, 1.0)],
                            live_only=True)
        writer.rollback()
    assert [e.seq for e in repo.list_events(db, session_id=sid)] == [1]


def test_ids_beyond_32_bits_are_not_found(db: Session) -> None:
    """PostgreSQL's INTEGER ids hold 32 bits and it refuses a larger one in a query: such an id
    is not found (as on SQLite), never a database error (a 500 of the REST API)."""
    p = repo.create_participant(db, code="P01")
    repo.create_session(db, participant_id=p.id, protocol="ex1a", variant="t-sc")
    for big in (repo.ID_MAX + 1, 2**63 - 1):
        assert repo.get_participant(db, participant_id=big) is None
        assert repo.list_sessions(db, participant_id=big) == []
        assert repo.list_participants(db, study_id=big) == []
        assert withdrawal.delete_participant(db, participant_id=big, actor="test") is None
        with pytest.raises(ValueError, match="no participant"):
            repo.create_session(db, participant_id=big, protocol="ex1a", variant="t-sc")
        with pytest.raises(ValueError, match="no study"):
            repo.create_participant(db, code="P02", study_id=big)
    assert len(repo.list_sessions(db, participant_id=p.id)) == 1
