"""The outbox of a service (services/common/outbox.py) over real Zenoh on loopback: stamps,
what is kept until acknowledged, the resend for recorders only, bad acks counted."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from typing import Any

import pytest
import zenoh

from services.common import bus
from services.common.keys import Topic, build_ack_key, build_key, topic_wildcard
from services.common.messages import Ack, Certainty, State, decode_sample, encode
from services.common.outbox import Outbox, parse_stamp, stamp
from services.common.polling import wait_until
from services.common.settings import ZenohSettings

pytestmark = [pytest.mark.integration, pytest.mark.timeout(60)]
S = "s-outbox"


def client(ep: str) -> zenoh.Session:
    return bus.open_session(ZenohSettings(mode="client", connect=[ep], multicast_scouting=False))


@pytest.fixture
def zs(router: str) -> Iterator[tuple[zenoh.Session, zenoh.Session]]:
    with client(router) as a, client(router) as b:
        yield a, b


class Tap:
    """Every sample on a key expression: (key, stamp, message)."""

    def __init__(self, z: zenoh.Session, key_expr: str) -> None:
        self.got: list[tuple[str, Any, Any]] = []
        self.lock = threading.Lock()
        self.sub = z.declare_subscriber(key_expr, self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        with self.lock:
            self.got.append((key, parse_stamp(sample.attachment),
                             decode_sample(key.replace("/resend", ""), sample.payload)[1]))

    def items(self) -> list[tuple[str, Any, Any]]:
        with self.lock:
            return list(self.got)


def state(step: int) -> State:
    return State(session_id=S, episode=0, step=step, state_id=0, actions=[0, 1])


def test_stamps_parse_back_and_bad_ones_are_none() -> None:
    assert parse_stamp(stamp("learner.a.1f", 7)) == ("learner.a.1f", 7)
    for bad in (None, b"", b"x", b"p 0", b"p -1", b"p x", b"a b c", b"\xff 1"):
        assert parse_stamp(bad) is None, bad


def settled(box: Outbox, pending: int) -> bool:
    """Take the acks queued (a service's worker does after its input and at every wake of its
    deadline thread) and tell whether ``pending`` messages of the session wait."""
    box.drain_acks()
    return box.pending(S) == pending


def test_kept_until_acknowledged_and_resent_to_recorders_only(
        zs: tuple[zenoh.Session, zenoh.Session]) -> None:
    a, b = zs
    acked: list[str] = []
    box = Outbox(a, "learner", "t1", on_acked=acked.append)
    box.listen()
    live = Tap(b, topic_wildcard(Topic.STATE))
    resent = Tap(b, "lunaa/v1/resend/**")
    bus.wait_matched(a, build_key(S, Topic.STATE))
    box.send(state(0))  # not kept: the session was not marked
    box.keep(S)
    box.send(state(1))
    box.send(state(2))
    wait_until(lambda: len(live.items()) == 3, 10, "three states")
    stamps = [st for _, st, _ in live.items()]
    assert [s[1] for s in stamps] == [1, 2, 3] and {s[0] for s in stamps} == {box.producer}
    assert box.pending(S) == 2
    bus.wait_matched(a, "lunaa/v1/resend/" + S + "/state")
    assert box.resend() == 2
    wait_until(lambda: len(resent.items()) == 2, 10, "the resent copies")
    assert [(k, st[1], m.step) for k, st, m in resent.items()] == [
        ("lunaa/v1/resend/s-outbox/state", 2, 1), ("lunaa/v1/resend/s-outbox/state", 3, 2)]
    assert len(live.items()) == 3  # a copy never reaches the live topic's subscribers
    # another producer's acks go on its own key: this outbox does not even hear them; one on
    # this producer's key that names another is refused (counted); its own frees what it names
    bus.wait_matched(b, build_ack_key(S, box.producer))
    bus.send(b, Ack(session_id=S, producer="robot_sim.x.00000000", seqs=[2, 3]))
    b.put(build_ack_key(S, box.producer),
          encode(Ack(session_id=S, producer="robot_sim.x.00000000", seqs=[2, 3])))
    wait_until(lambda: settled(box, 2) and box.rejects["producer_mismatch"] == 1, 10,
               "the misaddressed ack counted")
    assert box.pending(S) == 2 and acked == []
    bus.send(b, Ack(session_id=S, producer=box.producer, seqs=[2]))
    wait_until(lambda: settled(box, 1), 10, "seq 2 freed")
    assert acked == [S]  # on the draining thread, once the ack freed some of the session's
    bus.send(b, Ack(session_id=S, producer=box.producer, seqs=[3, 99]))
    wait_until(lambda: settled(box, 0), 10, "seq 3 freed")
    assert acked == [S, S]
    assert box.drain_acks() == 0  # nothing queued: never waits
    box.forget(S)
    box.send(state(3))  # forgotten: sent, not kept
    assert box.pending(S) == 0
    box.undeclare()


def test_only_the_kept_topics_are_kept_and_a_bad_ack_is_counted(
        zs: tuple[zenoh.Session, zenoh.Session]) -> None:
    a, b = zs
    box = Outbox(a, "cue_fusion", "t2", keep_topics=frozenset({Topic.CERTAINTY.value}))
    box.listen()
    box.keep(S)
    box.send(state(0))
    box.send(Certainty(session_id=S, request_id="r1", b_i=0.5, rt=0.5, pool="rt_only",
                       response_time_ms=100.0))
    assert box.pending(S) == 1
    bus.wait_matched(b, build_ack_key(S, box.producer))
    b.put(build_ack_key(S, box.producer), b"{not json")
    wait_until(lambda: settled(box, 1) and box.rejects.total >= 1, 10, "the bad ack counted")
    assert box.pending(S) == 1
    box.undeclare()
    assert box.drain_acks() == 0  # undeclared: nothing more is heard
