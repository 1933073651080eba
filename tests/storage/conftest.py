"""Fixtures of the storage tests: a migrated database of each backend (``db_url``: a SQLite file
or a PostgreSQL database), a participant's session, another connection holding the write lock."""

from __future__ import annotations

import sqlite3
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import pytest
from sqlalchemy import Engine, make_url
from sqlalchemy.orm import Session, sessionmaker

from storage import repo
from storage.db import init_db, is_sqlite, session_factory
from storage.models import StudySession


@pytest.fixture
def engine(db_url: str) -> Iterator[Engine]:
    eng = init_db(db_url)
    yield eng
    eng.dispose()


@pytest.fixture
def factory(engine: Engine) -> sessionmaker[Session]:
    return session_factory(engine)


@pytest.fixture
def db(factory: sessionmaker[Session]) -> Iterator[Session]:
    with factory() as s:
        yield s


@pytest.fixture
def make_session(db: Session) -> Callable[..., StudySession]:
    """``make_session(code="P01", protocol="ex1a")``: a new session of that participant."""

    def make(code: str = "P01", protocol: str = "ex1a") -> StudySession:
        existing = [p for p in repo.list_participants(db) if p.code == code]
        participant = existing[0] if existing else repo.create_participant(db, code=code)
        return repo.create_session(db, participant_id=participant.id, protocol=protocol,
                                   variant="lunaa-bcr", seed=7)

    return make


def raw_connection(url: str) -> Any:
    """A plain DB-API connection to ``url`` (sqlite3 or psycopg, no SQLAlchemy), in autocommit:
    another process's view of the database."""
    if is_sqlite(url):
        return sqlite3.connect(str(make_url(url).database), isolation_level=None, timeout=30)
    import psycopg

    dsn = make_url(url).set(drivername="postgresql").render_as_string(hide_password=False)
    return psycopg.connect(dsn, autocommit=True)


@contextmanager
def write_lock(url: str) -> Iterator[Callable[[str], Any]]:
    """Hold the database's write lock from another connection until the block ends; yields
    ``execute(sql) -> cursor`` on that connection. SQLite: ``BEGIN IMMEDIATE`` (a committer
    waits, then gets "database is locked"); PostgreSQL: ``LOCK TABLE sessions IN EXCLUSIVE
    MODE`` (reads go on, the recorder's seq reservation, an UPDATE of sessions, waits)."""
    conn = raw_connection(url)
    try:
        conn.execute("BEGIN IMMEDIATE" if is_sqlite(url) else "BEGIN")
        if not is_sqlite(url):
            conn.execute("LOCK TABLE sessions IN EXCLUSIVE MODE")
        try:
            yield conn.execute
        finally:
            conn.execute("COMMIT")
    finally:
        conn.close()
