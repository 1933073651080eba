"""SIGKILL the study server mid-session, start it again on the same database (a SQLite file, a
PostgreSQL database): nothing acked lost."""

from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import sqlite3
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import httpx
import pytest
from sqlalchemy import select

from services.common import bus
from services.common.keys import build_key
from services.common.messages import AdviceRequest, Message, State, encode
from services.common.settings import ZenohSettings
from services.study_server.frames import page_frame
from services.study_server.token import token_file
from storage.db import make_engine, session_factory
from storage.models import Event, StudySession
from tests.study_server.server_proc import ServerProc

from .conftest import (
    TOKEN,
    Collector,
    dashboard,
    free_port,
    new_session,
    publish_when_recorded,
    recv_json,
    tablet,
    wait_until,
)

pytestmark = [pytest.mark.integration, pytest.mark.slow]
ROOT = Path(__file__).resolve().parents[2]


def _state(sid: str, step: int) -> State:
    return State(session_id=sid, episode=0, step=step, state_id=step % 7, actions=[0, 1],
                 action_names=["GRASP", "GO-TO-BOX-1"], state_name=f"S{step % 7}")


def _request(sid: str, rid: str, step: int) -> AdviceRequest:
    return AdviceRequest(session_id=sid, request_id=rid, state_id=step % 7, options=[0, 1],
                         option_names=["GRASP", "GO-TO-BOX-1"], step=step)


def _advise(ws: Any, rid: str, action: int) -> None:
    ws.send(json.dumps({"type": "advice", "request_id": rid, "action": action,
                        "response_time_ms": 1500.0, "options_shown_at_ms": time.time() * 1e3,
                        "client_sent_at_ms": time.time() * 1e3}))


@pytest.fixture()
def router() -> Any:
    endpoint = bus.free_tcp_endpoint()
    r = bus.open_router(endpoint)
    yield endpoint
    r.close()


def test_sigkill_mid_session_loses_nothing_acknowledged(router: str, tmp_path: Path,
                                                        db_url: str) -> None:
    db = db_url
    log = tmp_path / "server.log"
    srv = ServerProc(db, router, log)
    text = log.read_text()
    assert re.search(rf"dashboard: http://127\.0\.0\.1:{srv.port}/", text), text
    # a token from the environment is never printed (nor written beside the database)
    assert TOKEN not in text and "from $LUNAA_EXPERIMENTER_TOKEN" in text
    # up (its lifespan ran): the start-up objects left the cyclic collector
    assert re.search(r"\[serve\] \d{5,} start-up objects frozen \(gc\.freeze\)", text), text
    with contextlib.chdir(ROOT):  # the server's working directory
        assert not token_file(db).exists()
    acked: list[tuple[int, str, dict[str, Any]]] = []  # what the dashboard saw (committed)
    acked_advice: list[str] = []
    with bus.open_session(ZenohSettings(mode="peer", connect=[router])) as z, srv.api() as api, \
            contextlib.ExitStack() as stack:
        s = new_session(api, "K-1")
        sid = s["id"]
        assert api.post(f"/api/sessions/{sid}/start").status_code == 200
        dash = stack.enter_context(dashboard(srv.url, sid))
        stop_dash = threading.Event()

        def watch() -> None:
            try:
                while not stop_dash.is_set():
                    f = page_frame(dash.recv(timeout=30))
                    if f["type"] == "event":
                        acked.append((f["seq"], f["topic"], f["payload"]))
            except Exception:  # noqa: BLE001 - the server was killed: the stream ends
                return

        watcher = threading.Thread(target=watch, daemon=True)
        watcher.start()
        with tablet(srv.url, s["join_code"]) as ws:
            recv_json(ws, "hello")
            for i in range(3):  # three answered requests
                publish_when_recorded(z, _state(sid, i))
                publish_when_recorded(z, _request(sid, f"r{i}", i))
                assert recv_json(ws, "advice_request")["request_id"] == f"r{i}"
                _advise(ws, f"r{i}", i % 2)
                assert recv_json(ws, "ack")["request_id"] == f"r{i}"
                acked_advice.append(f"r{i}")
            publish_when_recorded(z, _request(sid, "r-pending", 3))
            assert recv_json(ws, "advice_request")["request_id"] == "r-pending"
        # a steady stream of messages, and the kill lands in the middle of it
        pub = bus.declare_publisher(z, build_key(sid, "state"))
        streaming = threading.Event()
        sent = [0]

        def stream() -> None:
            step = 100
            while not streaming.is_set():
                pub.put(encode(_state(sid, step)))
                sent[0] += 1
                step += 1
                time.sleep(0.001)

        streamer = threading.Thread(target=stream, daemon=True)
        streamer.start()
        wait_until(lambda: len(acked) > 200, 20, "the stream to be recorded")
        srv.kill()
        streaming.set()
        streamer.join(5)
        pub.undeclare()
        stop_dash.set()
        watcher.join(5)

        # every acknowledged event is in the database, a SQLite file is intact
        if db.startswith("sqlite:///"):
            with sqlite3.connect(db.removeprefix("sqlite:///")) as con:
                assert con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
        fresh = make_engine(db)
        with session_factory(fresh)() as orm:
            rows = {e.seq: (e.topic, e.payload) for e in orm.scalars(
                select(Event).where(Event.session_id == sid))}
            row = orm.get(StudySession, sid)
            assert row is not None
            status, last_seq = row.status, row.last_seq
        fresh.dispose()
        assert len(acked) > 200
        for seq, topic, payload in acked:
            assert rows[seq] == (topic, payload), seq
        assert sorted(rows) == list(range(1, len(rows) + 1)) and last_seq == len(rows)
        advice_ids = [p["request_id"] for t, p in rows.values() if t == "advice"]
        assert advice_ids == acked_advice
        assert status == "running"
        n_before = len(rows)

        # start again on the same database: the session resumes, the tablet gets its question
        srv2 = ServerProc(db, router, log)
        try:
            with srv2.api() as api2:
                assert api2.get(f"/api/sessions/{sid}").json()["status"] == "running"
                seen = Collector(z, build_key(sid, "advice"), router)
                with tablet(srv2.url, s["join_code"]) as ws:
                    hello = recv_json(ws, "hello")
                    assert hello["status"] == "running"
                    req = recv_json(ws)
                    assert req["type"] == "advice_request" and req["request_id"] == "r-pending"
                    _advise(ws, "r-pending", 1)
                    assert recv_json(ws, "ack")["request_id"] == "r-pending"
                    msg: Message = seen.get(lambda m: m.request_id == "r-pending")  # type: ignore[attr-defined]
                    assert msg.action == 1  # type: ignore[attr-defined]
                    publish_when_recorded(z, _request(sid, "r-after", 5))
                    assert recv_json(ws, "advice_request")["request_id"] == "r-after"
                seen.close()
                # the tablet got the request live, before its commit (bridge._on_request)
                events = wait_until(lambda: (lambda ev: len(ev) >= 2 and ev)(api2.get(
                    f"/api/sessions/{sid}/events", params={"after_seq": n_before}).json()),
                    10, "the last request to be recorded")
                assert [e["seq"] for e in events] == list(range(n_before + 1,
                                                                n_before + 1 + len(events)))
                assert [e["topic"] for e in events] == ["advice", "advice_request"]
        finally:
            srv2.stop()
    assert "Traceback" not in log.read_text()


