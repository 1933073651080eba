"""Certainty b_i from response time and facial dynamics against hand computation (Eq. 4-7)."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from services.cue_fusion.fusion import (
    AdviceWindow,
    AUFrame,
    CueThresholds,
    fb_of_frames,
    fuse,
    select_frames,
)
from services.cue_fusion.openface import read_openface_csv

TH = CueThresholds(rt_min_ms=1000, rt_max_ms=3000, fb_min=0.1, fb_max=0.5)


def fr(t: float, au01: float, au02: float, **kw) -> AUFrame:
    aus = {"AU01_r": au01, "AU02_r": au02, "AU45_r": kw.pop("au45", 0.0)}
    aus.update(kw.pop("extra", {}))
    return AUFrame(
        timestamp=t,
        frame=kw.pop("frame", int(t * 30) + 1),
        confidence=kw.pop("confidence", 0.95),
        success=kw.pop("success", True),
        aus=aus,
    )


# FB by hand: AU01 0 -> 0.1 -> 0.3 moves 0.1 + 0.2, AU02 0.1 -> 0.1 -> 0.2 moves 0.1;
# 0.4 over 2 differences is 0.2, so f = 1 - (0.2 - 0.1) / 0.4 = 0.75. AU45 (blinking) and the
# AU01_c presence column move a lot and must not count.
FRAMES = [
    fr(1.0, 0.0, 0.1, au45=0.0, extra={"AU01_c": 0.0, "AU07_r": 0.0}),
    fr(1.1, 0.1, 0.1, au45=4.0, extra={"AU01_c": 1.0, "AU07_r": 3.0}),
    fr(1.2, 0.3, 0.2, au45=0.0, extra={"AU01_c": 0.0, "AU07_r": 0.0}),
]


def test_lop_by_hand():
    # rt = 1 - (2200 - 1000) / 2000 = 0.4; LOP = (0.4 + 0.75) / 2.
    res = fuse(2200, FRAMES, TH)
    assert res.rt == pytest.approx(0.4)
    assert res.fb == pytest.approx(0.2)
    assert res.f == pytest.approx(0.75)
    assert res.b_i == pytest.approx(0.575)
    assert res.pool == "lop"
    assert res.n_frames == 3
    assert res.face_used and res.face_note is None


def test_iop_by_hand():
    # IOP: 0.4 * 0.75 / (0.4 * 0.75 + 0.6 * 0.25) = 0.3 / 0.45.
    res = fuse(2200, FRAMES, TH.model_copy(update={"pool": "iop"}))
    assert res.b_i == pytest.approx(2 / 3)
    assert res.pool == "iop"
    assert res.f == pytest.approx(0.75)


def test_clipping_of_both_cues():
    still = [fr(0.0, 1.0, 1.0), fr(0.1, 1.0, 1.0)]  # FB 0 <= FB_min: f = 1
    busy = [fr(0.0, 0.0, 0.0), fr(0.1, 2.0, 0.0)]  # FB 2 >= FB_max: f = 0
    assert fuse(500, still, TH).b_i == 1.0
    assert fuse(9000, busy, TH).b_i == 0.0
    res = fuse(9000, still, TH)
    assert (res.rt, res.f, res.b_i) == (0.0, 1.0, 0.5)


def test_without_face_data_rt_alone():
    res = fuse(2200, None, TH)
    assert res.b_i == res.rt == pytest.approx(0.4)
    assert (res.f, res.fb, res.pool, res.n_frames) == (None, None, "rt_only", 0)
    assert res.face_note == "no face data" and not res.face_used
    one = fuse(2200, FRAMES[:1], TH)
    assert one.pool == "rt_only" and one.b_i == pytest.approx(0.4)
    assert "1 usable face frames" in (one.face_note or "")


def test_unusable_frames_are_dropped():
    bad = [
        fr(1.05, 5.0, 5.0, success=False),
        fr(1.15, 5.0, 0.0, confidence=0.79),
        fr(1.16, float("nan"), 0.0),
    ]
    res = fuse(2200, FRAMES + bad, TH)
    assert res.fb == pytest.approx(0.2) and res.n_frames == 3
    edge = fuse(2200, [*FRAMES, fr(1.3, 0.3, 0.2, confidence=0.8)], TH)
    assert edge.n_frames == 4  # confidence exactly at the threshold is kept
    strict = fuse(2200, FRAMES, TH.model_copy(update={"min_confidence": 0.96}))
    assert strict.pool == "rt_only"


def test_bad_response_time():
    for rt in (-1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="response time"):
            fuse(rt, None, TH)


def test_fb_uses_common_intensity_columns_only():
    a = AUFrame(0.0, 1, 1.0, True, {"AU01_r": 0.0, "AU02_r": 3.0})
    b = AUFrame(0.1, 2, 1.0, True, {"AU01_r": 0.5})
    assert fb_of_frames([a, b]) == pytest.approx(0.5)
    assert fb_of_frames([a]) == 0.0


def test_thresholds_validation_and_json():
    assert CueThresholds().pool == "lop"
    CueThresholds(rt_min_ms=1500, rt_max_ms=1500)  # a step is allowed
    with pytest.raises(ValidationError, match="rt_max_ms"):
        CueThresholds(rt_min_ms=3000, rt_max_ms=2000)
    with pytest.raises(ValidationError, match="fb_max"):
        CueThresholds(fb_min=0.3, fb_max=0.2)
    for bad in ({"pool": "mean"}, {"min_confidence": 1.5}, {"rt_min_ms": -1}, {"typo": 1}):
        with pytest.raises(ValidationError):
            CueThresholds(**bad)
    with pytest.raises(ValidationError):
        CueThresholds(fb_max=float("nan"))
    assert CueThresholds.model_validate_json(TH.model_dump_json()) == TH


def test_select_frames_by_timestamps():
    frames = [fr(t, 0.0, 0.0) for t in (0.9, 1.0, 1.5, 2.0, 2.1)]
    assert [f.timestamp for f in select_frames(frames, 1.0, 2.0)] == [1.0, 1.5, 2.0]
    with pytest.raises(ValueError, match="before"):
        select_frames(frames, 2.0, 1.0)


def test_advice_window_selects_frames_per_request():
    win = AdviceWindow()
    win.add_frames([fr(t, 0.0, 0.0) for t in (9.8, 10.2)])  # before the request arrives
    win.open("r1", options_shown=10.0)
    win.open("r2", options_shown=10.4)
    for t in (10.0, 10.5, 11.0, 11.1):
        assert win.add_frame(fr(t, 0.0, 0.0))
    assert win.add_frame(fr(10.3, 0.0, 0.0))  # late, out of order
    assert not win.add_frame(fr(10.6, 0.0, 0.0, success=False))
    assert not win.add_frame(fr(10.7, 0.0, 0.0, confidence=0.5))
    assert win.ignored_frames == 2
    assert len(win) == 2 and "r1" in win
    got = [f.timestamp for f in win.close("r1", advice_time=11.0)]
    assert got == [10.0, 10.2, 10.3, 10.5, 11.0]
    assert [f.timestamp for f in win.close("r2", 11.05)] == [10.5, 11.0]
    with pytest.raises(KeyError):
        win.close("r1", 12.0)
    win.open("r3", 12.0)
    with pytest.raises(ValueError, match="before"):
        win.close("r3", 11.0)
    assert "r3" in win and win.discard("r3") and not win.discard("r3")


def test_advice_window_bounds_memory():
    win = AdviceWindow(retention_s=1.0, max_open=2)
    for i in range(5):
        win.open(f"r{i}", float(i))
    assert len(win) == 2 and win.dropped_requests == 3 and "r4" in win
    for i in range(50):
        win.add_frame(fr(i * 0.1, 0.0, 0.0))
    assert win.buffered == 11  # 3.9 s back to 4.9 s
    assert win.frames_between(0.0, 3.85) == []


def test_csv_to_certainty(tmp_path, synth):
    # AU01_r rises 0.05 per tracked frame; failed and low-confidence frames sit in the window.
    s = synth(seed=20).add(30, ramp=0.05).add(4, success=0, confidence=0.0)
    s.add(3, confidence=0.3, ramp=0.05).add(30, ramp=0.05)
    path = tmp_path / "session.csv"
    path.write_text(s.text())
    win = AdviceWindow()
    win.add_frames(read_openface_csv(path))
    win.open("req", options_shown=0.5)
    frames = win.close("req", advice_time=1.8)
    assert [f.timestamp for f in frames] == [
        r.timestamp for r in s.rows if 0.5 <= r.timestamp <= 1.8 and r.confidence >= 0.8
    ]
    th = CueThresholds(rt_min_ms=1000, rt_max_ms=3000, fb_min=0.0, fb_max=0.1)
    res = fuse(1300.0, frames, th)
    # The low-confidence frames continue the ramp, so the tracked frames across the gap
    # jump by 4 steps once: FB = 0.05 * (n - 1 + 3) / (n - 1).
    n = res.n_frames
    assert res.fb == pytest.approx(0.05 * (n + 2) / (n - 1))
    assert res.f == pytest.approx(1 - res.fb / 0.1)
    assert res.b_i == pytest.approx(0.5 * (0.85 + res.f))
