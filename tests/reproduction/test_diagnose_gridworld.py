"""bench/diagnose_gridworld.py: its exact expected return and its instrumented loop."""

from __future__ import annotations

import importlib.util
from pathlib import Path
from types import ModuleType

import numpy as np

from services.reproduction.runs import (
    Job,
    Setting,
    build_world,
    convergence_threshold,
    optimal_expected_return,
    run_job,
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


def test_exact_expected_return_matches_the_cli_s_sampled_evaluation() -> None:
    # run_one replays the CLI's random streams, so its agents are the engine's agents: the
    # engine's sampled evaluation points (50 runs each) scatter around the exact values.
    diag = _load()
    setting = Setting(advice="consistent", experiments=3, episodes=30, seed=5)
    env, _ = build_world(setting)
    thr = convergence_threshold(optimal_expected_return(env.tables), 0.9)
    exact = diag.run_one("lunaa-cr", setting, thr)["exp_return"]
    sampled = run_job(Job("lunaa-cr", setting))
    assert exact.shape == sampled.shape
    # one point's sampling std is at most ~100 / sqrt(50) = 14, the mean of 90 points' ~1.5
    # (measured: 47.8 vs 47.9, correlation 0.91; the agents of seed 6 give 74.6 and 0.46)
    assert abs(sampled.mean() - exact.mean()) < 3.0
    assert np.corrcoef(sampled.ravel(), exact.ravel())[0, 1] > 0.8


def test_counterfactuals_and_the_cost_of_a_wrong_action_at_P() -> None:
    diag = _load()
    setting = Setting(advice="consistent", experiments=2, episodes=25, eval_runs=1, seed=3)
    env, _ = build_world(setting)
    optimum = optimal_expected_return(env.tables)
    thr = convergence_threshold(optimum, 0.9)
    costs = diag.cost_curve(setting, thr)
    returns = list(costs["returns"].values())
    assert np.isclose(returns[0], optimum)  # p = 0: the optimal policy
    assert all(a > b for a, b in zip(returns, returns[1:], strict=False))  # 'up' is fire
    p = costs["p_tolerated"]
    assert 0.0 < p < 1.0
    _, teacher = build_world(setting)
    at = diag.expected_return(env, diag.wrong_at_P_policy(env, teacher, 0, p))
    beyond = diag.expected_return(env, diag.wrong_at_P_policy(env, teacher, 0, p + 1e-3))
    assert at >= thr > beyond
    out = diag.run_one("t-sc", setting, thr)
    np.testing.assert_allclose(out["cost_P_alone"], optimum - out["exp_return_fixOther"])
    assert (out["exp_return_fixOther"] <= optimum + 1e-9).all()
    assert ((out["q_opt_other"] >= 0) & (out["q_opt_other"] <= 1)).all()
    # T-SC follows the advice module with 1 - t_q: in the first episodes t_q = 0 and P's
    # action is the advised 'up' whenever 'up' was advised at P, so P alone costs then
    assert out["cost_P_alone"][:, 10].max() > 0
    # the shipped layout: only the cell below P (row 3, column 1) goes through P optimally
    assert diag.states_via_P(env, teacher) == [16]
    assert set(np.unique(out["q_opt_via_P"])) <= {0.0, 1.0}  # one state
    assert (out["exp_return_Q_fixViaP"] <= optimum + 1e-9).all()
    # T-SC trusts every advice fully (t_h = 1): it follows the advice module with 1 - t_q
    assert (out["follow_other"] <= 1.0 - out["t_q"] + 1e-9).all()
    assert out["follow_other"][:, 5].max() > 0.5  # t_q = 0 and advice seen in most states
    seen = ~np.isnan(out["rmax_min"])
    assert seen[:, -1].all() and (out["rmax_min"][seen] <= out["rmax_max"][seen]).all()
    o = out["o_other"][~np.isnan(out["o_other"])]
    assert ((o >= 0) & (o <= 1)).all()
    per_exp = {f: np.arange(2) + 1 for f in (*diag.CONV_CURVES, "settled_fixOther")}
    split = diag.rmax_split(out, per_exp, setting.advice_episodes)
    assert sum(g["n"] for g in split.values()) == 2
    assert diag.rmax_split(diag.run_one("policy", setting, thr), per_exp, 20) == {}


def test_settled_is_the_episode_from_which_a_curve_stays_above() -> None:
    diag = _load()
    curves = np.array([[90.0, 80, 90, 90], [80.0, 80, 80, 80], [90.0, 90, 90, 90],
                       [90.0, 90, 90, 80]])
    np.testing.assert_array_equal(diag.settled(curves, 87.5), [3, 5, 1, 5])
