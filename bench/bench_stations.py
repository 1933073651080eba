"""K stations at human pace, with a pool of 1 and of 2 learners: learner CPU and advice -> action.

    .venv/bin/python bench/bench_stations.py                      # K = 4, learners 1 then 2
    .venv/bin/python bench/bench_stations.py --stations 8 --think-s 0.8 --learners 1,2,3
    .venv/bin/python bench/bench_stations.py --sim pybullet --learners 1 --episodes 12

``--sim pybullet`` runs the booths as a lab does: each robot_sim renders with its camera on
and shows every action at the protocol's motion settings (Ex.1A: 1 s, 4 motion pictures); the
bench then also prints, per station, its action pace (an ``action`` until the robot's next
``state``: at least the protocol's 1 s, more when the host cannot keep up) and robot_sim's CPU
per action (``/proc/<pid>/stat``).

Each run starts a Zenoh router (``lunaa router``), per station a robot_sim (``--sim logic``,
camera off, pace 0) and a cue_fusion, both with ``--station st-<i>``, and the learners, all as
``lunaa service`` subprocesses (client mode, as in a lab). The bench plays the study server's
part: it starts one Ex.1A session per station, naming the station and a learner in the
``Control`` (round robin over the live learners, as the server's least-loaded pick does with
sessions started together), and the participants: each ``advice_request`` is answered after a
think time drawn from ``think-s * U[0.5, 1.5]`` s. Measured until every session has played its
20 episodes: decisions (``action`` messages) per learner CPU-second (``/proc/<pid>/stat``, all
learners summed, from the first start to the last episode) and advice -> action latency
(just before the ``advice`` put until the ``action`` with its ``request_id`` arrives; cue_fusion's
RT-only certainty is on that path). docs/PERFORMANCE.md ("Stations") records the figures.
"""

from __future__ import annotations

import argparse
import os
import random
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from bench_services import cpu_seconds, percentiles  # noqa: E402

from services.common import bus  # noqa: E402
from services.common.keys import Topic, liveliness_wildcard, station_wildcard  # noqa: E402
from services.common.keys import topic_wildcard as tw  # noqa: E402
from services.common.messages import (  # noqa: E402
    Action,
    Advice,
    AdviceRequest,
    Control,
    Episode,
    State,
    decode_sample,  # noqa: E402
)
from services.common.polling import wait_until  # noqa: E402
from services.common.settings import ZenohSettings  # noqa: E402
from services.launch.children import cli_argv, service_argv  # noqa: E402

EPISODES = 20  # Ex.1A


