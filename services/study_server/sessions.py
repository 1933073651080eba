"""The session lifecycle on the server: create, start / pause / resume / stop, and finish.

The one home of these use cases (routes -> this module -> ``storage.repo``, the shape of the
FastAPI full-stack template): the REST routes (``api/routes/sessions.py``) and the study visits
call :func:`create` and :func:`command`; the bridge calls :func:`finish_if_done` when an
episode is committed and only does the I/O it answers (tell the pages, put the ``stop``).

Stations and learners (docs/ARCHITECTURE.md): a start needs a known, free station with one
robot when the lab has stations (422 / 409 otherwise) and takes the least loaded live learner;
a resume whose learner is gone gives the session to another one, and its Control says so
(``replaces_learner``: that learner's tables start empty). Every status change is one
conditional UPDATE (:func:`storage.repo.transition_status`): of concurrent requests (a double
click, two dashboards) exactly one changes it and publishes its Control, the others get 409;
the station is held in the same UPDATE (a partial unique index), so it is never served twice.
"""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Mapping
from concurrent.futures import Future
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal, Protocol

from fastapi import status

from services.common.messages import Control
from services.common.variants import check_variant
from services.study_server import protocol_catalog
from services.study_server.errors import ApiError, ApiErrorCode, unprocessable
from services.study_server.handover import resumed_at
from services.study_server.stations import Roster, StationRefused
from storage import repo
from storage.models import ACTIVE_STATUSES, COMMANDS, FINAL_STATUSES, StudySession

if TYPE_CHECKING:
    from sqlalchemy.orm import Session

    from services.study_server.config import ServerSettings
    from services.study_server.resend import StartResender
    from services.study_server.schemas import ControlRequest, SessionCreate

log = logging.getLogger("services.study_server")
Command = Literal["start", "pause", "resume", "stop"]


class Publisher(Protocol):
    """What a command needs of the bridge: write a message ahead and put it on the bus, and
    commit what its recorder has heard so far."""

    def publish(self, message: Control) -> Future[None]: ...

    def flush(self, timeout: float) -> bool: ...


def get(db: Session, session_id: str) -> StudySession:
    """The session, or 404."""
    s = repo.get_session(db, session_id=session_id)
    if s is None:
        raise ApiError(status.HTTP_404_NOT_FOUND, f"no session {session_id!r}")
    return s


def create(db: Session, body: SessionCreate, settings: ServerSettings,
           roster: Roster) -> StudySession:
    """A new session (status ``created``): its participant and protocol exist, its variant is
    one (default: the protocol's), its station (if named) may take a session now."""
    if repo.get_participant(db, participant_id=body.participant_id) is None:
        raise unprocessable("participant_id", f"no participant with id {body.participant_id}")
    try:
        proto = protocol_catalog.load(body.protocol, settings.protocol_dir)
    except (LookupError, ValueError, OSError) as err:
        raise unprocessable("protocol", str(err)) from None
    variant = body.variant or proto.default_variant
    try:
        check_variant(variant)
    except ValueError as err:
        raise unprocessable("variant", str(err)) from None
    if body.station is not None:
        check_station(roster, db, body.station)
    return repo.create_session(db, participant_id=body.participant_id, protocol=body.protocol,
                               variant=variant, seed=body.seed, station=body.station)


def check_station(roster: Roster, db: Session, station: str | None) -> None:
    """:meth:`Roster.check_start` as an API error (422 unknown / none named, 409 refused)."""
    try:
        roster.check_start(station, repo.busy_stations(db))
    except StationRefused as err:
        if err.code == status.HTTP_422_UNPROCESSABLE_CONTENT:
            raise unprocessable("station", str(err)) from None
        raise ApiError(err.code, str(err), ApiErrorCode.STATION_REFUSED) from None


def learner_for(roster: Roster, db: Session, s: StudySession,
                command: str) -> tuple[str | None, str | None]:
    """(learner, the gone learner it replaces) for a control of ``s``: a start takes the live
    learner with the fewest sessions; a resume keeps the session's unless it is gone."""
    if command not in ("start", "resume"):
        return s.learner, None
    if command == "resume" and s.learner is not None and s.learner in roster.learners():
        return s.learner, None
    load = Counter(a.learner for a in repo.active_sessions(db)
                   if a.learner is not None and a.id != s.id)
    learner = roster.pick_learner(load)
    if command == "resume" and learner is None:
        return s.learner, None  # no learner live: the session keeps waiting for its own
    gone = s.learner if command == "resume" and s.learner != learner else None
    return learner, gone


def conflict(session_id: str, current: str, command: str) -> ApiError:
    return ApiError(status.HTTP_409_CONFLICT,
                    f"session {session_id!r} is {current}; {command} needs "
                    f"{' or '.join(COMMANDS[command][0])}", ApiErrorCode.STATUS_CONFLICT)


