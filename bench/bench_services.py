"""Services over real Zenoh on loopback: advice -> action latency and learner decisions per second.

    .venv/bin/python bench/bench_services.py                 # everything, defaults below
    .venv/bin/python bench/bench_services.py --samples 2000 --sessions 60 --pace-hz 3

One run starts a Zenoh router (the Python binding in router mode), the learner, robot_sim
(``--sim logic``) and cue_fusion as ``lunaa service`` subprocesses, and an echo subprocess for the
bare Zenoh round trip, then measures:

1. bare round trip: ``put`` on ``bench/ping`` -> echo process -> ``bench/pong`` received, with the
   QoS of decision topics (reliable, BLOCK, INTERACTIVE_HIGH, express); the same topology as
   advice -> learner -> action (``--mode client``: client -> router -> client -> router ->
   client; ``--mode peer``: the services, the echo and the bench are peers on loopback that
   find each other through the router and then send to each other directly; ``--mode
   peer-services``: only the services are peers, linked directly to each other, the bench and
   the echo clients of the router, so a certainty goes cue_fusion -> learner directly and the
   advice and the action through the router);
2. advice -> action at human pace: many sessions in parallel, each answering every
   ``advice_request`` after a think time of ``1 / pace-hz`` s; latency from just before the
   ``advice`` put to the ``action`` with that ``request_id`` arriving;
3. the same back-to-back (advice put as soon as the request arrives, one session);
4. sustained decisions per second: many concurrent sessions, advice answered at once, every
   ``action`` counted; the learner's CPU time (``/proc/<pid>/stat``) gives decisions per
   learner CPU-second.

Each latency run (2, 3) also prints, per process, the CPU and the thread context switches
(voluntary + involuntary, ``/proc/<pid>/task/*/status``) per advised decision, the three stages
(advice put -> certainty made -> action made -> received, by the messages' own timestamps),
and in client mode the action's path split at the router's timestamp (a router stamps what it
routes): ``hop:`` action made -> routed (the learner's put), routed -> received (the router's
send and the bench). All clocks are this host's wall clock.

The bench subscribes only to what a tablet needs (``advice_request``, ``action``, ``episode``),
not to ``certainty``: one more receiver of every certainty is one more process the router wakes
in the middle of the path being timed (measured: +0.3-0.65 ms p50 on this 2-core host). So the
certainty's times come from the recorder's rows after each run (``--full-stack``), or, in the
services-only stack (no recorder), from the bench's own subscription with
``--observe-certainty``, which also prints the certainty's hops: certainty made -> routed
(cue_fusion's put), routed -> action made (the router's send and the learner); in peer-services
mode the learner takes the certainty straight from cue_fusion, so "routed" there is only when
the router took its copy for the bench. Without either, the stage lines are left out.

``--full-stack`` runs 1-3 on ``lunaa up`` instead, by default with 10 sessions at 1 advice/s
(its router, the three services with robot_sim's camera on, and ``lunaa serve`` with its
recorder on a fresh SQLite file, synchronous FULL): the sessions are created and started over
the study server's REST API, so they are recorded, the services stamp and keep what they send
and the recorder acknowledges it; the bench still plays the tablet on the bus (the documented
contract, docs/PROTOCOL.md). No throughput runs then.
"""

from __future__ import annotations

import argparse
import heapq
import json
import os
import sqlite3
import statistics
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from services.common import bus  # noqa: E402
from services.common.heap import freeze_startup_heap  # noqa: E402
from services.common.keys import Topic, liveliness_wildcard, topic_wildcard  # noqa: E402
from services.common.messages import Advice, Control, encode  # noqa: E402
from services.common.settings import ZenohSettings  # noqa: E402
from services.launch.supervisor import stop_processes  # noqa: E402

TRACE_MARKER = "/sys/kernel/tracing/trace_marker"
_marks = None
"""The kernel's trace marker, open while ``LUNAA_BENCH_TRACE_MARKS`` is set (by
bench/sched_windows.py, which records the scheduler meanwhile): the bench writes ``PUT <request
id>`` just before each advice put, ``ACT <request id>`` on its action and ``RUN <tag> <name>=<pid>
...`` at each latency run's start, so a trace can be cut into one window per decision."""


def mark(text: str) -> None:
    if _marks is not None:
        _marks.write(text.encode() + b"\n")


