"""Recorder over real Zenoh on loopback, on SQLite and PostgreSQL: every message stored, acked
after commit, rejects."""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import pytest
import zenoh
from sqlalchemy import Engine, event, text
from sqlalchemy.orm import Session, sessionmaker

from services.common import bus
from services.common.keys import build_key
from services.common.messages import (
    Action,
    Advice,
    AdviceRequest,
    CameraFrame,
    Control,
    FaceAUs,
    Message,
    State,
    Transition,
    Trust,
    encode,
)
from services.common.polling import wait_until
from services.common.settings import ZenohSettings
from storage import repo
from storage.models import StudySession
from storage.recorder import SESSION_ENDED, UNKNOWN_SESSION, Recorder

from .conftest import raw_connection, write_lock

pytestmark = pytest.mark.integration
WAIT = 10.0
Make = Callable[..., StudySession]


def client(ep: str) -> zenoh.Session:
    return bus.open_session(ZenohSettings(mode="client", connect=[ep], multicast_scouting=False))


@pytest.fixture
def pub_z(router: str) -> Iterator[zenoh.Session]:
    with client(router) as s:
        yield s


@pytest.fixture
def rec(router: str, factory: sessionmaker[Session]) -> Iterator[Recorder]:
    with client(router) as zs:
        r = Recorder(zs, factory)
        yield r
        r.close()


def messages(sid: str, n: int) -> list[Message]:
    """A plausible stream of one session: control, then state/request/advice/action/transition."""
    out: list[Message] = [Control(session_id=sid, command="start", protocol="ex1a")]
    for k in range(n):
        rid = f"r{k}"
        out += [
            State(session_id=sid, episode=0, step=k, state_id=k % 5, actions=[0, 1, 2]),
            AdviceRequest(session_id=sid, request_id=rid, state_id=k % 5, options=[0, 1, 2]),
            Advice(session_id=sid, request_id=rid, action=k % 3, response_time_ms=800.0 + k),
            Action(session_id=sid, request_id=rid, state_id=k % 5, action=k % 3,
                   source="advice", advised_action=k % 3, t_h=0.5),
            Transition(session_id=sid, episode=0, step=k, state_id=k % 5, action=k % 3,
                       reward=-1.0, next_state_id=(k + 1) % 5, done=False),
        ]
    return out


def test_every_message_persisted_in_order_and_acknowledged_after_commit(
        rec: Recorder, pub_z: zenoh.Session, make_session: Make,
        factory: sessionmaker[Session], db_url: str) -> None:
    a, b = make_session("P01"), make_session("P02")
    acks: dict[str, list[tuple[int, str, dict[str, Any]]]] = {a.id: [], b.id: []}
    not_visible: list[int] = []

    @rec.on_committed
    def check(sid: str, events: list[tuple[int, str, dict[str, Any]]]) -> None:
        # Another connection (plain sqlite3 / psycopg, no SQLAlchemy) must already see them.
        raw = raw_connection(db_url)
        try:
            seen = {r[0] for r in raw.execute(
                f"SELECT seq FROM events WHERE session_id = '{sid}'").fetchall()}
        finally:
            raw.close()
        not_visible.extend(seq for seq, _topic, _payload in events if seq not in seen)
        acks[sid].extend(events)

    bus.wait_matched(pub_z, build_key(a.id, "state"))
    sent = {a.id: messages(a.id, 60), b.id: messages(b.id, 40)}
    for pair in zip(sent[a.id], sent[b.id] + [None] * 100, strict=False):
        for m in pair:
            if m is not None:
                bus.send(pub_z, m)
    total = sum(len(v) for v in sent.values())
    wait_until(lambda: rec.received >= total)
    assert rec.flush(WAIT)
    assert not_visible == []
    assert rec.stats["committed"] == total and rec.rejects.total == 0
    with factory() as db:
        for sid, msgs in sent.items():
            rows = repo.list_events(db, session_id=sid)
            assert [r.seq for r in rows] == list(range(1, len(msgs) + 1))
            assert [r.topic for r in rows] == [m.topic.value for m in msgs]
            # The payload is exactly what was put on the wire.
            assert [r.payload for r in rows] == [json.loads(encode(m)) for m in msgs]
            assert [(s, t) for s, t, _ in acks[sid]] == [(r.seq, r.topic) for r in rows]
            assert [p for _, _, p in acks[sid]] == [r.payload for r in rows]
            monos = [r.mono_ns for r in rows]
            assert monos == sorted(monos)
            assert all(abs(r.wall_ms - time.time() * 1000) < 60_000 for r in rows)
            assert repo.get_session(db, session_id=sid).last_seq == len(msgs)


def test_no_acknowledgement_while_the_database_is_locked(
        rec: Recorder, pub_z: zenoh.Session, make_session: Make, db_url: str) -> None:
    sid = make_session().id
    acked: list[int] = []
    rec.on_committed(lambda _sid, events: acked.extend(s for s, _, _ in events))
    bus.wait_matched(pub_z, build_key(sid, "advice"))
    with write_lock(db_url) as blocker:  # the recorder cannot commit
        for k in range(20):
            bus.send(pub_z, Advice(session_id=sid, request_id=f"r{k}", action=1,
                                   response_time_ms=1.0))
        wait_until(lambda: rec.received >= 20)
        # the recorder is inside a transaction it cannot commit: nothing may be acked yet
        wait_until(lambda: rec.stats["commit_attempts"] >= 1)
        assert acked == []
        assert blocker("SELECT count(*) FROM events").fetchone()[0] == 0
    assert rec.flush(WAIT)
    assert acked == list(range(1, 21))


