"""Integration fixtures: a real Zenoh router on loopback, service processes, recorder, advisor."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from services.common import bus
from services.common.keys import Topic, build_key, liveliness_wildcard, session_wildcard
from services.common.messages import Advice, AdviceRequest, Control, Message, State
from services.common.polling import wait_until
from services.common.settings import ZenohSettings
from services.launch.children import service_argv
from tests.integration.netns import Hosts, cannot_make_namespaces

ROOT = Path(__file__).resolve().parents[2]


class ServiceProc:
    """One `lunaa service <name>` subprocess; its stderr goes to a file the test can read."""

    def __init__(self, name: str, argv: list[str], log_path: Path,
                 env: dict[str, str] | None = None) -> None:
        self.name = name
        self.argv = argv
        self.log_path = log_path
        self.env = env
        self.proc: subprocess.Popen[bytes] | None = None
        self.start()

    def start(self) -> None:
        env = {**os.environ, "PYTHONUNBUFFERED": "1", **(self.env or {})}
        with open(self.log_path, "ab") as log:
            self.proc = subprocess.Popen(self.argv, stdout=log, stderr=subprocess.STDOUT,
                                         cwd=ROOT, env=env)

    @property
    def pid(self) -> int:
        assert self.proc is not None
        return self.proc.pid

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def log(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""

    def kill(self) -> None:
        """SIGKILL: no cleanup, the way a crash ends a process."""
        if self.alive():
            assert self.proc is not None
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait(10)

    def stop(self, timeout: float = 10.0) -> int | None:
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        return self.proc.returncode


class Recorder:
    """Every valid message of one session (and the rejects of this listener), in arrival order."""

    def __init__(self, z: zenoh.Session, session_id: str) -> None:
        self.session_id = session_id
        self.messages: list[Message] = []
        self._cond = threading.Condition()
        self.rejects = bus.RejectCounter("test-recorder")
        self._sub = bus.subscribe(z, session_wildcard(session_id), self._on, self.rejects)

    def _on(self, _key: Any, msg: Message) -> None:
        with self._cond:
            self.messages.append(msg)
            self._cond.notify_all()

    def of(self, topic: Topic | str) -> list[Any]:
        with self._cond:
            return [m for m in self.messages if m.topic == topic]

    def wait(self, pred: Callable[[Recorder], Any], timeout: float = 10.0,
             what: str = "messages") -> Any:
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                value = pred(self)
                if value:
                    return value
                left = deadline - time.monotonic()
                if left <= 0:
                    topics = [m.topic.value for m in self.messages[-12:]]
                    raise AssertionError(f"timed out after {timeout} s waiting for {what}; "
                                         f"last topics {topics}")
                self._cond.wait(min(left, 0.1))

    def close(self) -> None:
        self._sub.undeclare()


Policy = Callable[[State, AdviceRequest], tuple[int, float] | None]
"""(state, request) -> (advised action, response_time_ms), or None to stay silent."""


class Advisor:
    """A scripted human on the tablet: answers each ``advice_request`` of one session."""

    def __init__(self, z: zenoh.Session, session_id: str, policy: Policy) -> None:
        self.z = z
        self.session_id = session_id
        self.policy = policy
        self.states: dict[tuple[int, int], State] = {}
        self.given: list[tuple[State, AdviceRequest, Advice]] = []
        self.rejects = bus.RejectCounter("test-advisor")
        self._lock = threading.Condition()
        self._subs = [
            bus.subscribe(z, build_key(session_id, Topic.STATE), self._on_state, self.rejects),
            bus.subscribe(z, build_key(session_id, Topic.ADVICE_REQUEST), self._on_request,
                          self.rejects),
        ]

    def _on_state(self, _key: Any, msg: Message) -> None:
        assert isinstance(msg, State)
        with self._lock:
            self.states[(msg.episode, msg.step)] = msg
            self._lock.notify_all()

    def _on_request(self, _key: Any, req: Message) -> None:
        assert isinstance(req, AdviceRequest)
        # The state message normally arrives first (robot_sim -> learner -> request).
        with self._lock:
            self._lock.wait_for(lambda: (req.episode, req.step) in self.states, 2.0)
            state = self.states.get((req.episode, req.step))
        assert state is not None, f"no state for request {req.request_id}"
        choice = self.policy(state, req)
        if choice is None:
            return
        action, rt_ms = choice
        advice = Advice(session_id=self.session_id, request_id=req.request_id, action=action,
                        response_time_ms=rt_ms, advisor="scripted")
        with self._lock:
            self.given.append((state, req, advice))
        bus.send(self.z, advice)

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()


class Lab:
    """Router endpoint, client sessions and service subprocesses of one test; all cleaned up."""

    def __init__(self, endpoint: str, tmp_path: Path) -> None:
        self.endpoint = endpoint
        self.tmp_path = tmp_path
        self.procs: list[ServiceProc] = []
        self.sessions: list[zenoh.Session] = []
        self.closers: list[Callable[[], None]] = []
        self.env: dict[str, str] = {}

    def client(self) -> zenoh.Session:
        z = bus.open_session(ZenohSettings(mode="client", connect=[self.endpoint]))
        self.sessions.append(z)
        return z

    def service(self, name: str, *args: str, env: dict[str, str] | None = None) -> ServiceProc:
        argv = [*service_argv(name, self.endpoint), *args]
        n = sum(1 for p in self.procs if p.name == name)
        p = ServiceProc(name, argv, self.tmp_path / f"{name}-{n}.log", {**self.env, **(env or {})})
        self.procs.append(p)
        return p

    def router_process(self) -> ServiceProc:
        """A router in its own process (killable, restartable on the same port)."""
        argv = [sys.executable, "-m", "services.cli", "router", "--listen", self.endpoint]
        p = ServiceProc("router", argv,
                        self.tmp_path / f"router-{len(self.procs)}.log")
        self.procs.append(p)
        wait_until(lambda: "ready" in p.log() or not p.alive(), 20, what="router ready")
        assert p.alive(), p.log()
        return p

    def recorder(self, z: zenoh.Session, session_id: str) -> Recorder:
        r = Recorder(z, session_id)
        self.closers.append(r.close)
        return r

    def advisor(self, z: zenoh.Session, session_id: str, policy: Policy) -> Advisor:
        a = Advisor(z, session_id, policy)
        self.closers.append(a.close)
        return a

    def alive(self, z: zenoh.Session, service: str | None = None) -> list[str]:
        return bus.alive(z, liveliness_wildcard(service), 1.0)

    def wait_alive(self, z: zenoh.Session, *services: str, timeout: float = 30.0) -> None:
        for s in services:
            wait_until(lambda s=s: self.alive(z, s), timeout, f"{s} liveliness token",
                       interval=0.1)

    def control(self, z: zenoh.Session, session_id: str, command: str, **fields: Any) -> None:
        bus.send(z, Control(session_id=session_id, command=command, **fields))

    def close(self) -> None:
        for c in reversed(self.closers):
            with contextlib.suppress(Exception):  # best-effort teardown
                c()
        for p in reversed(self.procs):
            p.stop(5)
        for z in self.sessions:
            z.close()


@pytest.fixture
def endpoint() -> str:
    return bus.free_tcp_endpoint()


@pytest.fixture
def router(endpoint: str) -> Iterator[zenoh.Session]:
    """An embedded router (the Python binding in router mode) in the test process."""
    r = bus.open_router(endpoint)
    yield r
    r.close()


@pytest.fixture
def lab(endpoint: str, tmp_path: Path) -> Iterator[Lab]:
    lab = Lab(endpoint, tmp_path)
    yield lab
    lab.close()


@pytest.fixture()
def hosts(tmp_path: Path) -> Iterator[Hosts]:
    """The namespaces of tests/integration/netns.py, made (or the test skipped with the reason
    they cannot be) and torn down."""
    reason = cannot_make_namespaces()
    if reason is not None:
        pytest.skip(reason)
    h = Hosts(tmp_path)
    try:
        h.build()
        yield h
    finally:
        h.close()
