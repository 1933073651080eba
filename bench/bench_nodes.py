"""CPU per decision of the learner and robot_sim nodes themselves, without Zenoh.

    .venv/bin/python bench/bench_nodes.py                    # ex1a, 50 sessions, 20,000 decisions
    .venv/bin/python bench/bench_nodes.py --protocol ex2 --decisions 50000 --profile

The real ``LearnerNode`` and ``RobotSimNode`` (logic sim, no camera) play whole sessions in this
process: every message is encoded to JSON and decoded again as a service would (``decode_sample``
then ``node.process``), but it goes from one node to the other through a Python deque instead of
Zenoh. A tablet answers every advice request with the first option and a certainty with
b_i = 0.8 follows, as cue_fusion would send. The time of each node's decode + process is summed
per decision; the difference to ``bench_services.py``'s CPU per decision is the cost of Zenoh's
I/O (docs/PERFORMANCE.md, "Services").
"""

from __future__ import annotations

import argparse
import cProfile
import json
import os
import pstats
import sys
import time
from collections import deque
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("LUNAA__ROBOT_SIM__SIM", "logic")
os.environ.setdefault("LUNAA__ROBOT_SIM__CAMERA", "false")

from services.common.keys import Topic, build_key  # noqa: E402
from services.common.messages import (  # noqa: E402
    Advice,
    Certainty,
    Control,
    Message,
    Rejected,
    decode_sample,
    encode,
)
from services.common.settings import load_settings  # noqa: E402
from services.learner.node import LearnerNode  # noqa: E402
from services.robot_sim.node import RobotSimNode  # noqa: E402


class Wire:
    """Stands in for ``bus.Publishers``: what a node sends is encoded and queued."""

    def __init__(self) -> None:
        self.out: deque[tuple[str, bytes]] = deque()

    def send(self, message: Message, batch: bool = False) -> None:
        self.out.append((build_key(message.session_id, message.topic), encode(message)))

    def prepare(self, session_id: str, topics: tuple[str, ...], *, batch: bool = False) -> None:
        pass  # nothing to declare

    def forget(self, session_id: str) -> None:
        pass


class Bench:
    def __init__(self, protocol: str, variant: str) -> None:
        settings = load_settings()
        self.learner = LearnerNode(None, settings)  # type: ignore[arg-type]
        self.robot = RobotSimNode(None, settings)  # type: ignore[arg-type]
        self.learner.pubs, self.robot.pubs = Wire(), Wire()  # type: ignore[assignment]
        self.learner.cue_fusion_alive = True
        self.protocol, self.variant = protocol, variant
        self.cpu = {"learner": 0.0, "robot_sim": 0.0}
        self.decisions = 0
        self.started = 0
        self.stale = 0  # a finished session's last transition after its stop

    def feed(self, name: str, node: Any, key: str, raw: bytes) -> None:
        t = time.perf_counter()
        sk, msg = decode_sample(key, raw)
        try:
            with node.lock:
                node.process(sk, msg, False)
        except Rejected:
            self.stale += 1
        self.cpu[name] += time.perf_counter() - t

    def control(self, sid: str, c: Control) -> None:
        raw, key = encode(c), build_key(sid, Topic.CONTROL)
        self.feed("learner", self.learner, key, raw)
        self.feed("robot_sim", self.robot, key, raw)

    def start(self) -> None:
        sid = f"s-{self.started}"
        self.control(sid, Control(session_id=sid, command="start", protocol=self.protocol,
                                  variant=self.variant, seed=self.started))
        self.started += 1

    def run(self, sessions: int, decisions: int) -> float:
        for _ in range(sessions):
            self.start()
        t0 = time.perf_counter()
        lw, rw = self.learner.pubs, self.robot.pubs
        while self.decisions < decisions:
            if not (lw.out or rw.out):  # type: ignore[attr-defined]
                raise RuntimeError("the sessions stalled")
            while rw.out:  # type: ignore[attr-defined]
                key, raw = rw.out.popleft()  # type: ignore[attr-defined]
                if key.rsplit("/", 1)[1] in ("state", "transition"):
                    self.feed("learner", self.learner, key, raw)
            while lw.out:  # type: ignore[attr-defined]
                key, raw = lw.out.popleft()  # type: ignore[attr-defined]
                topic, sid = key.rsplit("/", 1)[1], key.split("/")[2]
                if topic == "action":
                    self.decisions += 1
                    self.feed("robot_sim", self.robot, key, raw)
                    rs = self.robot.sessions.get(sid)
                    if rs is not None and rs.finished:
                        self.control(sid, Control(session_id=sid, command="stop"))
                        self.start()
                elif topic == "advice_request":
                    req = json.loads(raw)
                    rid = req["request_id"]
                    self.feed("learner", self.learner, build_key(sid, Topic.ADVICE), encode(
                        Advice(session_id=sid, request_id=rid, action=req["options"][0],
                               response_time_ms=900.0)))
                    self.feed("learner", self.learner, build_key(sid, Topic.CERTAINTY), encode(
                        Certainty(session_id=sid, request_id=rid, b_i=0.8, rt=0.8,
                                  pool="rt_only", response_time_ms=900.0)))
        return time.perf_counter() - t0


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--protocol", default="ex1a")
    p.add_argument("--variant", default="lunaa-bcr")
    p.add_argument("--sessions", type=int, default=50)
    p.add_argument("--decisions", type=int, default=20_000)
    p.add_argument("--profile", action="store_true", help="print the top of a cProfile")
    args = p.parse_args(argv)
    b = Bench(args.protocol, args.variant)
    prof = cProfile.Profile() if args.profile else None
    if prof is not None:
        prof.enable()
    wall = b.run(args.sessions, args.decisions)
    if prof is not None:
        prof.disable()
        pstats.Stats(prof).sort_stats("tottime").print_stats(20)
    n = b.decisions
    print(f"{args.protocol}, {args.variant}, {args.sessions} sessions: {n:,} decisions in "
          f"{wall:.2f} s ({b.started} sessions played){' under cProfile' if prof else ''}")
    for name, cpu in b.cpu.items():
        print(f"  {name:<10} {1e6 * cpu / n:6.0f} µs per decision "
              f"({n / cpu:,.0f} decisions per second of its own)")


if __name__ == "__main__":
    main()
