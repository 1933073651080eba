"""Process supervisor of ``lunaa up``: one child process per service, restarted when it dies."""

from __future__ import annotations

import logging
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

log = logging.getLogger("lunaa.up")


@dataclass
class Child:
    """A supervised service: its command line, its process and its restart history."""

    name: str
    argv: list[str]
    process: subprocess.Popen[bytes] | None = None
    restarts: int = 0
    started_at: float = 0.0
    next_start: float = 0.0
    exits: list[int] = field(default_factory=list)


class Supervisor:
    """Starts every child, restarts a crashed one with exponential backoff, stops all cleanly.

    Restart delay doubles from ``backoff_s`` up to ``max_backoff_s`` while a child keeps dying
    within ``stable_s`` of its start, and resets once it has run that long.
    """

    def __init__(self, children: Sequence[Child], *, backoff_s: float = 0.5,
                 max_backoff_s: float = 10.0, stable_s: float = 10.0,
                 report: Callable[[str], None] | None = None) -> None:
        self.children = list(children)
        self.backoff_s = backoff_s
        self.max_backoff_s = max_backoff_s
        self.stable_s = stable_s
        self.report = report or (lambda msg: print(msg, file=sys.stderr, flush=True))
        self._stopping = False

    def _start(self, child: Child) -> None:
        child.process = subprocess.Popen(child.argv)
        child.started_at = time.monotonic()
        self.report(f"[up] started {child.name} (pid {child.process.pid})")

    def start_all(self) -> None:
        for child in self.children:
            self._start(child)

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
                if ran >= self.stable_s:
                    child.restarts = 0
                delay = min(self.max_backoff_s, self.backoff_s * 2 ** child.restarts)
                child.restarts += 1
                child.next_start = now + delay
                self.report(f"[up] {child.name} exited with code {code} after {ran:.1f} s; "
                            f"restarting in {delay:.1f} s (restart #{child.restarts})")
            if child.process is None and not self._stopping and now >= child.next_start:
                self._start(child)

    def run(self, poll_s: float = 0.2) -> None:
        """Supervise until SIGINT/SIGTERM, then stop every child."""
        def _stop(signum: int, _frame: object) -> None:
            self._stopping = True
        old = {s: signal.signal(s, _stop) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            self.start_all()
            while not self._stopping:
                self.poll()
                time.sleep(poll_s)
        finally:
            self.stop_all()
            for s, h in old.items():
                signal.signal(s, h)

    def stop_all(self, timeout_s: float = 5.0) -> None:
        """SIGTERM every child, then SIGKILL whichever has not exited after ``timeout_s``."""
        self._stopping = True
        live = [c for c in self.children if c.process and c.process.poll() is None]
        for child in live:
            assert child.process is not None
            child.process.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + timeout_s
        for child in live:
            assert child.process is not None
            try:
                child.process.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                child.process.kill()
                child.process.wait()
            self.report(f"[up] stopped {child.name}")