def command(db: Session, bridge: Publisher, roster: Roster, settings: ServerSettings,
            session_id: str, name: Command, body: ControlRequest | None = None,
            resender: StartResender | None = None) -> StudySession:
    """Change the session's status by the command ``name`` and publish its Control (written
    ahead: committed, then put on the bus); the session as it is now. 409 when its status
    does not allow the command (or another request changed it first), 503 when the Control
    could not be recorded or published (the status is kept). A start is watched by
    ``resender`` (put again while its learner answers no state: study_server/resend.py)."""
    s = get(db, session_id)
    allowed, after = COMMANDS[name]
    if s.status not in allowed:
        raise conflict(session_id, s.status, name)
    station = s.station
    if name == "start":
        if body is not None and body.station is not None:
            station = body.station
        check_station(roster, db, station)
    learner, gone = learner_for(roster, db, s, name)
    episode, handover = resumed_at(db, s) if name == "resume" else (None, None)
    msg = Control(session_id=s.id, command=name, protocol=s.protocol, variant=s.variant,
                  seed=s.seed, run=body.run if body else None,
                  participant_id=s.participant.code, episode=episode,
                  station=station, learner=learner, replaces_learner=gone, handover=handover)
    assign = {"station": station, "learner": learner} if name == "start" else \
        {"learner": learner} if learner != s.learner else None
    if after in FINAL_STATUSES:  # what the recorder heard before the stop is recorded first:
        # a stopped session takes no more events, and the recorder gathers what it hears up to
        # ``storage.recorder.GATHER_S`` before committing it
        bridge.flush(settings.ack_timeout_s)
    try:
        s = repo.transition_status(db, session_id=s.id, expected=allowed, status=after,
                                   assign=assign)
    except repo.StatusConflict as err:  # another request changed it first
        raise conflict(session_id, err.status, name) from None
    except repo.StationBusy as err:  # another session took the station first
        raise ApiError(status.HTTP_409_CONFLICT, str(err), ApiErrorCode.STATION_REFUSED) from None
    if gone is not None:
        log.warning("session %s: learner %s is gone; learner %s takes it over with empty "
                    "tables", s.id, gone, learner)
    watched = resender if name == "start" else None
    if watched is not None:  # before the put: its first state may be committed before
        watched.watch(msg)  # publish() returns
    try:  # written ahead: committed, then put on the bus (a worker thread may wait for it)
        bridge.publish(msg).result(timeout=settings.ack_timeout_s)
    except TimeoutError:  # the database is stuck: it goes out once the recorder commits it
        raise ApiError(status.HTTP_503_SERVICE_UNAVAILABLE,
                       f"status set to {s.status} but Control not recorded within "
                       f"{settings.ack_timeout_s:g} s; it is published once it is") from None
    except Exception as err:  # noqa: BLE001 - the bus is down: say so, the status is kept
        if watched is not None:
            watched.unwatch(msg.session_id)
        raise ApiError(status.HTTP_503_SERVICE_UNAVAILABLE,
                       f"status set to {s.status} but Control not published: {err}") from None
    return s


# --- the end of a session ------------------------------------------------------------------------
@dataclass(frozen=True)
class Finished:
    """A session :func:`finish_if_done` marked ``finished``: who to send its ``stop`` to."""

    session_id: str
    station: str | None
    learner: str | None


def last_episode(db: Session, session_id: str, protocol_dir: Any) -> int | None:
    """Index of the last episode the session plays: its protocol's, or its run's (start)."""
    s = repo.get_session(db, session_id=session_id)
    if s is None:
        return None
    starts = [e.payload for e in repo.list_events(db, session_id=session_id, topics=["control"])
              if e.payload.get("command") == "start"]
    run = starts[-1].get("run") if starts else None
    return planned_last_episode(s.protocol, run, protocol_dir)


def planned_last_episode(protocol: str, run: int | None, protocol_dir: Any) -> int | None:
    """Index of the last episode a session of ``protocol`` plays (only ``run``'s, if its start
    named one): the bridge's from a committed ``start``, :func:`last_episode`'s from the
    record. ValueError (LookupError) for a run (protocol) there is not."""
    from services.protocols import load_protocol_named, planned_episodes

    indices = [p.index for p in planned_episodes(load_protocol_named(protocol, protocol_dir),
                                                 run)]
    return max(indices) if indices else None


def may_finish(last: Mapping[str, int | None], session_id: str, episode: int) -> bool:
    """Whether ``episode`` may end the session by the finish rule, before any query: not
    when its last episode is known (``last``, :func:`finish_if_done`'s cache) and ``episode``
    is before it, or it has none. A session not in ``last`` yet may."""
    if session_id not in last:
        return True
    end = last[session_id]
    return end is not None and episode >= end


def finish_if_done(db: Session, session_id: str, episode: int, last: dict[str, int | None],
                   protocol_dir: Any) -> Finished | None:
    """The finish rule: mark the session ``finished`` once ``episode`` (committed) is its
    protocol's last and it is still running or paused; ``last`` caches each session's last
    episode (dropped when the session is over). The caller tells the pages and puts the
    ``stop`` (the bridge)."""
    if session_id not in last:
        last[session_id] = last_episode(db, session_id, protocol_dir)
    s = repo.get_session(db, session_id=session_id)
    if s is None or s.status not in ACTIVE_STATUSES:
        last.pop(session_id, None)  # a late episode: nothing to keep
        return None
    if not may_finish(last, session_id, episode):
        return None
    s = repo.set_status(db, session_id=session_id, status="finished")
    return Finished(session_id, s.station, s.learner)
