"""Cue thresholds (RT_min/RT_max, FB_min/FB_max) from a study's recorded response times and FB."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Literal

import numpy as np

from services.cue_fusion.fusion import AUFrame, CueThresholds, Pool, fb_of_frames, select_frames

Method = Literal["paper", "percentile"]
#: Nested input: one sequence per subject, or one flat sequence over all subjects.
Values = Iterable[float] | Iterable[Iterable[float]]


def _pooled(values: Values, name: str, nonneg: bool = True) -> np.ndarray:
    flat: list[float] = []
    for v in values:
        if isinstance(v, Iterable) and not isinstance(v, str | bytes):
            flat.extend(float(x) for x in v)
        else:
            flat.append(float(v))
    if not flat:
        raise ValueError(f"no {name} values to calibrate from (empty input)")
    arr = np.asarray(flat, dtype=float)
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} values must be finite numbers")
    if nonneg and np.any(arr < 0):
        raise ValueError(f"{name} values must be >= 0, got {arr.min()}")
    return arr


def calibrate_paper(
    rts_ms: Values,
    fbs: Values | None = None,
    *,
    fb_min: float = 0.1,
    pool: Pool = "lop",
    base: CueThresholds | None = None,
) -> CueThresholds:
    """Thresholds as in the paper's Sec. IV-B.2: RT_min = mean RT, RT_max = maximum RT,
    FB_min = 0.1, FB_max = maximum FB, every value pooled over all subjects.

    ``rts_ms`` and ``fbs`` are flat or per-subject sequences. Without ``fbs`` (no face
    recordings) FB_min/FB_max come from ``base`` (default :class:`CueThresholds`). Raises
    ``ValueError`` on empty or invalid input and when the maximum FB is below ``fb_min``.
    """
    rt = _pooled(rts_ms, "response time")
    fields: dict[str, object] = {
        "rt_min_ms": float(rt.mean()),
        "rt_max_ms": float(rt.max()),
        "pool": pool,
    }
    if fbs is not None:
        fb = _pooled(fbs, "FB")
        fb_max = float(fb.max())
        if fb_max < fb_min:
            raise ValueError(
                f"maximum FB ({fb_max:.4g}) is below FB_min ({fb_min}): every advice would be "
                "certain; lower fb_min or use the percentile method"
            )
        fields.update(fb_min=fb_min, fb_max=fb_max)
    return CueThresholds.model_validate({**(base or CueThresholds()).model_dump(), **fields})


def calibrate_percentile(
    rts_ms: Values,
    fbs: Values | None = None,
    *,
    rt_low: float = 50.0,
    rt_high: float = 95.0,
    fb_low: float = 50.0,
    fb_high: float = 95.0,
    pool: Pool = "lop",
    base: CueThresholds | None = None,
) -> CueThresholds:
    """Alternative to the paper's rule: thresholds at percentiles of the pooled values.

    RT_min/RT_max at the ``rt_low``/``rt_high`` percentiles of RT, FB_min/FB_max at the
    ``fb_low``/``fb_high`` percentiles of FB. The median replaces the mean so that a few very
    slow answers do not shift RT_min, and the 95th percentile replaces the maximum, which in
    the paper is set by a single outlier and leaves most advice at rt (or f) close to 1.
    """
    for name, lo, hi in (("rt", rt_low, rt_high), ("fb", fb_low, fb_high)):
        if not 0.0 <= lo <= hi <= 100.0:
            raise ValueError(f"need 0 <= {name}_low <= {name}_high <= 100, got {lo}, {hi}")
    rt = _pooled(rts_ms, "response time")
    fields: dict[str, object] = {
        "rt_min_ms": float(np.percentile(rt, rt_low)),
        "rt_max_ms": float(np.percentile(rt, rt_high)),
        "pool": pool,
    }
    if fbs is not None:
        fb = _pooled(fbs, "FB")
        fields.update(
            fb_min=float(np.percentile(fb, fb_low)), fb_max=float(np.percentile(fb, fb_high))
        )
    return CueThresholds.model_validate({**(base or CueThresholds()).model_dump(), **fields})


def calibrate(
    rts_ms: Values, fbs: Values | None = None, *, method: Method = "paper", pool: Pool = "lop"
) -> CueThresholds:
    """:func:`calibrate_paper` or :func:`calibrate_percentile` with their defaults."""
    if method == "paper":
        return calibrate_paper(rts_ms, fbs, pool=pool)
    if method == "percentile":
        return calibrate_percentile(rts_ms, fbs, pool=pool)
    raise ValueError(f"unknown calibration method {method!r} (paper, percentile)")


def fbs_of_windows(
    frames: Sequence[AUFrame],
    windows: Iterable[tuple[float, float]],
    min_confidence: float = 0.8,
    min_frames: int = 2,
) -> list[float]:
    """FB of each recorded advice window ``(options_shown, advice_time)``, for calibration.

    Windows with fewer than ``min_frames`` usable frames are left out, as :func:`fuse` would
    not use their face data either.
    """
    out: list[float] = []
    for start, end in windows:
        sel = select_frames(frames, start, end, min_confidence)
        if len(sel) >= min_frames:
            out.append(fb_of_frames(sel))
    return out
