"""Fixtures of the storage tests: a migrated SQLite file in tmp_path, a participant's session."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from sqlalchemy import Engine
from sqlalchemy.orm import Session, sessionmaker

from storage import repo
from storage.db import init_db, session_factory
from storage.models import StudySession


@pytest.fixture
def db_path(tmp_path: Path) -> Path:
    return tmp_path / "study.db"


@pytest.fixture
def engine(db_path: Path) -> Iterator[Engine]:
    eng = init_db(f"sqlite:///{db_path}")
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
