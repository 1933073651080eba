"""Durable ingest rate of the recorder: Zenoh puts (another process) -> committed events/s."""

from __future__ import annotations

import argparse
import multiprocessing as mp
import shutil
import statistics
import sys
import tempfile
import threading
import time
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

import zenoh

from services.common import bus
from services.common.keys import build_key, topic_wildcard
from services.common.messages import Ack, Transition, decode_sample, encode
from services.common.outbox import stamp
from services.common.settings import ZenohSettings
from storage import repo
from storage.db import init_db, session_factory
from storage.recorder import Recorder

PRODUCER = "bench.publisher.00000000"


def client(ep: str) -> zenoh.Session:
    return bus.open_session(ZenohSettings(mode="client", connect=[ep], multicast_scouting=False))


def publish(ep: str, sids: list[str], per: int, rate: float | None, conn: Connection,
            stamped: bool = False) -> None:
    """Child process: put ``per`` Transition events on each session's key, round robin; with
    ``stamped`` each carries a producer stamp (services/common/outbox.py) and the child counts
    the recorder's acks of them, reporting when the last one came."""
    acked = 0
    last_ack = [0.0]
    lock = threading.Lock()

    def on_ack(sample: zenoh.Sample) -> None:
        nonlocal acked
        ack = decode_sample(str(sample.key_expr), sample.payload)[1]
        if isinstance(ack, Ack) and ack.producer == PRODUCER:
            with lock:
                acked += len(ack.seqs)
                last_ack[0] = time.time()

    with client(ep) as z:
        sub = z.declare_subscriber(topic_wildcard("ack"), on_ack) if stamped else None
        pubs = [bus.declare_publisher(z, build_key(sid, "transition")) for sid in sids]
        deadline = time.monotonic() + 10
        while not all(p.matching_status.matching for p in pubs):
            if time.monotonic() > deadline:
                conn.send(("error", "the recorder's subscription never reached the publisher"))
                return
            time.sleep(0.01)
        conn.send(("ready", None))
        conn.recv()  # go
        gap = 0.0 if rate is None else 1.0 / rate
        t0 = time.time()
        n = 0
        for k in range(per):
            for sid, pub in zip(sids, pubs, strict=True):
                # Made at put time: its timestamp_ms gives the put -> acknowledgement latency.
                msg = encode(Transition(session_id=sid, episode=k // 100, step=k % 100,
                                        state_id=k % 7, action=k % 4, reward=-1.0,
                                        next_state_id=(k + 1) % 7, done=False))
                if stamped:
                    pub.put(msg, attachment=stamp(PRODUCER, n + 1))
                else:
                    pub.put(msg)
                n += 1
                if gap:
                    target = t0 + n * gap
                    while (left := target - time.time()) > 0:
                        time.sleep(min(0.001, left))
        conn.send(("sent", (t0, time.time())))
        if sub is not None:
            deadline = time.monotonic() + 120
            while acked < n and time.monotonic() < deadline:
                time.sleep(0.01)
            conn.send(("acked", (acked, last_ack[0])))
        # Keep the session open until everything is committed: closing a Zenoh session drops
        # what is still queued for sending (a put returns once queued, not once delivered).
        conn.poll(120)


