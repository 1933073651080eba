"""Where a decision's time goes, by the kernel's scheduler: bench_services.py under ftrace.

    sudo .venv/bin/python bench/sched_windows.py                       # --full-stack --samples 400
    sudo .venv/bin/python bench/sched_windows.py -- --skip-throughput --samples 1000

Records the scheduler's ``sched_switch`` and ``sched_wakeup`` events (tracefs,
``/sys/kernel/tracing``: root) while ``bench/bench_services.py`` runs with the arguments after
``--`` and writes a trace mark at each advice put and at its action's receipt. Each advised
decision is then one window, from the put to the receipt, and per latency run (human pace,
back-to-back) it prints:

- the windows' p50 (the trace's own clock; the tracing itself adds a little);
- on-CPU time inside the window, per process and thread name (mean per decision): which
  thread does how much of the path, and how much slower it runs at human pace than back to back
  (the same code with cold caches);
- time in which some thread of any process was runnable but not running while a CPU was idle,
  split into *waking* (its CPU was idle: the wake-up of a halted vCPU) and *packed* (it waited
  behind another thread on a busy CPU while the other CPU idled: where the scheduler placed it).

Only the tracing settings it changes are restored afterwards; the bench's own lines are passed
through. Method and figures: docs/PERFORMANCE.md, appendix "Advice -> action by the scheduler".
"""

from __future__ import annotations

import argparse
import os
import re
import statistics
import subprocess
import sys
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

TRACING = Path("/sys/kernel/tracing")
BENCH = Path(__file__).resolve().parent / "bench_services.py"
LINE = re.compile(r"^\s*(.+?)-(\d+)\s+\(\s*([\d-]+)\)\s+\[(\d+)\]\s+\S+\s+([\d.]+): (\w+): (.*)$")
SWITCH = re.compile(r"prev_pid=(\d+) .*prev_state=(\S+) ==> next_comm=.* next_pid=(\d+)")
WAKEUP = re.compile(r"pid=(\d+) .*target_cpu=(\d+)")
PREV_COMM = re.compile(r"prev_comm=(.*) prev_pid=")


@dataclass
class Window:
    start: float
    on_cpu: defaultdict[tuple[str, str], float] = field(
        default_factory=lambda: defaultdict(float))
    waking: float = 0.0
    packed: float = 0.0
    end: float | None = None


@dataclass
class Run:
    tag: str
    names: dict[int, str]
    windows: dict[str, Window] = field(default_factory=dict)


def parse(lines: list[str]) -> list[Run]:
    """The trace's windows, per latency run (``RUN`` mark)."""
    runs: list[Run] = []
    tgid: dict[int, int] = {}
    running: dict[int, int] = {}  # cpu -> pid (0: idle)
    since: dict[int, float] = {}  # cpu -> when its current thread was switched in
    comm: dict[int, str] = {}
    waiting: dict[int, int] = {}  # runnable, not running: pid -> its cpu
    open_w: dict[str, Window] = {}
    last = None
    for raw in lines:
        m = LINE.match(raw)
        if m is None:
            continue
        pid, t, cpu, kind, rest = int(m.group(2)), float(m.group(5)), int(m.group(4)), \
            m.group(6), m.group(7)
        if m.group(3).strip("-"):
            tgid[pid] = int(m.group(3))
        if open_w and last is not None and waiting and 0 in running.values():
            dt = t - last
            waking = any(running.get(c, 0) == 0 for c in waiting.values())
            for w in open_w.values():
                if waking:
                    w.waking += dt
                else:
                    w.packed += dt
        last = t
        if kind == "sched_switch":
            g = SWITCH.search(rest)
            if g is None:
                continue
            prev, state, nxt = int(g.group(1)), g.group(2), int(g.group(3))
            pc = PREV_COMM.search(rest)
            if pc is not None:
                comm[prev] = pc.group(1)
            if prev and runs:
                names = runs[-1].names
                key = (names.get(tgid.get(prev, -1), "other"), _thread(comm.get(prev, "?")))
                for w in open_w.values():
                    w.on_cpu[key] += t - max(since.get(cpu, t), w.start)
            if prev and state.startswith("R"):
                waiting[prev] = cpu  # preempted: runnable on this cpu
            waiting.pop(nxt, None)
            running[cpu], since[cpu] = nxt, t
        elif kind == "sched_wakeup":
            g = WAKEUP.search(rest)
            if g is not None and int(g.group(1)) not in running.values():
                waiting[int(g.group(1))] = int(g.group(2))
        elif kind == "tracing_mark_write":
            words = rest.split()
            if words and words[0] == "RUN":
                names = {int(v): k for k, v in (w.split("=", 1) for w in words[2:])}
                runs.append(Run(words[1], names))
                open_w.clear()
            elif len(words) == 2 and words[0] == "PUT" and runs:
                open_w[words[1]] = runs[-1].windows[words[1]] = Window(t)
            elif len(words) == 2 and words[0] == "ACT" and words[1] in open_w:
                done = open_w.pop(words[1])
                for c, p in running.items():  # the running threads' time up to now counts too
                    if p and runs:
                        key = (runs[-1].names.get(tgid.get(p, -1), "other"),
                               _thread(comm.get(p, "?")))
                        done.on_cpu[key] += t - max(since.get(c, t), done.start)
                done.end = t
    return runs


