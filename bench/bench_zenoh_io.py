"""What a message costs in Zenoh's Python binding: express or batched, callback or channel.

    .venv/bin/python bench/bench_zenoh_io.py              # both parts, about 1 min
    .venv/bin/python bench/bench_zenoh_io.py --part puts  # or --part echo

A router (the Python binding in router mode) runs in this process; every other role is its own
process, so that each process's CPU time (``time.process_time()``, all its threads) is its own.

1. ``puts``: a publisher process puts ``--messages`` payloads of the size of a ``state``
   (about 270 bytes) with the decision topics' QoS (reliable, BLOCK, INTERACTIVE_HIGH), express
   or not, back-to-back or in bursts of 10 with 0.5 ms pauses; a subscriber process takes them
   from a FIFO channel. Printed: CPU per message in the publisher, the router and the
   subscriber.
2. ``echo``: 50 messages in flight between this process and an echo process that re-publishes
   each one it receives; the echo takes its samples either from a Zenoh callback that puts them
   on a ``queue.Queue`` for a worker thread (the services' pattern before
   ``services/common/worker.py``) or from a ``FifoChannel`` on its worker thread (the pattern
   now), and publishes express, or batched while more input is queued. Printed: messages per
   second and per echo CPU-second.

docs/PERFORMANCE.md ("Services") cites the figures.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import zenoh  # noqa: E402

from services.common import bus  # noqa: E402
from services.common.settings import ZenohSettings  # noqa: E402

PAYLOAD = json.dumps({
    "schema_version": 1, "session_id": "bench-tp50-12", "timestamp_ms": 1765540000000.123,
    "episode": 3, "step": 2, "state_id": 5, "actions": [0, 1, 2, 3],
    "action_names": ["GO-TO-OBJECT", "GRASP", "DROP", "GO-TO-BOX-1"],
    "state_name": "HIGH/AT-OBJECT"}).encode()
IN_FLIGHT = 50


def _session(endpoint: str) -> zenoh.Session:
    return bus.open_session(ZenohSettings(mode="client", connect=[endpoint]))


def _publisher(z: zenoh.Session, key: str, express: bool) -> zenoh.Publisher:
    return z.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK,
                               priority=zenoh.Priority.INTERACTIVE_HIGH, express=express,
                               encoding=zenoh.Encoding.APPLICATION_JSON)


# --- roles, each in its own process ------------------------------------------------------------
def role_pub(endpoint: str, mode: str, n: int) -> None:
    z = _session(endpoint)
    pub = _publisher(z, "bench/io/s-1/state", express=mode.endswith("express"))
    time.sleep(0.5)  # let the subscription reach us
    bursts = mode.startswith("bursts")
    c0 = time.process_time()
    for i in range(n):
        pub.put(PAYLOAD)
        if bursts and i % 10 == 9:
            time.sleep(0.0005)
    print(json.dumps({"pub_us": 1e6 * (time.process_time() - c0) / n}), flush=True)
    time.sleep(1.0)  # let Zenoh send what is queued before the session closes


def role_sub(endpoint: str, n: int) -> None:
    z = _session(endpoint)
    sub = z.declare_subscriber("bench/io/*/state", zenoh.handlers.FifoChannel(n + 16))
    channel = sub.handler
    print("ready", flush=True)
    first = channel.recv()
    c0 = time.process_time()
    for _ in range(n - 1):
        s = channel.recv()
        str(s.key_expr), s.payload.to_bytes()
    del first
    print(json.dumps({"sub_us": 1e6 * (time.process_time() - c0) / (n - 1)}), flush=True)


def role_echo(endpoint: str, mode: str) -> None:
    z = _session(endpoint)
    pubs: dict[tuple[str, bool], zenoh.Publisher] = {}

    def put(key: str, payload: bytes, express: bool) -> None:
        pub = pubs.get((key, express))
        if pub is None:
            pub = pubs[(key, express)] = _publisher(z, key, express)
        pub.put(payload)

    def handle(s: zenoh.Sample) -> tuple[str, bytes]:
        raw = s.payload.to_bytes()
        json.loads(raw)  # a service decodes what it takes
        return str(s.key_expr).replace("/ping", "/pong"), raw

    if mode == "callback+queue":
        inbox: queue.Queue[zenoh.Sample] = queue.Queue()
        _sub = z.declare_subscriber("bench/io/*/ping", inbox.put)
        print("ready", flush=True)
        while True:
            put(*handle(inbox.get()), express=True)
    sub = z.declare_subscriber("bench/io/*/ping", zenoh.handlers.FifoChannel(4096))
    channel = sub.handler  # keep ``sub``: an undeclared subscriber closes its channel
    print("ready", flush=True)
    batch = mode == "channel, batched while queued"
    sample = channel.recv()
    while True:
        following = channel.try_recv() if batch else None
        put(*handle(sample), express=following is None)
        sample = following if following is not None else channel.recv()


# --- the parts, driven from this process -------------------------------------------------------
def _spawn(*args: str) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, __file__, "--role", *args], stdout=subprocess.PIPE,
                            text=True, cwd=ROOT)


def part_puts(endpoint: str, n: int) -> None:
    print(f"1. {n:,} puts of {len(PAYLOAD)} bytes, CPU per message (µs):")
    print(f"   {'mode':<22} {'publisher':>10} {'router':>8} {'subscriber':>11}")
    for mode in ("back-to-back, batched", "back-to-back, express", "bursts, batched",
                 "bursts, express"):
        sub = _spawn("sub", endpoint, mode, str(n))
        assert sub.stdout is not None
        sub.stdout.readline()  # ready
        time.sleep(0.5)
        r0 = time.process_time()
        pub = subprocess.run([sys.executable, __file__, "--role", "pub", endpoint, mode, str(n)],
                             capture_output=True, text=True, cwd=ROOT, check=True)
        got = json.loads(sub.stdout.readline())
        router_us = 1e6 * (time.process_time() - r0) / n  # this process is the router
        sub.wait(10)
        print(f"   {mode:<22} {json.loads(pub.stdout)['pub_us']:>10.1f} {router_us:>8.1f} "
              f"{got['sub_us']:>11.1f}", flush=True)


def _cpu_s(pid: int) -> float:
    f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")


def part_echo(endpoint: str, seconds: float) -> None:
    print(f"2. echo, {IN_FLIGHT} messages in flight, {seconds:g} s per mode:")
    z = _session(endpoint)
    count = [0]
    pings = [_publisher(z, f"bench/io/{i}/ping", express=True) for i in range(IN_FLIGHT)]

    def on_pong(s: zenoh.Sample) -> None:
        count[0] += 1
        pings[int(str(s.key_expr).split("/")[2])].put(s.payload)

    _sub = z.declare_subscriber("bench/io/*/pong", on_pong)
    for mode in ("callback+queue", "channel", "channel, batched while queued"):
        echo = _spawn("echo", endpoint, mode)
        assert echo.stdout is not None
        echo.stdout.readline()
        time.sleep(0.5)
        for p in pings:
            p.put(PAYLOAD)
        time.sleep(1.0)  # warm up
        c0, e0, t0 = count[0], _cpu_s(echo.pid), time.perf_counter()
        time.sleep(seconds)
        c1, e1, t1 = count[0], _cpu_s(echo.pid), time.perf_counter()
        echo.kill()
        echo.wait()
        time.sleep(0.5)  # the messages in flight die with the echo
        n = c1 - c0
        print(f"   {mode:<31} {n / (t1 - t0):>8,.0f} messages/s  "
              f"{n / max(e1 - e0, 1e-9):>8,.0f} per echo CPU-second  "
              f"(echo CPU {(e1 - e0) / (t1 - t0):.2f} cores)", flush=True)
    z.close()


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--part", choices=["puts", "echo", "all"], default="all")
    p.add_argument("--messages", type=int, default=50_000, help="puts per mode (part 1)")
    p.add_argument("--seconds", type=float, default=5.0, help="window per mode (part 2)")
    p.add_argument("--endpoint", default=None,
                   help="the router's endpoint (default: TCP on a free loopback port), e.g. "
                        "unixsock-stream//tmp/lunaa-io.sock")
    p.add_argument("--role", nargs="+", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.role:
        role, endpoint, *rest = args.role
        if role == "pub":
            role_pub(endpoint, rest[0], int(rest[1]))
        elif role == "sub":
            role_sub(endpoint, int(rest[1]))
        else:
            role_echo(endpoint, rest[0])
        return
    endpoint = args.endpoint or bus.free_tcp_endpoint()
    router = bus.open_router(endpoint)
    try:
        if args.part in ("puts", "all"):
            part_puts(endpoint, args.messages)
        if args.part in ("echo", "all"):
            part_echo(endpoint, args.seconds)
    finally:
        router.close()


if __name__ == "__main__":
    main()
