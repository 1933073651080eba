"""Waiting for a condition and finding a free port: shared by the CLI jobs, tests and benches."""

from __future__ import annotations

import socket
import time
from collections.abc import Callable
from typing import Any


def wait_until(pred: Callable[[], Any], timeout: float = 10.0, what: str = "condition", *,
               interval: float = 0.02, error: type[Exception] = AssertionError) -> Any:
    """Poll ``pred`` until it returns something truthy and return that; raise ``error``
    naming ``what`` after ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while True:
        value = pred()
        if value:
            return value
        if time.monotonic() > deadline:
            raise error(f"timed out after {timeout:g} s waiting for {what}")
        time.sleep(interval)


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])
