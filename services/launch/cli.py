"""``lunaa service <name>`` (one service in this process) and ``lunaa up`` (the whole stack)."""

from __future__ import annotations

import argparse
import importlib
import logging
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

from services.cli import UsageError
from services.launch.children import SERVICES as SERVICES  # re-exported


def add_config_options(p: argparse.ArgumentParser, secure_help: str,
                       config_help: str = "Zenoh JSON5 config loaded first (TLS, auth, access "
                                          "control)") -> None:
    """``--zenoh-config FILE`` and ``--secure DIR`` of every command on the bus; the command
    then loads :func:`zenoh_config_file` (``DIR/<its role>.json5``)."""
    p.add_argument("--zenoh-config", metavar="FILE", help=config_help)
    p.add_argument("--secure", metavar="DIR",
                   help=f"the directory of `lunaa secure init`: {secure_help}")


def add_zenoh_options(p: argparse.ArgumentParser, secure_help: str) -> None:
    """``--connect``, ``--listen`` and ``--mode`` of a command that joins the bus as one
    process (``lunaa service``, ``lunaa serve``), with :func:`add_config_options`."""
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="Zenoh endpoint to connect to (repeatable), e.g. tcp/10.0.0.5:7447")
    p.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help="Zenoh endpoint to listen on (repeatable)")
    p.add_argument("--mode", choices=["peer", "client", "router"], help="Zenoh mode")
    add_config_options(p, secure_help)


def register(sub: Any) -> None:
    from services.common.defaults import DEFAULT_DB, DEFAULT_PORT
    from services.lsl.settings import env_enabled as lsl_env_enabled

    svc = sub.add_parser("service", help="run one service in this process")
    add_zenoh_options(svc, "this service's <name>.json5 (TLS against the lab CA, its "
                           "credentials)")
    svc.add_argument("name", choices=sorted(SERVICES))
    svc.add_argument("--sim", choices=["logic", "pybullet"],
                     help="robot_sim: pybullet physics or pure logic")
    svc.add_argument("--openface-csv", metavar="FILE",
                     help="cue_fusion: tail this OpenFace 2.0 CSV for AU frames")
    svc.add_argument("--lsl-stream", metavar="NAME",
                     help="cue_fusion: read AU frames from this LSL stream instead of an "
                          "OpenFace CSV (channel map: LUNAA__CUE_FUSION__LSL__CHANNELS)")
    svc.add_argument("--pool", choices=["lop", "iop"], help="cue_fusion: opinion pool")
    svc.add_argument("--station", metavar="NAME",
                     help="robot_sim, cue_fusion: the station (booth) served, e.g. booth-a; "
                          "only sessions started there (default: none, the single-booth stack)")
    svc.set_defaults(func=run_service)

    up = sub.add_parser("up", help="embedded Zenoh router + every service, supervised")
    up.add_argument("--listen", default=None, metavar="ENDPOINT",
                    help="router endpoint (default tcp/127.0.0.1:7447)")
    up.add_argument("--sim", choices=["logic", "pybullet"], default="pybullet",
                    help="robot_sim: pybullet physics (headless) or the pure logic sim "
                         "(default pybullet)")
    up.add_argument("--services", default=",".join(SERVICES),
                    help=f"comma-separated services to start (default {','.join(SERVICES)}; "
                         "\"\" for none: router and study server only)")
    up.add_argument("--db", default=DEFAULT_DB, metavar="PATH",
                    help=f"study server: SQLite file or SQLAlchemy URL (default ./{DEFAULT_DB})")
    up.add_argument("--host", default="127.0.0.1", help="study server address (default 127.0.0.1)")
    up.add_argument("--port", type=int, default=DEFAULT_PORT,
                    help=f"study server port (default {DEFAULT_PORT})")
    up.add_argument("--no-server", action="store_true", help="do not start the study server")
    up.add_argument("--lsl", action="store_true", default=lsl_env_enabled(),
                    help="the study server publishes every recorded event as an LSL marker "
                         "(stream 'lunaa', type Markers; also LUNAA_LSL=1; the lsl extra)")
    add_config_options(up, "the router with TLS, credentials and access control, each "
                           "service with its own config, the study server over HTTPS "
                           "(docs/SECURITY.md)",
                       "the embedded router's Zenoh JSON5 config, loaded first")
    up.set_defaults(func=run_up)

    router = sub.add_parser("router", help="a Zenoh router alone (the Python binding in router "
                                           "mode), until Ctrl-C / SIGTERM")
    router.add_argument("--listen", default=None, metavar="ENDPOINT",
                        help="router endpoint (default: the config file's, else "
                             "tcp/127.0.0.1:7447)")
    add_config_options(router, "its router.json5 (TLS, credentials, access control)",
                       "the router's Zenoh JSON5 config, loaded first")
    router.set_defaults(func=run_router)


