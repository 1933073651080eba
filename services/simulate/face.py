"""Synthetic OpenFace 2.0 action-unit streams: more facial movement when a participant is uncertain.

Pure. A face holds per-AU baselines; each frame adds mean-reverting Gaussian jitter, blinks
(AU45, excluded from FB), and, with a probability that grows with uncertainty, an expression
burst (brow lowerer, dimpler, chin raiser ...) that rises and decays over a fraction of a second.
The jitter is chosen so that FB of certain advice is around the paper's 0.02 (Fig. 6(h)) and
uncertain advice around 0.03, with bursts now and then above FB_min = 0.1.
"""

from __future__ import annotations

import csv
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

#: The 17 intensity AUs OpenFace 2.0 writes (``AUxx_r``), in its column order.
OPENFACE_AUS = ("AU01", "AU02", "AU04", "AU05", "AU06", "AU07", "AU09", "AU10", "AU12", "AU14",
                "AU15", "AU17", "AU20", "AU23", "AU25", "AU26", "AU45")
#: AUs of a puzzled / uncertain expression used for bursts.
UNCERTAIN_AUS = ("AU01", "AU02", "AU04", "AU14", "AU15", "AU17", "AU23")
FPS = 30.0
"""Camera frame rate of the synthetic stream."""


@dataclass(frozen=True)
class SynthFrame:
    """One synthetic frame: capture time (epoch ms), tracking quality and ``AUxx`` intensities."""

    frame: int
    capture_ms: float
    confidence: float
    success: bool
    intensities: dict[str, float]


@dataclass
class SyntheticFace:
    """A participant's face; :meth:`window` makes the frames of one advice window."""

    rng: np.random.Generator
    jitter: float = 0.0018
    expressiveness: float = 1.0
    fps: float = FPS
    frame_no: int = 0
    baseline: np.ndarray = field(init=False)
    state: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        self.baseline = self.rng.uniform(0.0, 0.6, len(OPENFACE_AUS))
        self.state = self.baseline.copy()

    def window(self, start_ms: float, duration_ms: float, uncertainty: float) -> list[SynthFrame]:
        """Frames from ``start_ms`` to ``start_ms + duration_ms`` (both ends included)."""
        if duration_ms < 0:
            raise ValueError(f"duration {duration_ms} ms is negative")
        u = min(1.0, max(0.0, uncertainty))
        step = 1000.0 / self.fps
        times = list(np.arange(start_ms, start_ms + duration_ms, step))
        times.append(start_ms + duration_ms)
        n = len(times)
        sigma = self.jitter * (1.0 + 0.6 * u)
        burst = np.zeros((n, len(OPENFACE_AUS)))
        if self.rng.random() < 0.05 + 0.3 * u:
            idx = [OPENFACE_AUS.index(a) for a in
                   self.rng.choice(UNCERTAIN_AUS, size=int(self.rng.integers(1, 4)), replace=False)]
            amp = self.rng.uniform(0.3, 1.2) * self.expressiveness * (0.5 + u)
            centre = self.rng.uniform(0.2, 0.9) * n
            width = max(2.0, self.rng.uniform(0.05, 0.2) * n)
            shape = np.exp(-0.5 * ((np.arange(n) - centre) / width) ** 2)
            for i in idx:
                burst[:, i] = amp * shape
        blink = OPENFACE_AUS.index("AU45")
        out = []
        for k, t in enumerate(times):
            self.state += 0.1 * (self.baseline - self.state) + self.rng.normal(0.0, sigma,
                                                                                 len(self.state))
            values = np.clip(self.state + burst[k], 0.0, 5.0)
            if self.rng.random() < 0.012:  # about one blink in 3 s
                values[blink] = self.rng.uniform(1.5, 3.0)
            bad = self.rng.random() < 0.01
            out.append(SynthFrame(frame=self.frame_no, capture_ms=float(t),
                                  confidence=float(self.rng.uniform(0.2, 0.5) if bad
                                                   else self.rng.uniform(0.88, 0.98)),
                                  success=not bad,
                                  intensities={a: round(float(v), 4)
                                               for a, v in zip(OPENFACE_AUS, values, strict=True)}))
            self.frame_no += 1
        return out


def write_openface_csv(path: str | os.PathLike[str], frames: Iterable[SynthFrame],
                       video_start_ms: float) -> int:
    """Write frames as an OpenFace 2.0 CSV (``timestamp`` in s from ``video_start_ms``)."""
    header = ["frame", "face_id", "timestamp", "confidence", "success",
              *(f"{a}_r" for a in OPENFACE_AUS), *(f"{a}_c" for a in OPENFACE_AUS)]
    n = 0
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(header)
        for fr in frames:
            ts = (fr.capture_ms - video_start_ms) / 1000.0
            r = [fr.intensities.get(a, 0.0) for a in OPENFACE_AUS]
            w.writerow([fr.frame + 1, 0, f"{ts:.3f}", f"{fr.confidence:.2f}", int(fr.success),
                        *(f"{v:.4f}" for v in r), *(int(v > 1.0) for v in r)])
            n += 1
    return n


def fb_estimate(frames: Sequence[SynthFrame]) -> float:
    """FB of frames (AU05, AU07, AU45 excluded), for checks of the synthetic model."""
    keep = [a for a in OPENFACE_AUS if a not in ("AU05", "AU07", "AU45")]
    arr = np.array([[f.intensities[a] for a in keep] for f in frames if f.success])
    if len(arr) < 2:
        return 0.0
    return float(np.abs(np.diff(arr, axis=0)).sum() / (len(arr) - 1))
