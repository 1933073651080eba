"""Child processes of ``lunaa up`` and ``lunaa simulate``: started, watched, restarted, stopped.

One :class:`Child` per service, with its output forwarded line by line (to our stderr or a log
file) and the last lines kept for error messages; one :class:`Supervisor` that restarts a
crashed child with backoff, and stops everything when a child exits with a usage or
configuration error (exit code 2): restarting it would only print the same error again.
"""

from __future__ import annotations

import collections
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import IO

log = logging.getLogger("lunaa.up")

#: Exit code of ``lunaa`` for a usage or configuration error (``services.cli.main``).
USAGE_EXIT = 2
ERROR_PREFIX = "lunaa: error: "

#: Runs a child with PR_SET_PDEATHSIG = SIGTERM (Linux), then execs it (same pid): a killed
#: ``lunaa up`` / ``lunaa simulate`` leaves no services behind. (A preexec_fn is unsafe once
#: the router's threads run.)
_ORPHAN_GUARD = (
    "import ctypes, os, signal, sys\n"
    "try:\n"
    "    ctypes.CDLL('libc.so.6', use_errno=True).prctl(1, signal.SIGTERM)\n"
    "except (OSError, AttributeError):\n"
    "    pass\n"
    "if os.getppid() == int(sys.argv[1]):\n"
    "    os.execv(sys.argv[2], sys.argv[2:])\n"
)


