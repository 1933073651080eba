"""No unrecorded steps: what a service sent is kept until a recorder has committed it.

Zenoh delivers reliably between live sessions, but a recorder killed by SIGKILL loses what it
had received and not yet committed, and what reached the router between its death and the
withdrawal of its liveliness token. So the producers keep what they send (learner and
robot_sim all of it, cue_fusion its ``certainty``; the study server writes its own ahead):

- :class:`Outbox` stamps every message with ``<producer> <seq>`` (the Zenoh attachment; the
  producer id is new at every process start, the seq counts over all its sessions) and keeps
  the messages of recorded sessions until a recorder's ``ack`` (sent after its commit) names
  them. When a recorder is back it sends what is still kept again, on
  ``lunaa/v1/resend/<session>/<topic>``, which only recorders subscribe to (no service takes a
  copy as new input); the recorder stores a stamp once (a unique index), so a copy of what the
  dead recorder had committed is acknowledged, not stored twice.
- :class:`SessionHolds` says which recorded sessions a service holds: while no recorder is
  alive, while more than :data:`OUTBOX_BOUND` of its messages of the session wait for their
  ack, and after a hold until every kept message of the session is acknowledged (so the
  record keeps its order). What is kept is bounded: a held session sends (almost) nothing.
  When a hold ends the service sends a :class:`~services.common.messages.Hold` (since, until,
  why), which the recorder stores and the dashboard shows.

Why not ``zenoh.ext``'s AdvancedPublisher / AdvancedSubscriber: their cache keeps the last N
samples per key whether or not anyone stored them, and gives the publisher no word of what
was stored, so it can neither hold a session on it nor know when to forget
(docs/ARCHITECTURE.md).
"""

from __future__ import annotations

import logging
import threading
import uuid
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

import zenoh

from services.common import bus
from services.common.keys import ack_wildcard, build_producer_id, build_resend_key
from services.common.messages import (
    Ack,
    DecodeError,
    Hold,
    HoldReason,
    Message,
    decode_sample,
    encode,
    now_ms,
)

if TYPE_CHECKING:
    from services.common.recorder_watch import RecorderWatch

log = logging.getLogger(__name__)

#: Messages of one session a service may have sent without an ack before it holds the session.
OUTBOX_BOUND = 256
#: Acks the channel holds until drained (Zenoh waits when it is full: none is dropped). Drained
#: at least every 0.1 s, this is minutes of acks at study load.
ACK_CAPACITY = 8192
NO_RECORDER: HoldReason = "no_recorder"
UNACKNOWLEDGED: HoldReason = "unacknowledged"


def stamp(producer: str, seq: int) -> bytes:
    """The attachment that names a message: ``b"<producer> <seq>"``."""
    return f"{producer} {seq}".encode()


def parse_stamp(attachment: zenoh.ZBytes | bytes | None) -> tuple[str, int] | None:
    """``(producer, seq)`` of a stamped sample; None for an unstamped or malformed one."""
    if attachment is None:
        return None
    raw = attachment if isinstance(attachment, bytes) else attachment.to_bytes()
    try:
        producer, seq = raw.decode().split(" ")
        n = int(seq)
    except (UnicodeDecodeError, ValueError):
        return None
    if not producer or len(producer) > 160 or not 1 <= n < 2**63:
        return None
    return producer, n


