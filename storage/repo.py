"""Repository functions over a SQLAlchemy ``Session``: participants, sessions and the event log."""

from __future__ import annotations

import secrets
from collections.abc import Iterable, Iterator, Mapping, Sequence
from datetime import datetime
from typing import Any, NamedTuple, cast

from sqlalchemy import (
    Connection,
    Table,
    bindparam,
    exists,
    func,
    insert,
    literal,
    literal_column,
    select,
    update,
)
from sqlalchemy.engine import CursorResult, Result
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from services.common.keys import new_session_id
from storage.models import (
    ACTIVE_STATUSES,
    CODE_PATTERN,
    FINAL_STATUSES,
    JOIN_CODE_LENGTH,
    PARTICIPANT_KINDS,
    STATUSES,
    AuditEntry,
    Event,
    Participant,
    Study,
    StudySession,
    UTCDateTime,
    utcnow,
)

#: No 0/O, 1/I/L: a join code may be read aloud or typed on a tablet.
JOIN_CODE_ALPHABET = "ABCDEFGHJKMNPQRSTUVWXYZ23456789"
EXPORT_COLUMNS = ("seq", "mono_ns", "wall_ms", "topic", "payload")
#: The largest id of a study or participant (INTEGER: 32-bit on PostgreSQL).
ID_MAX = 2**31 - 1


class NewEvent(NamedTuple):
    """An event to append: ``(topic, payload, mono_ns, wall_ms)``; a plain tuple works too.
    ``producer`` and ``producer_seq``: the message's producer stamp, if it had one."""

    topic: str
    payload: dict[str, Any]
    mono_ns: int
    wall_ms: float
    producer: str | None = None
    producer_seq: int | None = None
    image: bytes | None = None
    """A camera frame's image, kept with ``--record-camera`` (``events.image``)."""


EventLike = NewEvent | tuple[str, Mapping[str, Any], int, float]


class UnknownSession(LookupError):
    """No session with this id in the database."""


class StatusConflict(ValueError):
    """The session was not in one of the expected statuses when the change was tried."""

    def __init__(self, session_id: str, status: str, expected: Sequence[str], wanted: str) -> None:
        super().__init__(f"session {session_id!r} is {status}; it cannot become {wanted} "
                         f"(needs {' or '.join(expected)})")
        self.session_id, self.status, self.expected, self.wanted = (session_id, status,
                                                                    tuple(expected), wanted)


class SessionEnded(LookupError):
    """The session is stopped or finished: it takes no more events (the recorder's rule)."""

    def __init__(self, session_id: str, status: str) -> None:
        super().__init__(f"session {session_id!r} is {status}")
        self.session_id, self.status = session_id, status


class StationBusy(ValueError):
    """Another session is running or paused at the station (one per station)."""

    def __init__(self, station: str, session_id: str | None = None) -> None:
        by = f" with session {session_id!r}" if session_id else ""
        super().__init__(f"station {station!r} is busy{by}")
        self.station, self.session_id = station, session_id



def _rowcount(result: Result[Any]) -> int:
    """Rows a DELETE or UPDATE matched (``Session.execute`` types its result as ``Result``; a
    DML statement's is a ``CursorResult``)."""
    return cast(CursorResult[Any], result).rowcount

def _is_id(value: int) -> bool:
    """Whether ``value`` can be a study's or participant's id: their INTEGER columns hold 32 bits
    on PostgreSQL (64 on SQLite), and PostgreSQL refuses a larger value in a query instead of
    finding nothing; such an id is simply not found, on both backends."""
    return not isinstance(value, bool) and isinstance(value, int) and 1 <= value <= ID_MAX


# --- studies and participants ------------------------------------------------------------------
def create_study(db: Session, *, name: str) -> Study:
    if not name or len(name) > 128:
        raise ValueError("study name must be 1-128 characters")
    if db.scalar(select(Study).where(Study.name == name)) is not None:
        raise ValueError(f"study {name!r} exists already")
    study = Study(name=name)
    db.add(study)
    _commit(db, f"study {name!r} exists already")
    return study


