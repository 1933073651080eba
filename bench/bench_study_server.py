"""Study server under load: concurrent tablets on WebSocket, advice -> next options round trip.

    .venv/bin/python bench/bench_study_server.py                  # 50 tablets, 60 s, 1 s think
    .venv/bin/python bench/bench_study_server.py --tablets 50 --seconds 60 --think-s 1.0

One run starts an embedded Zenoh router (in this process), the learner, robot_sim (``--sim
logic``) and cue_fusion as ``lunaa service`` subprocesses and ``lunaa serve`` on a fresh SQLite
file (synchronous FULL, the default), creates one Ex.2 session per tablet (advice asked in every
episode), starts them all and connects one WebSocket client per session. Each tablet answers
every ``advice_request`` after a think time (uniform ``think-s`` +- 30 %, human pace) and
measures, from just before the ``advice`` frame is sent:

- ``ack``: the server's acknowledgement (the advice event is committed to the database);
- ``next options``: the next ``advice_request`` of its session arriving (tablet -> server ->
  Zenoh -> learner -> robot_sim -> learner -> recorder commit -> server -> tablet).

Figures are printed; docs/PERFORMANCE.md ("Study server") records them.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import random
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx
from websockets.asyncio.client import connect

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from services.common import bus  # noqa: E402
from services.common.keys import liveliness_wildcard  # noqa: E402
from services.common.polling import free_port  # noqa: E402
from services.common.settings import ZenohSettings  # noqa: E402
from services.launch.supervisor import stop_processes  # noqa: E402
from services.study_server.frames import page_frame  # noqa: E402

SERVICES = ("learner", "robot_sim", "cue_fusion")
TOKEN = "bench-token-" + "0" * 16


def percentiles(xs: list[float]) -> str:
    if not xs:
        return "n=0"
    s = sorted(xs)

    def q(p: float) -> float:
        return s[min(len(s) - 1, int(round(p * (len(s) - 1))))]

    return (f"n={len(s):>5}  p50 {q(0.5):7.2f} ms  p99 {q(0.99):7.2f} ms  max {s[-1]:7.2f} ms"
            f"  mean {statistics.fmean(s):7.2f} ms")


def cpu_seconds(pid: int) -> float:
    """utime + stime of a process from /proc (Linux)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def spawn(name: str, argv: list[str], log_dir: Path, env: dict[str, str]) -> subprocess.Popen:
    out = open(log_dir / f"{name}.log", "wb")  # noqa: SIM115 - lives as long as the process
    return subprocess.Popen(argv, stdout=out, stderr=out, cwd=ROOT, env=env)


#: Every round's (perf_counter at its next options, ms, its index in its session from 1): the
#: steady state's figure leaves out the first WARMUP_S (all sessions start at once, their
#: tablets join over a second or two).
ROUNDS: list[tuple[float, float, int]] = []
#: Every ack's (perf_counter, ms, index of its round in its session from 1).
ACKS: list[tuple[float, float, int]] = []
WARMUP_S = 5.0
#: A tablet still waiting this long after the run's end gives up (its session stalled): the
#: run ends and says so, instead of waiting for ever.
STALL_S = 30.0


def print_splits(run0: float, cpu0: dict[str, float], own0: float,
                 cpu_at_warmup: dict[str, float], cpu: dict[str, float], own: float,
                 elapsed: float) -> None:
    """Extra lines (after the figures above, which stay as they were): next options by the
    round's index in its session and by the time since the tablets' start, and the CPUs busy
    per process in the first WARMUP_S against the rest of the run."""
    def index(i: int) -> str:
        return str(i) if i <= 3 else "4-5" if i <= 5 else "6+"

    def since(t: float) -> str:
        s = t - run0
        return "0-1" if s < 1 else "1-2" if s < 2 else "2-3" if s < 3 else "3-5" if s < 5 \
            else "5+"

    by_index: dict[str, list[float]] = {}
    by_time: dict[str, list[float]] = {}
    acks: dict[str, list[float]] = {}
    for t, ms, i in ROUNDS:
        by_index.setdefault(index(i), []).append(ms)
        by_time.setdefault(since(t), []).append(ms)
    for _t, ms, i in ACKS:
        acks.setdefault(index(i), []).append(ms)

    def line(groups: dict[str, list[float]], order: list[str]) -> str:
        out = []
        for g in order:
            xs = sorted(groups.get(g, []))
            if xs:
                out.append(f"{g}: n={len(xs)} p50 {xs[len(xs) // 2]:.0f} p99 "
                           f"{xs[min(len(xs) - 1, int(round(0.99 * (len(xs) - 1))))]:.0f}")
        return "  ".join(out)

    print("next options by round index    " + line(by_index, ["1", "2", "3", "4-5", "6+"])
          + " (ms)")
    print("next options by s since start  " + line(by_time, ["0-1", "1-2", "2-3", "3-5", "5+"])
          + " (ms)")
    print("ack by round index             " + line(acks, ["1", "2", "3", "4-5", "6+"]) + " (ms)")
    if cpu_at_warmup:
        first = {n: cpu_at_warmup[n] - (own0 if n == "bench" else cpu0[n])
                 for n in cpu_at_warmup}
        total = {**cpu, "bench": own}
        rest = max(1e-9, elapsed - WARMUP_S)
        print(f"CPUs busy, first {WARMUP_S:g} s / after  " + "  ".join(
            f"{n} {first[n] / WARMUP_S:.2f} / {(total[n] - first[n]) / rest:.2f}"
            for n in sorted(first, key=lambda n: -first[n])))


