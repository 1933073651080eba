"""Tablet and dashboard WebSockets: real uvicorn, real Zenoh, websockets clients."""

from __future__ import annotations

import json
import time

import httpx
import pytest
import zenoh
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import connect

from services.common import bus
from services.common.keys import build_key
from services.common.messages import (
    Action,
    Advice,
    AdviceRequest,
    CameraFrame,
    Episode,
    State,
    encode_camera,
    split_camera,
)

from .conftest import (
    TOKEN,
    Collector,
    ThreadServer,
    dashboard,
    new_session,
    publish_when_recorded,
    recv_json,
    tablet,
    wait_until,
)

pytestmark = pytest.mark.integration


def _started(api: httpx.Client, code: str, protocol: str = "ex1a") -> dict:
    s = new_session(api, code, protocol=protocol)
    assert api.post(f"/api/sessions/{s['id']}/start").status_code == 200
    return s


def _request(peer: zenoh.Session, sid: str, rid: str, step: int = 0) -> None:
    publish_when_recorded(peer, State(session_id=sid, episode=0, step=step, state_id=4,
                                      actions=[1, 2, 5], action_names=["GRASP", "GO-TO-BOX-1",
                                                                       "GO-TO-BOX-2"],
                                      state_name="EMPTY/AT-HOME"))
    publish_when_recorded(peer, AdviceRequest(session_id=sid, request_id=rid, state_id=4,
                                              options=[2, 5],
                                              option_names=["GO-TO-BOX-1", "GO-TO-BOX-2"],
                                              episode=0, step=step))


def _advice(rid: str, action: int, **kw: object) -> str:
    return json.dumps({"type": "advice", "request_id": rid, "action": action,
                       "response_time_ms": 1834.5, "options_shown_at_ms": time.time() * 1000 - 2000,
                       "client_sent_at_ms": time.time() * 1000, **kw})


