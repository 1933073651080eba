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
from services.common.messages import Advice, AdviceRequest, Control, State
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


def test_a_start_declares_what_the_first_round_sends(lab: Lab, endpoint: str,
                                                     router: zenoh.Session) -> None:
    """After a session's start each service declares the publishers of what the session's
    first round sends (learner: advice_request, action; robot_sim: transition; cue_fusion:
    certainty) once its worker is idle, so that a first round declares no key (200 sessions
    started at once have their first rounds at once, and each fresh key cost every service
    there); a stop undeclares them with the others."""
    from services.cue_fusion import node as cue_node
    from services.learner import node as learner_node
    from services.robot_sim import node as robot_node

    z = lab.client()
    sid = new_session_id("prep")
    rec = lab.recorder(z, sid)
    with running(robot_node.main, endpoint) as robot, \
            running(learner_node.main, endpoint) as learner, \
            running(cue_node.main, endpoint) as cue:
        nodes = {"learner": learner, "robot_sim": robot, "cue_fusion": cue}
        lab.wait_alive(z, *nodes)

        def keys(node: Any) -> set[str]:
            """The session's topics this node has a publisher of."""
            with node.pubs.pubs._lock:
                return {k.rsplit("/", 1)[1] for k, _ in node.pubs.pubs._pubs
                        if k.startswith(f"lunaa/v1/{sid}/")}

        lab.control(z, sid, "start", protocol="ex1a", variant="lunaa-bcr", seed=1)
        [request] = rec.wait(lambda r: r.of(Topic.ADVICE_REQUEST), 10, "its advice request")
        declared = {"learner": {"advice_request", "action"},
                    "robot_sim": {"camera", "state", "transition"}, "cue_fusion": {"certainty"}}
        # declared once each worker has handled the input queued (Outbox.when_idle)
        wait_until(lambda: {name: keys(n) for name, n in nodes.items()} == declared, 10,
                   what="the first round's publishers declared")
        bus.send(z, Advice(session_id=sid, request_id=request.request_id,
                           action=request.options[0], response_time_ms=900.0))
        rec.wait(lambda r: len(r.of(Topic.ADVICE_REQUEST)) >= 2, 10, "the next request")
        assert [c.request_id for c in rec.of(Topic.CERTAINTY)] == [request.request_id]
        assert len(rec.of(Topic.ACTION)) == 1 and len(rec.of(Topic.TRANSITION)) == 1
        assert {name: keys(n) for name, n in nodes.items()} == declared  # none declared now
        lab.control(z, sid, "stop")
        wait_until(lambda: not any(keys(n) for n in nodes.values()), 10,
                   what="the session's publishers undeclared")
