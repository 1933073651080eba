"""Studies over the real server (uvicorn, Zenoh router, SQLite file / PostgreSQL): enrolment,
the visit's steps on the tablet REST (consent first, answers one row per item, 422s naming
the item, a run's session made and started by the Begin, breaks waiting for the
experimenter's continue, resume after a reload), abandon / withdraw and the audit."""

from __future__ import annotations

import uuid
from collections.abc import Iterator
from typing import Any

import httpx
import pytest
import zenoh
from sqlalchemy import select

from services.common import bus
from services.common.polling import wait_until
from storage import repo
from storage.db import make_engine, session_factory
from storage.models import Answer, AuditEntry, Consent, StudySession
from tests.study_server.conftest import ThreadServer


@pytest.fixture()
def tab(server: ThreadServer) -> Iterator[httpx.Client]:
    """The participant's tablet: no token."""
    with httpx.Client(base_url=server.url, timeout=10) as c:
        yield c


def _code() -> str:
    return f"S{uuid.uuid4().hex[:8]}"


def _db(server: ThreadServer) -> Any:
    engine = make_engine(server.settings.db_url)
    return engine, session_factory(engine)


def _enrol(api: httpx.Client, study: str) -> dict[str, Any]:
    r = api.post(f"/api/studies/{study}/visits", json={"code": _code()})
    assert r.status_code == 201, r.text
    return dict(r.json())


def _ok(r: httpx.Response) -> dict[str, Any]:
    assert r.status_code == 200, r.text
    return dict(r.json())


def test_studies_listed_with_their_conditions(api: httpx.Client) -> None:
    studies = {s["name"]: s for s in _ok_list(api.get("/api/studies"))}
    vc = studies["variant-comparison"]
    assert [c["name"] for c in vc["conditions"]] == ["bcr-ex1b-first", "bcr-ex2-first",
                                                     "tsc-ex1b-first", "tsc-ex2-first"]
    assert vc["conditions"][1]["order"] == ["ex2", "ex1b"] and vc["rule"] == "balanced"
    assert studies["lunaa-2022"]["consent_template"] is True
    assert api.get("/api/studies/nope").status_code == 404
    assert httpx.get(f"{api.base_url}/api/studies").status_code == 401


def _ok_list(r: httpx.Response) -> list[dict[str, Any]]:
    assert r.status_code == 200, r.text
    return list(r.json())


