"""Batch replay: 28 recorded sessions x 50 seeds x 50 evaluation runs x 3 variants, wall time.

    .venv/bin/python bench/bench_replay.py                  # the issue's budget, 2 workers
    .venv/bin/python bench/bench_replay.py --workers 1      # one process
    .venv/bin/python bench/bench_replay.py --sessions 8 --seeds 10

The study (half Ex.1A, half Ex.1B, false colour prior) is recorded into a fresh SQLite file
first with the replay tests' session player (tests/replay/conftest.py: the learner's state
machine and the sorting env, every message stored as the recorder stores it); that is not
timed. Timed: ``lunaa replay``'s whole batch (load and extract sessions, plan, compute in the
worker processes, store every curve in the database, collect), then the outputs (statistics,
JSON, report.md, two PNGs), then a resumed re-run that finds everything in the database.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from services.replay.jobs import ReplayArgs, run_batch  # noqa: E402
from services.replay.report import write_outputs  # noqa: E402
from storage.db import init_db  # noqa: E402
from tests.replay.conftest import make_study  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sessions", type=int, default=28)
    ap.add_argument("--seeds", type=int, default=50)
    ap.add_argument("--eval-runs", type=int, default=50)
    ap.add_argument("--variants", default="lunaa-cr,t-sc,policy")
    ap.add_argument("--workers", type=int, default=None,
                    help="default: lunaa replay's (the cores, one process for a small batch)")
    opts = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        url = f"sqlite:///{Path(tmp) / 'study.db'}"
        engine = init_db(url)
        t0 = time.perf_counter()
        half = opts.sessions // 2
        make_study(engine, "ex1a", opts.sessions - half, p_prior=0.85, seed=1)
        make_study(engine, "ex1b", half, p_prior=0.85, seed=1000)
        engine.dispose()
        print(f"recorded {opts.sessions} sessions in {time.perf_counter() - t0:.1f} s "
              "(not part of the figure)")
        args = ReplayArgs(db=url, variants=tuple(opts.variants.split(",")), seeds=opts.seeds,
                          eval_runs=opts.eval_runs, workers=opts.workers, progress=False)
        t1 = time.perf_counter()
        result = run_batch(args)
        t2 = time.perf_counter()
        summary = write_outputs(result, Path(tmp) / "out")
        t3 = time.perf_counter()
        again = run_batch(args)
        t4 = time.perf_counter()
        n = result.computed
        print(f"replay: {len(result.loaded.records)} sessions x {opts.seeds} seeds x "
              f"{len(args.variants)} variants = {n} experiments, {result.episodes} episodes, "
              f"{opts.eval_runs} evaluation runs after each, {result.workers} process(es)")
        print(f"  batch (load, compute, store, collect): {t2 - t1:6.2f} s  "
              f"({n / (t2 - t1):,.0f} experiments/s, "
              f"{n * result.episodes * opts.eval_runs / (t2 - t1):,.0f} evaluation runs/s)")
        print(f"  outputs (stats, JSON, report, PNGs):   {t3 - t2:6.2f} s")
        print(f"  total:                                 {t3 - t1:6.2f} s")
        print(f"  resumed re-run (all {again.reused} reused):   {t4 - t3:6.2f} s")
        for t in summary["tests"]:
            print(f"  {t['test']:<15} {t['a']} vs {t['b']}: statistic {t['statistic']}, "
                  f"p {t['p']:.2e}, medians {t['median_a']:.2f} vs {t['median_b']:.2f}")


if __name__ == "__main__":
    main()
