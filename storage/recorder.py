"""Recorder: persists every message on ``lunaa/v1/<session>/*`` and acknowledges it after commit."""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import threading
import time
import uuid
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future
from operator import itemgetter
from typing import Any, NamedTuple

import zenoh
from pydantic_core import to_json
from sqlalchemy import Connection, Engine
from sqlalchemy.exc import DBAPIError, IntegrityError, OperationalError
from sqlalchemy.orm import Session, sessionmaker

from services.common import bus
from services.common.keys import (
    ALL_SESSIONS_WILDCARD,
    PLAY_KEY_START,
    InvalidKey,
    SessionKey,
    Topic,
    parse_key,
    parse_resend_key,
    resend_key_expr,
)
from services.common.messages import (
    SCHEMA_VERSION,
    Ack,
    CameraFrame,
    DecodeError,
    DecodeReason,
    Message,
    as_record,
    decode,
    decode_sample,
    now_ms,
)
from services.common.outbox import parse_stamp
from services.common.recorder_watch import RECORDER
from storage import repo
from storage.models import FINAL_STATUSES

log = logging.getLogger(__name__)

#: ``callback(session_id, [(seq, topic, payload), ...])``, called after the commit.
CommittedCallback = Callable[[str, list[tuple[int, str, dict[str, Any]]]], None]
Committed = dict[str, list[tuple[int, str, dict[str, Any]]]]


class TimedEvent(NamedTuple):
    """A committed event with its recorded receipt times (:meth:`Recorder.on_committed_timed`)."""

    seq: int
    topic: str
    payload: dict[str, Any]
    mono_ns: int
    wall_ms: float


#: ``callback(session_id, [TimedEvent, ...])``, called after the commit.
TimedCallback = Callable[[str, list[TimedEvent]], None]
#: A live sample as the recorder decoded it: its key and message, or why it was refused.
LiveDecoded = tuple[SessionKey, Message] | DecodeError
#: ``callback(key, payload, decoded)``: a sample of a live topic as it came, and decoded
#: (:meth:`Recorder.on_live`).
LiveCallback = Callable[[str, bytes, LiveDecoded], None]


def decode_live(key: str, payload: bytes) -> LiveDecoded:
    """A live sample as :meth:`Recorder.on_live`'s callback gets it: its key and message, or
    the :class:`DecodeError` that refuses it."""
    try:
        return decode_sample(key, payload)
    except DecodeError as err:
        return err
UNKNOWN_SESSION = "unknown_session"
#: An event of a stopped or finished session (other than its ``stop``): refused, counted.
SESSION_ENDED = "session_ended"
#: A batch that failed for a reason other than an unavailable database (logged with the cause).
WRITE_ERROR = "write_error"
#: Sessions whose last seq the recorder remembers; beyond, it forgets them all and reads again.
LAST_SEQ_CACHE = 10_000
#: Stamps written ahead whose bus copy the recorder expects (older ones: checked in the database).
AHEAD_KEPT = 10_000
#: Ack publishers the recorder keeps declared (one per session and producer).
ACK_PUBLISHERS_KEPT = 2048
#: Seqs per ack message at most (an ``Ack`` takes up to 100,000).
ACK_MAX_SEQS = 10_000
#: How long the bus's messages wait for more before the writer commits them (seconds, from the
#: first of them): a message written ahead (an advice, a control) never waits, and takes what
#: is gathered into its own commit. At 50 tablets each advice round's bus messages (certainty,
#: action, state, transition, camera header, advice request...) came in 2-3 commits of their
#: own beside the advice's (3.4 fdatasyncs per round, each a WAL write of the tables' and
#: indexes' pages); they are acknowledged and shown to pages from their commit, so this is
#: what their ack and a page's ``action`` / ``episode`` frame may wait more, never an advice's
#: ack nor the next options (advice requests go to tablets live). 20 ms until 2026-12-25: at
#: 50 tablets (an advice every ~20 ms) a fifth of the rounds still had a commit of their own
#: for their bus messages; at 50 ms the next advice's commit takes nearly all of them.
GATHER_S = 0.05
#: Key end of acknowledgements, which the recorder does not record (skipped before decoding).
_ACK_KEY_END = "/" + Topic.ACK.value


class _Item(NamedTuple):
    session_id: str
    topic: str
    payload: dict[str, Any]
    mono_ns: int
    wall_ms: float
    producer: str | None = None
    producer_seq: int | None = None
    """The producer stamp (services/common/outbox.py), if the message had one."""
    resent: bool = False
    """Came on ``lunaa/v1/resend/...``: perhaps stored already (by a recorder since killed)."""
    image: bytes | None = None
    """A camera frame's image, with ``store_camera`` (``events.image``)."""
    done: Future[int] | None = None
    """Written ahead (:meth:`Recorder.write_ahead`): set to the record's seq once committed, or
    to :class:`NotRecorded`."""


class _Raw(NamedTuple):
    """A sample as Zenoh's callback queued it, decoded by the writer (:meth:`Recorder._decode`):
    the callback only stamps its receipt times and queues it."""

    key: str
    payload: bytes
    attachment: Any
    """The sample's attachment (``zenoh.ZBytes``) or None."""
    mono_ns: int
    wall_ms: float
    resent: bool