ECHO_CODE = """
import sys, threading, zenoh
from services.common import bus
from services.common.settings import ZenohSettings
mode = sys.argv[2]
z = bus.open_session(ZenohSettings(mode=mode, connect=[sys.argv[1]],
                                   listen=["tcp/127.0.0.1:0"] if mode == "peer" else []))
pub = z.declare_publisher("bench/pong", congestion_control=zenoh.CongestionControl.BLOCK,
                          priority=zenoh.Priority.INTERACTIVE_HIGH, express=True)
sub = z.declare_subscriber("bench/ping", lambda s: pub.put(s.payload))
tok = z.liveliness().declare_token("bench/echo")
threading.Event().wait()
"""
SERVICES = ("learner", "robot_sim", "cue_fusion")
NO_EXPRESS = """
import sys
from services.common import bus
bus.TOPIC_QOS.update({t: q._replace(express=False) for t, q in bus.TOPIC_QOS.items()})
from services.cli import main
sys.exit(main(sys.argv[1:]))
"""


NO_ADVICE = "ex1a-noadvice"


def write_no_advice_protocol(directory: Path) -> None:
    """Ex.1A without its advice phase: every decision is the learner's own (Eq. 12-13)."""
    import yaml

    from services.protocols import load_protocol

    data = load_protocol("ex1a").model_dump(mode="json", exclude_none=True)
    data["name"] = NO_ADVICE
    data["advice"]["episodes"] = 0
    (directory / f"{NO_ADVICE}.yaml").write_text(yaml.safe_dump(data, sort_keys=False))


def percentiles(xs: list[float]) -> dict[str, float]:
    s = sorted(xs)

    def q(p: float) -> float:
        return s[min(len(s) - 1, int(round(p * (len(s) - 1))))]

    return {"n": len(s), "p50": q(0.50), "p99": q(0.99), "max": s[-1],
            "mean": statistics.fmean(s)}


def fmt(name: str, st: dict[str, float]) -> str:
    return (f"{name:<34} n={st['n']:>6,.0f}  p50 {st['p50']:7.3f} ms  p99 {st['p99']:7.3f} ms  "
            f"max {st['max']:8.3f} ms  mean {st['mean']:7.3f} ms")


def cpu_seconds(pid: int) -> float:
    """utime + stime of a process from /proc (Linux)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def zenoh_settings(mode: str, endpoint: str) -> ZenohSettings:
    """A session joining the bench's router; a peer also listens on loopback for the others."""
    return ZenohSettings(mode=mode, connect=[endpoint],  # type: ignore[arg-type]
                         listen=["tcp/127.0.0.1:0"] if mode == "peer" else [])


