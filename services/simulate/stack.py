"""The real stack for simulations: embedded Zenoh router, services and ``lunaa serve`` children."""

from __future__ import annotations

import contextlib
import json
import os
import secrets
import signal
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
from collections.abc import Callable
from pathlib import Path
from typing import Any

from services.common.polling import free_port, wait_until

SERVICES = ("learner", "robot_sim", "cue_fusion")
START_TIMEOUT_S = 60.0


class StackError(RuntimeError):
    """The stack did not come up (a child died or a timeout passed); the message says which."""


def _wait(pred: Callable[[], Any], timeout: float, what: str, interval: float = 0.1) -> Any:
    return wait_until(pred, timeout, what, interval=interval, error=StackError)


class Api:
    """Experimenter REST client (Bearer token) of a study server; stdlib only."""

    def __init__(self, base_url: str, token: str, timeout_s: float = 15.0) -> None:
        self.base = base_url.rstrip("/")
        self.token = token
        self.timeout_s = timeout_s

    def call(self, method: str, path: str, body: dict[str, Any] | None = None) -> Any:
        data = None if body is None else json.dumps(body).encode()
        req = urllib.request.Request(f"{self.base}{path}", data=data, method=method, headers={
            "Authorization": f"Bearer {self.token}", "Content-Type": "application/json"})
        try:
            with urllib.request.urlopen(req, timeout=self.timeout_s) as r:
                text = r.read().decode()
        except urllib.error.HTTPError as err:
            detail = err.read().decode(errors="replace")[:300]
            raise RuntimeError(f"{method} {path}: HTTP {err.code}: {detail}") from None
        return json.loads(text) if text else None

    def healthy(self) -> bool:
        try:
            with urllib.request.urlopen(f"{self.base}/healthz", timeout=1) as r:
                return bool(r.status == 200)
        except OSError:
            return False


#: Runs a child with PR_SET_PDEATHSIG = SIGTERM (Linux), then execs it: a killed ``lunaa simulate``
#: leaves no services behind. (A preexec_fn is unsafe once the router's threads run.)
_ORPHAN_GUARD = (
    "import ctypes, os, signal, sys\n"
    "try:\n"
    "    ctypes.CDLL('libc.so.6', use_errno=True).prctl(1, signal.SIGTERM)\n"
    "except (OSError, AttributeError):\n"
    "    pass\n"
    "if os.getppid() == int(sys.argv[1]):\n"
    "    os.execv(sys.argv[2], sys.argv[2:])\n"
)


class Child:
    """A subprocess with its output in a log file; SIGTERM, then SIGKILL, on stop."""

    def __init__(self, name: str, argv: list[str], log_path: Path, env: dict[str, str]) -> None:
        self.name = name
        self.log_path = log_path
        with open(log_path, "ab") as out:
            if sys.platform == "linux":
                argv = [sys.executable, "-c", _ORPHAN_GUARD, str(os.getpid()), *argv]
            self.proc = subprocess.Popen(argv, stdout=out, stderr=subprocess.STDOUT,
                                         env={**os.environ, "PYTHONUNBUFFERED": "1", **env})

    def alive(self) -> bool:
        return self.proc.poll() is None

    def log(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""

    def stop(self, timeout: float = 10.0) -> None:
        if self.proc.poll() is not None:
            return
        self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(5)


class OwnStack:
    """Router (in this process), learner, robot_sim ``--sim logic``, cue_fusion and the server.

    The services run as ``lunaa service <name> --mode client --connect <router>`` children and
    the server as ``lunaa serve --db <db>``, exactly as ``lunaa up`` starts them; logs go to
    ``log_dir`` (a temporary directory by default, named in errors).
    """

    def __init__(self, db: str, *, camera: bool = False, log_dir: str | None = None,
                 sim: str = "logic") -> None:
        from services.common import bus

        self.log_dir = Path(log_dir or tempfile.mkdtemp(prefix="lunaa-simulate-"))
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.endpoint = bus.free_tcp_endpoint()
        self.port = free_port()
        self.token = secrets.token_urlsafe(24)
        self.children: list[Child] = []
        self.router = bus.open_router(self.endpoint)
        env = {"LUNAA_EXPERIMENTER_TOKEN": self.token,
               "LUNAA__ROBOT_SIM__CAMERA": "true" if camera else "false"}
        cli = [sys.executable, "-m", "services.cli"]
        try:
            for name in SERVICES:
                extra = ["--sim", sim] if name == "robot_sim" else []
                self._spawn(name, [*cli, "service", name, "--mode", "client", "--connect",
                                   self.endpoint, *extra], env)
            self.server = self._spawn("serve", [
                *cli, "serve", "--db", db, "--host", "127.0.0.1", "--port", str(self.port),
                "--mode", "client", "--connect", self.endpoint, "--log-level", "warning"], env)
            self.api = Api(f"http://127.0.0.1:{self.port}", self.token)
            _wait(self._ready, START_TIMEOUT_S, "the study server and services")
        except BaseException:
            self.close()
            raise

    def _spawn(self, name: str, argv: list[str], env: dict[str, str]) -> Child:
        c = Child(name, argv, self.log_dir / f"{name}.log", env)
        self.children.append(c)
        return c

    def _ready(self) -> bool:
        for c in self.children:
            if not c.alive():
                raise StackError(f"{c.name} exited ({c.proc.returncode}); log "
                                 f"{c.log_path}:\n{c.log()[-1500:]}")
        learner = self.children[0]
        return "cue_fusion available" in learner.log() and self.api.healthy()

    @property
    def base_url(self) -> str:
        return self.api.base

    def close(self) -> None:
        for c in reversed(self.children):
            with contextlib.suppress(Exception):
                c.stop()
        time.sleep(0.1)
        with contextlib.suppress(Exception):
            self.router.close()