class Run:
    """One stack: router, K stations, L learners; the bench's participants and clock."""

    def __init__(self, stations: int, learners: int, think_s: float, log_dir: Path,
                 sim: str = "logic", episodes: int = EPISODES) -> None:
        self.endpoint = bus.free_tcp_endpoint()
        self.think_s = think_s
        self.last_episode = episodes - 1
        self.rng = random.Random(7)
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        if sim == "logic":  # a logic booth: no pictures, no pace (the learners' figures)
            env.update(LUNAA__ROBOT_SIM__CAMERA="false", LUNAA__ROBOT_SIM__ACTION_PACE_S="0")
        else:  # a lab's booth: camera on, the protocol's motion pace and pictures
            env.update(LUNAA__ROBOT_SIM__CAMERA="true")
        self.procs: dict[str, subprocess.Popen[bytes]] = {}

        def spawn(name: str, argv: list[str]) -> None:
            with open(log_dir / f"{name}.log", "wb") as log:
                self.procs[name] = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT,
                                                    cwd=ROOT, env=env)

        spawn("router", [*cli_argv(), "router", "--listen", self.endpoint])
        self.z = bus.open_session(ZenohSettings(mode="client", connect=[self.endpoint],
                                                connect_timeout_ms=-1))
        for i in range(stations):
            for svc in ("robot_sim", "cue_fusion"):
                extra = ["--sim", sim] if svc == "robot_sim" else []
                spawn(f"{svc}-{i}", [*service_argv(svc, self.endpoint), *extra,
                                     "--station", f"st-{i}"])
        for j in range(learners):
            spawn(f"learner-{j}", service_argv("learner", self.endpoint))
        self.stations = [f"st-{i}" for i in range(stations)]
        wait_until(lambda: len(bus.alive(self.z, station_wildcard(), 1.0)) == 2 * stations and
                   len(bus.alive(self.z, liveliness_wildcard("learner"), 1.0)) == learners,
                   120, "every station and learner")
        self.learners = sorted(k.rsplit("/", 1)[1]
                               for k in bus.alive(self.z, liveliness_wildcard("learner"), 1.0))
        self.learner_pids = [p.pid for n, p in self.procs.items() if n.startswith("learner")]
        self.lock = threading.Lock()
        self.sent: dict[str, float] = {}
        self.latencies: list[float] = []
        self.decisions = 0
        self.done: set[str] = set()
        self.acted: dict[str, float] = {}
        """Per session: when its latest action arrived, until the robot's next state."""
        self.paces: dict[str, list[float]] = {}
        """Per session: seconds from each action to the robot's next state."""
        self.finished = threading.Event()
        self.timers: list[threading.Timer] = []
        self.subs = [self.z.declare_subscriber(tw(t), self._on)
                     for t in (Topic.ADVICE_REQUEST, Topic.ACTION, Topic.EPISODE, Topic.STATE)]

    def _on(self, sample: object) -> None:
        key, msg = decode_sample(str(sample.key_expr), sample.payload)  # type: ignore[attr-defined]
        if isinstance(msg, State):
            with self.lock:
                acted = self.acted.pop(msg.session_id, None)
                if acted is not None:
                    self.paces.setdefault(msg.session_id, []).append(time.perf_counter() - acted)
        elif isinstance(msg, AdviceRequest):
            think = self.think_s * self.rng.uniform(0.5, 1.5)
            t = threading.Timer(think, self._advise, args=(msg,))
            t.daemon = True
            t.start()
        elif isinstance(msg, Action):
            now = time.perf_counter()
            with self.lock:
                self.acted[msg.session_id] = now
                self.decisions += 1
                sent = self.sent.pop(msg.request_id or "", None)
                if sent is not None:
                    self.latencies.append(1e3 * (now - sent))
        elif isinstance(msg, Episode) and msg.episode == self.last_episode:
            with self.lock:
                self.done.add(msg.session_id)
                if len(self.done) == len(self.stations):
                    self.finished.set()

    def _advise(self, req: AdviceRequest) -> None:
        options = req.options
        advice = Advice(session_id=req.session_id, request_id=req.request_id,
                        action=options[self.rng.randrange(len(options))],
                        response_time_ms=1000.0 * self.think_s, advisor="bench")
        with self.lock:
            self.sent[req.request_id] = time.perf_counter()
        bus.send(self.z, advice)

    def robot_pids(self) -> dict[str, int]:
        return {f"st-{n.rsplit('-', 1)[1]}": p.pid for n, p in self.procs.items()
                if n.startswith("robot_sim")}

    def play(self) -> dict[str, float]:
        cpu0 = sum(cpu_seconds(p) for p in self.learner_pids)
        self.robot_cpu0 = {st: cpu_seconds(pid) for st, pid in self.robot_pids().items()}
        t0 = time.perf_counter()
        for i, st in enumerate(self.stations):
            bus.send(self.z, Control(session_id=f"bench-{st}", command="start", protocol="ex1a",
                                     seed=i, station=st,
                                     learner=self.learners[i % len(self.learners)]))
        deadline = t0 + 600
        while not self.finished.wait(1.0):  # in slices: Ctrl-C stops the bench
            dead = [n for n, p in self.procs.items() if p.poll() is not None]
            if dead or time.perf_counter() > deadline:
                raise RuntimeError(f"{len(self.done)} of {len(self.stations)} sessions ended; "
                                   f"exited: {dead or 'none'}")
        wall = time.perf_counter() - t0
        cpu = sum(cpu_seconds(p) for p in self.learner_pids) - cpu0
        self.robot_cpu = {st: cpu_seconds(pid) - self.robot_cpu0[st]
                          for st, pid in self.robot_pids().items()}
        lat = percentiles(self.latencies)
        return {"decisions": self.decisions, "learner_cpu_s": cpu, "wall_s": wall,
                "per_cpu_s": self.decisions / max(cpu, 1e-9), "p50": lat["p50"],
                "p99": lat["p99"], "n": lat["n"]}

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()
        self.z.close()
        for p in self.procs.values():
            p.terminate()
        for p in self.procs.values():
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--stations", type=int, default=4, help="K stations, one session each")
    ap.add_argument("--learners", default="1,2", help="pool sizes to run, e.g. 1,2")
    ap.add_argument("--think-s", type=float, default=0.8,
                    help="mean think time of a participant (s)")
    ap.add_argument("--log-dir", type=Path, default=Path("/tmp/bench-stations"))
    ap.add_argument("--sim", choices=("logic", "pybullet"), default="logic",
                    help="pybullet: camera on, the protocol's motion pace and pictures")
    ap.add_argument("--episodes", type=int, default=EPISODES,
                    help="play this many of Ex.1A's 20 episodes per session")
    args = ap.parse_args(argv)
    args.log_dir.mkdir(parents=True, exist_ok=True)
    booth = ("robot_sim logic, no camera" if args.sim == "logic" else
             "robot_sim pybullet, camera on, the protocol's pace 1 s and 4 motion pictures")
    print(f"K = {args.stations} stations ({booth}; + cue_fusion each), one Ex.1A session "
          f"each ({args.episodes} episodes), think time {args.think_s} s x U[0.5, 1.5]; "
          f"{os.cpu_count()} CPUs")
    print("| learners | decisions | learner CPU s | decisions / learner CPU-s | "
          "advice->action p50 ms | p99 ms | wall s |")
    print("|---|---|---|---|---|---|---|")
    paces = []
    for n in [int(x) for x in args.learners.split(",")]:
        run = Run(args.stations, n, args.think_s, args.log_dir, args.sim, args.episodes)
        try:
            r = run.play()
        finally:
            run.close()
        print(f"| {n} | {r['decisions']:.0f} | {r['learner_cpu_s']:.2f} | "
              f"{r['per_cpu_s']:,.0f} | {r['p50']:.1f} | {r['p99']:.1f} | {r['wall_s']:.1f} |",
              flush=True)
        paces.append((n, run))
    print("\n| learners | station | actions | action -> next state mean s | p90 s | max s | "
          "robot_sim CPU ms per action |")
    print("|---|---|---|---|---|---|---|")
    for n, run in paces:
        for st in run.stations:
            times = sorted(run.paces.get(f"bench-{st}", []))
            if not times:
                continue
            p90 = times[min(int(0.9 * len(times)), len(times) - 1)]
            print(f"| {n} | {st} | {len(times)} | {sum(times) / len(times):.3f} | {p90:.3f} | "
                  f"{times[-1]:.3f} | {1e3 * run.robot_cpu[st] / len(times):.1f} |")
    print(f"load average {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
