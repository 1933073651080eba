"""``lunaa play``: republish a recorded session over Zenoh with its timing (the I/O side)."""

from __future__ import annotations

import argparse
import base64
import queue
import sys
import threading
import time
from typing import Any

from services.cli import UsageError
from services.play.player import Player, with_episodes


def register(sub: Any) -> None:
    from services.launch.cli import add_config_options

    p = sub.add_parser("play", help="republish a recorded session over Zenoh (like rosbag play)")
    p.add_argument("--db", required=True, help="SQLite file (or SQLAlchemy URL) of the study")
    p.add_argument("--session", required=True, help="recorded session id")
    p.add_argument("--speed", type=float, default=1.0,
                   help="time factor: 2 = twice as fast, 0 = as fast as possible")
    p.add_argument("--start-episode", type=int, default=None, help="seek to this episode first")
    p.add_argument("--topics", default=None,
                   help="comma-separated topics to play (default: all but tables and control)")
    p.add_argument("--as-session", default=None,
                   help="publish under this session id (default: a fresh play-... id, which "
                        "the dashboard lists and the services ignore); an id "
                        "the study database holds is refused, so a live record is never "
                        "appended to; with --secure it must start with play-)")
    p.add_argument("--with-control", action="store_true",
                   help="republish the recorded control messages too (with an --as-session "
                        "that is not a play-... id they start, pause and stop a running learner "
                        "and robot_sim in it, their station and learner dropped: any "
                        "station-less instance serves; the services ignore play-... sessions, "
                        "where the dashboard shows the controls only)")
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="Zenoh endpoint (default: the lunaa up router)")
    p.add_argument("--mode", choices=["peer", "client"], default="client")
    add_config_options(p, "its play.json5 (TLS against the lab CA, the play credential, "
                          "which may publish into replay sessions play-... only)")
    p.set_defaults(func=run_play)


def _load(db_url: str, session_id: str,
          target: str) -> tuple[str, list[tuple[int, int, str, dict[str, Any]]]]:
    """The recorded session's protocol and its events ``(seq, mono_ns, topic, payload)``."""
    from storage import repo
    from storage.db import open_existing, session_factory

    engine = open_existing(db_url)
    try:
        with session_factory(engine)() as db:
            recorded = repo.get_session(db, session_id=session_id)
            if recorded is None:
                raise UsageError(f"no session {session_id!r} in {db_url}")
            if repo.get_session(db, session_id=target) is not None:
                # The recorder would append the replay to that session's record.
                raise UsageError(f"session {target!r} exists in {db_url}: play publishes into "
                                 "a new session id (leave out --as-session for a fresh one)")
            # images=True: a frame kept with --record-camera comes with its image (data_b64)
            return recorded.protocol, [(r["seq"], r["mono_ns"], r["topic"], r["payload"])
                                       for r in repo.iter_export_rows(db, session_id=session_id,
                                                                      images=True)]
    finally:
        engine.dispose()


def _commands(out: queue.Queue[str]) -> None:
    for line in sys.stdin:
        out.put(line.strip())


