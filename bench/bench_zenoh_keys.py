"""What a fresh per-session key costs a Zenoh client, and how that grows with the keys it used.

    .venv/bin/python bench/bench_zenoh_keys.py                 # 6 cycles of 500 keys
    .venv/bin/python bench/bench_zenoh_keys.py --cycles 8 --keys 500 --no-subscriber

Every session has keys of its own (``lunaa/v1/<session>/<topic>``), so each start makes the
services declare fresh publishers (bus.Publishers, one per key). This starts a router (the
Python binding, in this process), a client that declares publishers and a client subscribed to
``lunaa/v1/*/*`` (the learner's channel; ``--no-subscriber``: none), and in each cycle declares
``--keys`` publishers on fresh keys, puts once on each and undeclares them all. It prints the
declaring thread's CPU per declare + put, so nothing is left declared between cycles: a cost
that grows from cycle to cycle is a cost of the keys used before.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

ROOT = Path(os.environ.get("BENCH_ROOT") or Path(__file__).resolve().parents[1])
sys.path.insert(0, str(ROOT))

from services.common import bus  # noqa: E402
from services.common.settings import ZenohSettings  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=6)
    ap.add_argument("--keys", type=int, default=500)
    ap.add_argument("--no-subscriber", action="store_true")
    args = ap.parse_args()
    endpoint = bus.free_tcp_endpoint()
    router = bus.open_router(endpoint)
    client = ZenohSettings(mode="client", connect=[endpoint])
    z = bus.open_session(client)
    z2 = bus.open_session(client)
    sub = None if args.no_subscriber else z2.declare_subscriber("lunaa/v1/*/*", lambda _s: None)
    time.sleep(0.5)
    n = 0
    try:
        for cycle in range(args.cycles):
            keys = [f"lunaa/v1/s-{n + j:012x}/state" for j in range(args.keys)]
            n += args.keys
            cpu, wall = time.thread_time(), time.perf_counter()
            pubs = [z.declare_publisher(k) for k in keys]
            for p in pubs:
                p.put(b"{}")
            cpu, wall = time.thread_time() - cpu, time.perf_counter() - wall
            for p in pubs:
                p.undeclare()
            print(f"cycle {cycle}: {args.keys} fresh keys ({n} used so far): declare + put "
                  f"{cpu / args.keys * 1e6:7.0f} us CPU, {wall / args.keys * 1e6:7.0f} us wall "
                  f"each; none left declared", flush=True)
        print(f"load average (1 min) {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs")
    finally:
        if sub is not None:
            sub.undeclare()
        z.close()
        z2.close()
        router.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
