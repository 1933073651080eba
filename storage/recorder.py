"""Recorder: persists every message on ``lunaa/v1/<session>/*`` and acknowledges it after commit."""

from __future__ import annotations

import argparse
import logging
import queue
import signal
import sys
import threading
import time
import uuid
from collections.abc import Callable
from typing import Any, NamedTuple

import zenoh
from sqlalchemy import select
from sqlalchemy.exc import OperationalError
from sqlalchemy.orm import Session, sessionmaker

from services.common import bus
from services.common.keys import ALL_SESSIONS_WILDCARD, Topic
from services.common.messages import DecodeError, decode_sample
from services.common.recorder_watch import RECORDER
from storage import repo
from storage.models import StudySession

log = logging.getLogger(__name__)

#: ``callback(session_id, [(seq, topic, payload), ...])``, called after the commit.
CommittedCallback = Callable[[str, list[tuple[int, str, dict[str, Any]]]], None]
Committed = dict[str, list[tuple[int, str, dict[str, Any]]]]
UNKNOWN_SESSION = "unknown_session"
#: A batch that failed for a reason other than an unavailable database (logged with the cause).
WRITE_ERROR = "write_error"


class _Item(NamedTuple):
    session_id: str
    topic: str
    payload: dict[str, Any]
    mono_ns: int
    wall_ms: float