def _settings(args: argparse.Namespace) -> Any:
    from services.common.settings import load_settings

    groups: dict[str, Any] = {}
    if getattr(args, "sim", None):
        groups["robot_sim"] = {"sim": args.sim}
    cue: dict[str, Any] = {}
    if getattr(args, "openface_csv", None):
        cue["openface_csv"] = args.openface_csv
    if getattr(args, "pool", None):
        cue["pool"] = args.pool
    if getattr(args, "lsl_stream", None):
        from services.common.settings import Settings

        cue["lsl"] = {**Settings().cue_fusion.lsl.model_dump(), "stream": args.lsl_stream}
    if cue:
        groups["cue_fusion"] = cue
    config = zenoh_config_file(args, getattr(args, "name", None))
    if config is not None:
        groups["zenoh"] = {"config_file": str(config)}
    if getattr(args, "station", None):
        if args.name == "learner":
            raise UsageError("--station: a learner serves any station (the study server "
                             "assigns it sessions); give --station to robot_sim and cue_fusion")
        from services.common.keys import InvalidKey, validate_name

        try:
            groups["station"] = validate_name(args.station, "station")
        except InvalidKey as err:
            raise UsageError(f"--station {args.station!r}: {err}") from None
    return load_settings(connect=args.connect, listen=args.listen, mode=args.mode, **groups)


def zenoh_config_file(args: argparse.Namespace, role: str | None) -> Path | None:
    """The Zenoh config a command loads: ``--zenoh-config FILE``, or ``role``'s file in
    ``--secure DIR`` (``router.json5`` for a router, ``play.json5`` for ``lunaa play``...);
    not both."""
    from services.secure import role_config

    secure, file = getattr(args, "secure", None), getattr(args, "zenoh_config", None)
    if secure and file:
        raise UsageError("--secure and --zenoh-config: give one (--secure DIR picks "
                         "DIR/<service>.json5)")
    if file:
        path = Path(file).expanduser()
        if not path.is_file():
            raise UsageError(f"--zenoh-config {file}: no such file")
        return path.resolve()
    if secure and role is not None:
        return role_config(secure, role)
    return None


def _router_listen(args: argparse.Namespace, config: Path | None) -> str:
    """``--listen``, else the config file's first listen endpoint, else the default."""
    from services.common.settings import DEFAULT_ROUTER_ENDPOINT

    if args.listen:
        return str(args.listen)
    if config is not None:
        import json

        import zenoh

        try:
            endpoints = json.loads(zenoh.Config.from_file(str(config)).get_json(
                "listen/endpoints"))
        except zenoh.ZError as err:
            raise UsageError(f"{config}: not a Zenoh config: {str(err).splitlines()[0]}") from None
        if isinstance(endpoints, dict):
            endpoints = endpoints.get("router", [])
        if endpoints:
            return str(endpoints[0])
    return DEFAULT_ROUTER_ENDPOINT


def _stop_on_signals() -> threading.Event:
    stop = threading.Event()
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda *_: stop.set())
    return stop


def run_service(args: argparse.Namespace) -> int:
    settings = _settings(args)
    logging.basicConfig(level=settings.log_level,
                        format=f"%(asctime)s {args.name} %(levelname)s %(message)s")
    module = importlib.import_module(SERVICES[args.name])
    # built and about to take its first message: its start-up objects out of the collector
    module.main(settings, _stop_on_signals(), on_ready=lambda _node: _freeze(args.name))
    return 0


def _freeze(name: str) -> None:
    from services.common.heap import freeze_startup_heap

    logging.getLogger(f"services.{name}").info(
        "%d start-up objects frozen (gc.freeze): full collections skip them",
        freeze_startup_heap())


def _open_router(listen: str, config: Path | None = None) -> Any:
    from services.common import bus

    try:
        return bus.open_router(listen, config_file=config)
    except Exception as exc:  # zenoh raises a plain ZError when the port is taken
        reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise UsageError(f"cannot start the Zenoh router on {listen}: {reason[:200]}") from None


def run_router(args: argparse.Namespace) -> int:
    """``lunaa router``: what ``lunaa up`` embeds, alone (tests, benches, a lab's own router)."""
    from services.launch.children import check_endpoint

    config = zenoh_config_file(args, "router")
    listen = _router_listen(args, config)
    check_endpoint(listen, f"--listen {listen}")
    stop = _stop_on_signals()
    router = _open_router(listen, config)
    print(f"Zenoh router ready, listening on {listen}", flush=True)
    try:
        while not stop.wait(0.5):
            pass
    finally:
        router.close()
    return 0


