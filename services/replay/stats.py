"""Replay statistics: per-session scores, curves, Wilcoxon signed-rank, Mann-Whitney U."""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping, Sequence
from itertools import combinations
from typing import Any

import numpy as np
from scipy import stats

from services.reproduction.runs import (
    convergence_threshold,
    episodes_to_convergence,
    optimal_expected_return,
)
from services.robot_sim.gridworld import Tables

POLICY = "policy"
EPISODES_TO_CONVERGENCE = "episodes_to_convergence"
"""The primary score (the paper's Ex.1 statistic, Fig. 5e): lower learns faster."""
MEAN_RETURN = "mean_return"
"""The secondary score: mean evaluation return over episodes and seeds; higher learns faster."""
METRICS = (EPISODES_TO_CONVERGENCE, MEAN_RETURN)
LOWER_IS_BETTER = {EPISODES_TO_CONVERGENCE: True, MEAN_RETURN: False}
CONVERGENCE_FRACTION = 0.9
"""Criterion of the sorting task: the evaluation return reaches this fraction of the optimum..."""
CONVERGENCE_WINDOW = 3
"""... in the first episode of CONVERGENCE_WINDOW consecutive episodes that all reach it."""


def session_scores(curves: Mapping[str, np.ndarray]) -> dict[str, float]:
    """Per session: the mean evaluation return over episodes and seeds ((seeds, episodes) each),
    i.e. the area under the learning curve divided by the episodes; higher learns faster."""
    return {sid: float(c.mean()) for sid, c in curves.items()}


def optimal_evaluation_return(tables: Sequence[Tables], eval_runs: int) -> float:
    """The best expected mean return of an evaluation: run j sorts the object of episode
    ``j mod len(tables)``, each run from the task's start state (finite-horizon DP, exact)."""
    best = [optimal_expected_return(t) for t in tables]
    return float(np.mean([best[j % len(best)] for j in range(eval_runs)]))


def session_convergence(curves: Mapping[str, np.ndarray], optimum: Mapping[str, float],
                        fraction: float = CONVERGENCE_FRACTION,
                        window: int = CONVERGENCE_WINDOW) -> dict[str, float]:
    """Per session: episodes to convergence averaged over seeds. An experiment converges in the
    first episode e (1-based) from which the evaluation return stays >= ``fraction`` x the
    session's optimum for ``window`` episodes (e included); one that never does within the
    budget counts as episodes + 1 (right-censored). Lower learns faster."""
    return {sid: float(convergence_per_seed(c, optimum[sid], fraction, window).mean())
            for sid, c in curves.items()}


def convergence_per_seed(curves: np.ndarray, optimum: float,
                         fraction: float = CONVERGENCE_FRACTION,
                         window: int = CONVERGENCE_WINDOW) -> np.ndarray:
    """Episodes to convergence of every seed of one session ((seeds, episodes) curves)."""
    return episodes_to_convergence(np.asarray(curves, float),
                                   convergence_threshold(optimum, fraction), window)


def censored_share(curves: Mapping[str, np.ndarray], optimum: Mapping[str, float],
                   fraction: float = CONVERGENCE_FRACTION,
                   window: int = CONVERGENCE_WINDOW) -> float:
    """Share of (session, seed) experiments that never met the criterion within the budget."""
    n = hit = 0
    for sid, c in curves.items():
        etc = convergence_per_seed(c, optimum[sid], fraction, window)
        n += len(etc)
        hit += int(np.sum(etc > c.shape[1]))
    return hit / n if n else 0.0


def learning_curve(curves: Mapping[str, np.ndarray]) -> tuple[list[float], list[float]]:
    """Mean and standard deviation per episode over every (session, seed) experiment."""
    stacked = np.concatenate([c for c in curves.values()], axis=0)
    return stacked.mean(axis=0).tolist(), stacked.std(axis=0).tolist()


def _num(x: float) -> float | None:
    return None if x is None or not math.isfinite(float(x)) else float(x)


