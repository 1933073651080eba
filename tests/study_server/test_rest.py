"""Experimenter REST against a real uvicorn server and a real Zenoh router."""

from __future__ import annotations

import base64
import csv
import io
import json
import threading

import httpx
import pytest
import zenoh
from sqlalchemy import text

from services.common import bus
from services.common.keys import session_wildcard
from services.common.messages import (
    Advice,
    AdviceRequest,
    CameraFrame,
    Control,
    FaceAUs,
    Handover,
    State,
)
from services.study_server.config import ServerSettings
from storage.db import make_engine

from .conftest import (
    TOKEN,
    Collector,
    ThreadServer,
    new_session,
    publish_when_recorded,
    wait_until,
    zsettings,
)

pytestmark = pytest.mark.integration


@pytest.mark.parametrize("method,path", [
    ("GET", "/api/participants"), ("POST", "/api/participants"), ("GET", "/api/sessions"),
    ("POST", "/api/sessions"), ("GET", "/api/sessions/s-x"), ("POST", "/api/sessions/s-x/start"),
    ("GET", "/api/sessions/s-x/events"), ("GET", "/api/sessions/s-x/export?format=csv"),
    ("GET", "/api/protocols"), ("GET", "/api/variants"), ("DELETE", "/api/participants/1"),
])
def test_every_experimenter_endpoint_needs_the_token(server: ThreadServer, method: str,
                                                     path: str) -> None:
    for headers in ({}, {"Authorization": "Bearer wrong-token-0123456789"},
                    {"Authorization": f"Basic {TOKEN}"}, {"Authorization": f"Bearer {TOKEN}x"}):
        r = httpx.request(method, server.url + path, headers=headers, json={})
        assert r.status_code == 401, (headers, r.text)
        assert r.headers["www-authenticate"] == "Bearer"
        assert "token" in r.json()["detail"] and r.json()["code"] == "unauthorized"


def test_the_pages_rules_are_the_servers_own(server: ThreadServer) -> None:
    """/pages/rules.js (imported by every page, public: it holds no secret) is made from the
    server's constants: the pages write none of them again."""
    from services.study_server.api.routes._ws import POLICY
    from services.study_server.guards import CLOSE_IN_USE, CLOSE_MOVED, DEVICE
    from services.study_server.schemas import JOIN_CODE_PATTERN

    r = httpx.get(server.url + "/pages/rules.js")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/javascript")
    head, rules = "export const RULES = Object.freeze(", r.text.splitlines()[-1]
    assert rules.startswith(head) and rules.endswith(");")
    assert json.loads(rules[len(head):-2]) == {
        "device_pattern": DEVICE.pattern, "join_code_pattern": JOIN_CODE_PATTERN,
        "give_up_close_codes": [POLICY, CLOSE_MOVED]}
    assert CLOSE_IN_USE not in (POLICY, CLOSE_MOVED)  # another device holds it: tried again


def test_pages_openapi_and_health_are_public(server: ThreadServer) -> None:
    assert httpx.get(server.url + "/healthz").json() == {"ok": True}
    spec = httpx.get(server.url + "/openapi.json").json()
    assert "/api/sessions/{session_id}/export" in spec["paths"]
    assert httpx.get(server.url + "/docs").status_code == 200
    page = httpx.get(server.url + "/")
    assert page.status_code == 200 and "text/html" in page.headers["content-type"]
    assert page.headers["referrer-policy"] == "no-referrer"  # tablet URLs hold join codes
    assert page.headers["x-frame-options"] == "DENY"
    # cross-origin isolated pages: the fine clock of the RT's timing (docs/PROTOCOL.md)
    assert page.headers["cross-origin-opener-policy"] == "same-origin"
    assert page.headers["cross-origin-embedder-policy"] == "require-corp"
    assert "cross-origin-embedder-policy" not in httpx.get(server.url + "/docs").headers
    assert httpx.get(server.url + "/tablet/ZZZZZZZZ").status_code == 404
    assert httpx.get(server.url + "/tablet/../../etc").status_code == 404