class Stack:
    """Router, services and the echo as subprocesses; the bench's own session in ``mode``."""

    def __init__(self, variant: str, log_dir: Path, camera: bool,
                 profile_learner: str | None = None, no_express: bool = False,
                 mode: str = "client") -> None:
        self.endpoint = bus.free_tcp_endpoint()
        self.mode = mode
        self.log_dir = log_dir
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        proto_dir = log_dir / "protocols"
        proto_dir.mkdir(exist_ok=True)
        write_no_advice_protocol(proto_dir)
        self.protocol_dir = proto_dir
        env = {**os.environ, "PYTHONUNBUFFERED": "1", "LUNAA__LOG_LEVEL": "WARNING",
               "LUNAA__PROTOCOL_DIR": str(proto_dir), "LUNAA_PROTOCOL_DIR": str(proto_dir),
               "LUNAA__ROBOT_SIM__CAMERA": "true" if camera else "false",
               "LUNAA__ROBOT_SIM__ACTION_PACE_S": "0"}  # robot_sim as fast as it can
        self.procs["router"] = self._spawn("router", [sys.executable, "-m", "services.cli",
                                                      "router", "--listen", self.endpoint], env)
        services_mode = "peer" if mode == "peer-services" else mode
        own_mode = "client" if mode == "peer-services" else mode  # the bench's and the echo's
        for name in SERVICES:
            argv = [sys.executable, "-m", "services.cli", "service", name, "--mode",
                    services_mode, "--connect", self.endpoint]
            if services_mode == "peer":
                argv += ["--listen", "tcp/127.0.0.1:0"]
            if name == "robot_sim":
                argv += ["--sim", "logic"]
            if name == "learner" and profile_learner:
                argv[1:1] = ["-m", "cProfile", "-o", profile_learner]
            if no_express:  # experiment: decision topics batched instead of sent at once
                argv[1:3] = ["-c", NO_EXPRESS]
            self.procs[name] = self._spawn(name, argv, env)
        self.procs["echo"] = self._spawn("echo", [sys.executable, "-c", ECHO_CODE,
                                                  self.endpoint, own_mode], env)
        self.z = bus.open_session(zenoh_settings(own_mode, self.endpoint))
        deadline = time.monotonic() + 60
        for name in SERVICES:
            while not bus.alive(self.z, liveliness_wildcard(name), 1.0):
                if time.monotonic() > deadline or self.procs[name].poll() is not None:
                    raise RuntimeError(f"{name} did not come up; see {log_dir}/{name}.log")
                time.sleep(0.1)
        while not list(self.z.liveliness().get("bench/echo", timeout=1.0)):
            if time.monotonic() > deadline:
                raise RuntimeError("echo did not come up")
            time.sleep(0.1)
        self.variant = variant

    def n_episodes(self, protocol: str) -> int:
        from services.protocols import load_protocol

        return load_protocol(protocol, self.protocol_dir).n_episodes

    def certainties_made(self, request_ids: list[str]) -> dict[str, float]:
        """Request id -> its certainty's timestamp (epoch ms) where a recorder has it: none
        here (no recorder in this stack)."""
        return {}

    def cpu_pids(self) -> dict[str, int]:
        """The processes whose CPU time a latency run reports (the echo's is not the stack's)."""
        return {n: p.pid for n, p in self.procs.items() if n != "echo"}

    def start_session(self, d: Driver, name: str, seed: int) -> str:
        """Start a session as the study server would (a ``control`` on the bus)."""
        d.start(name, seed)
        return name

    def stop_session(self, d: Driver, session_id: str) -> None:
        d.stop_session(session_id)

    def _spawn(self, name: str, argv: list[str], env: dict[str, str]) -> subprocess.Popen[bytes]:
        log = open(self.log_dir / f"{name}.log", "wb")  # noqa: SIM115 - closed with the process
        return subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, cwd=ROOT, env=env)

    def close(self) -> None:
        self.z.close()
        stop_processes(self.procs.values())


