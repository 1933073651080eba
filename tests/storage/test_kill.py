"""SIGKILL a recording process mid-stream: no acknowledged event is lost, the database is intact
(a SQLite file at both synchronous levels, a PostgreSQL database)."""

from __future__ import annotations

import os
import signal
import sqlite3
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh
from sqlalchemy import select

from services.common import bus
from services.common.keys import build_key
from services.common.messages import Transition
from services.common.polling import wait_until
from services.common.settings import ZenohSettings
from storage import repo
from storage.db import init_db, make_engine, session_factory
from storage.models import Event, StudySession
from storage.recorder import Recorder

pytestmark = [pytest.mark.integration, pytest.mark.slow]
ROOT = Path(__file__).resolve().parents[2]
WAIT = 20.0


def client(ep: str) -> zenoh.Session:
    return bus.open_session(ZenohSettings(mode="client", connect=[ep], multicast_scouting=False))


class Child:
    """The recorder subprocess; a thread collects the complete ``ACK`` lines it printed."""

    def __init__(self, url: str, ep: str, synchronous: str) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "storage.recorder", "--db", url, "--connect", ep,
             "--synchronous", synchronous, "--print-acks"],
            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, bufsize=0)
        self.acks: list[tuple[str, int, str]] = []
        self.ready = threading.Event()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        buf = b""
        while chunk := self.proc.stdout.read(65536):
            buf += chunk
            *lines, buf = buf.split(b"\n")  # a line cut by the kill stays in buf: not an ack
            for line in lines:
                parts = line.decode().split()
                if parts[:1] == ["RECORDING"]:
                    self.ready.set()
                elif parts[:1] == ["ACK"]:
                    self.acks.append((parts[1], int(parts[2]), parts[3]))

    def join(self) -> None:
        self.proc.wait(WAIT)
        self._reader.join(WAIT)
        assert self.proc.stdout is not None
        self.proc.stdout.close()


@pytest.mark.parametrize(("db_backend", "synchronous"), [
    ("sqlite", "NORMAL"), ("sqlite", "FULL"),
    ("postgresql", "FULL"),  # synchronous is SQLite's; PostgreSQL keeps its own settings
], indirect=["db_backend"])
def test_sigkill_loses_no_acknowledged_event(db_url: str, router: str, synchronous: str) -> None:
    url = db_url
    engine = init_db(url)
    factory = session_factory(engine)
    with factory() as db:
        p = repo.create_participant(db, code="P01")
        sid = repo.create_session(db, participant_id=p.id, protocol="ex1a", variant="t-sc").id
    engine.dispose()

    child = Child(url, router, synchronous)
    sent = 0
    with client(router) as z:
        key = build_key(sid, "transition")
        assert child.ready.wait(WAIT), "recorder subprocess did not start"
        pub = bus.declare_publisher(z, key)
        wait_until(lambda: pub.matching_status.matching, WAIT)
        stop = threading.Event()

        def publish() -> None:
            nonlocal sent
            while not stop.is_set():
                pub.put(Transition(session_id=sid, episode=sent // 100, step=sent, state_id=0,
                                   action=1, reward=-1.0, next_state_id=1,
                                   done=False).model_dump_json())
                sent += 1
                if sent % 50 == 0:
                    time.sleep(0.001)  # leave the 2-core machine some room for the recorder

        publisher = threading.Thread(target=publish, daemon=True)
        publisher.start()
        try:
            wait_until(lambda: len(child.acks) >= 1500, WAIT)
            os.kill(child.proc.pid, signal.SIGKILL)  # in the middle of the stream
            child.join()
        finally:
            stop.set()
            publisher.join(WAIT)
        pub.undeclare()
    assert child.proc.returncode == -signal.SIGKILL
    acked = [seq for s, seq, _ in child.acks if s == sid]
    assert acked == list(range(1, len(acked) + 1))  # acks are printed in seq order
    assert sent > len(acked)  # the kill came while events were still arriving

    if url.startswith("sqlite"):  # the file as a fresh process finds it (sqlite3 alone,
        # recovering from the WAL)
        with sqlite3.connect(url.removeprefix("sqlite:///")) as raw:
            assert raw.execute("PRAGMA integrity_check").fetchall() == [("ok",)]
    fresh = make_engine(url)  # a new connection sees what the killed process committed
    with session_factory(fresh)() as db:
        rows = [(e.seq, e.topic, e.payload["step"]) for e in
                db.scalars(select(Event).where(Event.session_id == sid).order_by(Event.seq))]
        last_seq = db.get(StudySession, sid).last_seq  # type: ignore[union-attr]
    fresh.dispose()
    stored = [r[0] for r in rows]
    assert set(acked) <= set(stored)  # every acknowledged event survived
    assert stored == list(range(1, len(stored) + 1)) and last_seq == len(stored)
    assert all(topic == "transition" for _, topic, _ in rows)
    steps = [step for _, _, step in rows]
    assert steps == sorted(steps) and len(set(steps)) == len(steps)

    # A new recorder on the same file carries on after the last stored seq.
    engine = init_db(url)
    with client(router) as zr, client(router) as zp:
        rec = Recorder(zr, session_factory(engine))
        pub = bus.declare_publisher(zp, key)
        wait_until(lambda: pub.matching_status.matching, WAIT)
        pub.put(Transition(session_id=sid, episode=0, step=10**6, state_id=0, action=1,
                           reward=0.0, next_state_id=1, done=True).model_dump_json())
        wait_until(lambda: rec.received >= 1, WAIT)
        assert rec.flush(WAIT)
        rec.close()
    with session_factory(engine)() as db:
        last = repo.list_events(db, session_id=sid, after_seq=len(stored))
    assert [(e.seq, e.payload["step"]) for e in last] == [(len(stored) + 1, 10**6)]
    engine.dispose()
