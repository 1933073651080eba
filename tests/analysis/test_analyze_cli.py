"""Whole path on the real stack: simulate Ex.1A and Ex.2 -> analyze cues -> import openface."""

from __future__ import annotations

import json
import re
import sqlite3
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy import stats

from services.simulate.face import SyntheticFace, write_openface_csv
from services.simulate.local_stack import OwnStack

pytestmark = [pytest.mark.integration, pytest.mark.slow]
ROOT = Path(__file__).resolve().parents[2]
N = 4


def lunaa(*args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "services.cli", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout)


def run_main(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str, str]:
    """The ``lunaa`` command in this process (no interpreter start-up): code, stdout, stderr."""
    from services.cli import main

    capsys.readouterr()
    code = main(list(args))
    out = capsys.readouterr()
    return code, out.out, out.err


def query(db: Path, sql: str, *params: Any) -> list[tuple[Any, ...]]:
    con = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    try:
        return con.execute(sql, params).fetchall()
    finally:
        con.close()


def add_broken_sessions(db: Path) -> dict[str, str]:
    """A partial session, one with an invalid payload and one whose payload is not JSON."""
    from storage import repo
    from storage.db import make_engine, session_factory

    factory = session_factory(make_engine(f"sqlite:///{db}"))
    now = time.time() * 1000
    ids = {}
    with factory() as s:
        p = repo.create_participant(s, code="broken-1")
        for kind, proto in (("partial", "ex1a"), ("invalid", "ex2"), ("not_json", "ex2")):
            sess = repo.create_session(s, participant_id=p.id, protocol=proto, variant="t-sc")
            ids[kind] = sess.id
            base = {"schema_version": 1, "session_id": sess.id, "timestamp_ms": now}
            events = [("control", {**base, "command": "start", "protocol": proto}, 1, now),
                      ("state", {**base, "episode": 0, "step": 0, "state_id": 0,
                                 "actions": [0, 3]}, 2, now)]
            if kind == "invalid":
                events.append(("advice", {**base, "request_id": "r1"}, 3, now))  # no action
            repo.append_events(s, session_id=sess.id, events=events)
            repo.set_status(s, session_id=sess.id,
                            status="running" if kind == "partial" else "finished")
    con = sqlite3.connect(db)
    con.execute("UPDATE events SET payload = '{not json' WHERE session_id = ? AND seq = 2",
                (ids["not_json"],))
    con.commit()
    con.close()
    return ids


