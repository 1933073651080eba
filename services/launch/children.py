"""The children a stack starts, for ``lunaa up`` and ``lunaa simulate`` alike: their command
lines, the checks before any of them starts, and readiness.

- The children's command lines (:func:`service_argv`, :func:`serve_argv`): one place, so the
  two launchers (and the tests) start the services the same way.
- The checks before anything starts (:func:`check_port`, :func:`check_database`): a busy
  port or an unusable database is one line naming the problem (and the process holding the
  port, when ``/proc`` tells it).
- Readiness from liveliness (:class:`services.common.liveliness.LiveServices`): a service is
  up once its token ``lunaa/v1/services/<service>/<instance>`` is on the bus
  (docs/PROTOCOL.md §5).
"""

from __future__ import annotations

import errno
import os
import socket
import sys
from pathlib import Path

from services.cli import UsageError

#: Service name -> module with ``main(settings, stop) -> None``.
SERVICES: dict[str, str] = {
    "learner": "services.learner.node",
    "robot_sim": "services.robot_sim.node",
    "cue_fusion": "services.cue_fusion.node",
}



def cli_argv() -> list[str]:
    """``lunaa`` as a child command line: this interpreter running ``services.cli``."""
    return [sys.executable, "-m", "services.cli"]


def service_argv(name: str, connect: str, *, sim: str | None = None,
                 zenoh_config: str | Path | None = None) -> list[str]:
    """``lunaa service <name>`` as a client of the router at ``connect`` (with
    ``zenoh_config`` loaded first: TLS, credentials)."""
    argv = [*cli_argv(), "service", name, "--mode", "client", "--connect", connect]
    if sim is not None and name == "robot_sim":
        argv += ["--sim", sim]
    if zenoh_config is not None:
        argv += ["--zenoh-config", str(zenoh_config)]
    return argv


def serve_argv(connect: str, *, db: str, host: str, port: int,
               log_level: str | None = None, secure: str | Path | None = None,
               lsl: bool = False) -> list[str]:
    """``lunaa serve`` (the study server) as a client of the router at ``connect``;
    ``secure``: the ``lunaa secure init`` directory (its Zenoh config, HTTPS)."""
    argv = [*cli_argv(), "serve", "--mode", "client", "--connect", connect, "--db", db,
            "--host", host, "--port", str(port)]
    if log_level is not None:
        argv += ["--log-level", log_level]
    if secure is not None:
        argv += ["--secure", str(secure)]
    if lsl:
        argv.append("--lsl")
    return argv


def client_endpoint(listen: str) -> str:
    """The endpoint a local client connects to for a router listening on ``listen``."""
    return listen.replace("0.0.0.0", "127.0.0.1").replace("[::]", "[::1]")


# --- checks before start ----------------------------------------------------------------------
def _listening_inodes(port: int) -> set[str]:
    inodes = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            f = line.split()
            # f[1] local address hex "0100007F:1D27", f[3] state (0A = LISTEN), f[9] inode
            if len(f) > 9 and f[3] == "0A" and int(f[1].rsplit(":", 1)[1], 16) == port:
                inodes.add(f[9])
    return inodes


def port_holder(port: int) -> str | None:
    """``pid N (command line)`` of the process listening on TCP ``port``, when visible."""
    inodes = {f"socket:[{i}]" for i in _listening_inodes(port)}
    if not inodes:
        return None
    for pid in sorted((p for p in os.listdir("/proc") if p.isdigit()), key=int):
        try:
            fds = os.listdir(f"/proc/{pid}/fd")
        except OSError:
            continue
        for fd in fds:
            try:
                if os.readlink(f"/proc/{pid}/fd/{fd}") in inodes:
                    raw = Path(f"/proc/{pid}/cmdline").read_bytes()
                    cmd = raw.replace(b"\0", b" ").decode(errors="replace").strip()
                    return f"pid {pid} ({cmd[:100]}{'...' if len(cmd) > 100 else ''})"
            except OSError:
                continue
    return None


def check_port(host: str, port: int, what: str) -> None:
    """Raise :class:`UsageError` when TCP ``host:port`` cannot be listened on (``what`` names
    the flag, e.g. ``--port 8000``), naming the process that holds it when it can."""
    family = socket.AF_INET6 if ":" in host.strip("[]") else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        # as uvicorn and Zenoh do: a port in TIME_WAIT is free, a listener is not
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host.strip("[]"), port))
            s.listen(1)
        except OSError as err:
            if err.errno == errno.EADDRINUSE:
                holder = port_holder(port)
                by = f"by {holder}" if holder else "by another process"
                raise UsageError(f"{what}: port {port} is already in use {by}; stop it or "
                                 f"choose another port") from None
            raise UsageError(f"{what}: cannot listen on {host}:{port}: "
                             f"{err.strerror or err}") from None