def test_a_lunaa_2022_visit_consent_answers_run_and_abandon(
        api: httpx.Client, tab: httpx.Client, server: ThreadServer) -> None:
    v = _enrol(api, "lunaa-2022")
    assert v["condition"] == "paper" and v["step_state"] == "consent"
    assert v["visit_url"].endswith(f"/visit/{v['join_code']}")
    path = f"/api/visit/{v['join_code']}"
    view = _ok(tab.get(path))
    assert view["step"]["consent"]["template"] is True
    assert "TEMPLATE" in view["step"]["consent"]["text"] and "condition" not in str(view)
    # nothing before consent: answers for the next step are refused, nothing stored
    r = tab.post(f"{path}/answers", json={"step_index": 1, "answers": {"gender": "male"}})
    assert r.status_code == 409 and r.json()["code"] == "step_conflict"
    r = tab.post(f"{path}/consent", json={"step_index": 0, "version": "v9", "given": True})
    assert r.status_code == 422
    view = _ok(tab.post(f"{path}/consent", json={"step_index": 0, "version": "template-1",
                                                 "given": True}))
    assert view["step_state"] == "questionnaire" and view["status"] == "in_progress"
    items = {i["id"]: i for i in view["step"]["questionnaire"]["items"]}
    assert [o["value"] for o in items["robot_contact"]["options"]] == [
        "never", "once", "2-5", "6-20", "more_than_20"]
    # out of range / not an option / missing required / unknown item: 422 naming each
    r = tab.post(f"{path}/answers", json={"step_index": 1, "answers": {
        "robot_contact": "often", "age_band": "18-24", "colour": "red"}})
    assert r.status_code == 422 and r.json()["code"] == "invalid"
    bad = {e["loc"][-1]: e["msg"] for e in r.json()["detail"]}
    assert set(bad) == {"robot_contact", "gender", "colour"}
    assert bad["gender"] == "required" and bad["robot_contact"].startswith("not an option")
    engine, factory = _db(server)
    try:
        with factory() as db:
            assert db.scalars(select(Answer).where(Answer.visit_id == v["id"])).all() == []
        view = _ok(tab.post(f"{path}/answers", json={"step_index": 1, "answers": {
            "robot_contact": "once", "age_band": "25-34", "gender": "female"}}))
        assert view["step"]["kind"] == "run" and view["step_state"] == "ready"
        assert view["step"]["run"]["session"] is None and view["step"]["run"]["instructions"]
        assert _ok(tab.get(path)) == view  # a reload: the same step
        # a stale page's second submit of the same step
        r = tab.post(f"{path}/answers", json={"step_index": 1, "answers": {
            "robot_contact": "once", "age_band": "25-34", "gender": "female"}})
        assert r.status_code == 409
        view = _ok(tab.post(f"{path}/run", json={"step_index": 2}))
        session = view["step"]["run"]["session"]
        assert session["status"] == "running" and session["active"] is True  # the page's cue
        assert session["tablet_path"].endswith(f"?visit={v['join_code']}")
        again = _ok(tab.post(f"{path}/run", json={"step_index": 2}))  # idempotent
        assert again["step"]["run"]["session"] == session
        exp = _ok(api.get(f"/api/visits/{v['id']}"))
        assert exp["step_state"] == "running" and exp["session"]["id"]
        assert exp["commands"] == ["abandon", "withdraw"]
        assert (exp["final"], exp["ended_early"]) == (False, False) and view["final"] is False
        with factory() as db:
            s = db.get(StudySession, exp["session"]["id"])
            assert s is not None and (s.visit_id, s.visit_step, s.protocol, s.variant) == (
                v["id"], 2, "ex1a", "lunaa-bcr")
            answers = db.scalars(select(Answer).where(Answer.visit_id == v["id"])
                                 .order_by(Answer.item)).all()
            assert [(a.item, a.value) for a in answers] == [
                ("age_band", "25-34"), ("gender", "female"), ("robot_contact", "once")]
        gone = _ok(api.post(f"/api/visits/{v['id']}/abandon", json={"reason": "fire alarm"}))
        assert gone["status"] == "abandoned" and gone["sessions"][0]["status"] == "stopped"
        assert (gone["final"], gone["ended_early"]) == (True, True)
        assert _ok(tab.get(path))["ended_text"] and _ok(tab.get(path))["final"] is True
        assert api.post(f"/api/visits/{v['id']}/abandon").status_code == 409
        audit = _ok_list(api.get("/api/studies/lunaa-2022/assignments"))
        mine = [(a["event"], a["reason"]) for a in audit if a["visit_id"] == v["id"]]
        assert mine[0][0] == "assigned" and mine[1:] == [("freed", "fire alarm")]
        assert audit[0]["counts"]["paper"].keys() >= {"completed", "active", "counted"}
    finally:
        engine.dispose()


def test_refusal_ends_the_visit_with_an_audit_row_and_nothing_recorded(
        api: httpx.Client, tab: httpx.Client, server: ThreadServer) -> None:
    v = _enrol(api, "variant-comparison")
    path = f"/api/visit/{v['join_code']}"
    view = _ok(tab.post(f"{path}/consent", json={"step_index": 0, "version": "template-1",
                                                 "given": False}))
    assert view["status"] == "refused" and view["step"] is None and view["ended_text"]
    engine, factory = _db(server)
    try:
        with factory() as db:
            assert db.scalars(select(Consent).where(Consent.visit_id == v["id"])).all() == []
            rows = [a for a in db.scalars(select(AuditEntry)) if a.action == "consent_refused"
                    and a.detail.get("visit_id") == v["id"]]
            assert len(rows) == 1
    finally:
        engine.dispose()
    audit = _ok_list(api.get("/api/studies/variant-comparison/assignments"))
    assert [a["event"] for a in audit if a["visit_id"] == v["id"]] == ["assigned", "freed"]
    assert tab.get("/api/visit/ZZZZZZZZ").status_code == 404


