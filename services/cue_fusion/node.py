"""Zenoh adapter of cue_fusion: certainty b_i per advice from response time and face AU frames.

The pure core is ``session.py`` (:class:`CueSession`: messages and the clock in, ``Certainty``
messages out; the face window of an advice is described there). This module routes decoded
messages to the sessions, passes them the clock and publishes what they answer. It runs in the
shared loop of ``services/common/worker.py``, inline: ``advice_request`` and ``advice`` come
from one Zenoh subscriber, handled by its callback as they come (so a
request is always handled before its advice, and no hand-off to a worker thread delays the
certainty), ``face_aus`` and ``control`` by Zenoh callbacks under the same lock, and the worker's
deadline thread answers the advice whose face frames did not come in time. An optional thread
tails an OpenFace 2.0 CSV (``settings.cue_fusion.openface_csv``), or reads an LSL stream of
action units (``settings.cue_fusion.lsl``, services/lsl/inlet.py), and gives each row only to the
sessions with an advice window around its capture time (:class:`session.FaceGate`: from the
request until its advice or its timeout, and a moment after for late rows). Each such row is
published as ``face_aus`` of that session (for the recorder) and handed to the node in-process:
the node does not hear its own publications back. ``start`` and ``stop`` drop a session.
With ``--station NAME`` the node serves only sessions a control gave to that station (a
restarted one takes a session back at its next control); others are ignored silently.
"""

from __future__ import annotations

import logging
import math
import threading
from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

import zenoh

from services.common import bus
from services.common.keys import (
    ADVICE_TOPICS_WILDCARD,
    SessionKey,
    Topic,
    service_acks_wildcard,
)
from services.common.lifecycle import SessionLifecycle
from services.common.messages import Certainty, Control, FaceAUs, Message, now_ms
from services.common.outbox import Outbox
from services.common.ownership import Ownership
from services.common.recorder_watch import RecorderWatch
from services.common.settings import CueFusionSettings, Settings
from services.common.worker import Worker, subscriptions
from services.cue_fusion.fusion import AUFrame, CueThresholds
from services.cue_fusion.openface import OpenFaceTail
from services.cue_fusion.session import CueSession, FaceGate

if TYPE_CHECKING:
    from services.lsl.inlet import LslAUFeeder

log = logging.getLogger("services.cue_fusion")
SERVICE = "cue_fusion"
_INPUT_TOPICS = (Topic.ADVICE_REQUEST, Topic.ADVICE)
_SIDE_TOPICS = (Topic.CONTROL, Topic.FACE_AUS)
#: What cue_fusion subscribes to: advice and its requests, control, face frames, and its
#: outbox's own acks. The secure stack's ACL is made from this (services/secure.py; checked by
#: tests/test_acl.py): a subscription it does not list gets nothing behind that router.
SUBSCRIBES = (*subscriptions(_INPUT_TOPICS, side_topics=_SIDE_TOPICS,
                             key_expr=ADVICE_TOPICS_WILDCARD), service_acks_wildcard(SERVICE))
#: The topics it puts (docs/PROTOCOL.md §2: the face frames of its OpenFace tail, for the
#: recorder), the ACL's puts too.
PUBLISHES = (Topic.CERTAINTY, Topic.FACE_AUS)

SESSION_IDLE_MS = 3_600_000.0
"""A session not heard of for an hour is forgotten."""


def thresholds_from(settings: CueFusionSettings) -> CueThresholds:
    """The Eq. (4)-(7) thresholds and pool of one study from the service settings."""
    return settings.thresholds()



def _nothing(_cs: CueSession) -> None:
    return None


