"""`lunaa up`: embedded router + every service supervised; a SIGKILLed child comes back; Ctrl-C."""

from __future__ import annotations

import argparse
import os
import re
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from services.cli import build_parser
from services.common import bus
from services.common.polling import free_port, wait_until
from services.launch.cli import SERVICES

from .conftest import ROOT, Lab

pytestmark = [pytest.mark.integration, pytest.mark.slow]
STARTED = re.compile(r"\[up\] started (\w+) \(pid (\d+)\)")


def _started(log: Path) -> list[tuple[str, int]]:
    return _started_text(log.read_text(errors="replace") if log.exists() else "")


def _gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    # A zombie still answers kill(0); it is gone for our purposes once nobody waits on it.
    try:
        return Path(f"/proc/{pid}/stat").read_text().split()[2] == "Z"
    except OSError:
        return True


def _server_flags(tmp_path: Path) -> list[str]:
    """Run the study server too when `lunaa up` has one, on a free port and a temporary db."""
    opts = {a for action in _up_parser()._actions for a in action.option_strings}
    if "--port" not in opts:
        return []
    port = bus.free_tcp_endpoint().rsplit(":", 1)[1]
    return ["--port", port, "--db", str(tmp_path / "study.db")]


def _up_parser() -> argparse.ArgumentParser:
    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    return sub.choices["up"]


def test_up_supervises_restarts_and_stops_cleanly(lab: Lab, tmp_path: Path) -> None:
    log = tmp_path / "up.log"
    argv = [sys.executable, "-m", "services.cli", "up", "--listen", lab.endpoint, "--sim",
            "logic", *_server_flags(tmp_path)]
    with open(log, "wb") as out:
        up = subprocess.Popen(argv, stdout=out, stderr=out, cwd=ROOT,
                              env={**os.environ, "PYTHONUNBUFFERED": "1"})
    pids: set[int] = set()
    try:
        wait_until(lambda: {n for n, _ in _started(log)} >= set(SERVICES), 20,
                   what="every service started")
        z = lab.client()
        lab.wait_alive(z, *SERVICES)
        pids |= {p for _, p in _started(log)}

        victim = "cue_fusion"
        old_pid = dict(_started(log))[victim]
        os.kill(old_pid, signal.SIGKILL)
        wait_until(lambda: not lab.alive(z, victim), 10, interval=0.1, what=f"{victim} token gone")
        wait_until(lambda: re.search(rf"\[up\] {victim} exited with code -9", log.read_text()),
                   10, what="the supervisor reporting the exit")
        wait_until(lambda: [p for n, p in _started(log) if n == victim and p != old_pid], 15,
                   what=f"{victim} restarted")
        lab.wait_alive(z, victim, timeout=30)
        pids |= {p for _, p in _started(log)}
        # the other services kept running throughout
        for name, pid in _started(log):
            if name != victim:
                assert not _gone(pid), f"{name} died when {victim} was killed"
        assert lab.alive(z, "learner") and lab.alive(z, "robot_sim")
    finally:
        up.send_signal(signal.SIGINT)
        try:
            code = up.wait(30)
        except subprocess.TimeoutExpired:
            up.kill()
            raise
    text = log.read_text()
    assert code == 0, text[-2000:]
    assert "[up] stopped" in text
    for pid in pids:
        assert _gone(pid), f"orphan process {pid} after Ctrl-C"
    assert "Traceback" not in text, text[-3000:]


def test_up_unknown_service_is_a_one_line_error() -> None:
    r = subprocess.run([sys.executable, "-m", "services.cli", "up", "--services", "learner,nope"],
                       capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0 and "nope" in r.stderr


def _up(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "services.cli", "up", *args],
                          capture_output=True, text=True, cwd=ROOT, timeout=180,
                          env={**os.environ, **(env or {})})


def test_up_router_port_taken_is_one_line_naming_the_holder(lab: Lab) -> None:
    router = lab.router_process()
    assert router.alive()
    r = _up("--listen", lab.endpoint, *_server_flags(lab.tmp_path))
    assert r.returncode == 2, r.stderr
    assert r.stderr.count("\n") == 1, r.stderr  # one line, before anything else is printed
    port = lab.endpoint.rsplit(":", 1)[1]
    assert r.stderr.startswith(f"lunaa: error: --listen {lab.endpoint}: port {port} is "
                               f"already in use by pid {router.pid} ("), r.stderr
    assert "services.cli router" in r.stderr


def test_up_http_port_taken_is_one_line_naming_the_holder(tmp_path: Path) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        port = s.getsockname()[1]
        r = _up("--listen", bus.free_tcp_endpoint(), "--port", str(port), "--db",
                str(tmp_path / "study.db"))
    assert r.returncode == 2, r.stderr
    assert r.stderr.count("\n") == 1, r.stderr
    assert r.stderr.startswith(f"lunaa: error: --port {port}: port {port} is already in use by "
                               f"pid {os.getpid()} ("), r.stderr
    assert not (tmp_path / "study.db.token").exists()  # no token made for a stack not started


