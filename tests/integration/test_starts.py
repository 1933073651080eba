"""Starts over real Zenoh: a session whose first ``state`` reaches the learner before its start.

A start comes from the study server and the robot's first state, which it causes, from
robot_sim: two producers, two links into the router, and Zenoh orders per publisher only, so the
router may hand the learner the state first (found once at 50 tablets: the learner refused that
state as ``unknown_session`` and the session never asked for advice). Here the robot's state is
put on the bus before the start, and the learner (its ``main``, in this process, on a router of
its own) must still ask for advice once the start comes; the same start sent again changes
nothing.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Iterator
from typing import Any

import pytest
import zenoh

from services.common import bus
from services.common.keys import Topic, new_session_id
from services.common.messages import AdviceRequest, Control, State
from services.common.settings import Settings, ZenohSettings

from .conftest import Lab, wait_until

pytestmark = pytest.mark.integration


@pytest.fixture
def learner(endpoint: str, router: zenoh.Session) -> Iterator[Any]:
    from services.learner import node

    settings = Settings(zenoh=ZenohSettings(mode="client", connect=[endpoint]))
    stop = threading.Event()
    ready: queue.Queue[Any] = queue.Queue()
    t = threading.Thread(target=node.main, args=(settings, stop, ready.put), daemon=True)
    t.start()
    yield ready.get(timeout=30)
    stop.set()
    t.join(20)
    assert not t.is_alive()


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