class CueFusionNode:
    """Every session's :class:`CueSession`, fed by Zenoh, answering ``certainty`` on Zenoh."""

    def __init__(self, z: zenoh.Session, settings: Settings) -> None:
        self.z = z
        self.settings = settings
        self.thresholds = thresholds_from(settings.cue_fusion)
        self.rejects = bus.RejectCounter(SERVICE)
        self.pubs = Outbox(z, SERVICE, settings.instance, rejects=self.rejects,
                           keep_topics=frozenset({Topic.CERTAINTY.value}))
        """Sends stamped and keeps each ``certainty`` until a recorder acknowledges it, sent
        again when a recorder is back (services/common/outbox.py). cue_fusion holds nothing:
        while the learner and robot_sim hold a session no advice comes, so no certainty."""
        self.recorder: RecorderWatch | None = None
        """Set by :func:`main`: sessions first seen while a recorder was alive are kept."""
        self.sessions: OrderedDict[str, CueSession] = OrderedDict()
        self._gates: dict[str, FaceGate] = {}
        """Sessions with an advice window that takes face frames (see ``sessions_for_frame``)."""
        self._gates_lock = threading.Lock()  # guards _gates for the OpenFace thread
        self.certainties = 0
        self.owners = Ownership("station", settings.station)
        """Sessions of this station (with a station, only those a control named it for: the
        face of this booth's participant must never reach another session)."""
        self.lifecycle: SessionLifecycle[CueSession] = SessionLifecycle(
            self.owners, self.sessions, None, start=self._forgotten,
            # a session is made by its first message; without one there is nothing to take up
            reattach=lambda _sid, _c, _now: [], pause=_nothing,
            resume=lambda _cs, _c, _now: [], stop=self._forget,
            free=lambda sid, _c: self._forget(sid))
        """What a ``control`` does: ``start``, ``stop`` and another station's control drop the
        session (a face window holds no state across a pause); services/common/lifecycle.py."""
        self.lock = threading.RLock()  # held by the worker around process() and tick()
        self.feeder: OpenFaceFeeder | LslAUFeeder | None = None
        """What feeds it face frames (an OpenFace tail, an LSL inlet), set by :func:`main`."""

    def on_recorder(self, alive: bool) -> None:
        """A recorder (back, or a new one): send it the certainties no recorder acknowledged."""
        if alive:
            self.pubs.resend()

    def sessions_for_frame(self, capture_ms: float, now: float) -> list[str]:
        """Sessions with an advice window around ``capture_ms`` that still takes frames at
        ``now``: an OpenFace frame goes to these only (none when nobody is being asked)."""
        with self._gates_lock:
            return [sid for sid, g in self._gates.items() if g.wants(capture_ms, now)]

    def _forgotten(self, sid: str, _c: Control) -> list[Message]:
        self._forget(sid)
        return []

    def _forget(self, sid: str) -> None:
        # The gate first: the feeder thread reads the gates without the node's lock, so once
        # the session is gone from ``sessions`` no frame can still be routed to it.
        with self._gates_lock:
            self._gates.pop(sid, None)
        self.sessions.pop(sid, None)
        self.pubs.forget(sid)

    def _session(self, sid: str, now: float) -> CueSession:
        cs = self.sessions.get(sid)
        if cs is None:
            cs = self.sessions[sid] = CueSession(sid, self.thresholds)
            if self.recorder is not None and self.recorder.seen:
                self.pubs.keep(sid)
            while len(self.sessions) > self.settings.cue_fusion.max_sessions:
                old, _ = self.sessions.popitem(last=False)
                self.rejects.reject("session_evicted", f"session {old!r} dropped: too many")
        self.sessions.move_to_end(sid)
        return cs

    def _ours(self, sid: str) -> bool:
        """A session this node serves (:attr:`owners`)."""
        return not self.owners.is_foreign(sid) and (self.owners.me is None
                                                    or sid in self.owners.mine)

    def handle(self, key: SessionKey, msg: Message, now: float) -> list[Certainty]:
        """The certainties one message gives; a request or advice sets the face frames its
        session takes from now on (:meth:`_regate`)."""
        out, regate = self._answer(key, msg, now)
        if regate is not None:
            self._regate(regate, now)
        return out

    def _answer(self, key: SessionKey, msg: Message,
                now: float) -> tuple[list[Certainty], CueSession | None]:
        """:meth:`handle` without the gate: the certainties, and the session whose gate the
        message changes (a request's or an advice's), if any."""
        sid = key.session_id
        if isinstance(msg, Control):
            self.lifecycle.control(sid, msg, now)
            return [], None
        if not self._ours(sid):
            # another station's session, or (with a station) one no control gave to this
            # station: not ours (silently)
            return [], None
        cs = self._session(sid, now)
        out = cs.handle(msg, now)
        return out, (None if isinstance(msg, FaceAUs) else cs)

    def _regate(self, cs: CueSession, now: float) -> None:
        gate = cs.gate(now)
        with self._gates_lock:
            self._gates[cs.session_id] = gate

    def process(self, key: SessionKey, msg: Message, more: bool) -> float | None:
        """Handle one message, send its certainties (express unless more input is queued) and
        return the session's next deadline (face frames still awaited), if any. The gate is
        set after the put, as the learner waits for the certainty only: the feeder reads the
        gates without this lock, so it could always route a frame by the gate before while
        this message was handled (the session takes it after, as it did)."""
        now = now_ms()
        out, regate = self._answer(key, msg, now)
        for c in out:
            self._send(c, batch=more)
        if regate is not None:
            self._regate(regate, now)
        if isinstance(msg, Control) and msg.command == "start" and self._ours(key.session_id):
            # its first certainty's publisher, declared once the input queued is handled
            # (Outbox.prepare): not by every session's first advice at once when many sessions
            # started together
            self.pubs.prepare(key.session_id, (Topic.CERTAINTY.value,))
        cs = self.sessions.get(key.session_id)
        return cs.next_deadline_ms() if cs is not None and cs.waiting else None

    def tick(self, now: float) -> float | None:
        """Drop idle sessions and answer the advice whose face frames did not come in time;
        return the next such deadline (ms)."""
        nxt: float | None = None
        idle = [sid for sid, cs in self.sessions.items()
                if now - cs.last_seen_ms > SESSION_IDLE_MS and not cs.waiting]
        for sid in idle:
            self._forget(sid)
        with self._gates_lock:
            for sid in [sid for sid, g in self._gates.items() if not g.open_at(now)]:
                del self._gates[sid]
        for cs in self.sessions.values():
            if not cs.waiting:
                continue
            for out in cs.tick(now):
                self._send(out)
            d = cs.next_deadline_ms()
            if d is not None:
                nxt = d if nxt is None else min(nxt, d)
        return nxt

    def _send(self, c: Certainty, batch: bool = False) -> None:
        self.pubs.send(c, batch=batch)
        self.certainties += 1
        log.debug("certainty %s/%s b_i=%.3f (%s, %d frames)", c.session_id, c.request_id,
                  c.b_i, c.pool, c.n_face_frames)