class FullStack(Stack):
    """``lunaa up`` (router, learner, robot_sim ``--sim logic`` with its camera, cue_fusion,
    ``lunaa serve`` with its recorder) as one subprocess, plus the echo; sessions over REST."""

    TOKEN = "bench-token-" + "0" * 16

    def __init__(self, variant: str, log_dir: Path, camera: bool) -> None:
        import httpx

        from services.common.polling import free_port

        self.endpoint = bus.free_tcp_endpoint()
        self.mode = "client"
        self.log_dir = log_dir
        self.procs = {}
        proto_dir = log_dir / "protocols"
        proto_dir.mkdir(exist_ok=True)
        write_no_advice_protocol(proto_dir)
        self.protocol_dir = proto_dir
        self.variant = variant
        port = free_port()
        self.url = f"http://127.0.0.1:{port}"
        env = {**os.environ, "PYTHONUNBUFFERED": "1", "LUNAA__LOG_LEVEL": "WARNING",
               "LUNAA__PROTOCOL_DIR": str(proto_dir), "LUNAA_PROTOCOL_DIR": str(proto_dir),
               "LUNAA_EXPERIMENTER_TOKEN": self.TOKEN,
               "LUNAA__ROBOT_SIM__CAMERA": "true" if camera else "false",
               "LUNAA__ROBOT_SIM__ACTION_PACE_S": "0"}  # robot_sim as fast as it can
        self.procs["up"] = self._spawn("up", [sys.executable, "-m", "services.cli", "up",
                                              "--listen", self.endpoint, "--sim", "logic",
                                              "--db", str(log_dir / "bench.db"),
                                              "--port", str(port)], env)
        self.procs["echo"] = self._spawn("echo", [sys.executable, "-c", ECHO_CODE,
                                                  self.endpoint, "client"], env)
        deadline = time.monotonic() + 90
        while True:  # the router is up once the study server answers (it starts last)
            try:
                if httpx.get(self.url + "/healthz", timeout=1).is_success:
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline or self.procs["up"].poll() is not None:
                raise RuntimeError(f"lunaa up did not come up; see {log_dir}/up.log")
            time.sleep(0.2)
        self.z = bus.open_session(zenoh_settings("client", self.endpoint))
        for name in SERVICES:
            while not bus.alive(self.z, liveliness_wildcard(name), 1.0):
                if time.monotonic() > deadline:
                    raise RuntimeError(f"{name} did not come up; see {log_dir}/up.log")
        while not list(self.z.liveliness().get("bench/echo", timeout=1.0)):
            if time.monotonic() > deadline:
                raise RuntimeError("echo did not come up")
            time.sleep(0.1)
        self.api = httpx.Client(base_url=self.url, timeout=30,
                                headers={"Authorization": f"Bearer {self.TOKEN}"})
        self._n = 0

    def start_session(self, d: Driver, name: str, seed: int) -> str:
        """Create a participant and a recorded session over REST, then start it (the study
        server writes its ``control`` ahead and puts it on the bus)."""
        self._n += 1
        p = self.api.post("/api/participants", json={"code": f"B{self._n:05d}"})
        p.raise_for_status()
        r = self.api.post("/api/sessions", json={"participant_id": p.json()["id"],
                                                 "protocol": d.protocol, "variant": d.variant,
                                                 "seed": seed})
        r.raise_for_status()
        sid = str(r.json()["id"])
        d._advising.add(sid)
        self.api.post(f"/api/sessions/{sid}/start").raise_for_status()
        return sid

    def cpu_pids(self) -> dict[str, int]:
        """``lunaa up`` (its embedded router) and the children it supervises, by name."""
        up = self.procs["up"].pid
        out = {"up+router": up}
        for task in Path(f"/proc/{up}/task").iterdir():
            for child in (task / "children").read_text().split():
                argv = Path(f"/proc/{child}/cmdline").read_bytes().split(b"\0")
                words = [w.decode(errors="replace") for w in argv]
                name = "serve" if "serve" in words else next(
                    (w for w in words if w in SERVICES), f"pid{child}")
                out[name] = int(child)
        return out

    def certainties_made(self, request_ids: list[str]) -> dict[str, float]:
        """The certainties' timestamps from the recorder's rows (read-only, after the run):
        waits up to 5 s for the recorder to commit the last ones."""
        wanted, made = set(request_ids), {}
        deadline = time.monotonic() + 5
        db = sqlite3.connect(f"file:{self.log_dir / 'bench.db'}?mode=ro", uri=True)
        try:
            while True:
                made = {rid: float(ts) for rid, ts in db.execute(
                    "SELECT json_extract(payload, '$.request_id'), "
                    "json_extract(payload, '$.timestamp_ms') FROM events "
                    "WHERE topic = 'certainty'") if rid in wanted}
                if len(made) == len(wanted) or time.monotonic() > deadline:
                    return made
                time.sleep(0.1)
        finally:
            db.close()

    def stop_session(self, d: Driver, session_id: str) -> None:
        r = self.api.post(f"/api/sessions/{session_id}/stop")
        if r.status_code not in (200, 409):  # 409: it had finished already
            r.raise_for_status()

    def close(self) -> None:
        self.api.close()
        super().close()


# --- 1. bare zenoh round trip ----------------------------------------------------------------
def bare_round_trip(z: zenoh.Session, n: int, pace_hz: float | None) -> list[float]:
    got = threading.Event()
    t_recv = [0.0]

    def on_pong(_s: zenoh.Sample) -> None:
        t_recv[0] = time.perf_counter()
        got.set()

    sub = z.declare_subscriber("bench/pong", on_pong)
    pub = z.declare_publisher("bench/ping", congestion_control=zenoh.CongestionControl.BLOCK,
                              priority=zenoh.Priority.INTERACTIVE_HIGH, express=True)
    payload = b"x" * 300  # about the size of an advice payload
    out = []
    for _ in range(20):  # warm-up
        got.clear()
        pub.put(payload)
        got.wait(2)
    for _ in range(n):
        got.clear()
        t0 = time.perf_counter()
        pub.put(payload)
        if not got.wait(5):
            raise RuntimeError("echo did not answer")
        out.append((t_recv[0] - t0) * 1000.0)
        if pace_hz:
            time.sleep(1.0 / pace_hz)
    sub.undeclare()
    pub.undeclare()
    return out