def test_validation_errors_name_the_field(api: httpx.Client) -> None:
    r = api.post("/api/participants", json={"code": "has space"})
    assert r.status_code == 422 and r.json()["code"] == "invalid"  # FastAPI's shape + code
    assert r.json()["detail"][0]["loc"] == ["body", "code"]
    r = api.post("/api/participants", json={"code": "P1", "name": "Alice"})
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "name"]
    r = api.post("/api/participants", content=b"{not json", headers={"content-type":
                                                                       "application/json"})
    assert r.status_code == 422
    r = api.post("/api/sessions", json={"participant_id": "one", "protocol": "ex1a"})
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "participant_id"]
    r = api.post("/api/sessions", json={"participant_id": 1})
    assert r.status_code == 422 and ["body", "protocol"] in [e["loc"] for e in r.json()["detail"]]
    p = api.post("/api/participants", json={"code": "val-1"}).json()
    for field, body in (("participant_id", {"participant_id": 99999, "protocol": "ex1a"}),
                        ("protocol", {"participant_id": p["id"], "protocol": "no-such"}),
                        ("variant", {"participant_id": p["id"], "protocol": "ex1a",
                                     "variant": "no-such-variant"}),
                        ("seed", {"participant_id": p["id"], "protocol": "ex1a", "seed": -1})):
        r = api.post("/api/sessions", json=body)
        assert r.status_code == 422 and r.json()["code"] == "invalid", (field, r.text)
        assert r.json()["detail"][0]["loc"] == ["body", field], r.text
    r = api.get("/api/sessions/bad*id")
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["path", "session_id"]
    r = api.get("/api/sessions/s-x/export", params={"format": "xml"})
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["query", "format"]


def test_huge_integers_and_non_finite_numbers_give_422(api: httpx.Client) -> None:
    s = new_session(api, "P-huge")
    big = 2**64
    for path, params in ((f"/api/sessions/{s['id']}/events", {"after_seq": big}),
                         (f"/api/sessions/{s['id']}/frames", {"after_seq": big}),
                         ("/api/sessions", {"participant_id": big})):
        r = api.get(path, params=params)
        assert r.status_code == 422, (path, r.text)
        assert r.json()["detail"][0]["loc"][0] == "query"
    assert api.get(f"/api/sessions/{s['id']}/frames/{big}").status_code == 422
    r = api.post("/api/sessions", json={"participant_id": big, "protocol": "ex1a"})
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "participant_id"]
    r = api.post("/api/participants", json={"code": "P-huge-2", "study_id": big})
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "study_id"]
    r = api.post(f"/api/sessions/{s['id']}/start", json={"run": big})
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "run"]


def test_oversized_body_is_refused(api: httpx.Client) -> None:
    r = api.post("/api/participants", json={"code": "x" * 20_000})
    assert r.status_code == 413 and "limit" in r.json()["detail"]
    assert r.json()["code"] == "too_large"

    def chunks():  # no Content-Length: the streamed body is counted
        for _ in range(20):
            yield b" " * 1000

    r = api.post("/api/participants", content=chunks(),
                 headers={"content-type": "application/json"})
    assert r.status_code == 413


def test_create_participant_and_session(api: httpx.Client, server: ThreadServer) -> None:
    s = new_session(api, "P-create")
    assert s["status"] == "created" and s["protocol"] == "ex1a" and s["seed"] == 3
    assert len(s["join_code"]) == 8
    assert s["tablet_url"] == f"{server.url}/tablet/{s['join_code']}"
    assert s["variant"]  # the protocol's default or lunaa-bcr
    r = api.post("/api/participants", json={"code": "P-create"})
    assert r.status_code == 409 and "exists" in r.json()["detail"]
    assert r.json()["code"] == "duplicate"
    assert "P-create" in [p["code"] for p in api.get("/api/participants").json()]
    assert api.get(f"/api/sessions/{s['id']}").json()["join_code"] == s["join_code"]
    assert s["id"] in [x["id"] for x in api.get("/api/sessions").json()]
    r = api.get("/api/sessions/s-doesnotexist")
    assert r.status_code == 404 and r.json()["code"] == "not_found"
    r = api.delete("/api/sessions")  # FastAPI's own errors carry a code too
    assert r.status_code == 405 and r.json() == {"detail": "Method Not Allowed", "code": "error"}
    assert httpx.get(s["tablet_url"]).status_code == 200
    protocols = api.get("/api/protocols").json()
    assert {"ex1a", "ex1b", "ex2"} <= {p["name"] for p in protocols}
    assert all("instructions" in p and "feedback" in p for p in protocols)
    from services.learner.config import all_variants

    assert api.get("/api/variants").json() == all_variants()  # the form's choices
    assert s["commands"] == ["start", "stop"]  # what the status allows, from the server