def run(args: argparse.Namespace, synchronous: str, workdir: Path, ep: str) -> dict[str, float]:
    path = workdir / f"bench-{synchronous.lower()}.db"
    for suffix in ("", "-wal", "-shm"):
        Path(f"{path}{suffix}").unlink(missing_ok=True)
    engine = init_db(path, synchronous=synchronous)
    factory = session_factory(engine)
    with factory() as db:
        p = repo.create_participant(db, code="BENCH")
        sids = [repo.create_session(db, participant_id=p.id, protocol="ex1a",
                                    variant="lunaa-bcr").id for _ in range(args.sessions)]
    per = args.events // args.sessions
    total = per * args.sessions
    done = threading.Event()
    committed = 0
    latencies_ms: list[float] = []
    t_end = 0.0

    with client(ep) as zr:
        rec = Recorder(zr, factory)

        @rec.on_committed
        def count(sid: str, events: list[tuple[int, str, dict[str, Any]]]) -> None:
            nonlocal committed, t_end
            now_ms = time.time() * 1000.0
            for _, _, payload in events[:: max(1, len(events) // 20)]:  # a sample per batch
                latencies_ms.append(now_ms - float(payload["timestamp_ms"]))
            committed += len(events)
            if committed >= total:
                t_end = now_ms / 1000.0
                done.set()

        parent, child = mp.Pipe()
        proc = mp.get_context("spawn").Process(target=publish,
                                               args=(ep, sids, per, args.rate, child,
                                                     args.stamped))
        proc.start()
        kind, detail = parent.recv()
        if kind != "ready":
            raise SystemExit(detail)
        parent.send("go")
        kind, (t0, t_sent) = parent.recv()
        if not done.wait(max(60.0, total / 500)):
            parent.send("done")
            raise SystemExit(f"only {committed} of {total} events committed "
                             f"(recorder: {rec.stats})")
        n_acked, t_acked = parent.recv()[1] if args.stamped else (0, 0.0)
        parent.send("done")
        proc.join(10)
        stats = rec.stats
        rec.close()
    engine.dispose()
    size_mb = sum(Path(f"{path}{s}").stat().st_size for s in ("", "-wal")
                  if Path(f"{path}{s}").exists()) / 1e6
    lat = sorted(latencies_ms)
    return {"events": total, "seconds": t_end - t0, "rate": total / (t_end - t0),
            "put_rate": total / (t_sent - t0), "batches": stats["batches"],
            "mean_batch": total / max(1, stats["batches"]),
            "p50_ms": statistics.median(lat), "p99_ms": lat[int(0.99 * (len(lat) - 1))],
            "db_mb": size_mb, "rejected": sum(stats["rejected"].values()),
            "acked": n_acked, "acked_rate": total / (t_acked - t0) if n_acked else 0.0}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--events", type=int, default=50_000)
    ap.add_argument("--sessions", type=int, default=10)
    ap.add_argument("--synchronous", default="FULL,NORMAL",
                    help="comma-separated SQLite synchronous levels to measure")
    ap.add_argument("--rate", type=float, default=None,
                    help="pace the puts at this many events/s (default: as fast as possible)")
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--stamped", action="store_true",
                    help="the events carry producer stamps: the recorder stores them and acks "
                         "each batch to the publisher, which counts the acks")
    ap.add_argument("--dir", type=Path, default=None,
                    help="where the database goes (default: a temporary directory under the "
                         "working directory, i.e. on the disk a study would use)")
    args = ap.parse_args(argv)
    if args.events < args.sessions or args.sessions < 1:
        ap.error("--events must be >= --sessions >= 1")
    workdir = args.dir or Path(tempfile.mkdtemp(prefix="bench-recorder-", dir="."))
    workdir.mkdir(parents=True, exist_ok=True)
    ep = bus.free_tcp_endpoint()
    router = bus.open_router(ep)
    print(f"recorder ingest: {args.events:,} Transition events over {args.sessions} sessions, "
          f"{'unpaced' if args.rate is None else f'paced at {args.rate:,.0f}/s'}, "
          f"db in {workdir}, python {sys.version.split()[0]}")
    print(f"{'synchronous':>11} {'events/s':>10} {'put/s':>10} {'seconds':>8} {'batches':>8} "
          f"{'ev/batch':>9} {'ack p50':>9} {'ack p99':>9} {'db MB':>7}")
    try:
        for level in [s.strip().upper() for s in args.synchronous.split(",") if s.strip()]:
            for _ in range(args.repeat):
                r = run(args, level, workdir, ep)
                print(f"{level:>11} {r['rate']:>10,.0f} {r['put_rate']:>10,.0f} "
                      f"{r['seconds']:>8.2f} {r['batches']:>8,.0f} {r['mean_batch']:>9.1f} "
                      f"{r['p50_ms']:>7.1f}ms {r['p99_ms']:>7.1f}ms {r['db_mb']:>7.1f}"
                      + (f"  ({r['rejected']:.0f} rejected!)" if r["rejected"] else "")
                      + (f"  acked {r['acked']:,.0f} at {r['acked_rate']:,.0f}/s"
                         if args.stamped else ""),
                      flush=True)
    finally:
        router.close()
        if args.dir is None:
            shutil.rmtree(workdir, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