def test_tablet_gets_request_advice_goes_to_zenoh_and_is_acked(
        api: httpx.Client, server: ThreadServer, peer: zenoh.Session, router: str) -> None:
    s = _started(api, "T-flow", protocol="ex1b")  # Ex.1B: feedback after each episode
    sid = s["id"]
    advice_seen = Collector(peer, build_key(sid, "advice"), router)
    try:
        with tablet(server.url, s["join_code"]) as ws:
            hello = recv_json(ws)
            assert hello["type"] == "hello" and hello["session_id"] == sid
            assert hello["protocol"] == "ex1b" and hello["status"] == "running"
            assert hello["feedback"] is True and hello["may_reject"] is False
            assert hello["final_statuses"] == ["finished", "stopped"]  # the page reads these
            # the buttons' words: the page parses no name (ex1b's boxes are blue, orange)
            assert hello["labels"]["actions"]["GO-TO-BOX-2"] == "Go to the orange box"
            assert hello["instructions"]
            _request(peer, sid, "req-1")
            req = recv_json(ws, "advice_request")
            assert req["request_id"] == "req-1" and req["state_name"] == "EMPTY/AT-HOME"
            assert req["options"] == [{"id": 2, "name": "GO-TO-BOX-1"},
                                      {"id": 5, "name": "GO-TO-BOX-2"}]
            # bad frames: each gets an error that says what is wrong, the socket stays open
            ws.send(_advice("req-1", 7))
            err = recv_json(ws, "error")
            assert (err["code"], err["request_id"]) == ("not_an_option", "req-1")
            assert "not one of the options" in err["detail"]
            ws.send(_advice("req-other", 2))
            err = recv_json(ws, "error")
            assert err["code"] == "not_pending" and "not the pending" in err["detail"]
            ws.send(json.dumps({"type": "advice", "request_id": "req-1"}))
            detail = recv_json(ws, "error")["detail"]
            assert "action" in detail and "response_time_ms" in detail
            ws.send("not json")
            assert recv_json(ws, "error")["code"] == "bad_frame"
            ws.send(json.dumps({"type": "advice", "request_id": "req-1", "action": 2,
                                "response_time_ms": 5, "session_id": "s-other"}))
            assert "session_id" in recv_json(ws, "error")["detail"]
            ws.send("not json")
            assert "not JSON" in recv_json(ws, "error")["detail"]
            ws.send(json.dumps({"type": "teleport"}))
            assert "type" in recv_json(ws, "error")["detail"]
            ws.send(b"\x00\x01")
            assert "binary" in recv_json(ws, "error")["detail"]
            ws.send(json.dumps({"type": "ping"}))
            assert recv_json(ws)["type"] == "pong"

            ws.send(_advice("req-1", 5, picture_episode=0, picture_step=2))
            ack = recv_json(ws, "ack")
            assert ack == {"type": "ack", "request_id": "req-1"}
            adv = advice_seen.get()
            assert isinstance(adv, Advice)
            assert (adv.request_id, adv.action, adv.response_time_ms) == ("req-1", 5, 1834.5)
            assert adv.advisor == "tablet"
            # acked means committed: the advice event is already in the database
            events = api.get(f"/api/sessions/{sid}/events", params={"topic": "advice"}).json()
            assert len(events) == 1
            p = events[0]["payload"]
            assert p["client_sent_at_ms"] <= p["server_received_at_ms"] + 60_000
            assert p["server_received_at_ms"] <= p["timestamp_ms"]
            assert (p["picture_episode"], p["picture_step"]) == (0, 2)  # the record keeps them
            ws.send(_advice("req-1", 5))  # answered: not pending any more
            assert recv_json(ws, "error")["code"] == "not_pending"

            # the learner's decision, a camera image and the episode feedback reach the page
            publish_when_recorded(peer, Action(session_id=sid, request_id="req-1", state_id=4,
                                               action=2, source="advice_module", advised_action=5,
                                               rejected=True, p_reject=0.8))
            act = recv_json(ws, "action")
            assert act["rejected"] is True and act["advised_action"] == 5
            # an old JSON camera message (format 1) is refused with its reason, counted, and
            # does not reach the page; the binary frame after it comes as sent, in one binary
            # WebSocket frame (the image's bytes untouched, no base64)
            bridge = server.app.state.bridge
            refused = bridge.rejects["camera_format"]
            bus.wait_matched(peer, build_key(sid, "camera"))
            peer.put(build_key(sid, "camera"), json.dumps({
                "schema_version": 1, "session_id": sid, "timestamp_ms": time.time() * 1e3,
                "episode": 0, "step": 1, "width": 2, "height": 2, "encoding": "png",
                "data_b64": "iVBORw0KGgo="}).encode())
            wait_until(lambda: bridge.rejects["camera_format"] == refused + 1,
                       what="the old camera message refused")
            png = b"\x89PNG\r\n\x1a\n" + bytes(range(256))
            frame = CameraFrame(session_id=sid, episode=0, step=1, width=2, height=2, image=png)
            publish_when_recorded(peer, frame)
            raw = ws.recv(timeout=10)
            while isinstance(raw, str):  # frames sent before the picture
                raw = ws.recv(timeout=10)
            head, image = split_camera(raw)
            assert bytes(image) == png and raw == encode_camera(frame)
            assert json.loads(bytes(head))["step"] == 1
            publish_when_recorded(peer, Episode(session_id=sid, episode=0, return_=-3.0,
                                                feedback_shown=True, success=False))
            ep = recv_json(ws, "episode")
            assert ep["return"] == -3.0 and ep["success"] is False
            assert api.post(f"/api/sessions/{sid}/pause").status_code == 200
            assert recv_json(ws, "status")["status"] == "paused"
    finally:
        advice_seen.close()