class Outbox:
    """Sends a service's messages (as :class:`~services.common.bus.Publishers` does, same
    QoS), stamped, and keeps those of the sessions it was told to keep until acknowledged.

    Acks are heard once :meth:`listen` is called (a service's ``main``; a node built without
    Zenoh, as bench/bench_nodes.py does, never listens and keeps nothing, since no recorder is
    ever seen). They queue in a Zenoh FIFO channel (filled in Rust, without the GIL) and are
    taken when :meth:`drain_acks` is called: the service's :class:`~services.common.worker.Worker`
    does after the input it handled and at every wake of its deadline thread (at least every
    ``idle_wait_s``, 0.1 s), so no Python thread wakes for each ack (a callback subscriber's
    own thread did before: at 50 tablets about one ack per advice round and service).
    ``on_acked(session_id)`` runs on the draining thread, without the node's lock, after an ack
    freed some of a session's messages. Thread-safe."""

    def __init__(self, z: zenoh.Session, service: str, instance: str,
                 on_acked: Callable[[str], None] | None = None,
                 rejects: bus.RejectCounter | None = None,
                 keep_topics: frozenset[str] | None = None,
                 last_topics: frozenset[str] = frozenset()) -> None:
        self.z = z
        self.keep_topics = keep_topics
        self.last_topics = last_topics
        """Of these topics the last message sent per session is remembered with its stamp, to
        be put again as it was (:meth:`send_again`); robot_sim's ``camera`` and ``state``."""
        self._last: dict[str, dict[str, tuple[Message, int]]] = {}
        """Only these topics are kept (None: all); cue_fusion keeps its ``certainty``, not its
        30-per-second face frames."""
        self.rejects = rejects or bus.RejectCounter(service, logger=log)
        """Bad acks are counted (and logged) here: the service's own counter."""
        self.producer = build_producer_id(service, instance, uuid.uuid4().hex[:8])
        self.pubs = bus.Publishers(z)
        self.on_acked = on_acked
        self._lock = threading.Lock()
        self._seq = 0
        self._keep: set[str] = set()
        self._kept: dict[str, dict[int, Message]] = {}
        """Session -> seq -> message not yet acknowledged, in the order sent."""
        self.resent = 0
        self._sub: zenoh.Subscriber[Any] | None = None
        self._acks: Any = None
        """The ack subscriber's FIFO channel (:meth:`drain_acks` takes from it)."""

    def listen(self) -> None:
        """Subscribe to the recorders' acks of this producer, and of no other (before a
        recorder is watched for): ``lunaa/v1/*/ack/<producer>``; :meth:`drain_acks` takes
        them."""
        if self._sub is None:
            self._sub = self.z.declare_subscriber(ack_wildcard(self.producer),
                                                  zenoh.handlers.FifoChannel(ACK_CAPACITY))
            self._acks = self._sub.handler

    # --- sending -----------------------------------------------------------------------
    def keep(self, session_id: str) -> None:
        """Keep what is sent in this session until a recorder acknowledges it."""
        with self._lock:
            self._keep.add(session_id)

    def send(self, message: Message, *, batch: bool = False) -> None:
        sid = message.session_id
        with self._lock:
            self._seq += 1
            seq = self._seq
            if sid in self._keep and (self.keep_topics is None
                                      or message.topic in self.keep_topics):
                self._kept.setdefault(sid, {})[seq] = message
            if message.topic in self.last_topics:
                self._last.setdefault(sid, {})[message.topic] = (message, seq)
        self.pubs.send(message, batch=batch, attachment=stamp(self.producer, seq))

    def prepare(self, session_id: str, topics: tuple[str, ...], *, batch: bool = False) -> None:
        """Have the session's publishers of ``topics`` declared at the next :meth:`when_idle`
        (a service calls it at a session's start; bus.Publishers.prepare_later)."""
        self.pubs.prepare_later(session_id, topics, batch=batch)

    def when_idle(self) -> None:
        """What a service's worker does once the input queued is handled, and its deadline
        thread at every wake (the Worker's ``drain``): take the acks queued
        (:meth:`drain_acks`), then declare the publishers prepared (:meth:`prepare`)."""
        self.drain_acks()
        self.pubs.declare_prepared()

    def send_again(self, session_id: str, topics: tuple[str, ...]) -> int:
        """Put the last message of each of ``topics`` (of :attr:`last_topics`) sent in the
        session again on its own key, as it was: the same payload and stamp, so a recorder that
        stored it acknowledges the copy without storing it twice and a receiver that had it can
        tell it is the same message. Return how many were put."""
        with self._lock:
            last = self._last.get(session_id, {})
            todo = [last[t] for t in topics if t in last]
        for i, (message, seq) in enumerate(todo):
            self.pubs.send(message, batch=i < len(todo) - 1,
                           attachment=stamp(self.producer, seq))
        return len(todo)

    def forget(self, session_id: str) -> None:
        """The session ended here: undeclare its publishers and keep nothing new of it (what is
        kept stays until acknowledged: a session's last messages are recorded too)."""
        with self._lock:
            self._keep.discard(session_id)
            self._last.pop(session_id, None)
        self.pubs.forget(session_id)

    def pending(self, session_id: str) -> int:
        """Messages of the session sent and not acknowledged yet."""
        with self._lock:
            return len(self._kept.get(session_id, ()))

    def resend(self) -> int:
        """Send every kept message again, for recorders only, in the order first sent; return
        how many. A recorder that stored one already acknowledges it without storing it."""
        with self._lock:
            todo = sorted((seq, m) for kept in self._kept.values() for seq, m in kept.items())
        for seq, m in todo:
            qos = bus.TOPIC_QOS[m.topic]
            key = build_resend_key(m.session_id, m.topic)
            self.z.put(key, encode(m), encoding=bus.encoding_for(key),
                       congestion_control=qos.congestion_control, priority=qos.priority,
                       attachment=stamp(self.producer, seq))
        if todo:
            self.resent += len(todo)
            log.info("%s sent %d unacknowledged messages again for the recorder", self.producer,
                     len(todo))
        return len(todo)

    # --- acknowledgements --------------------------------------------------------------
    def drain_acks(self) -> int:
        """Take every ack queued now (never waits); return how many. Each frees what it names;
        then ``on_acked`` runs once per session that got some of its messages freed. Bad acks
        are counted and logged (:attr:`rejects`). Any thread may call it."""
        channel = self._acks
        if channel is None:
            return 0
        n = 0
        freed: list[str] = []
        while True:
            try:
                sample = channel.try_recv()
            except zenoh.ZError:  # closed (undeclared)
                break
            if sample is None:
                break
            n += 1
            sid = self._on_ack(sample)
            if sid is not None and sid not in freed:
                freed.append(sid)
        if self.on_acked is not None:
            for sid in freed:
                try:
                    self.on_acked(sid)
                except Exception:  # noqa: BLE001 - the other sessions' acks still count
                    log.exception("on_acked failed for session %s", sid)
        return n

    def _on_ack(self, sample: zenoh.Sample) -> str | None:
        """Free what one ack names; return its session if it freed some of it."""
        try:
            _, ack = decode_sample(str(sample.key_expr), sample.payload)
        except DecodeError as err:
            self.rejects.reject_error(err, str(sample.key_expr))
            return None
        if not isinstance(ack, Ack) or ack.producer != self.producer:
            self.rejects.reject("producer_mismatch", f"an ack for {getattr(ack, 'producer', '?')!r}"
                                f" on {self.producer!r}'s key", str(sample.key_expr))
            return None
        sid = ack.session_id
        with self._lock:
            kept = self._kept.get(sid)
            if not kept:
                return None
            for seq in ack.seqs:
                kept.pop(seq, None)
            if not kept:
                del self._kept[sid]
        return sid

    def undeclare(self) -> None:
        if self._sub is not None:
            self._sub.undeclare()
            self._sub = None
            self._acks = None


