"""Zenoh adapter of the learner: many LearnerSessions in one process.

Several learner processes form a pool: the study server names each session's learner in its
controls (``Control.learner``, docs/ARCHITECTURE.md), and the others ignore that session.

A :class:`~services.common.worker.Worker` takes ``control``, ``state``, ``advice``,
``certainty`` and ``transition`` straight from one Zenoh channel on one thread, in the order
they arrived, and fires the advice / certainty deadlines on another, both under the node's
lock, so the algorithm itself needs no locks.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from typing import Any, NamedTuple

import zenoh

from services.common import bus
from services.common.keys import (
    ALL_SESSIONS_WILDCARD,
    SessionKey,
    Topic,
    liveliness_wildcard,
    service_acks_wildcard,
    topic_wildcard,
)
from services.common.lifecycle import SessionLifecycle
from services.common.liveliness import LiveServices
from services.common.messages import Control, Message, Rejected, State, now_ms
from services.common.outbox import HoldingNode, Outbox, SessionHolds
from services.common.ownership import Ownership
from services.common.recorder_watch import RecorderWatch
from services.common.settings import Settings
from services.common.worker import Worker, subscriptions
from services.learner.config import variant_config
from services.learner.session import LearnerSession, SessionRules

log = logging.getLogger("services.learner")
SERVICE = "learner"
#: The channel's topics, all in ONE channel: Zenoh orders per publisher (and, over the one link
#: to the router, in arrival order) only within one subscriber. The robot's ``transition`` must
#: never be seen after its next ``state``; the study server's ``control`` must come before its
#: next ``advice`` (a ``resume`` and the pending advice redelivered right after it). Taking
#: ``advice`` by callback instead (a thread of its own, 0064a86) lost the second of those: an
#: advice refused before its resume (tests/integration/test_faults.py failed 3 in 10 runs).
#: What two producers send has no order, cause or not: a start ``control`` (the server's) and
#: the robot's first ``state`` (robot_sim's) may come either way round (:data:`EARLY_STATE_MS`).
_INPUT_TOPICS = (Topic.CONTROL, Topic.STATE, Topic.ADVICE, Topic.CERTAINTY, Topic.TRANSITION)
#: That channel's key expression: every session topic (acks have a chunk more: not these).
#: What it brings besides those five (``camera``, about 1.2 pictures per decision, the
#: ``episode``, another learner's topics in a pool) is skipped by key before decoding.
_CHANNEL_KEY_EXPR = ALL_SESSIONS_WILDCARD
#: What the learner subscribes to: its worker's channel, its side topics and its outbox's own
#: acks. The secure stack's ACL is made from this (services/secure.py; checked by
#: tests/test_acl.py): a subscription it does not list gets nothing behind that router.
SUBSCRIBES = (*subscriptions(_INPUT_TOPICS, key_expr=_CHANNEL_KEY_EXPR),
              service_acks_wildcard(SERVICE))
#: How long a ``state`` of a session the learner has not started is kept for that session's
#: start (ms). A start and the robot's first state come from two producers over two links, so
#: the router may hand the state to the learner first (a thread of it late by a few ms on a
#: loaded host): Zenoh orders per publisher, not by cause. Kept that long, it is taken up
#: right after the start; past it, it is refused as ``unknown_session`` as it was at once before.
EARLY_STATE_MS = 10_000.0
#: At most this many states are kept so (the oldest goes first; each is refused then).
EARLY_STATES_KEPT = 1024
#: A session started this long ago without any ``state`` yet is logged at WARNING (once, with a
#: count): its start or its robot's first state may have been lost, and it waits for ever
#: unless its start is sent again (docs/PROTOCOL.md §3 control).
NO_STATE_WARN_MS = 10_000.0


class _Early(NamedTuple):
    state: State
    at_ms: float


#: The topics it puts (docs/PROTOCOL.md §2), the ACL's puts too.
PUBLISHES = (Topic.ADVICE_REQUEST, Topic.ACTION, Topic.TRUST, Topic.HOLD)
#: The queryable it declares (the tables of a session).
ANSWERS = (topic_wildcard(Topic.TABLES),)


#: The topics of a session's publishers declared at its start (the ones its first round sends;
#: ``episode`` and ``trust`` come at an episode's end, spread out).
_PREPARED = (Topic.ADVICE_REQUEST.value, Topic.ACTION.value)


def session_rules(protocol: Any, settings: Settings) -> tuple[SessionRules, bool, str]:
    """The learner's share of a protocol: advice phase, timeouts, rejection, default variant."""
    timeout = settings.learner.advice_timeout_ms or protocol.advice.timeout_ms
    n_states, n_actions = protocol.task_size()
    rules = SessionRules(advice_episodes=protocol.advice.episodes, advice_timeout_ms=timeout,
                         certainty_wait_ms=settings.learner.certainty_wait_ms,
                         n_states=n_states, n_actions=n_actions)
    return rules, bool(protocol.may_reject_advice), protocol.default_variant