def test_malformed_and_unknown_session_messages_counted_not_stored(
        rec: Recorder, pub_z: zenoh.Session, make_session: Make,
        factory: sessionmaker[Session]) -> None:
    sid = make_session().id
    other = make_session("P02").id
    key = build_key(sid, "advice")
    bus.wait_matched(pub_z, key)
    good = Advice(session_id=sid, request_id="r1", action=2, response_time_ms=5.0)
    pub_z.put(key, b"not json {")
    pub_z.put(key, b"[1, 2]")
    pub_z.put(key, b'{"schema_version": 1, "session_id": "%s", "request_id": "r1"}'
              % sid.encode())  # no action
    pub_z.put(key, encode(good).replace(b'"schema_version":1', b'"schema_version":9'))
    pub_z.put(key, encode(Advice(session_id=other, request_id="r1", action=2,
                                 response_time_ms=5.0)))  # payload of another session
    pub_z.put(f"lunaa/v1/{sid}/bogus_topic", encode(good))
    bus.send(pub_z, Advice(session_id="s-notindb", request_id="r1", action=0,
                           response_time_ms=1.0))
    bus.send(pub_z, good)
    wait_until(lambda: rec.rejects.total >= 6 and rec.received >= 2)
    assert rec.flush(WAIT)
    wait_until(lambda: rec.rejects[UNKNOWN_SESSION] == 1)
    assert rec.rejects.counts == {"not_json": 1, "not_object": 1, "invalid": 1,
                                  "schema_version": 1, "session_mismatch": 1, "bad_key": 1,
                                  UNKNOWN_SESSION: 1}
    with factory() as db:
        rows = repo.list_events(db, session_id=sid)
        assert [(r.seq, r.payload["action"]) for r in rows] == [(1, 2)]
        assert repo.list_events(db, session_id=other) == []
        assert repo.list_events(db, session_id="s-notindb") == []


def test_the_validated_message_is_stored_not_the_raw_json(
        rec: Recorder, pub_z: zenoh.Session, make_session: Make,
        factory: sessionmaker[Session]) -> None:
    sid = make_session().id
    key = build_key(sid, "advice")
    bus.wait_matched(pub_z, key)
    raw = json.loads(encode(Advice(session_id=sid, request_id="r1", action=2,
                                   response_time_ms=5.0)))
    raw.update({"type": "status", "huge": "x" * 1000, "response_time_ms": 5})
    del raw["timestamp_ms"]  # the model's default fills it in
    pub_z.put(key, json.dumps(raw).encode())
    wait_until(lambda: rec.received >= 1)
    assert rec.flush(WAIT)
    with factory() as db:
        (row,) = repo.list_events(db, session_id=sid)
    assert "type" not in row.payload and "huge" not in row.payload
    assert row.payload["response_time_ms"] == 5.0 and isinstance(row.payload["timestamp_ms"],
                                                                  float)
    assert Advice.model_validate(row.payload).action == 2


def test_a_payload_is_stored_as_the_json_of_its_values(
        rec: Recorder, pub_z: zenoh.Session, make_session: Make, db_url: str) -> None:
    """The writer serialises payloads itself on SQLite (pydantic-core, compact): what another
    connection reads back is the same JSON value as ``json.dumps`` would have written,
    non-ASCII names, small and large floats included; a string pydantic-core refuses (a lone
    surrogate) is written by ``json.dumps``."""
    from storage.recorder import _json_text

    sid = make_session().id
    key = build_key(sid, "state")
    bus.wait_matched(pub_z, key)
    state = State(session_id=sid, episode=0, step=1, state_id=2, actions=[0, 1],
                  action_names=["tasse à café ✓", "\u65e5\u672c"], state_name="é" * 3)
    pub_z.put(key, encode(state))
    wait_until(lambda: rec.received >= 1)
    assert rec.flush(WAIT)
    conn = raw_connection(db_url)
    try:
        ((text_,),) = list(conn.execute("SELECT payload FROM events WHERE session_id = "
                                        + ("?" if db_url.startswith("sqlite") else "%s"),
                                        (sid,)))
    finally:
        conn.close()
    stored = json.loads(text_) if isinstance(text_, str) else text_
    assert stored == json.loads(json.dumps(state.model_dump(mode="json", by_alias=True)))
    for value in ({"a": 1e-5, "b": 1e16, "c": -0.0, "d": [1, None, True], "e": 2**63 - 1},
                  {"a": "\ud800"}):
        assert json.loads(_json_text(value)) == json.loads(json.dumps(value))
    assert _json_text({"a": "\ud800"}) == json.dumps({"a": "\ud800"})


def test_camera_frames_stored_as_metadata_and_a_failing_listener_is_survived(
        rec: Recorder, pub_z: zenoh.Session, make_session: Make,
        factory: sessionmaker[Session]) -> None:
    sid = make_session().id
    seen: list[int] = []

    @rec.on_committed
    def broken(_sid: str, _events: list[Any]) -> None:
        raise RuntimeError("listener bug")

    rec.on_committed(lambda _sid, events: seen.extend(s for s, _, _ in events))
    key = build_key(sid, "camera")
    bus.wait_matched(pub_z, key)
    frame = CameraFrame(session_id=sid, episode=1, step=2, width=4, height=3,
                        image=b"\x89PNG\r\n\x1a\n" * 15)
    bus.publish(pub_z, key, frame, reliable=True)
    bus.send(pub_z, Control(session_id=sid, command="pause"))
    wait_until(lambda: rec.received >= 2)
    assert rec.flush(WAIT)
    with factory() as db:
        rows = {e.topic: e for e in repo.list_events(db, session_id=sid)}
        kept = rows["camera"].image
    cam, ctl = rows["camera"], rows["control"]  # priorities differ: either may come first
    assert "data_b64" not in cam.payload and "image" not in cam.payload
    assert cam.payload["data_len"] == 120 and kept is None  # the header only
    assert (cam.payload["width"], cam.payload["height"], cam.payload["step"]) == (4, 3, 2)
    assert ctl.payload["command"] == "pause"
    assert seen == [1, 2] and rec.stats["callback_errors"] >= 1