def _hand_over_token(db: str) -> str:
    """Resolve the study server's token (environment, the file beside the database, or new)
    and hand it to the child through the environment, so a restarted server keeps it; the
    line to print. The child is told it was handed over (it says nothing more of it)."""
    import os

    from services.common.defaults import TOKEN_ENV, TOKEN_HANDED_OVER_ENV
    from services.study_server.token import describe, resolve_token

    token, source, path = resolve_token(db)
    os.environ[TOKEN_ENV] = token
    os.environ[TOKEN_HANDED_OVER_ENV] = "1"
    return f"[up] {describe(token, source, path)}"


def _announce_lab_url(secure: str, port: int) -> None:
    """Where the other machines reach a secured server listening on every interface: its
    certificate's first name (``secure init --hosts``). The tablet links the dashboard gives
    take the dashboard's own address, so it is opened there, not at 127.0.0.1."""
    from services.common.defaults import dashboard_url
    from services.secure import certificate_hosts, https_files

    names = [h for h in certificate_hosts(https_files(secure)[0])
             if h not in ("localhost", "127.0.0.1")]
    if names:
        print(f"[up] tablets and other machines: {dashboard_url(names[0], port, https=True)} "
              "(open the dashboard there: its tablet links take its address)", file=sys.stderr,
              flush=True)


def run_up(args: argparse.Namespace) -> int:
    """Check the ports and the database, open the router, then supervise the children; stop
    with the child's own message when one exits with a usage or configuration error."""
    from services.common.defaults import dashboard_url
    from services.common.liveliness import LiveServices
    from services.launch import children as stack
    from services.launch.supervisor import Child, ChildFailed, Supervisor

    names = [n.strip() for n in args.services.split(",") if n.strip()]
    unknown = sorted(set(names) - set(SERVICES))
    if unknown:
        raise UsageError(f"unknown service(s) {', '.join(unknown)}; known: "
                         f"{', '.join(SERVICES)}")
    router_config = zenoh_config_file(args, "router")
    listen = _router_listen(args, router_config)
    secure = args.secure
    if secure:
        if not listen.startswith("tls/"):
            raise UsageError(f"--secure with --listen {listen}: the secured router listens on "
                             "tls/<host>:<port>")
        configs = {name: zenoh_config_file(args, name) for name in [*names, "study_server"]}
    connect = stack.client_endpoint(listen)
    if getattr(args, "lsl", False):
        from services.lsl.outlet import require_pylsl

        require_pylsl()
    # every check before the first line is printed: a busy port is one line, not a half start
    stack.check_endpoint(listen, f"--listen {listen}")
    if not args.no_server:
        if not 0 < args.port < 65536:
            raise UsageError(f"--port {args.port}: must be 1-65535")
        stack.check_port(args.host, args.port, f"--port {args.port}")
        from services.study_server.token import check_environment_token

        check_environment_token()  # the server child would refuse it: say so before it starts
        made = stack.prepare_database(args.db)
        if made:  # said first: a mistyped --db shows at once
            print(f"[up] {made}", file=sys.stderr, flush=True)
        token_line = _hand_over_token(args.db)  # before the router: a bad token file stops it
    router = _open_router(listen, router_config)
    print(f"[up] Zenoh router listening on {listen}"
          f"{' (TLS, credentials, access control)' if secure else ''}", file=sys.stderr,
          flush=True)
    children = [Child(name, stack.service_argv(
        name, connect, sim=args.sim, zenoh_config=configs[name] if secure else None))
        for name in names]
    url = dashboard_url(args.host, args.port, https=bool(secure))
    if not args.no_server:
        print(token_line, file=sys.stderr, flush=True)
        print(f"[up] dashboard: {url}", file=sys.stderr, flush=True)
        if secure and args.host in ("0.0.0.0", "::"):
            _announce_lab_url(secure, args.port)
        children.append(Child("study_server", stack.serve_argv(
            connect, db=args.db, host=args.host, port=args.port, secure=secure,
            lsl=bool(getattr(args, "lsl", False)))))
    live = LiveServices(router)
    health = None if args.no_server else f"{url}healthz"
    cafile = None if not secure else str(Path(secure).expanduser().resolve() / "ca.pem")
    alive = ", ".join(names) + (" on the bus" if names else "")
    server = "" if health is None else (" and " if names else "") + "the study server answering"
    try:
        Supervisor(children).run(
            ready=lambda: not live.missing(names) and (health is None
                                                        or stack.http_ok(health, cafile=cafile)),
            on_ready=lambda: print(f"[up] ready: {alive}{server}", file=sys.stderr, flush=True))
    except ChildFailed as failed:
        raise UsageError(str(failed)) from None
    finally:
        live.close()
        time.sleep(0.1)
        router.close()
        print("[up] stopped", file=sys.stderr, flush=True)
    return 0