class LearnerNode(HoldingNode):
    """All learner sessions of this process, fed by Zenoh and answering on Zenoh. Sessions
    started under a recorder hold while what they send might not be recorded
    (:class:`~services.common.outbox.HoldingNode`)."""

    def __init__(self, z: zenoh.Session, settings: Settings) -> None:
        self.z = z
        self.settings = settings
        self.rejects = bus.RejectCounter(SERVICE)
        self.pubs = Outbox(z, SERVICE, settings.instance, on_acked=self._on_acked,
                           rejects=self.rejects)
        """Sends stamped and keeps what a recorder has not acknowledged (common/outbox.py)."""
        self.holds = SessionHolds(SERVICE, settings.instance, self.pubs)
        """Sessions held while what is sent might not be recorded (no recorder alive, too
        much unacknowledged); they go on once everything kept is acknowledged."""
        self.sessions: dict[str, LearnerSession] = {}
        self.cue_fusion_alive = False
        self.cue_fusion: LiveServices | None = None
        """The live cue_fusion tokens (services/common/liveliness.py), set by :func:`main`."""
        self.deadlines: dict[str, float] = {}
        """Session -> its next advice / certainty deadline (ms)."""
        self.owners = Ownership("learner", settings.instance)
        """Sessions whose controls name another learner of the pool: ignored silently."""
        self.lifecycle = SessionLifecycle(
            self.owners, self.sessions, self.holds, start=self._started,
            reattach=self._reattach, pause=LearnerSession.pause,
            resume=lambda ls, c, now: ls.resume(now, handover=c.handover),
            stop=self._drop, free=self._free, started_again=lambda _sid: [])
        """What a ``control`` does to the sessions (services/common/lifecycle.py)."""
        self.lock = threading.RLock()
        """Held by the worker while it handles a message or fires deadlines, and by the tables
        queryable and the liveliness callback."""
        self.early: dict[str, _Early] = {}
        """Session -> a ``state`` that came before its start (:data:`EARLY_STATE_MS`), oldest
        first."""
        self.early_taken_up = 0
        """States taken up after their session's start had come later (logged at WARNING)."""
        self.no_state_yet: dict[str, float] = {}
        """Session -> when it started (ms), until its first state came (oldest first)."""
        self.stalled_starts = 0
        """Sessions without a state :data:`NO_STATE_WARN_MS` after their start (WARNING)."""

    # --- Zenoh callbacks ------------------------------------------------------------------
    def _on_query(self, q: zenoh.Query) -> None:
        key = bus.decode_query_key(q)
        with self.lock:
            ls = self.sessions.get(key.session_id)
            reply = ls.tables() if ls is not None else None
        if reply is None:
            q.reply_err(f"no learner session {key.session_id!r}".encode())
            return
        bus.answer(q, reply)

    def _on_cue_fusion(self, _key: str, _put: bool, _before: int, after: int) -> None:
        self.cue_fusion_alive = after > 0
        with self.lock:
            for ls in self.sessions.values():
                ls.expect_certainty = self.cue_fusion_alive
        log.info("cue_fusion %s", "available" if self.cue_fusion_alive
                 else "gone: advice gets b_i = 1 (decisions say b_i_source=default)")

    def _go_on(self, sid: str) -> None:
        """After a hold: a state that came meanwhile is answered now, an open request keeps
        its id (it is in the record, and the tablet has it) with its whole timeout again."""
        ls = self.sessions[sid]
        for out in ls.resume(now_ms(), ask_again=False):
            self.pubs.send(out)
        self._track(sid)  # its advice / certainty deadline runs again

    # --- worker side --------------------------------------------------------------------
    def _start(self, sid: str, c: Control) -> None:
        from services.protocols import load_protocol_cached  # the protocol files, validated

        try:
            protocol = load_protocol_cached(c.protocol or "", self.settings.protocol_dir)
        except Exception as exc:  # noqa: BLE001 - a bad protocol rejects this start only
            raise Rejected("bad_protocol", f"{c.protocol!r}: {exc}") from None
        rules, may_reject, default = session_rules(protocol, self.settings)
        variant = c.variant or default  # the study server's starts always name it
        config = variant_config(variant, reject_advice=may_reject, task=protocol.task)
        full = len(self.sessions) >= self.settings.learner.max_sessions
        if full and sid not in self.sessions:
            raise Rejected("too_many_sessions", f"{len(self.sessions)} sessions running")
        self.sessions[sid] = LearnerSession(sid, config, rules, seed=c.seed or 0,
                                            expect_certainty=self.cue_fusion_alive)
        self.holds.start(sid)
        log.info("session %s started: %s, variant %s", sid, c.protocol, config.variant)

    def _drop(self, sid: str) -> None:
        self.holds.stop(sid)
        if self.sessions.pop(sid, None) is not None:
            self.pubs.forget(sid)
        self.deadlines.pop(sid, None)
        self.early.pop(sid, None)
        self.lifecycle.forget(sid)
        self.no_state_yet.pop(sid, None)

    def _reattach(self, sid: str, c: Control, now: float) -> list[Message] | None:
        """Re-attach after a learner restart or a take-over: the session is made afresh
        (empty tables) and taken up at the step of the resume's handover (the robot does not
        send its state again); without one it waits for the robot's next state."""
        if c.command != "resume" or not c.protocol:
            return None
        if self.early.pop(sid, None) is not None:  # taken up by a start only, as before
            self.rejects.reject("unknown_session", f"state for unknown session {sid!r} (before "
                                "its re-attaching resume)", f"{sid}/{Topic.STATE}")
        self._start(sid, c)
        log.warning("session %s re-attached by resume%s: its tables start empty", sid,
                    f" (taken over from learner {c.replaces_learner})"
                    if c.replaces_learner else "")
        if c.handover is None:
            return []
        return self.sessions[sid].take_up(c.handover, now)

    def _free(self, sid: str, c: Control) -> None:
        if sid in self.sessions:  # the study server gave the session to another learner
            log.info("session %s now served by learner %s: freed here", sid, c.learner)
        self._drop(sid)

    @property
    def duplicate_starts(self) -> int:
        """Starts of a session running here by the same start: ignored (the lifecycle's)."""
        return self.lifecycle.duplicate_starts

    @property
    def _started_by(self) -> dict[str, tuple[Any, ...]]:
        return self.lifecycle.started_by

    def _started(self, sid: str, c: Control) -> list[Message]:
        """A start: the session is made (a start again of the one it runs by is ignored by the
        lifecycle), and a state of it that came first is taken up now."""
        self._start(sid, c)
        early = self.early.pop(sid, None)
        if early is None:
            self.no_state_yet.pop(sid, None)  # a start anew is at the end of the order
            self.no_state_yet[sid] = now_ms()
            return []
        now = now_ms()
        self.early_taken_up += 1
        log.warning("session %s: its first state came %.0f ms before its start (%d so far): "
                    "taken up now", sid, now - early.at_ms, self.early_taken_up)
        return self.sessions[sid].handle(early.state, now)

    def _warn_stalled(self, now: float) -> None:
        """Log (once each) the sessions without a state :data:`NO_STATE_WARN_MS` after their
        start."""
        waiting = self.no_state_yet
        while waiting:
            sid, at = next(iter(waiting.items()))
            if now - at < NO_STATE_WARN_MS:
                return
            del waiting[sid]
            self.stalled_starts += 1
            log.warning("session %s: no state from its robot %.0f s after its start (%d so far):"
                        " its start or first state may be lost; a start sent again gets it "
                        "going", sid, (now - at) / 1000, self.stalled_starts)

    def _keep_early(self, sid: str, msg: State, now: float) -> None:
        """Keep a state of a session not started here for its start (:data:`EARLY_STATE_MS`)."""
        self.early.pop(sid, None)  # a later one replaces it, at the end of the order
        self.early[sid] = _Early(msg, now)
        log.info("session %s: a state before its start, kept for it", sid)
        self._expire_early(now)

    def _expire_early(self, now: float) -> None:
        """Refuse kept states older than :data:`EARLY_STATE_MS` (and the oldest beyond
        :data:`EARLY_STATES_KEPT`) as ``unknown_session``: no start came for them."""
        early = self.early
        while early:
            sid, first = next(iter(early.items()))
            if now - first.at_ms < EARLY_STATE_MS and len(early) <= EARLY_STATES_KEPT:
                return
            del early[sid]
            self.rejects.reject("unknown_session", f"state for unknown session {sid!r} (no "
                                f"start within {EARLY_STATE_MS / 1000:g} s)",
                                f"{sid}/{Topic.STATE}")

    def handle(self, key: SessionKey, msg: Message, now: float) -> list[Message]:
        if isinstance(msg, Control):
            return self.lifecycle.control(key.session_id, msg, now)
        ls = self.sessions.get(key.session_id)
        if ls is None and self.owners.is_foreign(key.session_id):
            return []  # another learner's session
        if ls is None:
            if isinstance(msg, State):  # maybe before its start: kept for it a while
                self._keep_early(key.session_id, msg, now)
                return []
            raise Rejected("unknown_session", f"{key.topic} for unknown session "
                           f"{key.session_id!r}")
        if self.no_state_yet and isinstance(msg, State):
            self.no_state_yet.pop(key.session_id, None)
        return ls.handle(msg, now)

    def _track(self, sid: str) -> float | None:
        """Note the session's next deadline after it handled something; return it."""
        ls = self.sessions.get(sid)
        d = ls.next_deadline_ms() if ls is not None else None
        if d is None:
            self.deadlines.pop(sid, None)
        else:
            self.deadlines[sid] = d
        return d

    def process(self, key: SessionKey, msg: Message, more: bool) -> float | None:
        """Handle one message and publish the decisions that follow: batched while more input
        is queued, so that a busy learner spends its CPU on decisions rather than on one network
        write per message; express otherwise (the express one flushes the batch)."""
        sid = key.session_id
        try:
            for out in self.handle(key, msg, now_ms()):
                self.pubs.send(out, batch=more)
            if isinstance(msg, Control) and msg.command == "start" and sid in self.sessions:
                # what its first round sends, declared once the input queued is handled
                # (Outbox.prepare): when many sessions start at once, their first rounds come
                # at once too, and each declare held them up
                self.pubs.prepare(sid, _PREPARED)
        finally:
            self._check_hold_if_full(sid)
            deadline = self._track(sid)
            ls = self.sessions.get(sid)
            if ls is not None:  # after the put: the next decisions' draws (none waits for them)
                ls.draw_ahead()
        return deadline

    def tick(self, now: float) -> float | None:
        """Fire due deadlines; return the next one (ms).

        Only sessions with a deadline are looked at, so a message costs the same with 10 or
        10,000 sessions (min() over the deadlines runs in C). States kept for a start that has
        not come are refused once too old.
        """
        if self.early:
            self._expire_early(now)
        if self.no_state_yet:
            self._warn_stalled(now)
        if not self.deadlines:
            return None
        if min(self.deadlines.values()) <= now:
            for sid in [s for s, d in self.deadlines.items() if d <= now]:
                ls = self.sessions.get(sid)
                if ls is not None:
                    for out in ls.tick(now):
                        self.pubs.send(out)
                    self._check_hold_if_full(sid)
                    ls.draw_ahead()
                self._track(sid)
        return min(self.deadlines.values()) if self.deadlines else None