def test_store_camera_keeps_images_and_close_commits_the_queue(
        router: str, pub_z: zenoh.Session, make_session: Make,
        factory: sessionmaker[Session]) -> None:
    sid = make_session().id
    key = build_key(sid, "camera")
    with client(router) as zs:
        r = Recorder(zs, factory, store_camera=True, max_batch=3)
        bus.wait_matched(pub_z, key)
        for step in range(10):
            bus.publish(pub_z, key, CameraFrame(session_id=sid, episode=0, step=step, width=1,
                                                height=1, image=b"\xff\xd8" + bytes([step])),
                        reliable=True)
        wait_until(lambda: r.received >= 10)
        r.close()  # everything received is committed before close returns
        assert r.stats["batches"] >= 4  # max_batch bounds each transaction
    with factory() as db:
        rows = repo.list_events(db, session_id=sid)
        images = [r.image for r in rows]
    assert [r.payload["step"] for r in rows] == list(range(10))
    # the image as it came, a BLOB beside its header (no base64 text anywhere)
    assert images == [b"\xff\xd8" + bytes([step]) for step in range(10)]
    assert all(r.payload["data_len"] == 3 and "data_b64" not in r.payload for r in rows)
    with factory() as db:
        if db.get_bind().dialect.name == "sqlite":
            raw = db.execute(text("SELECT typeof(image), typeof(payload) FROM events")).all()
            assert set(raw) == {("blob", "text")}
        else:
            assert db.execute(text("SELECT pg_typeof(image)::text FROM events LIMIT 1")
                              ).scalar() == "bytea"


def test_sessions_created_while_recording_are_recorded(
        rec: Recorder, pub_z: zenoh.Session, make_session: Make,
        factory: sessionmaker[Session]) -> None:
    first = make_session().id
    bus.wait_matched(pub_z, build_key(first, "state"))
    bus.send(pub_z, Control(session_id=first, command="stop"))
    wait_until(lambda: rec.received >= 1)
    late = make_session("P09").id  # created after the recorder started
    bus.send(pub_z, Control(session_id=late, command="start", protocol="ex2"))
    wait_until(lambda: rec.received >= 2)
    assert rec.flush(WAIT)
    with factory() as db:
        assert [e.topic for e in repo.list_events(db, session_id=late)] == ["control"]
    assert rec.rejects.total == 0


def test_flush_times_out_while_blocked(rec: Recorder, pub_z: zenoh.Session, make_session: Make,
                                       db_url: str) -> None:
    sid = make_session().id
    bus.wait_matched(pub_z, build_key(sid, "advice"))
    with write_lock(db_url):
        bus.send(pub_z, Advice(session_id=sid, request_id="r", action=0, response_time_ms=1.0))
        wait_until(lambda: rec.received >= 1)
        assert rec.flush(0.3) is False
        assert rec.stats["pending"] == 1
    assert rec.flush(WAIT) and rec.stats["pending"] == 0


def test_callbacks_run_on_the_writer_thread_not_zenoh(
        rec: Recorder, pub_z: zenoh.Session, make_session: Make) -> None:
    sid = make_session().id
    names: list[str] = []
    rec.on_committed(lambda _s, _e: names.append(threading.current_thread().name))
    bus.wait_matched(pub_z, build_key(sid, "control"))
    bus.send(pub_z, Control(session_id=sid, command="resume"))
    wait_until(lambda: rec.received >= 1)
    assert rec.flush(WAIT)
    assert names == ["recorder-writer"]


def test_a_session_deleted_meanwhile_does_not_hold_back_the_others(
        rec: Recorder, pub_z: zenoh.Session, make_session: Make,
        factory: sessionmaker[Session], db_url: str) -> None:
    gone, kept = make_session("P01").id, make_session("P02").id
    bus.wait_matched(pub_z, build_key(gone, "control"))
    bus.send(pub_z, Control(session_id=gone, command="pause"))
    wait_until(lambda: rec.received >= 1)
    assert rec.flush(WAIT)  # the recorder now knows the session
    raw = raw_connection(db_url)  # delete it behind the recorder's back
    try:
        raw.execute(f"DELETE FROM events WHERE session_id = '{gone}'")
        raw.execute(f"DELETE FROM sessions WHERE id = '{gone}'")
    finally:
        raw.close()
    with write_lock(db_url):  # so both messages land in one batch
        bus.send(pub_z, Control(session_id=gone, command="resume"))
        bus.send(pub_z, Control(session_id=kept, command="resume"))
        wait_until(lambda: rec.received >= 3)
    assert rec.flush(WAIT)
    assert rec.rejects.counts == {UNKNOWN_SESSION: 1}
    with factory() as db:
        assert [e.payload["command"] for e in repo.list_events(db, session_id=kept)] == ["resume"]
        assert repo.list_events(db, session_id=gone) == []