def test_tablet_reconnect_gets_the_pending_request(api: httpx.Client, server: ThreadServer,
                                                   peer: zenoh.Session) -> None:
    s = _started(api, "T-reconnect")
    _request(peer, s["id"], "req-p")
    wait_until(lambda: len(api.get(f"/api/sessions/{s['id']}/events").json()) >= 3,
               what="request recorded")
    for _ in range(2):  # a dropped tablet comes back and still has the question
        with tablet(server.url, s["join_code"]) as ws:
            assert recv_json(ws)["type"] == "hello"
            req = recv_json(ws)
            assert req["type"] == "advice_request" and req["request_id"] == "req-p"
            assert req["state_name"] == "EMPTY/AT-HOME"
    with tablet(server.url, s["join_code"]) as ws:
        recv_json(ws, "advice_request")
        ws.send(_advice("req-p", 2))
        assert recv_json(ws, "ack")["request_id"] == "req-p"
    with tablet(server.url, s["join_code"]) as ws:  # answered: nothing pending now
        assert recv_json(ws)["type"] == "hello"
        with pytest.raises(TimeoutError):
            ws.recv(timeout=0.5)


def test_clock_exchanges_are_answered_and_the_advice_keeps_its_timing_and_bound(
        api: httpx.Client, server: ThreadServer, peer: zenoh.Session) -> None:
    """The page's clock exchange gets the server's clock; an advice's timing fields are
    recorded with the bound the server computes (services/timing/bound.py); the dashboard's
    timing card frame summarises them."""
    s = _started(api, "T-timing")
    _request(peer, s["id"], "req-t")
    with tablet(server.url, s["join_code"]) as ws:
        recv_json(ws, "advice_request")
        before = time.time() * 1000
        ws.send(json.dumps({"type": "clock", "id": 7}))
        reply = recv_json(ws, "clock")
        after = time.time() * 1000
        assert reply["id"] == 7 and before <= reply["server_ms"] <= after
        ws.send(json.dumps({"type": "clock", "id": -1}))  # a bad exchange: refused, named
        assert "id" in recv_json(ws, "error")["detail"]
        timing = {"onset_source": "frame", "onset_frame_ms": 5000.0, "onset_paint_ms": None,
                  "input_event_ms": 6834.5, "input_event_type": "pointerdown",
                  "page_time_origin_ms": 1.7e12, "frame_interval_ms": 16.7,
                  "frames_dropped": 3, "clock_resolution_ms": 0.1,
                  "cross_origin_isolated": False, "clock_offset_ms": -12.5,
                  "clock_offset_bound_ms": 0.4, "clock_drift_ppm": None, "clock_samples": 8}
        ws.send(_advice("req-t", 2, **timing))
        assert recv_json(ws, "ack")["request_id"] == "req-t"
    [adv] = api.get(f"/api/sessions/{s['id']}/events", params={"topic": "advice"}).json()
    p = adv["payload"]
    assert {k: p[k] for k in timing} == timing  # stored as sent
    assert p["rt_bound_ms"] == pytest.approx(0.1 + (2 + 3) * 16.7)  # frame onset, 3 dropped
    assert p["onset_server_ms"] == pytest.approx(1.7e12 + 5000.0 - 12.5)
    assert p["onset_server_bound_ms"] == pytest.approx(0.4 + p["rt_bound_ms"])
    with dashboard(server.url, s["id"]) as dws:
        card = recv_json(dws, "timing")
    assert card["n_advice"] == card["n_timed"] == 1
    assert card["rt_bound_median_ms"] == pytest.approx(p["rt_bound_ms"])
    assert card["frames_dropped_total"] == 3 and card["clock_offset_ms"] == -12.5
    assert card["warn"] is True and card["warn_ms"] == 20.0  # ex1a: the default threshold