def test_participant_kind_in_participants_and_sessions(api: httpx.Client) -> None:
    real = new_session(api, "P-kind-real")
    p = api.post("/api/participants", json={"code": "P-kind-sim", "kind": "simulated"})
    assert p.status_code == 201 and p.json()["kind"] == "simulated"
    sim = api.post("/api/sessions", json={"participant_id": p.json()["id"],
                                          "protocol": "ex1a"}).json()
    kinds = {x["code"]: x["kind"] for x in api.get("/api/participants").json()}
    assert kinds["P-kind-real"] == "real" and kinds["P-kind-sim"] == "simulated"
    listed = {x["id"]: x["participant_kind"] for x in api.get("/api/sessions").json()}
    assert listed[real["id"]] == "real" and listed[sim["id"]] == "simulated"
    assert real["participant_kind"] == "real" and sim["participant_kind"] == "simulated"
    assert api.get(f"/api/sessions/{sim['id']}").json()["participant_kind"] == "simulated"
    r = api.post("/api/participants", json={"code": "P-kind-x", "kind": "robot"})
    assert r.status_code == 422 and "kind" in r.text


def test_control_is_published_on_zenoh_and_follows_the_status(api: httpx.Client,
                                                              peer: zenoh.Session,
                                                              router: str) -> None:
    s = new_session(api, "P-control", protocol="ex2")
    seen = Collector(peer, session_wildcard(s["id"]).replace("/**", "/control"), router)
    try:
        assert api.post(f"/api/sessions/{s['id']}/pause").status_code == 409
        r = api.post(f"/api/sessions/{s['id']}/start")
        assert r.status_code == 200 and r.json()["status"] == "running"
        c = seen.get()
        assert isinstance(c, Control) and c.command == "start"
        assert (c.session_id, c.protocol, c.seed, c.participant_id) == (s["id"], "ex2", 3,
                                                                        "P-control")
        assert api.post(f"/api/sessions/{s['id']}/start").status_code == 409
        # the robot's last recorded state: a resume names its episode (robot_sim re-attach),
        # and hands it over with its pending request and the advice given for it (a learner
        # that lost the session takes it up there)
        publish_when_recorded(peer, State(session_id=s["id"], episode=2, step=1, state_id=3,
                                          actions=[0, 1]))
        publish_when_recorded(peer, AdviceRequest(session_id=s["id"], request_id="r-pend",
                                                  state_id=3, options=[0, 1], episode=2, step=1))
        publish_when_recorded(peer, Advice(session_id=s["id"], request_id="r-pend", action=1,
                                           response_time_ms=900))
        wait_until(lambda: len(api.get(f"/api/sessions/{s['id']}/events", params={
            "topic": ["state", "advice_request", "advice"]}).json()) == 3, what="3 recorded")
        for cmd, status in (("pause", "paused"), ("resume", "running"), ("stop", "stopped")):
            r = api.post(f"/api/sessions/{s['id']}/{cmd}")
            assert r.status_code == 200 and r.json()["status"] == status
            c = seen.get()
            assert isinstance(c, Control) and c.command == cmd
            assert c.episode == (2 if cmd == "resume" else None)
            h = c.handover
            assert (h is not None) == (cmd == "resume")
            if h is not None:
                assert (h.state.episode, h.state.step, h.state.state_id) == (2, 1, 3)
                assert h.request is not None and h.request.request_id == "r-pend"
                assert h.advice is not None and h.advice.action == 1 and h.certainty is None
        r = api.post(f"/api/sessions/{s['id']}/resume")
        assert r.status_code == 409 and "stopped" in r.json()["detail"]
        assert r.json()["code"] == "status_conflict"
        assert api.post(f"/api/sessions/{s['id']}/jump").status_code == 422
        # the recorder kept the controls as events
        def controls() -> list[dict] | None:
            got = api.get(f"/api/sessions/{s['id']}/events", params={"topic": "control"}).json()
            return got if len(got) >= 4 else None

        events = wait_until(controls, what="4 controls recorded")
        assert [e["payload"]["command"] for e in events] == ["start", "pause", "resume", "stop"]
    finally:
        seen.close()