def test_messages_published_on_the_recorders_own_session_are_recorded(
        router: str, make_session: Make, factory: sessionmaker[Session]) -> None:
    sid = make_session().id
    with client(router) as zs:  # the study server publishes Advice on the session it records
        r = Recorder(zs, factory)
        acked: list[int] = []
        r.on_committed(lambda _s, events: acked.extend(q for q, _, _ in events))
        bus.Publishers(zs).send(Advice(session_id=sid, request_id="r1", action=1,
                                       response_time_ms=900.0))
        bus.send(zs, Control(session_id=sid, command="stop"))
        wait_until(lambda: r.received >= 2)
        assert r.flush(WAIT)
        r.close()
    assert acked == [1, 2]
    with factory() as db:
        assert {e.topic for e in repo.list_events(db, session_id=sid)} == {"advice", "control"}


@pytest.mark.parametrize("final", ["finished", "stopped"])
def test_a_stopped_or_finished_session_takes_no_more_events(
        rec: Recorder, pub_z: zenoh.Session, make_session: Make, db: Session,
        factory: sessionmaker[Session], final: str) -> None:
    ended, live = make_session("P01").id, make_session("P02").id
    repo.set_status(db, session_id=ended, status="running")
    bus.wait_matched(pub_z, build_key(ended, "state"))
    bus.send(pub_z, State(session_id=ended, episode=0, step=0, state_id=0, actions=[0]))
    wait_until(lambda: rec.received >= 1)
    assert rec.flush(WAIT)  # recorded while running
    repo.set_status(db, session_id=ended, status=final)
    late = [State(session_id=ended, episode=0, step=1, state_id=1, actions=[0]),
            Advice(session_id=ended, request_id="r-late", action=0, response_time_ms=9.0),
            Control(session_id=ended, command="stop"),  # the server's stop after the change
            Trust(session_id=ended, episode=0, trust=[None], advised_actions=[None], t_q=0.5),
            FaceAUs(session_id=ended, frame=1, capture_ms=1.0, confidence=0.9, success=True,
                    intensities={"AU04": 2.0}),  # e.g. the next participant's face
            State(session_id=live, episode=0, step=0, state_id=0, actions=[0])]
    for m in late:
        bus.send(pub_z, m)
    wait_until(lambda: rec.received >= 7)
    assert rec.flush(WAIT)
    assert rec.rejects.counts == {SESSION_ENDED: 3}
    with factory() as check:
        rows = repo.list_events(check, session_id=ended)  # priorities differ: any order
        assert [e.seq for e in rows] == [1, 2, 3] and rows[0].topic == "state"
        assert sorted((e.topic, e.payload.get("command")) for e in rows[1:]) == [
            ("control", "stop"), ("trust", None)]
        assert [e.topic for e in repo.list_events(check, session_id=live)] == ["state"]
        assert repo.get_session(check, session_id=ended).last_seq == 3



def test_a_stop_committed_while_the_recorder_waits_is_seen(
        rec: Recorder, pub_z: zenoh.Session, make_session: Make, db: Session,
        factory: sessionmaker[Session], db_url: str) -> None:
    sid = make_session().id
    repo.set_status(db, session_id=sid, status="running")
    bus.wait_matched(pub_z, build_key(sid, "state"))
    with write_lock(db_url) as blocker:  # the recorder waits; meanwhile the session stops
        bus.send(pub_z, State(session_id=sid, episode=0, step=0, state_id=0, actions=[0]))
        wait_until(lambda: rec.stats["commit_attempts"] >= 1)
        blocker(f"UPDATE sessions SET status = 'stopped' WHERE id = '{sid}'")
    assert rec.flush(WAIT)
    assert rec.rejects.counts == {SESSION_ENDED: 1}
    with factory() as check:
        assert repo.list_events(check, session_id=sid) == []


def test_a_stamp_is_stored_once_and_every_copy_acknowledged(
        rec: Recorder, pub_z: zenoh.Session, make_session: Make,
        factory: sessionmaker[Session]) -> None:
    """A producer's stamped messages (services/common/outbox.py): stored with their stamp and
    acknowledged to that producer after the commit; a copy sent again on the resend key (as
    after a recorder gap) is acknowledged but not stored twice; a malformed attachment is
    counted as ``bad_stamp`` and the message stored without one; acks are not recorded."""
    from services.common.keys import build_resend_key, topic_wildcard
    from services.common.messages import Ack, decode_sample
    from services.common.outbox import stamp

    sid = make_session().id
    acked: list[tuple[str, int]] = []
    lock = threading.Lock()

    def on_ack(sample: zenoh.Sample) -> None:
        ack = decode_sample(str(sample.key_expr), sample.payload)[1]
        assert isinstance(ack, Ack)
        with lock:
            acked.extend((ack.producer, s) for s in ack.seqs)

    sub = pub_z.declare_subscriber(topic_wildcard("ack"), on_ack)
    key = build_key(sid, "state")
    bus.wait_matched(pub_z, key)
    states = [State(session_id=sid, episode=0, step=k, state_id=k, actions=[0, 1])
              for k in range(3)]
    for k, m in enumerate(states):
        pub_z.put(key, encode(m), attachment=stamp("robot_sim.a.00000001", k + 1))
    wait_until(lambda: len(acked) == 3, WAIT, "the first three acks")
    bus.wait_matched(pub_z, build_resend_key(sid, "state"))
    for k, m in enumerate(states[:2]):  # the killed recorder had committed these: copies
        pub_z.put(build_resend_key(sid, "state"), encode(m),
                  attachment=stamp("robot_sim.a.00000001", k + 1))
    pub_z.put(key, encode(states[2]), attachment=b"no-seq-here")
    wait_until(lambda: len(acked) == 5 and rec.rejects["bad_stamp"] == 1, WAIT,
               "the copies acknowledged, the bad stamp counted")
    assert rec.flush(WAIT)
    sub.undeclare()
    with factory() as db:
        rows = repo.list_events(db, session_id=sid)
    assert [(r.payload["step"], r.producer, r.producer_seq) for r in rows] == [
        (0, "robot_sim.a.00000001", 1), (1, "robot_sim.a.00000001", 2),
        (2, "robot_sim.a.00000001", 3), (2, None, None)]
    assert sorted(acked) == sorted([("robot_sim.a.00000001", s) for s in (1, 2, 3, 1, 2)])
    assert rec.stats["duplicates"] == 2
    assert {r.topic for r in rows} == {"state"}  # the acks are not part of the record


