"""The ``lunaa gridworld run|figures|tune`` commands (argument parsing and output only)."""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from services.reproduction.runs import Setting

# numpy, the engine and tqdm load inside the commands, not when the `lunaa` parser is built.


def _progress(desc: str) -> Any:
    def wrap(it: Iterable[Any], total: int) -> Iterable[Any]:
        from tqdm import tqdm

        return tqdm(it, total=total, desc=desc, unit="run", file=sys.stderr, leave=False)
    return wrap


def _csv(kind: type) -> Any:
    def parse(text: str) -> list[Any]:
        items = [t.strip() for t in text.split(",") if t.strip()]
        if not items:
            raise argparse.ArgumentTypeError("expected a comma-separated list")
        try:
            return [kind(t) for t in items]
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a list of {kind.__name__}: {text!r}") from None
    return parse


def _common(p: argparse.ArgumentParser, seed: int | None = 0) -> None:
    p.add_argument("--experiments", type=int, default=100, help="independent experiments")
    p.add_argument("--eval-runs", type=int, default=50, help="evaluation runs after each episode")
    p.add_argument("--episodes", type=int, default=100, help="training episodes per experiment")
    p.add_argument("--advice-episodes", type=int, default=20, help="episodes with advice")
    p.add_argument("--seed", type=int, default=seed, help="root seed of the experiments")
    p.add_argument("--layout", default=None, help="layout file (default: the paper's 4x5 grid)")
    p.add_argument("--wrong-action", default="up", choices=["up", "down", "left", "right"],
                   help="the consistent wrong advice at P")
    p.add_argument("--p-uncertain-correct", type=float, default=0.05,
                   help="P(uncertain | advice correct), false negatives of b")
    p.add_argument("--p-certain-incorrect", type=float, default=0.05,
                   help="P(certain | advice incorrect), false positives of b")
    p.add_argument("--reject-advice", action=argparse.BooleanOptionalAction, default=True,
                   help="reject given advice with p_reject of Eq. (14), Algorithm 1 line 11 "
                        "(default; --no-reject-advice: follow every advice, as before)")
    p.add_argument("--eval-explore", action="store_true",
                   help="keep epsilon-greedy in the Q part of evaluation runs")
    p.add_argument("--workers", type=int, default=None, help="processes (default: all cores)")


def _setting(args: argparse.Namespace, advice: str = "inconsistent") -> Setting:
    from services.reproduction.runs import Setting

    return Setting(advice=advice, experiments=args.experiments, eval_runs=args.eval_runs,
                   episodes=args.episodes, advice_episodes=args.advice_episodes, seed=args.seed,
                   layout=args.layout, wrong_action=args.wrong_action,
                   p_uncertain_correct=args.p_uncertain_correct,
                   p_certain_incorrect=args.p_certain_incorrect, reject_advice=args.reject_advice,
                   eval_explore=args.eval_explore)


def _write_json(doc: dict[str, Any], path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc, indent=1))


def cmd_run(args: argparse.Namespace) -> int:
    from services.reproduction.runs import run_comparison

    setting = _setting(args, args.advice)
    t0 = time.perf_counter()
    doc = run_comparison(setting, args.variants, args.e_start, args.slope, args.workers,
                         _progress("gridworld run"))
    doc["timing_s"] = time.perf_counter() - t0
    kw = doc["kruskal"]
    for name, v in doc["variants"].items():
        print(f"{name:>16}: median episodes to convergence {v['median']:g} "
              f"(censored {v['censored']}/{setting.experiments}), strict {v['strict']['median']:g}")
    if kw is not None:
        print(f"Kruskal-Wallis chi2 = {kw['statistic']:.2f}, p = {kw['p']:.3g}")
    print(f"took {doc['timing_s']:.1f} s")
    if args.out:
        _write_json(doc, Path(args.out) / "gridworld_run.json")
    if args.json:
        _write_json(doc, Path(args.json))
    return 0


def cmd_figures(args: argparse.Namespace) -> int:
    from services.reproduction.figures import run_figures  # matplotlib only when plotting

    t0 = time.perf_counter()
    out = Path(args.out)
    doc = run_figures(_setting(args), out, args.workers, _progress("gridworld figures"))
    took = time.perf_counter() - t0
    print(f"wrote {len(doc['panels'])} panels to {out} ({doc['config']['distinct_runs']} "
          f"distinct runs) in {took:.1f} s")
    if args.json:
        _write_json(doc, Path(args.json))
    return 0


