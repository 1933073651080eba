"""Grid search of the self-confidence (e_start, slope) of Eq. (11) per variant (Fig. 4)."""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, replace
from typing import Any

import numpy as np

from services.experiments.gridworld import (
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
from services.learner.config import variant_config

E_STARTS = (5.0, 10.0, 20.0, 40.0, 80.0)
SLOPES = (0.01, 0.02, 0.05, 0.1, 0.2)
TUNE_SEED = 2026
"""Root seed of tuning runs; figures use seed 0, so the experiments' streams are disjoint."""


def tune(base: Setting, advice: Sequence[str], variants: Sequence[str],
         e_starts: Sequence[float] = E_STARTS, slopes: Sequence[float] = SLOPES,
         workers: int | None = None,
         progress: Callable[[Iterable[Any], int], Iterable[Any]] | None = None,
         ) -> dict[str, Any]:
    """Score every (e_start, slope) per variant; lower objective is better.

    Objective: mean over the advice kinds of the median episodes to convergence (primary
    criterion); ties broken by the larger mean evaluation return over all episodes (area under
    the curve).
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
            medians, aucs = {}, []
            for s in settings:
                c = curves[Job(v, s, e, m)]
                medians[s.advice] = float(np.median(
                    episodes_to_convergence(c, threshold, PRIMARY.window)))
                aucs.append(float(c.mean()))
            rows.append({"e_start": e, "slope": m, "median": medians,
                         "objective": float(np.mean(list(medians.values()))),
                         "auc": float(np.mean(aucs))})
        rows.sort(key=lambda r: (r["objective"], -r["auc"]))
        table[v] = rows
    return {
        "config": {**asdict(base), "advice": list(advice), "variants": list(variants),
                   "e_starts": list(e_starts), "slopes": list(slopes), "engine": ENGINE},
        "objective": "mean over advice kinds of the median episodes to convergence (primary "
                     "criterion); tie: larger mean evaluation return",
        "best": {v: [rows[0]["e_start"], rows[0]["slope"]] for v, rows in table.items()},
        "grid": table,
    }