def check_endpoint(listen: str, what: str) -> None:
    """:func:`check_port` for a Zenoh ``tcp/`` or ``tls/<host>:<port>`` endpoint (other kinds:
    unchecked)."""
    if not listen.startswith(("tcp/", "tls/")):
        return
    host, _, port = listen[4:].rpartition(":")
    if not host or not port.isdigit():
        raise UsageError(f"{what}: expected {listen[:3]}/<host>:<port>, got {listen!r}")
    check_port(host, int(port), what)


def sqlite_path(db: str) -> Path | None:
    """The file of a SQLite ``--db`` (a path or a ``sqlite:///`` URL), absolute; None for
    another backend or an in-memory database."""
    from sqlalchemy import make_url

    from storage.db import is_sqlite, normalise_url

    url = normalise_url(db if "://" in db else str(Path(db).expanduser().resolve()))
    if not is_sqlite(url):
        return None
    database = make_url(url).database
    if not database or database == ":memory:" or database.startswith("file:"):
        return None
    return Path(database).expanduser().resolve()


def check_database(db: str) -> bool:
    """Raise :class:`UsageError` when the study database ``db`` cannot be opened or made: a
    SQLite path that is a directory, not a database, in a directory that does not exist (a
    mistyped ``--db`` must not start a new, empty study), or in one that takes no new file (a
    file is tried there and removed, since ``os.access`` says yes to root everywhere); a
    server that does not answer. Return whether the database is new (a SQLite file not there
    yet, which :func:`storage.db.create_database_file` makes). Makes nothing."""
    import tempfile

    from sqlalchemy import text
    from sqlalchemy.exc import SQLAlchemyError

    from storage.db import is_sqlite, make_engine, normalise_url

    url = normalise_url(db if "://" in db else str(Path(db).expanduser().resolve()))
    path = sqlite_path(db)
    if path is not None:
        if path.is_dir():
            raise UsageError(f"--db {db}: is a directory, not a database file")
        if not path.exists():
            if not path.parent.is_dir():
                raise UsageError(f"--db {db}: no such directory {path.parent} (a new database "
                                 f"is made only in a directory that exists)")
            try:
                with tempfile.NamedTemporaryFile(dir=path.parent, prefix=".lunaa-check-"):
                    pass
            except OSError as err:
                raise UsageError(f"--db {db}: cannot make a database file in {path.parent}: "
                                 f"{err.strerror or err}") from None
            return True
        if not os.access(path, os.R_OK | os.W_OK):
            raise UsageError(f"--db {db}: not readable and writable by this user")
    try:
        engine = make_engine(url)
        try:
            with engine.connect() as conn:
                conn.execute(text("SELECT 1 FROM sqlite_master LIMIT 1" if is_sqlite(url)
                                  else "SELECT 1"))
        finally:
            engine.dispose()
    except SQLAlchemyError as err:
        reason = str(getattr(err, "orig", None) or err).splitlines()[0]
        raise UsageError(f"--db {db}: cannot open the database: {reason}") from None
    return False


def prepare_database(db: str) -> str | None:
    """:func:`check_database`, then make a new SQLite file (owner-only) there and now, before
    anything starts, or make an existing one that others may read (made before databases were
    0600) owner-only with its -wal and -shm; the line saying so (None: nothing to say)."""
    import stat

    path = sqlite_path(db)
    if not check_database(db):
        if path is None:
            return None
        mode = stat.S_IMODE(path.stat().st_mode)
        if not mode & 0o077:
            return None
        for f in (path, *(path.with_name(path.name + s) for s in ("-wal", "-shm"))):
            if f.exists():
                os.chmod(f, 0o600)
        return (f"database {path} was readable by others (mode {mode:o}): made owner-only "
                f"(0600)")
    from storage.db import create_database_file

    assert path is not None  # only a SQLite file is new
    try:
        create_database_file(path)
    except OSError as err:
        raise UsageError(f"--db {db}: cannot make a database file in {path.parent}: "
                         f"{err.strerror or err}") from None
    return f"new database: {path} (no file was there; made owner-only)"


# --- readiness --------------------------------------------------------------------------------
def http_ok(url: str, timeout_s: float = 1.0, *, cafile: str | None = None) -> bool:
    """Whether ``GET url`` answers 200 (e.g. a study server's ``/healthz``); an https URL is
    verified against ``cafile`` (the lab CA) when given."""
    import ssl
    import urllib.request

    context = ssl.create_default_context(cafile=cafile) if cafile else None
    try:
        with urllib.request.urlopen(url, timeout=timeout_s, context=context) as r:
            return bool(r.status == 200)
    except OSError:
        return False


