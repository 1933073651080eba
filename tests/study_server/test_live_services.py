"""The study server with the real learner and robot_sim nodes: a tablet plays Ex.1B to the end."""

from __future__ import annotations

import json
import queue
import threading
import time
from collections.abc import Iterator
from typing import Any

import httpx
import pytest
import zenoh
from websockets.exceptions import InvalidStatus

from services.common import bus
from services.common.keys import build_tables_key, liveliness_wildcard
from services.common.settings import load_settings

from .conftest import ThreadServer, dashboard, new_session, recv_json, tablet, wait_until

pytestmark = [pytest.mark.integration, pytest.mark.slow]


@pytest.fixture()
def services(router: str, peer: zenoh.Session) -> Iterator[Any]:
    """The learner and robot_sim on threads; yields the robot_sim node."""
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
    for name in ("learner", "robot_sim"):
        wait_until(lambda n=name: bus.alive(peer, liveliness_wildcard(n), 0.5), 20,
                   f"{name} alive")
    yield robot.get(timeout=20)
    stop.set()
    for t in threads:
        t.join(10)


def test_tablet_plays_an_episode_with_the_real_learner_and_robot(
        services: Any, peer: zenoh.Session, api: httpx.Client, server: ThreadServer) -> None:
    # The server's own Zenoh session sees the tokens a moment after the test's peer does.
    wait_until(lambda: {"learner", "robot_sim"} <= set(api.get("/api/system").json()["services"]),
               20, "the study server sees learner and robot_sim")
    assert "committed" in api.get("/api/system").json()["recorder"]
    assert httpx.get(f"{server.url}/api/system").status_code == 401
    s = new_session(api, "L-1", protocol="ex1b")
    sid = s["id"]

    def controls() -> list[str]:
        got = api.get(f"/api/sessions/{sid}/events", params={"limit": 10000}).json()
        return [e["payload"]["command"] for e in got if e["topic"] == "control"]

    with tablet(server.url, s["join_code"]) as ws, dashboard(server.url, sid) as dash:
        assert recv_json(ws, "hello")["feedback"] is True
        assert api.post(f"/api/sessions/{sid}/start").status_code == 200
        answered: list[tuple[str, int]] = []
        request_episode: dict[str, int] = {}
        actions: list[dict] = []
        episode = None
        cameras = 0
        deadline = time.monotonic() + 60

        def undecided() -> list[str]:  # advice of the finished episode with no action yet
            seen = {a["request_id"] for a in actions}
            return [rid for rid, _ in answered
                    if request_episode[rid] == episode["episode"] and rid not in seen]

        # The action comes from the learner and the episode from robot_sim, and Zenoh orders
        # per publisher only (docs/PROTOCOL.md): the last step's action may follow the episode.
        while (episode is None or undecided()) and time.monotonic() < deadline:
            f = recv_json(ws, timeout=20)
            if f["type"] == "advice_request":
                assert f["options"] and all(isinstance(o["name"], str) for o in f["options"])
                assert f["state_name"]  # from the robot's state message
                choice = f["options"][0]["id"]
                ws.send(json.dumps({"type": "advice", "request_id": f["request_id"],
                                    "action": choice, "response_time_ms": 1400.0,
                                    "options_shown_at_ms": time.time() * 1e3 - 1400,
                                    "client_sent_at_ms": time.time() * 1e3}))
                answered.append((f["request_id"], choice))
                request_episode[f["request_id"]] = f["episode"]
            elif f["type"] == "action":
                actions.append(f)
            elif f["type"] == "camera":
                cameras += 1
            elif f["type"] == "episode" and episode is None:
                episode = f
            elif f["type"] == "error":
                raise AssertionError(f["detail"])
        assert episode is not None and episode["feedback_shown"] is True
        assert isinstance(episode["success"], bool) and isinstance(episode["return"], float)
        assert answered and cameras >= 1
        decided = {a["request_id"]: a for a in actions}
        # Requests reach the tablet live, so the next episode's first request may come before
        # this episode's (committed) feedback: check the advice of the finished episode here,
        # every advice of the session against the database at the end.
        for rid, choice in answered:  # every advice reached the learner, which decided on it
            if request_episode[rid] != episode["episode"]:
                continue
            assert decided[rid]["advised_action"] == choice
            assert "source" not in decided[rid]  # the page gets only what it shows
        # the dashboard saw the whole exchange live, from the committed log
        topics: set[str] = set()
        while "episode" not in topics:
            e = recv_json(dash, "event", timeout=20)
            topics.add(e["topic"])
        assert {"control", "state", "advice_request", "advice", "action", "transition",
                "camera"} <= topics
        # play on to the protocol's last episode: the server marks the session finished
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            f = recv_json(ws, timeout=30)
            if f["type"] == "advice_request":
                ws.send(json.dumps({"type": "advice", "request_id": f["request_id"],
                                    "action": f["options"][-1]["id"], "response_time_ms": 900.0}))
                answered.append((f["request_id"], f["options"][-1]["id"]))
            elif f["type"] == "status" and f["status"] == "finished":
                break
        else:
            raise AssertionError("the session never finished")
        # The stop the server then puts on the bus leaves the tablet finished: once it is
        # recorded (and so on its way to this socket), no status frame comes before a pong.
        wait_until(lambda: "stop" in controls(), 20, "the stop recorded")
        ws.send(json.dumps({"type": "ping"}))
        while (f := recv_json(ws, timeout=10))["type"] != "pong":
            assert f["type"] != "status", f
    assert api.get(f"/api/sessions/{sid}").json()["status"] == "finished"
    # The join code stopped working when the session ended (issue 11.4): a tablet that comes
    # back is refused, and the page is a 404 like an unknown code.
    with pytest.raises(InvalidStatus) as refused:
        tablet(server.url, s["join_code"])
    assert refused.value.response.status_code == 403
    assert httpx.get(f"{server.url}/tablet/{s['join_code']}").status_code == 404
    events = api.get(f"/api/sessions/{sid}/events", params={"limit": 10000}).json()
    advice = [e["payload"] for e in events if e["topic"] == "advice"]
    assert [(a["request_id"], a["action"]) for a in advice] == answered
    decisions = {e["payload"]["request_id"]: e["payload"] for e in events
                 if e["topic"] == "action" and e["payload"].get("request_id")}
    assert all(decisions[rid]["advised_action"] == choice for rid, choice in answered)
    assert all(decisions[rid]["source"] in ("advice", "advice_module", "policy")
               for rid, _ in answered)
    assert all(a["advisor"] == "tablet" for a in advice)
    episodes = [e["payload"]["episode"] for e in events if e["topic"] == "episode"]
    assert episodes == list(range(20))  # Ex.1B: 20 objects, one episode each
    assert [e["seq"] for e in events] == list(range(1, len(events) + 1))
    # The finished session got a stop on the bus, and the services let go of it.
    wait_until(lambda: sid not in services.sessions, 20, "robot_sim dropped the session")
    wait_until(lambda: not bus.query(peer, build_tables_key(sid), timeout_s=2.0), 20,
               "the learner dropped the session")
    bridge = server.app.state.bridge  # and the server too: its publishers of the session,
    seats = server.app.state.tablet_seats  # and its tablet's seat once the tablet is gone
    wait_until(lambda: sid not in bridge.pubs._of_session and sid not in bridge._last_episode
               and seats.holder(sid) is None, 20, "the study server let go of the session")

    wait_until(lambda: len(controls()) > 1, 20, "the stop recorded")
    assert controls() == ["start", "stop"]
