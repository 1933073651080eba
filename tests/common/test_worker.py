"""The services' receive / deadline loop over real Zenoh on loopback (no mocked bus)."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

import pytest
import zenoh

from services.common import bus
from services.common import messages as m
from services.common.keys import SessionKey, Topic, build_key
from services.common.polling import wait_until
from services.common.settings import ZenohSettings
from services.common.worker import Inbox, Worker

pytestmark = [pytest.mark.integration, pytest.mark.timeout(60)]


class RecordingNode:
    """A node that records what it is given; ``slow_s`` makes each message take a while."""

    def __init__(self, slow_s: float = 0.0) -> None:
        self.rejects = bus.RejectCounter("test-worker")
        self.lock = threading.RLock()
        self.seen: list[tuple[SessionKey, m.Message, bool]] = []
        self.slow_s = slow_s
        self.deadline_ms: float | None = None
        self.fired: list[float] = []

    def process(self, key: SessionKey, msg: m.Message, more: bool) -> float | None:
        self.seen.append((key, msg, more))
        if isinstance(msg, m.Advice) and msg.action == 99:
            raise m.Rejected("action_not_offered", "99 is never offered")
        if isinstance(msg, m.Advice) and msg.action == 98:
            raise RuntimeError("a bug in the node")
        if isinstance(msg, m.Advice) and msg.response_time_ms == 777:
            self.deadline_ms = m.now_ms() + 30.0  # fire in 30 ms
            return self.deadline_ms
        if self.slow_s:
            time.sleep(self.slow_s)
        return None

    def tick(self, now: float) -> float | None:
        if self.deadline_ms is not None and now >= self.deadline_ms:
            self.fired.append(now - self.deadline_ms)
            self.deadline_ms = None
        return self.deadline_ms


@pytest.fixture
def sessions(router: str) -> Iterator[tuple[zenoh.Session, zenoh.Session]]:
    a = bus.open_session(ZenohSettings(mode="client", connect=[router]))
    b = bus.open_session(ZenohSettings(mode="client", connect=[router]))
    yield a, b
    b.close()
    a.close()


def _advice(sid: str, action: int = 1, rt: float = 500.0) -> m.Advice:
    return m.Advice(session_id=sid, request_id="r1", action=action, response_time_ms=rt)


@contextmanager
def _running(z: zenoh.Session, node: RecordingNode, topics=(Topic.ADVICE, Topic.CONTROL),
             **kw) -> Iterator[Worker]:
    """A worker serving ``node`` on a thread; leaving the block stops it (and checks it did)."""
    worker = Worker(z, node, topics, name="test", **kw)
    stop = threading.Event()
    t = threading.Thread(target=worker.run, args=(stop,), daemon=True)
    t.start()
    try:
        yield worker
    finally:
        stop.set()
        t.join(5)
    assert not t.is_alive(), "stop must end the worker"


def _wait_routed(pub: zenoh.Session, node: RecordingNode, sid: str) -> None:
    """Send a probe until the subscription has reached the router (declarations propagate)."""
    wait_until(lambda: (bus.send(pub, _advice(sid, action=7)),
                        any(k.session_id == sid for k, _, _ in node.seen))[1], 10,
               "the worker's subscription to be routed", interval=0.05)
    # one publisher's samples arrive in order: once a last marker is in, every probe is
    bus.send(pub, _advice(sid, action=6))
    wait_until(lambda: any(getattr(msg, "action", None) == 6 for _, msg, _ in node.seen), 10,
               "the last probe")
    node.seen.clear()


def test_inbox_get_poll_and_close_ends_a_waiting_get(sessions) -> None:
    a, b = sessions
    inbox = Inbox(b, "lunaa/v1/*/advice")
    wait_until(lambda: (bus.send(a, _advice("s-in")), inbox.poll() is not None)[1], 10,
               "a first sample", interval=0.05)
    bus.send(a, _advice("s-in", action=6))  # a marker: in order behind every probe
    def marker_taken() -> bool:
        sample = inbox.poll()
        return sample is not None and getattr(
            m.decode_sample(str(sample.key_expr), sample.payload)[1], "action", None) == 6
    wait_until(marker_taken, 10, "the marker")
    assert inbox.poll() is None
    got: list[object] = []
    t = threading.Thread(target=lambda: got.append(inbox.get()))
    t.start()
    time.sleep(0.1)
    inbox.close()
    t.join(2)
    assert not t.is_alive() and got == [None]
    assert inbox.poll() is None  # closed: nothing, no error
    inbox.close()  # twice is harmless


def test_worker_takes_its_topics_skips_others_and_rejects_bad_input(sessions) -> None:
    a, b = sessions
    node = RecordingNode()
    with _running(b, node):
        _wait_routed(a, node, "s-w")
        bus.send(a, m.Control(session_id="s-w", command="pause"))
        bus.send(a, m.Certainty(session_id="s-w", request_id="r1", b_i=0.5, rt=0.5,
                                pool="rt_only", response_time_ms=1.0))  # not our topic
        a.put(build_key("s-w", Topic.ADVICE), b"{not json")
        a.put(build_key("s-w", Topic.ADVICE), b'{"schema_version": 2, "session_id": "s-w"}')
        bus.send(a, _advice("s-w", action=99))  # the node rejects it
        bus.send(a, _advice("s-w", action=98))  # the node fails on it
        bus.send(a, _advice("s-w", action=2))  # and still takes the next one
        wait_until(lambda: any(getattr(msg, "action", None) == 2 for _, msg, _ in node.seen),
                   10, "the last advice")
        topics = [k.topic for k, _, _ in node.seen]
        assert Topic.CERTAINTY not in topics
        assert topics == [Topic.CONTROL, Topic.ADVICE, Topic.ADVICE, Topic.ADVICE]
        assert node.rejects["not_json"] == 1
        assert node.rejects["schema_version"] == 1
        assert node.rejects["action_not_offered"] == 1
        assert node.rejects["handler_error"] == 1


def test_inline_takes_its_topics_in_order_unbatched_and_stops(sessions) -> None:
    """``inline``: one subscriber handled by callback, so one publisher's samples keep their
    order, other topics of its key expression are skipped, bad input is rejected, nothing is
    batched, and ``stop`` still ends ``run``."""
    a, b = sessions
    node = RecordingNode()
    with _running(b, node, key_expr="lunaa/v1/*/*", inline=True) as worker:
        assert worker.inbox is None
        _wait_routed(a, node, "s-in")
        a.put(build_key("s-in", Topic.ADVICE), b"{not json")
        bus.send(a, m.Certainty(session_id="s-in", request_id="r1", b_i=0.5, rt=0.5,
                                pool="rt_only", response_time_ms=1.0))  # not one of its topics
        for i in range(30):
            bus.send(a, _advice("s-in", action=i % 5) if i % 3 else
                     m.Control(session_id="s-in", command="pause" if i % 2 else "resume"))
        wait_until(lambda: len(node.seen) >= 30, 10, "the burst")
        got = [(k.topic, getattr(msg, "action", None) if k.topic == Topic.ADVICE
                else msg.command) for k, msg, _ in node.seen]
        assert got == [(Topic.ADVICE, i % 5) if i % 3 else
                       (Topic.CONTROL, "pause" if i % 2 else "resume") for i in range(30)]
        assert not any(more for _, _, more in node.seen)
        assert node.rejects["not_json"] == 1


def test_more_is_set_while_input_is_queued(sessions) -> None:
    a, b = sessions
    node = RecordingNode()
    with _running(b, node):
        _wait_routed(a, node, "s-more")
        node.slow_s = 0.02  # the burst below queues up behind the first message
        for i in range(20):
            bus.send(a, _advice("s-more", action=i % 5))
        wait_until(lambda: len(node.seen) >= 20, 10, "the burst")
        flags = [more for _, _, more in node.seen]
        assert flags[-1] is False, "the last of a burst goes express"
        assert sum(flags) >= 15, f"a queued burst is batched: {flags}"
        node.slow_s = 0.0
        node.seen.clear()
        bus.send(a, _advice("s-more", action=3))
        wait_until(lambda: node.seen, 5, "a lone message")
        assert node.seen[0][2] is False, "a message with nothing behind it goes express"


def test_a_deadline_set_while_processing_wakes_the_deadline_thread(sessions) -> None:
    """With an hour-long idle sleep, only the worker waking the deadline thread can fire a
    30 ms deadline before the test's timeout: no clock is read, only the order of events."""
    a, b = sessions
    node = RecordingNode()
    stop = threading.Event()
    worker = Worker(b, node, (Topic.ADVICE,), name="test", idle_wait_s=3600.0)
    t = threading.Thread(target=worker.run, args=(stop,), daemon=True)
    t.start()
    try:
        _wait_routed(a, node, "s-dl")
        for i in range(5):
            bus.send(a, _advice("s-dl", rt=777.0))  # sets a deadline 30 ms ahead
            wait_until(lambda n=i: len(node.fired) > n, 60, "the deadline, woken by the worker")
    finally:
        stop.set()
        bus.send(a, _advice("s-dl", rt=777.0))  # one more wake: the thread then sees stop
        t.join(30)
    assert not t.is_alive(), "stop is noticed at the next wake"
    assert len(node.fired) >= 5