def create_participant(db: Session, *, code: str, study_id: int | None = None,
                       kind: str = "real") -> Participant:
    """A participant with a pseudonymous ``code``, ``kind`` real or simulated; ValueError if
    the code is malformed or taken, or the kind unknown."""
    if not isinstance(code, str) or not CODE_PATTERN.match(code):
        raise ValueError(f"participant code {code!r}: 1-32 characters of letters, digits, "
                         "'_' and '-'")
    if kind not in PARTICIPANT_KINDS:
        raise ValueError(f"participant kind {kind!r}: one of {', '.join(PARTICIPANT_KINDS)}")
    if study_id is not None and (not _is_id(study_id) or db.get(Study, study_id) is None):
        raise ValueError(f"no study with id {study_id}")
    if db.scalar(select(Participant.id).where(Participant.code == code)) is not None:
        raise ValueError(f"participant code {code!r} exists already")
    participant = Participant(code=code, study_id=study_id, kind=kind)
    db.add(participant)
    _commit(db, f"participant code {code!r} exists already")
    return participant


def get_participant(db: Session, *, participant_id: int) -> Participant | None:
    return db.get(Participant, participant_id) if _is_id(participant_id) else None


def list_participants(db: Session, *, study_id: int | None = None) -> list[Participant]:
    query = select(Participant).order_by(Participant.id)
    if study_id is not None:
        if not _is_id(study_id):
            return []
        query = query.where(Participant.study_id == study_id)
    return list(db.scalars(query))


def get_participant_by_code(db: Session, *, code: str) -> Participant | None:
    return db.scalar(select(Participant).where(Participant.code == code))


def list_audit(db: Session) -> list[AuditEntry]:
    return list(db.scalars(select(AuditEntry).order_by(AuditEntry.id)))