async def tablet(url: str, origin: str, join_code: str, think_s: float, until: float,
                 ack_ms: list[float], rtt_ms: list[float], errors: list[str],
                 delay_s: float = 0.0, stalled: list[str] | None = None) -> None:
    try:
        async with asyncio.timeout_at(until + STALL_S):  # the loop's clock is time.monotonic
            await _tablet(url, origin, join_code, think_s, until, ack_ms, rtt_ms, errors,
                          delay_s)
    except TimeoutError:
        if stalled is not None:
            stalled.append(join_code)


async def _tablet(url: str, origin: str, join_code: str, think_s: float, until: float,
                  ack_ms: list[float], rtt_ms: list[float], errors: list[str],
                  delay_s: float = 0.0) -> None:
    rng = random.Random(join_code)
    sent_at: float | None = None
    n_rounds = 0
    await asyncio.sleep(delay_s)  # tablets join over a second or two, as in a lab
    async with connect(f"{url}/ws/tablet/{join_code}?device=bench-{join_code}",
                       origin=origin, open_timeout=60) as ws:  # type: ignore[arg-type]
        async for raw in ws:
            f = page_frame(raw)  # a camera picture comes as the one binary frame
            now = time.perf_counter()
            if f["type"] == "ack" and sent_at is not None:
                ack_ms.append((now - sent_at) * 1e3)
                ACKS.append((now, ack_ms[-1], n_rounds + 1))
            elif f["type"] == "advice_request":
                if sent_at is not None:
                    rtt_ms.append((now - sent_at) * 1e3)
                    n_rounds += 1
                    ROUNDS.append((now, rtt_ms[-1], n_rounds))
                    sent_at = None
                if time.monotonic() > until:
                    return
                think = think_s * rng.uniform(0.7, 1.3)
                await asyncio.sleep(think)
                option = rng.choice(f["options"])["id"]
                sent_at = time.perf_counter()
                await ws.send(json.dumps({"type": "advice", "request_id": f["request_id"],
                                          "action": option, "response_time_ms": think * 1e3,
                                          "options_shown_at_ms": time.time() * 1e3 - think * 1e3,
                                          "client_sent_at_ms": time.time() * 1e3}))
            elif f["type"] == "error":
                errors.append(f["detail"])
            elif f["type"] == "status" and f["status"] in ("finished", "stopped"):
                return


