"""Zenoh side of the study server: Control/Advice out, recorder in, committed events to sockets.

Every ``lunaa/v1/<session>/*`` message is persisted by storage's :class:`Recorder`; only after
its commit does the bridge hand it to the WebSocket clients of that session (the commit is the
acknowledgement). The server's own Control and Advice are written ahead: stamped with the
bridge's producer id, committed through the recorder, and only then put on the bus with the
same stamp (:meth:`Bridge.publish`), so nothing a service acts on is missing from the record
when the server is SIGKILLed. Camera images are a best-effort stream, forwarded straight from Zenoh
(the recorder keeps only their metadata, or the images too with ``record_camera``).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import threading
import uuid
from collections.abc import Iterable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import zenoh

from services.common import bus
from services.common.keys import SessionKey, Topic, is_play
from services.common.messages import (
    Advice,
    CameraFrame,
    Control,
    DecodeError,
    Message,
    as_record,
    encode_camera,
)
from services.common.outbox import stamp
from services.study_server import sessions

if TYPE_CHECKING:
    from sqlalchemy.orm import Session, sessionmaker

    from services.study_server.stations import Roster
    from storage.recorder import LiveDecoded, Recorder

log = logging.getLogger("services.study_server")
#: Sessions whose latest camera frame the bridge keeps for a page that (re)connects: the most
#: recently pictured ones. A session's frame goes at its stop or finish; this bounds what is left
#: by sessions that never stop here (deleted, or not in the database).
LATEST_CAMERA_KEPT = 1024

#: One committed event as handed to clients: (seq, topic, payload).
Committed = tuple[int, str, dict[str, Any]]


# --- what a listener's queue carries ----------------------------------------------------------
@dataclass(frozen=True)
class Events:
    """Committed events of the session, in sequence order."""

    batch: list[Committed]


@dataclass(frozen=True)
class Live:
    """A message straight from Zenoh, not yet committed (advice requests)."""

    topic: str
    payload: dict[str, Any]


@dataclass(frozen=True)
class Camera:
    """A camera frame for the page: the Zenoh payload as it came (camera format 2: header
    length, JSON header, image), sent as one binary WebSocket frame."""

    data: bytes
    episode: int
    step: int
    motion: bool = False


@dataclass(frozen=True)
class StatusChange:
    """A status the server set itself (``finished``), not a control."""

    status: str


@dataclass(frozen=True)
class Send:
    """A frame the socket's own receiver queued for its page (pong, error)."""

    frame: dict[str, Any]


@dataclass(frozen=True)
class Close:
    """Close the socket with this code and reason."""

    code: int
    reason: str


@dataclass(frozen=True)
class Overflow:
    """The listener fell too far behind and must reconnect."""


Item = Events | Live | Camera | StatusChange | Send | Close | Overflow


@dataclass(eq=False)
class Listener:
    """One WebSocket client of a session: its inbox of committed events, live advice requests
    and camera frames."""

    session_id: str
    limit: int
    topics: frozenset[str] | None = None
    """The committed events' topics the client shows (the tablet's view); None: every one (the
    dashboard). A commit of none of them is not handed to the event loop for this client."""
    queue: asyncio.Queue[Item] = field(default_factory=asyncio.Queue)
    overflow: bool = False

    def offer(self, item: Item) -> None:
        if self.overflow:
            return
        if self.topics is not None and isinstance(item, Events):
            wanted = self.topics
            if not all(e[1] in wanted for e in item.batch):
                batch = [e for e in item.batch if e[1] in wanted]
                if not batch:
                    return
                item = Events(batch)
        if self.queue.qsize() >= self.limit:
            self.overflow = True
            self.queue.put_nowait(Overflow())
            return
        self.queue.put_nowait(item)


def _payload(raw: Any) -> dict[str, Any]:
    if isinstance(raw, (bytes, bytearray, str)):
        raw = json.loads(raw)
    # the recorder's payloads are fresh dicts, read and never changed by the listeners
    return raw if isinstance(raw, dict) else {"value": raw}