def test_a_handover_is_the_step_no_action_answered() -> None:
    """The resume's handover from the recorded events: none once an action answered the last
    state; the last request of that step (recorded before or after the state), its advice."""
    from services.study_server.handover import handover_at as _handover

    st = State(session_id="s-h", episode=1, step=2, state_id=4, actions=[0, 2])

    def req(rid: str, step: int = 2) -> dict[str, object]:
        return AdviceRequest(session_id="s-h", request_id=rid, state_id=4, options=[0, 2],
                             episode=1, step=step).model_dump(mode="json")

    act = {"session_id": "s-h", "episode": 1, "step": 2, "state_id": 4, "action": 2}
    assert _handover(st, [("advice_request", req("r1")), ("action", act)]) is None
    assert _handover(st, []) == Handover(state=st)
    h = _handover(st, [("advice_request", req("r0", step=1)), ("advice_request", req("r1")),
                       ("advice", {"session_id": "s-h", "request_id": "r0", "action": 0,
                                   "response_time_ms": 5})])
    assert h is not None and h.request is not None and h.request.request_id == "r1"
    assert h.advice is None  # r0's advice is not r1's


def test_a_stop_keeps_what_the_recorder_heard_before_it(server: ThreadServer,
                                                        api: httpx.Client,
                                                        peer: zenoh.Session) -> None:
    """The recorder gathers what it hears before committing it, and a stopped session takes
    no more events: so the stop commits what was heard before it first. Here the recorder
    gathers for 2 s, so the states are heard, not yet committed, when the stop comes (without
    the flush they were refused as ``session_ended``)."""
    s = new_session(api, "P-stop-flush")
    sid = s["id"]
    recorder = server.app.state.bridge.recorder
    gather, refused = recorder.gather_s, recorder.stats["rejected"].get("session_ended", 0)
    recorder.gather_s = 2.0  # the start (written ahead) is committed at once; then it gathers
    try:
        assert api.post(f"/api/sessions/{sid}/start").status_code == 200
        wait_until(lambda: recorder.stats["pending"] == 0, what="the start committed")
        before = recorder.received
        for step in range(5):
            publish_when_recorded(peer, State(session_id=sid, episode=0, step=step, state_id=2,
                                              actions=[0, 1]))
        wait_until(lambda: recorder.received >= before + 5, what="5 states heard")
        assert recorder.stats["pending"] > 0  # gathered, not committed yet
        r = api.post(f"/api/sessions/{sid}/stop")
        assert r.status_code == 200 and r.json()["status"] == "stopped"
    finally:
        recorder.gather_s = gather
        recorder.flush(5)  # a writer waiting with the 2 s takes the next event at once
    steps = [e["payload"]["step"] for e in
             api.get(f"/api/sessions/{sid}/events", params={"topic": "state"}).json()]
    assert steps == [0, 1, 2, 3, 4]
    assert recorder.stats["rejected"].get("session_ended", 0) == refused


def test_events_and_exports(api: httpx.Client, peer: zenoh.Session) -> None:
    s = new_session(api, "P-export")
    sid = s["id"]
    publish_when_recorded(peer, State(session_id=sid, episode=0, step=0, state_id=2,
                                      actions=[0, 1], action_names=["A", "B"],
                                      state_name='EMPTY,"quoted"'))
    publish_when_recorded(peer, AdviceRequest(session_id=sid, request_id="r1", state_id=2,
                                              options=[0, 1]))
    events = wait_until(lambda: (e := api.get(f"/api/sessions/{sid}/events").json())
                        and len(e) == 2 and e, what="2 events")
    assert [(e["seq"], e["topic"]) for e in events] == [(1, "state"), (2, "advice_request")]
    assert api.get(f"/api/sessions/{sid}/events", params={"after_seq": 1}).json()[0]["seq"] == 2
    assert [e["topic"] for e in api.get(f"/api/sessions/{sid}/events",
                                        params={"topic": "advice_request"}).json()] \
        == ["advice_request"]

    r = api.get(f"/api/sessions/{sid}/export", params={"format": "jsonl"})
    assert r.status_code == 200
    assert r.headers["content-disposition"] == f'attachment; filename="lunaa-{sid}.jsonl"'
    rows = [json.loads(line) for line in r.text.splitlines()]
    assert [row["seq"] for row in rows] == [1, 2]
    assert rows[0]["payload"]["state_name"] == 'EMPTY,"quoted"'

    r = api.get(f"/api/sessions/{sid}/export", params={"format": "csv"})
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/csv")
    assert r.headers["content-disposition"] == f'attachment; filename="lunaa-{sid}.csv"'
    table = list(csv.DictReader(io.StringIO(r.text)))
    assert [t["topic"] for t in table] == ["state", "advice_request"]
    assert json.loads(table[0]["payload"])["state_name"] == 'EMPTY,"quoted"'
    for bad in ("..%2F..%2Fetc%2Fpasswd", "a%22b", "s-nope"):
        assert api.get(f"/api/sessions/{bad}/export").status_code in (404, 422)