def test_up_starts_the_study_server_with_the_token(router: str, tmp_path: Path,
                                                   db_url: str) -> None:
    """``lunaa up --db URL`` on SQLite and PostgreSQL: the study server answers with the token
    it generated, which is kept (0600) beside the SQLite file or in the working directory."""
    listen = bus.free_tcp_endpoint()
    port = free_port()
    log = tmp_path / "up.log"
    env = {k: v for k, v in os.environ.items() if k != "LUNAA_EXPERIMENTER_TOKEN"}
    with open(log, "wb") as out:
        up = subprocess.Popen([sys.executable, "-m", "services.cli", "up", "--services", "",
                               "--listen", listen, "--port", str(port), "--db", db_url],
                              stdout=out, stderr=out, cwd=tmp_path,
                              env={**env, "PYTHONUNBUFFERED": "1"})
    try:
        # The dashboard line comes after the token's: once it is there, the token line is whole.
        def announced() -> str:
            text = log.read_text()
            return text if f"dashboard: http://127.0.0.1:{port}/" in text else ""

        text = wait_until(announced, 60, "the dashboard line")
        found = re.search(r"experimenter token \(generated\): (\S+)", text)
        assert found, text
        token = found.group(1)

        def ready() -> bool:
            try:
                return httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=1).is_success
            except httpx.HTTPError:
                return False

        wait_until(ready, 30, "the study server child")
        url = f"http://127.0.0.1:{port}/api/participants"
        auth = {"Authorization": f"Bearer {token}"}
        assert httpx.get(url, headers=auth).status_code == 200
        assert httpx.get(url, headers={"Authorization": "Bearer nope-nope-nope-nope"}
                         ).status_code == 401
        r = httpx.post(url, headers=auth, json={"code": "UP-1"})
        assert r.status_code == 201, r.text
        r = httpx.post(f"http://127.0.0.1:{port}/api/sessions", headers=auth,
                       json={"participant_id": r.json()["id"], "protocol": "ex1a"})
        assert r.status_code == 201, r.text
        sessions = httpx.get(f"http://127.0.0.1:{port}/api/sessions", headers=auth)
        assert sessions.status_code == 200
        assert [s["id"] for s in sessions.json()] == [r.json()["id"]]
    finally:
        up.send_signal(signal.SIGINT)
        up.wait(30)
    assert up.returncode == 0, log.read_text()[-2000:]
    assert "[up] stopped study_server" in log.read_text()
    with contextlib.chdir(tmp_path):  # the generated token is kept beside the database, 0600
        kept = token_file(db_url)
    assert kept.parent == (Path(db_url.removeprefix("sqlite:///")).parent
                           if db_url.startswith("sqlite") else tmp_path)
    assert kept.read_text().strip() == token and kept.stat().st_mode & 0o777 == 0o600


def test_serve_bad_arguments_are_one_line_errors(tmp_path: Path) -> None:
    env = {**os.environ, "LUNAA_EXPERIMENTER_TOKEN": "short"}
    r = subprocess.run([sys.executable, "-m", "services.cli", "serve", "--db",
                        str(tmp_path / "x.db")], capture_output=True, text=True, env=env,
                       cwd=ROOT, timeout=60)
    assert r.returncode == 2 and r.stderr.strip().count("\n") == 0
    assert "LUNAA_EXPERIMENTER_TOKEN" in r.stderr
    assert not (tmp_path / "x.db").exists()  # refused before the database was made
    r = subprocess.run([sys.executable, "-m", "services.cli", "serve", "--port", "70000"],
                       capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert r.returncode == 2 and "--port" in r.stderr and "Traceback" not in r.stderr
