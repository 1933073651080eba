"""Grid search of the self-confidence (e_start, slope) of Eq. (11) per variant (Fig. 4)."""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, replace
from typing import Any

import numpy as np

from services.learner.config import variant_config
from services.reproduction.runs import (
    ENGINE,
    PRIMARY,
    Job,
    Setting,
    convergence_threshold,
    episodes_to_convergence,
    optimum_of,
    run_jobs,
    validate,
)

E_STARTS = (0.0, 5.0, 10.0, 20.0, 30.0, 40.0, 60.0, 80.0, 100.0)
"""e_start grid. 100 = the default budget: t_q stays 0 in every training episode, i.e. "no
self-confidence within the budget", so an optimum there is on the grid's edge by construction."""
SLOPES = (0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5)
TUNE_SEED = 2026
"""Root seed of tuning runs; figures use seed 0, so the experiments' streams are disjoint."""


def tune(base: Setting, advice: Sequence[str], variants: Sequence[str],
         e_starts: Sequence[float] = E_STARTS, slopes: Sequence[float] = SLOPES,
         workers: int | None = None,
         progress: Callable[[Iterable[Any], int], Iterable[Any]] | None = None,
         ) -> dict[str, Any]:
    """Score every (e_start, slope) per variant; lower objective is better.

    Objective: mean over the advice kinds of the median episodes to convergence (primary
    criterion). Ties (a plateau: wherever t_q starts after most experiments converged, the
    median cannot see it) are broken by the mean over the advice kinds of the MEAN episodes to
    convergence, which the slow (censored) experiments move, then by the larger mean evaluation
    return over all episodes (area under the curve).
    """
    settings = [replace(base, advice=a) for a in advice]
    for s in settings:
        validate(s, variants)
    for v in variants:
        cfg = variant_config(v)
        if not (cfg.uses_advice and cfg.self_confidence):
            raise ValueError(f"variant {v!r} has no self-confidence to tune")
    grid = [(float(e), float(m)) for e in e_starts for m in slopes]
    jobs = [Job(v, s, e, m) for v in variants for s in settings for e, m in grid]
    curves = run_jobs(jobs, workers, progress)
    threshold = convergence_threshold(optimum_of(base), PRIMARY.fraction)
    table: dict[str, list[dict[str, Any]]] = {}
    for v in variants:
        rows = []
        for e, m in grid:
            medians, means, aucs = {}, {}, []
            for s in settings:
                c = curves[Job(v, s, e, m)]
                etc = episodes_to_convergence(c, threshold, PRIMARY.window)
                medians[s.advice] = float(np.median(etc))
                means[s.advice] = float(np.mean(etc))
                aucs.append(float(c.mean()))
            rows.append({"e_start": e, "slope": m, "median": medians, "mean": means,
                         "objective": float(np.mean(list(medians.values()))),
                         "tie_break": float(np.mean(list(means.values()))),
                         "auc": float(np.mean(aucs))})
        rows.sort(key=lambda r: (r["objective"], r["tie_break"], -r["auc"]))
        table[v] = rows
    best = {v: [rows[0]["e_start"], rows[0]["slope"]] for v, rows in table.items()}
    return {
        "config": {**asdict(base), "advice": list(advice), "variants": list(variants),
                   "e_starts": list(e_starts), "slopes": list(slopes), "engine": ENGINE},
        "objective": "mean over advice kinds of the median episodes to convergence (primary "
                     "criterion); ties: mean over advice kinds of the mean episodes to "
                     "convergence, then the larger mean evaluation return",
        "budget": {"episodes": base.episodes, "experiments": base.experiments,
                   "eval_runs": base.eval_runs, "advice_episodes": base.advice_episodes,
                   "seed": base.seed, "reject_advice": base.reject_advice},
        "best": best,
        "edges": {v: edge_flags(e, m, e_starts, slopes, base.episodes, table[v])
                  for v, (e, m) in best.items()},
        "grid": table,
    }


def first_tq_episode(e_start: float, slope: float, episodes: int) -> int | None:
    """The first training episode (1-based) in which t_q of Eq. (11) is > 0, None if none is
    within ``episodes``. Training episode k (1-based) has e = k - 1, so t_q > 0 from
    e = floor(e_start) + 1 on."""
    if slope <= 0:
        return None
    k = math.floor(e_start) + 2
    return k if k <= episodes else None


def edge_flags(e_start: float, slope: float, e_starts: Sequence[float], slopes: Sequence[float],
               episodes: int, rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Where a variant's optimum sits on the grid: on an edge of e_start or slope, whether its
    t_q ever acts within the budget, and how many grid points tie with it on the objective
    (a plateau: the optimum is then not identified by the objective, only by the tie-break)."""
    best = rows[0]["objective"]
    return {
        "e_start_edge": e_start in (min(e_starts), max(e_starts)),
        "slope_edge": slope in (min(slopes), max(slopes)),
        "first_tq_episode": first_tq_episode(e_start, slope, episodes),
        "ties": sum(1 for r in rows if r["objective"] == best),
    }