class Bridge:
    """Owns the recorder and fans committed events out to the event loop's listeners."""

    def __init__(self, z: zenoh.Session, session_factory: sessionmaker[Session], *,
                 client_queue: int = 2000, recorder: Recorder | None = None,
                 protocol_dir: Path | None = None, record_camera: bool = False) -> None:
        self.z = z
        self.session_factory = session_factory
        self.client_queue = client_queue
        self.rejects = bus.RejectCounter("study_server")
        self.pubs = bus.Publishers(z)
        self.producer = f"study_server.server.{uuid.uuid4().hex[:8]}"
        """The stamp of what the server publishes (services/common/outbox.py), new per start."""
        self._seq = 0
        self._listeners: dict[str, set[Listener]] = {}
        self._loop: asyncio.AbstractEventLoop | None = None
        self._lock = threading.Lock()
        self._recorder = recorder
        self.record_camera = record_camera
        self._in_flight: set[tuple[str, str]] = set()
        self.protocol_dir = protocol_dir
        self._last_episode: dict[str, int | None] = {}
        self._latest_camera: dict[str, Camera] = {}
        """Session -> its latest camera frame, for a page that connects (or reconnects) later;
        least recently pictured first, at most :data:`LATEST_CAMERA_KEPT`, never a play's."""
        self._handoff: list[tuple[str, Item]] = []
        """Items for the event loop's listeners, from the Zenoh and recorder threads, in order."""
        self._handoff_scheduled = False
        self._handoff_lock = threading.Lock()
        """Guards the two above only (not :attr:`_lock`, which the listeners' lookups take)."""
        self._db_worker = ThreadPoolExecutor(1, thread_name_prefix="study-server-status")
        self.roster: Roster | None = None
        """The live stations and learners (:class:`stations.Roster`), from :meth:`start` on."""

    # --- lifecycle --------------------------------------------------------------------------
    def start(self, loop: asyncio.AbstractEventLoop) -> None:
        """Start recording (storage's Recorder) and the camera stream; call from the loop."""
        self._loop = loop
        from services.study_server.stations import Roster

        self.roster = Roster(self.z)
        if self._recorder is None:
            from storage.recorder import Recorder

            # remote_only: the server's own puts are written ahead (stored already), and
            # nothing else puts on its Zenoh session
            self._recorder = Recorder(self.z, self.session_factory, remote_only=True,
                                      store_camera=self.record_camera)
        self._recorder.on_committed(self._on_committed)
        start = getattr(self._recorder, "start", None)
        if callable(start):
            start()
        # Camera frames and advice requests go to the pages as they come, before their commit:
        # waiting for it (an fsync) would be on every advice -> next options round trip. The
        # tablet view drops the committed copy of a request; the advice itself is still
        # acknowledged only after its commit. A frame's bytes go to the pages as they came, not
        # encoded again. Both come from the recorder's own subscriber (Recorder.on_live: no
        # second subscription, and no Python on Zenoh's receiving thread, which held up
        # everything the server receives while it waited for the GIL), on one thread in the
        # order they came: so a state's camera frame, which robot_sim sends before the state,
        # reaches the pages before the advice request for that state.
        self._recorder.on_live(frozenset((Topic.CAMERA.value, Topic.ADVICE_REQUEST.value)),
                               self._on_live_sample)
        self._db_worker.submit(self._redeliver_unheard_advice)

    def close(self) -> None:
        """Stop the camera stream, flush and close the recorder (committing what it holds)."""
        if self.roster is not None:
            self.roster.close()
            self.roster = None
        if self._recorder is not None:
            self._recorder.close()
        self._db_worker.shutdown(wait=True)
        self._loop = None

    @property
    def recorder(self) -> Recorder:
        if self._recorder is None:
            raise RuntimeError("the bridge has not started")
        return self._recorder

    def flush(self, timeout: float) -> bool:
        """Commit what the recorder has heard so far (:meth:`Recorder.flush`): False if
        ``timeout`` passed first."""
        return self.recorder.flush(timeout)

    # --- out to Zenoh -----------------------------------------------------------------------
    def publish(self, message: Message) -> Future[None]:
        """Write a Control or Advice ahead and publish it: stamp it ``<producer> <seq>``, have
        the recorder commit it, and only then put it on the bus with the same stamp and its
        topic's QoS (reliable, express); the recorder knows its copy by the stamp and does not
        store it twice. Never blocks: the future is set once it is put (on the recorder's
        writer thread, in stamp order), or to the error (:class:`storage.recorder.NotRecorded`,
        or the put's) and then it was not published. After a session's ``stop`` its
        publishers are undeclared and what the bridge kept for it is freed (200 sessions leave
        the server's memory as it was, tests/integration)."""
        if self._recorder is None:
            raise RuntimeError("the bridge is not started: nothing records")
        with self._lock:
            self._seq += 1
            seq = self._seq
        out: Future[None] = Future()

        def committed(done: Future[int]) -> None:
            try:
                done.result()
                self._put(message, seq)
            except Exception as err:  # noqa: BLE001 - the caller hears of it
                out.set_exception(err)
            else:
                out.set_result(None)

        self._recorder.write_ahead(message, self.producer, seq).add_done_callback(committed)
        return out

    def _redeliver_unheard_advice(self) -> None:
        """At start: put again, with its own stamp, the advice a server before this one wrote
        ahead for a running session's pending request (committed; killed, maybe, before its
        put), so that its learner acts on it. The tablet does not ask again (the advice is
        acknowledged in the record); a learner that had heard it refuses the copy as a stale
        request or a duplicate advice, and the recorder knows the stamp, so nothing is
        stored or acted on twice."""
        from services.study_server.handover import unanswered_advice
        from storage import repo

        try:
            with self.session_factory() as db:
                found = [(s.id, unanswered_advice(db, s)) for s in repo.active_sessions(db)
                         if s.status == "running"]
            for sid, event in found:
                if event is None or event.producer is None or event.producer_seq is None \
                        or not event.producer.startswith("study_server.") \
                        or event.producer == self.producer:
                    continue
                self.recorder.own_producer(event.producer)
                self.pubs.send(Advice.model_validate(event.payload),
                               attachment=stamp(event.producer, event.producer_seq))
                log.warning("session %s: advice for request %s, recorded by %s, put on the bus "
                            "again (the server may have been killed before it did)", sid,
                            event.payload.get("request_id"), event.producer)
        except Exception:  # noqa: BLE001 - the experimenter's pause + resume hands it over too
            log.exception("could not put unanswered advice again")

    def _put(self, message: Message, seq: int) -> None:
        self.pubs.send(message, attachment=stamp(self.producer, seq))
        if isinstance(message, Control) and message.command == "start":
            # the advice's publisher now, not at every session's first advice at once
            self.pubs.prepare(message.session_id, (Topic.ADVICE.value,))
        if isinstance(message, Control) and message.command == "stop":
            self.pubs.forget(message.session_id)
            self._forget_last_episode(message.session_id)
            # and again after a _note_last_episode of its start still queued on the worker
            # (RuntimeError: the worker has stopped, the bridge is closing)
            with contextlib.suppress(RuntimeError):
                self._db_worker.submit(self._forget_last_episode, message.session_id)

    def _forget_last_episode(self, session_id: str) -> None:
        with self._lock:
            self._last_episode.pop(session_id, None)

    def claim_advice(self, session_id: str, request_id: str) -> bool:
        """True if this advice is new and must be published; False while the same request's
        advice (from another connection of the tablet) is still waiting for its commit."""
        with self._lock:
            if (session_id, request_id) in self._in_flight:
                return False
            self._in_flight.add((session_id, request_id))
            return True

    def release_advice(self, session_id: str, request_id: str) -> None:
        with self._lock:
            self._in_flight.discard((session_id, request_id))

    # --- in from the recorder / Zenoh -------------------------------------------------------
    def listen(self, session_id: str, topics: Iterable[str] | None = None) -> Listener:
        """A new listener of ``session_id``'s committed events (only those of ``topics``, if
        given); call from the event loop."""
        lst = Listener(session_id, self.client_queue,
                       None if topics is None else frozenset(topics))
        with self._lock:
            self._listeners.setdefault(session_id, set()).add(lst)
        return lst

    def unlisten(self, lst: Listener) -> None:
        with self._lock:
            group = self._listeners.get(lst.session_id)
            if group is not None:
                group.discard(lst)
                if not group:
                    del self._listeners[lst.session_id]

    def _targets(self, session_id: str) -> list[Listener]:
        with self._lock:
            return list(self._listeners.get(session_id, ()))

    def latest_camera(self, session_id: str) -> Camera | None:
        """The session's latest camera frame as sent to pages, if one came since its start."""
        with self._lock:
            return self._latest_camera.get(session_id)

    def _on_committed(self, session_id: str, events: list[tuple[int, str, Any]]) -> None:
        # Recorder's writer thread, after the commit: hop onto the event loop.
        episodes = []
        start = None
        for _seq, topic, p in events:
            if topic == Topic.ADVICE and isinstance(p, dict):
                self.release_advice(session_id, str(p.get("request_id")))
            elif topic == Topic.EPISODE and isinstance(p, dict):
                episodes.append(int(p.get("episode", -1)))
            elif topic == Topic.CONTROL and isinstance(p, dict):
                if p.get("command") == "stop":
                    with self._lock:
                        self._latest_camera.pop(session_id, None)
                elif p.get("command") == "start":
                    start = p
        if start is not None:  # the finish rule's last episode, without a query per session
            self._db_worker.submit(self._note_last_episode, session_id, start.get("protocol"),
                                   start.get("run"))
        targets = self._targets(session_id) if self._loop is not None else []
        if targets:
            wanted: frozenset[str] | None = frozenset()
            for lst in targets:
                if lst.topics is None:
                    wanted = None
                    break
                wanted = lst.topics if not wanted else wanted | lst.topics
            # only what a page shows wakes the event loop (not a commit of certainty, transition
            # or camera metadata alone, for a tablet)
            batch = [(int(seq), str(topic), _payload(p)) for seq, topic, p in events
                     if wanted is None or topic in wanted]
            if batch:
                self._to_loop(session_id, Events(batch))
        if episodes and self._may_finish(session_id, max(episodes)):
            # after the events' dispatch, so pages get the last episode before the status
            # "finished" (its feedback would otherwise race the end screen)
            self._db_worker.submit(self._finish_if_done, session_id, max(episodes))

    def _may_finish(self, session_id: str, episode: int) -> bool:
        """False when the session's last episode is known (cached by the finish rule) and
        ``episode`` is before it: the rule would only read the session to say not yet (a query
        per episode on the status worker, 4-8 % of the server's CPU at 50 tablets)."""
        with self._lock:
            return sessions.may_finish(self._last_episode, session_id, episode)

    def _note_last_episode(self, session_id: str, protocol: Any, run: Any) -> None:
        """Cache the last episode of a session whose ``start`` was committed, from its protocol
        (on the status worker, before any finish rule of the session submitted after it): its
        earlier episodes then need no query (at 200 tablets each session's first episode read
        the session and its controls, 0.3 of a CPU while they started)."""
        try:
            end = sessions.planned_last_episode(str(protocol), run, self.protocol_dir)
        except Exception:  # noqa: BLE001 - the finish rule reads it from the record instead
            log.debug("last episode of %s from its start", session_id, exc_info=True)
            return
        with self._lock:
            self._last_episode.setdefault(session_id, end)

    def _to_loop(self, session_id: str, item: Item) -> None:
        """Hand ``item`` to the event loop's listeners of ``session_id``, after every item
        handed before it (from any thread). One wake-up of the loop takes all that came
        meanwhile: at 50 tablets a commit, a camera frame or an advice request each woke it."""
        loop = self._loop
        if loop is None:
            return
        with self._handoff_lock:
            self._handoff.append((session_id, item))
            if self._handoff_scheduled:
                return
            self._handoff_scheduled = True
        try:
            loop.call_soon_threadsafe(self._drain_handoff)
        except RuntimeError:  # the loop is closed: the server is stopping
            with self._handoff_lock:
                self._handoff.clear()
                self._handoff_scheduled = False

    def _drain_handoff(self) -> None:
        with self._handoff_lock:
            items, self._handoff = self._handoff, []
            self._handoff_scheduled = False
        for session_id, item in items:
            self._dispatch(session_id, item)

    def _on_live_sample(self, key: str, payload: bytes, decoded: LiveDecoded) -> None:
        """A camera frame or an advice request as it came (the recorder's callback thread),
        as the recorder decoded it (its ``on_live``)."""
        if self._loop is None:
            return
        if isinstance(decoded, DecodeError):
            self.rejects.reject_error(decoded, key)
            return
        sk, msg = decoded
        if sk.topic == Topic.CAMERA:
            self._on_camera(sk, msg, payload)
        else:
            self._on_request(sk, msg)

    def _on_camera(self, key: SessionKey, msg: Message, raw: bytes | None = None) -> None:
        if self._loop is None or not isinstance(msg, CameraFrame):
            return
        sid = key.session_id
        # forwarded as it came: no base64, no JSON around the image (docs/PROTOCOL.md §3)
        frame = Camera(encode_camera(msg) if raw is None else raw, msg.episode, msg.step,
                       msg.motion)
        with self._lock:
            if not is_play(sid):  # a play's pages are the dashboard's live view: no tablet
                # reconnects to it, and nothing stops it here (the recorder skips plays)
                kept = self._latest_camera
                kept.pop(sid, None)  # to the end: the least recently pictured goes first
                kept[sid] = frame
                if len(kept) > LATEST_CAMERA_KEPT:
                    del kept[next(iter(kept))]
            if sid not in self._listeners:
                return
        self._to_loop(sid, frame)

    def _on_request(self, key: SessionKey, msg: Message) -> None:
        if self._loop is None or not self._targets(key.session_id):
            return
        payload = as_record(msg)  # model_dump(mode="json", by_alias=True)
        self._to_loop(key.session_id, Live(Topic.ADVICE_REQUEST.value, payload))

    # --- the end of a session -----------------------------------------------------------------
    def _finish_if_done(self, session_id: str, episode: int) -> None:
        """When the session's rule says it is over (:func:`sessions.finish_if_done`: its
        protocol's last episode is committed), tell the pages and put a ``stop`` for it on the
        bus."""
        try:
            with self.session_factory() as db:
                done = sessions.finish_if_done(db, session_id, episode, self._last_episode,
                                               self.protocol_dir)
            if done is None:
                return
            station, learner = done.station, done.learner
            with self._lock:
                self._latest_camera.pop(session_id, None)
        except Exception:  # noqa: BLE001 - the session goes on; the experimenter can stop it
            log.exception("could not mark session %s finished", session_id)
            return
        log.info("session %s finished (episode %d was the protocol's last)", session_id, episode)
        # before the stop: the pages hear of finished first, and keep it
        self._to_loop(session_id, StatusChange("finished"))
        try:  # every service frees what it holds for the session, as after an experimenter's stop
            sent = self.publish(Control(session_id=session_id, command="stop", station=station,
                                        learner=learner))
        except Exception:  # noqa: BLE001 - the bus is down: the services evict it when idle
            log.exception("could not publish stop for finished session %s", session_id)
            return
        sent.add_done_callback(lambda f: _log_failed(f, f"stop of finished session {session_id}"))

    def offer_events(self, session_id: str, batch: list[Committed]) -> None:
        """Hand events that are not the recorder's (a play's, services/study_server/plays.py)
        to the session's listeners; call on the event loop."""
        self._dispatch(session_id, Events(batch))

    def _dispatch(self, session_id: str, item: Item) -> None:
        for lst in self._targets(session_id):
            lst.offer(item)


def _log_failed(done: Future[None], what: str) -> None:
    err = done.exception()
    if err is not None:
        log.error("could not publish %s: %s", what, err)