def test_runs_break_continue_and_an_interrupted_run_continued(
        api: httpx.Client, tab: httpx.Client, server: ThreadServer) -> None:
    """variant-comparison: a finished run moves the visit on (noticed on the next read); the
    break waits for the experimenter; a stopped run is continued with a new session."""
    v = _enrol(api, "variant-comparison")
    path = f"/api/visit/{v['join_code']}"
    _ok(tab.post(f"{path}/consent", json={"step_index": 0, "version": "template-1",
                                          "given": True}))
    _ok(tab.post(f"{path}/answers", json={"step_index": 1, "answers": {"robot_contact":
                                                                       "never"}}))
    first = _ok(tab.post(f"{path}/run", json={"step_index": 2}))["step"]["run"]["session"]
    engine, factory = _db(server)
    try:
        sid = _ok(api.get(f"/api/visits/{v['id']}"))["session"]["id"]
        assert first["status"] == "running"
        with factory() as db:  # what the bridge does once the last episode is committed
            repo.set_status(db, session_id=sid, status="finished")
        view = _ok(tab.get(path))
        assert view["step"]["kind"] == "break" and view["step_state"] == "waiting"
        assert view["waits"] is True  # the page asks again until the experimenter continues
        assert tab.post(f"{path}/run", json={"step_index": 3}).status_code == 409
        assert _ok(api.get(f"/api/visits/{v['id']}"))["commands"][0] == "continue"
        after = _ok(api.post(f"/api/visits/{v['id']}/continue"))
        assert after["step_index"] == 4 and after["step_state"] == "ready"
        assert _ok(tab.get(path))["waits"] is False
        assert api.post(f"/api/visits/{v['id']}/continue").status_code == 409
        _ok(tab.post(f"{path}/run", json={"step_index": 4}))
        sid2 = _ok(api.get(f"/api/visits/{v['id']}"))["session"]["id"]
        _ok(api.post(f"/api/sessions/{sid2}/stop"))  # the experimenter stopped the run
        stopped = _ok(tab.get(path))
        assert stopped["step_state"] == "interrupted" and stopped["waits"] is True
        assert stopped["step"]["run"]["session"]["active"] is False
        cont = _ok(api.post(f"/api/visits/{v['id']}/continue"))
        assert cont["step_state"] == "ready" and cont["session"]["id"] != sid2
        _ok(tab.post(f"{path}/run", json={"step_index": 4}))
        with factory() as db:
            repo.set_status(db, session_id=cont["session"]["id"], status="finished")
        view = _ok(tab.get(path))
        assert view["step"]["kind"] == "questionnaire" and view["step"]["id"] == "post"
        r = tab.post(f"{path}/answers", json={"step_index": 5, "answers": {
            "robot_listened": 6, "unsure_count": 3}})
        assert r.status_code == 422
        assert [e["loc"][-1] for e in r.json()["detail"]] == ["robot_listened"]
        assert "out of range 1..5" in r.json()["detail"][0]["msg"]
        done = _ok(tab.post(f"{path}/answers", json={"step_index": 5, "answers": {
            "robot_listened": 4, "unsure_count": 3, "unsure_moments": ["filling", "colour"]}}))
        assert done["status"] == "completed" and done["step"]["kind"] == "end"
        assert done["final"] is True  # what lunaa simulate's driver reads, not the status list
        exp = _ok(api.get(f"/api/visits/{v['id']}"))
        assert (exp["final"], exp["ended_early"]) == (True, False)
        assert [s["step_index"] for s in exp["sessions"]] == [2, 4, 4]
        assert {c["name"]: c["completed"] for c in _ok(api.get(
            "/api/studies/variant-comparison"))["conditions"]}[exp["condition"]] >= 1
        # the participant's deletion: answers and consent gone, the visit's shell withdrawn
        pid = exp["participant_id"]
        deleted = _ok(api.delete(f"/api/participants/{pid}"))["deleted"]
        assert deleted["answers"] == 4 and deleted["consents"] == 1
        shell = _ok(api.get(f"/api/visits/{v['id']}"))
        assert shell["status"] == "withdrawn" and shell["participant_id"] is None
        assert shell["ended_early"] is True
    finally:
        engine.dispose()