def test_an_ack_on_the_key_of_before_2026_12_24_is_refused_and_the_acks_go_to_their_producer(
        rec: Recorder, pub_z: zenoh.Session, make_session: Make) -> None:
    """Acks go on ``lunaa/v1/<session>/ack/<producer>``: the recorder's own reach the producer
    it names on that key (and no other producer's subscription); an ack put on the old
    ``lunaa/v1/<session>/ack`` (a recorder of before the change) is counted as ``bad_key``, the
    detail naming the new key (docs/PROTOCOL.md §6), and not recorded."""
    from services.common.keys import ack_wildcard
    from services.common.outbox import stamp

    sid = make_session().id
    mine, others = [], []
    subs = [pub_z.declare_subscriber(ack_wildcard("robot_sim.a.00000002"),
                                     lambda s: mine.append(str(s.key_expr))),
            pub_z.declare_subscriber(ack_wildcard("learner.a.00000002"),
                                     lambda s: others.append(str(s.key_expr)))]
    key = build_key(sid, "state")
    bus.wait_matched(pub_z, key)
    pub_z.put(f"lunaa/v1/{sid}/ack", b'{"schema_version": 1}')
    pub_z.put(key, encode(State(session_id=sid, episode=0, step=0, state_id=0, actions=[0])),
              attachment=stamp("robot_sim.a.00000002", 1))
    wait_until(lambda: mine and rec.rejects["bad_key"] == 1, WAIT,
               "the state acknowledged, the old ack refused")
    assert mine == [f"lunaa/v1/{sid}/ack/robot_sim.a.00000002"] and others == []
    assert rec.flush(WAIT) and rec.stats["committed"] == 1
    for sub in subs:
        sub.undeclare()


def test_acks_are_the_contracts_message_on_publishers_kept_per_session_and_producer(
        rec: Recorder, pub_z: zenoh.Session, make_session: Make,
        monkeypatch: pytest.MonkeyPatch) -> None:
    """The recorder makes an ack's JSON from parts made once per key and puts it on a
    publisher declared once per (session, producer): what arrives is what ``encode(Ack)``
    gives (same fields, in order, timestamp aside) and decodes as that ``Ack``. With room for
    one publisher only, acks of two sessions in turn still all arrive (the older publisher
    undeclared, declared again when needed), and so does a late ack of a stopped session."""
    import storage.recorder as recorder_module
    from services.common.keys import ack_wildcard
    from services.common.messages import Ack, decode_sample
    from services.common.outbox import stamp

    monkeypatch.setattr(recorder_module, "ACK_PUBLISHERS_KEPT", 1)
    producer = "robot_sim.a.00000003"
    a, b = make_session("P01").id, make_session("P02").id
    got: list[tuple[str, bytes]] = []
    lock = threading.Lock()

    def on_ack(sample: zenoh.Sample) -> None:
        with lock:
            got.append((str(sample.key_expr), sample.payload.to_bytes()))

    sub = pub_z.declare_subscriber(ack_wildcard(producer), on_ack)
    for sid in (a, b):
        bus.wait_matched(pub_z, build_key(sid, "state"))
    for n, sid in enumerate((a, b, a, b), start=1):
        pub_z.put(build_key(sid, "state"), encode(State(session_id=sid, episode=0, step=n,
                                                        state_id=0, actions=[0])),
                  attachment=stamp(producer, n))
        wait_until(lambda: len(got) == n, WAIT, f"ack {n}")  # noqa: B023 - read at once
    with lock:
        acks = list(got)
    for (key, raw), (sid, seq) in zip(acks, [(a, 1), (b, 2), (a, 3), (b, 4)], strict=True):
        assert key == f"lunaa/v1/{sid}/ack/{producer}"
        msg = decode_sample(key, raw)[1]
        assert isinstance(msg, Ack) and (msg.session_id, msg.producer, msg.seqs) == (
            sid, producer, [seq])
        made = json.loads(encode(Ack(session_id=sid, producer=producer, seqs=[seq])))
        sent = json.loads(raw)
        assert list(sent) == list(made)
        assert {**sent, "timestamp_ms": 0} == {**made, "timestamp_ms": 0}
        assert abs(sent["timestamp_ms"] - time.time() * 1000) < 60_000
    with rec.factory() as db:
        repo.set_status(db, session_id=a, status="stopped")
        db.commit()
    pub_z.put(build_key(a, "trust"), encode(Trust(session_id=a, episode=0, trust=[0.5])),
              attachment=stamp(producer, 5))
    wait_until(lambda: len(got) == 5, WAIT, "the stopped session's late ack")
    pub_z.put(build_key(a, "trust"), encode(Trust(session_id=a, episode=1, trust=[0.5])),
              attachment=stamp(producer, 6))
    wait_until(lambda: len(got) == 6, WAIT, "and the next one, on a publisher declared again")
    assert [json.loads(raw)["seqs"] for _, raw in got[4:]] == [[5], [6]]
    assert rec.stats["acks"] == 6 and rec.stats["committed"] == 6
    sub.undeclare()