async def run_tablets(url: str, join_codes: list[str], think_s: float, seconds: float,
                      stalled: list[str] | None = None
                      ) -> tuple[list[float], list[float], list[str]]:
    ack_ms: list[float] = []
    rtt_ms: list[float] = []
    errors: list[str] = []
    until = time.monotonic() + seconds
    ws_url = url.replace("http://", "ws://")
    await asyncio.gather(*(tablet(ws_url, url, jc, think_s, until, ack_ms, rtt_ms, errors,
                                  delay_s=i * 0.01, stalled=stalled)
                           for i, jc in enumerate(join_codes)))
    return ack_ms, rtt_ms, errors


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tablets", type=int, default=50)
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--think-s", type=float, default=1.0, help="mean think time per advice")
    ap.add_argument("--protocol", default="ex2")
    args = ap.parse_args()

    log_dir = Path(tempfile.mkdtemp(prefix="bench-study-server-"))
    endpoint = bus.free_tcp_endpoint()
    router = bus.open_router(endpoint)
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "LUNAA__LOG_LEVEL": "WARNING",
           "LUNAA_EXPERIMENTER_TOKEN": TOKEN,
           "LUNAA__ROBOT_SIM__ACTION_PACE_S": "0"}  # robot_sim as fast as it can
    procs = {}
    try:
        for name in SERVICES:
            argv = [sys.executable, "-m", "services.cli", "service", name, "--mode", "client",
                    "--connect", endpoint]
            procs[name] = spawn(name, argv + (["--sim", "logic"] if name == "robot_sim" else []),
                                log_dir, env)
        port = free_port()
        procs["serve"] = spawn("serve", [sys.executable, "-m", "services.cli", "serve", "--db",
                                         str(log_dir / "bench.db"), "--port", str(port),
                                         "--mode", "client", "--connect", endpoint,
                                         "--log-level", "warning"], log_dir, env)
        url = f"http://127.0.0.1:{port}"
        with bus.open_session(ZenohSettings(mode="client", connect=[endpoint])) as z:
            deadline = time.monotonic() + 60
            for name in SERVICES:
                while not bus.alive(z, liveliness_wildcard(name), 1.0):
                    if time.monotonic() > deadline:
                        raise RuntimeError(f"{name} did not come up; see {log_dir}")
            while True:
                try:
                    if httpx.get(url + "/healthz", timeout=1).is_success:
                        break
                except httpx.HTTPError:
                    pass
                if time.monotonic() > deadline:
                    raise RuntimeError(f"the study server did not come up; see {log_dir}")
                time.sleep(0.2)
        api = httpx.Client(base_url=url, headers={"Authorization": f"Bearer {TOKEN}"},
                           timeout=30)
        codes = []
        sessions = []
        for i in range(args.tablets):
            p = api.post("/api/participants", json={"code": f"B{i:03d}"}).json()
            s = api.post("/api/sessions", json={"participant_id": p["id"],
                                                "protocol": args.protocol, "seed": i}).json()
            sessions.append(s["id"])
            codes.append(s["join_code"])
        for sid in sessions:
            api.post(f"/api/sessions/{sid}/start").raise_for_status()
        print(f"{args.tablets} tablets, {args.protocol}, think {args.think_s:g} s +- 30 %, "
              f"{args.seconds:g} s; logs and database in {log_dir}", flush=True)
        cpu0 = {n: cpu_seconds(p.pid) for n, p in procs.items()}
        own0 = cpu_seconds(os.getpid())
        t0 = time.monotonic()
        stalled: list[str] = []
        run0 = time.perf_counter()
        cpu_at_warmup: dict[str, float] = {}
        snap = threading.Timer(WARMUP_S, lambda: cpu_at_warmup.update(
            {**{n: cpu_seconds(p.pid) for n, p in procs.items()},
             "bench": cpu_seconds(os.getpid())}))
        snap.start()
        ack_ms, rtt_ms, errors = asyncio.run(run_tablets(url, codes, args.think_s,
                                                         args.seconds, stalled))
        snap.cancel()  # a run shorter than WARMUP_S has no split
        snap.join()
        elapsed = time.monotonic() - t0 - (STALL_S if stalled else 0.0)
        cpu = {n: cpu_seconds(p.pid) - cpu0[n] for n, p in procs.items()}
        own = cpu_seconds(os.getpid()) - own0
        n_events = sum(api.get(f"/api/sessions/{sid}").json()["last_seq"] for sid in sessions)
        print(f"advice -> ack (committed)      {percentiles(ack_ms)}")
        print(f"advice -> next options         {percentiles(rtt_ms)}")
        print(f"advice per second              {len(rtt_ms) / elapsed:7.1f}")
        print(f"  the same after the first {WARMUP_S:g} s  "
              f"{percentiles([ms for t, ms, _ in ROUNDS if t >= run0 + WARMUP_S])}")
        print(f"events committed               {n_events} ({n_events / elapsed:.0f}/s)")
        n = max(1, len(rtt_ms))
        print("CPU per advice round           " + "  ".join(
            f"{name} {cpu[name] / n * 1e3:.2f} ms" for name in cpu))
        print(f"CPU per round, this bench      {own / n * 1e3:.2f} ms (router and tablets); "
              f"all: {(own + sum(cpu.values())) / elapsed:.2f} CPUs busy of {os.cpu_count()}")
        print("CPUs busy per process          " + "  ".join(
            f"{name} {c / elapsed:.2f}" for name, c in sorted({**cpu, "bench": own}.items(),
                                                             key=lambda kv: -kv[1])))
        print(f"load average (1 min)           {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs")
        print(f"error frames                   {len(errors)}"
              + (f" (first: {errors[0]})" if errors else ""))
        print_splits(run0, cpu0, own0, cpu_at_warmup, cpu, own, elapsed)
        if stalled:
            print(f"stalled tablets                {len(stalled)}: no next options within "
                  f"{STALL_S:g} s of the end (join codes {', '.join(stalled[:5])}; their "
                  f"sessions' events are in {log_dir / 'bench.db'}; the CPU figures include "
                  f"the wait)")
        return 0
    finally:
        stop_processes(procs.values())
        router.close()


if __name__ == "__main__":
    sys.exit(main())