def test_reassignment_is_audited_and_only_before_any_run(api: httpx.Client,
                                                         tab: httpx.Client) -> None:
    v = _enrol(api, "variant-comparison")
    assert "reassign" in v["commands"]
    again = _ok(api.post(f"/api/visits/{v['id']}/reassign", json={"reason": "wrong booth"}))
    audit = [a for a in _ok_list(api.get("/api/studies/variant-comparison/assignments"))
             if a["visit_id"] == v["id"]]
    assert [a["event"] for a in audit] == ["assigned", "reassigned"]
    assert audit[1]["result"] == again["condition"]
    assert audit[1]["reason"].startswith("wrong booth: fewest counted")
    assert sum(c["counted"] for c in audit[1]["counts"].values()) == \
        sum(c["counted"] for c in audit[0]["counts"].values())  # its own slot left out
    path = f"/api/visit/{v['join_code']}"
    _ok(tab.post(f"{path}/consent", json={"step_index": 0, "version": "template-1",
                                          "given": True}))
    _ok(tab.post(f"{path}/answers", json={"step_index": 1, "answers": {"robot_contact":
                                                                       "6-20"}}))
    _ok(tab.post(f"{path}/run", json={"step_index": 2}))
    r = api.post(f"/api/visits/{v['id']}/reassign")
    assert r.status_code == 409 and r.json()["code"] == "step_conflict"
    _ok(api.post(f"/api/visits/{v['id']}/abandon"))


def test_a_lab_with_stations_runs_each_visit_at_its_own(api: httpx.Client, tab: httpx.Client,
                                                       peer: zenoh.Session) -> None:
    """With live stations a visit names its station at enrolment (422 otherwise); its run
    starts there; a station busy with another visit's run refuses the Begin (409), and the
    experimenter's continue can move the visit to a free one."""
    held = [*bus.declare_tokens(peer, "robot_sim", "v-ra", "vbooth-a"),
            *bus.declare_tokens(peer, "robot_sim", "v-rb", "vbooth-b")]
    try:
        wait_until(lambda: {"vbooth-a", "vbooth-b"} <= {s["name"] for s in api.get(
            "/api/stations").json()}, 10, "both stations")
        r = api.post("/api/studies/lunaa-2022/visits", json={"code": _code()})
        assert r.status_code == 422 and "this lab has stations" in r.text
        r = api.post("/api/studies/lunaa-2022/visits", json={"code": _code(),
                                                             "station": "vbooth-z"})
        assert r.status_code == 422 and "unknown station 'vbooth-z'" in r.text
        one, two = (_ok_created(api.post("/api/studies/lunaa-2022/visits", json={
            "code": _code(), "station": "vbooth-a"})) for _ in range(2))
        for v in (one, two):
            path = f"/api/visit/{v['join_code']}"
            _ok(tab.post(f"{path}/consent", json={"step_index": 0, "version": "template-1",
                                                  "given": True}))
            _ok(tab.post(f"{path}/answers", json={"step_index": 1, "answers": {
                "robot_contact": "never", "age_band": "18-24", "gender": "male"}}))
        _ok(tab.post(f"/api/visit/{one['join_code']}/run", json={"step_index": 2}))
        assert _ok(api.get(f"/api/visits/{one['id']}"))["session"]["status"] == "running"
        r = tab.post(f"/api/visit/{two['join_code']}/run", json={"step_index": 2})
        assert r.status_code == 409 and r.json()["code"] == "station_refused"
        # the refused Begin left a created session; the experimenter stops it and moves the
        # visit: continue makes a new session at the free station
        sid = _ok(api.get(f"/api/visits/{two['id']}"))["session"]["id"]
        _ok(api.post(f"/api/sessions/{sid}/stop"))
        moved = _ok(api.post(f"/api/visits/{two['id']}/continue",
                             json={"station": "vbooth-b"}))
        assert moved["station"] == "vbooth-b" and moved["step_state"] == "ready"
        view = _ok(tab.post(f"/api/visit/{two['join_code']}/run", json={"step_index": 2}))
        assert view["step"]["run"]["session"]["status"] == "running"
        s = _ok(api.get(f"/api/visits/{two['id']}"))["session"]
        assert _ok(api.get(f"/api/sessions/{s['id']}"))["station"] == "vbooth-b"
        for v in (one, two):
            _ok(api.post(f"/api/visits/{v['id']}/abandon"))
    finally:
        for t in held:
            t.undeclare()
        wait_until(lambda: not {"vbooth-a", "vbooth-b"} & {s["name"] for s in api.get(
            "/api/stations").json()}, 10, "the stations to go")


