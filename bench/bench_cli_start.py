"""Start-up cost of the ``lunaa`` command: wall and CPU time of ``lunaa <args> --help``.

    .venv/bin/python bench/bench_cli_start.py                    # lunaa service --help, 10 runs
    .venv/bin/python bench/bench_cli_start.py --tree /tmp/old    # another checkout's code
    .venv/bin/python bench/bench_cli_start.py --runs 20 -- replay --help

Every ``lunaa service`` child builds the whole parser at each start and restart, so this is the
price of a restart before the service does anything. CPU time (user + sys of the child) is the
figure to compare on a busy machine; wall time also counts waiting for a core.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def one_run(tree: Path, argv: list[str]) -> tuple[float, float]:
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "services.cli", *argv], cwd=tree, check=True,
                   env={**os.environ, "PYTHONPATH": str(tree)}, stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--tree", type=Path, default=ROOT, help="checkout whose code runs")
    ap.add_argument("argv", nargs="*", default=["service", "--help"])
    args = ap.parse_args()
    runs = [one_run(args.tree, args.argv) for _ in range(args.runs)]
    wall = [w for w, _ in runs]
    cpu = [c for _, c in runs]
    print(f"lunaa {' '.join(args.argv)} ({args.tree}, {args.runs} runs, load average "
          f"{os.getloadavg()[0]:.1f}): wall median {statistics.median(wall):.2f} s (min "
          f"{min(wall):.2f}, max {max(wall):.2f}); CPU median {statistics.median(cpu):.2f} s "
          f"(min {min(cpu):.2f})")


if __name__ == "__main__":
    main()