def _thread(name: str) -> str:
    """A thread's name without its number (Zenoh's ``rx-0``, ``rx-1`` are one pool)."""
    return re.sub(r"-\d+$", "", name)


def report(run: Run, top: int) -> None:
    done = [w for w in run.windows.values() if w.end is not None]
    if not done:
        print(f"run {run.tag}: no complete window")
        return
    n = len(done)
    total = [(w.end - w.start) * 1e3 for w in done if w.end is not None]
    label = {"h": "human pace", "b": "back-to-back"}.get(run.tag, run.tag)
    print(f"{label}: {n} decisions, window p50 {statistics.median(total):.3f} ms, mean "
          f"{statistics.mean(total):.3f} ms (traced)")
    on: defaultdict[tuple[str, str], float] = defaultdict(float)
    for w in done:
        for key, v in w.on_cpu.items():
            on[key] += v
    by_proc: dict[str, float] = defaultdict(float)
    for (proc, _), v in on.items():
        by_proc[proc] += v
    print("  on-CPU per decision, by process: " + "  ".join(
        f"{p} {v / n * 1e3:.3f}" for p, v in sorted(by_proc.items(), key=lambda x: -x[1]))
        + " ms")
    print("  on-CPU per decision, top threads: " + "  ".join(
        f"{p}/{t} {v / n * 1e3:.3f}" for (p, t), v in sorted(on.items(), key=lambda x: -x[1])[:top])
        + " ms")
    waking = statistics.mean(w.waking for w in done) * 1e3
    packed = statistics.mean(w.packed for w in done) * 1e3
    print(f"  runnable while a CPU idled, per decision: waking {waking:.3f} ms  packed "
          f"{packed:.3f} ms")


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    ours, bench_args = (argv[:argv.index("--")], argv[argv.index("--") + 1:]) \
        if "--" in argv else (argv, ["--full-stack", "--samples", "400"])
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--buffer-kb", type=int, default=65536, help="trace buffer per CPU")
    p.add_argument("--top", type=int, default=10, help="threads listed per run")
    p.add_argument("--keep", metavar="FILE", help="also write the raw trace here")
    args = p.parse_args(ours)
    if not (TRACING / "trace_marker").exists() or not os.access(TRACING / "trace", os.W_OK):
        p.error(f"needs tracefs at {TRACING}, writable (root)")
    saved = {f: (TRACING / f).read_text() for f in ("buffer_size_kb", "options/record-tgid",
                                                     "set_event")}
    try:
        (TRACING / "tracing_on").write_text("0")
        (TRACING / "buffer_size_kb").write_text(str(args.buffer_kb))
        (TRACING / "options/record-tgid").write_text("1")
        (TRACING / "set_event").write_text("sched:sched_switch sched:sched_wakeup")
        (TRACING / "trace").write_text("")
        (TRACING / "tracing_on").write_text("1")
        env = {**os.environ, "LUNAA_BENCH_TRACE_MARKS": "1"}
        subprocess.run([sys.executable, str(BENCH), *bench_args], env=env, check=True)
        (TRACING / "tracing_on").write_text("0")
        text = (TRACING / "trace").read_text()
    finally:
        (TRACING / "tracing_on").write_text("0")
        (TRACING / "set_event").write_text(" ".join(saved["set_event"].split()) or "")
        (TRACING / "options/record-tgid").write_text(saved["options/record-tgid"].strip())
        (TRACING / "buffer_size_kb").write_text(saved["buffer_size_kb"].split()[0])
        (TRACING / "trace").write_text("")
    if args.keep:
        Path(args.keep).write_text(text)
    lines = text.splitlines()
    if any("LOST" in line for line in lines[:50]) or "lost events" in text[:100_000]:
        print("warning: the trace lost events (raise --buffer-kb)")
    for run in parse(lines):
        report(run, args.top)


if __name__ == "__main__":
    main()