def stop_processes(procs: Iterable[subprocess.Popen[bytes]], timeout_s: float = 10.0) -> None:
    """SIGTERM every process still running, then SIGKILL whichever has not exited after
    ``timeout_s`` (for plain ``Popen`` children: tests and benches; the stack uses
    :meth:`Supervisor.stop_all`)."""
    procs = list(procs)
    for p in procs:
        if p.poll() is None:
            p.terminate()
    deadline = time.monotonic() + timeout_s
    for p in procs:
        try:
            p.wait(max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


class ChildFailed(RuntimeError):
    """A child exited with a usage or configuration error; the message is the child's own."""

    def __init__(self, name: str, message: str) -> None:
        super().__init__(f"{name}: {message}")
        self.name = name
        self.message = message


class Child:
    """A service process: its command line, its output and its restart history.

    Output (stdout and stderr together) goes to ``log_path`` when given, else to our stderr,
    each line prefixed by nothing (the services put their name in their log format)."""

    def __init__(self, name: str, argv: list[str], *, env: dict[str, str] | None = None,
                 log_path: Path | None = None, tail_lines: int = 40) -> None:
        self.name = name
        self.argv = argv
        self.env = dict(env or {})
        self.log_path = log_path
        self.process: subprocess.Popen[bytes] | None = None
        self.restarts = 0
        self.started_at = 0.0
        self.next_start = 0.0
        self.exits: list[int] = []
        self.tail: collections.deque[str] = collections.deque(maxlen=tail_lines)
        self._reader: threading.Thread | None = None

    def start(self) -> None:
        argv = self.argv
        if sys.platform == "linux":
            argv = [sys.executable, "-c", _ORPHAN_GUARD, str(os.getpid()), *argv]
        self.tail.clear()
        # Its own process group: a terminal's Ctrl-C (SIGINT to the foreground group) reaches
        # only the supervising command, which stops the children in order (``lunaa simulate``
        # first stops its sessions on the server); PR_SET_PDEATHSIG still ends it with us.
        self.process = subprocess.Popen(
            argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
            env={**os.environ, "PYTHONUNBUFFERED": "1", **self.env}, process_group=0)
        self.started_at = time.monotonic()
        assert self.process.stdout is not None
        self._reader = threading.Thread(target=self._forward, args=(self.process.stdout,),
                                        name=f"out-{self.name}", daemon=True)
        self._reader.start()

    def _forward(self, pipe: IO[bytes]) -> None:
        sink = open(self.log_path, "ab") if self.log_path else None  # noqa: SIM115
        out = sink or sys.stderr.buffer
        try:
            for line in pipe:
                self.tail.append(line.decode(errors="replace").rstrip())
                out.write(line)
                out.flush()
        finally:
            pipe.close()
            if sink is not None:
                sink.close()

    @property
    def pid(self) -> int | None:
        return self.process.pid if self.process else None

    def alive(self) -> bool:
        return self.process is not None and self.process.poll() is None

    def output(self) -> str:
        """The last lines the child wrote (all of them once it has exited)."""
        if self._reader is not None and not self.alive():
            self._reader.join(5)
        return "\n".join(self.tail)

    def error_message(self) -> str:
        """The child's own one-line error (``lunaa: error: ...``), else its last line."""
        lines = [ln for ln in self.output().splitlines() if ln.strip()]
        for line in reversed(lines):
            if line.startswith(ERROR_PREFIX):
                return line[len(ERROR_PREFIX):]
        return lines[-1] if lines else "(no output)"

    def terminate(self) -> None:
        """SIGTERM, once (a second one makes uvicorn skip its graceful shutdown)."""
        if self.alive():
            assert self.process is not None
            self.process.send_signal(signal.SIGTERM)

    def reap(self, timeout_s: float) -> None:
        """Wait for the exit, SIGKILL after ``timeout_s``."""
        if self.process is None:
            return
        try:
            self.process.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()

    def stop(self, timeout_s: float = 5.0) -> None:
        """SIGTERM, then SIGKILL after ``timeout_s``."""
        self.terminate()
        self.reap(timeout_s)


class Supervisor:
    """Starts every child, restarts a crashed one with exponential backoff, stops all cleanly.

    Restart delay doubles from ``backoff_s`` up to ``max_backoff_s`` while a child keeps dying
    within ``stable_s`` of its start, and resets once it has run that long. A child that exits
    with code 2 (usage or configuration error) is not restarted: :meth:`run` stops the others
    and raises :class:`ChildFailed` with the child's message.
    """

    def __init__(self, children: Sequence[Child], *, backoff_s: float = 0.5,
                 max_backoff_s: float = 10.0, stable_s: float = 10.0,
                 report: Callable[[str], None] | None = None) -> None:
        self.children = list(children)
        self.backoff_s = backoff_s
        self.max_backoff_s = max_backoff_s
        self.stable_s = stable_s
        self.report = report or (lambda msg: print(msg, file=sys.stderr, flush=True))
        self.failed: ChildFailed | None = None
        self._stopping = False

    def _start(self, child: Child) -> None:
        child.start()
        self.report(f"[up] started {child.name} (pid {child.pid})")

    def start_all(self) -> None:
        for child in self.children:
            self._start(child)

    def dead(self) -> list[Child]:
        """Children that have exited (and not been restarted yet)."""
        return [c for c in self.children if c.process is not None and not c.alive()]

    def poll(self) -> None:
        """Check every child once: report deaths, restart those whose backoff has passed."""
        now = time.monotonic()
        for child in self.children:
            proc = child.process
            if proc is not None and proc.poll() is not None:
                code = proc.returncode
                child.exits.append(code)
                child.process = None
                ran = now - child.started_at
                if code == USAGE_EXIT:
                    self.failed = ChildFailed(child.name, child.error_message())
                    self.report(f"[up] {child.name} exited with code {code} (a usage or "
                                f"configuration error) after {ran:.1f} s; not restarting it")
                    self._stopping = True
                    return
                if ran >= self.stable_s:
                    child.restarts = 0
                delay = min(self.max_backoff_s, self.backoff_s * 2 ** child.restarts)
                child.restarts += 1
                child.next_start = now + delay
                self.report(f"[up] {child.name} exited with code {code} after {ran:.1f} s; "
                            f"restarting in {delay:.1f} s (restart #{child.restarts})")
            if child.process is None and not self._stopping and now >= child.next_start:
                self._start(child)

    def run(self, poll_s: float = 0.2, *, ready: Callable[[], bool] | None = None,
            on_ready: Callable[[], None] | None = None) -> None:
        """Supervise until SIGINT/SIGTERM (or a child's usage error), then stop every child.

        ``ready`` is asked at each poll until it first answers True; then ``on_ready`` runs."""
        def _stop(signum: int, _frame: object) -> None:
            self._stopping = True
        old = {s: signal.signal(s, _stop) for s in (signal.SIGINT, signal.SIGTERM)}
        announced = ready is None
        try:
            self.start_all()
            while not self._stopping:
                self.poll()
                if not announced and not self._stopping and ready is not None and ready():
                    announced = True
                    if on_ready is not None:
                        on_ready()
                time.sleep(poll_s)
        finally:
            self.stop_all()
            for s, h in old.items():
                signal.signal(s, h)
        if self.failed is not None:
            raise self.failed

    def stop_all(self, timeout_s: float = 5.0) -> None:
        """SIGTERM every child, then SIGKILL whichever has not exited after ``timeout_s``."""
        self._stopping = True
        live = [c for c in self.children if c.alive()]
        for child in live:
            child.terminate()
        deadline = time.monotonic() + timeout_s
        for child in live:
            child.reap(max(0.0, deadline - time.monotonic()))
            self.report(f"[up] stopped {child.name}")
