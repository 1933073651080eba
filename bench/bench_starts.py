"""Many sessions started at once through the real services: start -> first state -> first
advice request per session, and what each start costs.

    .venv/bin/python bench/bench_starts.py                       # 200 sessions, 3 rounds
    .venv/bin/python bench/bench_starts.py --sessions 50 --rounds 20 --cue-fusion

One run starts a Zenoh router (``lunaa router``), the learner and robot_sim (``--sim logic``,
camera on: a state's picture comes first, as in the study) and, with ``--cue-fusion``,
cue_fusion as ``lunaa service`` subprocesses. Each round puts ``--sessions`` start controls
back to back, each on a publisher declared for its session's ``control`` key as the study
server does (bus.Publishers), and times, per session, from its start's put to:

- ``first state``: robot_sim's first ``state`` of the session (as a subscriber sees it);
- ``first advice_request``: the learner's first ``advice_request`` (the session got going).

A session without its first advice request ``--wait-s`` after the round's last start is
reported as *stalled* (a start or a first state lost or refused); the learner's and
robot_sim's logs are in the printed directory. Each round ends with a stop of every session.
Per process: CPU per start (the rounds' CPU over their starts, /proc), the load.

``--in-process`` also times the learner's and robot_sim's start handling itself (the time the
node's lock is held for one ``start``: ``node.handle`` of the control) without Zenoh in between,
the first start of the process apart (it may load the protocol module and parse the protocol;
a checkout with ``warm_protocols`` parses them first and imports the imaging library, as its
services do before they are up).
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path

import zenoh

ROOT = Path(os.environ.get("BENCH_ROOT") or Path(__file__).resolve().parents[1])
"""The checkout benched (``BENCH_ROOT``: one bench file for a before / after)."""
sys.path.insert(0, str(ROOT))

from services.common import bus  # noqa: E402
from services.common.keys import Topic, liveliness_wildcard, topic_wildcard  # noqa: E402
from services.common.messages import Control  # noqa: E402
from services.common.settings import ZenohSettings  # noqa: E402
from services.launch.supervisor import stop_processes  # noqa: E402


def q(xs: list[float], p: float) -> float:
    s = sorted(xs)
    return s[min(len(s) - 1, int(round(p * (len(s) - 1))))]


def fmt(xs: list[float]) -> str:
    if not xs:
        return "n=0"
    return (f"n={len(xs):>5}  p50 {q(xs, 0.5):7.2f} ms  p99 {q(xs, 0.99):7.2f} ms  "
            f"max {max(xs):7.2f} ms  mean {statistics.fmean(xs):7.2f} ms")


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class Watch:
    """First ``state`` and first ``advice_request`` of each session, as a subscriber sees them."""

    def __init__(self, z: zenoh.Session) -> None:
        self.lock = threading.Lock()
        self.first: dict[str, dict[str, float]] = {}
        self.subs = [z.declare_subscriber(topic_wildcard(t), self._on)
                     for t in (Topic.STATE, Topic.ADVICE_REQUEST)]

    def _on(self, sample: zenoh.Sample) -> None:
        now = time.perf_counter()
        _, _, sid, topic = str(sample.key_expr).split("/")
        with self.lock:
            self.first.setdefault(sid, {}).setdefault(topic, now)


def in_process(n: int, protocol: str) -> None:
    """The start handling of each node, timed around ``node.handle`` (its lock's hold)."""
    import services.protocols as protocols
    from services.common.keys import SessionKey
    from services.common.settings import Settings
    from services.learner.node import LearnerNode
    from services.robot_sim.node import RobotSimNode

    warm = getattr(protocols, "warm_protocols", None)
    if warm is not None:  # as the services' main does, before they are up (robot_sim's
        warm()  # imports the imaging library too, camera on)
        import PIL.Image
        import PIL.ImageDraw  # noqa: F401

        PIL.Image.preinit()
    z = zenoh.open(zenoh.Config())  # a peer of its own: nothing else on it
    try:
        s = Settings()
        nodes = {"learner": LearnerNode(z, s),
                 "robot_sim": RobotSimNode(z, s.model_copy(update={
                     "robot_sim": s.robot_sim.model_copy(update={"sim": "logic"})}))}
        for name, node in nodes.items():
            wall, cpu = [], []
            for i in range(n + 1):
                c = Control(session_id=f"s-{i:012x}", command="start", protocol=protocol,
                            seed=i)
                t, t_cpu = time.perf_counter(), time.thread_time()
                node.handle(SessionKey(c.session_id, Topic.CONTROL), c, time.time() * 1e3)
                wall.append((time.perf_counter() - t) * 1e3)
                cpu.append((time.thread_time() - t_cpu) * 1e3)
            print(f"in process, {name:9s} first start {wall[0]:7.2f} ms ({cpu[0]:.2f} CPU); "
                  f"then {fmt(wall[1:])} (CPU mean {statistics.fmean(cpu[1:]):.3f} ms)")
    finally:
        z.close()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sessions", type=int, default=200)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--protocol", default="ex2")
    ap.add_argument("--wait-s", type=float, default=10.0)
    ap.add_argument("--cue-fusion", action="store_true")
    ap.add_argument("--in-process", action="store_true")
    args = ap.parse_args()

    if args.in_process:
        in_process(args.sessions, args.protocol)
    log_dir = Path(tempfile.mkdtemp(prefix="bench-starts-"))
    endpoint = bus.free_tcp_endpoint()
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "LUNAA__LOG_LEVEL": "WARNING",
           "LUNAA__ROBOT_SIM__ACTION_PACE_S": "0"}
    services = ("learner", "robot_sim") + (("cue_fusion",) if args.cue_fusion else ())
    procs: dict[str, subprocess.Popen[bytes]] = {}

    def spawn(name: str, argv: list[str]) -> None:
        out = open(log_dir / f"{name}.log", "wb")  # noqa: SIM115 - lives with the process
        procs[name] = subprocess.Popen([sys.executable, "-m", "services.cli", *argv],
                                       stdout=out, stderr=subprocess.STDOUT, cwd=ROOT, env=env)

    try:
        spawn("router", ["router", "--listen", endpoint])
        for name in services:
            spawn(name, ["service", name, "--mode", "client", "--connect", endpoint]
                  + (["--sim", "logic"] if name == "robot_sim" else []))
        z = bus.open_session(ZenohSettings(mode="client", connect=[endpoint]))
        deadline = time.monotonic() + 60
        for name in services:
            while not bus.alive(z, liveliness_wildcard(name), 1.0):
                if time.monotonic() > deadline or procs[name].poll() is not None:
                    raise RuntimeError(f"{name} did not come up; see {log_dir}/{name}.log")
        watch = Watch(z)
        pubs = bus.Publishers(z)
        print(f"{args.sessions} sessions started at once, {args.rounds} rounds, "
              f"{args.protocol}; logs in {log_dir}", flush=True)
        to_state: list[float] = []
        to_request: list[float] = []
        stalled: list[str] = []
        cpu = dict.fromkeys(services, 0.0)
        for r in range(args.rounds):
            sids = [f"s-{uuid.uuid4().hex[:12]}" for _ in range(args.sessions)]
            cpu0 = {n: cpu_seconds(procs[n].pid) for n in services}
            put_at: dict[str, float] = {}
            for i, sid in enumerate(sids):
                put_at[sid] = time.perf_counter()
                pubs.send(Control(session_id=sid, command="start", protocol=args.protocol,
                                  seed=r * args.sessions + i))
            end = time.perf_counter() + args.wait_s
            while time.perf_counter() < end:
                with watch.lock:
                    done = sum(Topic.ADVICE_REQUEST in watch.first.get(s, ()) for s in sids)
                if done == len(sids):
                    break
                time.sleep(0.05)
            time.sleep(0.2)  # the services' CPU of what follows the last start
            for n in services:
                cpu[n] += cpu_seconds(procs[n].pid) - cpu0[n]
            with watch.lock:
                for sid in sids:
                    f = watch.first.get(sid, {})
                    if Topic.STATE in f:
                        to_state.append((f[Topic.STATE] - put_at[sid]) * 1e3)
                    if Topic.ADVICE_REQUEST in f:
                        to_request.append((f[Topic.ADVICE_REQUEST] - put_at[sid]) * 1e3)
                    else:
                        stalled.append(f"{sid} (round {r}, start {sids.index(sid)}, "
                                       f"{'a state' if Topic.STATE in f else 'no state'})")
            for sid in sids:
                pubs.send(Control(session_id=sid, command="stop"))
                pubs.forget(sid)
            time.sleep(0.5)
        n_starts = args.sessions * args.rounds
        print(f"start -> first state           {fmt(to_state)}")
        print(f"start -> first advice_request  {fmt(to_request)}")
        print("CPU per start                  " + "  ".join(
            f"{n} {c / n_starts * 1e3:.2f} ms" for n, c in cpu.items()))
        print(f"load average (1 min)           {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs")
        print(f"stalled sessions               {len(stalled)}"
              + (": " + "; ".join(stalled[:5]) if stalled else ""))
        z.close()
        return 1 if stalled else 0
    finally:
        stop_processes(procs.values())


if __name__ == "__main__":
    sys.exit(main())
