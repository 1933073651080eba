"""``lunaa serve``: the study server (REST, pages, WebSockets) on one host and port."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any

#: uvicorn refuses frames this many times the app's own limit (the app answers in between).
WS_HARD_LIMIT_FACTOR = 4
#: ``1`` / ``true``: ``lunaa serve`` (and the server ``lunaa up`` starts) keeps camera images.
RECORD_CAMERA_ENV = "LUNAA_RECORD_CAMERA"
START_RESEND_ENV = "LUNAA_START_RESEND_S"


def websocket_options(max_frame_bytes: int) -> dict[str, Any]:
    """uvicorn's WebSocket options of the study server (``lunaa serve`` and the tests' server).

    permessage-deflate is off: the pages get small JSON frames and camera pictures (JPEG, as
    base64 text or bytes), which do not compress, on a LAN or loopback where bandwidth is not
    short; compressing every frame cost the server 12 % of its CPU at 50 tablets (issue 19's
    profile), and the tablet's own frames are a few hundred bytes."""
    return {"ws_max_size": max_frame_bytes * WS_HARD_LIMIT_FACTOR,
            "ws_per_message_deflate": False}


def register(sub: Any) -> None:
    from services.common.defaults import DEFAULT_DB, DEFAULT_PORT
    from services.launch.cli import add_zenoh_options
    from services.lsl.settings import LSL_ENV, env_enabled

    p = sub.add_parser("serve", help="run the study server (dashboard, tablet pages, REST)")
    p.add_argument("--db", default=DEFAULT_DB, metavar="PATH",
                   help=f"SQLite file or SQLAlchemy URL (default ./{DEFAULT_DB})")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=DEFAULT_PORT,
                   help=f"port (default {DEFAULT_PORT})")
    add_zenoh_options(p, "Zenoh with its study_server.json5, and HTTPS with its "
                         "https-cert.pem / https-key.pem")
    p.add_argument("--allow-origin", action="append", default=[], metavar="ORIGIN",
                   help="extra WebSocket origin, e.g. http://10.0.0.7:8000 (repeatable)")
    p.add_argument("--public-url", metavar="URL",
                   help="base of tablet URLs given to experimenters (default: request URL)")
    p.add_argument("--record-camera", action="store_true",
                   default=os.environ.get(RECORD_CAMERA_ENV, "").lower() in ("1", "true", "yes"),
                   help="keep the camera frames (the robot's scene, never faces) in the database "
                        f"for the dashboard's step-through (default: ${RECORD_CAMERA_ENV})")
    p.add_argument("--lsl", action="store_true", default=env_enabled(),
                   help="publish every recorded event as a marker on a Lab Streaming Layer "
                        f"stream 'lunaa' of type Markers (default: ${LSL_ENV}; needs the lsl "
                        "extra)")
    p.add_argument("--log-level", default="info",
                   choices=["critical", "error", "warning", "info", "debug"])
    p.set_defaults(func=run_serve)


def build_settings(args: argparse.Namespace, token: str) -> Any:
    from services.common.settings import load_settings
    from services.launch.cli import zenoh_config_file
    from services.lsl.settings import MarkerSettings
    from services.study_server.config import TOKEN_ENV, ServerSettings
    from services.study_server.token import MIN_TOKEN_CHARS
    from storage.db import normalise_url

    if not 0 < args.port < 65536:
        raise ValueError(f"--port {args.port}: must be 1-65535")
    if len(token) < MIN_TOKEN_CHARS:
        raise ValueError(f"{TOKEN_ENV} must be at least {MIN_TOKEN_CHARS} characters")
    config = zenoh_config_file(args, "study_server")
    groups = {} if config is None else {"zenoh": {"config_file": str(config)}}
    base = load_settings(connect=args.connect, listen=args.listen, mode=args.mode, **groups)
    db = args.db if "://" in args.db else str(Path(args.db).expanduser().resolve())
    return ServerSettings(db_url=normalise_url(db), token=token, zenoh=base.zenoh,
                          protocol_dir=base.protocol_dir, allowed_origins=args.allow_origin,
                          public_url=args.public_url,
                          record_camera=bool(getattr(args, "record_camera", False)),
                          lsl=MarkerSettings(enabled=bool(getattr(args, "lsl", False))),
                          start_resend_s=start_resend_s(
                              ServerSettings.model_fields["start_resend_s"].default))


def start_resend_s(default: float) -> float:
    """``$LUNAA_START_RESEND_S`` (seconds, 0: never), else ``default``; a ValueError that names
    the variable for anything else than a number >= 0."""
    raw = os.environ.get(START_RESEND_ENV, "").strip()
    if not raw:
        return default
    try:
        value = float(raw)
    except ValueError:
        value = -1.0
    if not value >= 0 or value == float("inf"):
        raise ValueError(f"{START_RESEND_ENV}={raw!r}: must be a number of seconds >= 0 "
                         "(0: never send a start again)")
    return value


def _freeze_startup_heap() -> None:
    from services.common.heap import freeze_startup_heap

    print(f"[serve] {freeze_startup_heap()} start-up objects frozen (gc.freeze): full "
          "collections skip them", file=sys.stderr, flush=True)


def run_serve(args: argparse.Namespace) -> int:
    import uvicorn

    from services.common.defaults import dashboard_url
    from services.launch.children import prepare_database
    from services.study_server.config import TOKEN_HANDED_OVER_ENV
    from services.study_server.main import create_app
    from services.study_server.token import check_environment_token, describe, resolve_token

    if not 0 < args.port < 65536:  # before the token: a refused start leaves no token file
        raise ValueError(f"--port {args.port}: must be 1-65535")
    check_environment_token()  # before the database: a refused start makes no file
    start_resend_s(0.0)  # so is a bad $LUNAA_START_RESEND_S
    made = prepare_database(args.db)  # a mistyped --db: one line, nothing made
    if made:
        print(f"[serve] {made}", file=sys.stderr, flush=True)
    cert = key = None
    if getattr(args, "secure", None):
        from services.secure import https_files

        cert, key = (str(p) for p in https_files(args.secure))
    token, source, path = resolve_token(args.db)
    settings = build_settings(args, token)
    # once the lifespan built the database, Zenoh, the recorder and the bridge: the start-up
    # objects out of the cyclic collector (a full collection of them paused serve 261 ms)
    app = create_app(settings, on_started=_freeze_startup_heap)
    print(f"[serve] dashboard: {dashboard_url(args.host, args.port, https=cert is not None)}",
          file=sys.stderr, flush=True)
    if not os.environ.get(TOKEN_HANDED_OVER_ENV):  # else the launcher said it
        print(f"[serve] {describe(token, source, path)}", file=sys.stderr, flush=True)
    print(f"[serve] database: {settings.db_url}", file=sys.stderr, flush=True)
    if settings.lsl.enabled:
        from services.lsl.outlet import require_pylsl

        require_pylsl()  # before the server starts: a missing extra is one line
        print(f"[serve] LSL markers: stream {settings.lsl.name!r} (type Markers, source id "
              f"{settings.lsl.source_prefix!r}, ':<station>' per station)", file=sys.stderr,
              flush=True)
    if settings.record_camera:
        print("[serve] camera frames are kept in the database (--record-camera)",
              file=sys.stderr, flush=True)
    uvicorn.run(app, host=args.host, port=args.port, log_level=args.log_level,
                **websocket_options(settings.max_frame_bytes), ws_ping_interval=20.0,
                ws_ping_timeout=20.0, ssl_certfile=cert, ssl_keyfile=key)
    return 0