class _Inbox:
    """What waits for the writer: a bounded FIFO whose :meth:`put` blocks while it is full and
    whose :meth:`take` hands the writer everything queued at once (``queue.Queue`` took one
    lock round per item on both sides).

    An *urgent* put (a message written ahead, whose producer waits for the commit; the writer's
    stop) or :meth:`kick` (:meth:`Recorder.flush`) ends the writer's gathering at once."""

    def __init__(self, maxsize: int, idle_wait: float | None = None) -> None:
        self._items: deque[_Item | _Raw | None] = deque()
        self.count = 0
        """Items put so far (not the writer's stop)."""
        self._max = max(1, maxsize)
        self._cond = threading.Condition(threading.Lock())
        self._urgent = False
        self._since = 0.0
        """``time.monotonic()`` when the inbox last went from empty to not empty."""
        self._gathering = False
        self._idle_wait = idle_wait
        """With it (the writer gathers anyway): a put that is not urgent wakes no one, and the
        writer waiting on an empty inbox looks again every ``idle_wait`` seconds (its gathering
        time: what came meanwhile waits no longer than it would have). At study load the first
        bus message after each commit woke the writer only for it to wait again."""
        self._waiting = False
        self.idle_wakes = 0
        """Times the writer's wait on an empty inbox ended (woken or timed out)."""

    def put(self, item: _Item | _Raw | None, *, urgent: bool = False) -> None:
        with self._cond:
            while len(self._items) >= self._max:
                self._cond.wait()
            self._items.append(item)
            if item is not None:
                self.count += 1
            first = len(self._items) == 1
            if first:
                self._since = time.monotonic()
            if urgent:
                self._urgent = True
            if self._waiting and (urgent or (first and self._idle_wait is None)):
                self._cond.notify_all()  # the writer waits on an empty inbox
            elif urgent and self._gathering:
                self._cond.notify_all()  # or gathers: it takes this one now

    def kick(self) -> None:
        """End a gathering now (what is queued is committed without waiting for more)."""
        with self._cond:
            self._urgent = True
            self._cond.notify_all()

    def take(self, n: int, gather_s: float = 0.0) -> list[_Item | _Raw | None]:
        """The first ``n`` (at least one: waits for it) of what is queued. With ``gather_s``,
        what is not urgent waits for more, until ``gather_s`` after the first of it came, an
        urgent put or :meth:`kick`, or ``n`` are queued."""
        with self._cond:
            while not self._items:
                self._waiting = True
                try:
                    self._cond.wait(self._idle_wait)
                finally:
                    self._waiting = False
                    self.idle_wakes += 1
            if gather_s > 0 and not self._urgent:
                deadline = self._since + gather_s
                self._gathering = True
                try:
                    while not self._urgent and len(self._items) < min(n, self._max):
                        left = deadline - time.monotonic()
                        if left <= 0:
                            break
                        self._cond.wait(left)
                finally:
                    self._gathering = False
            full = len(self._items) >= self._max
            if len(self._items) <= n:
                out = list(self._items)
                self._items.clear()
                self._urgent = False
            else:
                out = [self._items.popleft() for _ in range(n)]
                self._since = time.monotonic()  # the rest: the next batch, without waiting
                self._urgent = True
            if full:
                self._cond.notify_all()  # the puts waiting for room
        return out


class _AckPublishers:
    """The recorder's acks (:class:`~services.common.messages.Ack`), each put on a publisher
    declared once per ``(session, producer)`` with the topic's QoS, its JSON made from parts
    made once per key (writer thread only). The first ack of a key is made as an ``Ack``, so
    a producer id that cannot be acked raises there as before. At most
    :data:`ACK_PUBLISHERS_KEPT`, the least recently used undeclared first; the recorder also
    undeclares those of an ended session (:meth:`forget`)."""

    def __init__(self, z: zenoh.Session) -> None:
        self._z = z
        self._pubs: dict[tuple[str, str], tuple[zenoh.Publisher, bytes, bytes]] = {}
        self._of_session: dict[str, set[str]] = {}

    def send(self, session_id: str, producer: str, seqs: list[int]) -> None:
        k = (session_id, producer)
        entry = self._pubs.pop(k, None)  # put back last: the dict is in order of use
        if entry is None:
            key = bus.message_key(Ack(session_id=session_id, producer=producer, seqs=seqs))
            head = (f'{{"schema_version":{SCHEMA_VERSION},"session_id":{json.dumps(session_id)},'
                    f'"timestamp_ms":').encode()
            entry = (bus.declare_publisher(self._z, key), head,
                     f',"producer":{json.dumps(producer)},"seqs":['.encode())
            while len(self._pubs) >= ACK_PUBLISHERS_KEPT:
                self._drop(next(iter(self._pubs)))
            self._of_session.setdefault(session_id, set()).add(producer)
        self._pubs[k] = entry
        pub, head, mid = entry
        for at in range(0, len(seqs), ACK_MAX_SEQS):
            pub.put(b"%s%r%s%s]}" % (head, now_ms(), mid,
                                     ",".join(map(str, seqs[at:at + ACK_MAX_SEQS])).encode()))

    def forget(self, session_id: str) -> None:
        """Undeclare the publishers of ``session_id``'s acks."""
        for producer in list(self._of_session.get(session_id, ())):
            self._drop((session_id, producer))

    def close(self) -> None:
        for k in list(self._pubs):
            self._drop(k)

    def _drop(self, k: tuple[str, str]) -> None:
        entry = self._pubs.pop(k, None)
        producers = self._of_session.get(k[0])
        if producers is not None:
            producers.discard(k[1])
            if not producers:
                del self._of_session[k[0]]
        if entry is not None:
            try:
                entry[0].undeclare()
            except Exception:  # noqa: BLE001 - the Zenoh session may be closed already
                log.debug("ack publisher undeclare failed", exc_info=True)


