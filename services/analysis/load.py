"""Recorded sessions from the study database for analyses; corrupt or partial ones skipped."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from services.analysis.cues import CorruptSession, Event, validate

FINAL = ("finished", "stopped")
PAGE = 10_000


@dataclass
class SessionData:
    session_id: str
    participant: str
    protocol: str
    variant: str
    status: str
    events: list[Event] = field(default_factory=list)


@dataclass
class Skipped:
    session_id: str
    protocol: str
    reason: str

    def as_dict(self) -> dict[str, str]:
        return {"session_id": self.session_id, "protocol": self.protocol, "reason": self.reason}


def open_db(db: str) -> Any:
    """A session factory for an existing database (a missing SQLite file is an error)."""
    from storage.db import is_sqlite, make_engine, normalise_url, session_factory

    url = normalise_url(db)
    if is_sqlite(url):
        path = url.split("///", 1)[-1]
        if path and path != ":memory:" and not Path(path).is_file():
            raise ValueError(f"--db {db}: no such database file")
    return session_factory(make_engine(url))


def read_events(db: Any, session_id: str) -> list[Event]:
    """(seq, topic, payload, wall_ms) of every event, in seq order (Core rows, no ORM objects:
    a session holds thousands of face frames)."""
    from storage import repo

    return [(r["seq"], r["topic"], r["payload"], r["wall_ms"])
            for r in repo.iter_export_rows(db, session_id=session_id, chunk=PAGE)]


def expected_episodes(protocol: Any, events: list[Event]) -> int:
    """Episodes a complete session plays: all of the protocol's, or those of the run(s) its
    ``start`` commands named (``Control.run``)."""
    runs = [p.get("run") for _, t, p, _ in events if t == "control" and p.get("command") ==
            "start"]
    if not runs or any(r is None for r in runs) or protocol.task != "sorting":
        return int(protocol.n_episodes)
    return sum(1 for p in protocol.plan() if p.run in set(runs))


def load_sessions(factory: Any, *, protocols: Iterable[str] | None = None,
                  include_partial: bool = False, protocol_dir: Any = None
                  ) -> tuple[list[tuple[SessionData, Any]], list[Skipped]]:
    """Usable sessions with their protocol, and the skipped ones with the reason.

    Skipped: unknown protocol; corrupt (an event that is not valid JSON or does not validate
    against its topic's model); partial (not finished or stopped, or fewer episodes recorded
    than the protocol has; ``include_partial`` keeps them); no advice at all.
    """
    from services.protocols import load_protocol
    from storage import repo

    wanted = set(protocols) if protocols else None
    ok: list[tuple[SessionData, Any]] = []
    skipped: list[Skipped] = []
    cache: dict[str, Any] = {}
    with factory() as db:
        sessions = [(s.id, s.participant.code, s.protocol, s.variant, s.status)
                    for s in repo.list_sessions(db)]
    for sid, code, proto_name, variant, status in sessions:
        if wanted is not None and proto_name not in wanted:
            continue
        try:
            if proto_name not in cache:
                cache[proto_name] = load_protocol(proto_name, protocol_dir)
            proto = cache[proto_name]
        except Exception as err:  # noqa: BLE001 - a protocol file gone or broken
            skipped.append(Skipped(sid, proto_name, f"protocol: {str(err).splitlines()[0]}"))
            continue
        try:
            with factory() as db:
                events = validate(read_events(db, sid))
        except CorruptSession as err:
            skipped.append(Skipped(sid, proto_name, f"corrupt: {err}"))
            continue
        except Exception as err:  # noqa: BLE001 - e.g. a payload column that is not JSON
            skipped.append(Skipped(sid, proto_name, f"corrupt: {type(err).__name__}: "
                                                    f"{str(err).splitlines()[0][:200]}"))
            continue
        n_ep = sum(1 for _, t, _, _ in events if t == "episode")
        want = expected_episodes(proto, events)
        if not include_partial and (status not in FINAL or n_ep < want):
            skipped.append(Skipped(sid, proto_name, f"partial: status {status}, {n_ep} of "
                                                    f"{want} episodes"))
            continue
        if not any(t == "advice" for _, t, _, _ in events):
            skipped.append(Skipped(sid, proto_name, "no advice recorded"))
            continue
        ok.append((SessionData(sid, code, proto_name, variant, status, events), proto))
    return ok, skipped
