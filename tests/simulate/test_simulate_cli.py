"""`lunaa simulate` through the real stack (router, services, study server) into a SQLite file."""

from __future__ import annotations

import json
import sqlite3
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from services.protocols import load_protocol

pytestmark = [pytest.mark.integration, pytest.mark.slow]
ROOT = Path(__file__).resolve().parents[2]


def lunaa(*args: str, timeout: float = 150) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "services.cli", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout)


def rows(db: Path, sql: str, *params: Any) -> list[tuple[Any, ...]]:
    con = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    try:
        return con.execute(sql, params).fetchall()
    finally:
        con.close()


def payloads(db: Path, session_id: str, topic: str) -> list[dict[str, Any]]:
    return [json.loads(p) for (p,) in rows(
        db, "SELECT payload FROM events WHERE session_id = ? AND topic = ? ORDER BY seq",
        session_id, topic)]


@pytest.fixture(scope="module")
def ex1b(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    tmp = tmp_path_factory.mktemp("sim")
    db, out = tmp / "study.db", tmp / "sim.json"
    r = lunaa("simulate", "--protocol", "ex1b", "--participants", "3", "--db", str(db),
              "--speed", "fast", "--seed", "5", "--variant", "lunaa-bcr", "--json", str(out),
              "--log-dir", str(tmp / "logs"))
    assert r.returncode == 0, r.stderr[-3000:]
    for log in (tmp / "logs").glob("*.log"):
        text = log.read_text()
        assert "Traceback" not in text, (log, text[-2000:])
    return db, json.loads(out.read_text())


@pytest.fixture(scope="module")
def logs(ex1b: tuple[Path, dict[str, Any]]) -> dict[str, str]:
    return {p.stem: p.read_text() for p in (ex1b[0].parent / "logs").glob("*.log")}


def test_services_rejected_nothing(logs: dict[str, str]) -> None:
    """Messages of a simulated session all fit; an ``unexpected_transition`` or an
    ``unknown_session`` state here means a service saw its input topics out of order."""
    assert set(logs) == {"learner", "robot_sim", "cue_fusion", "serve"}
    for name, text in logs.items():
        bad = [line for line in text.splitlines() if "rejected a message" in line]
        assert not bad, f"{name}: {len(bad)} rejected, e.g. {bad[:3]}"


def test_sessions_recorded_whole_through_the_tablet(ex1b: tuple[Path, dict[str, Any]]) -> None:
    db, summary = ex1b
    proto = load_protocol("ex1b")
    sessions = rows(db, "SELECT s.id, s.status, s.variant, s.protocol, p.code, p.kind FROM "
                        "sessions s JOIN participants p ON p.id = s.participant_id ORDER BY p.code")
    # simulated participants are labelled as such (the offline jobs can leave them out)
    assert [(st, v, pr, c, k) for _, st, v, pr, c, k in sessions] == [
        ("finished", "lunaa-bcr", "ex1b", f"sim-0{i}", "simulated") for i in (1, 2, 3)]
    by_id = {s["session_id"]: s for s in summary["sessions"]}
    for sid, *_ in sessions:
        s = by_id[sid]
        assert s["errors"] == [] and s["episodes"] == proto.n_episodes
        # the protocol shows feedback after every episode and the tablet received it
        assert s["feedback"] == proto.n_episodes
        requests = payloads(db, sid, "advice_request")
        advice = payloads(db, sid, "advice")
        assert len(advice) == len(requests) == s["advice"] > 0
        assert {a["request_id"] for a in advice} == {r["request_id"] for r in requests}
        # every advice came through the study server's tablet socket with its timestamps, as
        # a simulated participant's
        assert all(a["advisor"] == "simulated" and a["server_received_at_ms"] > 0
                   for a in advice)
        # advice only in the protocol's advice phase (8 episodes), then the robot alone
        assert {r["episode"] for r in requests} == set(range(proto.advice.episodes or 0))


def test_fast_speed_records_drawn_response_times(ex1b: tuple[Path, dict[str, Any]]) -> None:
    db, summary = ex1b
    for s in summary["sessions"]:
        sid = s["session_id"]
        advice = payloads(db, sid, "advice")
        rts = np.array([a["response_time_ms"] for a in advice])
        assert 1000 < np.median(rts) < 3500  # around the paper's 1.6-1.8 s, not 2 % of it
        (first, last), = rows(db, "SELECT min(wall_ms), max(wall_ms) FROM events WHERE "
                                  "session_id = ? AND topic != 'face_aus'", sid)
        assert last - first < 0.5 * rts.sum(), "fast mode waits much less than the drawn RTs"
        # the participant's virtual clock: windows keep their drawn length and never overlap
        windows = sorted((a["options_shown_at_ms"], a["options_shown_at_ms"]
                          + a["response_time_ms"]) for a in advice)
        assert all(b[0] >= a[1] for a, b in zip(windows, windows[1:], strict=False))
        assert all(a["client_sent_at_ms"] == pytest.approx(a["options_shown_at_ms"]
                                                           + a["response_time_ms"], abs=0.01)
                   for a in advice)


def test_face_frames_reach_cue_fusion_and_the_db(ex1b: tuple[Path, dict[str, Any]]) -> None:
    db, summary = ex1b
    for s in summary["sessions"]:
        sid = s["session_id"]
        faces = payloads(db, sid, "face_aus")
        assert len(faces) == s["face_frames"] > 30 * s["advice"]
        assert set(faces[0]["intensities"]) >= {"AU01", "AU04", "AU45"}
        cert = {c["request_id"]: c for c in payloads(db, sid, "certainty")}
        advice = payloads(db, sid, "advice")
        assert set(cert) == {a["request_id"] for a in advice}
        # cue_fusion fused rt with f from the frames of each window (LOP)
        used = [c for c in cert.values() if c["pool"] == "lop" and c["n_face_frames"] >= 2]
        assert len(used) >= 0.8 * len(cert)
        # the learner (lunaa-bcr) waited for that certainty (under load one may come too late)
        actions = [a for a in payloads(db, sid, "action") if a.get("request_id")]
        from_cues = [a for a in actions if a["b_i_source"] == "cue_fusion"]
        assert actions and len(from_cues) >= 0.8 * len(actions)
        assert all(a["b_i"] == pytest.approx(cert[a["request_id"]]["b_i"]) for a in from_cues)


def test_participants_follow_the_colour_prior(ex1b: tuple[Path, dict[str, Any]]) -> None:
    """Structure advice right, sorting advice often wrong: partially incorrect advice."""
    db, summary = ex1b
    wrong_sorting = wrong_structure = n_sorting = n_structure = 0
    from services.simulate.tablet import SortingOracle

    optimal = SortingOracle(load_protocol("ex1b")).action_name
    for s in summary["sessions"]:
        sid = s["session_id"]
        states = {(p["episode"], p["step"]): p for p in payloads(db, sid, "state")}
        reqs = {r["request_id"]: r for r in payloads(db, sid, "advice_request")}
        for a in payloads(db, sid, "advice"):
            r = reqs[a["request_id"]]
            st = states[(r["episode"], r["step"])]
            name = r["option_names"][r["options"].index(a["action"])]
            wrong = name != optimal(st["state_name"])
            if st["state_name"].startswith("EMPTY/"):
                n_structure += 1
                wrong_structure += wrong
            else:
                n_sorting += 1
                wrong_sorting += wrong
    assert wrong_sorting / n_sorting > 0.15
    assert wrong_structure / n_structure < 0.1
    assert wrong_sorting + wrong_structure == sum(s["wrong_advice"] for s in summary["sessions"])


@pytest.mark.parametrize(("args", "message"), [
    (["--protocol", "nope", "--participants", "1", "--db", "x.db"],
     "unknown protocol 'nope'; known: ex1a"),
    (["--protocol", "ex1a", "--participants", "0", "--db", "x.db"], "--participants 0"),
    (["--protocol", "ex1a", "--participants", "1"], "--db PATH is required"),
    (["--protocol", "ex1a", "--participants", "1", "--server", "http://127.0.0.1:9",
      "--token", "t" * 20], "no study server answers"),
    (["--protocol", "ex1a", "--participants", "1", "--db", "x.db", "--station", "booth-a"],
     "--station needs --server"),
    (["--protocol", "ex1a", "--participants", "1", "--db", "x.db", "--secure", "lab"],
     "--secure needs --server"),
    (["--protocol", "ex1a", "--participants", "1", "--server", "https://127.0.0.1:9",
      "--token", "t" * 20, "--secure", "lab"], "no simulate.json5 there"),
    (["--protocol", "ex1a", "--participants", "1", "--server", "http://127.0.0.1:9",
      "--token", "t" * 20, "--station", "booth/a"], "--station"),
])
def test_bad_arguments_one_line(args: list[str], message: str, tmp_path: Path,
                                capsys: pytest.CaptureFixture[str],
                                monkeypatch: pytest.MonkeyPatch) -> None:
    from services.cli import main

    monkeypatch.chdir(tmp_path)
    assert main(["simulate", *args]) == 2
    err = capsys.readouterr().err
    assert err.count("lunaa: error:") == 1 and message in err, err
    assert not list(tmp_path.iterdir()), "nothing is created for a refused command"


def test_server_with_stations_needs_station(tmp_path: Path) -> None:
    """Against a lab with stations, ``--server`` without ``--station`` (or with an unknown one)
    is refused in one line before any session; with it the session runs at that station."""
    from services.simulate.local_stack import OwnStack

    db = tmp_path / "lab.db"
    stack = OwnStack(str(db), log_dir=str(tmp_path / "logs"), station="booth-s")
    try:
        server = ["simulate", "--protocol", "ex1a", "--participants", "1", "--speed", "fast",
                  "--server", stack.base_url, "--token", stack.token, "--prefix", "st"]
        for extra, message in (([], "this lab has stations (booth-s)"),
                               (["--station", "booth-x"], "--station booth-x: no such station")):
            refused = lunaa(*server, *extra)
            assert refused.returncode == 2, refused.stderr[-2000:]
            assert refused.stderr.count("lunaa: error:") == 1 and message in refused.stderr, \
                refused.stderr
        ran = lunaa(*server, "--station", "booth-s", "--connect", stack.endpoint)
        assert ran.returncode == 0, ran.stderr[-3000:]
    finally:
        stack.close()
    (row,) = rows(db, "SELECT status, station FROM sessions")
    assert row == ("finished", "booth-s")


def test_ctrl_c_stops_a_protocol_batch(tmp_path: Path) -> None:
    """Ctrl-C at the terminal (SIGINT to the whole foreground process group) while `lunaa
    simulate --protocol`'s first session runs: no further session is made, the one under way is
    stopped on the server (not left running, not played to its end), and the command ends at
    once with `lunaa: interrupted` (exit 130). The stack's children are in their own process
    groups, so the terminal's SIGINT reaches only the command, which stops them in order."""
    import os
    import signal
    import threading
    import time

    db = tmp_path / "study.db"
    # Python leaves SIGINT ignored when it starts with it ignored (a test run started in the
    # background, as `cmd &` does in a script): the child puts back Ctrl-C's handler first.
    interruptible = ("import runpy, signal, sys; signal.signal(signal.SIGINT, "
                     "signal.default_int_handler); sys.argv[0] = 'lunaa'; "
                     "runpy.run_module('services.cli', run_name='__main__', alter_sys=True)")
    proc = subprocess.Popen(
        [sys.executable, "-c", interruptible, "simulate", "--protocol", "ex1a",
         "--participants", "4", "--concurrency", "1", "--speed", "real", "--db", str(db),
         "--log-dir", str(tmp_path / "logs")],
        cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
        start_new_session=True)  # the process group a terminal's foreground job would be
    lines: list[str] = []
    started = threading.Event()

    def read() -> None:
        assert proc.stderr is not None
        for line in proc.stderr:
            lines.append(line)
            if "sim-01" in line and " started (" in line:
                started.set()

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        assert started.wait(120), "".join(lines)[-3000:]
        # until the first advice is in (a real-speed participant takes ~2 s per advice)
        deadline = time.monotonic() + 60
        while not rows(db, "SELECT 1 FROM events WHERE topic = 'advice'"):
            assert time.monotonic() < deadline and proc.poll() is None, "".join(lines)[-3000:]
            time.sleep(0.2)
        t0 = time.monotonic()
        os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C does: the whole foreground group
        proc.wait(45)  # before the fix it went on to play all four sessions (minutes)
        took = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
        reader.join(10)
        assert proc.stderr is not None
        proc.stderr.close()
    err = "".join(lines)
    assert proc.returncode == 130, err[-3000:]
    assert err.strip().splitlines()[-1] == "lunaa: interrupted", err[-3000:]
    assert "Traceback" not in err, err[-3000:]
    assert rows(db, "SELECT p.code, s.status FROM sessions s JOIN participants p ON "
                    "p.id = s.participant_id") == [("sim-01", "stopped")], (took, err[-3000:])
