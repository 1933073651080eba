"""Memory a session's keys leave behind in Zenoh: resident set growth per session of the client
process and of the router, for publishers declared and undeclared on each session's keys (as
``bus.Publishers`` does) against plain ``put`` on the same keys.

    .venv/bin/python bench/bench_session_keys.py                 # 3,000 sessions of 6 keys
    .venv/bin/python bench/bench_session_keys.py --sessions 1000 --keys 10

The router runs as ``lunaa router`` in its own process, the client here (no subscriber is
needed for the growth; one on ``lunaa/v1/*/*`` is declared as the recorder would). Prints KiB
per session for each process and pattern. ``--cost`` also prints the publishing CPU time per
message of each pattern (a subscriber process receives them): the price of a plain ``put``.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
import uuid
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

TOPICS = ("control", "state", "action", "advice", "transition", "episode", "trust", "certainty",
          "advice_request", "camera")


def rss_kib(pid: int | str = "self") -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise RuntimeError(f"no VmRSS for {pid}")


def main() -> None:
    from services.common import bus
    from services.common.polling import wait_until
    from services.common.settings import ZenohSettings

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sessions", type=int, default=3000)
    ap.add_argument("--keys", type=int, default=6, help="keys per session (at most 10)")
    ap.add_argument("--cost", action="store_true",
                    help="also the CPU time of one publication, declared publisher vs put")
    args = ap.parse_args()
    topics = TOPICS[:max(1, min(args.keys, len(TOPICS)))]
    endpoint = bus.free_tcp_endpoint()
    router = subprocess.Popen([sys.executable, "-m", "services.cli", "router", "--listen",
                               endpoint], cwd=ROOT, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)
    try:
        z = bus.open_session(ZenohSettings(mode="client", connect=[endpoint]))
        wait_until(lambda: str(z.info.routers_zid()) != "[]", 20, "the router")
        sub = z.declare_subscriber("lunaa/v1/*/*", lambda _s: None)

        def declared(sid: str) -> None:
            for t in topics:
                pub = z.declare_publisher(f"lunaa/v1/{sid}/{t}")
                pub.put(b"{}")
                pub.undeclare()

        def put(sid: str) -> None:
            for t in topics:
                z.put(f"lunaa/v1/{sid}/{t}", b"{}")

        patterns: list[tuple[str, Callable[[str], None]]] = [
            ("declared + undeclared publishers", declared), ("plain put", put)]
        print(f"{args.sessions} sessions x {len(topics)} keys; KiB per session")
        print(f"{'pattern':36} {'client':>8} {'router':>8}")
        for name, run in patterns:
            for _ in range(200):  # warm-up: allocator pools, first declarations
                run(f"s-{uuid.uuid4().hex[:12]}")
            time.sleep(0.5)
            c0, r0 = rss_kib(), rss_kib(router.pid)
            for _ in range(args.sessions):
                run(f"s-{uuid.uuid4().hex[:12]}")
            time.sleep(0.5)
            c1, r1 = rss_kib(), rss_kib(router.pid)
            print(f"{name:36} {(c1 - c0) / args.sessions:8.2f} {(r1 - r0) / args.sessions:8.2f}")
        sub.undeclare()
        if args.cost:
            publish_cost(z, endpoint)
        z.close()
    finally:
        router.kill()
        router.wait(10)


def publish_cost(z: object, endpoint: str, n: int = 20_000, rounds: int = 3) -> None:
    """CPU time per publication (this process), 50 keys round robin, a 300-byte payload, the
    decision topics' QoS, a subscriber in another process."""
    import zenoh

    assert isinstance(z, zenoh.Session)
    listener = subprocess.Popen([sys.executable, "-c", (
        "import sys, time; sys.path.insert(0, sys.argv[1]); from services.common import bus; "
        "from services.common.settings import ZenohSettings; "
        "z = bus.open_session(ZenohSettings(mode='client', connect=[sys.argv[2]])); "
        "s = z.declare_subscriber('lunaa/v1/*/*', lambda x: None); time.sleep(3600)"),
        str(ROOT), endpoint], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        time.sleep(5)  # its subscription reaches the router
        payload = b'{"x": "' + b"a" * 300 + b'"}'
        keys = [f"lunaa/v1/s-{uuid.uuid4().hex[:12]}/state" for _ in range(50)]
        qos = {"congestion_control": zenoh.CongestionControl.BLOCK,
               "priority": zenoh.Priority.INTERACTIVE_HIGH, "express": True}
        print(f"CPU us per publication ({n} messages, {rounds} rounds)")
        for _ in range(rounds):
            pubs = {k: z.declare_publisher(k, reliability=zenoh.Reliability.RELIABLE, **qos)
                    for k in keys}
            t0 = time.process_time()
            for i in range(n):
                pubs[keys[i % 50]].put(payload)
            t1 = time.process_time()
            for i in range(n):
                z.put(keys[i % 50], payload, **qos)
            t2 = time.process_time()
            for pub in pubs.values():
                pub.undeclare()
            declared, put = (t1 - t0) / n * 1e6, (t2 - t1) / n * 1e6
            print(f"  declared publisher {declared:6.1f}   put {put:6.1f}")
    finally:
        listener.kill()
        listener.wait(10)


if __name__ == "__main__":
    main()