class OpenFaceFeeder:
    """Tails an OpenFace CSV and turns its rows into ``face_aus`` messages.

    OpenFace's ``timestamp`` is seconds since its video started; it becomes epoch ms by
    anchoring: ``capture_ms = anchor_ms + 1000 * (timestamp - t0)`` where ``t0`` is the first
    row's timestamp and ``anchor_ms`` the wall clock when that row was read (or the
    ``anchor_ms`` given, e.g. a recording's known start). The anchor is set again when the
    timestamps jump back (OpenFace restarted, the file was truncated or replaced).
    """

    def __init__(self, path: str | Path, anchor_ms: float | None = None,
                 poll_interval: float = 0.02) -> None:
        self.tail = OpenFaceTail(path, poll_interval=poll_interval, from_start=True)
        self.fixed_anchor_ms = anchor_ms
        self._anchor: tuple[float, float] | None = None  # (epoch ms, OpenFace seconds)
        self._last_ts = -math.inf
        self.published = 0

    def capture_ms(self, frame: AUFrame, read_at_ms: float) -> float:
        if self._anchor is None or frame.timestamp < self._last_ts:
            base = self.fixed_anchor_ms if self._anchor is None and self.fixed_anchor_ms \
                is not None else read_at_ms
            self._anchor = (base, frame.timestamp)
        self._last_ts = frame.timestamp
        return self._anchor[0] + 1000.0 * (frame.timestamp - self._anchor[1])

    @staticmethod
    def message(session_id: str, frame: AUFrame, capture_ms: float) -> FaceAUs:
        return FaceAUs(session_id=session_id, frame=max(frame.frame, 0), capture_ms=capture_ms,
                       confidence=min(max(frame.confidence, 0.0), 1.0), success=frame.success,
                       intensities={n.split("_", 1)[0]: v for n, v in frame.aus.items()})

    def run(self, stop: threading.Event, targets: Callable[[float, float], list[str]],
            publish: Callable[[FaceAUs], None]) -> None:
        """Poll the file until ``stop``; every row goes to each of
        ``targets(capture_ms, now_ms)``."""
        try:
            while not stop.is_set():
                frames = self.tail.poll()
                now = now_ms()
                for fr in frames:
                    cap = self.capture_ms(fr, now)
                    for sid in targets(cap, now):
                        publish(self.message(sid, fr, cap))
                        self.published += 1
                if not frames:
                    stop.wait(self.tail.poll_interval)
        finally:
            self.tail.close()


