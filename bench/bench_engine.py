"""The engine before and after numba, side by side on the same work: agent-steps per second.

    .venv/bin/python bench/bench_engine.py                  # 100 x 100 x 50, lunaa-bcr, 5 repeats
    .venv/bin/python bench/bench_engine.py --cold           # also the numba compile from scratch
    .venv/bin/python bench/bench_engine.py --reference-experiments 0   # skip the reference

"before" is the numpy lockstep engine as it was at ``--before REV`` (services/learner/engine.py,
learners.py and advice_source.py of that commit, loaded from git under another package name);
"after" is the engine of this checkout. Both run the same work ``--repeat`` times in this
process, interleaved (before, after, before, ...), so load from other jobs on the machine hits
both alike; the ratios of their medians are the figures to quote. Wall and CPU time (this
process's) are both printed: on a shared machine, CPU time is the steadier one. The first call
of the numba engine in a process loads its compiled kernels from numba's cache (or compiles
them); it is timed apart and left out of the repeats. ``--cold`` also times, in a subprocess
with an empty NUMBA_CACHE_DIR, the compile from scratch and then the cache load.

Agent-steps are the training and evaluation steps actually taken (episodes end early at the goal
or in fire). The reference loop (reference.py) runs on the first K experiments (the same seeds)
and every path's curves are compared.
"""

from __future__ import annotations

import argparse
import importlib
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from services.learner import engine, reference  # noqa: E402
from services.learner.config import variant_config  # noqa: E402
from services.learner.reference import RunSpec  # noqa: E402
from services.robot_sim.gridworld import GridWorldEnv  # noqa: E402
from services.robot_sim.teacher import SimulatedTeacher  # noqa: E402

BEFORE = "360a9b8"
"""The last numpy engine on main (one AdviceSource, before the numba kernels)."""
_BEFORE_FILES = ("engine", "learners", "advice_source")

_COLD = """
import sys, time
t0 = time.perf_counter(); c0 = time.process_time()
from services.learner import engine
from services.learner.config import variant_config
from services.learner.reference import RunSpec
from services.robot_sim.gridworld import GridWorldEnv
from services.robot_sim.teacher import SimulatedTeacher
env = GridWorldEnv()
teacher = SimulatedTeacher.for_tables(env.tables, env.layout.unreliable_state, "inconsistent")
engine.run_engine(variant_config("lunaa-bcr"), env, teacher, RunSpec(1, 1, 1), 0, 1)
print(time.perf_counter() - t0, time.process_time() - c0)
"""


class CountingEnv(GridWorldEnv):
    """The gridworld, counting the steps the reference loop takes."""

    steps = 0

    def step(self, action: int) -> tuple[int, float, bool, bool, dict[str, Any]]:
        self.steps += 1
        return super().step(action)


def load_before(rev: str) -> ModuleType | None:
    """The engine module of commit ``rev``, importing its own learners and advice_source."""
    pkg = "_engine_before"
    out = Path(tempfile.mkdtemp(prefix="bench-engine-")) / pkg
    out.mkdir()
    (out / "__init__.py").write_text("")
    for name in _BEFORE_FILES:
        shown = subprocess.run(
            ["git", "-C", str(ROOT), "show", f"{rev}:services/learner/{name}.py"],
            capture_output=True, text=True)
        if shown.returncode != 0:
            print(f"before: cannot read {name}.py at {rev} ({shown.stderr.strip()}); skipped")
            return None
        text = shown.stdout
        for other in _BEFORE_FILES:
            text = text.replace(f"services.learner.{other}", f"{pkg}.{other}")
        (out / f"{name}.py").write_text(text)
    sys.path.insert(0, str(out.parent))
    return importlib.import_module(f"{pkg}.engine")


def timed(fn: Callable[[], Any]) -> tuple[Any, float, float]:
    w, c = time.perf_counter(), time.process_time()
    result = fn()
    return result, time.perf_counter() - w, time.process_time() - c