def wilcoxon(a: Sequence[float], b: Sequence[float]) -> dict[str, Any]:
    """Wilcoxon signed-rank test of paired a vs b (two-sided; exact p for small n without ties),
    with the normal approximation's z as the paper reports it."""
    x, y = np.asarray(a, float), np.asarray(b, float)
    d = x - y
    out: dict[str, Any] = {"n": len(d), "median_a": _num(np.median(x)) if len(x) else None,
                           "median_b": _num(np.median(y)) if len(y) else None}
    if len(d) == 0 or np.all(d == 0):
        return {**out, "statistic": 0.0, "z": 0.0, "p": 1.0,
                "note": "no sessions" if len(d) == 0 else "all differences are zero"}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        res = stats.wilcoxon(x, y)
        approx = stats.wilcoxon(x, y, method="approx")
    return {**out, "statistic": _num(res.statistic), "z": _num(getattr(approx, "zstatistic",
                                                                        math.nan)),
            "p": _num(res.pvalue)}


def mann_whitney(a: Sequence[float], b: Sequence[float]) -> dict[str, Any]:
    """Two-sided Mann-Whitney U test of a against b (independent samples)."""
    x, y = np.asarray(a, float), np.asarray(b, float)
    out: dict[str, Any] = {"n_a": len(x), "n_b": len(y),
                           "median_a": _num(np.median(x)) if len(x) else None,
                           "median_b": _num(np.median(y)) if len(y) else None}
    if len(x) == 0 or len(y) == 0:
        return {**out, "statistic": None, "p": None, "note": "no sessions"}
    res = stats.mannwhitneyu(x, y, alternative="two-sided")
    return {**out, "statistic": _num(res.statistic), "p": _num(res.pvalue)}


def compare(scores: Mapping[str, Mapping[str, float]],
            metric: str = MEAN_RETURN) -> list[dict[str, Any]]:
    """Wilcoxon signed-rank between every pair of advice variants (paired by session), and
    Mann-Whitney U of every advice variant against policy-only, if it was replayed; every
    entry names the ``metric`` its scores are."""
    if metric not in METRICS:
        raise ValueError(f"unknown metric {metric!r}; known: {', '.join(METRICS)}")
    variants = list(scores)
    advised = [v for v in variants if v != POLICY]
    tests: list[dict[str, Any]] = []
    for a, b in combinations(advised, 2):
        common = sorted(set(scores[a]) & set(scores[b]))
        res = wilcoxon([scores[a][s] for s in common], [scores[b][s] for s in common])
        tests.append({"metric": metric, "test": "wilcoxon", "a": a, "b": b, **res})
    if POLICY in scores:
        for a in advised:
            res = mann_whitney(list(scores[a].values()), list(scores[POLICY].values()))
            tests.append({"metric": metric, "test": "mann-whitney-u", "a": a, "b": POLICY,
                          **res})
    return tests


#: Below this many pairs a two-sided exact Wilcoxon p cannot reach 0.05 (smallest: 2 / 2^n).
WILCOXON_MIN_PAIRS = 6


def small_sample_warning(test: Mapping[str, Any]) -> str | None:
    """What to warn of about one entry of :func:`compare`: a test on one session (or none)
    tells nothing; a Wilcoxon test on fewer than :data:`WILCOXON_MIN_PAIRS` sessions cannot
    come out significant at 0.05 whatever the data. None when the sample is large enough."""
    n = test.get("n")
    if n is None:
        n = min(int(test.get("n_a") or 0), int(test.get("n_b") or 0))
    if n <= 1:
        return (f"the tests compare {n} session{'' if n == 1 else 's'}: no test can tell the "
                f"variants apart (p means nothing)")
    if test.get("test") == "wilcoxon" and n < WILCOXON_MIN_PAIRS:
        return (f"Wilcoxon on {n} sessions: with fewer than {WILCOXON_MIN_PAIRS} its two-sided "
                f"p cannot fall below 0.05")
    return None


def fmt_p(p: float | None) -> str:
    if p is None:
        return "n/a"
    return "< 0.001" if p < 0.001 else f"{p:.3f}"
