"""Fixtures shared by every test folder: a real Zenoh router on a free loopback port, and the
study database on both backends (a SQLite file, or a database of a throwaway PostgreSQL cluster).
"""

from __future__ import annotations

import contextlib
import itertools
import os
import pwd
import shutil
import subprocess
import tempfile
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any, NoReturn

import pytest

from services.common import bus
from services.common.polling import free_port

#: ``LUNAA_TEST_POSTGRES=required`` (set by .ci/run): a missing PostgreSQL fails the tests that
#: need it instead of skipping them, so CI cannot pass without the PostgreSQL variants.
PG_REQUIRED_ENV = "LUNAA_TEST_POSTGRES"
BACKENDS = ("sqlite", "postgresql")


@pytest.fixture(scope="module")
def router() -> Iterator[str]:
    """An embedded Zenoh router (multicast scouting off) for one test module; its endpoint.

    Folders that need another shape (tests/integration: the router session itself) override it.
    """
    endpoint = bus.free_tcp_endpoint()
    r = bus.open_router(endpoint)
    yield endpoint
    r.close()


# --- the study database on SQLite and on PostgreSQL ---------------------------------------------
def pg_bin_dir() -> Path | None:
    """The directory of ``initdb`` and ``pg_ctl``: Debian's newest /usr/lib/postgresql/<ver>/bin,
    else wherever ``$PATH`` finds them; None where PostgreSQL is not installed."""
    debian = sorted(Path("/usr/lib/postgresql").glob("*/bin"),
                    key=lambda p: int(p.parent.name) if p.parent.name.isdigit() else 0)
    for d in reversed(debian):
        if (d / "initdb").is_file() and (d / "pg_ctl").is_file():
            return d
    found = shutil.which("pg_ctl")
    if found and (Path(found).resolve().parent / "initdb").is_file():
        return Path(found).resolve().parent
    return None


class PgCluster:
    """A throwaway PostgreSQL cluster: ``initdb`` into a temporary directory, ``pg_ctl start`` on
    a free loopback port (as the ``postgres`` user when we are root: the server refuses root),
    trust authentication, fsync off (nothing in it outlives the test run). :meth:`stop` removes
    it."""

    def __init__(self, bin_dir: Path) -> None:
        self.bin_dir = bin_dir
        self.as_user: list[str] = []
        self.root = Path(tempfile.mkdtemp(prefix="lunaa-pg-"))
        if os.geteuid() == 0:
            if shutil.which("runuser") is None:
                raise RuntimeError("running as root without runuser to become postgres")
            user = pwd.getpwnam("postgres")  # KeyError: no postgres user
            os.chown(self.root, user.pw_uid, user.pw_gid)
            self.as_user = ["runuser", "-u", "postgres", "--"]
        self.data = self.root / "data"
        self.log = self.root / "server.log"
        self.port = free_port()
        self._names = itertools.count(1)
        self._run("initdb", "-D", str(self.data), "-U", "postgres", "-A", "trust", "-E", "UTF8",
                  "--no-sync", "--no-instructions")
        self._run("pg_ctl", "-D", str(self.data), "-l", str(self.log), "-w", "-t", "60", "-o",
                  f"-p {self.port} -h 127.0.0.1 -k {self.root} -F -c max_connections=300",
                  "start")

    def _run(self, tool: str, *args: str) -> None:
        done = subprocess.run([*self.as_user, str(self.bin_dir / tool), *args], cwd=self.root,
                              capture_output=True, text=True, timeout=120)
        if done.returncode != 0:
            log = self.log.read_text() if self.log.exists() else ""
            raise RuntimeError(f"{tool} failed: {done.stdout}{done.stderr}{log}")

    def url(self, database: str = "postgres") -> str:
        return f"postgresql+psycopg://postgres@127.0.0.1:{self.port}/{database}"

    def _admin(self, sql: str) -> None:
        import psycopg

        with psycopg.connect(f"host=127.0.0.1 port={self.port} user=postgres dbname=postgres",
                             autocommit=True) as conn:
            conn.execute(sql)  # type: ignore[arg-type]  # our own names, no parameters

    def create_database(self) -> str:
        """A new, empty database (a unique name); its URL."""
        name = f"lunaa_{os.getpid()}_{next(self._names)}"
        self._admin(f'CREATE DATABASE "{name}" STRATEGY FILE_COPY')  # faster than WAL_LOG here
        return self.url(name)

    def drop_database(self, url: str) -> None:
        """Drop the database of ``url`` (closing what is still connected to it)."""
        self._admin(f'DROP DATABASE IF EXISTS "{url.rsplit("/", 1)[1]}" WITH (FORCE)')

    def stop(self) -> None:
        try:
            self._run("pg_ctl", "-D", str(self.data), "-m", "immediate", "-w", "stop")
        finally:
            shutil.rmtree(self.root, ignore_errors=True)


