"""bench/diagnose_gridworld.py: its exact expected return and its instrumented loop."""

from __future__ import annotations

import importlib.util
from pathlib import Path
from types import ModuleType

import numpy as np

from services.experiments.gridworld import (
    Setting,
    build_world,
    convergence_threshold,
    optimal_expected_return,
)

SCRIPT = Path(__file__).resolve().parents[2] / "bench" / "diagnose_gridworld.py"


def _load() -> ModuleType:
    spec = importlib.util.spec_from_file_location("diagnose_gridworld", SCRIPT)
    assert spec and spec.loader
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_expected_return_of_the_teachers_correct_policy_is_the_optimum() -> None:
    diag = _load()
    env, teacher = build_world(Setting(advice="correct"))
    pi = np.zeros(env.tables.next_state.shape)
    pi[np.arange(len(pi)), teacher.correct_action] = 1.0
    assert np.isclose(diag.expected_return(env, pi), optimal_expected_return(env.tables))
    pi_up = np.zeros_like(pi)
    pi_up[:, 0] = 1.0  # always up: never reaches the goal from most starts
    assert diag.expected_return(env, pi_up) < optimal_expected_return(env.tables)


def test_run_one_records_advice_at_P_only_for_advised_variants() -> None:
    diag = _load()
    setting = Setting(advice="consistent", experiments=2, episodes=25, eval_runs=1, seed=3)
    env, _ = build_world(setting)
    thr = convergence_threshold(optimal_expected_return(env.tables), 0.9)
    policy = diag.run_one("policy", setting, thr)
    bcr = diag.run_one("lunaa-bcr", setting, thr)
    assert policy["advice_P"].sum() == 0
    assert set(np.unique(policy["p_wrong_eval"])) <= {0.0, 1.0}  # greedy Q only
    assert (bcr["advice_P"][:, 20:] == 0).all()  # advice only in the first 20 episodes
    assert bcr["advice_P"][:, :20].sum() > 0
    np.testing.assert_allclose(bcr["loss_P"],
                               bcr["exp_return_fixP"] - bcr["exp_return"])