def test_written_ahead_is_stored_first_and_its_bus_copy_not_again(
        rec: Recorder, pub_z: zenoh.Session, make_session: Make,
        factory: sessionmaker[Session]) -> None:
    """Write-ahead (the study server's own advice and control): ``write_ahead`` commits the
    stamped message and sets its future to the record seq; the copy then put on the bus with
    the same stamp is recognised and neither stored again nor acknowledged; a message of a
    session not in the database is not recorded (the future says so, nothing is put)."""
    from services.common.keys import topic_wildcard
    from services.common.outbox import stamp
    from storage.recorder import NotRecorded

    sid = make_session().id
    acks: list[bytes] = []
    sub = pub_z.declare_subscriber(topic_wildcard("ack"), lambda s: acks.append(
        s.payload.to_bytes()))
    producer = "study_server.server.0000000a"
    advice = Advice(session_id=sid, request_id="r0", action=1, response_time_ms=700.0,
                    server_received_at_ms=1234.5, picture_episode=0, picture_step=3)
    first = rec.write_ahead(advice, producer, 1).result(WAIT)
    with factory() as db:  # committed before anything went on the bus
        rows = repo.list_events(db, session_id=sid)
    assert [(r.seq, r.topic, r.producer, r.producer_seq) for r in rows] == [
        (first, "advice", producer, 1)]
    assert rows[0].payload == advice.model_dump(mode="json", by_alias=True)
    key = build_key(sid, "advice")
    bus.wait_matched(pub_z, key)
    pub_z.put(key, encode(advice), attachment=stamp(producer, 1))  # the bus copy
    # a later stamped message of another producer, so the copy is known to be handled
    pub_z.put(build_key(sid, "state"), encode(State(session_id=sid, episode=0, step=3,
                                                    state_id=3, actions=[0, 1])),
              attachment=stamp("robot_sim.a.00000001", 1))
    wait_until(lambda: rec.stats["own_copies"] == 1 and rec.stats["committed"] == 2, WAIT,
               "the bus copy recognised, the state stored")
    assert rec.flush(WAIT)
    with pytest.raises(NotRecorded):
        rec.write_ahead(Control(session_id="no-such-session", command="stop"), producer,
                        2).result(WAIT)
    sub.undeclare()
    with factory() as db:
        rows = repo.list_events(db, session_id=sid)
    assert [(r.topic, r.producer, r.producer_seq) for r in rows] == [
        ("advice", producer, 1), ("state", "robot_sim.a.00000001", 1)]
    assert rows[0].seq < rows[1].seq
    assert rec.stats["duplicates"] == 0 and rec.rejects.counts == {UNKNOWN_SESSION: 1}
    wait_until(lambda: len(acks) == 1, WAIT, "the state's ack")
    assert producer.encode() not in acks[0]  # no ack of one's own


def test_a_batch_is_one_insert_and_no_update(
        rec: Recorder, pub_z: zenoh.Session, make_session: Make, engine: Engine,
        factory: sessionmaker[Session]) -> None:
    """The writer's round trips per batch: the statuses, one ``executemany`` INSERT for every
    session of the batch, the commit; the seqs are counted, not reserved by an UPDATE of the
    session row per batch (issue 19: that and the ORM's bulk paths were half the server's CPU).

    On SQLite the writer gives its INSERT to the driver itself (no SQLAlchemy execution, so
    no SQLAlchemy event sees it): there the statements are those SQLite itself runs (its
    trace callback, on the connections made from here on, the writer's among them: it opens
    its own at its first batch), where an ``executemany`` shows once per row."""
    a, b = make_session("P01"), make_session("P02")
    statements: list[tuple[str, bool]] = []

    def seen(_conn: Any, _cursor: Any, statement: str, _params: Any, _context: Any,
             executemany: bool) -> None:
        statements.append((statement.split(None, 1)[0].upper(), executemany))

    def traced(sql: str) -> None:
        statements.append((sql.split(None, 1)[0].upper(), False))

    def trace(dbapi_conn: Any, _record: Any) -> None:
        dbapi_conn.set_trace_callback(traced)

    sqlite = engine.dialect.name == "sqlite"
    if sqlite:
        event.listen(engine, "connect", trace)
        engine.dispose()  # the pool's connections: made again, traced
    else:
        event.listen(engine, "before_cursor_execute", seen)
    try:
        bus.wait_matched(pub_z, build_key(a.id, "state"))
        sent_a, sent_b = messages(a.id, 30), messages(b.id, 20)
        sent = sent_a + sent_b
        for m in sent:
            bus.send(pub_z, m)
        wait_until(lambda: rec.received >= len(sent))
        assert rec.flush(WAIT)
    finally:
        if sqlite:
            event.remove(engine, "connect", trace)
        else:
            event.remove(engine, "before_cursor_execute", seen)
    assert rec.stats["committed"] == len(sent)
    verbs = [v for v, _ in statements]
    assert "UPDATE" not in verbs
    batches = rec.stats["batches"]
    if sqlite:  # each row of the executemany traced; BEGIN and COMMIT too
        assert verbs.count("INSERT") == len(sent)
        assert verbs.count("COMMIT") == batches
        assert len(verbs) - len(sent) - 2 * batches <= 2 * batches + 2  # statuses, first seqs
    else:
        inserts = [many for v, many in statements if v == "INSERT"]
        assert 1 <= len(inserts) == batches
        assert len(statements) <= 3 * batches + 2  # statuses, insert (+ first seqs)
    with factory() as db:
        for sid, n in ((a.id, len(sent_a)), (b.id, len(sent_b))):
            assert [e.seq for e in repo.list_events(db, session_id=sid)] == list(range(1, n + 1))
            assert repo.get_session(db, session_id=sid).last_seq == n  # type: ignore[union-attr]


