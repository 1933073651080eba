"""Drives simulated participants through the study server: REST for sessions, tablet WebSocket.

Each participant is one session: created and started over the experimenter REST API, advised
over the tablet WebSocket ``/ws/tablet/<join_code>`` exactly as the tablet page does, while
synthetic OpenFace AU frames of each advice window go out on ``face_aus`` over Zenoh.

Clocks. ``--speed real`` waits the drawn response time before tapping, streaming the face
frames live at 30 fps. ``--speed fast`` waits only ``FAST_SCALE`` x the drawn time
(``--speed instant``: not at all, for tests and pilots of a whole study), but the advice
still carries the drawn (unscaled) ``response_time_ms``; so that the face window of
Eq. (5) (``options_shown_at_ms`` .. ``+ response_time_ms``) keeps its drawn length, the
participant then runs on a *virtual clock*: ``options_shown_at_ms``, ``client_sent_at_ms`` and
the frames' ``capture_ms`` are ``max(now, end of the previous window)``, running ahead of the
wall clock by the time saved. Server-side timestamps stay real.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import logging
import queue
import threading
import time
import zlib
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np
from websockets.exceptions import ConnectionClosed, InvalidHandshake

from services.simulate.face import SyntheticFace
from services.simulate.participant import Participant, ProtocolView, Traits
from services.simulate.tablet import RequestFrame, SortingOracle, TabletClient

log = logging.getLogger("services.simulate")
FAST_SCALE = 0.02
"""``--speed fast``: real waiting time per advice = drawn RT x this (1.8 s -> 36 ms)."""
SCALES = {"real": 1.0, "fast": FAST_SCALE, "instant": 0.0}
"""``--speed`` -> the share of each drawn response time the participant really waits."""
DRAIN_S = 5.0
"""After the server says the session ended, the longest the tablet still reads its socket for
the frames sent before the end (the last episodes' feedback)."""


ABORT_WAIT_S = 20.0
"""On Ctrl-C, the longest the sessions under way are waited for to stop theirs (each stops
its session on the server within a quarter of a second, or after the advice it is giving)."""
R = TypeVar("R")


class SessionStuck(RuntimeError):
    """A session that stopped making progress; it is stopped and reported, the batch goes on."""


class Interrupted(RuntimeError):
    """The batch was interrupted (Ctrl-C): the session (or visit) stops where it is."""


def run_in_order(workers: int, jobs: Sequence[Callable[[threading.Event], R]],
                 progress: Callable[[R], None] | None = None) -> list[R]:
    """Run ``jobs`` on ``workers`` threads; their results in the jobs' order, each given to
    ``progress`` once it and every job before it are done. Each job gets the batch's abort
    event. On Ctrl-C (or any error here): no further job starts, the event tells the jobs under
    way to stop (a session is stopped on the server), they are waited for (at most
    :data:`ABORT_WAIT_S`), and the exception goes on, so the caller closes the stack only once
    nothing uses it."""
    abort = threading.Event()
    pool = ThreadPoolExecutor(max_workers=max(1, workers))
    futures: list[concurrent.futures.Future[R]] = []
    try:
        futures = [pool.submit(job, abort) for job in jobs]
        results = []
        for f in futures:
            r = f.result()
            if progress is not None:
                progress(r)
            results.append(r)
    except BaseException:
        abort.set()
        pool.shutdown(wait=False, cancel_futures=True)
        concurrent.futures.wait(futures, timeout=ABORT_WAIT_S)
        raise
    pool.shutdown()
    return results


@dataclass
class SessionResult:
    """What one simulated session did (the report line of ``lunaa simulate``)."""

    code: str
    session_id: str
    protocol: str
    variant: str
    advice: int = 0
    wrong_advice: int = 0
    rejected: int = 0
    feedback: int = 0
    reconnects: int = 0
    errors: list[str] = field(default_factory=list)
    face_frames: int = 0
    episodes: int = 0
    rule: str | None = None
    switches: int = 0
    seconds: float = 0.0

    def as_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


class Tablet:
    """One participant on one session's tablet WebSocket (:class:`TabletClient`), with its
    face on Zenoh."""

    def __init__(self, base_url: str, join_code: str, session_id: str, participant: Participant,
                 face: SyntheticFace, zenoh_session: Any, scale: float, oracle: SortingOracle,
                 ssl_context: Any = None) -> None:
        self.client = TabletClient(base_url, join_code, ssl_context=ssl_context)
        self.session_id = session_id
        self.participant = participant
        self.face = face
        self.z = zenoh_session
        self.scale = scale
        self.oracle = oracle
        self.clock_ms = 0.0
        self.answered: set[str] = set()
        self.ended = False
        """A ``status`` frame said finished or stopped: every frame before it was read."""

    def connect(self) -> None:
        self.client.connect()

    def close(self) -> None:
        self.client.close()

    def run(self, done: Callable[[], bool], result: SessionResult, timeout_s: float,
            stall_s: float, abort: threading.Event | None = None) -> None:
        """Answer frames until ``done()`` (checked twice a second) and the socket's own
        ``status`` frame of the end has been read, so that the last episodes' feedback, sent
        before it, is not left unread (up to :data:`DRAIN_S` after ``done()``); raise
        :class:`SessionStuck` after ``timeout_s`` in all or ``stall_s`` without any frame
        from the server, :class:`Interrupted` once ``abort`` is set."""
        t0 = time.monotonic()
        last_frame = last_check = t0
        drain_until: float | None = None
        while True:
            if abort is not None and abort.is_set():
                raise Interrupted("interrupted")
            now = time.monotonic()
            if drain_until is not None and (self.ended or now > drain_until):
                return
            if now - t0 > timeout_s:
                raise SessionStuck(f"not finished after {timeout_s:g} s")
            if now - last_frame > stall_s:
                raise SessionStuck(f"no frame from the server for {stall_s:g} s (is the "
                                   "learner / robot_sim running?)")
            if drain_until is None and now - last_check > 0.5:
                last_check = now
                if done():
                    drain_until = now + DRAIN_S
            try:
                frame = self.client.recv(timeout=0.25)
            except ConnectionClosed:  # like the tablet page: reconnect, the server resends
                time.sleep(0.5)       # the pending advice request
                with contextlib.suppress(OSError, ConnectionClosed, InvalidHandshake):
                    self.connect()
                    result.reconnects += 1
                continue
            if frame is None:
                continue
            last_frame = time.monotonic()
            self.handle(frame, result)

    def handle(self, frame: dict[str, Any], result: SessionResult) -> None:
        kind = frame.get("type")
        if kind == "advice_request":
            self._advise(frame, result)
        elif kind == "episode":
            result.feedback += 1
            self.participant.feedback(int(frame.get("episode") or 0), frame.get("success"))
        elif kind == "action" and frame.get("rejected"):
            result.rejected += 1
        elif kind == "status" and frame.get("status") in ("finished", "stopped"):
            self.ended = True
        elif kind == "error":
            result.errors.append(str(frame.get("detail")))
            log.warning("session %s: tablet error: %s", self.session_id, frame.get("detail"))

    def _advise(self, frame: dict[str, Any], result: SessionResult) -> None:
        from services.common import bus
        from services.common.messages import FaceAUs, now_ms

        req = RequestFrame.of(frame)
        rid = req.request_id
        if rid in self.answered:
            return
        episode, state_name = req.episode, req.state_name
        d = self.participant.advise(episode, state_name, list(req.options))
        shown = now_ms() if self.scale >= 1.0 else max(now_ms(), self.clock_ms)
        frames = self.face.window(shown, d.response_time_ms, d.uncertainty)
        wait_s = d.response_time_ms * self.scale / 1000.0
        t0 = time.monotonic()
        for i, fr in enumerate(frames):
            if self.z is not None:
                bus.send(self.z, FaceAUs(session_id=self.session_id, frame=fr.frame,
                                         capture_ms=fr.capture_ms, confidence=fr.confidence,
                                         success=fr.success, intensities=fr.intensities,
                                         timestamp_ms=fr.capture_ms), reliable=True)
                result.face_frames += 1
            if self.scale >= 1.0:  # a live camera: frame i is due at its capture time
                lag = (fr.capture_ms - shown) / 1000.0 - (time.monotonic() - t0)
                if lag > 0 and i < len(frames) - 1:
                    time.sleep(lag)
        left = wait_s - (time.monotonic() - t0)
        if left > 0:
            time.sleep(left)
        end = shown + d.response_time_ms
        self.clock_ms = end + 1.0
        self.client.advise(rid, d.action, round(d.response_time_ms, 3),
                           options_shown_at_ms=shown, client_sent_at_ms=end)
        self.answered.add(rid)
        result.advice += 1
        want = self.oracle.action_name(state_name or d.state)
        if want is not None and want != d.action_name:
            result.wrong_advice += 1


@dataclass
class SimConfig:
    protocol: str
    participants: int
    seed: int = 0
    variant: str | None = None
    speed: str = "real"
    prefix: str = "sim"
    concurrency: int = 4
    session_timeout_s: float | None = None
    stall_s: float | None = None
    """No server frame for this long: the session is stuck (default 20 s fast, 90 s real)."""
    stations: tuple[str, ...] = ()
    """Stations (booths) the sessions run at, each one session at a time (``--station``);
    empty: none named (a lab without stations)."""


def participant_rngs(seed: int, index: int, protocol: str) -> tuple[np.random.Generator,
                                                                   np.random.Generator]:
    """Trait draws depend on (seed, participant) only, so participant i is the same person in
    every protocol; behaviour draws also on the protocol."""
    return (np.random.default_rng([seed, index]),
            np.random.default_rng([seed, index, zlib.crc32(protocol.encode())]))


def _participant_id(api: Any, code: str, lock: threading.Lock) -> int:
    with lock:
        for p in api.call("GET", "/api/participants"):
            if p["code"] == code:
                if p.get("kind", "simulated") != "simulated":
                    raise ValueError(f"participant {code} is a real participant in this study: "
                                     "pick another --prefix")
                return int(p["id"])
        return int(api.call("POST", "/api/participants",
                            {"code": code, "kind": "simulated"})["id"])


def run_one(api: Any, cfg: SimConfig, index: int, zenoh_session: Any,
            lock: threading.Lock, announce: Callable[[str], None] | None = None,
            free: queue.Queue[str] | None = None,
            abort: threading.Event | None = None) -> SessionResult:
    """One participant's whole session, from creation to ``stop``; at a station taken from
    ``free`` (and given back after the session) when the lab has stations. ``abort``: the
    batch's Ctrl-C (:func:`run_in_order`)."""
    if free is None:
        return _run_one(api, cfg, index, zenoh_session, lock, announce, None, abort)
    station = free.get()
    try:
        return _run_one(api, cfg, index, zenoh_session, lock, announce, station, abort)
    finally:
        free.put(station)


def _run_one(api: Any, cfg: SimConfig, index: int, zenoh_session: Any, lock: threading.Lock,
             announce: Callable[[str], None] | None, station: str | None,
             abort: threading.Event | None) -> SessionResult:
    from services.protocols import load_protocol

    if abort is not None and abort.is_set():  # e.g. waited for a station meanwhile
        raise Interrupted("interrupted before its session was made")
    protocol = load_protocol(cfg.protocol)
    code = f"{cfg.prefix}-{index + 1:02d}"
    pid = _participant_id(api, code, lock)
    body: dict[str, Any] = {"participant_id": pid, "protocol": cfg.protocol,
                            "seed": cfg.seed * 1000 + index}
    if cfg.variant:
        body["variant"] = cfg.variant
    if station is not None:
        body["station"] = station
    s = api.call("POST", "/api/sessions", body)

    def start() -> None:
        api.call("POST", f"/api/sessions/{sid}/start")

    sid = str(s["id"])
    return play_session(api, cfg, index, zenoh_session, protocol, sid, str(s["join_code"]),
                        str(s.get("variant")), code, start, announce, s.get("tablet_url"),
                        abort)


def play_session(api: Any, cfg: SimConfig, index: int, zenoh_session: Any, protocol: Any,
                 sid: str, join_code: str, variant: str, code: str,
                 start: Callable[[], None] | None,
                 announce: Callable[[str], None] | None = None,
                 tablet_url: str | None = None,
                 abort: threading.Event | None = None) -> SessionResult:
    """Participant ``index`` advises session ``sid`` on its tablet socket until it finishes
    (``start``: how to start it once the socket is open; None: it was started already, e.g.
    by a visit's run step), then stops it if it is still live and counts its episodes. Once
    ``abort`` is set (Ctrl-C) it stops the session where it is, with the error
    ``interrupted``."""
    result = SessionResult(code, sid, protocol.name, variant)
    trait_rng, rng = participant_rngs(cfg.seed, index, protocol.name)
    traits = Traits.draw(trait_rng)
    person = Participant(ProtocolView.of(protocol), traits, rng)
    face = SyntheticFace(np.random.default_rng([cfg.seed, index, 7]), traits.face_jitter,
                         traits.expressiveness)
    scale = SCALES[cfg.speed]
    tablet = Tablet(api.base, join_code, sid, person, face, zenoh_session, scale,
                    SortingOracle(protocol), getattr(api, "ssl_context", None))
    n_episodes = protocol.n_episodes

    def done() -> bool:
        # the server marks a session finished when its last episode is recorded
        return bool(api.call("GET", f"/api/sessions/{sid}")["final"])  # the server's FINAL_STATUSES

    advised = sum(1 for p in protocol.plan() if p.advice)
    # the robot shows each action for at least its pace (1 s in the built-in protocols, as a
    # lab's `lunaa up` runs them): --speed fast against such a stack waits for the robot too
    timeout = cfg.session_timeout_s or (120.0 + advised * protocol.max_steps_per_episode
                                        * 12.0 * scale + n_episodes * 2.0
                                        + n_episodes * protocol.max_steps_per_episode
                                        * protocol.motion.action_pace_s)
    t0 = time.monotonic()
    try:
        tablet.connect()
        if start is not None:
            start()
        if announce is not None:
            announce(f"{code} {sid} started ({protocol.name}, {result.variant}); tablet "
                     f"{tablet_url}")
        tablet.run(done, result, timeout, cfg.stall_s or (20.0 if scale < 1.0 else 90.0),
                   abort)
    except Interrupted:
        result.errors.append("interrupted")
        log.warning("session %s (%s) interrupted: stopped", sid, code)
    except SessionStuck as err:
        result.errors.append(f"stuck: {err}")
        log.error("session %s (%s) stuck: %s", sid, code, err)
    except Exception as err:  # noqa: BLE001 - one broken session must not end the batch
        result.errors.append(f"stuck: failed: {type(err).__name__}: {err}")
        log.error("session %s (%s) failed: %r", sid, code, err)
    finally:
        tablet.close()
        if not api.call("GET", f"/api/sessions/{sid}")["final"]:  # still open: stop it
            api.call("POST", f"/api/sessions/{sid}/stop")
    result.episodes = len(api.call("GET", f"/api/sessions/{sid}/events?topic=episode"
                                          "&limit=10000"))
    result.rule, result.switches = person.rule, person.switches
    result.seconds = round(time.monotonic() - t0, 2)
    return result


def simulate(api: Any, cfg: SimConfig, zenoh_session: Any,
             progress: Callable[[SessionResult], None] | None = None,
             announce: Callable[[str], None] | None = None) -> list[SessionResult]:
    """All participants, ``cfg.concurrency`` sessions at a time; results in participant order.
    Ctrl-C starts no further session and stops the ones under way (:func:`run_in_order`)."""
    from services.protocols import load_protocol

    if cfg.participants < 1:
        raise ValueError(f"--participants {cfg.participants}: must be at least 1")
    if cfg.speed not in SCALES:
        raise ValueError(f"--speed {cfg.speed!r}: {', '.join(SCALES)}")
    ProtocolView.of(load_protocol(cfg.protocol))  # a bad protocol fails before any session
    lock = threading.Lock()
    free: queue.Queue[str] | None = None
    workers = max(1, cfg.concurrency)
    if cfg.stations:  # a station serves one session at a time
        free = queue.Queue()
        for name in cfg.stations:
            free.put(name)
        workers = min(workers, len(cfg.stations))

    def job(i: int) -> Callable[[threading.Event], SessionResult]:
        return lambda abort: run_one(api, cfg, i, zenoh_session, lock, announce, free, abort)

    return run_in_order(workers, [job(i) for i in range(cfg.participants)], progress)