def test_side_topics_arrive_by_callback_and_bad_ones_are_rejected(sessions) -> None:
    a, b = sessions
    node = RecordingNode()
    with _running(b, node, topics=(Topic.ADVICE,), side_topics=(Topic.CONTROL,)):
        _wait_routed(a, node, "s-side")
        wait_until(lambda: (bus.send(a, m.Control(session_id="s-side", command="pause")),
                            any(k.topic == Topic.CONTROL for k, _, _ in node.seen))[1], 10,
                   "a control by the side subscriber", interval=0.05)
        a.put(build_key("s-side", Topic.CONTROL), b"[]")
        wait_until(lambda: node.rejects["not_object"] >= 1, 5, "the bad control rejected")


@pytest.mark.parametrize("inline", [False, True])
def test_drain_runs_after_the_input_and_at_each_wake_of_the_deadline_thread(
        sessions, inline: bool) -> None:
    """``drain`` (a service's outbox taking its queued acks) runs on the thread that handled
    the input once nothing more is queued, and on the deadline thread at each of its wakes, so
    acks are taken at least every ``idle_wait_s`` when no input comes."""
    a, b = sessions
    node = RecordingNode()
    calls: list[tuple[str, int]] = []

    def drain() -> None:
        calls.append((threading.current_thread().name, len(node.seen)))

    kw = {"key_expr": "lunaa/v1/*/*", "inline": True} if inline else {}
    with _running(b, node, idle_wait_s=0.2, drain=drain, **kw):
        _wait_routed(a, node, "s-drain")
        bus.send(a, _advice("s-drain", action=3))
        wait_until(lambda: any(n == 1 and not name.endswith("-deadlines")
                               for name, n in calls), 10,
                   "a drain by the thread that handled the advice, after it")
        wait_until(lambda: sum(name == "test-deadlines" for name, _ in calls) >= 3, 10,
                   "drains by the idle deadline thread")