def test_the_bus_copy_of_a_message_written_ahead_here_costs_no_query(
        rec: Recorder, pub_z: zenoh.Session, make_session: Make, engine: Engine) -> None:
    """The recorder remembers what it wrote ahead: the copy heard back on the bus is skipped
    without asking the database whether its stamp is stored (a SELECT per advice and control
    at study load, issue 19); a copy of an earlier process's producer is still checked."""
    from services.common.outbox import stamp

    sid = make_session().id
    producer = "study_server.server.0000000b"
    advice = Advice(session_id=sid, request_id="r0", action=1, response_time_ms=700.0)
    rec.write_ahead(advice, producer, 1).result(WAIT)
    statements: list[str] = []
    event.listen(engine, "before_cursor_execute",
                 lambda _c, _cur, st, *_a: statements.append(st))
    key = build_key(sid, "advice")
    bus.wait_matched(pub_z, key)
    pub_z.put(key, encode(advice), attachment=stamp(producer, 1))  # the bus copy
    wait_until(lambda: rec.stats["own_copies"] == 1, WAIT, "the bus copy recognised")
    assert rec.flush(WAIT)
    assert not [st for st in statements if "producer_seq" in st]
    rec.own_producer("study_server.server.00000001")  # an earlier server's
    pub_z.put(key, encode(advice), attachment=stamp("study_server.server.00000001", 9))
    wait_until(lambda: rec.stats["committed"] == 2, WAIT, "the unknown copy checked, stored")
    assert rec.flush(WAIT)
    assert [st for st in statements if "producer_seq" in st and st.lstrip().startswith("SELECT")]


def test_bus_messages_gather_until_a_write_ahead_or_a_flush(
        router: str, pub_z: zenoh.Session, make_session: Make,
        factory: sessionmaker[Session]) -> None:
    """The bus's messages wait for more (``gather_s``, here longer than the test) before their
    commit; a message written ahead is committed at once, with them, in one transaction and in
    the order received; ``flush`` and ``close`` commit what gathers without waiting."""
    from services.common.outbox import stamp

    sid = make_session().id
    producer = "study_server.server.0000000c"
    with client(router) as zs:
        rec = Recorder(zs, factory, gather_s=60.0)
        try:
            bus.wait_matched(pub_z, build_key(sid, "state"))
            sent = messages(sid, 2)[1:6]  # state, request, advice, action, transition
            for m in sent:
                bus.send(pub_z, m)
            wait_until(lambda: rec.received == len(sent), WAIT, "the bus messages")
            assert rec.stats["batches"] == 0 and rec.stats["pending"] == len(sent)
            advice = Advice(session_id=sid, request_id="r1", action=0, response_time_ms=600.0)
            seq = rec.write_ahead(advice, producer, 1).result(WAIT)  # not after 60 s
            # the future is set before the writer counts its batch (not flush: it would commit
            # the next message at once)
            wait_until(lambda: rec.stats["batches"] == 1, WAIT, "the batch counted")
            assert rec.stats["batches"] == 1 and rec.stats["committed"] == len(sent) + 1
            assert seq == len(sent) + 1
            with factory() as db:
                assert [e.topic for e in repo.list_events(db, session_id=sid)] == [
                    m.topic.value for m in sent] + ["advice"]
            pub_z.put(build_key(sid, "state"), encode(sent[0]),
                      attachment=stamp("robot_sim.a.00000002", 1))
            wait_until(lambda: rec.stats["pending"] == 1, WAIT, "a state gathering")
            assert rec.flush(WAIT) and rec.stats["committed"] == len(sent) + 2
            bus.send(pub_z, sent[1])
            wait_until(lambda: rec.stats["pending"] == 1, WAIT, "a request gathering")
        finally:
            rec.close()
        assert rec.stats["pending"] == 0 and rec.stats["batches"] == 3
    with factory() as db:
        assert len(repo.list_events(db, session_id=sid)) == len(sent) + 3