# --- 2-4. through the services ---------------------------------------------------------------
@dataclass
class Driver:
    """Plays the tablet for many sessions: answers advice requests, times advice -> action.

    A session counts as *advising* until its first action without a request (the protocol's
    advice phase is over) and as *finished* after the protocol's last episode.
    """

    z: zenoh.Session
    protocol: str
    variant: str
    n_episodes: int
    think_s: float = 0.0
    sent: dict[str, float] = field(default_factory=dict)
    latencies: list[float] = field(default_factory=list)
    sent_wall: dict[str, float] = field(default_factory=dict)
    certainty_made: dict[str, float] = field(default_factory=dict)
    """Request id -> its certainty's timestamp (epoch ms): from the bench's own subscription
    (``observe_certainty``) or filled in after the run from the recorder's rows."""
    certainty_routed: dict[str, float] = field(default_factory=dict)
    decided: list[tuple[str, float, float, float, float | None]] = field(default_factory=list)
    """Per advised decision, wall clock (epoch ms): request id, advice put, action made (its
    timestamp), action received, action routed (the router's timestamp, None in peer mode)."""
    actions: int = 0
    advised_over: list[str] = field(default_factory=list)
    finished: list[str] = field(default_factory=list)
    episodes: dict[str, int] = field(default_factory=dict)
    _heap: list[tuple[float, int, bytes, str, str]] = field(default_factory=list)
    _cv: threading.Condition = field(default_factory=threading.Condition)
    _stop: threading.Event = field(default_factory=threading.Event)
    _advising: set[str] = field(default_factory=set)
    _pubs: dict[str, zenoh.Publisher] = field(default_factory=dict)
    _n: int = 0

    observe_certainty: bool = False
    """Subscribe to ``certainty`` to time the stages (``--observe-certainty``): a further
    receiver of every certainty, which slows the path it times. Off, the bench subscribes to
    what a tablet needs and costs the stack nothing more."""

    def __post_init__(self) -> None:
        self._subs = [
            self.z.declare_subscriber(topic_wildcard(Topic.ADVICE_REQUEST), self._on_request),
            self.z.declare_subscriber(topic_wildcard(Topic.ACTION), self._on_action),
            self.z.declare_subscriber(topic_wildcard(Topic.EPISODE), self._on_episode),
        ]
        if self.observe_certainty:
            self._subs.append(self.z.declare_subscriber(topic_wildcard(Topic.CERTAINTY),
                                                        self._on_certainty))
        self._thread = threading.Thread(target=self._timer, daemon=True)
        self._thread.start()

    def start(self, session_id: str, seed: int) -> None:
        self._advising.add(session_id)
        bus.send(self.z, Control(session_id=session_id, command="start", protocol=self.protocol,
                                 variant=self.variant, seed=seed))

    def stop_session(self, session_id: str) -> None:
        bus.send(self.z, Control(session_id=session_id, command="stop"))

    def _on_request(self, sample: zenoh.Sample) -> None:
        req = json.loads(sample.payload.to_bytes())
        sid, rid = req["session_id"], req["request_id"]
        # the first option: structure advice at the start of an episode, a box later on
        advice = Advice(session_id=sid, request_id=rid, action=req["options"][0],
                        response_time_ms=max(1.0, self.think_s * 1000.0))
        raw = encode(advice)
        if self.think_s <= 0:
            self._put(sid, rid, raw)
            return
        with self._cv:
            self._n += 1
            heapq.heappush(self._heap, (time.perf_counter() + self.think_s, self._n, raw, sid,
                                        rid))
            self._cv.notify()

    def _put(self, sid: str, rid: str, raw: bytes) -> None:
        if self._stop.is_set():
            return
        key = f"lunaa/v1/{sid}/advice"
        pub = self._pubs.get(key)
        if pub is None:
            pub = self._pubs[key] = bus.declare_publisher(self.z, key)
        self.sent_wall[rid] = time.time() * 1000.0
        self.sent[rid] = time.perf_counter()
        mark(f"PUT {rid}")
        pub.put(raw)

    def _timer(self) -> None:
        while not self._stop.is_set():
            with self._cv:
                if not self._heap:
                    self._cv.wait(0.1)
                    continue
                due = self._heap[0][0] - time.perf_counter()
                if due > 0:
                    self._cv.wait(due)
                    continue
                _, _, raw, sid, rid = heapq.heappop(self._heap)
            self._put(sid, rid, raw)

    def _on_action(self, sample: zenoh.Sample) -> None:
        t = time.perf_counter()
        act = json.loads(sample.payload.to_bytes())
        self.actions += 1
        rid = act.get("request_id")
        if rid is None:
            sid = act["session_id"]
            if sid in self._advising:
                self._advising.discard(sid)
                self.advised_over.append(sid)
            return
        t0 = self.sent.pop(rid, None)
        if t0 is not None:
            mark(f"ACT {rid}")
            self.latencies.append((t - t0) * 1000.0)
            now_wall = time.time() * 1000.0
            self.decided.append((rid, self.sent_wall.pop(rid, now_wall), act["timestamp_ms"],
                                 now_wall, _routed_ms(sample)))

    def _on_certainty(self, sample: zenoh.Sample) -> None:
        c = json.loads(sample.payload.to_bytes())
        self.certainty_made[c["request_id"]] = c["timestamp_ms"]
        routed = _routed_ms(sample)
        if routed is not None:
            self.certainty_routed[c["request_id"]] = routed

    def _on_episode(self, sample: zenoh.Sample) -> None:
        sid = json.loads(sample.payload.to_bytes())["session_id"]
        n = self.episodes[sid] = self.episodes.get(sid, 0) + 1
        if n >= self.n_episodes:
            self.finished.append(sid)

    def close(self) -> None:
        self._stop.set()
        for s in self._subs:
            s.undeclare()
        time.sleep(0.2)  # let callbacks that were running finish with their publishers
        for p in list(self._pubs.values()):
            p.undeclare()


