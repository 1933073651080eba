"""The real ``lunaa gridworld`` commands in subprocesses, on tiny budgets."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from services.learner.config import variant_config

pytestmark = pytest.mark.integration

TINY = ["--experiments", "4", "--eval-runs", "3", "--episodes", "25", "--workers", "2"]


def lunaa(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "services.cli", "gridworld", *args],
                          capture_output=True, text=True, timeout=120)


def test_run_writes_consistent_json(tmp_path: Path) -> None:
    out = tmp_path / "run.json"
    proc = lunaa("run", "--advice", "inconsistent", "--variants", "policy,t-sc,lunaa-cr",
                 "--json", str(out), *TINY)
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(out.read_text())
    assert list(doc["variants"]) == ["policy", "t-sc", "lunaa-cr"]
    for name, v in doc["variants"].items():
        etc = v["episodes_to_convergence"]
        assert len(etc) == 4 and all(isinstance(e, int) and 1 <= e <= 26 for e in etc)
        assert v["censored"] == sum(e == 26 for e in etc)
        assert v["median"] == pytest.approx(sorted(etc)[1] / 2 + sorted(etc)[2] / 2)
        assert len(v["curve_mean"]) == len(v["curve_std"]) == 25
        assert all(s >= 0 for s in v["curve_std"])
        assert len(v["strict"]["episodes_to_convergence"]) == 4
        if name != "policy":
            cfg = variant_config(name)
            assert (v["e_start"], v["slope"]) == (cfg.e_start, cfg.slope)
    assert doc["variants"]["policy"]["e_start"] is None
    assert 0.0 <= doc["kruskal"]["p"] <= 1.0 and doc["kruskal"]["statistic"] >= 0.0
    pc = doc["posthoc_conover"]
    assert set(pc) == {"policy", "t-sc", "lunaa-cr"}
    assert all(0.0 <= pc[a][b] <= 1.0 for a in pc for b in pc)
    crit = doc["convergence"]["primary"]
    assert crit["threshold"] < crit["optimal_expected_return"] and crit["window"] == 5
    assert doc["config"]["experiments"] == 4 and doc["config"]["advice"] == "inconsistent"
    assert "median episodes to convergence" in proc.stdout


def test_explicit_self_confidence_is_recorded(tmp_path: Path) -> None:
    proc = lunaa("run", "--advice", "consistent", "--variants", "t-sc", "--e-start", "3",
                 "--slope", "0.5", "--wrong-action", "down", "--out", str(tmp_path), *TINY)
    assert proc.returncode == 0, proc.stderr
    doc = json.loads((tmp_path / "gridworld_run.json").read_text())
    assert doc["config"]["reject_advice"] is True  # Algorithm 1 line 11 is the default
    assert (doc["variants"]["t-sc"]["e_start"], doc["variants"]["t-sc"]["slope"]) == (3.0, 0.5)
    assert doc["kruskal"] is None  # a single group has no test
    assert doc["config"]["wrong_action"] == "down"


def test_no_reject_advice_follows_every_advice(tmp_path: Path) -> None:
    on, off = tmp_path / "on.json", tmp_path / "off.json"
    for path, flag in ((on, "--reject-advice"), (off, "--no-reject-advice")):
        proc = lunaa("run", "--advice", "consistent", "--variants", "policy,lunaa-cr",
                     "--json", str(path), flag, *TINY)
        assert proc.returncode == 0, proc.stderr
    a, b = json.loads(on.read_text()), json.loads(off.read_text())
    assert a["config"]["reject_advice"] is True and b["config"]["reject_advice"] is False
    assert a["variants"]["policy"]["curve_mean"] == b["variants"]["policy"]["curve_mean"]
    assert a["variants"]["lunaa-cr"]["curve_mean"] != b["variants"]["lunaa-cr"]["curve_mean"]


def test_figures_write_every_panel(tmp_path: Path) -> None:
    proc = lunaa("figures", "--out", str(tmp_path), *TINY)
    assert proc.returncode == 0, proc.stderr
    for fig in ("fig3b", "fig3c", "fig3d", "fig4a", "fig4b", "fig4c"):
        assert (tmp_path / f"{fig}.png").stat().st_size > 10_000
    doc = json.loads((tmp_path / "gridworld.json").read_text())
    assert [p["figure"] for p in doc["panels"]].count("fig4c") == 2
    assert "advice-module inconsistent" in doc["panels"][0]["variants"]
    fig4 = [p for p in doc["panels"] if p["figure"].startswith("fig4")]
    assert len(fig4) == 4
    assert all("policy" not in p["without_policy"]["posthoc_conover"] for p in fig4)
    report = (tmp_path / "report.md").read_text()
    assert report.count("Kruskal-Wallis") == 2 * len(doc["panels"]) + len(fig4)


def test_tune_ranks_the_grid(tmp_path: Path) -> None:
    out = tmp_path / "tune.json"
    proc = lunaa("tune", "--advice", "inconsistent", "--variants", "t-sc", "--e-starts", "2,20",
                 "--slopes", "0.05,0.5", "--json", str(out), *TINY)
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(out.read_text())
    rows = doc["grid"]["t-sc"]
    assert len(rows) == 4
    keys = [(r["objective"], -r["auc"]) for r in rows]
    assert keys == sorted(keys)
    assert doc["best"]["t-sc"] == [rows[0]["e_start"], rows[0]["slope"]]
    assert doc["config"]["seed"] != 0  # tuning seeds are disjoint from the figures' seed 0


@pytest.mark.parametrize(("args", "needle"), [
    (["run", "--advice", "consistent", "--variants", "nonsense"], "unknown variant 'nonsense'"),
    (["run", "--advice", "consistent", "--variants", "policy", "--wrong-action", "right"],
     "optimal at P"),
    (["run", "--advice", "sometimes", "--variants", "policy"], "invalid choice"),
    (["run", "--advice", "correct", "--variants", "policy", "--experiments", "0"],
     "--experiments must be at least 2"),
    (["run", "--advice", "correct", "--variants", "policy", "--p-certain-incorrect", "1.5"],
     "outside [0, 1]"),
    (["tune", "--variants", "policy"], "no self-confidence"),
])
def test_bad_arguments_give_one_line_errors(args: list[str], needle: str) -> None:
    proc = lunaa(*args)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert needle in lines[0] and "Traceback" not in proc.stderr


def test_malformed_layout_names_line_and_column(tmp_path: Path) -> None:
    bad = tmp_path / "bad.txt"
    bad.write_text("....G\n.F.X.\n.P...\n")
    proc = lunaa("run", "--advice", "correct", "--variants", "policy", "--layout", str(bad))
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        f"lunaa: error: {bad}:2:4: unknown cell 'X'; use one of . G F P #"]


def test_figure_legends_give_the_unit_and_say_did_not_converge() -> None:
    from services.reproduction.figures import legend_label

    def v(etc: list[float]) -> dict[str, object]:
        return {"episodes_to_convergence": etc, "median": float(sorted(etc)[len(etc) // 2]),
                "censored": sum(e > 100 for e in etc), "curve_mean": [0.0] * 100}

    assert legend_label("t-sc", v([50.0, 58.0, 70.0])) == "t-sc (median 58 episodes)"
    assert legend_label("policy", v([101.0, 101.0, 101.0])) == "policy (did not converge)"
    assert legend_label("x", v([40.0, 101.0, 101.0])) == \
        "x (median > 100 episodes: 2 of 3 did not converge)"