@pytest.fixture(scope="session")
def postgres_cluster() -> Iterator[PgCluster]:
    """One throwaway PostgreSQL cluster for the whole test run (started on first use). Skipped,
    with the reason, where PostgreSQL or psycopg is absent, unless ``$LUNAA_TEST_POSTGRES`` is
    ``required`` (CI), where that fails instead."""
    required = os.environ.get(PG_REQUIRED_ENV, "").lower() == "required"

    def absent(reason: str) -> NoReturn:
        if required:
            pytest.fail(f"{reason}, and {PG_REQUIRED_ENV}=required")
        pytest.skip(reason)

    try:
        import psycopg  # noqa: F401
    except ImportError:
        absent("psycopg is not installed (pip install 'psycopg[binary]')")
    bin_dir = pg_bin_dir()
    if bin_dir is None:
        absent("PostgreSQL's initdb / pg_ctl are absent (apt-get install postgresql)")
    try:
        cluster = PgCluster(bin_dir)
    except (RuntimeError, KeyError, OSError, subprocess.TimeoutExpired) as err:
        absent(f"cannot start a throwaway PostgreSQL cluster: {err}")
    try:
        yield cluster
    finally:
        cluster.stop()


class Databases:
    """Fresh, empty study databases of one backend (``sqlite`` or ``postgresql``)."""

    def __init__(self, backend: str, tmp: pytest.TempPathFactory,
                 cluster: PgCluster | None) -> None:
        self.backend, self._tmp, self._cluster = backend, tmp, cluster

    def new_url(self) -> str:
        """The URL of a new, empty database (a SQLite file in a new temporary directory, or a
        new PostgreSQL database); migrations are up to its user (``init_db``)."""
        if self._cluster is None:
            return f"sqlite:///{self._tmp.mktemp('db') / 'study.db'}"
        return self._cluster.create_database()

    def drop(self, url: str) -> None:
        if self._cluster is not None:
            self._cluster.drop_database(url)


@pytest.fixture(scope="module", params=BACKENDS)
def db_backend(request: pytest.FixtureRequest,
               tmp_path_factory: pytest.TempPathFactory) -> Databases:
    """THE parametrised database fixture: each test that uses it (directly, through ``db_url``
    or a fixture on it) runs on SQLite and on PostgreSQL. Module-scoped so a module-scoped
    server starts once per backend; a test may pick one backend with
    ``@pytest.mark.parametrize("db_backend", ["sqlite"], indirect=True)``."""
    cluster = request.getfixturevalue("postgres_cluster") if request.param == "postgresql" \
        else None
    return Databases(request.param, tmp_path_factory, cluster)


@pytest.fixture
def db_url(db_backend: Databases) -> Iterator[str]:
    """A fresh, empty study database of the test's backend, dropped afterwards."""
    url = db_backend.new_url()
    yield url
    db_backend.drop(url)


# --- services run in this process ---------------------------------------------------------------
@contextlib.contextmanager
def service_nodes(settings: Any, *names: str) -> Iterator[dict[str, Any]]:
    """The services ``names`` (``learner``, ``robot_sim``, ``cue_fusion``) run by their own
    ``main`` in threads of this process on ``settings``: yields their nodes by name once all
    are up, stops them afterwards."""
    import importlib

    stop, nodes, ready = threading.Event(), {}, threading.Condition()

    def on_ready(name: str) -> Any:
        def done(node: Any) -> None:
            with ready:
                nodes[name] = node
                ready.notify_all()
        return done

    threads = [threading.Thread(target=importlib.import_module(f"services.{name}.node").main,
                                args=(settings, stop, on_ready(name)), daemon=True,
                                name=f"test-{name}") for name in names]
    for t in threads:
        t.start()
    try:
        with ready:
            assert ready.wait_for(lambda: len(nodes) == len(names), 30), "nodes did not start"
        yield nodes
    finally:
        stop.set()
        for t in threads:
            t.join(10)