def run_play(args: argparse.Namespace) -> int:
    from services.common import bus
    from services.common.keys import (
        PLAY_PREFIX,
        TOPICS,
        Topic,
        build_play_key,
        is_play,
        new_session_id,
        validate_session_id,
    )
    from services.common.messages import model_for
    from services.common.settings import load_settings
    from services.launch.cli import zenoh_config_file

    topics = None
    if args.topics:
        topics = frozenset(t.strip() for t in args.topics.split(",") if t.strip())
        unknown = sorted(topics - set(TOPICS))
        if unknown:
            raise UsageError(f"unknown topic(s) {', '.join(unknown)}; known: {', '.join(TOPICS)}")
        if Topic.CONTROL.value in topics and not args.with_control:
            raise UsageError("--topics control needs --with-control")
    else:
        topics = frozenset(TOPICS) - {Topic.TABLES.value, Topic.CONTROL.value}
        if args.with_control:
            topics |= {Topic.CONTROL.value}
    try:
        target = validate_session_id(args.as_session or new_session_id("play"))
    except ValueError as exc:
        raise UsageError(f"--as-session: {exc}") from None
    config = zenoh_config_file(args, "play")
    if args.secure and not target.startswith(PLAY_PREFIX):
        # the lab's access list would drop every put silently
        raise UsageError(f"--as-session {target}: with --secure, play publishes only into "
                         f"replay sessions {PLAY_PREFIX}... (the play credential may not "
                         "speak into any other session)")
    protocol, rows = _load(args.db, args.session, target)
    player = Player(with_episodes(rows), args.speed, topics)
    if not player.events:
        raise UsageError(f"session {args.session!r} has no events to play")
    now = time.monotonic()
    if args.start_episode is not None:
        player.seek_episode(args.start_episode, now)
    rejects = bus.RejectCounter("play")
    commands: queue.Queue[str] = queue.Queue()
    if sys.stdin.isatty():
        print("[play] keys: p + Enter pause/resume, e N + Enter seek to episode N, q quit",
              file=sys.stderr)
        threading.Thread(target=_commands, args=(commands,), daemon=True).start()
    settings = load_settings(connect=args.connect, mode=args.mode,
                             **({} if config is None else {"zenoh": {"config_file": str(config)}}))
    sent = 0
    with bus.open_session(settings.zenoh) as z:
        pubs = bus.Publishers(z)
        # While it plays, a play into a play- session says so (the dashboard lists it and
        # shows it; the services and the recorder ignore play- sessions).
        token = (z.liveliness().declare_token(build_play_key(target, protocol, args.session))
                 if is_play(target) else None)
        if token is not None:
            print(f"[play] {target}: watch it on the dashboard (Plays), read-only",
                  file=sys.stderr)
        time.sleep(0.2)  # let the session's routes settle before the first put
        while not player.finished:
            try:
                cmd = commands.get(timeout=min(player.wait_s(time.monotonic()) or 0.05, 0.05))
            except queue.Empty:
                cmd = ""
            now = time.monotonic()
            if cmd == "q":
                break
            if cmd == "p":
                player.toggle(now)
                print(f"[play] {'paused' if player.paused else 'playing'}", file=sys.stderr)
            elif cmd.startswith("e "):
                try:
                    player.seek_episode(int(cmd[2:]), now)
                except ValueError as exc:
                    print(f"[play] {exc}", file=sys.stderr)
            for event in player.due(now):
                if event.topic == Topic.CAMERA.value and "data_b64" not in event.payload:
                    # The recorder keeps camera frames as metadata only (no image to show).
                    rejects.reject("camera_metadata_only", "", event.topic)
                    continue
                payload = {**event.payload, "session_id": target}
                if event.topic == Topic.CAMERA.value:  # the image as bytes (camera format 2)
                    payload["image"] = base64.b64decode(payload.pop("data_b64"))
                if event.topic == Topic.CONTROL.value:
                    # the recorded run's owners (its booth, its learner) are not this stack's:
                    # the replayed controls go to the instances of the default stack (and the
                    # replay sends the recorded states themselves: no handover)
                    for owner in ("station", "learner", "replaces_learner", "handover"):
                        payload.pop(owner, None)
                try:
                    message = model_for(event.topic).model_validate(payload)
                except ValueError as exc:
                    rejects.reject("invalid_recorded", str(exc)[:200], event.topic)
                    continue
                pubs.send(message)
                sent += 1
        time.sleep(0.2)  # let the last reliable puts leave before the session closes
        if token is not None:
            token.undeclare()
    skipped = ", ".join(f"{n} {reason}" for reason, n in sorted(rejects.counts.items()))
    print(f"[play] published {sent} events of {args.session} as {target}"
          + (f", skipped {skipped}" if skipped else ""), file=sys.stderr)
    return 0