def test_withdrawal_deletes_the_participants_records_and_exports_leave_out_face_data(
        api: httpx.Client, peer: zenoh.Session, server: ThreadServer) -> None:
    s = new_session(api, "P-withdraw")
    sid, pid = s["id"], s["participant_id"]
    publish_when_recorded(peer, State(session_id=sid, episode=0, step=0, state_id=2,
                                      actions=[0, 1]))
    publish_when_recorded(peer, FaceAUs(session_id=sid, frame=1, capture_ms=1.0,
                                        confidence=0.9, success=True,
                                        intensities={"AU04": 2.0}))
    wait_until(lambda: len(api.get(f"/api/sessions/{sid}/events").json()) == 2, what="2 events")
    rows = api.get(f"/api/sessions/{sid}/export").text.splitlines()
    assert [json.loads(r)["topic"] for r in rows] == ["state"]  # no face data by default
    rows = api.get(f"/api/sessions/{sid}/export", params={"with_face": "true"}).text.splitlines()
    assert [json.loads(r)["topic"] for r in rows] == ["state", "face_aus"]
    assert api.post(f"/api/sessions/{sid}/start").status_code == 200
    r = api.delete(f"/api/participants/{pid}")
    assert r.status_code == 409 and "stop" in r.json()["detail"]  # not while it runs
    assert api.post(f"/api/sessions/{sid}/stop").status_code == 200
    wait_until(lambda: len(api.get(f"/api/sessions/{sid}/events").json()) >= 4,
               what="start and stop recorded")
    r = api.delete(f"/api/participants/{pid}")
    assert r.status_code == 200, r.text
    deleted = r.json()["deleted"]
    assert (deleted["sessions"], deleted["participant_id"]) == (1, pid)
    assert deleted["events"] >= 4
    assert api.get(f"/api/sessions/{sid}").status_code == 404
    assert "P-withdraw" not in [p["code"] for p in api.get("/api/participants").json()]
    assert api.delete(f"/api/participants/{pid}").status_code == 404
    assert api.delete(f"/api/participants/{2**64}").status_code == 422
    engine = make_engine(server.settings.db_url)  # the database itself, SQLite or PostgreSQL
    try:
        with engine.connect() as c:
            assert c.execute(text("SELECT count(*) FROM events WHERE session_id = :s"),
                             {"s": sid}).scalar() == 0
            (actor, detail), = c.execute(text("SELECT actor, detail FROM audit_log WHERE "
                                              "action = 'participant_deleted'")).all()
    finally:
        engine.dispose()
    detail = detail if isinstance(detail, str) else json.dumps(detail)  # JSON text on SQLite
    assert actor.startswith("api ") and "P-withdraw" not in detail


