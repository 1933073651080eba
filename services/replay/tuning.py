"""Grid search of the self-confidence (e_start, slope) of Eq. (11) for the sorting task, by
replaying recorded (in practice: simulated) sessions; ``lunaa replay --tune``.

Every grid point is one ``run_batch`` with explicit --e-start/--slope, so its curves are stored in
the database like any replay and a re-run reuses them.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from typing import Any

import numpy as np

from services.learner.config import variant_config
from services.replay import stats
from services.replay.jobs import ReplayArgs, load_sessions, run_batch
from services.replay.report import session_optima
from services.reproduction.tuning import edge_flags
from storage.db import open_existing, session_factory, upgrade

E_STARTS = (0.0, 1.0, 2.0, 3.0, 4.0, 6.0, 8.0, 12.0, 16.0, 20.0)
"""e_start grid for the sorting task (Ex.1: 20 episodes, advice in the first 8). 20 = the budget:
t_q stays 0 in every episode, so an optimum there is on the grid's edge by construction."""
SLOPES = (0.02, 0.05, 0.1, 0.2, 0.3, 0.5, 1.0)


def tune_replay(args: ReplayArgs, e_starts: Sequence[float] = E_STARTS,
                slopes: Sequence[float] = SLOPES) -> dict[str, Any]:
    """Score every (e_start, slope) per variant with self-confidence; lower objective is better.

    Objective: the median over sessions of the primary score (episodes to convergence, mean over
    seeds). Ties: the mean over sessions of the same score, then the larger median mean return.
    """
    variants = [v for v in args.variants
                if variant_config(v).uses_advice and variant_config(v).self_confidence]
    if not variants:
        raise ValueError("--tune: none of --variants has a self-confidence to tune "
                         "(policy and advice-module have none)")
    grid = [(float(e), float(m)) for e in e_starts for m in slopes]
    engine = open_existing(args.db)
    try:
        upgrade(engine)
        loaded = load_sessions(session_factory(engine), args)  # once, not per grid point
    finally:
        engine.dispose()
    table: dict[str, list[dict[str, Any]]] = {}
    episodes = 0
    n_sessions = 0
    for v in variants:
        rows = []
        for e, m in grid:
            res = run_batch(replace(args, variants=(v,), e_start=e, slope=m), loaded)
            episodes, n_sessions = res.episodes, len(res.loaded.records)
            optima = session_optima(res)
            primary = list(stats.session_convergence(res.curves[v], optima).values())
            ret = list(stats.session_scores(res.curves[v]).values())
            if not primary:
                raise ValueError("--tune: no session to replay")
            rows.append({"e_start": e, "slope": m, "objective": float(np.median(primary)),
                         "tie_break": float(np.mean(primary)),
                         "median_mean_return": float(np.median(ret)),
                         "censored_share": stats.censored_share(res.curves[v], optima)})
        rows.sort(key=lambda r: (r["objective"], r["tie_break"], -r["median_mean_return"]))
        table[v] = rows
    best = {v: [rows[0]["e_start"], rows[0]["slope"]] for v, rows in table.items()}
    edges = {v: edge_flags(e, m, e_starts, slopes, episodes, table[v])
             for v, (e, m) in best.items()}
    return {
        "objective": "median over sessions of episodes to convergence (mean over seeds); "
                     "ties: mean over sessions, then the larger median mean return",
        "budget": {"sessions": n_sessions, "episodes": episodes, "seeds": args.seeds,
                   "eval_runs": args.eval_runs, "base_seed": args.base_seed},
        "e_starts": list(e_starts), "slopes": list(slopes),
        "best": best, "edges": edges, "grid": table,
    }