# --- sessions ----------------------------------------------------------------------------------
def create_session(db: Session, *, participant_id: int, protocol: str, variant: str,
                   seed: int = 0, session_id: str | None = None,
                   station: str | None = None) -> StudySession:
    """A new session (status ``created``) with a fresh id and an unguessable join code, to run
    at ``station`` (None: the default single-booth stack)."""
    if get_participant(db, participant_id=participant_id) is None:
        raise ValueError(f"no participant with id {participant_id}")
    for what, value in (("protocol", protocol), ("variant", variant)):
        if not isinstance(value, str) or not 1 <= len(value) <= 64:
            raise ValueError(f"{what} must be 1-64 characters, got {value!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or abs(seed) >= 2**63:
        raise ValueError(f"seed must be a 64-bit integer, got {seed!r}")
    if session_id is not None and db.get(StudySession, session_id) is not None:
        raise ValueError(f"session {session_id!r} exists already")
    for _ in range(10):  # a join-code collision is astronomically rare; retry a few times
        session = StudySession(id=session_id or new_session_id(), participant_id=participant_id,
                               protocol=protocol, variant=variant, seed=seed, status="created",
                               join_code=new_join_code(), station=station)
        db.add(session)
        try:
            db.commit()
        except IntegrityError:
            db.rollback()
            if session_id is not None and db.get(StudySession, session_id) is not None:
                raise ValueError(f"session {session_id!r} exists already") from None
            continue
        return session
    raise RuntimeError("could not draw a unique session id / join code")


def new_join_code() -> str:
    return "".join(secrets.choice(JOIN_CODE_ALPHABET) for _ in range(JOIN_CODE_LENGTH))


def get_session(db: Session, *, session_id: str) -> StudySession | None:
    return db.get(StudySession, session_id)


def get_session_by_join_code(db: Session, *, join_code: str) -> StudySession | None:
    if not isinstance(join_code, str) or len(join_code) != JOIN_CODE_LENGTH:
        return None
    return db.scalar(select(StudySession).where(StudySession.join_code == join_code))


def list_sessions(db: Session, *, participant_id: int | None = None,
                  status: str | None = None) -> list[StudySession]:
    query = select(StudySession).order_by(StudySession.created_at, StudySession.id)
    if participant_id is not None:
        if not _is_id(participant_id):
            return []
        query = query.where(StudySession.participant_id == participant_id)
    if status is not None:
        query = query.where(StudySession.status == status)
    return list(db.scalars(query))


def set_status(db: Session, *, session_id: str, status: str,
               at: datetime | None = None) -> StudySession:
    """Change a session's status and commit; ``running`` stamps ``started_at`` the first time,
    ``stopped`` / ``finished`` stamp ``ended_at``. A stopped or finished session stays so
    (ValueError); the change is atomic like :func:`transition_status`'s."""
    if status not in STATUSES:
        raise ValueError(f"status {status!r}: use one of {', '.join(STATUSES)}")
    session = db.get(StudySession, session_id, populate_existing=True)
    if session is None:
        raise UnknownSession(f"no session {session_id!r}")
    if session.status == status:
        return session
    live = tuple(s for s in STATUSES if s not in FINAL_STATUSES)
    return transition_status(db, session_id=session_id, expected=live, status=status, at=at)


def transition_status(db: Session, *, session_id: str, expected: Sequence[str], status: str,
                      at: datetime | None = None,
                      assign: Mapping[str, Any] | None = None) -> StudySession:
    """Move a session from one of ``expected`` to ``status`` and commit, atomically.

    One conditional ``UPDATE ... WHERE id = :id AND status IN (:expected)``: the database decides,
    so of concurrent callers (several requests, several server processes) exactly one sees
    rowcount 1 and wins; the others get :class:`StatusConflict` naming the status they found.
    SQLite serialises writers on its write lock; PostgreSQL's row lock makes a waiting UPDATE
    re-check the WHERE on the committed row. Stamps the times as :func:`set_status` says.

    ``assign`` sets ``station`` / ``learner`` in the same UPDATE; a station that another
    running or paused session holds raises :class:`StationBusy` (the database's partial unique
    index decides, so two starts on one station never both win).
    """
    if status not in STATUSES:
        raise ValueError(f"status {status!r}: use one of {', '.join(STATUSES)}")
    when = literal(at or utcnow(), UTCDateTime())
    values: dict[str, Any] = {"status": status}
    for name, value in (assign or {}).items():
        if name not in ("station", "learner"):
            raise ValueError(f"assign: {name!r} is not station or learner")
        values[name] = value
    if status == "running":
        values["started_at"] = func.coalesce(StudySession.started_at, when)
    if status in FINAL_STATUSES:
        values["ended_at"] = when
    try:
        result = db.execute(update(StudySession)
                            .where(StudySession.id == session_id,
                                   StudySession.status.in_(list(expected)))
                            .values(**values).execution_options(synchronize_session=False))
        won = result.rowcount == 1  # type: ignore[attr-defined]
        db.commit()
    except IntegrityError:
        db.rollback()
        station = values.get("station")
        if station is None:
            raise
        raise StationBusy(station, station_session(db, station=station)) from None
    except BaseException:
        db.rollback()
        raise
    session = db.get(StudySession, session_id, populate_existing=True)
    if session is None:
        raise UnknownSession(f"no session {session_id!r}")
    if not won:
        raise StatusConflict(session_id, session.status, expected, status)
    return session


def station_session(db: Session, *, station: str) -> str | None:
    """The session running or paused at ``station``, if any."""
    return db.scalar(select(StudySession.id).where(StudySession.station == station,
                                                   StudySession.status.in_(ACTIVE_STATUSES)))


def busy_stations(db: Session) -> dict[str, str]:
    """Station -> the session running or paused there."""
    return {s.station: s.id for s in active_sessions(db) if s.station is not None}


def active_sessions(db: Session) -> list[StudySession]:
    """Sessions running or paused (holding a station and a learner)."""
    return list(db.scalars(select(StudySession)
                           .where(StudySession.status.in_(ACTIVE_STATUSES))
                           .order_by(StudySession.created_at, StudySession.id)))


# --- events ------------------------------------------------------------------------------------
def reserve_seqs(db: Session, *, session_id: str, n: int, live_only: bool = False) -> int:
    """Take the session's row lock inside the current transaction and return the first of ``n``
    seqs after its log's last (``MAX(seq)``). The lock (an UPDATE of the row to itself: the
    write lock on SQLite, the row lock on PostgreSQL) comes first, so concurrent writers never
    get the same numbers.

    ``live_only``: only while the session is not stopped or finished (the same UPDATE checks
    it, so a status change committed meanwhile is seen), else :class:`SessionEnded`.

    For occasional writers (imports, tests); the recorder counts seqs itself and writes with
    :func:`insert_events` (no UPDATE per batch)."""
    query = update(SESSIONS).where(SESSIONS.c.id == session_id)
    if live_only:
        query = query.where(SESSIONS.c.status.not_in(sorted(FINAL_STATUSES)))
    locked = db.connection().execute(query.values(status=SESSIONS.c.status)).rowcount
    if not locked:
        if live_only and (s := db.get(StudySession, session_id, populate_existing=True)):
            raise SessionEnded(session_id, s.status)
        raise UnknownSession(f"no session {session_id!r}")
    return last_seqs(db.connection(), [session_id]).get(session_id, 0) + 1


SESSIONS: Table = StudySession.__table__  # type: ignore[assignment]
EVENTS: Table = Event.__table__  # type: ignore[assignment]


def last_seqs(conn: Connection, session_ids: Sequence[str]) -> dict[str, int]:
    """Session -> seq of its last event, for those of ``session_ids`` that have events (one
    query; the ``(session_id, seq)`` index answers it)."""
    if not session_ids:
        return {}
    rows = conn.execute(select(EVENTS.c.session_id, func.max(EVENTS.c.seq))
                        .where(EVENTS.c.session_id.in_(sorted(set(session_ids))))
                        .group_by(EVENTS.c.session_id))
    return {sid: int(last) for sid, last in rows}


def session_statuses(conn: Connection, session_ids: Sequence[str], *,
                     lock: bool = False) -> dict[str, str]:
    """Session -> status, for those of ``session_ids`` in the database (one query).

    ``lock``: on PostgreSQL the rows are held ``FOR SHARE`` until the transaction ends, so a
    status change waits for it (and one in flight is waited for and seen); what
    :func:`insert_events` relies on there. SQLite has no row locks (the clause is left out)."""
    if not session_ids:
        return {}
    query = select(SESSIONS.c.id, SESSIONS.c.status).where(
        SESSIONS.c.id.in_(sorted(set(session_ids))))
    if lock:
        query = query.with_for_update(read=True)
    return dict(conn.execute(query).all())


_EVENT_COLUMNS = ("session_id", "seq", "mono_ns", "wall_ms", "topic", "payload", "producer",
                  "producer_seq", "image")
_INSERT_EVENTS = insert(EVENTS)
_INSERT_LIVE_EVENTS = insert(EVENTS).from_select(
    list(_EVENT_COLUMNS),
    select(*(bindparam(c, type_=EVENTS.c[c].type) for c in _EVENT_COLUMNS))
    .where(exists().where(SESSIONS.c.id == bindparam("session_id", type_=SESSIONS.c.id.type),
                          # constants of the code, inlined: executemany takes no IN list
                          *(SESSIONS.c.status != literal_column(f"'{st}'")
                            for st in sorted(FINAL_STATUSES)))))


def insert_events(conn: Connection, rows: Sequence[Mapping[str, Any]], *,
                  live_only: bool) -> int:
    """Insert event rows (dicts of :data:`_EVENT_COLUMNS`, seqs already chosen) with one
    ``executemany``, without committing; return how many were inserted.

    ``live_only``: each row only while its session is not stopped or finished. On SQLite the
    INSERT checks it itself (``INSERT ... SELECT ... WHERE EXISTS``; the statement holds the
    write lock, so a status change committed before it is seen) and fewer rows than given means
    a session ended meanwhile. On PostgreSQL the caller has read the statuses with
    ``session_statuses(..., lock=True)`` in this transaction: no status can change until it
    ends. A seq or stamp taken by another writer raises IntegrityError (the unique indexes)."""
    if not rows:
        return 0
    if live_only and conn.dialect.name == "sqlite":
        return int(conn.execute(_INSERT_LIVE_EVENTS, list(rows)).rowcount)
    conn.execute(_INSERT_EVENTS, list(rows))
    return len(rows)


def add_events(db: Session, *, session_id: str, events: Sequence[EventLike],
               live_only: bool = False) -> list[int]:
    """Insert ``events`` with consecutive seqs after ``last_seq``, without committing
    (``live_only``: as :func:`reserve_seqs` says)."""
    if not events:
        return []
    first = reserve_seqs(db, session_id=session_id, n=len(events), live_only=live_only)
    rows = []
    for i, ev in enumerate(events):
        e = ev if isinstance(ev, NewEvent) else NewEvent(ev[0], dict(ev[1]), ev[2], ev[3])
        rows.append({"session_id": session_id, "seq": first + i, "topic": str(e.topic),
                     "payload": e.payload, "mono_ns": int(e.mono_ns),
                     "wall_ms": float(e.wall_ms), "producer": e.producer,
                     "producer_seq": e.producer_seq, "image": e.image})
    db.connection().execute(_INSERT_EVENTS, rows)
    return list(range(first, first + len(events)))


def stored_stamps(db: Session | Connection, *, session_id: str,
                  stamps: Iterable[tuple[str, int]]) -> set[tuple[str, int]]:
    """Which of the ``(producer, producer_seq)`` stamps the session's log holds already (in
    the transaction of ``db``: a session, or a connection as the recorder's writer has)."""
    wanted = set(stamps)
    if not wanted:
        return set()
    conn = db.connection() if isinstance(db, Session) else db
    rows = conn.execute(select(EVENTS.c.producer, EVENTS.c.producer_seq).where(
        EVENTS.c.session_id == session_id,
        EVENTS.c.producer.in_(sorted({p for p, _ in wanted})),
        EVENTS.c.producer_seq.in_(sorted({s for _, s in wanted}))))
    return {(p, s) for p, s in rows if (p, s) in wanted}


def append_events(db: Session, *, session_id: str,
                  events: Sequence[EventLike]) -> list[int]:
    """Append ``events`` (``(topic, payload_dict, mono_ns, wall_ms)`` each) to a session's log
    and commit; return their seqs (consecutive after the session's ``last_seq``). Nothing is
    kept if anything fails (UnknownSession for a session not in the database)."""
    try:
        seqs = add_events(db, session_id=session_id, events=events)
        db.commit()
    except BaseException:
        db.rollback()
        raise
    return seqs


def append_many(db: Session, batches: Mapping[str, Sequence[EventLike]]) -> dict[str, list[int]]:
    """Append events of several sessions in one transaction (one commit, one fsync)."""
    try:
        out = {sid: add_events(db, session_id=sid, events=evs) for sid, evs in batches.items()}
        db.commit()
    except BaseException:
        db.rollback()
        raise
    return out


def list_events(db: Session, *, session_id: str, after_seq: int = 0, limit: int = 10_000,
                topics: Iterable[str] | None = None) -> list[Event]:
    """Events of a session with ``seq > after_seq``, in seq order, at most ``limit``."""
    query = (select(Event).where(Event.session_id == session_id, Event.seq > after_seq)
             .order_by(Event.seq).limit(max(0, int(limit))))
    if topics is not None:
        query = query.where(Event.topic.in_(list(topics)))
    return list(db.scalars(query))


def latest_events(db: Session, *, session_id: str, n: int = 200,
                  skip_topics: Iterable[str] = (),
                  topics: Iterable[str] | None = None) -> list[Event]:
    """The last ``n`` events of a session (none of ``skip_topics``; only ``topics`` if given),
    in seq order (a dashboard's replay on connect, a resume's handover)."""
    query = select(Event).where(Event.session_id == session_id)
    skip = list(skip_topics)
    if skip:
        query = query.where(Event.topic.not_in(skip))
    if topics is not None:
        query = query.where(Event.topic.in_(list(topics)))
    query = query.order_by(Event.seq.desc()).limit(max(0, int(n)))
    return list(reversed(list(db.scalars(query))))


def get_event(db: Session, *, session_id: str, seq: int) -> Event | None:
    """The session's event number ``seq``, if any."""
    return db.scalar(select(Event).where(Event.session_id == session_id, Event.seq == seq))


def kept_images(db: Session, *, session_id: str, seqs: Sequence[int]) -> set[int]:
    """Which of the session's events ``seqs`` hold an image (``events.image``, camera frames
    recorded with ``--record-camera``), without loading the images."""
    if not seqs:
        return set()
    return set(db.scalars(select(Event.seq).where(
        Event.session_id == session_id, Event.seq >= min(seqs), Event.seq <= max(seqs),
        Event.image.is_not(None))))


def last_event(db: Session, *, session_id: str, topic: str) -> Event | None:
    """The session's most recent event of ``topic``, if any."""
    query = (select(Event).where(Event.session_id == session_id, Event.topic == topic)
             .order_by(Event.seq.desc()).limit(1))
    return db.scalars(query).first()


#: Topics of data about a participant's face: exports leave them out unless asked for.
FACE_TOPICS = frozenset({"face_aus"})


def topics_without_face() -> list[str]:
    """Every topic but the face ones (the ``topics`` of an export without face data)."""
    from services.common.keys import TOPICS

    return [t for t in TOPICS if t not in FACE_TOPICS]


def iter_export_rows(db: Session, *, session_id: str, chunk: int = 1000,
                     topics: Iterable[str] | None = None,
                     images: bool = False) -> Iterator[dict[str, Any]]:
    """Every event (of ``topics``) of a session as ``{seq, mono_ns, wall_ms, topic, payload}``
    (payload a dict), in seq order, read ``chunk`` rows at a time (exports, offline jobs).

    ``images``: a camera frame kept with ``--record-camera`` (``events.image``) carries its
    image in the payload as ``data_b64``, the exports' form of it; without, none is read."""
    import base64

    after = 0
    columns = [Event.seq, Event.mono_ns, Event.wall_ms, Event.topic, Event.payload]
    while True:
        query = (select(*columns, *([Event.image] if images else []))
                 .where(Event.session_id == session_id, Event.seq > after))
        if topics is not None:
            query = query.where(Event.topic.in_(list(topics)))
        rows = db.execute(query.order_by(Event.seq).limit(chunk)).all()
        for row in rows:
            out = dict(zip(EXPORT_COLUMNS, row[:len(EXPORT_COLUMNS)], strict=True))
            image = row[-1] if images else None
            if isinstance(image, bytes) and isinstance(out["payload"], dict):
                out["payload"] = {**out["payload"], "data_b64": base64.b64encode(image).decode()}
            yield out
        if len(rows) < chunk:
            return
        after = rows[-1].seq


def _commit(db: Session, duplicate: str) -> None:
    try:
        db.commit()
    except IntegrityError:
        db.rollback()
        raise ValueError(duplicate) from None


__all__ = ["EXPORT_COLUMNS", "ID_MAX", "JOIN_CODE_ALPHABET", "NewEvent",
           "SessionEnded", "UnknownSession", "stored_stamps",
           "add_events", "append_events", "append_many", "create_participant", "create_session",
           "create_study", "FACE_TOPICS", "topics_without_face",
           "get_event", "get_participant",
           "get_participant_by_code", "get_session", "list_audit",
           "get_session_by_join_code",
           "iter_export_rows", "latest_events", "list_events", "list_participants",
           "list_sessions", "new_join_code", "reserve_seqs", "set_status", "StatusConflict",
           "transition_status"]