def cmd_tune(args: argparse.Namespace) -> int:
    from services.reproduction.tuning import E_STARTS, SLOPES, TUNE_SEED, tune

    # The defaults live in tuning.py (numpy): filled in here, not at parser build.
    for name, default in (("e_starts", E_STARTS), ("slopes", SLOPES)):
        if getattr(args, name) is None:
            setattr(args, name, list(default))
    if args.seed is None:
        args.seed = TUNE_SEED
    t0 = time.perf_counter()
    doc = tune(_setting(args), args.advice, args.variants, args.e_starts, args.slopes,
               args.workers, _progress("gridworld tune"))
    doc["timing_s"] = time.perf_counter() - t0
    for v, rows in doc["grid"].items():
        for r in rows[:3]:
            meds = ", ".join(f"{k} {m:g}" for k, m in r["median"].items())
            print(f"{v:>10}: e_start={r['e_start']:g} slope={r['slope']:g} objective "
                  f"{r['objective']:g} ({meds}), mean return {r['auc']:.1f}")
    for v, flags in doc["edges"].items():
        where = [n for n, k in (("e_start", "e_start_edge"), ("slope", "slope_edge")) if flags[k]]
        note = f"ON THE GRID'S EDGE ({', '.join(where)})" if where else "interior"
        print(f"{v:>10}: optimum {note}; {flags['ties']} grid point(s) tie on the objective; "
              f"t_q > 0 from training episode {flags['first_tq_episode'] or 'never (budget)'}")
    print("best:", json.dumps(doc["best"]), f"({doc['timing_s']:.1f} s)")
    if args.json:
        _write_json(doc, Path(args.json))
    return 0


def _check_variants(text: str) -> list[str]:
    from services.reproduction.runs import Setting, validate

    names = _csv(str)(text)
    validate(Setting(), names)  # unknown names -> ValueError naming the known ones
    return list(names)


def _variants(text: str) -> list[str]:
    try:
        return _check_variants(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _advice_list(text: str) -> list[str]:
    items = _csv(str)(text)
    bad = [a for a in items if a not in ("correct", "inconsistent", "consistent")]
    if bad:
        raise argparse.ArgumentTypeError(f"unknown advice {bad[0]!r}; use correct, inconsistent "
                                         "or consistent")
    return list(items)


def register(subparsers: Any) -> None:
    grid = subparsers.add_parser("gridworld", help="the paper's gridworld experiments (IV-A)")
    sub = grid.add_subparsers(dest="gridworld_command", required=True)

    run = sub.add_parser("run", help="compare variants under one kind of advice")
    run.add_argument("--advice", required=True, choices=["correct", "inconsistent", "consistent"])
    run.add_argument("--variants", required=True, type=_variants,
                     help="comma-separated, e.g. policy,t-sc,lunaa-cr")
    run.add_argument("--e-start", type=float, default=None,
                     help="self-confidence start episode for every variant (default: tuned)")
    run.add_argument("--slope", type=float, default=None,
                     help="self-confidence slope for every variant (default: tuned)")
    run.add_argument("--out", default=None, help="directory for gridworld_run.json")
    run.add_argument("--json", default=None, help="write the result JSON here")
    _common(run)
    run.set_defaults(func=cmd_run)

    fig = sub.add_parser("figures", help="Fig. 3b-d and 4a-c, report.md and JSON")
    fig.add_argument("--out", required=True, help="output directory")
    fig.add_argument("--json", default=None, help="also write the JSON here")
    _common(fig)
    fig.set_defaults(func=cmd_figures)

    tn = sub.add_parser("tune", help="grid search of (e_start, slope) per variant")
    tn.add_argument("--advice", type=_advice_list, default=["inconsistent", "consistent"],
                    help="comma-separated advice kinds to tune on (objective averages them)")
    tn.add_argument("--variants", type=_variants, default=["t-sc", "lunaa-cr", "lunaa-bcr"])
    tn.add_argument("--e-starts", type=_csv(float), default=None,
                    help="comma-separated e_tq,start values (default: tuning.E_STARTS)")
    tn.add_argument("--slopes", type=_csv(float), default=None,
                    help="comma-separated slopes m_tq (default: tuning.SLOPES)")
    tn.add_argument("--json", default=None, help="write the whole grid here")
    _common(tn, seed=None)  # None: tuning.TUNE_SEED
    tn.set_defaults(func=cmd_tune)