def _ok_created(r: httpx.Response) -> dict[str, Any]:
    assert r.status_code == 201, r.text
    return dict(r.json())


def test_ten_booths_enrolling_at_once_over_rest(server: ThreadServer) -> None:
    """10 enrolments POSTed at the same instant (10 clients, the server's worker threads):
    10 distinct visits whose audit rows each saw one more counted visit than the one before
    (no two saw the same counts)."""
    import threading

    codes = [_code() for _ in range(10)]
    barrier = threading.Barrier(len(codes))
    answers: dict[str, httpx.Response] = {}

    def enrol(code: str) -> None:
        with httpx.Client(base_url=server.url, timeout=30,
                          headers={"Authorization": f"Bearer {server.settings.token}"}) as c:
            barrier.wait()
            answers[code] = c.post("/api/studies/variant-comparison/visits",
                                   json={"code": code})

    threads = [threading.Thread(target=enrol, args=(c,)) for c in codes]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert sorted(r.status_code for r in answers.values()) == [201] * 10, \
        [r.text for r in answers.values() if r.status_code != 201]
    ids = {r.json()["id"] for r in answers.values()}
    assert len(ids) == 10
    with httpx.Client(base_url=server.url, timeout=10,
                      headers={"Authorization": f"Bearer {server.settings.token}"}) as c:
        audit = [a for a in _ok_list(c.get("/api/studies/variant-comparison/assignments"))
                 if a["visit_id"] in ids and a["event"] == "assigned"]
        seen = [sum(n["counted"] for n in a["counts"].values()) for a in audit]
        assert seen == list(range(seen[0], seen[0] + 10))
        for vid in ids:
            _ok(c.post(f"/api/visits/{vid}/abandon"))


LAB_STUDY = """
name: lab-study
version: "1"
title: A lab's own study
ethics_reference: TEST-1
consent: {version: "1", text: "I agree to take part."}
steps:
  - {id: consent, kind: consent}
  - {id: part, kind: run, protocol: labsort}
  - {id: end, kind: end}
conditions:
  - {name: only, target: 1}
"""


def test_a_run_of_a_lab_protocol_gets_that_files_variant(router: str, tmp_path: Any) -> None:
    """A run step naming a protocol of the lab's directory, with no variant on its step or
    condition: its session gets the variant that protocol file names (the file was looked
    for among the packaged ones only, so Begin failed)."""
    from pathlib import Path

    from services import protocols
    from services.study_server.config import ServerSettings
    from tests.study_server.conftest import TOKEN, zsettings

    lab = Path(tmp_path)
    (lab / "protocols").mkdir()
    (lab / "studies").mkdir()
    ex1a = (Path(protocols.__file__).parent / "ex1a.yaml").read_text()
    assert "default_variant: lunaa-cr\n" in ex1a
    (lab / "protocols" / "labsort.yaml").write_text(ex1a.replace("name: ex1a", "name: labsort")
                                                    .replace("default_variant: lunaa-cr",
                                                             "default_variant: t-sc"))
    (lab / "studies" / "lab-study.yaml").write_text(LAB_STUDY)
    srv = ThreadServer(ServerSettings(db_url=f"sqlite:///{lab / 'lab.db'}", token=TOKEN,
                                      zenoh=zsettings(router), protocol_dir=lab / "protocols",
                                      study_dir=lab / "studies"))
    try:
        with httpx.Client(base_url=srv.url, headers={"Authorization": f"Bearer {TOKEN}"},
                          timeout=10) as api, httpx.Client(base_url=srv.url, timeout=10) as tab:
            v = _enrol(api, "lab-study")
            path = f"/api/visit/{v['join_code']}"
            _ok(tab.post(f"{path}/consent", json={"step_index": 0, "version": "1",
                                                  "given": True}))
            _ok(tab.post(f"{path}/run", json={"step_index": 1}))
            sid = _ok(api.get(f"/api/visits/{v['id']}"))["session"]["id"]
            s = _ok(api.get(f"/api/sessions/{sid}"))
            assert (s["protocol"], s["variant"]) == ("labsort", "t-sc")
    finally:
        srv.stop()
