"""The study server puts a start again for a session that did not get going (resend.py).

Real parts: a Zenoh router, the server under uvicorn, the real learner and robot_sim on threads.
The first start is lost at the Zenoh level: it is put while the learner (and robot_sim, or not)
does not run (the test's own subscriber has it, so the router has forwarded it to every
subscriber there was), and the services come up after. Without the re-send the session never
asks for advice.
"""

from __future__ import annotations

import contextlib
import queue
import threading
from collections.abc import Iterator
from typing import Any

import httpx
import pytest
import zenoh

from services.common import bus
from services.common.keys import Topic, build_key, liveliness_wildcard
from services.common.messages import Control
from services.common.settings import load_settings
from services.study_server.config import ServerSettings

from .conftest import TOKEN, Collector, ThreadServer, new_session, wait_until, zsettings

pytestmark = [pytest.mark.integration, pytest.mark.slow]


@contextlib.contextmanager
def serving(router: str, db_backend: Any, **settings: Any) -> Iterator[httpx.Client]:
    url = db_backend.new_url()
    srv = ThreadServer(ServerSettings(db_url=url, token=TOKEN, zenoh=zsettings(router),
                                      **settings))
    try:
        with httpx.Client(base_url=srv.url, headers={"Authorization": f"Bearer {TOKEN}"},
                          timeout=10) as api:
            yield api
    finally:
        srv.stop()
        db_backend.drop(url)


@contextlib.contextmanager
def service(name: str, router: str, peer: zenoh.Session) -> Iterator[Any]:
    """The learner or robot_sim (logic) on a thread, alive; yields robot_sim's node (or None)."""
    from services.learner import node as learner
    from services.robot_sim import node as robot_sim

    settings = load_settings(connect=[router], mode="peer",
                             robot_sim={"sim": "logic", "action_pace_s": 0})
    stop = threading.Event()
    node: queue.Queue[Any] = queue.Queue()
    t = threading.Thread(target=learner.main if name == "learner" else robot_sim.main,
                         args=(settings, stop) if name == "learner"
                         else (settings, stop, node.put), daemon=True)
    t.start()
    try:
        wait_until(lambda: bus.alive(peer, liveliness_wildcard(name), 0.5), 30, f"{name} alive")
        yield None if name == "learner" else node.get(timeout=30)
    finally:
        stop.set()
        t.join(20)
    assert not t.is_alive()


def events(api: httpx.Client, sid: str, topic: str) -> list[dict[str, Any]]:
    got = api.get(f"/api/sessions/{sid}/events", params={"topic": topic}).json()
    return [e["payload"] for e in got]


def starts(api: httpx.Client) -> dict[str, int]:
    return dict(api.get("/api/system").json()["starts"])


@pytest.mark.parametrize("robot_first", [False, True], ids=["none-ran", "robot-ran"])
def test_a_lost_start_is_sent_again_and_the_session_gets_going(
        router: str, db_backend: Any, peer: zenoh.Session, robot_first: bool) -> None:
    """The first start reaches neither service (none-ran), or only robot_sim, whose first state
    is recorded but reaches no learner (robot-ran): either way the session asks for advice."""
    with contextlib.ExitStack() as stack:
        api = stack.enter_context(serving(router, db_backend, start_resend_s=3.0,
                                          start_resend_tries=6))
        robot = stack.enter_context(service("robot_sim", router, peer)) if robot_first \
            else None
        s = new_session(api, "R-1")
        sid = s["id"]
        seen = Collector(peer, build_key(sid, Topic.CONTROL), router)
        assert api.post(f"/api/sessions/{sid}/start", json={"run": 0}).status_code == 200
        # put and routed: the router has handed it to every subscriber there was, none of
        # the learner's (not running yet)
        seen.get(lambda m: isinstance(m, Control) and m.command == "start")
        seen.close()
        if robot_first:
            wait_until(lambda: events(api, sid, "state"), 30, "robot_sim's first state")
        assert starts(api)["sent_again"] == 0
        stack.enter_context(service("learner", router, peer))
        if robot is None:
            robot = stack.enter_context(service("robot_sim", router, peer))
        # sent again 3 s after the start (then 9, 21, 45... s, if the services came up late
        # on a loaded host: each try waits twice as long as the one before)
        wait_until(lambda: events(api, sid, "advice_request"), 120,
                   "the session's first advice request")
        assert sid in robot.sessions
        sent = starts(api)
        assert 1 <= sent["sent_again"] <= 6 and sent["got_going_after"] == 1
        assert sent["given_up"] == 0 and sent["waiting"] == 0
        controls = events(api, sid, "control")
        assert len(controls) == 1 + sent["sent_again"]
        assert all(c == controls[0] for c in controls)  # the same start, each recorded
        assert controls[0]["command"] == "start" and controls[0]["run"] == 0
        assert len(events(api, sid, "state")) == 1  # robot_sim's copy: the same stamp
        assert api.post(f"/api/sessions/{sid}/stop").status_code == 200
        wait_until(lambda: sid not in robot.sessions, 20, "robot_sim dropped the session")


def test_a_session_stopped_in_time_gets_no_start_again_and_one_that_never_goes_is_given_up(
        router: str, db_backend: Any) -> None:
    with serving(router, db_backend, start_resend_s=0.5, start_resend_tries=1) as api:
        stopped = new_session(api, "R-2")["id"]
        stalled = new_session(api, "R-3")["id"]
        for sid in (stopped, stalled):
            assert api.post(f"/api/sessions/{sid}/start").status_code == 200
        assert api.post(f"/api/sessions/{stopped}/stop").status_code == 200
        # no learner nor robot runs: the stalled one is sent again once (0.5 s), then given
        # up (1 s later)
        wait_until(lambda: starts(api)["given_up"] == 1, 30, "the stalled session given up")
        assert starts(api) == {"sent_again": 1, "got_going_after": 0, "given_up": 1,
                               "waiting": 0}
        assert [c["command"] for c in events(api, stalled, "control")] == ["start", "start"]
        assert [c["command"] for c in events(api, stopped, "control")] == ["start", "stop"]
