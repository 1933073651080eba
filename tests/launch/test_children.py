"""services/launch/children.py: the children's command lines, the checks before start,
liveliness."""

from __future__ import annotations

import os
import socket
import sqlite3
from pathlib import Path

import pytest

from services.cli import UsageError, build_parser
from services.common import bus
from services.common.liveliness import LiveServices
from services.common.settings import ZenohSettings
from services.launch.children import (
    check_database,
    check_endpoint,
    check_port,
    prepare_database,
    serve_argv,
    service_argv,
)
from services.launch.cli import SERVICES


@pytest.mark.parametrize("name", sorted(SERVICES))
def test_service_argv_parses_with_our_parser(name: str) -> None:
    argv = service_argv(name, "tcp/127.0.0.1:7447", sim="logic")
    args = build_parser().parse_args(argv[3:])  # after `python -m services.cli`
    assert (args.command, args.name, args.mode, args.connect) == (
        "service", name, "client", ["tcp/127.0.0.1:7447"])
    assert (args.sim == "logic") == (name == "robot_sim")


def test_serve_argv_parses_with_our_parser() -> None:
    argv = serve_argv("tcp/127.0.0.1:7447", db="x.db", host="0.0.0.0", port=8123,
                      log_level="warning")
    args = build_parser().parse_args(argv[3:])
    assert (args.command, args.db, args.host, args.port, args.log_level, args.connect) == (
        "serve", "x.db", "0.0.0.0", 8123, "warning", ["tcp/127.0.0.1:7447"])
    assert args.lsl is False


def test_up_lsl_reaches_the_study_server(monkeypatch: pytest.MonkeyPatch) -> None:
    """``lunaa up --lsl`` (or ``LUNAA_LSL=1``) gives its study server ``--lsl``; the server's
    settings then open the marker outlets."""
    from services.study_server.cli import build_settings

    monkeypatch.delenv("LUNAA_LSL", raising=False)
    assert build_parser().parse_args(["up", "--lsl"]).lsl is True
    assert build_parser().parse_args(["up"]).lsl is False
    argv = serve_argv("tcp/127.0.0.1:7447", db="x.db", host="127.0.0.1", port=8123, lsl=True)
    args = build_parser().parse_args(argv[3:])
    assert args.lsl is True
    assert build_settings(args, "t" * 20).lsl.enabled is True
    monkeypatch.setenv("LUNAA_LSL", "1")
    assert build_parser().parse_args(["serve"]).lsl is True


@pytest.mark.parametrize("raw, seconds", [(None, 5.0), ("", 5.0), ("0", 0.0), (" 2.5 ", 2.5)])
def test_start_resend_s_from_the_environment(monkeypatch: pytest.MonkeyPatch, raw: str | None,
                                             seconds: float) -> None:
    """``LUNAA_START_RESEND_S`` sets the study server's first wait before a start is sent
    again (0: never); unset or empty, the default."""
    from services.study_server.cli import START_RESEND_ENV, build_settings

    if raw is None:
        monkeypatch.delenv(START_RESEND_ENV, raising=False)
    else:
        monkeypatch.setenv(START_RESEND_ENV, raw)
    args = build_parser().parse_args(serve_argv("tcp/127.0.0.1:7447", db="x.db",
                                                host="127.0.0.1", port=8123)[3:])
    assert build_settings(args, "t" * 20).start_resend_s == seconds