def test_hello_names_boxes_runs_and_time_pressure_and_the_latest_picture_follows(
        api: httpx.Client, server: ThreadServer, peer: zenoh.Session) -> None:
    s = _started(api, "T-hello", protocol="ex2")
    with tablet(server.url, s["join_code"]) as ws:
        hello = recv_json(ws, "hello")
        assert [b["label"] for b in hello["boxes"]] == ["light", "medium", "heavy"]
        first = hello["runs"][0]
        assert first["familiarisation"] and first["first_episode"] == 0
        assert "four objects to get to know" in first["instructions"]
        assert [r["first_episode"] for r in hello["runs"]] == [0, 4, 10, 16]
        assert hello["episodes"][0] == "filled with feathers (full)"
        assert len(hello["episodes"]) == 22 and not any("HIGH" in e for e in hello["episodes"])
        assert (hello["timeout_ms"], hello["countdown_ms"]) == (30_000, 10_000)
        assert hello["picture_wait_ms"] == server.settings.picture_wait_ms
    # The server keeps each session's latest frame: a tablet that (re)connects sees it at once.
    for step in (0, 1):
        publish_when_recorded(peer, CameraFrame(session_id=s["id"], episode=2, step=step,
                                                width=2, height=2, image=f"frame-{step}".encode()))
    wait_until(lambda: getattr(server.app.state.bridge.latest_camera(s["id"]), "step", 0) == 1,
               what="the latest frame kept")
    with tablet(server.url, s["join_code"]) as ws:
        recv_json(ws, "hello")
        frame = recv_json(ws)
        assert frame["type"] == "camera" and (frame["episode"], frame["step"]) == (2, 1)
        assert frame["image"] == b"frame-1" and frame["motion"] is False
    assert api.post(f"/api/sessions/{s['id']}/stop").status_code == 200
    wait_until(lambda: server.app.state.bridge.latest_camera(s["id"]) is None,
               what="the stopped session's frame freed")
    ex1a = new_session(api, "T-hello-1a")
    with tablet(server.url, ex1a["join_code"]) as ws:
        hello = recv_json(ws, "hello")
        assert [b["label"] for b in hello["boxes"]] == ["blue", "orange"]
        assert hello["timeout_ms"] is None  # Ex.1 awaits advice, as in the paper
        assert hello["runs"][1]["instructions"] and not hello["runs"][1]["advice"]
        assert hello["episodes"][0] == "the blue object"


def test_no_episode_feedback_where_the_protocol_hides_it(
        api: httpx.Client, server: ThreadServer, peer: zenoh.Session) -> None:
    s = _started(api, "T-nofeedback", protocol="ex1a")
    with tablet(server.url, s["join_code"]) as ws:
        hello = recv_json(ws, "hello")
        assert hello["feedback"] is False and hello["may_reject"] is False
        publish_when_recorded(peer, Episode(session_id=s["id"], episode=0, return_=10.0,
                                            feedback_shown=True, success=True))
        wait_until(lambda: api.get(f"/api/sessions/{s['id']}/events",
                                   params={"topic": "episode"}).json(), what="episode recorded")
        assert api.post(f"/api/sessions/{s['id']}/stop").status_code == 200
        frames = [recv_json(ws)]
        while frames[-1] != {"type": "status", "status": "stopped"}:
            frames.append(recv_json(ws))
        assert "episode" not in [f["type"] for f in frames], frames


def test_advice_only_while_running(api: httpx.Client, server: ThreadServer,
                                   peer: zenoh.Session) -> None:
    s = new_session(api, "T-created")
    _request(peer, s["id"], "req-c")
    with tablet(server.url, s["join_code"]) as ws:
        recv_json(ws, "advice_request")
        ws.send(_advice("req-c", 2))
        err = recv_json(ws, "error")
        assert err["code"] == "not_running" and "session is created" in err["detail"]


def test_bad_origin_unknown_code_and_oversized_frame(api: httpx.Client,
                                                     server: ThreadServer) -> None:
    s = new_session(api, "T-guard")
    for origin in ("http://evil.example", f"{server.url}.evil.example", "null"):
        with pytest.raises(InvalidStatus) as exc:
            tablet(server.url, s["join_code"], origin=origin)
        assert exc.value.response.status_code == 403
    ws_url = server.url.replace("http", "ws") + f"/ws/tablet/{s['join_code']}"
    with pytest.raises(InvalidStatus):
        connect(ws_url, open_timeout=5)  # no Origin at all
    with pytest.raises(InvalidStatus):
        tablet(server.url, "ZZZZZZZZ")
    with tablet(server.url, s["join_code"]) as ws:
        recv_json(ws, "hello")
        ws.send("x" * (server.settings.max_frame_bytes + 1))
        err = recv_json(ws, "error")
        assert err["code"] == "too_big" and "larger than the limit" in err["detail"]
        with pytest.raises(ConnectionClosed) as closed:
            ws.recv(timeout=5)
        assert closed.value.rcvd.code == 1009
    with tablet(server.url, s["join_code"]) as ws:  # far above: uvicorn itself refuses it
        recv_json(ws, "hello")
        ws.send("x" * (server.settings.max_frame_bytes * 10))
        with pytest.raises(ConnectionClosed) as closed:
            while True:
                ws.recv(timeout=5)
        assert closed.value.rcvd.code == 1009


