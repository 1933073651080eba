"""Real zenoh on loopback (multicast scouting off): publish/subscribe, liveliness, queries."""

from __future__ import annotations

import json
import threading

import pytest
import zenoh

from services.common import bus
from services.common import messages as m
from services.common.keys import Topic, build_key, liveliness_wildcard, topic_wildcard
from services.common.polling import wait_until
from services.common.settings import ZenohSettings

pytestmark = [pytest.mark.integration, pytest.mark.timeout(60)]

S = "s-bus"


def _peers():
    ep = bus.free_tcp_endpoint()
    a = bus.open_session(ZenohSettings(mode="peer", listen=[ep], connect=[]))
    b = bus.open_session(ZenohSettings(mode="peer", connect=[ep]))
    return a, b


@pytest.fixture
def peers():
    a, b = _peers()
    yield a, b
    b.close()
    a.close()


class Inbox:
    def __init__(self) -> None:
        self.items: list[tuple] = []
        self.lock = threading.Lock()

    def __call__(self, sk, msg) -> None:
        with self.lock:
            self.items.append((sk, msg))


def _publish_until_received(pub_session, key, msg, inbox, n=1):
    # A subscription needs a moment to propagate to the other peer: re-send until it arrives.
    return wait_until(lambda: (bus.publish(pub_session, key, msg), len(inbox.items) >= n)[1])


def test_publish_subscribe_between_two_peers(peers):
    a, b = peers
    inbox, rejects = Inbox(), bus.RejectCounter("test")
    sub = bus.subscribe(b, topic_wildcard("advice"), inbox, rejects)
    advice = m.Advice(session_id=S, request_id="r1", action=3, response_time_ms=1500.0)
    assert _publish_until_received(a, build_key(S, "advice"), advice, inbox)
    sk, got = inbox.items[0]
    assert sk == (S, "advice") and got == advice
    assert rejects.total == 0
    sub.undeclare()


def test_qos_table_reaches_the_wire(peers):
    a, b = peers
    seen: dict[str, zenoh.CongestionControl] = {}
    b.declare_subscriber(f"lunaa/v1/{S}/*",
                         lambda s: seen.setdefault(str(s.key_expr).rsplit("/", 1)[1],
                                                   s.congestion_control))
    action = m.Action(session_id=S, state_id=0, action=1, source="policy")
    frame = m.CameraFrame(session_id=S, episode=0, step=0, width=1, height=1, image=b"")
    face = m.FaceAUs(session_id=S, frame=0, capture_ms=1.0, confidence=1.0, success=True,
                     intensities={"AU01": 0.0})

    def all_seen():
        for msg in (action, frame, face):
            bus.send(a, msg)
        return {"action", "camera", "face_aus"} <= set(seen)

    assert wait_until(all_seen)
    assert seen["action"] == zenoh.CongestionControl.BLOCK
    assert seen["camera"] == zenoh.CongestionControl.BLOCK  # a participant decides on it
    assert seen["face_aus"] == zenoh.CongestionControl.DROP
    assert not bus.qos_for(build_key(S, "camera"), reliable=False).reliable
    assert bus.TOPIC_QOS[Topic.CAMERA].priority == bus.TOPIC_QOS[Topic.STATE].priority


def test_acks_travel_below_the_decisions_lane_and_may_be_batched(peers):
    """The recorder acks every commit (at study load about one ack per message a service
    sends, each on its producer's own key): acks must not take the decisions' lane or wake a
    service express in the middle of an advice's round (issue 19)."""
    a, b = peers
    seen: dict[str, tuple[zenoh.Priority, bool]] = {}
    b.declare_subscriber(f"lunaa/v1/{S}/**",
                         lambda s: seen.setdefault(str(s.key_expr).split("/")[3],
                                                   (s.priority, s.express)))
    action = m.Action(session_id=S, state_id=0, action=1, source="policy")
    ack = m.Ack(session_id=S, producer="learner.default.00000000", seqs=[1, 2])

    def both_seen():
        for msg in (action, ack):
            bus.send(a, msg)
        return {"action", "ack"} <= set(seen)

    assert wait_until(both_seen)
    assert seen["action"] == (zenoh.Priority.INTERACTIVE_HIGH, True)
    assert seen["ack"] == (zenoh.Priority.DATA, False)


def test_publishers_cache_sends_with_declared_publishers(peers):
    a, b = peers
    inbox = Inbox()
    bus.subscribe(b, f"lunaa/v1/{S}/**", inbox, bus.RejectCounter("test"))
    pubs = bus.Publishers(a)
    t = m.Transition(session_id=S, episode=0, step=1, state_id=1, action=1, reward=10.0,
                     next_state_id=0, done=True)
    assert wait_until(lambda: (pubs.send(t), len(inbox.items) >= 1)[1])
    assert inbox.items[0][1] == t
    pubs.forget(S)
    assert pubs._pubs == {}