@pytest.mark.parametrize("raw", ["abc", "-1", "nan", "inf", "5s"])
def test_a_bad_start_resend_s_is_one_line_and_makes_no_database(
        monkeypatch: pytest.MonkeyPatch, tmp_path: Path, capsys: pytest.CaptureFixture[str],
        raw: str) -> None:
    from services.cli import main
    from services.study_server.cli import START_RESEND_ENV

    monkeypatch.setenv(START_RESEND_ENV, raw)
    db = tmp_path / "x.db"
    assert main(["serve", "--db", str(db), "--port", "8123"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == (f"lunaa: error: {START_RESEND_ENV}={raw!r}: must be a number of seconds "
                   ">= 0 (0: never send a start again)")
    assert not db.exists()


def test_a_busy_port_names_its_process() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        port = s.getsockname()[1]
        with pytest.raises(UsageError) as err:
            check_port("127.0.0.1", port, f"--port {port}")
        assert str(err.value).startswith(f"--port {port}: port {port} is already in use by "
                                         f"pid {os.getpid()} (")
        with pytest.raises(UsageError, match=f"pid {os.getpid()}"):
            check_endpoint(f"tcp/127.0.0.1:{port}", "--listen")
    check_port("127.0.0.1", port, "--port")  # free again


def test_bad_endpoint_is_refused() -> None:
    with pytest.raises(UsageError, match="expected tcp/<host>:<port>"):
        check_endpoint("tcp/nohostport", "--listen tcp/nohostport")


def test_database_checks(tmp_path: Path) -> None:
    assert check_database(str(tmp_path / "study.db")) is True  # new: the server creates it
    assert list(tmp_path.iterdir()) == []  # and the check created nothing
    with pytest.raises(UsageError, match=r"--db .*typo/study\.db: no such directory .*typo "
                                         r"\(a new database is made only in a directory that "
                                         r"exists\)"):
        check_database(str(tmp_path / "typo" / "study.db"))
    assert not (tmp_path / "typo").exists()
    with pytest.raises(UsageError, match=r"^--db /proc/x\.db: cannot make a database file in "
                                         r"/proc: "):
        check_database("/proc/x.db")  # a directory that exists but takes no file (even root's)
    good = tmp_path / "good.db"
    sqlite3.connect(good).close()
    assert check_database(str(good)) is False
    with pytest.raises(UsageError, match="is a directory"):
        check_database(str(tmp_path))
    junk = tmp_path / "junk.db"
    junk.write_text("not a database at all, just some text " * 20)
    with pytest.raises(UsageError, match=r"junk\.db: cannot open the database: file is not a "
                                         r"database"):
        check_database(str(junk))


def test_live_services_follow_tokens(router: str) -> None:
    watcher_z = bus.open_session(ZenohSettings(mode="client", connect=[router]))
    z = bus.open_session(ZenohSettings(mode="client", connect=[router]))
    try:
        before = bus.declare_token(z, "learner", "early")  # there before the watcher: history
        live = LiveServices(watcher_z)
        try:
            assert live.wait(lambda alive: "learner" in alive, 30), live.services()
            assert live.missing(["learner", "robot_sim"]) == ["robot_sim"]
            token = bus.declare_token(z, "robot_sim", "late")
            assert live.wait(lambda alive: {"learner", "robot_sim"} <= alive, 30)
            token.undeclare()
            before.undeclare()
            assert live.wait(lambda alive: not alive, 30), live.services()
        finally:
            live.close()
    finally:
        z.close()
        watcher_z.close()


def test_an_older_world_readable_database_is_made_owner_only_and_said(tmp_path: Path) -> None:
    """A database made before 0600 (0644 with its -wal and -shm): up / serve tighten it to
    0600 and say so; a new one is made 0600; an owner-only one is left alone."""
    import stat

    db = tmp_path / "old.db"
    sqlite3.connect(db).close()
    for name in ("old.db", "old.db-wal", "old.db-shm"):
        (tmp_path / name).touch()
        os.chmod(tmp_path / name, 0o644)
    line = prepare_database(str(db))
    assert line == f"database {db} was readable by others (mode 644): made owner-only (0600)"
    modes = {p.name: stat.S_IMODE(p.stat().st_mode) for p in tmp_path.iterdir()}
    assert modes["old.db"] == 0o600 and set(modes.values()) == {0o600}, modes
    assert prepare_database(str(db)) is None
    new = tmp_path / "new.db"
    assert prepare_database(str(new)) == f"new database: {new} (no file was there; made " \
                                         "owner-only)"
    assert stat.S_IMODE(new.stat().st_mode) == 0o600
    url = tmp_path / "url.db"  # a sqlite:/// URL is a file as well
    assert prepare_database(f"sqlite:///{url}") == f"new database: {url} (no file was there; " \
                                                   "made owner-only)"
    with pytest.raises(UsageError, match="no such directory"):
        check_database(f"sqlite:///{tmp_path}/typo/x.db")
