"""Reference loop vs vectorised engine on the same work: agent-steps per second and the ratio.

    .venv/bin/python bench/bench_engine.py                       # 100 x 100 x 50, lunaa-bcr
    .venv/bin/python bench/bench_engine.py --reference-experiments 10   # reference on a subset

Agent-steps are the training and evaluation steps actually taken (episodes end early at the goal
or in fire). With ``--reference-experiments K`` the reference runs only the first K experiments
(the same seeds as the engine's first K) and its rate is measured on those; the engine always runs
all of them. Both curves are compared on the experiments both ran.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.learner import engine, reference  # noqa: E402
from services.learner.config import variant_config  # noqa: E402
from services.learner.reference import RunSpec  # noqa: E402
from services.robot_sim.gridworld import GridWorldEnv  # noqa: E402
from services.robot_sim.teacher import SimulatedTeacher  # noqa: E402


class CountingEnv(GridWorldEnv):
    """The gridworld, counting the steps the reference loop takes."""

    steps = 0

    def step(self, action: int) -> tuple[int, float, bool, bool, dict[str, Any]]:
        self.steps += 1
        return super().step(action)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--experiments", type=int, default=100)
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--eval-runs", type=int, default=50)
    p.add_argument("--advice-episodes", type=int, default=20)
    p.add_argument("--variant", default="lunaa-bcr")
    p.add_argument("--advice", default="inconsistent",
                   choices=["inconsistent", "consistent", "correct"])
    p.add_argument("--reference-experiments", type=int, default=None, metavar="K",
                   help="run the reference on the first K experiments only and scale")
    p.add_argument("--skip-reference", action="store_true", help="time the engine only")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    if args.experiments < 1 or args.episodes < 1 or args.eval_runs < 1:
        p.error("--experiments, --episodes and --eval-runs must be at least 1")
    k_ref = args.experiments if args.reference_experiments is None else args.reference_experiments
    if not 1 <= k_ref <= args.experiments:
        p.error("--reference-experiments must be between 1 and --experiments")

    env = CountingEnv()
    teacher = SimulatedTeacher.for_tables(env.tables, env.layout.unreliable_state, args.advice)
    config = variant_config(args.variant)
    spec = RunSpec(episodes=args.episodes, advice_episodes=args.advice_episodes,
                   eval_runs=args.eval_runs)
    print(f"work: {args.experiments} experiments x {args.episodes} episodes x {args.eval_runs} "
          f"evaluation runs, {config.variant} (e_start {config.e_start:g}, "
          f"slope {config.slope:g}), {args.advice} advice, seed {args.seed}")

    t0 = time.perf_counter()
    result = engine.run_engine(config, env, teacher, spec, args.seed, args.experiments)
    t_engine = time.perf_counter() - t0
    steps_engine = result.training_steps + result.eval_steps
    rate_engine = steps_engine / t_engine
    print(f"engine:    {t_engine:8.2f} s  {steps_engine:>10,} agent-steps "
          f"({result.training_steps:,} training + {result.eval_steps:,} evaluation)  "
          f"{rate_engine:>12,.0f} steps/s")
    if args.skip_reference:
        return

    t0 = time.perf_counter()
    curves_ref = reference.run_experiments(config, env, teacher, spec, args.seed, k_ref)
    t_ref = time.perf_counter() - t0
    rate_ref = env.steps / t_ref
    scaled = k_ref < args.experiments
    note = f"  (first {k_ref} of {args.experiments} experiments only)" if scaled else ""
    print(f"reference: {t_ref:8.2f} s  {env.steps:>10,} agent-steps{note}  "
          f"{rate_ref:>12,.0f} steps/s")
    if scaled:
        est = t_ref * steps_engine / env.steps
        print(f"reference, scaled to all {args.experiments} experiments by agent-steps: "
              f"~{est:.1f} s")
    same = np.array_equal(curves_ref, result.curves[:k_ref])
    print(f"curves identical on the {k_ref} shared experiments: {same}")
    print(f"speed-up (engine steps/s over reference steps/s): {rate_engine / rate_ref:.1f}x")


if __name__ == "__main__":
    main()