def test_prepare_declares_a_sessions_publishers_once_before_its_first_send(peers):
    a, b = peers
    inbox = Inbox()
    bus.subscribe(b, f"lunaa/v1/{S}/**", inbox, bus.RejectCounter("test"))
    pubs = bus.Publishers(a)
    pubs.prepare(S, ("transition", "action"), batch=True)
    pubs.prepare(S, ("transition",), batch=True)  # declared already: nothing more
    assert pubs.declared == 2
    assert set(pubs._pubs) == {(build_key(S, "transition"), True), (build_key(S, "action"), True)}
    t = m.Transition(session_id=S, episode=0, step=1, state_id=1, action=1, reward=10.0,
                     next_state_id=0, done=True)
    assert wait_until(lambda: (pubs.send(t, batch=True), len(inbox.items) >= 1)[1])
    assert inbox.items[0][1] == t and pubs.declared == 2  # sent on the prepared publisher
    pubs.send(t)  # express: another publisher, declared at its first send as before
    assert pubs.declared == 3
    pubs.forget(S)
    assert pubs._pubs == {}


def test_prepare_later_declares_at_declare_prepared_and_not_for_a_forgotten_session(peers):
    a, _ = peers
    pubs = bus.Publishers(a)
    pubs.prepare_later(S, ("action",))
    pubs.prepare_later("s-gone", ("action", "transition"), batch=True)
    assert pubs.declared == 0 and pubs._pubs == {}  # nothing yet
    pubs.forget("s-gone")  # stopped before its declares: none made for it
    pubs.prepare(S, ("action",))  # declared meanwhile (e.g. by a send): not twice
    assert pubs.declare_prepared() == 0 and pubs.declared == 1
    pubs.prepare_later(S, ("transition",), batch=True)
    assert pubs.declare_prepared() == 1 and pubs.declare_prepared() == 0
    assert set(pubs._pubs) == {(build_key(S, "action"), False),
                               (build_key(S, "transition"), True)}
    pubs.forget(S)
    assert pubs._pubs == {} and pubs._of_session == {}


def test_publish_refuses_a_message_on_another_key(peers):
    a, _ = peers
    advice = m.Advice(session_id=S, request_id="r1", action=3, response_time_ms=1.0)
    with pytest.raises(ValueError, match="does not belong"):
        bus.publish(a, build_key(S, "action"), advice)
    with pytest.raises(ValueError, match="does not belong"):
        bus.publish(a, build_key("other", "advice"), advice)


def test_malformed_payloads_are_counted_not_raised(peers):
    a, b = peers
    inbox, rejects = Inbox(), bus.RejectCounter("test", log_first=2)

    def boom(sk, msg):
        raise RuntimeError("handler bug")

    bus.subscribe(b, topic_wildcard("advice"), inbox, rejects)
    bus.subscribe(b, topic_wildcard("control"), boom, rejects)
    good = m.encode(m.Advice(session_id=S, request_id="r", action=0, response_time_ms=1))

    def all_rejected():
        a.put(build_key(S, "advice"), b"not json")
        a.put(build_key(S, "advice"), good.replace(b'"schema_version":1', b'"schema_version":9'))
        a.put(build_key("other", "advice"), good)
        a.put(build_key(S, "control"), m.encode(m.Control(session_id=S, command="stop")))
        counts = rejects.counts
        return all(counts.get(r, 0) >= 1 for r in
                   ("not_json", "schema_version", "session_mismatch", "handler_error"))

    assert wait_until(all_rejected)
    assert inbox.items == []
    assert rejects["not_json"] >= 1 and rejects.total >= 4


def test_liveliness_token_appears_and_disappears(peers):
    a, b = peers
    events: list[tuple[str, str]] = []
    b.liveliness().declare_subscriber(liveliness_wildcard(),
                                      lambda s: events.append((str(s.kind), str(s.key_expr))))
    token = bus.declare_token(a, "learner", "test-1")
    key = "lunaa/v1/services/learner/test-1"
    assert wait_until(lambda: bus.alive(b, liveliness_wildcard("learner")) == [key])
    token.undeclare()
    assert wait_until(lambda: bus.alive(b, liveliness_wildcard()) == [])
    assert wait_until(lambda: len(events) >= 2)
    assert [k for _, k in events[:2]] == [key, key]
    assert "PUT" in events[0][0] and "DELETE" in events[1][0]


