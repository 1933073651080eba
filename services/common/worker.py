"""The loop every service runs: one thread takes its messages straight from Zenoh, one fires
its deadlines.

Zenoh queues a subscriber's samples in a bounded FIFO channel on its own side (in Rust,
without the GIL) and the worker thread takes them from there: no Python callback thread and no
second queue between Zenoh and the code that handles the message. That hop (two Python threads
handing the GIL over for every sample) cost 25-45 % more CPU per message in an echo test
(``bench/bench_zenoh_io.py``; docs/PERFORMANCE.md has the figures).

The channel holds the service's busiest topic (``lunaa/v1/*/<topic>``), or, for a service that
must see several topics in the order one publisher sent them, all of them: the channel then
subscribes to every session topic and skips the others by their key before decoding (and
every play's session, ``play-...``: ``lunaa play``'s replays are for the dashboard only) (Zenoh
orders per publisher and priority only, so separate subscribers could hand a robot's
``transition`` and its next ``state`` over in either order). Skipping is not free (each
sample still crosses the network and enters Python), so rare topics of a service whose busy
topics come from other publishers go to ordinary Zenoh callbacks (``side_topics``), which
process them under the same lock.

A service whose input is small and on a human's path can run ``inline`` instead (cue_fusion):
its one subscriber is handled by callback (on the Python thread zenoh-python gives each
callback subscriber), in the order the samples come, without the further hand-off to a worker
thread (one thread wake-up less per message), and never batched.

The worker knows when more input is already queued, so a node can let Zenoh batch what it
sends and send only the last message of a burst express (which flushes the batch): on a busy
service one network write per burst instead of one per message, at human pace every message
at once.
"""

from __future__ import annotations

import logging
import math
import threading
from collections.abc import Callable, Collection
from typing import Protocol

import zenoh

from services.common.bus import RejectCounter
from services.common.keys import (
    ALL_SESSIONS_WILDCARD,
    PLAY_KEY_START,
    SessionKey,
    topic_wildcard,
)
from services.common.messages import DecodeError, Message, Rejected, decode_sample, now_ms

log = logging.getLogger(__name__)

#: Samples Zenoh may hold for a worker that is behind. When the channel is full Zenoh waits
#: (back-pressure, as congestion control BLOCK does): nothing is dropped.
CHANNEL_CAPACITY = 8192
#: Longest sleep of the deadline thread, which is also how quickly ``stop`` is noticed.
IDLE_WAIT_S = 0.1


class Inbox:
    """The samples of one subscriber, taken by the thread that handles them."""

    def __init__(self, session: zenoh.Session, key_expr: str, *,
                 capacity: int = CHANNEL_CAPACITY,
                 allowed_origin: zenoh.Locality = zenoh.Locality.ANY) -> None:
        self._sub = session.declare_subscriber(key_expr, zenoh.handlers.FifoChannel(capacity),
                                               allowed_origin=allowed_origin)
        # recv() on the handler, not on the subscriber: the subscriber can then be undeclared
        # from another thread, which ends a waiting recv().
        self._channel = self._sub.handler
        self._closed = False

    def get(self) -> zenoh.Sample | None:
        """The next sample, waiting for it; ``None`` once the inbox is closed."""
        try:
            return self._channel.recv()
        except zenoh.ZError:  # "channel is empty and closed"
            return None

    def poll(self) -> zenoh.Sample | None:
        """The next sample if one is queued, else ``None`` (never waits)."""
        try:
            return self._channel.try_recv()
        except zenoh.ZError:
            return None

    def close(self) -> None:
        """Stop receiving; a thread waiting in :meth:`get` gets ``None``."""
        if not self._closed:
            self._closed = True
            self._sub.undeclare()


class Node(Protocol):
    """What a service gives its :class:`Worker`."""

    rejects: RejectCounter
    lock: threading.RLock
    """Held while the worker processes a message and while deadlines fire; a node's Zenoh
    callbacks (queries, liveliness) take it too when they touch the sessions."""

    def process(self, key: SessionKey, msg: Message, more: bool) -> float | None:
        """Handle one valid message and send what follows from it, batched when ``more`` (more
        input is queued), else express. Raise ``Rejected`` for a message that does not fit.
        Return the deadline (epoch ms) it set, if any, so the deadline thread wakes for it."""
        ...

    def tick(self, now: float) -> float | None:
        """Fire the deadlines due at ``now`` (epoch ms); return the next one (epoch ms)."""
        ...