def _routed_ms(sample: zenoh.Sample) -> float | None:
    """When the router took the sample (its timestamp, epoch ms), if one stamped it."""
    ts = sample.timestamp
    return None if ts is None else ts.get_time().timestamp() * 1000.0


def thread_switches(pid: int) -> int:
    """Context switches (voluntary + involuntary) of all threads of a process so far; threads
    that ended meanwhile are not counted, so take it over a window where none do."""
    n = 0
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            for line in (task / "status").read_text().splitlines():
                if "ctxt_switches:" in line:
                    n += int(line.split()[1])
        except OSError:  # the thread ended
            pass
    return n


def latency_run(stack: Stack, protocol: str, samples: int, sessions: int, think_s: float,
                timeout_s: float, tag: str, observe_certainty: bool = False) -> list[float]:
    """Advice -> action latencies until ``samples`` were collected.

    ``sessions`` sessions advise at once; one whose advice phase is over is stopped and a new
    one started, so the load stays ``sessions`` advisors.
    """
    d = Driver(stack.z, protocol, stack.variant, stack.n_episodes(protocol), think_s=think_s,
               observe_certainty=observe_certainty)
    pids = stack.cpu_pids()
    mark(f"RUN {tag} bench={os.getpid()} " + " ".join(f"{n}={pid}" for n, pid in pids.items()))
    cpu0 = {n: cpu_seconds(pid) for n, pid in pids.items()}
    switches0 = {n: thread_switches(pid) for n, pid in pids.items()}
    started: list[str] = []
    stopped: set[str] = set()
    t_end = time.monotonic() + timeout_s
    try:
        for _ in range(sessions):
            started.append(stack.start_session(d, f"bench-{tag}-{len(started)}", len(started)))
            time.sleep(think_s / sessions)  # spread the sessions' phases over a think time
        while len(d.latencies) < samples and time.monotonic() < t_end:
            while d.advised_over:
                sid = d.advised_over.pop()
                stack.stop_session(d, sid)
                stopped.add(sid)
                if len(d.latencies) + 8 * sessions < samples * 1.5:
                    started.append(stack.start_session(d, f"bench-{tag}-{len(started)}",
                                                       len(started)))
            time.sleep(0.02)
        for sid in started:
            if sid not in stopped:
                stack.stop_session(d, sid)
    finally:
        d.close()
    decided = max(1, len(d.latencies))
    print("  CPU per advised decision: " + "  ".join(
        f"{name} {(cpu_seconds(pid) - cpu0[name]) / decided * 1e3:.2f} ms"
        for name, pid in pids.items()))
    print("  thread switches per advised decision: " + "  ".join(
        f"{name} {(thread_switches(pid) - switches0[name]) / decided:.1f}"
        for name, pid in pids.items()))
    done = d.decided[:samples]
    made = d.certainty_made or stack.certainties_made([rid for rid, *_ in done])
    stages = [(made[rid] - put, a_made - max(made[rid], put), received - a_made)
              for rid, put, a_made, received, _ in done if rid in made]
    if stages:
        source = "the bench's subscription" if observe_certainty else "the recorder's rows"
        print(f"  stages ({len(stages)} decisions; certainty's timestamp from {source}):")
        for i, name in enumerate(("  stage: advice put -> certainty made (cue_fusion)",
                                  "  stage: -> action made (learner)",
                                  "  stage: action made -> received (bench)")):
            print(fmt(name, percentiles([st[i] for st in stages])))
    else:
        print("  stages: not timed (the bench does not subscribe to certainty and there is no "
              "recorder; --observe-certainty times them, slowing the path)")
    hops = [(d.certainty_routed[rid] - made[rid], a_made - max(d.certainty_routed[rid], put))
            for rid, put, a_made, _, a_routed in done
            if rid in d.certainty_routed and a_routed is not None]
    for i, name in enumerate(("  hop: certainty made -> routed", "  hop: routed -> action made")):
        if hops:
            print(fmt(name, percentiles([h[i] for h in hops])))
    action_hops = [(a_routed - a_made, received - a_routed)
                   for _, _, a_made, received, a_routed in done if a_routed is not None]
    for i, name in enumerate(("  hop: action made -> routed", "  hop: routed -> received")):
        if action_hops:
            print(fmt(name, percentiles([h[i] for h in action_hops])))
    return d.latencies[:samples]


