"""A real session's recorded events as LSL markers: a pylsl inlet in this test records the
marker stream of `lunaa serve --lsl` (the stack `lunaa up` starts, at a station) while
`lunaa simulate` plays an Ex.1A session through it; every recorded event has its marker."""

from __future__ import annotations

import json
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pylsl
import pytest

from services.lsl.clock import clock_offset
from services.lsl.markers import UNMARKED, decode

pytestmark = [pytest.mark.integration, pytest.mark.slow]
ROOT = Path(__file__).resolve().parents[2]
STATION = "booth-l"


def test_every_recorded_event_has_its_marker_at_its_recorded_time(
        tmp_path: Path, unique: str, monkeypatch: pytest.MonkeyPatch) -> None:
    from services.simulate.local_stack import OwnStack

    # the study server OwnStack starts (`lunaa serve`, as `lunaa up` does) takes these from
    # its environment: LUNAA_LSL=1 is `--lsl`
    monkeypatch.setenv("LUNAA_LSL", "1")
    monkeypatch.setenv("LUNAA_LSL_NAME", f"lunaa-{unique}")
    monkeypatch.setenv("LUNAA_LSL_SOURCE", f"lunaa-{unique}")
    db = tmp_path / "lab.db"
    stack = OwnStack(str(db), log_dir=str(tmp_path / "logs"), station=STATION)
    try:
        # the station's outlet opens once its services are up, before any session starts
        found = pylsl.resolve_byprop("source_id", f"lunaa-{unique}:{STATION}", 1, 30.0)
        assert found, "no marker outlet of the station"
        assert found[0].name() == f"lunaa-{unique}" and found[0].type() == "Markers"
        inlet = pylsl.StreamInlet(found[0], max_buflen=600)
        inlet.open_stream(timeout=10.0)
        ran = subprocess.run(
            [sys.executable, "-m", "services.cli", "simulate", "--protocol", "ex1a",
             "--participants", "1", "--speed", "fast", "--server", stack.base_url, "--token",
             stack.token, "--station", STATION, "--connect", stack.endpoint],
            cwd=ROOT, capture_output=True, text=True, timeout=240)
        assert ran.returncode == 0, ran.stderr[-3000:]
        con = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
        try:
            (sid, code, status), = con.execute(
                "SELECT s.id, p.code, s.status FROM sessions s JOIN participants p "
                "ON p.id = s.participant_id").fetchall()
            events = con.execute("SELECT seq, topic, payload, mono_ns FROM events WHERE "
                                 "session_id = ? ORDER BY seq", (sid,)).fetchall()
        finally:
            con.close()
        assert status == "finished"
        wanted = {seq: (topic, json.loads(p), mono) for seq, topic, p, mono in events
                  if topic not in UNMARKED}
        markers: dict[int, tuple[dict, float]] = {}
        deadline = time.monotonic() + 30
        while len(markers) < len(wanted) and time.monotonic() < deadline:
            sample, ts = inlet.pull_sample(timeout=1.0)
            if sample is not None:
                m = decode(sample[0])
                assert m is not None, sample
                assert m["seq"] not in markers, f"two markers of event {m['seq']}"
                markers[m["seq"]] = (m, ts)
        correction = inlet.time_correction(timeout=5.0)
        offset, _bound = clock_offset(pylsl.local_clock, time.monotonic)
    finally:
        stack.close()
    assert set(markers) == set(wanted), (sorted(set(wanted) - set(markers))[:10],
                                         sorted(set(markers) - set(wanted))[:10])
    topics = {t for t, _, _ in wanted.values()}
    assert {"control", "state", "advice_request", "advice", "action", "transition",
            "episode"} <= topics
    worst = 0.0
    for seq, (topic, payload, mono_ns) in wanted.items():
        m, ts = markers[seq]
        assert (m["session_id"], m["participant"], m["station"], m["topic"]) == \
            (sid, code, STATION, topic)
        for key in ("request_id", "episode", "step"):
            if key in payload:
                assert m[key] == payload[key], (seq, key)
        # the marker is stamped at the recorded moment, on LSL's clock
        worst = max(worst, abs((ts + correction) - (mono_ns / 1e9 + offset)))
    print(f"marker vs recorded time: max {worst * 1000:.3f} ms over {len(wanted)} markers")
    assert worst < 0.002, f"marker vs recorded time: {worst * 1000:.3f} ms"
    # an advice carries no episode or step: its marker has its request's
    advice = [m for m, _ in markers.values() if m["topic"] == "advice"]
    assert advice and all(m["episode"] is not None and m["step"] is not None for m in advice)
    assert {m["event"] for m, _ in markers.values()} >= {
        "options_shown", "advice", "action", "reward", "episode_start", "episode_end",
        "session_start"}
