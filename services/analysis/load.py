"""Recorded sessions from a study database, for the offline jobs (``analyze``, ``replay``).

One loader: it lists the sessions, keeps those asked for, loads each one's protocol and reads
its events; a session that cannot be used is *skipped* with the reason, never a crash. What a
job needs from the events is its own ``build`` step, which raises :class:`CorruptSession`.
"""

from __future__ import annotations

from collections.abc import Callable, Collection, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

PAGE = 10_000
#: ``--participants`` of replay, analyze cues and export: which participants' sessions are used.
PARTICIPANT_CHOICES = ("real", "simulated", "all")

Event = tuple[int, str, dict[str, Any], float]
"""(seq, topic, payload, wall_ms) of one recorded event."""

T = TypeVar("T")


class CorruptSession(ValueError):
    """A recorded session that cannot be analysed or replayed; the message says why (the
    session is reported as skipped)."""


@dataclass
class SessionData:
    session_id: str
    participant: str
    protocol: str
    variant: str
    status: str
    participant_kind: str = "real"
    """``real`` or ``simulated`` (``lunaa simulate``)."""
    events: list[Event] = field(default_factory=list)


@dataclass
class Skipped:
    session_id: str
    protocol: str
    reason: str

    def as_dict(self) -> dict[str, str]:
        return {"session_id": self.session_id, "protocol": self.protocol, "reason": self.reason}


@dataclass
class Recorded(Generic[T]):
    """What :func:`load_recorded` found: the jobs' items with their protocols, and the skipped."""

    items: list[tuple[T, Any]] = field(default_factory=list)
    skipped: list[Skipped] = field(default_factory=list)
    participants: dict[str, set[str]] = field(default_factory=dict)
    """Participant codes of the sessions in ``items``, by kind (``real``, ``simulated``)."""


def participant_counts(used: dict[str, set[str]]) -> dict[str, int]:
    """How many participants of each kind: ``{"real": n, "simulated": m}``."""
    return {k: len(used.get(k, ())) for k in ("real", "simulated")}


def participants_report(counts: dict[str, int]) -> tuple[str, str | None]:
    """The first report line of a job (how many participants of each kind it used) and, when
    they mix both kinds, a warning for stderr."""
    line = f"participants: {counts['real']} real, {counts['simulated']} simulated"
    warning = None
    if counts["real"] and counts["simulated"]:
        warning = ("warning: real and simulated participants are mixed in these results; "
                   "--participants real (or simulated) keeps one kind")
    return line, warning


def kind_matches(kind: str, participants: str) -> bool:
    """Whether a participant of ``kind`` is selected by ``--participants``."""
    if participants not in PARTICIPANT_CHOICES:
        raise ValueError(f"--participants {participants!r}: one of "
                         f"{', '.join(PARTICIPANT_CHOICES)}")
    return participants == "all" or kind == participants


def open_db(db: str) -> Any:
    """A session factory for an existing database (:func:`storage.db.open_existing`)."""
    from storage.db import open_existing, session_factory

    return session_factory(open_existing(db))


def read_events(db: Any, session_id: str, topics: Iterable[str] | None = None) -> list[Event]:
    """(seq, topic, payload, wall_ms) of every event (of ``topics``), in seq order (Core rows,
    no ORM objects: a session holds thousands of face frames)."""
    from storage import repo

    return [(r["seq"], r["topic"], r["payload"], r["wall_ms"])
            for r in repo.iter_export_rows(db, session_id=session_id, chunk=PAGE,
                                           topics=topics)]


def session_run(events: Sequence[Event]) -> int | None:
    """The run the session's (last) ``start`` command named (``Control.run``); None: all."""
    starts = [p for _, t, p, _ in events if t == "control" and p.get("command") == "start"]
    run = starts[-1].get("run") if starts else None
    return run if isinstance(run, int) else None


def expected_episodes(protocol: Any, events: Sequence[Event]) -> int:
    """Episodes a complete session plays (:func:`services.protocols.planned_episodes`)."""
    from services.protocols import planned_episodes

    return len(planned_episodes(protocol, session_run(events)))