@dataclass
class Held:
    """A session a service holds: since when, why, and whether the experimenter had paused it
    (then it stays paused when the hold ends)."""

    since_ms: float
    reason: HoldReason
    was_paused: bool


class SessionHolds:
    """Which recorded sessions a service holds (see the module docstring); the service pauses
    and resumes them, this class decides and remembers.

    A session is *recorded* when it started while a recorder had been seen
    (:attr:`RecorderWatch.seen`): a service run without any recorder (a test of one service, a
    demo without the study server) keeps playing and keeps nothing."""

    def __init__(self, service: str, instance: str, outbox: Outbox,
                 bound: int = OUTBOX_BOUND) -> None:
        self.service = service
        self.instance = instance
        self.outbox = outbox
        self.bound = bound
        self.recorder: RecorderWatch | None = None
        self.recorded: set[str] = set()
        self.held: dict[str, Held] = {}

    def start(self, session_id: str) -> None:
        """A session starts here: recorded (and its messages kept) if a recorder was seen."""
        if self.recorder is not None and self.recorder.seen:
            self.recorded.add(session_id)
            self.outbox.keep(session_id)

    def stop(self, session_id: str) -> None:
        self.recorded.discard(session_id)
        self.held.pop(session_id, None)

    def reason(self, session_id: str) -> HoldReason | None:
        """Why the session must be held now, or None."""
        if session_id not in self.recorded:
            return None
        if self.recorder is not None and not self.recorder.alive:
            return NO_RECORDER
        n = self.outbox.pending(session_id)
        return UNACKNOWLEDGED if n > (0 if session_id in self.held else self.bound) else None

    def hold(self, session_id: str, reason: HoldReason, was_paused: bool) -> None:
        self.held[session_id] = Held(now_ms(), reason, was_paused)
        log.warning("%s holds session %s: %s", self.service, session_id,
                    "no recorder is alive" if reason == NO_RECORDER else
                    f"more than {self.bound} messages wait for the recorder's ack")

    def release(self, session_id: str) -> tuple[Held, Hold]:
        """End the hold; return it and the :class:`Hold` record to send."""
        h = self.held.pop(session_id)
        log.warning("%s lets session %s go on (held %.1f s)", self.service, session_id,
                    (now_ms() - h.since_ms) / 1000.0)
        return h, Hold(session_id=session_id, service=self.service, instance=self.instance,
                       reason=h.reason, since_ms=h.since_ms, until_ms=now_ms())


