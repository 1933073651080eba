"""services/launch/supervisor.py on real child processes: restart with backoff, stop on exit
code 2."""

from __future__ import annotations

import signal
import subprocess
import sys
from pathlib import Path

import pytest

from services.common.polling import wait_until
from services.launch.supervisor import USAGE_EXIT, Child, ChildFailed, Supervisor, stop_processes

SLEEPER = "import sys, time\nprint('up', flush=True)\nwhile True: time.sleep(60)\n"


def _py(code: str, *args: str) -> list[str]:
    return [sys.executable, "-c", code, *args]


def test_a_usage_error_stops_everything_with_the_childs_message() -> None:
    bad = Child("bad", _py("import sys\nprint('loading', flush=True)\n"
                           "print('lunaa: error: --thing must be at least 16', file=sys.stderr)\n"
                           f"sys.exit({USAGE_EXIT})\n"))
    other = Child("other", _py(SLEEPER))
    lines: list[str] = []
    sup = Supervisor([other, bad], backoff_s=0.01, report=lines.append)
    with pytest.raises(ChildFailed) as failed:
        sup.run(poll_s=0.02)
    assert failed.value.name == "bad" and failed.value.message == "--thing must be at least 16"
    assert str(failed.value) == "bad: --thing must be at least 16"
    assert bad.exits == [USAGE_EXIT] and bad.restarts == 0  # never restarted
    assert not other.alive() and other.process is not None
    assert any("not restarting" in ln for ln in lines), lines
    assert [ln for ln in lines if ln.startswith("[up] started bad")] == [lines[1]]


def test_a_crash_is_restarted_and_its_output_kept(tmp_path: Path) -> None:
    count = tmp_path / "count"
    code = ("import pathlib, sys, time\n"
            "p = pathlib.Path(sys.argv[1]); n = int(p.read_text()) if p.exists() else 0\n"
            "p.write_text(str(n + 1))\n"
            "print(f'run {n}', flush=True)\n"
            "if n == 0: sys.exit(1)\n"
            "while True: time.sleep(60)\n")
    log = tmp_path / "child.log"
    child = Child("flaky", _py(code, str(count)), log_path=log)
    lines: list[str] = []
    sup = Supervisor([child], backoff_s=0.01, report=lines.append)
    sup.start_all()
    try:
        def restarted() -> bool:
            sup.poll()
            return child.restarts == 1 and child.alive() and "run 1" in child.output()
        wait_until(restarted, 30, "the restart", interval=0.02)
        assert child.exits == [1]
        assert any("exited with code 1" in ln and "restarting" in ln for ln in lines), lines
    finally:
        sup.stop_all()
    assert not child.alive()
    assert log.read_text().splitlines() == ["run 0", "run 1"]


def test_error_message_falls_back_to_the_last_line() -> None:
    child = Child("c", _py("print('first'); print('boom at the end')"))
    child.start()
    assert child.process is not None
    child.process.wait(30)
    assert child.error_message() == "boom at the end"


def test_stop_processes_terms_then_kills_the_one_that_ignores_sigterm() -> None:
    stubborn = ("import signal, time\nsignal.signal(signal.SIGTERM, signal.SIG_IGN)\n"
                "print('up', flush=True)\nwhile True: time.sleep(60)\n")
    procs = [subprocess.Popen(_py(code), stdout=subprocess.PIPE) for code in (SLEEPER, stubborn)]
    done = subprocess.Popen(_py("pass"))
    done.wait()
    for p in procs:  # each is up (the stubborn one ignores SIGTERM from now on)
        assert p.stdout is not None and p.stdout.readline() == b"up\n"
    stop_processes([*procs, done], timeout_s=0.5)
    assert [p.returncode for p in procs] == [-signal.SIGTERM, -signal.SIGKILL]
    assert done.returncode == 0
    for p in procs:
        assert p.stdout is not None
        p.stdout.close()
