"""Synthetic OpenFace 2.0 FeatureExtraction output for the cue_fusion tests."""

from __future__ import annotations

import random
from dataclasses import dataclass, field

import pytest

AU_R = [
    "AU01", "AU02", "AU04", "AU05", "AU06", "AU07", "AU09", "AU10", "AU12",
    "AU14", "AU15", "AU17", "AU20", "AU23", "AU25", "AU26", "AU45",
]  # fmt: skip
AU_C = AU_R[:-1] + ["AU28", "AU45"]


def header(face_id: bool = True, landmarks: int = 8) -> list[str]:
    """Columns in OpenFace 2.0's order (landmark blocks shortened)."""
    cols = ["frame"] + (["face_id"] if face_id else []) + ["timestamp", "confidence", "success"]
    cols += [f"gaze_{e}_{c}" for e in (0, 1) for c in "xyz"] + ["gaze_angle_x", "gaze_angle_y"]
    cols += [f"pose_{c}" for c in ("Tx", "Ty", "Tz", "Rx", "Ry", "Rz")]
    cols += [f"{c}_{i}" for c in "xy" for i in range(landmarks)]
    cols += ["p_scale", "p_rx", "p_ry", "p_rz", "p_tx", "p_ty"]
    cols += [f"{a}_r" for a in AU_R] + [f"{a}_c" for a in AU_C]
    return cols


def header_line(cols: list[str]) -> str:
    """OpenFace writes ', ' between names, hence the leading spaces."""
    return ", ".join(cols) + "\n"


@dataclass
class Row:
    frame: int
    timestamp: float
    confidence: float
    success: int
    aus: dict[str, float]
    face_id: int = 0


@dataclass
class Synth:
    """Rows of a 30 fps recording; ``rows`` holds what the file says, rounded as written."""

    seed: int = 0
    fps: float = 30.0
    face_id: bool = True
    rows: list[Row] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.cols = header(self.face_id)
        self.rng = random.Random(self.seed)
        self.level = 0.0  # AU01_r of the last tracked frame of a ramp

    def add(self, n: int, success: int = 1, confidence: float = 0.98, ramp: float | None = None):
        """Append n frames; ``ramp`` makes AU01_r rise by that much per tracked frame.

        Without ``ramp`` every AU is random; with it the others are constant except the
        excluded blinking AUs, which are random.

        Failed frames (success 0) carry zero AUs, as OpenFace writes them.
        """
        for _ in range(n):
            k = len(self.rows) + 1
            if success == 0:
                aus = {f"{a}_r": 0.0 for a in AU_R}
            elif ramp is not None:
                self.level = round(self.level + ramp, 2) if self.rows else 0.0
                aus = {f"{a}_r": 1.0 for a in AU_R}
                aus["AU01_r"] = self.level
                for a in ("AU05", "AU07", "AU45"):  # blinking: excluded, so noise is harmless
                    aus[f"{a}_r"] = round(self.rng.uniform(0, 3), 2)
            else:
                aus = {f"{a}_r": round(self.rng.uniform(0, 5), 2) for a in AU_R}
            ts = round((k - 1) / self.fps, 3)
            self.rows.append(Row(k, ts, confidence, success, aus))
        return self

    def line(self, row: Row) -> str:
        vals: list[str] = []
        for c in self.cols:
            if c == "frame":
                vals.append(str(row.frame))
            elif c == "face_id":
                vals.append(str(row.face_id))
            elif c == "timestamp":
                vals.append(f"{row.timestamp:.3f}")
            elif c == "confidence":
                vals.append(f"{row.confidence:.2f}")
            elif c == "success":
                vals.append(str(row.success))
            elif c in row.aus:
                vals.append(f"{row.aus[c]:.2f}")
            elif c.endswith("_c"):
                vals.append("1.00" if row.aus.get(c[:-2] + "_r", 0.0) > 1.0 else "0.00")
            else:
                vals.append(f"{self.rng.uniform(-1, 400):.3f}")
        return ", ".join(vals) + "\n"

    def text(self) -> str:
        return header_line(self.cols) + "".join(self.line(r) for r in self.rows)


@pytest.fixture
def synth() -> type[Synth]:
    return Synth