def test_concurrent_starts_give_one_200_and_one_control(api: httpx.Client,
                                                        server: ThreadServer) -> None:
    """A double click or two dashboards: the database's conditional UPDATE lets one start win."""
    s = new_session(api, "P-race")
    n = 5
    barrier = threading.Barrier(n)
    codes: list[int] = []

    def start() -> None:
        with httpx.Client(base_url=server.url, headers={"Authorization": f"Bearer {TOKEN}"},
                          timeout=10) as c:
            barrier.wait()
            codes.append(c.post(f"/api/sessions/{s['id']}/start").status_code)

    threads = [threading.Thread(target=start) for _ in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(20)
    assert sorted(codes) == [200] + [409] * (n - 1), codes
    assert api.get(f"/api/sessions/{s['id']}").json()["commands"] == ["pause", "stop"]
    # A stop published after every start answered: once it is recorded, so is any start that
    # was published before it (one publisher, one key: Zenoh keeps their order).
    assert api.post(f"/api/sessions/{s['id']}/stop").status_code == 200

    def controls() -> list[str] | None:
        got = [e["payload"]["command"] for e in
               api.get(f"/api/sessions/{s['id']}/events", params={"topic": "control"}).json()]
        return got if "stop" in got else None

    assert wait_until(controls, what="the stop recorded") == ["start", "stop"]
    assert api.get(f"/api/sessions/{s['id']}").json()["commands"] == []


def _frame(sid: str, data: bytes, episode: int = 0, step: int = 0) -> CameraFrame:
    return CameraFrame(session_id=sid, episode=episode, step=step, width=4, height=3,
                       encoding="jpeg", image=data)


def test_camera_frames_are_listed_but_not_kept_by_default(api: httpx.Client,
                                                          peer: zenoh.Session) -> None:
    sid = new_session(api, "P-cam-off")["id"]
    publish_when_recorded(peer, _frame(sid, b"\xff\xd8 not kept"))
    [f] = wait_until(lambda: api.get(f"/api/sessions/{sid}/frames").json(), what="a frame")
    assert (f["episode"], f["step"], f["encoding"], f["stored"]) == (0, 0, "jpeg", False)
    r = api.get(f"/api/sessions/{sid}/frames/{f['seq']}")
    assert r.status_code == 404 and "--record-camera" in r.json()["detail"]
    assert r.json()["code"] == "not_kept"
    r = api.get(f"/api/sessions/{sid}/frames/999")
    assert r.status_code == 404 and r.json()["code"] == "not_found"
    assert api.get("/api/sessions/s-nope/frames").status_code == 404


def test_record_camera_keeps_the_frames_the_participant_saw(db_url: str) -> None:
    """With --record-camera the images are in the database and come back byte for byte."""
    endpoint = bus.free_tcp_endpoint()  # a router of its own: no other recorder subscribes
    router = bus.open_router(endpoint)
    srv = ThreadServer(ServerSettings(db_url=db_url, token=TOKEN,
                                      zenoh=zsettings(endpoint), record_camera=True))
    try:
        with bus.open_session(zsettings(endpoint)) as z, \
                httpx.Client(base_url=srv.url, headers={"Authorization": f"Bearer {TOKEN}"},
                             timeout=10) as c:
            sid = new_session(c, "P-cam-on")["id"]
            images = [bytes([0xFF, 0xD8, i]) * 50 for i in range(3)]
            for i, image in enumerate(images):
                publish_when_recorded(z, _frame(sid, image, episode=i // 2, step=i % 2))
            frames = wait_until(lambda: (got := c.get(f"/api/sessions/{sid}/frames").json())
                                and len(got) == 3 and got, what="3 frames recorded")
            assert [(f["episode"], f["step"], f["stored"]) for f in frames] == \
                [(0, 0, True), (0, 1, True), (1, 0, True)]
            for f, image in zip(frames, images, strict=True):
                r = c.get(f"/api/sessions/{sid}/frames/{f['seq']}")
                assert r.status_code == 200 and r.content == image
                assert r.headers["content-type"] == "image/jpeg"
            after = c.get(f"/api/sessions/{sid}/frames",
                          params={"after_seq": frames[0]["seq"], "limit": 1}).json()
            assert [f["seq"] for f in after] == [frames[1]["seq"]]
            assert httpx.get(f"{srv.url}/api/sessions/{sid}/frames/1").status_code == 401
            # the raw export leaves the images out unless asked (as face data is): the three
            # camera events keep their metadata (camera_format once each), not their images
            for fmt in ("jsonl", "csv"):
                text = c.get(f"/api/sessions/{sid}/export", params={"format": fmt}).text
                assert "data_b64" not in text and text.count("camera_format") == 3, text[:500]
            rows = c.get(f"/api/sessions/{sid}/export",
                         params={"with_camera": "true"}).text.splitlines()
            got = [base64.b64decode(json.loads(r)["payload"]["data_b64"]) for r in rows]
            assert got == images
    finally:
        srv.stop()
        router.close()


def test_a_session_id_encode_session_id_makes_is_a_valid_path(api: httpx.Client) -> None:
    """One id rule (services/common/ids.py): ``%XX`` escapes are part of a session id, so the
    REST path takes them (404 for a session that does not exist, not 422), and a longer id
    than a key chunk may hold is refused."""
    from urllib.parse import quote

    from services.common.keys import MAX_ID_LENGTH, encode_session_id

    sid = encode_session_id("lab/2024 P07")
    assert "%" in sid
    r = api.get(f"/api/sessions/{quote(sid, safe='')}")
    assert r.status_code == 404 and sid in r.json()["detail"], r.text
    assert api.get("/api/sessions/" + "a" * (MAX_ID_LENGTH + 1)).status_code == 422
    assert api.get("/api/sessions/bad%20id").status_code == 422