def test_dashboard_needs_token_replays_and_streams(api: httpx.Client, server: ThreadServer,
                                                   peer: zenoh.Session) -> None:
    s = _started(api, "D-live")
    sid = s["id"]
    base = server.url.replace("http", "ws") + f"/ws/sessions/{sid}"
    # a wrong token, no auth frame, or another frame first: closed with 1008, nothing sent
    for first in (json.dumps({"type": "auth", "token": "wrong-token-0123456789"}),
                  json.dumps({"type": "ping"}), "not json"):
        with connect(base, origin=server.url, open_timeout=5) as ws:
            ws.send(first)
            with pytest.raises(ConnectionClosed) as closed:
                ws.recv(timeout=5)
            assert closed.value.rcvd is not None and closed.value.rcvd.code == 1008
    # the token in the URL is refused outright, even the right one (it would land in logs)
    with pytest.raises(InvalidStatus) as exc:
        connect(f"{base}?token={TOKEN}", origin=server.url, open_timeout=5)
    assert exc.value.response.status_code == 403
    with pytest.raises(InvalidStatus):
        dashboard(server.url, sid, origin="http://evil.example")
    with dashboard(server.url, "s-none") as ws, pytest.raises(ConnectionClosed) as closed:
        ws.recv(timeout=5)
    assert closed.value.rcvd is not None and closed.value.rcvd.code == 1008
    with dashboard(server.url, sid) as ws:
        assert recv_json(ws)["type"] == "status"
        first = recv_json(ws, "event")  # the replay: the start control
        assert (first["seq"], first["topic"]) == (1, "control")
        _request(peer, sid, "req-d")
        got = [recv_json(ws, "event"), recv_json(ws, "event")]
        assert [(g["seq"], g["topic"]) for g in got] == [(2, "state"), (3, "advice_request")]
        assert got[1]["payload"]["request_id"] == "req-d"
        ws.send(json.dumps({"type": "advice", "request_id": "x", "action": 1,
                            "response_time_ms": 1}))
        assert "type" in recv_json(ws, "error")["detail"]
    with dashboard(server.url, sid) as ws:
        recv_json(ws, "status")
        assert [recv_json(ws, "event")["seq"] for _ in range(3)] == [1, 2, 3]