def test_up_unusable_database_is_one_line(tmp_path: Path) -> None:
    junk = tmp_path / "notes.txt"
    junk.write_text("these are my notes, not a database " * 30)
    r = _up("--listen", bus.free_tcp_endpoint(), "--port", str(free_port()), "--db", str(junk))
    assert r.returncode == 2, r.stderr
    assert r.stderr == f"lunaa: error: --db {junk}: cannot open the database: file is not a " \
                       f"database\n", r.stderr


def test_up_refuses_a_short_token_before_starting_anything(tmp_path: Path) -> None:
    """A $LUNAA_EXPERIMENTER_TOKEN under 16 characters: one line, exit 2, before the router or
    any child starts and before the database is made (the study server child refused it only
    after the others had started)."""
    r = _up("--listen", bus.free_tcp_endpoint(), "--port", str(free_port()), "--db",
            str(tmp_path / "study.db"), "--services", "learner",
            env={"LUNAA_EXPERIMENTER_TOKEN": "short"})
    assert r.returncode == 2, r.stderr[-3000:]
    assert r.stderr == ("lunaa: error: LUNAA_EXPERIMENTER_TOKEN must be at least 16 "
                        "characters\n"), r.stderr[-3000:]
    assert not list(tmp_path.iterdir()), "nothing is made for a refused start"


def test_up_stops_on_a_childs_configuration_error(tmp_path: Path) -> None:
    """A lab directory without the study server's HTTPS key, which only the server child reads:
    it exits with code 2, and `up` stops with its message instead of restarting it forever (the
    learner beside it, up on the TLS router, is stopped too)."""
    lab = tmp_path / "lab"
    init = subprocess.run([sys.executable, "-m", "services.cli", "secure", "init", str(lab)],
                          capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert init.returncode == 0, init.stderr
    (lab / "https-key.pem").unlink()
    port = bus.free_tcp_endpoint().rsplit(":", 1)[1]
    r = _up("--secure", str(lab), "--listen", f"tls/127.0.0.1:{port}", "--port",
            str(free_port()), "--db", str(tmp_path / "study.db"), "--services", "learner")
    assert r.returncode == 2, r.stderr[-3000:]
    last = r.stderr.strip().splitlines()[-1]
    assert last == (f"lunaa: error: study_server: --secure {lab}: no https-key.pem there; "
                    f"create the directory with `lunaa secure init {lab}`"), r.stderr[-3000:]
    started = _started_text(r.stderr)
    assert [n for n, _ in started].count("study_server") == 1, r.stderr  # never restarted
    assert "[up] stopped learner" in r.stderr
    for _, pid in started:
        assert _gone(pid)
    assert "Traceback" not in r.stderr


def _started_text(text: str) -> list[tuple[str, int]]:
    return [(m.group(1), int(m.group(2))) for m in STARTED.finditer(text)]


def test_up_restarted_learner_takes_the_session_up_where_it_was(lab: Lab, tmp_path: Path) -> None:
    """SIGKILL `lunaa up`'s learner while an advice request is pending; the participant
    answers it while no learner is alive. The supervisor restarts the learner (a new
    instance), the experimenter pauses and resumes, and the new learner takes the session over
    at that step and acts on that advice (the resume's handover) without asking again. The
    robot sends no state again: one state per (episode, step), one action per request, all the
    way to the session's end (test_stations_netns has the request unanswered until after the
    resume)."""
    import httpx

    from services.common.messages import Advice, AdviceRequest, State

    from .lifecycle_plan import ONE_OBJECT, right

    (tmp_path / "one.yaml").write_text(ONE_OBJECT)
    token = "up-restart-token-0123456789"
    port = free_port()
    log = tmp_path / "up.log"
    argv = [sys.executable, "-m", "services.cli", "up", "--listen", lab.endpoint, "--sim",
            "logic", "--port", str(port), "--db", str(tmp_path / "study.db")]
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "LUNAA_EXPERIMENTER_TOKEN": token,
           "LUNAA__PROTOCOL_DIR": str(tmp_path), "LUNAA__ROBOT_SIM__CAMERA": "false",
           "LUNAA__ROBOT_SIM__ACTION_PACE_S": "0"}
    with open(log, "wb") as out:
        up = subprocess.Popen(argv, stdout=out, stderr=out, cwd=ROOT, env=env)
    api = httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=10,
                       headers={"Authorization": f"Bearer {token}"})
    copies: dict[str, int] = {}

    def hold_step_1(state: State, req: AdviceRequest) -> tuple[int, float] | None:
        copies[req.request_id] = copies.get(req.request_id, 0) + 1
        return None if req.step == 1 else right(state, req)  # step 1: answered by hand

    try:
        z = lab.client()
        lab.wait_alive(z, *SERVICES)

        def learners() -> list[str]:
            try:
                return [x["instance"] for x in api.get("/api/learners").json()]
            except (httpx.HTTPError, ValueError):
                return []  # the server is not up yet

        wait_until(learners, 30, "the study server and its learner")
        pid = api.post("/api/participants", json={"code": "P-up"}).json()["id"]
        sid = api.post("/api/sessions", json={"participant_id": pid,
                                              "protocol": "one"}).json()["id"]
        rec = lab.recorder(z, sid)
        lab.advisor(z, sid, hold_step_1)
        first = api.post(f"/api/sessions/{sid}/start").json()["learner"]
        held = rec.wait(lambda r: next((q for q in r.of("advice_request") if q.step == 1), None),
                        20, "the request of step 1")
        old_pid = dict(_started(log))["learner"]
        os.kill(old_pid, signal.SIGKILL)
        wait_until(lambda: [p for n, p in _started(log) if n == "learner" and p != old_pid], 15,
                   what="the learner restarted")
        wait_until(lambda: (live := learners()) and first not in live, 30,
                   "the restarted learner's token, the old one gone")
        state = next(x for x in rec.of("state") if (x.episode, x.step) == (held.episode, 1))
        advised = right(state, held)[0]
        bus.send(z, Advice(session_id=sid, request_id=held.request_id, action=advised,
                           response_time_ms=900.0))  # while no learner serves the session
        wait_until(lambda: api.get(f"/api/sessions/{sid}/events",
                                   params={"topic": "advice"}).json(), 20, "the advice recorded")
        assert api.post(f"/api/sessions/{sid}/pause").status_code == 200
        r = api.post(f"/api/sessions/{sid}/resume")
        assert r.status_code == 200 and r.json()["learner"] != first, r.text
        wait_until(lambda: api.get(f"/api/sessions/{sid}").json()["status"] == "finished", 30,
                   "the session finished on the restarted learner")
        assert copies[held.request_id] == 1  # not asked again: its advice was handed over
        (late,) = [a for a in rec.of("action") if a.request_id == held.request_id]
        assert late.advised_action == advised
        states = [(s.episode, s.step) for s in rec.of("state")]
        assert len(states) == len(set(states)) == 4, states
        acted = [a.request_id for a in rec.of("action")]
        assert sorted(acted) == sorted(copies), (acted, copies)
    finally:
        api.close()
        up.send_signal(signal.SIGINT)
        try:
            up.wait(30)
        except subprocess.TimeoutExpired:
            up.kill()
            raise
    assert "Traceback" not in log.read_text(), log.read_text()[-3000:]