class NotRecorded(Exception):
    """A message written ahead was not committed (unknown or ended session, write error)."""


class Recorder:
    """Subscribe ``lunaa/v1/*/*`` on ``zenoh_session`` and write through ``factory``.

    Use as a context manager or call :meth:`close`. ``max_batch`` bounds one transaction,
    ``max_queue`` the events waiting for the writer. ``remote_only``: samples put on
    ``zenoh_session`` itself are not heard (``allowed_origin=REMOTE``): the study server's, whose
    own puts are its written-ahead messages, stored before they are put (a bus copy heard back
    cost a callback-thread wake, a queue slot and a skip by stamp per advice).

    Zenoh callbacks queue each sample's bytes with its receipt times; one writer thread takes
    everything queued, decodes and validates it (bad samples are counted in a
    :class:`~services.common.bus.RejectCounter`, never stored), appends it per session in one
    transaction (group commit: one fsync for the whole batch) and only then calls the
    ``on_committed`` callbacks.
    Messages heard on the bus wait up to ``gather_s`` (:data:`GATHER_S`) for more before their
    commit; a message written ahead (:meth:`write_ahead`) is committed at once, with whatever
    waits already, and so is everything queued before a :meth:`flush`. An
    event is *acknowledged* when a callback has seen it: it is in the database and survives a
    SIGKILL of the process (and, with ``synchronous=FULL``, a power cut; see :mod:`storage.db`).

    Decisions:

    - Acknowledgements: a message with a producer stamp (the Zenoh attachment ``<producer>
      <seq>``, services/common/outbox.py) is acknowledged to its producer on the session's
      ``ack`` topic once its batch is done with: committed, found stored already, or refused by
      the rules below. Producers send again what no recorder acknowledged (on
      ``lunaa/v1/resend/<session>/<topic>``) when a recorder is back; a stamp is stored once
      (checked for resent messages, and a unique index for all), so a copy of what a killed
      recorder had committed is acknowledged without being stored twice.
    - Write-ahead (the study server's own ``control`` and ``advice``): :meth:`write_ahead`
      queues a message with its producer's stamp and gives a future set once it is committed;
      only then does the producer put it on the bus with the same stamp. The recorder hears that
      copy, finds the stamp stored (a producer it wrote ahead for is always checked) and does
      not store it again, nor acknowledge it. So what the learner acts on is in the record even
      when the server is SIGKILLed right after its put.
    - Messages of a session that is not in the database are dropped and counted as
      ``unknown_session`` (sessions are created by the study server before anything is published).
    - A stopped or finished session takes no more events: a late face frame, state or advice is
      refused and counted as ``session_ended`` (the log says which session and status), so it
      cannot land in a participant's finished record; only the server's ``control`` messages
      and the learner's ``trust`` are still stored (:data:`AFTER_END`). The status is read in
      the batch's transaction (PostgreSQL: its rows held ``FOR SHARE``) and checked again by
      SQLite's INSERT itself, so a stop committed meanwhile is seen.
    - Seqs: the writer counts each session's seqs itself (read once from the log, ``MAX(seq)``)
      and writes a batch with one ``executemany`` INSERT, no UPDATE of the session row; the
      unique ``(session_id, seq)`` index refuses a seq another writer took meanwhile, and the
      batch is retried with the count read again.
    - Camera frames are stored as metadata only (their header: episode, step, size, encoding,
      plus ``data_len``, the image's length in bytes): they are a stream for the live view, a few
      tens of kB each, and the state, decision and transition events already describe everything
      a replay needs. ``store_camera=True`` keeps each image as it came, as a BLOB
      (``events.image``), never as base64 text.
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
                 gather_s: float = GATHER_S, remote_only: bool = False,
                 rejects: bus.RejectCounter | None = None) -> None:
        self.factory = factory
        bind = factory.kw.get("bind")
        if not isinstance(bind, Engine):
            raise TypeError("the recorder's session factory must be bound to an engine "
                            "(storage.db.session_factory(engine)): its writer holds a "
                            "connection of its own")
        self._engine = bind
        self._conn: Connection | None = None
        """The writer thread's connection (:meth:`_connection`)."""
        self.store_camera = store_camera
        self.max_batch = max_batch
        self.gather_s = gather_s
        self.rejects = rejects or bus.RejectCounter("recorder", logger=log)
        self.plays_ignored = 0
        """Messages of plays' sessions (``play-...``) skipped: not recorded, not rejects."""
        self._queue = _Inbox(max_queue, gather_s if gather_s > 0 else None)
        self._callbacks: list[CommittedCallback] = []
        self._timed_callbacks: list[TimedCallback] = []
        self._live_topics: frozenset[str] = frozenset()
        self._on_live: LiveCallback | None = None
        self._ended: dict[str, str] = {}
        """Sessions seen stopped or finished (final: they stay so), with that status."""
        self._cond = threading.Condition()
        self._done = 0  # of the samples queued (self._queue.count), committed or dropped
        self.committed = 0
        self.batches = 0
        self.callback_errors = 0
        self.duplicates = 0
        """Resent messages found stored already: acknowledged, not stored again."""
        self.acks = 0
        self.own_copies = 0
        """Bus copies of messages written ahead, found stored: not stored again."""
        self._own: set[str] = set()
        """Producers that write ahead here (the study server's bridge)."""
        self.commit_attempts = 0
        """Transactions begun (retries of a locked or failing database included)."""
        self._ahead: dict[tuple[str, int], None] = {}
        """Stamps written ahead and committed here (writer thread only, oldest first, the last
        :data:`AHEAD_KEPT`): their bus copies are known stored without asking the database.
        One of an earlier process (:meth:`own_producer`), or forgotten here, is checked in the
        database as before."""
        self._live: set[str] = set()
        """Sessions committed to here while live (writer thread only): on SQLite their status is
        not read again per batch, the INSERT checks it (a stop shows as rows left out)."""
        self._last_seq: dict[str, int] = {}
        """Session -> seq of its last event committed here (writer thread only): the next
        batch's seqs follow it; read from the log on first sight and after any failure."""
        self._closed = False
        self._acks = _AckPublishers(zenoh_session)
        self._writer = threading.Thread(target=self._run, name="recorder-writer", daemon=True)
        self._writer.start()
        self._z = zenoh_session
        # remote_only: what this Zenoh session puts itself (the study server's written-ahead
        # advice and controls, stored already) is not delivered back to these callbacks
        origin = zenoh.Locality.REMOTE if remote_only else zenoh.Locality.ANY
        self._sub = zenoh_session.declare_subscriber(key_expr, self._on_sample,
                                                     allowed_origin=origin)
        self._resub = zenoh_session.declare_subscriber(resend_key_expr(key_expr),
                                                      self._on_resend, allowed_origin=origin)
        # Announced once it subscribes: the learner and robot_sim pause the sessions started
        # under a recorder while none is alive (services/common/recorder_watch.py).
        self._token = bus.declare_token(zenoh_session, RECORDER, f"rec-{uuid.uuid4().hex[:12]}")

    # --- public API ----------------------------------------------------------------------------
    def on_committed(self, callback: CommittedCallback) -> CommittedCallback:
        """Register ``callback(session_id, [(seq, topic, payload)])``; runs on the writer thread
        after each commit, so keep it short (hand over to an event loop). Usable as decorator."""
        self._callbacks.append(callback)
        return callback

    def on_committed_timed(self, callback: TimedCallback) -> TimedCallback:
        """Like :meth:`on_committed`, with each event's recorded ``mono_ns`` and ``wall_ms``
        (the times stored with it), e.g. for LSL markers stamped at the recorded moment."""
        self._timed_callbacks.append(callback)
        return callback

    def on_live(self, topics: frozenset[str], callback: LiveCallback) -> None:
        """Have ``callback(key, payload, decoded)`` called with every sample of ``topics`` (a
        play's too, which is not recorded) as it comes, before it is queued for its commit,
        ``decoded`` its ``(SessionKey, Message)`` or the :class:`DecodeError` that refuses it
        (decoded once, here: the writer records that message without decoding it again): on
        Zenoh's callback thread of the recorder's subscriber, in the order the samples came
        (so what one publisher sent stays in order, with nothing of the Zenoh receiving
        thread's time taken by Python), without subscribing again (the study server's
        camera frames and advice requests, which go to pages live). Keep it short; an
        exception in it is logged, counted as ``live_callback_error``. One callback; set it
        before samples come."""
        self._live_topics = frozenset(topics)
        self._on_live = callback

    @property
    def received(self) -> int:
        """Samples received so far (committed, dropped, refused or still queued; an invalid
        one is refused by the writer, which decodes them)."""
        return self._queue.count

    @property
    def stats(self) -> dict[str, Any]:
        with self._cond:
            received = self._queue.count
            return {"received": received, "committed": self.committed,
                    "pending": received - self._done, "batches": self.batches,
                    "rejected": self.rejects.counts, "callback_errors": self.callback_errors,
                    "commit_attempts": self.commit_attempts, "duplicates": self.duplicates,
                    "acks": self.acks, "own_copies": self.own_copies}

    def own_producer(self, producer: str) -> None:
        """Take ``producer``'s stamps as written ahead here (a study server before this one):
        a copy of one heard on the bus is found stored, neither stored again nor acked."""
        with self._cond:
            self._own.add(producer)

    def write_ahead(self, message: Message, producer: str, seq: int) -> Future[int]:
        """Queue ``message``, stamped ``<producer> <seq>``, for the next commit; the future is
        set to its record seq once committed (its ``on_committed`` callbacks have run), or to
        :class:`NotRecorded`. Put it on the bus (with the same stamp) only then: its copy
        heard back is recognised by the stamp and not stored twice. Thread-safe; blocks only
        while the queue is full (a stuck database), as Zenoh's callback does."""
        if self._closed:
            raise NotRecorded("the recorder is closed")
        done: Future[int] = Future()
        with self._cond:
            self._own.add(producer)
        self._queue.put(_Item(message.session_id, message.topic.value,
                              message.model_dump(mode="json", by_alias=True),
                              time.monotonic_ns(), time.time() * 1000.0, producer, seq,
                              done=done), urgent=True)
        return done

    def flush(self, timeout: float | None = 10.0) -> bool:
        """Wait until everything received before this call is committed and its callbacks have
        run (or it was dropped); False if ``timeout`` passed first. Not from a callback."""
        if threading.current_thread() is self._writer:
            raise RuntimeError("flush() from an on_committed callback would wait for itself")
        deadline = None if timeout is None else time.monotonic() + timeout
        self._queue.kick()  # what is gathering is committed now
        target = self._queue.count
        with self._cond:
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
        for sub in (self._sub, self._resub):
            try:
                sub.undeclare()
            except Exception:  # noqa: BLE001 - the Zenoh session may already be closed
                log.debug("subscriber undeclare failed", exc_info=True)
        self.flush(timeout)
        self._queue.put(None, urgent=True)
        self._writer.join(timeout)

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- receiving -----------------------------------------------------------------------------
    def _on_sample(self, sample: zenoh.Sample) -> None:
        # Zenoh's callback thread: the receipt times and the bytes only; the writer decodes
        # (:meth:`_decode`), in batches, on its own thread (the decode here was half of this
        # thread's Python, and the thread a sixth of the server's CPU at 50 tablets). A live
        # sample is the exception: decoded here once, for its callback and for the record.
        mono_ns, wall_ms = time.monotonic_ns(), time.time() * 1000.0
        key = str(sample.key_expr)
        payload = sample.payload.to_bytes()
        item: _Item | None = None
        if self._on_live is not None and key[key.rfind("/") + 1:] in self._live_topics:
            try:
                decoded = decode_live(key, payload)  # refused: the writer counts it, as any
                self._on_live(key, payload, decoded)
                if not isinstance(decoded, DecodeError) and not key.startswith(PLAY_KEY_START):
                    item = self._item_of(*decoded, sample.attachment, parse_stamp(
                        sample.attachment), mono_ns, wall_ms, False, key)
            except Exception as exc:  # noqa: BLE001 - recording goes on
                log.exception("live callback failed on %s", key)
                self.rejects.reject("live_callback_error", repr(exc), key)
            if item is not None:
                self._queue.put(item)
                return
        if key.startswith(PLAY_KEY_START):
            self.plays_ignored += 1  # lunaa play's replays are watched, never recorded
            return
        if key.endswith(_ACK_KEY_END):
            # Acks go on lunaa/v1/<session>/ack/<producer> (docs/PROTOCOL.md §1), which
            # lunaa/v1/*/* does not match: one here has the key of before 2026-12-24 (a recorder
            # of before in the lab), refused by its key (bad_key, naming the new one), never
            # decoded. Acks are not part of the record anyway.
            try:
                parse_key(key)
            except InvalidKey as err:
                self.rejects.reject(DecodeReason.BAD_KEY.value, str(err), key)
            return
        self._queue.put(_Raw(key, payload, sample.attachment, mono_ns, wall_ms, False))

    def _on_resend(self, sample: zenoh.Sample) -> None:
        mono_ns, wall_ms = time.monotonic_ns(), time.time() * 1000.0
        self._queue.put(_Raw(str(sample.key_expr), sample.payload.to_bytes(), sample.attachment,
                             mono_ns, wall_ms, True))

    def _decode(self, raw: _Raw) -> _Item | None:
        """The writer's item of a sample queued by :meth:`_on_sample` / :meth:`_on_resend`, or
        None: refused (counted in :attr:`rejects`), an ack, or the bus copy of a message
        written ahead here (known by its stamp: not decoded, counted as ``own_copies``)."""
        key = raw.key
        stamp = parse_stamp(raw.attachment)
        try:
            if raw.resent:
                try:
                    sk = parse_resend_key(key)
                except InvalidKey as err:
                    raise DecodeError(DecodeReason.BAD_KEY, str(err)) from None
            else:
                try:
                    sk = parse_key(key)
                except InvalidKey as err:
                    raise DecodeError(DecodeReason.BAD_KEY, str(err)) from None
                if stamp is not None and stamp in self._ahead \
                        and sk.session_id not in self._ended:
                    # what _commit would leave out unread (_new_only): the bridge's advice
                    with self._cond:
                        self.own_copies += 1
                    return None
            msg = decode(sk.topic, raw.payload, session_id=sk.session_id)
            return self._item_of(sk, msg, raw.attachment, stamp, raw.mono_ns, raw.wall_ms,
                                 raw.resent, key)
        except DecodeError as err:
            self.rejects.reject_error(err, key)
            return None
        except Exception as exc:  # noqa: BLE001 - never let a bad sample stop the writer
            self.rejects.reject("invalid", repr(exc), key)
            return None

    def _item_of(self, sk: SessionKey, msg: Message, attachment: Any,
                 stamp: tuple[str, int] | None, mono_ns: int, wall_ms: float, resent: bool,
                 key: str) -> _Item | None:
        """The record item of a decoded message (None: an ack, which is not recorded)."""
        if sk.topic == Topic.ACK:
            return None  # acknowledgements (ours, another recorder's) are not part of the record
        # The validated message is stored, not the raw JSON: unknown fields are dropped and
        # defaults filled in, so what the log holds is what the services read.
        payload = as_record(msg)
        image = None
        if isinstance(msg, CameraFrame):  # the header is the payload; the image a BLOB, if kept
            payload["data_len"] = len(msg.image)
            image = msg.image if self.store_camera else None
        if stamp is None and attachment is not None:
            self.rejects.reject("bad_stamp", "attachment is not '<producer> <seq>': stored "
                                "without it", key)
        producer, pseq = stamp if stamp is not None else (None, None)
        return _Item(sk.session_id, sk.topic.value, payload, mono_ns, wall_ms, producer, pseq,
                     resent, image)

    # --- writing -------------------------------------------------------------------------------
    def _run(self) -> None:
        stop = False
        while not stop:
            taken = self._queue.take(self.max_batch, self.gather_s)
            if None in taken:  # close(): what came before it is written, then the writer ends
                taken = taken[:taken.index(None)]
                stop = True
            if taken:
                items = [i for i in (self._decode(t) if type(t) is _Raw else t for t in taken)
                         if i is not None]
                self._write(items, len(taken))  # type: ignore[arg-type]
        self._drop_connection()
        self._acks.close()

    def _write(self, items: list[_Item], taken: int) -> None:
        """Commit ``items``, of the ``taken`` the writer took from its queue (the others were
        refused or left out by :meth:`_decode`), then call back, ack and count them done."""
        written: dict[int, int] = {}  # id(item) -> record seq
        try:
            committed, rejected = self._commit_retrying(items, written) if items else ({}, [])
        except Exception:  # noqa: BLE001 - not transient: one session at a time, so a bad
            # session (e.g. deleted meanwhile) cannot hold back the others
            log.warning("recorder batch failed; writing it session by session", exc_info=True)
            committed, rejected = {}, []
            written.clear()
            for sid, group in _by_session(items).items():
                try:
                    c, r = self._commit_retrying(group, written)
                except Exception as exc:  # noqa: BLE001
                    log.exception("recorder dropped %d events of session %r", len(group), sid)
                    rejected += [(WRITE_ERROR, repr(exc))] * len(group)
                    continue
                committed.update(c)
                rejected += r
        for reason, detail in rejected:
            self.rejects.reject(reason, detail)
        for sid, events in committed.items():
            self._notify(self._callbacks, sid, events)
        if self._timed_callbacks:
            self._call_timed(items, written)
        for i in items:  # in queue order: the producer puts its messages in stamp order
            if i.done is not None:
                seq = written.get(id(i))
                if seq is not None:
                    if i.producer is not None and i.producer_seq is not None:
                        self._ahead[(i.producer, i.producer_seq)] = None
                        if len(self._ahead) > AHEAD_KEPT:
                            del self._ahead[next(iter(self._ahead))]
                    i.done.set_result(seq)
                else:
                    i.done.set_exception(NotRecorded(
                        f"{i.topic} of session {i.session_id!r} was not recorded (see the log)"))
        self._ack(items)  # after the written-ahead advice is put: it is on the round trip
        with self._cond:  # after the callbacks: flush() means committed *and* acknowledged
            self._done += taken
            self.committed += sum(len(v) for v in committed.values())
            self.batches += 1 if items else 0
            self._cond.notify_all()

    def _call_timed(self, items: list[_Item], written: dict[int, int]) -> None:
        timed: dict[str, list[TimedEvent]] = {}
        for i in items:
            seq = written.get(id(i))
            if seq is not None:
                timed.setdefault(i.session_id, []).append(
                    TimedEvent(seq, i.topic, i.payload, i.mono_ns, i.wall_ms))
        for sid, timed_events in timed.items():
            self._notify(self._timed_callbacks, sid, timed_events)

    def _notify(self, callbacks: list[Any], sid: str, events: list[Any]) -> None:
        for cb in list(callbacks):
            try:
                cb(sid, events)
            except Exception:  # noqa: BLE001 - one bad listener must not stop recording
                self.callback_errors += 1
                log.exception("on_committed callback failed")

    def _ack(self, items: list[_Item]) -> None:
        """Tell each producer that its stamped messages of ``items`` are done with (the batch
        is committed, or what of it was refused is logged and counted)."""
        stamped: dict[tuple[str, str], list[int]] = {}
        for i in items:
            if i.producer is not None and i.producer_seq is not None \
                    and i.producer not in self._own:  # no one waits for an ack of one's own
                stamped.setdefault((i.session_id, i.producer), []).append(i.producer_seq)
        for (sid, producer), seqs in stamped.items():
            try:
                self._acks.send(sid, producer, seqs)
            except Exception:  # noqa: BLE001 - the producer sends them again; never stop
                log.warning("ack to %s failed", producer, exc_info=True)
                continue
            self.acks += 1
        for sid in {sid for sid, _ in stamped if sid in self._ended}:
            self._acks.forget(sid)  # a late trust or control declares it again

    def _commit_retrying(self, items: list[_Item], written: dict[int, int],
                         ) -> tuple[Committed, list[tuple[str, str]]]:
        """Commit, retrying with back-off while the database is unavailable (locked, I/O), at
        once when a session ended between reading its status and writing its events, and once
        with every stamp checked when the unique stamp index refused one (another recorder on
        the same database stored it meanwhile)."""
        delay = 0.05
        check_all = False
        while True:
            with self._cond:
                self.commit_attempts += 1
            try:
                return self._commit(items, written, check_all=check_all)
            except repo.SessionEnded as ended:  # the next attempt refuses that session's events
                self._ended[ended.session_id] = ended.status
            except IntegrityError:
                if check_all:
                    raise
                check_all = True
            except OperationalError as exc:
                log.warning("recorder could not commit %d events (retrying in %.2fs): %s",
                            len(items), delay, exc)
                time.sleep(delay)
                delay = min(delay * 2, 2.0)

    def _commit(self, items: list[_Item], written: dict[int, int], *, check_all: bool = False,
                ) -> tuple[Committed, list[tuple[str, str]]]:
        """Write ``items`` in one transaction; return what was committed and the rejections
        (reason, detail) of what was not: sessions not in the database, and the events of
        stopped or finished sessions other than :data:`AFTER_END`. Resent messages and copies
        of messages written ahead (all stamped ones with ``check_all``) whose stamp is stored
        already are left out. ``written`` gets ``id(item) -> seq`` of what was committed.

        One status query, one ``executemany`` INSERT for all sessions of the batch (Core, not
        the ORM) and the commit: the seqs come from the recorder's own count of each session
        (:attr:`_last_seq`, read from the log once), not from an UPDATE per session. The INSERT
        itself checks that the session is still live (:func:`repo.insert_events`), and the
        unique ``(session_id, seq)`` index refuses a seq another writer took meanwhile: the
        count is then read again and the batch retried (:meth:`_commit_retrying`).

        A batch of nothing but bus copies of messages written ahead here (known stored, of
        sessions not seen ended) needs no transaction at all."""
        if not check_all and self._ahead and all(
                i.done is None and not i.resent and i.session_id not in self._ended
                and (i.producer, i.producer_seq) in self._ahead for i in items):
            with self._cond:
                self.own_copies += len(items)
            return {}, []
        by_session = _by_session(items)
        rejected: list[tuple[str, str]] = []
        conn = self._connection()
        try:
            trans = conn.begin()
        except BaseException:
            self._drop_connection()
            raise
        try:
            # SQLite's INSERT checks each session's status itself (repo.insert_events), so a
            # session seen live before is not asked again; PostgreSQL reads (and holds) them
            seen_live = self._live if conn.dialect.name == "sqlite" else set()
            ask = [sid for sid in by_session
                   if sid not in self._ended and sid not in seen_live]
            status = repo.session_statuses(conn, ask, lock=True)
            status.update({sid: "running" for sid in by_session if sid in seen_live})
            self._ended.update({sid: st for sid, st in status.items()
                                if st in FINAL_STATUSES})
            keep: dict[str, list[_Item]] = {}
            for sid, group in by_session.items():
                ended = self._ended.get(sid)
                if ended is None and sid not in status:
                    rejected += [(UNKNOWN_SESSION,
                                  f"session {sid!r} is not in the database")] * len(group)
                    continue
                if ended is not None:
                    rejected += [(SESSION_ENDED, f"session {sid!r} is {ended}: its "
                                  f"{i.topic} is refused") for i in group if not _after_end(i)]
                    group = [i for i in group if _after_end(i)]
                group = self._new_only(conn, sid, group, check_all)
                if group:
                    keep[sid] = group
            unknown = [sid for sid in keep if sid not in self._last_seq]
            if unknown:
                found = repo.last_seqs(conn, unknown)
                self._last_seq.update({sid: found.get(sid, 0) for sid in unknown})
            seqs: dict[str, list[int]] = {}
            live: list[dict[str, Any]] = []
            after_end: list[dict[str, Any]] = []
            for sid, group in keep.items():
                first = self._last_seq[sid] + 1
                seqs[sid] = list(range(first, first + len(group)))
                rows = after_end if sid in self._ended else live
                rows += [{"session_id": sid, "seq": seq, "mono_ns": i.mono_ns,
                          "wall_ms": i.wall_ms, "topic": i.topic, "payload": i.payload,
                          "producer": i.producer, "producer_seq": i.producer_seq,
                          "image": i.image}
                         for seq, i in zip(seqs[sid], group, strict=True)]
            if _insert_live(conn, live) < len(live):
                self._raise_ended(conn, {r["session_id"] for r in live})
            repo.insert_events(conn, after_end, live_only=False)
            trans.commit()
        except BaseException as exc:
            self._last_seq.clear()  # read again: another writer may have taken seqs
            self._live.clear()  # and the statuses
            try:
                trans.rollback()
            except Exception:  # noqa: BLE001 - the connection is dropped below
                log.debug("rollback failed", exc_info=True)
                self._drop_connection()
            if isinstance(exc, DBAPIError) and not isinstance(exc, IntegrityError):
                self._drop_connection()  # locked, I/O, a server gone: a new one next time
            raise
        for sid, s in seqs.items():
            self._last_seq[sid] = s[-1]
        self._live.update(sid for sid in seqs if sid not in self._ended)
        if len(self._last_seq) > LAST_SEQ_CACHE or len(self._live) > LAST_SEQ_CACHE:
            self._last_seq.clear()
            self._live.clear()
        committed = {sid: [(seq, i.topic, i.payload) for seq, i in zip(s, keep[sid],
                                                                      strict=True)]
                     for sid, s in seqs.items()}
        written.update({id(i): seq for sid, s in seqs.items()
                        for seq, i in zip(s, keep[sid], strict=True)})
        return committed, rejected

    def _connection(self) -> Connection:
        """The writer thread's own connection (opened on first use and after a failure): a
        batch is one ``begin`` and ``commit`` on it, no ORM session nor pool checkout per
        batch (their bookkeeping was a third of the writer's Python time at 50 tablets)."""
        conn = self._conn
        if conn is None:
            conn = self._conn = self._engine.connect()
        return conn

    def _drop_connection(self) -> None:
        conn, self._conn = self._conn, None
        if conn is not None:
            try:
                conn.close()
            except Exception:  # noqa: BLE001 - a broken connection may not close cleanly
                log.debug("closing the writer's connection failed", exc_info=True)

    @staticmethod
    def _raise_ended(conn: Any, session_ids: set[str]) -> None:
        """The live INSERT skipped rows: a session ended after the status query. Raise
        :class:`repo.SessionEnded` for it (the batch is retried without its events)."""
        for sid, st in repo.session_statuses(conn, sorted(session_ids)).items():
            if st in FINAL_STATUSES:
                raise repo.SessionEnded(sid, st)
        raise repo.UnknownSession(f"one of sessions {sorted(session_ids)} is gone")

    def _new_only(self, conn: Connection, sid: str, group: list[_Item],
                  check_all: bool) -> list[_Item]:
        """``group`` without the stamped messages stored already (or twice in ``group``).

        The bus copy of a message written ahead here is known stored (:attr:`_ahead`) without
        a query: at study load that was a SELECT per advice and control (issue 19)."""
        if self._ahead and not check_all:
            known = [i for i in group if i.done is None and not i.resent
                     and (i.producer, i.producer_seq) in self._ahead]
            if known:  # left in _ahead (a retried batch finds them again), evicted by age
                with self._cond:
                    self.own_copies += len(known)
                group = [i for i in group if not any(i is k for k in known)]
        check = [i for i in group if i.producer is not None and i.done is None
                 and (i.resent or check_all or i.producer in self._own)]
        if not check:
            return group
        stored = repo.stored_stamps(conn, session_id=sid, stamps=[
            (i.producer, i.producer_seq) for i in check
            if i.producer is not None and i.producer_seq is not None])
        out: list[_Item] = []
        for i in group:
            stamp = (i.producer, i.producer_seq)
            if i.producer is not None and stamp in stored:
                with self._cond:
                    if i.producer in self._own and not i.resent:
                        self.own_copies += 1
                    else:
                        self.duplicates += 1
                continue
            if i.producer is not None and i.producer_seq is not None:
                stored.add((i.producer, i.producer_seq))  # a second copy in this batch
            out.append(i)
        return out