def test_the_token_never_reaches_uvicorns_log(server: ThreadServer) -> None:
    import logging

    logger = logging.getLogger("uvicorn.error")
    lines: list[str] = []

    class Keep(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            lines.append(record.getMessage())

    handler, level = Keep(), logger.level
    logger.addHandler(handler)
    logger.setLevel(logging.INFO)
    try:
        with connect(server.url.replace("http", "ws") + f"/ws/sessions/s-none?token={TOKEN}",
                     origin=server.url, open_timeout=5):
            pass
    except InvalidStatus:
        pass
    try:  # the way the page authenticates: the token in the first frame, not in any line
        with dashboard(server.url, "s-none") as ws, pytest.raises(ConnectionClosed):
            ws.recv(timeout=5)
    finally:
        logger.removeHandler(handler)
        logger.setLevel(level)
    assert any("/ws/sessions/s-none?token=<redacted>" in line for line in lines), lines
    assert any("/ws/sessions/s-none\" [accepted]" in line for line in lines), lines
    assert not any(TOKEN in line for line in lines)


def test_one_live_tablet_per_session_until_the_experimenter_moves_it(
        api: httpx.Client, server: ThreadServer) -> None:
    s = _started(api, "T-seat")
    with tablet(server.url, s["join_code"], device="device-a") as first:
        assert recv_json(first, "hello")["session_id"] == s["id"]
        with tablet(server.url, s["join_code"], device="device-b") as second:
            err = recv_json(second)
            assert (err["type"], err["code"]) == ("error", "tablet_in_use")
            with pytest.raises(ConnectionClosed) as closed:
                second.recv(timeout=5)
            assert closed.value.rcvd is not None and closed.value.rcvd.code == 4009
        with tablet(server.url, s["join_code"], device="device-a") as again:  # reconnect
            recv_json(again, "hello")
        r = api.post(f"/api/sessions/{s['id']}/tablet/move")
        assert r.status_code == 200 and r.json()["released"] is True
        err = recv_json(first, "error")
        assert err["code"] == "tablet_moved"
        with pytest.raises(ConnectionClosed) as closed:
            while True:
                first.recv(timeout=5)
        assert closed.value.rcvd is not None and closed.value.rcvd.code == 4010
    with tablet(server.url, s["join_code"], device="device-b") as moved:
        recv_json(moved, "hello")  # the next device took the seat
    assert httpx.post(f"{server.url}/api/sessions/{s['id']}/tablet/move").status_code == 401


def test_a_join_code_stops_working_when_its_session_ends(api: httpx.Client,
                                                         server: ThreadServer) -> None:
    s = _started(api, "T-ended")
    assert httpx.get(f"{server.url}/tablet/{s['join_code']}").status_code == 200
    assert api.post(f"/api/sessions/{s['id']}/stop").status_code == 200
    assert httpx.get(f"{server.url}/tablet/{s['join_code']}").status_code == 404
    with pytest.raises(InvalidStatus) as exc:
        tablet(server.url, s["join_code"])
    assert exc.value.response.status_code == 403


def test_failed_join_codes_and_tokens_are_rate_limited_per_address(
        api: httpx.Client, server: ThreadServer) -> None:
    s = new_session(api, "T-limit")
    settings = server.settings.model_copy(update={"failure_limit": 3,
                                                  "failure_window_s": 600.0})
    limited = ThreadServer(settings)
    try:
        for _ in range(3):
            assert httpx.get(f"{limited.url}/tablet/ZZZZZZZZ").status_code == 404
        for code in ("ZZZZZZZZ", s["join_code"]):  # a right code is refused too, for a while
            r = httpx.get(f"{limited.url}/tablet/{code}")
            assert r.status_code == 429 and 0 < int(r.headers["retry-after"]) <= 600
        with pytest.raises(InvalidStatus):
            tablet(limited.url, s["join_code"])
        wrong = {"Authorization": "Bearer wrong-token-0123456789"}
        for _ in range(3):
            assert httpx.get(f"{limited.url}/api/sessions", headers=wrong).status_code == 401
        for headers in (wrong, {"Authorization": f"Bearer {TOKEN}"}):
            r = httpx.get(f"{limited.url}/api/sessions", headers=headers)
            assert r.status_code == 429 and int(r.headers["retry-after"]) > 0
    finally:
        limited.stop()


def test_no_permessage_deflate_on_the_pages_sockets(api: httpx.Client,
                                                    server: ThreadServer) -> None:
    """The client offers permessage-deflate (websockets does by default, as browsers do); the
    server declines it: its frames (small JSON, camera pictures) do not repay compressing."""
    s = _started(api, "T-deflate")
    with tablet(server.url, s["join_code"]) as ws:
        assert recv_json(ws, "hello")["type"] == "hello"
        assert ws.request is not None and ws.response is not None
        assert "permessage-deflate" in ws.request.headers.get("Sec-WebSocket-Extensions", "")
        assert "Sec-WebSocket-Extensions" not in ws.response.headers
    ws2 = dashboard(server.url, s["id"])
    try:
        assert ws2.response is not None
        assert "Sec-WebSocket-Extensions" not in ws2.response.headers
    finally:
        ws2.close()
