"""Per-study thresholds of the cue maths (Eq. 4-7): one model for cue_fusion and the settings.

It lives in the contract layer so that :mod:`services.common.settings` can declare the
cue_fusion settings as these thresholds (one source per default) without importing a service;
:mod:`services.cue_fusion.fusion` uses it and re-exports it.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

Pool = Literal["lop", "iop"]
"""Opinion pool fusing rt and f: linear (Eq. 6) or independent (Eq. 7)."""


class CueThresholds(BaseModel):
    """Per-study thresholds of Eq. (4) and (5) and the pool of Eq. (6)/(7).

    The defaults are a starting point only; calibrate them from a study's recordings
    (:mod:`services.cue_fusion.calibration`). RT defaults are read off the paper's Ex.2 (Fig. 6(f):
    median rt 0.83 at a median RT of 2.56 s, with RT_min the mean RT of about 1.8 s, gives
    RT_max of about 6.3 s); FB_min = 0.1 is the paper's, FB_max has no published value.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    rt_min_ms: float = Field(
        default=1800.0, ge=0.0, allow_inf_nan=False, description="RT_min of Eq. (4)"
    )
    rt_max_ms: float = Field(
        default=6300.0, ge=0.0, allow_inf_nan=False, description="RT_max of Eq. (4)"
    )
    fb_min: float = Field(default=0.1, ge=0.0, allow_inf_nan=False, description="FB_min of Eq. (5)")
    fb_max: float = Field(default=0.5, ge=0.0, allow_inf_nan=False, description="FB_max of Eq. (5)")
    pool: Pool = Field(
        default="lop", description="Combine rt and f by LOP, Eq. (6), or IOP, Eq. (7)"
    )
    min_confidence: float = Field(
        default=0.8, ge=0.0, le=1.0, description="OpenFace frames below this confidence are ignored"
    )
    min_frames: int = Field(
        default=2,
        ge=2,
        description="Fewer usable frames in the window than this: response time alone",
    )

    @model_validator(mode="after")
    def _max_not_below_min(self) -> CueThresholds:
        if self.rt_max_ms < self.rt_min_ms:
            raise ValueError(f"rt_max_ms ({self.rt_max_ms}) is below rt_min_ms ({self.rt_min_ms})")
        if self.fb_max < self.fb_min:
            raise ValueError(f"fb_max ({self.fb_max}) is below fb_min ({self.fb_min})")
        return self


__all__ = ["CueThresholds", "Pool"]
