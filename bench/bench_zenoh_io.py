"""What a message costs in Zenoh's Python binding: express or batched, callback or channel.

    .venv/bin/python bench/bench_zenoh_io.py              # both parts, about 1 min
    .venv/bin/python bench/bench_zenoh_io.py --part puts  # or --part echo, --part rtt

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
3. ``rtt``: one message at a time (paced, ``--pace-hz``, so that every thread on the way has
   gone to sleep, as at human pace), ping -> router -> echo -> router -> pong: four legs, each
   a put, the router's receive and send, and a receive. Router, echo and pinger are each a
   process of their own, started with ``ZENOH_RUNTIME`` (Zenoh's tokio runtimes: ``rx``,
   ``tx``, ``net``, ``app``, ``acc``, their worker threads and hand-overs) set to each of
   ``--runtimes``; the echo takes its samples from a ``FifoChannel`` on its Python thread
   (learner, robot_sim), from a callback (zenoh-python's default ``indirect=True``: a Python
   thread of the subscriber's own, cue_fusion's ``inline``) or from a callback with
   ``indirect=False`` (on Zenoh's receiving thread). ``--transports lowlatency``: Zenoh's
   low-latency unicast transport instead (no QoS, no batching: the sender's thread writes).
   Printed: the round trip's p50 / p99 and the thread switches (voluntary + involuntary, the
   three processes, the pinger's sleeps included) per round trip.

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


LOWLATENCY_ENV = "BENCH_ZENOH_LOWLATENCY"
"""Set (by part 3's ``--transports lowlatency``): every session of the roles opens with Zenoh's
low-latency unicast transport (``transport/unicast/lowlatency``, which needs QoS off)."""


def _lowlatency(conf: zenoh.Config) -> zenoh.Config:
    if os.environ.get(LOWLATENCY_ENV):
        conf.insert_json5("transport/unicast/lowlatency", "true")
        conf.insert_json5("transport/unicast/qos/enabled", "false")
    return conf


def _session(endpoint: str) -> zenoh.Session:
    if os.environ.get(LOWLATENCY_ENV):
        return zenoh.open(_lowlatency(bus.zenoh_config(ZenohSettings(mode="client",
                                                                      connect=[endpoint]))))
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


def role_router(endpoint: str) -> None:
    router = zenoh.open(_lowlatency(bus.zenoh_config(ZenohSettings(
        mode="router", connect=[], listen=[endpoint], multicast_scouting=False))))
    print("ready", flush=True)
    sys.stdin.read()  # until the driver closes our stdin
    router.close()


def role_rtt_echo(endpoint: str, handler: str) -> None:
    z = _session(endpoint)
    pub = _publisher(z, "bench/rtt/pong", express=True)

    def on_ping(s: zenoh.Sample) -> None:
        pub.put(s.payload)

    if handler == "channel":
        sub = z.declare_subscriber("bench/rtt/ping", zenoh.handlers.FifoChannel(4096))
        channel = sub.handler
        print("ready", flush=True)
        while True:
            on_ping(channel.recv())
    kind = zenoh.handlers.Callback(on_ping, indirect=handler != "direct")
    _sub = z.declare_subscriber("bench/rtt/ping", kind)
    print("ready", flush=True)
    sys.stdin.read()


def role_rtt_ping(endpoint: str, n: int, pace_hz: float) -> None:
    z = _session(endpoint)
    pub = _publisher(z, "bench/rtt/ping", express=True)
    sub = z.declare_subscriber("bench/rtt/pong", zenoh.handlers.FifoChannel(64))
    channel = sub.handler
    bus.wait_matched(z, "bench/rtt/ping")
    for _ in range(20):  # warm up
        pub.put(PAYLOAD)
        channel.recv()
    print("go", flush=True)  # the driver counts the other processes' switches from here
    s0 = _switches(os.getpid())
    out = []
    for _ in range(n):
        time.sleep(1.0 / pace_hz)
        t0 = time.perf_counter()
        pub.put(PAYLOAD)
        channel.recv()
        out.append(1e3 * (time.perf_counter() - t0))
    print(json.dumps({"rtt_ms": out, "switches": _switches(os.getpid()) - s0}), flush=True)
    sys.stdin.read()


def _switches(pid: int) -> int:
    n = 0
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            for line in (task / "status").read_text().splitlines():
                if line.startswith(("voluntary_ctxt_switches", "nonvoluntary_ctxt_switches")):
                    n += int(line.split()[1])
        except OSError:
            pass
    return n


def _pct(xs: list[float], p: float) -> float:
    s = sorted(xs)
    return s[min(len(s) - 1, int(round(p * (len(s) - 1))))]


def part_rtt(n: int, pace_hz: float, runtimes: list[str], handlers: list[str],
             transports: list[str]) -> None:
    print(f"3. paced round trips ({n} at {pace_hz:g}/s), ping -> router -> echo -> router -> "
          "pong:")
    for transport, runtime, handler in ((t, r, h) for t in transports for r in runtimes
                                        for h in handlers):
        env = {**os.environ}
        env.pop(LOWLATENCY_ENV, None)
        if transport == "lowlatency":
            env[LOWLATENCY_ENV] = "1"
        if runtime:
            env["ZENOH_RUNTIME"] = runtime
        endpoint = bus.free_tcp_endpoint()
        procs: list[subprocess.Popen[str]] = []
        try:
            for args in (("router", endpoint), ("rtt_echo", endpoint, handler),
                         ("rtt_ping", endpoint, str(n), str(pace_hz))):
                p = subprocess.Popen([sys.executable, __file__, "--role", *args],
                                     stdout=subprocess.PIPE, stdin=subprocess.PIPE, text=True,
                                     cwd=ROOT, env=env)
                procs.append(p)
                assert p.stdout is not None
                if args[0] != "rtt_ping":
                    p.stdout.readline()  # ready
            ping = procs[-1]
            assert ping.stdout is not None
            ping.stdout.readline()  # go: warmed up
            others = [p.pid for p in procs[:-1]]
            s0 = sum(_switches(pid) for pid in others)
            got = json.loads(ping.stdout.readline())
            switches = sum(_switches(pid) for pid in others) - s0 + got["switches"]
            rtts = got["rtt_ms"]
            print(f"   {transport:<10} {runtime or 'default runtime':<44} echo {handler:<8} "
                  f"p50 {_pct(rtts, 0.5):6.3f} ms  p99 {_pct(rtts, 0.99):6.3f} ms  "
                  f"{switches / n:5.1f} thread switches per round trip", flush=True)
        finally:
            for p in procs:
                if p.stdin is not None:
                    p.stdin.close()
                p.kill()
                p.wait()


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
    p.add_argument("--part", choices=["puts", "echo", "rtt", "all"], default="all")
    p.add_argument("--messages", type=int, default=50_000, help="puts per mode (part 1)")
    p.add_argument("--seconds", type=float, default=5.0, help="window per mode (part 2)")
    p.add_argument("--endpoint", default=None,
                   help="the router's endpoint (default: TCP on a free loopback port), e.g. "
                        "unixsock-stream//tmp/lunaa-io.sock")
    p.add_argument("--samples", type=int, default=400, help="round trips per variant (part 3)")
    p.add_argument("--pace-hz", type=float, default=50.0, help="round trips per second (part 3)")
    p.add_argument("--runtimes", nargs="+", default=[""], metavar="RON",
                   help="ZENOH_RUNTIME values to compare in part 3 ('' = Zenoh's defaults), e.g. "
                        "'(rx: (worker_threads: 1))'")
    p.add_argument("--handlers", nargs="+", default=["channel", "callback", "direct"],
                   choices=["channel", "callback", "direct"], help="the echo's (part 3)")
    p.add_argument("--transports", nargs="+", default=["universal"],
                   choices=["universal", "lowlatency"],
                   help="Zenoh's unicast transport in part 3 (lowlatency: no QoS, no batching)")
    p.add_argument("--role", nargs="+", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.role:
        role, endpoint, *rest = args.role
        if role == "router":
            role_router(endpoint)
        elif role == "rtt_echo":
            role_rtt_echo(endpoint, rest[0])
        elif role == "rtt_ping":
            role_rtt_ping(endpoint, int(rest[0]), float(rest[1]))
        elif role == "pub":
            role_pub(endpoint, rest[0], int(rest[1]))
        elif role == "sub":
            role_sub(endpoint, int(rest[1]))
        else:
            role_echo(endpoint, rest[0])
        return
    if args.part == "rtt":
        part_rtt(args.samples, args.pace_hz, args.runtimes, args.handlers, args.transports)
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