def throughput_run(stack: Stack, protocol: str, sessions: int, seconds: float) -> dict[str, float]:
    """``sessions`` concurrent back-to-back sessions (a finished one is replaced at once)."""
    d = Driver(stack.z, protocol, stack.variant, stack.n_episodes(protocol))
    learner = stack.procs["learner"].pid
    started = 0

    def refill() -> None:
        nonlocal started
        while d.finished:
            d.stop_session(d.finished.pop())
            d.start(f"bench-tp{sessions}-{started}", seed=started)
            started += 1

    for _ in range(sessions):
        d.start(f"bench-tp{sessions}-{started}", seed=started)
        started += 1
    t_warm = time.monotonic() + 1.5
    while time.monotonic() < t_warm:
        refill()
        time.sleep(0.01)
    pids = {n: p.pid for n, p in stack.procs.items() if n != "echo"}
    cpu0 = {n: cpu_seconds(pid) for n, pid in pids.items()}
    own0 = time.process_time()
    a0, c0, t0 = d.actions, cpu_seconds(learner), time.perf_counter()
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        refill()
        time.sleep(0.01)
    a1, c1, t1 = d.actions, cpu_seconds(learner), time.perf_counter()
    cpu = {n: (cpu_seconds(pid) - cpu0[n]) / (t1 - t0) for n, pid in pids.items()}
    cpu["bench"] = (time.process_time() - own0) / (t1 - t0)
    for i in range(started):
        d.stop_session(f"bench-tp{sessions}-{i}")
    d.close()
    time.sleep(0.5)
    dec = a1 - a0
    return {"decisions": dec, "seconds": t1 - t0, "per_s": dec / (t1 - t0),
            "learner_cpu_s": c1 - c0, "per_cpu_s": dec / max(1e-9, c1 - c0),
            "sessions_started": started, "cpu": cpu}


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--samples", type=int, default=1000, help="decisions per latency figure")
    p.add_argument("--sessions", type=int, default=None,
                   help="parallel sessions at human pace (default 40; --full-stack 10)")
    p.add_argument("--pace-hz", type=float, default=None,
                   help="advice per second per session at human pace (default 3; --full-stack 1)")
    p.add_argument("--throughput-sessions", type=int, nargs="+", default=[50, 200])
    p.add_argument("--seconds", type=float, default=8.0, help="throughput window")
    p.add_argument("--protocol", default="ex1a")
    p.add_argument("--throughput-protocol", default=None,
                   help="protocol of the throughput sessions (default: --protocol)")
    p.add_argument("--variant", default="lunaa-bcr")
    p.add_argument("--logs", default=None, help="directory for the services' logs")
    p.add_argument("--profile-learner", metavar="FILE", default=None,
                   help="run the learner under cProfile, stats written to FILE at the end")
    p.add_argument("--no-express", action="store_true",
                   help="experiment: the services send decision topics without Zenoh's express "
                        "flag (batched), to see what express costs")
    p.add_argument("--mode", choices=["client", "peer", "peer-services"], default="client",
                   help="Zenoh mode of the services and the bench: client (every message "
                        "through the router, as `lunaa up` runs them and as on a lab network), "
                        "peer (direct loopback links between the processes: an experiment) or "
                        "peer-services (the services peers linked to each other, the bench and "
                        "the echo clients of the router: an experiment); not with --full-stack")
    p.add_argument("--observe-certainty", action="store_true",
                   help="the bench subscribes to certainty to time the stages and the "
                        "certainty's hops (without --full-stack there is no recorder to read "
                        "them from); one more receiver of every certainty, which slows the path")
    p.add_argument("--skip-latency", action="store_true", help="throughput only")
    p.add_argument("--skip-throughput", action="store_true", help="latency only")
    p.add_argument("--camera", action="store_true",
                   help="robot_sim publishes a camera frame after each action (off by default: "
                        "a logic-mode frame costs robot_sim about 9 ms)")
    p.add_argument("--full-stack", action="store_true",
                   help="run the latency figures on `lunaa up` (router, services with the camera "
                        "on, lunaa serve with its recorder; sessions over REST), not on the bare "
                        "services; no throughput runs")
    args = p.parse_args(argv)
    if args.full_stack:  # a lab: ten booths, a participant advising about once a second
        args.skip_throughput = True
    if args.sessions is None:
        args.sessions = 10 if args.full_stack else 40
    if args.pace_hz is None:
        args.pace_hz = 1.0 if args.full_stack else 3.0
    if args.full_stack and args.mode != "client":
        p.error("--mode: --full-stack runs `lunaa up`, whose services are clients of its router")
    if args.samples < 1 or args.sessions < 1 or args.pace_hz <= 0:
        p.error("--samples, --sessions and --pace-hz must be positive")

    import tempfile

    global _marks
    if os.environ.get("LUNAA_BENCH_TRACE_MARKS"):
        _marks = open(TRACE_MARKER, "wb", buffering=0)  # noqa: SIM115 - open for the run

    log_dir = Path(args.logs or tempfile.mkdtemp(prefix="bench-services-"))
    log_dir.mkdir(parents=True, exist_ok=True)
    if args.full_stack:
        print(f"stack: lunaa up (router, learner + robot_sim (logic, camera on) + cue_fusion, "
              f"lunaa serve with its recorder on SQLite) + echo, variant {args.variant}, "
              f"protocol {args.protocol}; logs in {log_dir}")
        stack: Stack = FullStack(args.variant, log_dir, camera=True)
    else:
        print(f"stack: router, learner + robot_sim (logic) + cue_fusion + echo as subprocesses "
              f"in {args.mode} mode, variant {args.variant}, protocol {args.protocol}; logs in "
              f"{log_dir}")
        stack = Stack(args.variant, log_dir, args.camera, args.profile_learner, args.no_express,
                      args.mode)
    # the bench's own start-up objects out of its cyclic collector, as the services' are
    # (services/common/heap.py): a full collection of them (41 ms seen) would be timed as theirs
    freeze_startup_heap()
    try:
        think = 1.0 / args.pace_hz
        if not args.skip_latency:
            bare_pace = bare_round_trip(stack.z, args.samples, args.pace_hz * args.sessions)
            print(fmt("bare zenoh round trip, paced", percentiles(bare_pace)))
            bare = bare_round_trip(stack.z, args.samples, None)
            print(fmt("bare zenoh round trip, back-to-back", percentiles(bare)))
            human = latency_run(stack, args.protocol, args.samples, args.sessions, think, 600,
                                "h", args.observe_certainty)
            print(fmt(f"advice->action, human pace ({args.sessions} x {args.pace_hz:g}/s)",
                      percentiles(human)))
            b2b = latency_run(stack, args.protocol, args.samples, 1, 0.0, 300, "b",
                              args.observe_certainty)
            print(fmt("advice->action, back-to-back (1 session)", percentiles(b2b)))
        runs = [(args.throughput_protocol or args.protocol, n) for n in args.throughput_sessions]
        runs += [(NO_ADVICE, n) for n in args.throughput_sessions]
        if args.skip_throughput:
            runs = []
        for protocol, n in runs:
            r = throughput_run(stack, protocol, n, args.seconds)
            print(f"throughput, {protocol}, {n:>4} sessions: {r['per_s']:8,.0f} decisions/s "
                  f"({r['decisions']:,.0f} in {r['seconds']:.1f} s; learner CPU "
                  f"{r['learner_cpu_s']:.2f} s = {r['per_cpu_s']:,.0f} decisions per learner "
                  f"CPU-second; {r['sessions_started']:.0f} sessions played)")
            print("  CPU use (cores): " + ", ".join(f"{n} {c:.2f}" for n, c in r["cpu"].items())
                  + f"; load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")
    finally:
        stack.close()


if __name__ == "__main__":
    main()
