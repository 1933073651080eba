"""``lunaa export``: sessions of a study database as CSV or Parquet files (the I/O side)."""

from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import Any

from services.cli import UsageError, add_participants_option, print_participants
from services.export.collect import collect_tables
from services.export.tables import (
    BOOLEAN_COLUMNS,
    CAMERA_DIR,
    COLUMNS,
    INTEGER_COLUMNS,
    camera_image,
)


def register(sub: Any) -> None:
    p = sub.add_parser("export", help="sessions and their events as CSV or Parquet tables")
    p.add_argument("--db", required=True, help="SQLite file (or SQLAlchemy URL) of the study")
    p.add_argument("--sessions", default=None, help="comma-separated session ids (default: all)")
    p.add_argument("--format", choices=["csv", "parquet"], default="csv")
    p.add_argument("--out", required=True, help="directory for <table>.<format> files")
    p.add_argument("--with-face", action="store_true",
                   help="include face data (OpenFace action units, face_aus events); left out "
                        "by default")
    p.add_argument("--with-camera", action="store_true",
                   help="include the camera images a --record-camera study kept, as files "
                        "camera/<session>/<seq>.jpg|png beside the tables; left out by default "
                        "(the events keep the frames' metadata)")
    p.add_argument("--study", default=None, metavar="NAME",
                   help="the sessions of this study's visits, written as a Frictionless Data "
                        "Package (DIR/datapackage.json) with the study's own tables")
    add_participants_option(p)
    p.set_defaults(func=run_export)


class _Images:
    """Writes camera images beside the tables (``camera/<session>/<seq>.<ext>``, 0600 in
    directories 0700) as the events are read."""

    def __init__(self, out: Path) -> None:
        self.out = out
        self.count = 0

    def put(self, seq: int, payload: Any) -> str | None:
        found = camera_image(str(payload.get("session_id")), seq, payload)
        if found is None:
            return None
        rel, data = found
        path = self.out / rel
        for d in (self.out, self.out / CAMERA_DIR, path.parent):
            d.mkdir(mode=0o700, exist_ok=True)
        os.chmod(self.out / CAMERA_DIR, 0o700)
        os.chmod(path.parent, 0o700)
        with _open_output(path, private=True) as f:
            f.write(data)
        self.count += 1
        return rel


def run_export(args: argparse.Namespace) -> int:
    import pandas as pd

    from services.analysis.load import participant_counts
    from storage import repo
    from storage.db import open_existing, session_factory

    if getattr(args, "study", None):
        from services.export.package import run_package

        return run_package(args)
    engine = open_existing(args.db)
    out = Path(args.out)
    private = bool(args.with_face or args.with_camera)  # participant data: owner-only files
    images = _Images(out) if args.with_camera else None
    try:
        with session_factory(engine)() as db:
            sessions = repo.list_sessions(db)
            if args.sessions:
                wanted = [s.strip() for s in args.sessions.split(",") if s.strip()]
                known = {s.id for s in sessions}
                missing = [s for s in wanted if s not in known]
                if missing:
                    raise UsageError(f"no session(s) {', '.join(missing)} in {args.db}")
                sessions = [s for s in sessions if s.id in wanted]
            sessions = [s for s in sessions
                        if args.participants in ("all", s.participant.kind)]
            tables, used = collect_tables(db, sessions, with_face=args.with_face,
                                          put_image=images.put if images else None)
    finally:
        engine.dispose()
    print_participants(participant_counts(used))
    out.mkdir(parents=True, exist_ok=True)
    for name, rows in tables.items():
        frame = typed(name, pd.DataFrame(rows, columns=list(COLUMNS[name])))
        path = out / f"{name}.{args.format}"
        with _open_output(path, private) as f:
            if args.format == "csv":
                frame.to_csv(f, index=False)
            else:
                frame.to_parquet(f, index=False)
        print(f"{path}: {len(frame)} rows")
    if images is not None:
        print(f"{out / CAMERA_DIR}: {images.count} camera images")
    return 0


def typed(table: str, frame: Any) -> Any:
    """``frame`` with its integer columns as nullable integers and its truth values as
    nullable booleans (:data:`INTEGER_COLUMNS`, :data:`BOOLEAN_COLUMNS`)."""
    for col in INTEGER_COLUMNS.get(table, ()):
        frame[col] = frame[col].astype("Int64")
    for col in BOOLEAN_COLUMNS.get(table, ()):
        frame[col] = frame[col].astype("boolean")
    return frame


def _open_output(path: Path, private: bool) -> Any:
    """``path`` opened for writing (bytes); ``private``: owner-only from its making (0600,
    whatever the umask; an older file of that name gets 0600 too)."""
    if not private:
        return open(path, "wb")
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    os.fchmod(fd, 0o600)
    return os.fdopen(fd, "wb")