def main(settings: Settings, stop: threading.Event | None = None,
         on_ready: Callable[[CueFusionNode], None] | None = None) -> None:
    """Run the cue_fusion service until ``stop`` is set; ``on_ready(node)`` once it is up."""
    stop = stop or threading.Event()
    with bus.open_session(settings.zenoh) as z:
        node = CueFusionNode(z, settings)
        # advice and its requests in the channel (one key expression matches just those two),
        # face frames and control by callbacks: subscribing to every topic would bring this
        # service every state, action and transition too
        # REMOTE: the face frames this node publishes itself (from its OpenFace tail) are
        # handed over in-process (feed below), not heard back from Zenoh a second time
        # inline: a request and its advice handled by the subscriber's callback as they come
        # (in order: one subscriber), no hand-off to a worker thread on the advice's first hop
        worker = Worker(z, node, _INPUT_TOPICS,
                        key_expr=ADVICE_TOPICS_WILDCARD, side_topics=_SIDE_TOPICS, name=SERVICE,
                        allowed_origin=zenoh.Locality.REMOTE, inline=True,
                        drain=node.pubs.when_idle)
        node.pubs.listen()  # the recorder's acks, before the recorder is watched for
        node.recorder = RecorderWatch(z, node.on_recorder)
        _tokens = bus.declare_tokens(z, SERVICE, settings.instance, settings.station)
        feeder_thread = None
        csv = settings.cue_fusion.openface_csv
        feeder: OpenFaceFeeder | LslAUFeeder | None = None
        if csv is not None:
            feeder = OpenFaceFeeder(csv)
            log.info("tailing OpenFace CSV %s for the sessions being asked for advice", csv)
        elif settings.cue_fusion.lsl.stream:
            from services.lsl.inlet import LslAUFeeder

            feeder = LslAUFeeder(settings.cue_fusion.lsl)
            log.info("reading AUs from LSL stream %r for the sessions being asked for advice",
                     settings.cue_fusion.lsl.stream)
        node.feeder = feeder
        if feeder is not None:
            def feed(msg: FaceAUs) -> None:
                worker.submit(SessionKey(msg.session_id, Topic.FACE_AUS), msg)
                node.pubs.send(msg)  # for the recorder

            feeder_thread = threading.Thread(
                target=feeder.run, args=(stop, node.sessions_for_frame, feed),
                name="face-feeder", daemon=True)
            feeder_thread.start()
        log.info("cue_fusion %s up (station %s, pool %s, RT %.0f..%.0f ms, FB %.2f..%.2f)",
                 settings.instance, settings.station or "none", node.thresholds.pool,
                 node.thresholds.rt_min_ms, node.thresholds.rt_max_ms, node.thresholds.fb_min,
                 node.thresholds.fb_max)
        if on_ready is not None:
            on_ready(node)
        try:
            worker.run(stop)
        finally:
            stop.set()
            if feeder_thread is not None:
                feeder_thread.join(timeout=2.0)
            del _tokens