class Recorder:
    """Subscribe ``lunaa/v1/*/*`` on ``zenoh_session`` and write through ``factory``.

    Use as a context manager or call :meth:`close`. ``max_batch`` bounds one transaction,
    ``max_queue`` the events waiting for the writer.

    Zenoh callbacks decode and validate each sample (bad ones are counted in a
    :class:`~services.common.bus.RejectCounter`, never stored) and queue it with its receipt times;
    one writer thread takes everything queued, appends it per session in one transaction (group
    commit: one fsync for the whole batch) and only then calls the ``on_committed`` callbacks. An
    event is *acknowledged* when a callback has seen it: it is in the database and survives a
    SIGKILL of the process (and, with ``synchronous=FULL``, a power cut; see :mod:`storage.db`).

    Decisions:

    - Messages of a session that is not in the database are dropped and counted as
      ``unknown_session`` (sessions are created by the study server before anything is published).
    - Camera frames are stored as metadata only (episode, step, size, encoding and ``data_len``, the
      length of the base64 image, instead of ``data_b64``): they are a best-effort stream for the
      live view, a few tens of kB each, and the state, decision and transition events already
      describe everything a replay needs. ``store_camera=True`` keeps the images.
    - If the database is unavailable (locked, disk I/O: ``OperationalError``) the batch is retried
      with back-off and nothing is acknowledged until it commits; any other failure (a session
      deleted meanwhile) writes the batch session by session, and what still fails is logged and
      counted as ``write_error``. The queue is bounded, so a stuck database finally blocks
      Zenoh's callback (reliable topics then push back on their publishers) instead of dropping
      or eating all memory.
    """

    def __init__(self, zenoh_session: zenoh.Session, factory: sessionmaker[Session], *,
                 key_expr: str = ALL_SESSIONS_WILDCARD, store_camera: bool = False,
                 max_batch: int = 5000, max_queue: int = 100_000,
                 rejects: bus.RejectCounter | None = None) -> None:
        self.factory = factory
        self.store_camera = store_camera
        self.max_batch = max_batch
        self.rejects = rejects or bus.RejectCounter("recorder", logger=log)
        self._queue: queue.Queue[_Item | None] = queue.Queue(maxsize=max_queue)
        self._callbacks: list[CommittedCallback] = []
        self._known: set[str] = set()
        self._cond = threading.Condition()
        self._received = 0  # samples accepted into the queue
        self._done = 0  # of those, committed or dropped
        self.committed = 0
        self.batches = 0
        self.callback_errors = 0
        self.commit_attempts = 0
        """Transactions begun (retries of a locked or failing database included)."""
        self._closed = False
        self._writer = threading.Thread(target=self._run, name="recorder-writer", daemon=True)
        self._writer.start()
        self._sub = zenoh_session.declare_subscriber(key_expr, self._on_sample)
        # Announced once it subscribes: the learner and robot_sim pause the sessions started
        # under a recorder while none is alive (services/common/recorder_watch.py).
        self._token = bus.declare_token(zenoh_session, RECORDER, f"rec-{uuid.uuid4().hex[:12]}")

    # --- public API ----------------------------------------------------------------------------
    def on_committed(self, callback: CommittedCallback) -> CommittedCallback:
        """Register ``callback(session_id, [(seq, topic, payload)])``; runs on the writer thread
        after each commit, so keep it short (hand over to an event loop). Usable as decorator."""
        self._callbacks.append(callback)
        return callback

    @property
    def received(self) -> int:
        """Valid samples received so far (committed, dropped or still queued)."""
        with self._cond:
            return self._received

    @property
    def stats(self) -> dict[str, Any]:
        with self._cond:
            return {"received": self._received, "committed": self.committed,
                    "pending": self._received - self._done, "batches": self.batches,
                    "rejected": self.rejects.counts, "callback_errors": self.callback_errors,
                    "commit_attempts": self.commit_attempts}

    def flush(self, timeout: float | None = 10.0) -> bool:
        """Wait until everything received before this call is committed and its callbacks have
        run (or it was dropped); False if ``timeout`` passed first. Not from a callback."""
        if threading.current_thread() is self._writer:
            raise RuntimeError("flush() from an on_committed callback would wait for itself")
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._cond:
            target = self._received
            while self._done < target:
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    return False
                self._cond.wait(left)
        return True

    def close(self, timeout: float = 10.0) -> None:
        """Stop receiving, commit what is queued, stop the writer."""
        if self._closed:
            return
        self._closed = True
        try:
            self._token.undeclare()  # first: the services pause, then nothing more is missed
        except Exception:  # noqa: BLE001 - the Zenoh session may already be closed
            log.debug("token undeclare failed", exc_info=True)
        try:
            self._sub.undeclare()
        except Exception:  # noqa: BLE001 - the Zenoh session may already be closed
            log.debug("subscriber undeclare failed", exc_info=True)
        self.flush(timeout)
        self._queue.put(None)
        self._writer.join(timeout)

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- receiving -----------------------------------------------------------------------------
    def _on_sample(self, sample: zenoh.Sample) -> None:
        mono_ns, wall_ms = time.monotonic_ns(), time.time() * 1000.0
        key = str(sample.key_expr)
        try:
            sk, msg = decode_sample(key, sample.payload.to_bytes())
            # The validated message is stored, not the raw JSON: unknown fields are dropped
            # and defaults filled in, so what the log holds is what the services read.
            payload = msg.model_dump(mode="json", by_alias=True)
        except DecodeError as err:
            self.rejects.reject_error(err, key)
            return
        except Exception as exc:  # noqa: BLE001 - never let a bad sample kill Zenoh's thread
            self.rejects.reject("invalid", repr(exc), key)
            return
        if sk.topic == Topic.CAMERA and not self.store_camera:
            data = payload.pop("data_b64", "")
            payload["data_len"] = len(data) if isinstance(data, str) else 0
        with self._cond:
            self._received += 1
        self._queue.put(_Item(sk.session_id, sk.topic.value, payload, mono_ns, wall_ms))

    # --- writing -------------------------------------------------------------------------------
    def _run(self) -> None:
        stop = False
        while not stop:
            first = self._queue.get()
            if first is None:
                break
            items = [first]
            while len(items) < self.max_batch:
                try:
                    nxt = self._queue.get_nowait()
                except queue.Empty:
                    break
                if nxt is None:
                    stop = True
                    break
                items.append(nxt)
            self._write(items)

    def _write(self, items: list[_Item]) -> None:
        try:
            committed, dropped = self._commit_retrying(items)
        except Exception:  # noqa: BLE001 - not transient: one session at a time, so a bad
            # session (e.g. deleted meanwhile) cannot hold back the others
            log.warning("recorder batch failed; writing it session by session", exc_info=True)
            self._known.clear()
            committed, dropped = {}, {}
            for sid, group in _by_session(items).items():
                try:
                    c, d = self._commit_retrying(group)
                except Exception as exc:  # noqa: BLE001
                    log.exception("recorder dropped %d events of session %r", len(group), sid)
                    for _ in group:
                        self.rejects.reject(WRITE_ERROR, repr(exc))
                    continue
                committed.update(c)
                dropped.update(d)
        for sid, n in dropped.items():
            for _ in range(n):
                self.rejects.reject(UNKNOWN_SESSION, f"session {sid!r} is not in the database")
        for sid, events in committed.items():
            for cb in list(self._callbacks):
                try:
                    cb(sid, events)
                except Exception:  # noqa: BLE001 - one bad listener must not stop recording
                    self.callback_errors += 1
                    log.exception("on_committed callback failed")
        with self._cond:  # after the callbacks: flush() means committed *and* acknowledged
            self._done += len(items)
            self.committed += sum(len(v) for v in committed.values())
            self.batches += 1
            self._cond.notify_all()

    def _commit_retrying(self, items: list[_Item]) -> tuple[Committed, dict[str, int]]:
        """Commit, retrying with back-off while the database is unavailable (locked, I/O)."""
        delay = 0.05
        while True:
            with self._cond:
                self.commit_attempts += 1
            try:
                return self._commit(items)
            except OperationalError as exc:
                log.warning("recorder could not commit %d events (retrying in %.2fs): %s",
                            len(items), delay, exc)
                time.sleep(delay)
                delay = min(delay * 2, 2.0)

    def _commit(self, items: list[_Item]) -> tuple[Committed, dict[str, int]]:
        by_session = _by_session(items)
        with self.factory() as db:
            unknown = set(by_session) - self._known
            if unknown:
                found = set(db.scalars(select(StudySession.id)
                                       .where(StudySession.id.in_(unknown))))
                self._known |= found
            dropped = {sid: len(v) for sid, v in by_session.items() if sid not in self._known}
            batches = {sid: [repo.NewEvent(i.topic, i.payload, i.mono_ns, i.wall_ms) for i in v]
                       for sid, v in by_session.items() if sid in self._known}
            seqs = repo.append_many(db, batches) if batches else {}
        committed = {sid: [(seq, i.topic, i.payload) for seq, i in zip(s, by_session[sid],
                                                                      strict=True)]
                     for sid, s in seqs.items()}
        return committed, dropped