def test_tables_query_gets_a_reply(peers):
    a, b = peers
    rejects = bus.RejectCounter("learner")

    def tables(q: zenoh.Query) -> None:
        sk = bus.decode_query_key(q)
        bus.answer(q, m.TablesReply(session_id=sk.session_id, episode=4, q=[[1.0, 2.0]],
                                    h=[[0.0, 0.1]], trust=[0.5], variant="lunaa-cr"))

    bus.declare_queryable(a, topic_wildcard("tables"), tables, rejects)
    replies: list[m.Message] = []
    assert wait_until(lambda: bool(replies.extend(bus.query(b, build_key(S, "tables"),
                                                       timeout_s=1.0)) or replies))
    reply = replies[0]
    assert isinstance(reply, m.TablesReply) and reply.session_id == S and reply.q == [[1.0, 2.0]]
    # A wildcard query, or one on a key that is no session key, cannot be answered for one
    # session: refused as bad_key (an error reply, counted), the queryable survives.
    assert bus.query(b, topic_wildcard("tables"), timeout_s=0.5) == []
    assert bus.query(b, "lunaa/v1/services/tables", timeout_s=0.5) == []
    assert wait_until(lambda: rejects["bad_key"] >= 2)
    assert rejects["handler_error"] == 0
    assert bus.query(b, build_key(S, "tables"), timeout_s=1.0)


def test_clients_talk_through_an_embedded_router():
    ep = bus.free_tcp_endpoint()
    router = bus.open_router(ep)
    try:
        a = bus.open_session(ZenohSettings(mode="client", connect=[ep]))
        b = bus.open_session(ZenohSettings(mode="client", connect=[ep]))
        inbox = Inbox()
        bus.subscribe(b, topic_wildcard("state"), inbox, bus.RejectCounter("test"))
        st = m.State(session_id=S, episode=0, step=0, state_id=0, actions=[0])
        assert _publish_until_received(a, build_key(S, "state"), st, inbox)
        a.close()
        b.close()
    finally:
        router.close()


def test_client_without_router_fails_with_a_clear_error():
    ep = bus.free_tcp_endpoint()
    with pytest.raises(ConnectionError, match="cannot open a zenoh client session"):
        bus.open_session(ZenohSettings(mode="client", connect=[ep], open_timeout_s=0.3))


def test_router_on_a_busy_port_fails_with_a_clear_error():
    ep = bus.free_tcp_endpoint()
    router = bus.open_router(ep)
    try:
        with pytest.raises(ConnectionError, match="router"):
            bus.open_router(ep)
    finally:
        router.close()


def test_zenoh_config_applies_settings(tmp_path):
    conf_file = tmp_path / "z.json5"
    conf_file.write_text('{ metadata: { name: "lab-7" }, mode: "peer" }')
    conf = bus.zenoh_config(ZenohSettings(mode="client", connect=["tcp/10.1.2.3:7447"],
                                          multicast_scouting=False, config_file=conf_file))
    assert conf.get_json("mode") == '"client"'
    assert "10.1.2.3" in conf.get_json("connect/endpoints")
    assert conf.get_json("scouting/multicast/enabled") == "false"
    assert "lab-7" in conf.get_json("metadata")


def test_query_error_replies_are_counted(peers):
    a, b = peers
    a.declare_queryable(topic_wildcard("tables"),
                        lambda q: q.reply_err(f"no learner session for {q.key_expr}".encode()))
    rejects = bus.RejectCounter("dashboard")
    assert wait_until(lambda: (bus.query(b, build_key(S, "tables"), timeout_s=0.5, rejects=rejects),
                          rejects["reply_error"] >= 1)[1])


def test_a_config_files_connect_wins_over_the_default_but_not_over_an_explicit_one(tmp_path):
    """``--zenoh-config learner.json5`` alone reaches the router the file names (the default
    loopback endpoint does not replace it); an explicit ``--connect`` still does."""
    from services.common.settings import DEFAULT_ROUTER_ENDPOINT

    conf_file = tmp_path / "z.json5"
    conf_file.write_text('{ mode: "client", connect: { endpoints: ["tls/lab-router:7447"] } }')
    default = bus.zenoh_config(ZenohSettings(config_file=conf_file))
    assert ZenohSettings().connect == [DEFAULT_ROUTER_ENDPOINT]
    assert json.loads(default.get_json("connect/endpoints")) == ["tls/lab-router:7447"]
    explicit = bus.zenoh_config(ZenohSettings(connect=["tls/10.0.0.9:7447"],
                                              config_file=conf_file))
    assert json.loads(explicit.get_json("connect/endpoints")) == ["tls/10.0.0.9:7447"]
    no_file = bus.zenoh_config(ZenohSettings())
    assert json.loads(no_file.get_json("connect/endpoints")) == [DEFAULT_ROUTER_ENDPOINT]