def main(settings: Settings, stop: threading.Event | None = None,
         on_ready: Callable[[LearnerNode], None] | None = None) -> None:
    """Run the learner service until ``stop`` is set; ``on_ready(node)`` once it is up."""
    stop = stop or threading.Event()
    with bus.open_session(settings.zenoh) as z:
        node = LearnerNode(z, settings)
        # REMOTE: the learner's own actions and requests do not come back to it
        worker = Worker(z, node, _INPUT_TOPICS, key_expr=_CHANNEL_KEY_EXPR,
                        name=SERVICE,
                        allowed_origin=zenoh.Locality.REMOTE, drain=node.pubs.when_idle)
        _subs = [
            bus.declare_queryable(z, key, node._on_query, node.rejects) for key in ANSWERS
        ]
        node.cue_fusion = LiveServices(z, liveliness_wildcard("cue_fusion"),
                                       on_change=node._on_cue_fusion, seed_timeout_s=1.0)
        node.cue_fusion_alive = bool(node.cue_fusion.tokens())
        node.pubs.listen()  # the recorder's acks, before the recorder is watched for
        node.recorder = RecorderWatch(z, node.on_recorder)
        from services.protocols import warm_protocols  # the protocol files, validated

        warm_protocols(settings.protocol_dir)  # before it is up: no first start parses one
        _token = bus.declare_token(z, SERVICE, settings.instance)
        log.info("learner %s up (cue_fusion %s)", settings.instance,
                 "available" if node.cue_fusion_alive else "absent")
        if on_ready is not None:
            on_ready(node)
        worker.run(stop)
        node.cue_fusion.close()
        del _subs, _token