def test_remote_only_does_not_hear_its_own_sessions_puts(
        router: str, factory: sessionmaker[Session], pub_z: zenoh.Session,
        make_session: Make) -> None:
    """``remote_only`` (the study server's recorder, whose own puts are written ahead): a put on
    the recorder's own Zenoh session, stamped or not, never reaches its callbacks nor its queue;
    the same put from another session is recorded. Without it, its own put is recorded too."""
    from services.common.outbox import stamp

    sid = make_session().id
    key = build_key(sid, "state")
    own = State(session_id=sid, episode=0, step=1, state_id=1, actions=[0, 1])
    other = State(session_id=sid, episode=0, step=2, state_id=2, actions=[0, 1])

    def received(remote_only: bool, own_seq: int) -> tuple[int, int]:
        with client(router) as zs:
            rec = Recorder(zs, factory, remote_only=remote_only)
            heard: list[str] = []
            try:
                rec.on_live(frozenset({"state"}), lambda k, _p, _d: heard.append(k))
                bus.wait_matched(pub_z, key)
                zs.put(key, encode(own), attachment=stamp("robot_sim.a.00000003", own_seq))
                zs.put(key, encode(own))
                pub_z.put(key, encode(other))  # after the own puts, from another session
                wait_until(lambda: rec.received >= 1 and rec.flush(WAIT), WAIT, "the state")
                time.sleep(0.2)  # an own copy delivered late would show now
                assert rec.flush(WAIT)
                return rec.received, len(heard)
            finally:
                rec.close()

    assert received(True, 1) == (1, 1)
    assert received(False, 2) == (3, 3)
    with factory() as db:
        steps = [e.payload["step"] for e in repo.list_events(db, session_id=sid)]
    assert steps == [2, 1, 1, 2]


def test_a_gathering_writer_is_not_woken_by_each_first_bus_message() -> None:
    """The writer's inbox with an idle wait (the recorder's, which gathers): a bus message put
    into an empty inbox wakes no one (at study load each round's first one woke the writer only
    for it to wait again); the writer finds it within the idle wait, and an urgent put (an
    advice written ahead) wakes it at once, with what came before it, in order."""
    from storage.recorder import _Inbox, _Raw

    def raw(i: int) -> _Raw:
        return _Raw(f"k{i}", b"", None, i, float(i), False)

    inbox = _Inbox(100, idle_wait=60.0)
    taken: list[list[Any]] = []
    writer = threading.Thread(target=lambda: taken.append(inbox.take(100, gather_s=60.0)))
    writer.start()
    wait_until(lambda: inbox._waiting, WAIT, "the writer waiting")
    inbox.put(raw(1))
    time.sleep(0.3)
    assert inbox.idle_wakes == 0 and not taken  # not woken
    inbox.put(raw(2), urgent=True)
    writer.join(WAIT)
    assert inbox.idle_wakes == 1 and [r.key for r in taken[0]] == ["k1", "k2"]

    quiet = _Inbox(100, idle_wait=0.2)  # nothing urgent comes: found at its next look
    got: list[list[Any]] = []
    t = threading.Thread(target=lambda: got.append(quiet.take(100, gather_s=0.2)))
    t.start()
    wait_until(lambda: quiet._waiting, WAIT, "the writer waiting")
    began = time.monotonic()
    quiet.put(raw(3))
    t.join(WAIT)
    assert [r.key for r in got[0]] == ["k3"]
    assert 0.15 < time.monotonic() - began < 0.2 + 2.0  # its gathering, not a look more

    eager = _Inbox(100)  # no idle wait (no gathering): every first put wakes the writer
    done: list[list[Any]] = []
    t = threading.Thread(target=lambda: done.append(eager.take(100)))
    t.start()
    wait_until(lambda: eager._waiting, WAIT, "the writer waiting")
    eager.put(raw(4))
    t.join(WAIT)
    assert eager.idle_wakes == 1 and [r.key for r in done[0]] == ["k4"]


def test_live_samples_are_decoded_once_for_the_live_callback_and_the_record(
        rec: Recorder, pub_z: zenoh.Session, make_session: Make,
        factory: sessionmaker[Session]) -> None:
    """``on_live``'s callback gets each live sample with the message the recorder decoded (or
    the error that refuses it); that message is what the record stores (the writer does not
    decode it again), stamp and camera metadata included; a refused one is counted once."""
    from services.common.messages import DecodeError
    from services.common.outbox import stamp

    sid = make_session().id
    heard: list[tuple[str, Any]] = []
    rec.on_live(frozenset({"camera", "advice_request"}),
                lambda k, _p, d: heard.append((k, d)))
    request = AdviceRequest(session_id=sid, request_id="r9", state_id=4, options=[0, 2])
    frame = CameraFrame(session_id=sid, episode=0, step=4, width=2, height=2,
                        image=b"\xff\xd8" + b"j" * 40 + b"\xff\xd9")
    rkey, ckey = build_key(sid, "advice_request"), build_key(sid, "camera")
    bus.wait_matched(pub_z, rkey)
    pub_z.put(ckey, encode(frame), attachment=stamp("robot_sim.a.00000005", 1))
    pub_z.put(rkey, b"{not json", attachment=stamp("learner.a.00000005", 1))
    pub_z.put(rkey, encode(request), attachment=stamp("learner.a.00000005", 2))
    wait_until(lambda: len(heard) == 3 and rec.flush(WAIT), WAIT, "the live samples")
    assert [k for k, _ in heard] == [ckey, rkey, rkey]
    (_, (csk, cmsg)), (_, err), (_, (rsk, rmsg)) = heard
    assert isinstance(err, DecodeError)
    assert (csk.session_id, csk.topic.value, rsk.topic.value) == (sid, "camera", "advice_request")
    assert cmsg == frame and rmsg == request
    assert sum(rec.rejects.counts.values()) == 1  # the bad one, once
    with factory() as db:
        rows = repo.list_events(db, session_id=sid)
        assert [(r.topic, r.producer, r.producer_seq) for r in rows] == [
            ("camera", "robot_sim.a.00000005", 1), ("advice_request", "learner.a.00000005", 2)]
        assert rows[1].payload == request.model_dump(mode="json", by_alias=True)
        assert rows[0].payload["data_len"] == len(frame.image) and rows[0].image is None
