"""Starts over real Zenoh: a session whose first ``state`` reaches the learner before its start.

A start comes from the study server and the robot's first state, which it causes, from
robot_sim: two producers, two links into the router, and Zenoh orders per publisher only, so the
router may hand the learner the state first (found once at 50 tablets: the learner refused that
state as ``unknown_session`` and the session never asked for advice). Here the robot's state is
put on the bus before the start, and the learner (its ``main``, in this process, on a router of
its own) must still ask for advice once the start comes; the same start sent again changes
nothing.

And a session whose first state the learner never got (it was put before the learner
subscribed) gets going when its start is sent again: robot_sim puts the state it waits on again
as it was (the same stamp: the record keeps one state per step), the learner takes it.
"""

from __future__ import annotations

import contextlib
import queue
import threading
from collections.abc import Iterator
from typing import Any

import pytest
import zenoh

from services.common import bus
from services.common.keys import Topic, new_session_id, session_wildcard
from services.common.messages import AdviceRequest, Control, State
from services.common.settings import RobotSimSettings, Settings, ZenohSettings

from .conftest import Lab, wait_until

pytestmark = pytest.mark.integration


@contextlib.contextmanager
def running(main: Any, endpoint: str) -> Iterator[Any]:
    """A service's ``main`` on a thread (robot_sim: logic, camera on), its node while it runs."""
    settings = Settings(zenoh=ZenohSettings(mode="client", connect=[endpoint]),
                        robot_sim=RobotSimSettings(sim="logic", camera=True, camera_width=160,
                                                   camera_height=120, action_pace_s=0))
    stop = threading.Event()
    ready: queue.Queue[Any] = queue.Queue()
    t = threading.Thread(target=main, args=(settings, stop, ready.put), daemon=True)
    t.start()
    try:
        yield ready.get(timeout=30)
    finally:
        stop.set()
        t.join(20)
    assert not t.is_alive()


@pytest.fixture
def learner(endpoint: str, router: zenoh.Session) -> Iterator[Any]:
    from services.learner import node

    with running(node.main, endpoint) as n:
        yield n


def test_a_first_state_before_its_start_is_taken_up(lab: Lab, learner: Any) -> None:
    z = lab.client()
    lab.wait_alive(z, "learner")  # declared after its channel: the channel is routed
    sid = new_session_id("early")
    rec = lab.recorder(z, sid)
    state = State(session_id=sid, episode=0, step=0, state_id=0, actions=[0, 1],
                  state_name="EMPTY/AT-HOME")
    bus.send(z, state)  # as robot_sim would, but before the start
    wait_until(lambda: learner.rejects.total or sid in getattr(learner, "early", ()), 10,
               what="the learner handling the early state")
    lab.control(z, sid, "start", protocol="ex1a", variant="lunaa-bcr", seed=1)
    [request] = rec.wait(lambda r: r.of(Topic.ADVICE_REQUEST), 10, "its advice request")
    assert isinstance(request, AdviceRequest) and request.state_id == 0
    assert learner.early_taken_up == 1 and learner.rejects.total == 0
    # the same start again (a re-sent one): the session and its open request stay
    session = learner.sessions[sid]
    bus.send(z, Control(session_id=sid, command="start", protocol="ex1a", variant="lunaa-bcr",
                        seed=1))
    wait_until(lambda: learner.duplicate_starts == 1, 10, what="the duplicate start ignored")
    with learner.lock:
        assert learner.sessions[sid] is session
        assert session.pending is not None and session.pending.request == request
    assert len(rec.of(Topic.ADVICE_REQUEST)) == 1
    lab.control(z, sid, "stop")
    wait_until(lambda: sid not in learner.sessions, 10, what="the session stopped")
    with learner.lock:
        assert not learner.early and not learner._started_by


def test_a_start_sent_again_gets_a_lost_first_state_to_the_learner(lab: Lab, endpoint: str,
                                                                    router: zenoh.Session
                                                                    ) -> None:
    from services.learner import node as learner_node
    from services.robot_sim import node as robot_node

    z = lab.client()
    sid = new_session_id("lost")
    taps: list[tuple[str, bytes | None]] = []  # (topic, stamp) of each message, as on the bus
    tap = z.declare_subscriber(session_wildcard(sid), lambda smp: taps.append((
        str(smp.key_expr).rsplit("/", 1)[1],
        None if smp.attachment is None else smp.attachment.to_bytes())))
    start = Control(session_id=sid, command="start", protocol="ex1a", variant="lunaa-bcr",
                    seed=1)
    with running(robot_node.main, endpoint) as robot:
        lab.wait_alive(z, "robot_sim")
        bus.send(z, start)  # no learner yet: the robot's first state reaches none
        wait_until(lambda: any(t == "state" for t, _ in taps), 10, what="the first state")
        with running(learner_node.main, endpoint) as learner:
            lab.wait_alive(z, "learner")
            assert sid not in learner.sessions
            bus.send(z, start)  # sent again, as for a session that did not get going
            wait_until(lambda: "advice_request" in [t for t, _ in taps], 10,
                       what="the session's advice request")
            with learner.lock:
                assert learner.sessions[sid].last_state is not None
            assert robot.duplicate_starts == 1
            states = [st for t, st in taps if t == "state"]
            assert len(states) == 2 and states[0] == states[1] is not None  # one stamp
            bus.send(z, Control(session_id=sid, command="stop"))
            wait_until(lambda: sid not in learner.sessions and sid not in robot.sessions, 10,
                       what="the session stopped")
    tap.undeclare()
