"""cue_fusion's pure core without Zenoh: windows, late frames, rejects; the clock passed in."""

from __future__ import annotations

import pytest

from services.common.messages import Advice, AdviceRequest, Certainty, FaceAUs, Rejected
from services.cue_fusion.fusion import CueThresholds, fuse
from services.cue_fusion.session import (
    ADVISING_TAIL_MS,
    FACE_GRACE_MS,
    FACE_LIVE_MS,
    FACE_SLACK_MS,
    CueSession,
    au_frame,
)

TH = CueThresholds()
T0 = 1_000_000.0


def frame(i: int, capture_ms: float, au01: float, **kw: object) -> FaceAUs:
    return FaceAUs.model_validate({"session_id": "s", "frame": i, "capture_ms": capture_ms,
                                   "confidence": 0.95, "success": True,
                                   "intensities": {"AU01": au01, "AU02": 1.0}, **kw})


def request(rid: str, at: float) -> AdviceRequest:
    return AdviceRequest(session_id="s", request_id=rid, state_id=0, options=[0, 1],
                         timestamp_ms=at)


def advice(rid: str, rt: float, at: float, shown: float | None = None) -> Advice:
    return Advice(session_id="s", request_id=rid, action=1, response_time_ms=rt,
                  timestamp_ms=at, options_shown_at_ms=shown)


def test_rt_only_without_frames() -> None:
    cs = CueSession("s", TH)
    assert cs.handle(request("r1", T0), T0) == []
    (c,) = cs.handle(advice("r1", 3000.0, T0 + 3000), T0 + 3000)
    assert isinstance(c, Certainty) and c.pool == "rt_only" and c.n_face_frames == 0
    assert c.b_i == pytest.approx(fuse(3000.0, None, TH).b_i)


def test_the_options_shown_time_sets_the_window() -> None:
    cs = CueSession("s", TH)
    shown, rt = T0, 2000.0
    frames = [frame(0, shown - 500, 4.0)]  # before the window
    frames += [frame(i, shown + 100 * i, 0.3 * i) for i in range(1, 9)]
    frames += [frame(30, shown + rt + 400, 0.0)]  # after it
    for f in frames:
        assert cs.handle(f, f.capture_ms) == []
    cs.handle(request("r1", shown + 50), shown + 50)
    (c,) = cs.handle(advice("r1", rt, shown + rt + 400, shown=shown), shown + rt + 450)
    expected = fuse(rt, [au_frame(f) for f in frames[1:9]], TH)
    assert c.n_face_frames == 8 and c.b_i == pytest.approx(expected.b_i)


def test_the_request_timestamp_starts_the_window_without_options_shown() -> None:
    cs = CueSession("s", TH)
    for i in range(1, 6):
        cs.handle(frame(i, T0 + 100 * i, 0.1 * i), T0 + 100 * i)
    cs.handle(request("r1", T0 + 150), T0 + 150)
    (c,) = cs.handle(advice("r1", 9999.0, T0 + 450), T0 + 500)  # rt ignored for the window
    assert c.n_face_frames == 3  # frames 2, 3, 4


def test_a_live_stream_waits_for_late_frames_then_the_deadline() -> None:
    cs = CueSession("s", TH)
    cs.handle(frame(1, T0, 0.1), T0)
    cs.handle(request("r1", T0), T0)
    now = T0 + 500
    assert now - T0 <= FACE_LIVE_MS
    assert cs.handle(advice("r1", 400.0, now, shown=T0 + 100), now) == []
    assert cs.next_deadline_ms() == now + FACE_GRACE_MS
    assert cs.tick(now + FACE_GRACE_MS - 1) == []
    # A frame at the window's end answers at once.
    (c,) = cs.handle(frame(2, T0 + 500, 0.2), now + 10)
    assert c.request_id == "r1" and cs.next_deadline_ms() is None
    # Another advice whose frames never come is answered at its deadline.
    cs.handle(request("r2", now + 20), now + 20)
    assert cs.handle(advice("r2", 400.0, now + 30, shown=now + 30), now + 30) == []
    (c2,) = cs.tick(now + 30 + FACE_GRACE_MS)
    assert c2.request_id == "r2"


def test_a_second_advice_for_a_request_is_rejected() -> None:
    cs = CueSession("s", TH)
    cs.handle(advice("r1", 1000.0, T0), T0)
    with pytest.raises(Rejected) as err:
        cs.handle(advice("r1", 1000.0, T0 + 1), T0 + 1)
    assert err.value.reason == "duplicate_advice"


def test_face_frames_are_wanted_inside_a_request_window_only() -> None:
    cs = CueSession("s", TH)
    assert not cs.gate(T0).open_at(T0)  # nobody asked: no frames
    req = request("r1", T0).model_copy(update={"timeout_ms": 30_000.0})
    cs.handle(req, T0)
    g = cs.gate(T0 + 100)
    assert g.wants(T0 + 50, T0 + 100) and not g.wants(T0 - FACE_SLACK_MS - 1, T0 + 100)
    cs.handle(advice("r1", 1000.0, T0 + 1000), T0 + 1000)
    g = cs.gate(T0 + 1200)
    assert g.wants(T0 + 900, T0 + 1200)  # a row of the window written late
    assert not g.wants(T0 + 1500, T0 + 1200)  # captured after the advice
    assert not cs.gate(T0 + 1000 + ADVISING_TAIL_MS).open_at(T0 + 1000 + ADVISING_TAIL_MS)


def test_a_timed_out_request_closes_its_window() -> None:
    cs = CueSession("s", TH)
    cs.handle(request("r1", T0).model_copy(update={"timeout_ms": 5_000.0}), T0)
    assert cs.gate(T0 + 4_000).wants(T0 + 3_000, T0 + 4_000)
    later = T0 + 5_000 + ADVISING_TAIL_MS
    g = cs.gate(later)
    assert not g.open_at(later) and not cs.open  # not advising for good
    assert not g.wants(later, later)
    # without a timeout the request is open until its advice, or until the next request
    cs.handle(request("r2", T0 + 60_000), T0 + 60_000)
    assert cs.gate(T0 + 3_600_000).wants(T0 + 3_000_000, T0 + 3_600_000)
    cs.handle(request("r3", T0 + 3_600_000), T0 + 3_600_000)
    assert list(cs.open) == ["r3"]
