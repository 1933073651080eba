"""The status change on a real PostgreSQL server: migrations apply, and of concurrent starts
exactly one wins (the row lock makes the waiting UPDATEs re-check their WHERE)."""

from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest

from services.common.polling import free_port, wait_until

pytestmark = pytest.mark.integration
PG_BIN = Path("/usr/lib/postgresql/15/bin")


def _tool(name: str) -> str | None:
    found = shutil.which(name)
    return found or (str(PG_BIN / name) if (PG_BIN / name).exists() else None)


@pytest.fixture(scope="module")
def pg_url(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """A throwaway PostgreSQL cluster on a free loopback port (run as ``postgres`` under root)."""
    pytest.importorskip("psycopg", reason="psycopg is not installed (pip install psycopg)")
    initdb, postgres = _tool("initdb"), _tool("postgres")
    if initdb is None or postgres is None:
        pytest.skip("PostgreSQL's initdb / postgres are absent (apt-get install postgresql)")
    as_user: list[str] = []
    root = tmp_path_factory.mktemp("pg")
    if os.geteuid() == 0:  # postgres refuses to run as root; pytest's folders are 0700 root
        if shutil.which("runuser") is None:
            pytest.skip("running as root without runuser to become the postgres user")
        as_user = ["runuser", "-u", "postgres", "--"]
        root = Path(tempfile.mkdtemp(prefix="lunaa-pg-"))
        root.chmod(0o777)
    data = root / "data"
    done = subprocess.run([*as_user, initdb, "-D", str(data), "-U", "postgres", "-A", "trust",
                           "--no-sync"], capture_output=True, text=True, cwd=root)
    assert done.returncode == 0, done.stdout + done.stderr
    port = free_port()
    log = (root / "pg.log").open("wb")
    proc = subprocess.Popen([*as_user, postgres, "-D", str(data), "-p", str(port),
                             "-h", "127.0.0.1", "-k", str(root), "-F"],
                            stdout=log, stderr=subprocess.STDOUT, cwd=root)
    url = f"postgresql+psycopg://postgres@127.0.0.1:{port}/postgres"

    def ready() -> bool:
        import psycopg

        assert proc.poll() is None, (root / "pg.log").read_text()
        try:
            psycopg.connect(f"host=127.0.0.1 port={port} user=postgres dbname=postgres",
                            connect_timeout=1).close()
        except psycopg.OperationalError:
            return False
        return True

    try:
        wait_until(ready, 30, "PostgreSQL to accept connections", interval=0.1)
        yield url
    finally:
        proc.terminate()
        proc.wait(20)
        log.close()
        if as_user:
            shutil.rmtree(root, ignore_errors=True)


def test_concurrent_starts_on_postgresql_one_wins(pg_url: str) -> None:
    from storage import repo
    from storage.db import init_db, session_factory

    engine = init_db(pg_url)  # the migrations, on PostgreSQL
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


def test_one_active_session_per_station_on_postgresql(pg_url: str) -> None:
    """The partial unique index of migration 0004: of 4 sessions started at once on one station
    exactly one holds it; a stopped one frees it."""
    from storage import repo
    from storage.db import init_db, session_factory

    engine = init_db(pg_url)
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