def _by_session(items: list[_Item]) -> dict[str, list[_Item]]:
    out: dict[str, list[_Item]] = {}
    for it in items:
        out.setdefault(it.session_id, []).append(it)
    return out


# --- a standalone recorder process -------------------------------------------------------------
def _interrupt(_signum: int, _frame: object) -> None:
    raise KeyboardInterrupt


def main(argv: list[str] | None = None) -> int:
    """``python -m storage.recorder --db URL --connect ENDPOINT [--print-acks]``."""
    from services.common.settings import ZenohSettings
    from storage.db import DEFAULT_URL, init_db, session_factory

    ap = argparse.ArgumentParser(prog="python -m storage.recorder", description=__doc__)
    ap.add_argument("--db", default=DEFAULT_URL, help="SQLAlchemy URL or SQLite file path")
    ap.add_argument("--connect", default=None, help="Zenoh endpoint(s), comma-separated")
    ap.add_argument("--mode", default="client", choices=["client", "peer"])
    ap.add_argument("--synchronous", default=None, help="SQLite synchronous: NORMAL or FULL")
    ap.add_argument("--store-camera", action="store_true")
    ap.add_argument("--print-acks", action="store_true",
                    help="print 'ACK <session> <seq> <topic>' per event once committed")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    engine = init_db(args.db, synchronous=args.synchronous)
    settings = ZenohSettings(mode=args.mode, **({"connect": args.connect} if args.connect else {}))
    with bus.open_session(settings) as zs:
        rec = Recorder(zs, session_factory(engine), store_camera=args.store_camera)
        if args.print_acks:
            @rec.on_committed
            def _ack(sid: str, events: list[tuple[int, str, dict[str, Any]]]) -> None:
                sys.stdout.write("".join(f"ACK {sid} {seq} {topic}\n"
                                         for seq, topic, _ in events))
                sys.stdout.flush()
        signal.signal(signal.SIGTERM, _interrupt)
        print("RECORDING", flush=True)
        try:
            threading.Event().wait()
        except KeyboardInterrupt:
            pass
        finally:
            rec.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