def test_up_a_mistyped_database_directory_is_one_line_and_makes_nothing(tmp_path: Path) -> None:
    db = tmp_path / "typo" / "study.db"
    r = _up("--listen", bus.free_tcp_endpoint(), "--port", str(free_port()), "--db", str(db))
    assert r.returncode == 2, r.stderr
    assert r.stderr == (f"lunaa: error: --db {db}: no such directory {db.parent} (a new "
                        f"database is made only in a directory that exists)\n"), r.stderr
    assert list(tmp_path.iterdir()) == []  # no directory, no database, no token


def test_up_a_database_where_no_file_can_be_made_is_refused_before_the_router() -> None:
    """/proc exists and even root cannot make a file there: refused before anything starts
    (it used to start the router, then fail naming the token file)."""
    r = _up("--listen", bus.free_tcp_endpoint(), "--port", str(free_port()), "--db",
            "/proc/x.db")
    assert r.returncode == 2, r.stderr
    assert r.stderr.startswith("lunaa: error: --db /proc/x.db: cannot make a database file in "
                               "/proc: "), r.stderr
    assert r.stderr.count("\n") == 1, r.stderr  # nothing started, nothing else said


def test_up_says_first_that_it_made_a_new_database_and_where(tmp_path: Path) -> None:
    """The first line names the new database; the file and its -wal/-shm are 0600; the token
    line says where the token came from, and nothing claims $LUNAA_EXPERIMENTER_TOKEN when
    it is not set."""
    import stat

    db = tmp_path / "study.db"
    log = tmp_path / "up.log"
    env = {k: v for k, v in os.environ.items() if k != "LUNAA_EXPERIMENTER_TOKEN"}
    argv = [sys.executable, "-m", "services.cli", "up", "--services", "", "--listen",
            bus.free_tcp_endpoint(), "--port", str(free_port()), "--db", str(db)]
    with open(log, "wb") as out:
        up = subprocess.Popen(argv, stdout=out, stderr=out, cwd=ROOT,
                              env={**env, "PYTHONUNBUFFERED": "1"})
    try:
        wait_until(lambda: "[up] ready" in log.read_text(), 60, what="up ready")
        modes = {p.name: stat.S_IMODE(p.stat().st_mode) for p in tmp_path.iterdir()
                 if p.name.startswith("study.db")}
    finally:
        up.send_signal(signal.SIGINT)
        try:
            up.wait(30)
        except subprocess.TimeoutExpired:
            up.kill()
            raise
    lines = log.read_text().splitlines()
    assert lines[0] == f"[up] new database: {db} (no file was there; made owner-only)", lines
    assert modes == {"study.db": 0o600, "study.db-wal": 0o600, "study.db-shm": 0o600,
                     "study.db.token": 0o600}, modes
    text = "\n".join(lines)
    assert "experimenter token (generated)" in text
    assert "LUNAA_EXPERIMENTER_TOKEN" not in text, text