@pytest.fixture(scope="module")
def study(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    tmp = tmp_path_factory.mktemp("study")
    db = tmp / "study.db"
    # camera on: its frames are recorded as metadata only, which must not look corrupt
    stack = OwnStack(str(db), log_dir=str(tmp / "logs"), camera=True)
    try:
        server = ["--server", stack.base_url, "--token", stack.token, "--speed", "fast"]
        # Ex.2 with faces on Zenoh; Ex.1A without (no --connect): faces come from import below
        r2 = lunaa("simulate", "--protocol", "ex2", "--participants", str(N), *server,
                   "--connect", stack.endpoint, "--seed", "11")
        assert r2.returncode == 0, r2.stderr[-3000:]
        r1 = lunaa("simulate", "--protocol", "ex1a", "--participants", str(N), *server,
                   "--seed", "11")
        assert r1.returncode == 0, r1.stderr[-3000:]
    finally:
        stack.close()
    for log in (tmp / "logs").glob("*.log"):
        assert "Traceback" not in log.read_text(), log.read_text()[-2000:]
    broken = add_broken_sessions(db)
    out, js = tmp / "report", tmp / "cues.json"
    r = lunaa("analyze", "cues", "--db", str(db), "--out", str(out), "--json", str(js))
    assert r.returncode == 0, r.stderr[-3000:]
    yield {"db": db, "tmp": tmp, "doc": json.loads(js.read_text()), "out": out,
           "broken": broken, "stderr": r.stderr}


def test_broken_sessions_reported_and_skipped(study: dict[str, Any]) -> None:
    doc, broken = study["doc"], study["broken"]
    reasons = {k["session_id"]: k["reason"] for k in doc["skipped"]}
    assert set(reasons) == set(broken.values())
    assert reasons[broken["partial"]].startswith("partial: status running, 0 of 20 episodes")
    assert reasons[broken["invalid"]].startswith("corrupt: event 3 (advice)")
    assert reasons[broken["not_json"]].startswith("corrupt:")
    assert all(f"skipped {sid}" in study["stderr"] for sid in broken.values())
    assert doc["protocols"]["ex1a"]["n_sessions"] == doc["protocols"]["ex2"]["n_sessions"] == N
    (n_camera,), = query(study["db"], "SELECT count(*) FROM events WHERE topic = 'camera'")
    assert n_camera > 0
    md = (study["out"] / "report.md").read_text()
    assert "## Skipped sessions" in md
    assert f"participants: 0 real, {N} simulated (`--participants all`)" in md


def test_ex1a_incorrect_advice_in_sorting_states(study: dict[str, Any]) -> None:
    s = study["doc"]["protocols"]["ex1a"]
    g = s["groups"]
    assert set(g) == {"non_sorting", "sorting"}  # no familiarisation: no known / unknown split
    assert g["sorting"]["incorrect_share"] > g["non_sorting"]["incorrect_share"] + 0.25
    assert 0.3 < g["sorting"]["incorrect_share"] < 0.7  # the colour prior is right half the time
    t = next(t for t in s["tests"] if (t["metric"], t["a"]) == ("incorrect", "sorting"))
    assert t["n"] == N and t["median_a"] > t["median_b"]
    # no face data was recorded for Ex.1A: FB, f and the b-scores stay empty
    assert g["sorting"]["fb"]["n"] == 0 and s["thresholds"]["face"] is False


def test_ex2_cues_separate_unknown_objects(study: dict[str, Any]) -> None:
    s = study["doc"]["protocols"]["ex2"]
    g = s["groups"]
    known, unknown = g["sorting_known"], g["sorting_unknown"]
    assert unknown["incorrect_share"] > known["incorrect_share"] + 0.2
    assert unknown["rt_ms"]["median"] > 1.5 * known["rt_ms"]["median"]
    assert unknown["rt"]["median"] < known["rt"]["median"] == 1.0
    assert unknown["fb"]["median"] > known["fb"]["median"]
    assert unknown["b_lop"]["median"] < known["b_lop"]["median"]
    assert s["thresholds"]["face"] is True and s["thresholds"]["fb_min"] == 0.1
    # every participant is slower on unknown objects: T = 0 and, for n = 4, z = 5 / sqrt(7.5)
    t = next(t for t in s["tests"]
             if (t["metric"], t["a"], t["b"]) == ("rt_ms", "sorting_unknown", "sorting_known"))
    assert t["n"] == N and t["statistic"] == 0.0
    assert t["z"] == pytest.approx(5 / np.sqrt(7.5)) and t["z_signed"] > 0
    assert t["p"] == pytest.approx(2 * stats.norm.sf(5 / np.sqrt(7.5)))
    assert t["p_exact"] == pytest.approx(0.125)


def test_rt_thresholds_are_mean_and_max_over_all_subjects(study: dict[str, Any]) -> None:
    db = study["db"]
    good = set(study["doc"]["sessions"])
    rts = [json.loads(p)["response_time_ms"] for sid, p in query(
        db, "SELECT e.session_id, e.payload FROM events e JOIN sessions s ON s.id = "
            "e.session_id WHERE e.topic = 'advice' AND s.protocol = 'ex2'") if sid in good]
    th = study["doc"]["protocols"]["ex2"]["thresholds"]
    assert th["rt_min_ms"] == pytest.approx(np.mean(rts))
    assert th["rt_max_ms"] == pytest.approx(np.max(rts))
    assert study["doc"]["protocols"]["ex2"]["n_advice"] == len(rts)


def test_figures_and_report(study: dict[str, Any]) -> None:
    out = study["out"]
    names = set(study["doc"]["figures"])
    assert {"fig6a_incorrect.png", "fig6d_rt.png", "fig6e_rt.png", "fig6f_rt_indicator.png",
            "fig6h_fb.png", "fig6b_b_lop.png", "fig6c_b_iop.png"} <= names
    for n in names:
        assert (out / n).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    md = (out / "report.md").read_text()
    assert "## ex1a" in md and "## ex2" in md and "z = 4.60" in md  # the paper beside ours


def _span(db: Path, sid: str) -> tuple[float, float]:
    (first, last), = query(db, "SELECT min(wall_ms), max(wall_ms) FROM events WHERE "
                               "session_id = ? AND topic != 'face_aus'", sid)
    return float(first), float(last)


def test_import_openface_aligns_frames_by_timestamps(study: dict[str, Any],
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    db, tmp = study["db"], study["tmp"]
    doc = study["doc"]
    ex1a = sorted(r for r, in query(db, "SELECT id FROM sessions WHERE protocol = 'ex1a'")
                  if r in doc["sessions"])
    sid, sid2 = ex1a[0], ex1a[1]
    first, last = _span(db, sid)
    video_start = first - 3000.0
    face = SyntheticFace(np.random.default_rng(0))
    frames = face.window(video_start, last - video_start + 3000.0, 0.5)
    csv = tmp / "openface.csv"
    write_openface_csv(csv, frames, video_start)
    inside = [f for f in frames if first <= video_start + round(
        (f.capture_ms - video_start) / 1000.0, 3) * 1000.0 <= last]
    code, out, err = run_main(capsys, "import", "openface", "--session", sid, "--csv", str(csv),
                              "--db", str(db), "--start-wall-ms", str(video_start))
    assert code == 0, err
    stored, outside = map(int, re.search(r"(\d+) frames stored as face_aus, (\d+) outside",
                                         out).groups())
    assert stored == len(inside) > 0 and outside == len(frames) - len(inside) > 0
    rows = [json.loads(p) for p, in query(db, "SELECT payload FROM events WHERE session_id = ? "
                                              "AND topic = 'face_aus' ORDER BY seq", sid)]
    assert len(rows) == stored
    by_frame = {f.frame + 1: f for f in frames}  # the CSV numbers frames from 1 like OpenFace
    for row in rows[::50]:
        src = by_frame[row["frame"]]
        assert row["capture_ms"] == pytest.approx(src.capture_ms, abs=1.0)
        assert first <= row["capture_ms"] <= last
        assert row["intensities"]["AU04"] == pytest.approx(src.intensities["AU04"], abs=1e-4)
        assert "source" not in row and "openface.csv" not in json.dumps(row)  # no file name
    # a second stream for the same session is refused, one line
    code, _, err = run_main(capsys, "import", "openface", "--session", sid, "--csv", str(csv),
                            "--db", str(db), "--start-wall-ms", str(video_start))
    assert code == 2 and "already has face_aus" in err
    # --offset-ms is relative to the session's first event
    first2, _ = _span(db, sid2)
    code, _, err = run_main(capsys, "import", "openface", "--session", sid2, "--csv", str(csv),
                            "--db", str(db), "--offset-ms", "-3000")
    assert code == 0, err
    (min_capture,), = query(db, "SELECT min(json_extract(payload, '$.capture_ms')) FROM "
                                "events WHERE session_id = ? AND topic = 'face_aus'", sid2)
    assert min_capture >= first2 and min_capture - first2 < 1000.0 / 30 + 1
    # the facial analysis now sees the imported frames
    js = tmp / "after.json"
    code, _, err = run_main(capsys, "analyze", "cues", "--db", str(db), "--protocol", "ex1a",
                            "--json", str(js))
    assert code == 0, err
    after = json.loads(js.read_text())["protocols"]["ex1a"]
    assert after["groups"]["non_sorting"]["fb"]["n"] + after["groups"]["sorting"]["fb"]["n"] > 0


def test_bad_input_one_line_errors(study: dict[str, Any], tmp_path: Path,
                                   capsys: pytest.CaptureFixture[str]) -> None:
    db = study["db"]
    for args, msg in (
            (["analyze", "cues", "--db", str(tmp_path / "none.db")], "no such database file"),
            (["analyze", "cues", "--db", str(db), "--protocol", "EX1A"],
             "unknown protocol 'EX1A'; known: ex1a, ex1b, ex2"),
            (["import", "openface", "--session", "s-nope", "--csv", str(tmp_path / "x.csv"),
              "--db", str(db)], "no such file"),
            (["import", "openface", "--session", "s-nope", "--csv", __file__, "--db", str(db)],
             "no such session")):
        code, _, err = run_main(capsys, *args)
        assert code == 2, (args, err)
        lines = [ln for ln in err.splitlines() if ln.startswith("lunaa: error:")]
        assert len(lines) == 1 and msg in lines[0], err


def test_exclude_face_keeps_response_times(study: dict[str, Any],
                                           capsys: pytest.CaptureFixture[str]) -> None:
    js = study["tmp"] / "noface.json"
    code, _, err = run_main(capsys, "analyze", "cues", "--db", str(study["db"]), "--protocol",
                            "ex2", "--exclude-face", "sim-01,sim-02", "--json", str(js))
    assert code == 0, err
    doc = json.loads(js.read_text())
    before, after = study["doc"]["protocols"]["ex2"], doc["protocols"]["ex2"]
    assert doc["face_excluded"] == ["sim-01", "sim-02"]
    assert after["n_advice"] == before["n_advice"]
    g_before, g_after = before["groups"]["sorting"], after["groups"]["sorting"]
    assert g_after["rt_ms"] == g_before["rt_ms"]
    assert 0 < g_after["fb"]["n"] < g_before["fb"]["n"]
    assert "fb" not in after["per_participant"]["sim-01"]["sorting"]
    assert "fb" in after["per_participant"]["sim-03"]["sorting"]


def test_simulated_ex1a_replayed_lunaa_cr_not_slower_than_t_sc(study: dict[str, Any]) -> None:
    """simulate -> replay: with the colour prior's partly wrong advice, consistency and
    retro-optimality (LUNAA-CR) learn at least as fast as time-dependent self-confidence (T-SC)
    with the sorting task's tuned values (docs/REPLAY.md: they tie on simulated participants)."""
    copy = study["tmp"] / "replay.db"
    src, dst = sqlite3.connect(study["db"]), sqlite3.connect(copy)
    src.backup(dst)
    src.close()
    dst.close()
    js = study["tmp"] / "replay.json"
    r = lunaa("replay", "--db", str(copy), "--protocol", "ex1a", "--variants", "lunaa-cr,t-sc",
              "--seeds", "10", "--eval-runs", "10", "--no-progress", "--json", str(js),
              "--out", str(study["tmp"] / "replay-out"))
    assert r.returncode == 0, r.stderr[-2000:]
    v = json.loads(js.read_text())["variants"]
    # the primary score: episodes to convergence, lower is better
    cr, tsc = v["lunaa-cr"]["per_session"], v["t-sc"]["per_session"]
    assert set(cr) == set(tsc) and len(cr) == N
    assert all(cr[s] <= tsc[s] for s in cr), (cr, tsc)


def test_participants_real_simulated_all(study: dict[str, Any], tmp_path: Path) -> None:
    """lunaa simulate's participants are labelled simulated, the broken sessions' real: the
    default uses all and warns about the mix; --participants picks one kind."""
    doc = study["doc"]
    assert doc["participants"] == {"real": 0, "simulated": N}  # broken sessions are skipped
    js = tmp_path / "sim.json"
    r = lunaa("analyze", "cues", "--db", str(study["db"]), "--participants", "simulated",
              "--json", str(js))
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.splitlines()[0] == f"participants: 0 real, {N} simulated"
    assert "mixed" not in r.stderr
    sim = json.loads(js.read_text())
    every = tmp_path / "all.json"  # now: other tests of this module import face frames
    r = lunaa("analyze", "cues", "--db", str(study["db"]), "--json", str(every))
    assert r.returncode == 0, r.stderr[-2000:]
    assert sim["protocols"] == json.loads(every.read_text())["protocols"]
    assert sim["participants_selected"] == "simulated"
    assert not any(k["session_id"] in study["broken"].values() for k in sim["skipped"])
    r = lunaa("analyze", "cues", "--db", str(study["db"]), "--participants", "real")
    assert r.returncode == 2 and "no usable sessions of real participants" in r.stderr
    r = lunaa("analyze", "cues", "--db", str(study["db"]), "--participants", "robots")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
    assert "invalid choice: 'robots'" in r.stderr
