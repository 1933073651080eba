"""The study server puts a start again for a session that did not get going (resend.py).

Real parts: a Zenoh router, the server under uvicorn, the real learner and robot_sim on threads.
The first start is lost at the Zenoh level: it is put while neither service runs (the test's
own subscriber has it, so the router has forwarded it to every subscriber there was), and the
services come up after. Without the re-send the session never asks for advice.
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
def services(router: str, peer: zenoh.Session) -> Iterator[Any]:
    """The learner and robot_sim on threads, alive; yields the robot_sim node."""
    from services.learner import node as learner
    from services.robot_sim import node as robot_sim

    settings = load_settings(connect=[router], mode="peer",
                             robot_sim={"sim": "logic", "action_pace_s": 0})
    stop = threading.Event()
    robot: queue.Queue[Any] = queue.Queue()
    threads = [threading.Thread(target=learner.main, args=(settings, stop), daemon=True),
               threading.Thread(target=robot_sim.main, args=(settings, stop, robot.put),
                                daemon=True)]
    for t in threads:
        t.start()
    try:
        for name in ("learner", "robot_sim"):
            wait_until(lambda n=name: bus.alive(peer, liveliness_wildcard(n), 0.5), 30,
                       f"{name} alive")
        yield robot.get(timeout=30)
    finally:
        stop.set()
        for t in threads:
            t.join(20)
    assert not any(t.is_alive() for t in threads)


def events(api: httpx.Client, sid: str, topic: str) -> list[dict[str, Any]]:
    got = api.get(f"/api/sessions/{sid}/events", params={"topic": topic}).json()
    return [e["payload"] for e in got]


def starts(api: httpx.Client) -> dict[str, int]:
    return dict(api.get("/api/system").json()["starts"])


def test_a_lost_start_is_sent_again_and_the_session_gets_going(
        router: str, db_backend: Any, peer: zenoh.Session) -> None:
    with serving(router, db_backend, start_resend_s=3.0) as api:
        s = new_session(api, "R-1")
        sid = s["id"]
        seen = Collector(peer, build_key(sid, Topic.CONTROL), router)
        assert api.post(f"/api/sessions/{sid}/start", json={"run": 0}).status_code == 200
        # put and routed: the router has handed it to every subscriber there was, none of
        # the learner's or robot_sim's (not running yet)
        seen.get(lambda m: isinstance(m, Control) and m.command == "start")
        assert starts(api)["sent_again"] == 0
        with services(router, peer) as robot:
            # sent again at 3 s (then 9, 21 s after the start, if the services came up late)
            wait_until(lambda: events(api, sid, "advice_request"), 60,
                       "the session's first advice request")
            assert sid in robot.sessions
            sent = starts(api)
            assert 1 <= sent["sent_again"] <= 3 and sent["got_going_after"] == 1
            assert sent["given_up"] == 0 and sent["waiting"] == 0
            controls = events(api, sid, "control")
            assert len(controls) == 1 + sent["sent_again"]
            assert all(c == controls[0] for c in controls)  # the same start, each recorded
            assert controls[0]["command"] == "start" and controls[0]["run"] == 0
            assert api.post(f"/api/sessions/{sid}/stop").status_code == 200
            wait_until(lambda: sid not in robot.sessions, 20, "robot_sim dropped the session")
        seen.close()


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
