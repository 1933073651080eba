"""Thresholds from recorded response times and facial dynamics (Sec. IV-B.2 and percentiles)."""

from __future__ import annotations

import pytest

from services.cue_fusion.calibration import (
    calibrate,
    calibrate_paper,
    calibrate_percentile,
    fbs_of_windows,
)
from services.cue_fusion.fusion import CueThresholds, fuse
from services.cue_fusion.openface import read_openface_csv

# Two subjects; pooled mean RT 3000 ms, maximum 6000 ms.
RTS = [[1000.0, 2000.0], [3000.0, 6000.0]]
FBS = [[0.02, 0.03], [0.4]]


def test_paper_rule():
    th = calibrate_paper(RTS, FBS, pool="iop")
    assert (th.rt_min_ms, th.rt_max_ms) == (3000.0, 6000.0)
    assert (th.fb_min, th.fb_max) == (0.1, 0.4)
    assert th.pool == "iop"
    flat = calibrate_paper([x for s in RTS for x in s], [x for s in FBS for x in s], pool="iop")
    assert flat == th


def test_paper_rule_without_face_keeps_fb_of_base():
    base = CueThresholds(fb_min=0.2, fb_max=0.7, min_confidence=0.9)
    th = calibrate_paper(RTS, base=base)
    assert (th.fb_min, th.fb_max, th.min_confidence) == (0.2, 0.7, 0.9)
    assert th.rt_min_ms == 3000.0


def test_empty_and_invalid_input():
    for rts in ([], [[], []]):
        with pytest.raises(ValueError, match="empty"):
            calibrate_paper(rts)
    with pytest.raises(ValueError, match="FB values to calibrate from"):
        calibrate_paper(RTS, [])
    with pytest.raises(ValueError, match="finite"):
        calibrate_paper([1000.0, float("nan")])
    with pytest.raises(ValueError, match=">= 0"):
        calibrate_percentile([1000.0, -5.0])
    with pytest.raises(ValueError, match="percentile method"):
        calibrate_paper(RTS, [0.02, 0.05])  # max FB below FB_min = 0.1
    with pytest.raises(ValueError, match="rt_low"):
        calibrate_percentile(RTS, rt_low=90, rt_high=50)
    with pytest.raises(ValueError, match="unknown calibration method"):
        calibrate(RTS, method="median")  # type: ignore[arg-type]


def test_percentile_rule():
    rts = [float(x) for x in range(1, 101)]  # linear interpolation: p-th is 1 + 0.99 p
    fbs = [x / 100 for x in range(1, 101)]
    th = calibrate_percentile(rts, fbs, rt_low=50, rt_high=95, fb_low=10, fb_high=90)
    assert th.rt_min_ms == pytest.approx(50.5)
    assert th.rt_max_ms == pytest.approx(95.05)
    assert th.fb_min == pytest.approx(0.109)
    assert th.fb_max == pytest.approx(0.901)
    assert calibrate(rts, fbs, method="percentile").rt_max_ms == pytest.approx(95.05)
    assert calibrate(RTS, FBS) == calibrate_paper(RTS, FBS)


def test_recorded_session_to_thresholds(tmp_path, synth):
    # A calm window (no AU movement) and a busy one (AU01 rising 0.2 per frame).
    s = synth(seed=30).add(30, ramp=0.0).add(30, ramp=0.2)
    path = tmp_path / "subject.csv"
    path.write_text(s.text())
    frames = read_openface_csv(path)
    fbs = fbs_of_windows(frames, [(0.0, 0.9), (1.1, 1.9), (5.0, 6.0)])
    assert fbs == pytest.approx([0.0, 0.2])  # the third window has no frames
    th = calibrate_paper([1200.0, 2600.0], fbs)
    assert (th.fb_min, th.fb_max) == (0.1, pytest.approx(0.2))
    assert (th.rt_min_ms, th.rt_max_ms) == (1900.0, 2600.0)
    busy = fuse(2600.0, frames[33:58], th)
    assert busy.rt == 0.0 and busy.f == pytest.approx(0.0)
    calm = fuse(1900.0, frames[0:28], th)
    assert calm.rt == 1.0 and calm.f == 1.0 and calm.b_i == 1.0
