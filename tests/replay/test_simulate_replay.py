"""End to end: lunaa simulate (real stack, Ex.1A false colour prior) -> lunaa replay statistics."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = [pytest.mark.integration, pytest.mark.slow]
ROOT = Path(__file__).resolve().parents[2]
PARTICIPANTS = 6


def lunaa(*args: str, timeout: float = 240) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "services.cli", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout)


def test_simulated_ex1a_study_replayed(tmp_path: Path) -> None:
    db = tmp_path / "study.db"
    sim = lunaa("simulate", "--protocol", "ex1a", "--participants", str(PARTICIPANTS),
                "--db", str(db), "--speed", "fast", "--seed", "11",
                "--log-dir", str(tmp_path / "logs"))
    assert sim.returncode == 0, sim.stderr[-3000:]
    out = tmp_path / "replay"
    rep = lunaa("replay", "--db", str(db), "--protocol", "ex1a", "--seeds", "6",
                "--eval-runs", "20", "--out", str(out), "--no-progress")
    assert rep.returncode == 0, rep.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["skipped"] == [], summary["skipped"]
    assert len(summary["sessions"]) == PARTICIPANTS
    # The simulated participants' false prior makes part of the sorting advice wrong.
    for p in summary["participants"]:
        assert 0.1 < p["share_incorrect"] < 0.5, p
        assert "certainty" in p["b_sources"], p  # cue_fusion ran beside the learner
    tests = {(t["metric"], t["test"], t["a"], t["b"]): t for t in summary["tests"]}
    # lower is better; with the sorting task's tuned values LUNAA-CR and T-SC tie (REPLAY.md)
    w = tests[("episodes_to_convergence", "wilcoxon", "lunaa-cr", "t-sc")]
    assert w["n"] == PARTICIPANTS and w["median_a"] <= w["median_b"], w
    m = tests[("episodes_to_convergence", "mann-whitney-u", "lunaa-cr", "policy")]
    assert m["p"] < 0.05 and m["median_a"] < m["median_b"], m
    m = tests[("mean_return", "mann-whitney-u", "lunaa-cr", "policy")]  # higher is better
    assert m["p"] < 0.05 and m["median_a"] > m["median_b"], m