#: What a stopped or finished session still records: its ``control`` messages (the study
#: server's own: it puts a ``stop`` on the bus after the status change, so that every service
#: frees the session, and a ``start`` published just before a quick stop may arrive after that
#: change) and ``trust`` (the learner's summary of an episode, sent on its last transition at the
#: same time as robot_sim sends the ``episode`` that finishes the session, so it may come after).
AFTER_END = (Topic.CONTROL.value, Topic.TRUST.value)


def _after_end(item: _Item) -> bool:
    """Whether a stopped or finished session still takes ``item`` (see :data:`AFTER_END`)."""
    return item.topic in AFTER_END


_LIVE_SQL: dict[str, tuple[str, Callable[[Any], tuple[Any, ...]], int]] = {}
"""Dialect name -> the SQL of :data:`repo._INSERT_LIVE_EVENTS`, a getter of its parameters
from a row and where the payload is among them."""


def _insert_live(conn: Connection, rows: list[dict[str, Any]]) -> int:
    """:func:`repo.insert_events` (``live_only``) for the writer's rows: on SQLite its
    statement, compiled once, goes to the driver's ``executemany`` with the rows as lists
    and each payload serialised as SQLAlchemy's JSON type does (``json.dumps``), without
    SQLAlchemy's per-row bind processing nor its execution context (14 % and 8 % of the
    server's Python time at 50 tablets); a driver error is raised as SQLAlchemy would raise it
    (``IntegrityError``, ``OperationalError``: :meth:`Recorder._commit_retrying` tells them
    apart). Elsewhere as it is."""
    if not rows:
        return 0
    if conn.dialect.name != "sqlite":
        return repo.insert_events(conn, rows, live_only=True)
    compiled = _LIVE_SQL.get("sqlite")
    if compiled is None:
        c = repo._INSERT_LIVE_EVENTS.compile(dialect=conn.dialect)
        order = tuple(c.positiontup or ())
        assert order.count("payload") == 1, order
        compiled = _LIVE_SQL["sqlite"] = (c.string, itemgetter(*order), order.index("payload"))
    sql, get, at = compiled
    dumps = conn.dialect._json_serializer or _json_text
    params = []
    for r in rows:
        row = list(get(r))
        row[at] = dumps(row[at])
        params.append(row)
    dbapi = conn.dialect.loaded_dbapi
    try:
        return int(conn.connection.dbapi_connection.executemany(  # type: ignore[union-attr]
            sql, params).rowcount)
    except dbapi.Error as err:
        raise DBAPIError.instance(sql, params, err, dbapi.Error, dialect=conn.dialect,
                                  ismulti=True) from err


def _json_text(value: Any) -> str:
    """A payload's JSON text for the writer's INSERT: pydantic-core's serializer, compact
    (a fifth of ``json.dumps``'s time, which was 13 % of the writer's Python at 50 tablets);
    ``json.dumps`` for what it refuses (a lone surrogate). The same values as ``json.dumps``
    writes, read back alike; only the whitespace differs, and non-ASCII is written as UTF-8
    instead of ``\\u`` escapes."""
    try:
        return to_json(value).decode()
    except ValueError:
        return json.dumps(value)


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