def cold_start() -> None:
    """Compile from scratch, then load from the cache, each in a fresh process."""
    with tempfile.TemporaryDirectory(prefix="numba-cache-") as cache:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache, "PYTHONPATH": str(ROOT)}
        for what in ("compile (empty cache)", "cache load (second process)"):
            done = subprocess.run([sys.executable, "-c", _COLD], env=env, capture_output=True,
                                  text=True, check=True)
            wall, cpu = (float(x) for x in done.stdout.split())
            print(f"  first run in a new process, {what}: {wall:.2f} s wall, {cpu:.2f} s CPU "
                  "(imports + one tiny run)")


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--experiments", type=int, default=100)
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--eval-runs", type=int, default=50)
    p.add_argument("--advice-episodes", type=int, default=20)
    p.add_argument("--variant", default="lunaa-bcr")
    p.add_argument("--advice", default="inconsistent",
                   choices=["inconsistent", "consistent", "correct"])
    p.add_argument("--reject-advice", action="store_true")
    p.add_argument("--repeat", type=int, default=5)
    p.add_argument("--before", default=BEFORE, metavar="REV",
                   help="commit whose numpy engine is 'before' (default %(default)s); '' skips")
    p.add_argument("--reference-experiments", type=int, default=10, metavar="K",
                   help="run the reference loop on the first K experiments (0: skip)")
    p.add_argument("--cold", action="store_true", help="also time the numba compile")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    if min(args.experiments, args.episodes, args.eval_runs, args.repeat) < 1:
        p.error("--experiments, --episodes, --eval-runs and --repeat must be at least 1")
    if not 0 <= args.reference_experiments <= args.experiments:
        p.error("--reference-experiments must be between 0 and --experiments")

    env = CountingEnv()
    teacher = SimulatedTeacher.for_tables(env.tables, env.layout.unreliable_state, args.advice)
    config = variant_config(args.variant, reject_advice=args.reject_advice)
    spec = RunSpec(episodes=args.episodes, advice_episodes=args.advice_episodes,
                   eval_runs=args.eval_runs)
    print(f"work: {args.experiments} experiments x {args.episodes} episodes x {args.eval_runs} "
          f"evaluation runs, {config.variant} (e_start {config.e_start:g}, slope "
          f"{config.slope:g}, reject_advice {config.reject_advice}), {args.advice} advice, "
          f"seed {args.seed}; load average {os.getloadavg()[0]:.1f}")

    def run(module: ModuleType) -> Callable[[], Any]:
        return lambda: module.run_engine(config, env, teacher, spec, args.seed, args.experiments)

    paths: dict[str, Callable[[], Any]] = {}
    before = load_before(args.before) if args.before else None
    if before is not None:
        paths[f"before (numpy, {args.before})"] = run(before)
    paths["after (numba)"] = run(engine)
    first, wall, cpu = timed(paths["after (numba)"])
    print(f"first numba call in this process (cache load or compile): {wall:.2f} s wall, "
          f"{cpu:.2f} s CPU; not in the repeats")
    times: dict[str, list[tuple[float, float]]] = {name: [] for name in paths}
    results: dict[str, Any] = {}
    for _ in range(args.repeat):
        for name, fn in paths.items():
            results[name], wall, cpu = timed(fn)
            times[name].append((wall, cpu))
    steps = first.training_steps + first.eval_steps
    print(f"agent-steps per run: {steps:,} ({first.training_steps:,} training + "
          f"{first.eval_steps:,} evaluation); {args.repeat} repeats each, interleaved")
    print(f"{'path':<28}{'wall s med/min':>18}{'CPU s med/min':>18}"
          f"{'M steps/CPU-s':>16}{'M steps/wall-s':>16}")
    med: dict[str, tuple[float, float]] = {}
    for name, ts in times.items():
        walls, cpus = [t[0] for t in ts], [t[1] for t in ts]
        med[name] = (statistics.median(walls), statistics.median(cpus))
        print(f"{name:<28}{med[name][0]:>9.3f} /{min(walls):>6.3f}"
              f"{med[name][1]:>11.3f} /{min(cpus):>6.3f}"
              f"{steps / med[name][1] / 1e6:>16.1f}{steps / med[name][0] / 1e6:>16.1f}")
    if before is not None:
        b, a = med[next(iter(paths))], med["after (numba)"]
        print(f"after vs before (medians): {b[1] / a[1]:.1f}x less CPU, "
              f"{b[0] / a[0]:.1f}x less wall time")
        same = np.array_equal(results[next(iter(paths))].curves, first.curves)
        print(f"curves of before and after identical on all {args.experiments} experiments: "
              f"{same}")
    k = args.reference_experiments
    if k:
        env.steps = 0
        curves_ref, wall, cpu = timed(
            lambda: reference.run_experiments(config, env, teacher, spec, args.seed, k))
        print(f"reference loop, first {k} experiments: {wall:.2f} s wall, {cpu:.2f} s CPU, "
              f"{env.steps:,} agent-steps, {env.steps / cpu / 1e6:.3f} M steps/CPU-s "
              f"(after is {steps / med['after (numba)'][1] / (env.steps / cpu):.0f}x that)")
        print(f"curves identical to the reference on those {k}: "
              f"{np.array_equal(curves_ref, first.curves[:k])}")
    if args.cold:
        cold_start()


if __name__ == "__main__":
    main()