def load_recorded(factory: Any, build: Callable[[SessionData, Any], T], *,
                  protocols: Collection[str] | None = None,
                  session_ids: Collection[str] | None = None,
                  topics: Iterable[str] | None = None,
                  participants: str = "all",
                  protocol_dir: Any = None) -> Recorded[T]:
    """``build(session, protocol)`` of every selected session, with its protocol; skipped:

    - ``session_ids`` not in the database (``not in the database``);
    - an unknown or broken protocol (``protocol 'name': <first line of the error>``);
    - events that cannot be read (a payload column that is not JSON, e.g.);
    - whatever ``build`` refuses with :class:`CorruptSession` (its message is the reason).

    ``topics``: read only these events (default all); ``participants``: ``real``,
    ``simulated`` or ``all`` (:data:`PARTICIPANT_CHOICES`). Sessions come in creation order.
    """
    from services.protocols import load_protocol
    from storage import repo

    out: Recorded[T] = Recorded()
    with factory() as db:
        sessions = [(s.id, s.participant.code, s.protocol, s.variant, s.status,
                     s.participant.kind) for s in repo.list_sessions(db)]
    if session_ids is not None:
        known = {s[0] for s in sessions}
        out.skipped += [Skipped(sid, "", "not in the database")
                        for sid in sorted(set(session_ids) - known)]
        sessions = [s for s in sessions if s[0] in set(session_ids)]
    cache: dict[str, Any] = {}
    for sid, code, proto_name, variant, status, kind in sessions:
        if protocols is not None and proto_name not in protocols:
            continue
        if not kind_matches(kind, participants):
            continue
        if proto_name not in cache:
            try:
                cache[proto_name] = load_protocol(proto_name, protocol_dir)
            except Exception as err:  # noqa: BLE001 - a protocol file gone or broken
                cache[proto_name] = err
        proto = cache[proto_name]
        if isinstance(proto, Exception):
            out.skipped.append(Skipped(sid, proto_name, f"protocol {proto_name!r}: "
                                                        f"{_first_line(proto)}"))
            continue
        try:
            with factory() as db:
                data = SessionData(sid, code, proto_name, variant, status, kind,
                                   read_events(db, sid, topics))
            out.items.append((build(data, proto), proto))
            out.participants.setdefault(kind, set()).add(code)
        except CorruptSession as err:
            out.skipped.append(Skipped(sid, proto_name, str(err)))
        except Exception as err:  # noqa: BLE001 - e.g. a payload column that is not JSON
            out.skipped.append(Skipped(sid, proto_name, f"corrupt: {type(err).__name__}: "
                                                        f"{_first_line(err)[:200]}"))
    return out


def _first_line(err: BaseException) -> str:
    lines = str(err).splitlines()
    return lines[0] if lines else type(err).__name__


#: Topics whose payloads the analysis reads; they are validated against their models. Others
#: need only be JSON objects (camera frames, e.g., are stored as metadata without the image).
ANALYSED_TOPICS = frozenset({"state", "advice_request", "advice", "face_aus", "episode"})


def validate(events: Iterable[Event]) -> list[Event]:
    """Payloads of :data:`ANALYSED_TOPICS` checked against their topic's model, every payload
    a JSON object of a known topic; :class:`CorruptSession` otherwise."""
    from services.common.messages import model_for

    out = []
    for seq, topic, payload, wall_ms in events:
        if not isinstance(payload, dict):
            raise CorruptSession(f"event {seq} ({topic}): payload is not a JSON object")
        try:
            model = model_for(topic)
            if topic in ANALYSED_TOPICS:
                model.model_validate(payload)
        except Exception as err:  # noqa: BLE001 - pydantic or unknown topic: the reason is kept
            first = str(err).splitlines()
            raise CorruptSession(f"event {seq} ({topic}): "
                                 f"{first[0] if first else type(err).__name__}") from None
        out.append((seq, topic, payload, wall_ms))
    return out


def load_sessions(factory: Any, *, protocols: Iterable[str] | None = None,
                  include_partial: bool = False, protocol_dir: Any = None,
                  participants: str = "all", session_ids: Collection[str] | None = None,
                  ) -> tuple[list[tuple[SessionData, Any]], list[Skipped]]:
    """Sessions ``analyze cues`` can use, with their protocol, and the skipped ones.

    Skipped besides :func:`load_recorded`'s: corrupt (an event that is not valid JSON or does
    not validate against its topic's model); partial (not finished or stopped, or fewer
    episodes recorded than the session plays; ``include_partial`` keeps them); no advice.
    """
    from storage.models import FINAL_STATUSES

    def build(s: SessionData, proto: Any) -> SessionData:
        try:
            s.events = validate(s.events)
            want = expected_episodes(proto, s.events)
        except (CorruptSession, ValueError) as err:
            raise CorruptSession(f"corrupt: {err}") from None
        n_ep = sum(1 for _, t, _, _ in s.events if t == "episode")
        if not include_partial and (s.status not in FINAL_STATUSES or n_ep < want):
            raise CorruptSession(f"partial: status {s.status}, {n_ep} of {want} episodes")
        if not any(t == "advice" for _, t, _, _ in s.events):
            raise CorruptSession("no advice recorded")
        return s

    found = load_recorded(factory, build, protocols=set(protocols) if protocols else None,
                          protocol_dir=protocol_dir, participants=participants,
                          session_ids=session_ids)
    return found.items, found.skipped