class _Pausable(Protocol):
    paused: bool

    def pause(self) -> None: ...


class HoldingNode:
    """What the learner's and robot_sim's nodes share about holds: the recorder watch's
    callback, the acks' callback, and the decision to hold or let go on (under the node's
    lock). A node gives ``pubs`` (its :class:`Outbox`), ``holds``, ``lock`` and ``sessions``,
    and says how a session goes on after a hold (:meth:`_go_on`)."""

    pubs: Outbox
    holds: SessionHolds
    lock: Any
    sessions: Mapping[str, _Pausable]

    @property
    def recorder(self) -> RecorderWatch | None:
        """Set by the service's ``main``: sessions started under a recorder hold while none is
        alive."""
        return self.holds.recorder

    @recorder.setter
    def recorder(self, watch: RecorderWatch | None) -> None:
        self.holds.recorder = watch

    @property
    def recorded(self) -> set[str]:
        """Sessions started while a recorder was alive."""
        return self.holds.recorded

    @property
    def held_for_recorder(self) -> dict[str, Held]:
        """Sessions held now (one the experimenter had paused stays paused when it ends)."""
        return self.holds.held

    def on_recorder(self, alive: bool) -> None:
        """No recorder: hold every recorded session. A recorder (back, or a new one): send it
        what no recorder acknowledged; each session goes on once all it sent is acknowledged."""
        with self.lock:
            if alive:
                self.pubs.resend()
            for sid in self.recorded & set(self.sessions):
                self._check_hold(sid)

    def _on_acked(self, sid: str) -> None:
        if sid in self.holds.held:  # the ack may let a held session go on
            with self.lock:
                self._check_hold(sid)

    def _check_hold_if_full(self, sid: str) -> None:
        """After sending: hold the session if too much of it waits for acks."""
        if sid in self.holds.recorded and self.pubs.pending(sid) > self.holds.bound:
            self._check_hold(sid)

    def _check_hold(self, sid: str) -> None:
        """Hold the session or let it go on, as :class:`SessionHolds` says (under the lock)."""
        session = self.sessions.get(sid)
        if session is None:
            return
        reason = self.holds.reason(sid)
        held = sid in self.holds.held
        if reason is not None and not held:
            self.holds.hold(sid, reason, session.paused)
            session.pause()
        elif reason is None and held:
            h, record = self.holds.release(sid)
            self.pubs.send(record)
            if not h.was_paused:
                self._go_on(sid)

    def _go_on(self, sid: str) -> None:
        """Continue a session after its hold (the node's own way)."""
        raise NotImplementedError