def subscriptions(topics: Collection[str], *, side_topics: Collection[str] = (),
                  key_expr: str | None = None) -> tuple[str, ...]:
    """The key expressions a :class:`Worker` of these arguments subscribes to: its channel's
    (``key_expr``, default the one topic's wildcard, else every session topic), then one per
    side topic. A service declares them once (its node module's ``SUBSCRIBES``, with its
    outbox's acks); the secure stack's ACL is made from that (services/secure.py; checked by
    tests/test_acl.py)."""
    names = sorted(str(t) for t in topics)
    if key_expr is None:
        key_expr = topic_wildcard(names[0]) if len(names) == 1 else ALL_SESSIONS_WILDCARD
    return (key_expr, *(topic_wildcard(str(t)) for t in side_topics))


class Worker:
    """Runs a :class:`Node`: its input topics of every session, its deadlines, its rejects."""

    def __init__(self, session: zenoh.Session, node: Node, topics: Collection[str], *,
                 name: str, side_topics: Collection[str] = (), key_expr: str | None = None,
                 capacity: int = CHANNEL_CAPACITY,
                 allowed_origin: zenoh.Locality = zenoh.Locality.ANY,
                 idle_wait_s: float = IDLE_WAIT_S, inline: bool = False,
                 drain: Callable[[], object] | None = None) -> None:
        """``key_expr`` (default: the one topic's wildcard, else every session topic) is what
        the channel subscribes to; of what it brings only ``topics`` are taken.
        ``idle_wait_s``: the longest the deadline thread sleeps with no deadline due (so also
        how soon a ``stop`` is noticed); an earlier deadline wakes it.
        ``inline``: no channel; that one subscriber's samples are handled by its callback (on
        the subscriber's own callback thread), in the order they come (a service whose input
        is small and on a human's path: no further hand-off to a worker thread; never
        batched, since nothing says whether more is queued), and :meth:`serve` only waits for
        the end.
        ``drain``: called, without the node's lock, once the input queued is handled and at every
        wake of the deadline thread: the service's outbox takes its queued acks, with no thread
        woken for each, and declares the publishers prepared
        (:meth:`~services.common.outbox.Outbox.when_idle`)."""
        self.node = node
        self.name = name
        self.topics = frozenset(str(t) for t in topics)
        key_expr = subscriptions(self.topics, key_expr=key_expr)[0]
        self._ended = threading.Event()
        self.inbox: Inbox | None = None
        self._inline: zenoh.Subscriber[None] | None = None
        if inline:
            self._inline = session.declare_subscriber(key_expr, self._on_inline_sample,
                                                      allowed_origin=allowed_origin)
        else:
            self.inbox = Inbox(session, key_expr, capacity=capacity,
                               allowed_origin=allowed_origin)
        self._side = [session.declare_subscriber(topic_wildcard(str(t)), self._on_side_sample,
                                                 allowed_origin=allowed_origin)
                      for t in side_topics]
        self.idle_wait_s = idle_wait_s
        self.drain = drain
        self.plays_ignored = 0
        """Samples of plays' sessions (``lunaa play``, ``play-...``) skipped by their key: not
        rejects, and never logged one by one (the dashboard shows plays)."""
        self._wake = threading.Event()
        self._planned_ms = math.inf  # when the deadline thread will look next

    # --- messages ------------------------------------------------------------------------
    def _take(self, wait: bool) -> tuple[SessionKey, Message] | None:
        """The next valid message of our topics; ``None`` when closed (or, without ``wait``,
        when nothing is queued). Other topics are skipped by key, bad payloads rejected."""
        inbox = self.inbox
        assert inbox is not None
        while True:
            sample = inbox.get() if wait else inbox.poll()
            if sample is None:
                return None
            key = str(sample.key_expr)
            if key[key.rfind("/") + 1:] not in self.topics:
                continue
            if key.startswith(PLAY_KEY_START):  # a play's (lunaa play): no service serves it
                self.plays_ignored += 1
                continue
            try:
                return decode_sample(key, sample.payload)
            except DecodeError as err:
                self.node.rejects.reject_error(err, key)

    def _process(self, key: SessionKey, msg: Message, more: bool) -> None:
        rejects = self.node.rejects
        try:
            with self.node.lock:
                deadline = self.node.process(key, msg, more)
        except Rejected as err:
            rejects.reject(err.reason, str(err), f"{key.session_id}/{key.topic}")
            return
        except Exception as exc:  # noqa: BLE001 - one session must not stop the others
            rejects.log.exception("failed on %s/%s", key.session_id, key.topic)
            rejects.reject("handler_error", repr(exc), key.session_id)
            return
        if deadline is not None and deadline < self._planned_ms:
            self._wake.set()

    def submit(self, key: SessionKey, msg: Message) -> None:
        """Handle a message that did not come from Zenoh (e.g. the node's own sensor feed, which
        it also publishes but does not hear back), as the channel's messages are handled."""
        self._process(key, msg, more=False)

    def _on_side_sample(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        if key.startswith(PLAY_KEY_START):
            self.plays_ignored += 1
            return
        try:
            sk, msg = decode_sample(key, sample.payload)
        except DecodeError as err:
            self.node.rejects.reject_error(err, key)
            return
        self._process(sk, msg, more=False)

    def _on_inline_sample(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        if key[key.rfind("/") + 1:] in self.topics:
            self._on_side_sample(sample)
            self._drain()

    def _drain(self) -> None:
        if self.drain is None:
            return
        try:
            self.drain()
        except Exception as exc:  # noqa: BLE001 - keep serving
            self.node.rejects.log.exception("%s: draining the acks failed", self.name)
            self.node.rejects.reject("handler_error", repr(exc), "acks")

    def serve(self) -> None:
        """Handle messages until the inbox is closed (by :meth:`run`'s ``stop``)."""
        if self.inbox is None:  # inline: the subscriber's callback handles them
            self._ended.wait()
            return
        item = self._take(wait=True)
        while item is not None:
            following = self._take(wait=False)
            self._process(item[0], item[1], more=following is not None)
            if following is None:  # the input queued is handled: the acks queued meanwhile
                self._drain()
                following = self._take(wait=True)
            item = following

    # --- deadlines -----------------------------------------------------------------------
    def _deadlines(self, stop: threading.Event) -> None:
        """Fire due deadlines until ``stop``; then close the inbox, which ends :meth:`serve`."""
        idle = self.idle_wait_s
        wait_s = idle
        while not stop.is_set():
            self._planned_ms = now_ms() + 1000.0 * wait_s
            self._wake.wait(wait_s)
            self._wake.clear()
            # Looking now, until the next wait is planned: a deadline set in between must wake
            # that wait (compared with the old plan it would not, and would wait a whole idle).
            self._planned_ms = math.inf
            now = now_ms()
            try:
                with self.node.lock:
                    nxt = self.node.tick(now)
            except Exception as exc:  # noqa: BLE001 - keep firing the other deadlines
                self.node.rejects.log.exception("%s: deadline handling failed", self.name)
                self.node.rejects.reject("handler_error", repr(exc), "deadlines")
                nxt = None
            self._drain()
            wait_s = idle if nxt is None else min(idle, max(0.0, (nxt - now) / 1000.0))
        self._end()

    def run(self, stop: threading.Event) -> None:
        """Serve on this thread and fire deadlines on another until ``stop`` is set.

        If serving ends for another reason (the session closed under it), ``stop`` is set so
        that the deadline thread and the rest of the service end too."""
        timer = threading.Thread(target=self._deadlines, args=(stop,), daemon=True,
                                 name=f"{self.name}-deadlines")
        timer.start()
        try:
            self.serve()
        finally:
            stop.set()
            timer.join()
            self.close()

    def _end(self) -> None:
        """Make :meth:`serve` return: close the inbox (or, inline, stop the subscriber)."""
        if self.inbox is not None:
            self.inbox.close()
        elif self._inline is not None:
            self._inline.undeclare()
            self._inline = None
        self._ended.set()

    def close(self) -> None:
        """Undeclare the subscribers (the deadline thread ends with ``stop``)."""
        self._end()
        for sub in self._side:
            sub.undeclare()
        self._side = []
