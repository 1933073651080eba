"""Convergence criteria, optimum, job deduplication and the statistical ordering of variants."""

from __future__ import annotations

from collections import deque
from dataclasses import replace

import numpy as np
import pytest

from services.reproduction.runs import (
    PRIMARY,
    Job,
    Setting,
    convergence_threshold,
    episodes_to_convergence,
    group_statistics,
    optimal_expected_return,
    run_comparison,
    run_jobs,
)
from services.robot_sim.gridworld import GridWorldEnv, Layout


def test_episodes_to_convergence_first_full_window_one_based() -> None:
    curves = np.array([
        [0, 9, 9, 9, 0, 9, 9, 9, 9],  # the first window of 3 starts at episode 2
        [9, 9, 9, 0, 0, 0, 0, 0, 0],  # converged at once
        [0, 0, 0, 0, 0, 0, 9, 9, 9],  # the last possible window
        [9, 9, 0, 9, 9, 0, 0, 9, 9],  # never three in a row: censored
    ], dtype=float)
    assert episodes_to_convergence(curves, 9.0, 3).tolist() == [2, 1, 7, 10]


def test_episodes_to_convergence_censors_budgets_shorter_than_the_window() -> None:
    assert episodes_to_convergence(np.full((2, 3), 100.0), 0.0, 5).tolist() == [4, 4]


def test_threshold_is_a_fraction_of_the_optimum_or_a_margin_below_a_negative_one() -> None:
    assert convergence_threshold(100.0, 0.9) == pytest.approx(90.0)
    assert convergence_threshold(-10.0, 0.9) == pytest.approx(-11.0)


def _bfs_optimum(layout: Layout) -> float:
    """Independent check: 100 - (shortest path length - 1), averaged over the start cells."""
    rows, cols = layout.shape
    total = 0.0
    for start in layout.start_states:
        dist = {start: 0}
        queue = deque([start])
        best = None
        while queue and best is None:
            s = queue.popleft()
            r, c = divmod(s, cols)
            for dr, dc in ((-1, 0), (1, 0), (0, -1), (0, 1)):
                rr, cc = r + dr, c + dc
                if not (0 <= rr < rows and 0 <= cc < cols) or layout.rows[rr][cc] == "#":
                    continue
                s2 = rr * cols + cc
                if layout.cell(s2) == "G":
                    best = dist[s] + 1
                    break
                if layout.cell(s2) in ".P" and s2 not in dist:
                    dist[s2] = dist[s] + 1
                    queue.append(s2)
        assert best is not None and best <= 15
        total += 100.0 - (best - 1)
    return total / len(layout.start_states)


def test_optimal_expected_return_matches_shortest_paths() -> None:
    env = GridWorldEnv()
    assert optimal_expected_return(env.tables) == pytest.approx(_bfs_optimum(env.layout))


def test_optimal_expected_return_of_an_unreachable_goal_is_the_truncation_return() -> None:
    # The goal is walled off: the best is to walk 15 steps, 14 of them at -1, the last at 0.
    env = GridWorldEnv(Layout.parse("P.#G\n"))
    assert optimal_expected_return(env.tables) == pytest.approx(-14.0)


def test_group_statistics_identical_samples_and_ordering() -> None:
    same = group_statistics({"a": np.full(5, 101), "b": np.full(5, 101)})
    assert same["kruskal"]["p"] == 1.0
    st = group_statistics({"fast": np.arange(10, 30), "slow": np.arange(60, 80)})
    assert 0.0 <= st["kruskal"]["p"] < 1e-3
    assert st["posthoc_conover"]["fast"]["slow"] == st["posthoc_conover"]["slow"]["fast"] < 1e-3


def test_jobs_run_once_and_do_not_depend_on_the_number_of_workers() -> None:
    s = Setting(advice="inconsistent", experiments=3, eval_runs=2, episodes=12)
    jobs = [Job("policy", s), Job("policy", replace(s, advice="consistent")),
            Job("t-sc", s), Job("t-sc", s, *_tuned("t-sc"))]
    # policy ignores advice and the tuned values are the defaults: two distinct runs
    assert len({j.canonical() for j in jobs}) == 2
    serial = run_jobs(jobs, workers=1)
    parallel = run_jobs(jobs, workers=2)
    for j in jobs:
        assert serial[j].shape == (3, 12)
        np.testing.assert_array_equal(serial[j], parallel[j])
    np.testing.assert_array_equal(serial[jobs[0]], serial[jobs[1]])


def _tuned(variant: str) -> tuple[float, float]:
    from services.learner.config import variant_config

    cfg = variant_config(variant)
    return cfg.e_start, cfg.slope


def test_correct_advice_makes_the_advice_module_converge_faster_than_policy_only() -> None:
    s = Setting(advice="correct", experiments=30, eval_runs=20, episodes=60, seed=7)
    res = run_comparison(s, ["policy", "advice-module"], workers=2)
    am = res["variants"]["advice-module"]
    pol = res["variants"]["policy"]
    assert am["median"] + 20 < pol["median"]
    assert res["posthoc_conover"]["advice-module"]["policy"] < 0.001
    assert res["convergence"]["primary"]["threshold"] == pytest.approx(
        0.9 * res["convergence"]["primary"]["optimal_expected_return"])
    assert PRIMARY.window == res["convergence"]["primary"]["window"]


def test_inconsistent_wrong_advice_breaks_the_advice_module_but_not_lunaa_cr() -> None:
    # Fig. 3b: following H with full trust fails in a large share of experiments.
    s = Setting(advice="inconsistent", experiments=60, eval_runs=30, episodes=100, seed=11)
    res = run_comparison(s, ["advice-module", "lunaa-cr"], workers=2)
    am, cr = res["variants"]["advice-module"], res["variants"]["lunaa-cr"]
    assert am["censored"] >= 20 > 5 >= cr["censored"]
    assert cr["median"] + 20 < am["median"]
    assert res["kruskal"]["p"] < 0.01


def test_first_tq_episode_and_edge_flags() -> None:
    from services.reproduction.tuning import edge_flags, first_tq_episode

    # Training episode k (1-based) has e = k - 1; t_q = (e - e_start) * slope > 0 once e > e_start.
    assert first_tq_episode(0.0, 0.1, 100) == 2
    assert first_tq_episode(10.0, 0.02, 100) == 12
    assert first_tq_episode(98.0, 0.5, 100) == 100
    assert first_tq_episode(99.0, 0.5, 100) is None  # t_q never acts within the budget
    rows = [{"objective": 40.0}, {"objective": 40.0}, {"objective": 41.0}]
    flags = edge_flags(100.0, 0.05, [0.0, 50.0, 100.0], [0.01, 0.05, 0.1], 100, rows)
    assert flags == {"e_start_edge": True, "slope_edge": False, "first_tq_episode": None,
                     "ties": 2}


def test_fig4_variations_all_act_within_the_budget() -> None:
    from services.reproduction.figures import variations
    from services.reproduction.tuning import first_tq_episode

    for variant in ("t-sc", "lunaa-bcr"):
        for e_start in (10.0, 100.0):
            jobs = variations(variant, Setting(advice="consistent", episodes=100),
                              (e_start, 0.01))
            # the tuned point itself may not act; every variation around the centre does
            acting = [j for label, j in jobs.items() if "(tuned)" not in label]
            assert len(acting) >= 5 and any("(tuned)" in label for label in jobs)
            for j in acting:
                assert first_tq_episode(j.e_start, j.slope, 100) is not None, (variant, j)
