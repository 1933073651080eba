"""The status change on a real PostgreSQL server: migrations apply, and of concurrent starts
exactly one wins (the row lock makes the waiting UPDATEs re-check their WHERE)."""

from __future__ import annotations

import threading

import pytest

pytestmark = pytest.mark.integration


@pytest.mark.parametrize("db_backend", ["postgresql"], indirect=True)
def test_concurrent_starts_on_postgresql_one_wins(db_url: str) -> None:
    from storage import repo
    from storage.db import init_db, session_factory

    engine = init_db(db_url)  # the migrations, on PostgreSQL
    factory = session_factory(engine)
    try:
        with factory() as db:
            p = repo.create_participant(db, code="PG-1")
            sid = repo.create_session(db, participant_id=p.id, protocol="ex1a",
                                      variant="lunaa-cr").id
        n = 5
        barrier = threading.Barrier(n)
        won: list[str] = []
        lost: list[str] = []

        def start() -> None:
            with factory() as db:
                barrier.wait()
                try:
                    won.append(repo.transition_status(db, session_id=sid, expected=("created",),
                                                      status="running").status)
                except repo.StatusConflict as err:
                    lost.append(err.status)

        threads = [threading.Thread(target=start) for _ in range(n)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(30)
        assert won == ["running"] and lost == ["running"] * (n - 1)
        with factory() as db:
            s = repo.set_status(db, session_id=sid, status="stopped")
            assert s.started_at is not None and s.ended_at is not None
            with pytest.raises(repo.StatusConflict, match="is stopped"):
                repo.transition_status(db, session_id=sid, expected=("paused",), status="running")
    finally:
        engine.dispose()


@pytest.mark.parametrize("db_backend", ["postgresql"], indirect=True)
def test_one_active_session_per_station_on_postgresql(db_url: str) -> None:
    """The partial unique index of migration 0004: of 4 sessions started at once on one station
    exactly one holds it; a stopped one frees it."""
    from storage import repo
    from storage.db import init_db, session_factory

    engine = init_db(db_url)
    factory = session_factory(engine)
    try:
        with factory() as db:
            p = repo.create_participant(db, code="PG-st")
            sids = [repo.create_session(db, participant_id=p.id, protocol="ex1a",
                                        variant="lunaa-cr", station="booth-a").id
                    for _ in range(4)]
        barrier = threading.Barrier(len(sids))
        won: list[str] = []
        busy: list[str] = []

        def start(sid: str) -> None:
            with factory() as db:
                barrier.wait()
                try:
                    repo.transition_status(db, session_id=sid, expected=("created",),
                                           status="running", assign={"station": "booth-a"})
                    won.append(sid)
                except repo.StationBusy as err:
                    busy.append(str(err))

        threads = [threading.Thread(target=start, args=(sid,)) for sid in sids]
        for t in threads:
            t.start()
        for t in threads:
            t.join(30)
        assert len(won) == 1 and len(busy) == 3, (won, busy)
        with factory() as db:
            assert repo.busy_stations(db) == {"booth-a": won[0]}
            repo.set_status(db, session_id=won[0], status="stopped")
            assert repo.busy_stations(db) == {}
    finally:
        engine.dispose()
