"""``lunaa export --study NAME --db ... --out DIR``: a study's data as a Frictionless Data
Package (https://datapackage.org): ``DIR/datapackage.json`` describes every table (column types
and descriptions, docs/EXPORT.md), the study file and every protocol file its sessions used
(each with its SHA-256, which ``frictionless validate`` checks), the software that wrote it
(lunaa-study and its main dependencies, the git commit when known) and the participant flow
(a table and a CONSORT-style figure). Face data stays out unless ``--with-face``.

Layout: ``data/<table>.csv`` (UTF-8, empty cell = missing), ``study/<name>.yaml``,
``protocols/<name>.yaml``, ``participant_flow.png``.
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
import subprocess
import sys
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path
from typing import Any

from services.export.study_tables import (
    FIELD_TYPES,
    SESSION_VISIT_COLUMNS,
    STUDY_COLUMNS,
    answer_rows,
    assignment_rows,
    consent_rows,
    field_type,
    flow_rows,
    iso,
    participant_rows,
    visit_rows,
)
from services.export.tables import COLUMNS

#: Distributions whose versions the package records (those installed).
DEPENDENCIES = ("numpy", "numba", "scipy", "pandas", "pyarrow", "sqlalchemy", "alembic",
                "pydantic", "eclipse-zenoh", "gymnasium", "pybullet", "fastapi", "frictionless",
                "matplotlib", "pylsl", "pyxdf")
PRIMARY_KEYS = {"sessions": ["session_id"], "events": ["session_id", "seq"],
                "visits": ["visit_id"], "participants": ["participant_code"],
                "assignments": ["assignment_id"], "consents": ["consent_id"],
                "answers": ["visit_id", "step_index", "item"],
                "participant_flow": ["condition"]}
#: table -> (its columns, the table they refer to, that table's columns): frictionless checks
#: every reference (an empty reference is allowed: a session outside any visit).
FOREIGN_KEYS = {
    "events": [("session_id", "sessions", "session_id")],
    "decisions": [("session_id", "sessions", "session_id")],
    "advice": [("session_id", "sessions", "session_id")],
    "episodes": [("session_id", "sessions", "session_id")],
    "replay_results": [("session_id", "sessions", "session_id")],
    "sessions": [("visit_id", "visits", "visit_id")],
    "consents": [("visit_id", "visits", "visit_id")],
    "answers": [("visit_id", "visits", "visit_id")],
}
TITLES = {"sessions": "Sessions", "events": "Recorded events", "decisions": "Decisions",
          "advice": "Advice", "episodes": "Episodes", "replay_results": "Replay results",
          "replay_curves": "Replay learning curves", "participants": "Participants",
          "visits": "Visits", "assignments": "Assignment audit", "consents": "Consents",
          "answers": "Questionnaire answers", "participant_flow": "Participant flow"}


@dataclass
class PackageSummary:
    out: Path
    rows: dict[str, int] = field(default_factory=dict)
    files: dict[str, str] = field(default_factory=dict)
    """Path in the package -> SHA-256."""


def _cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return "" if not math.isfinite(value) else repr(value)
    if isinstance(value, dict | list):
        return json.dumps(value, sort_keys=True)
    return str(value)


def write_csv(path: Path, columns: list[str], rows: Iterable[Mapping[str, Any]]) -> int:
    path.parent.mkdir(parents=True, exist_ok=True)
    n = 0
    with path.open("w", encoding="utf-8", newline="") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(columns)
        for r in rows:
            w.writerow([_cell(r.get(c)) for c in columns])
            n += 1
    return n


def sha256_of(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _slug(name: str) -> str:
    """A Data Package name (lower-case letters, digits, '-', '.', '_' not allowed in v1)."""
    return "".join(c if c.isalnum() or c in "-." else "-" for c in name.lower())


def software() -> dict[str, Any]:
    """lunaa-study's version and its main dependencies', the git commit when known."""
    versions: dict[str, str] = {"python": sys.version.split()[0]}
    for dist in ("lunaa-study", *DEPENDENCIES):
        try:
            versions[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            continue
    root = Path(__file__).resolve().parents[2]
    commit = dirty = None
    try:
        commit = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], check=True,
                                capture_output=True, text=True, timeout=10).stdout.strip()
        dirty = bool(subprocess.run(["git", "-C", str(root), "status", "--porcelain",
                                     "--untracked-files=no"], check=True, capture_output=True,
                                    text=True, timeout=10).stdout.strip())
    except (OSError, subprocess.SubprocessError):
        pass  # an installed wheel: no repository
    return {"versions": versions, "git_commit": commit or None, "git_dirty": dirty}


def protocol_source(name: str, directory: Any = None) -> tuple[str, str] | None:
    """The text of protocol ``name`` as the loaders find it now (a lab's file first, then the
    built-in one) and where it is; None for an unknown name."""
    from services.protocols.models import protocol_location

    found = protocol_location(name, directory)
    if found is None:
        return None
    where, built_in = found
    return where.read_text(encoding="utf-8"), f"built-in {name}.yaml" if built_in else str(where)


def _schema(table: str, columns: Mapping[str, str], rows: list[dict[str, Any]]
            ) -> dict[str, Any]:
    fields = [{"name": c, "type": field_type(table, c, (r.get(c) for r in rows)),
               "description": d} for c, d in columns.items()]
    schema: dict[str, Any] = {"fields": fields, "missingValues": [""]}
    if table in PRIMARY_KEYS:
        schema["primaryKey"] = PRIMARY_KEYS[table]
    if table in FOREIGN_KEYS:
        schema["foreignKeys"] = [{"fields": col, "reference": {"resource": _slug(ref),
                                                               "fields": ref_col}}
                                 for col, ref, ref_col in FOREIGN_KEYS[table]]
    return schema


def _file_resource(out: Path, rel: str, data: bytes, name: str, mediatype: str, fmt: str,
                   description: str, summary: PackageSummary) -> dict[str, Any]:
    path = out / rel
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)
    digest = sha256_of(data)
    summary.files[rel] = digest
    return {"name": name, "type": "file", "path": rel, "format": fmt, "mediatype": mediatype,
            "bytes": len(data), "hash": f"sha256:{digest}", "description": description}


def flow_figure(path: Path, flow: list[dict[str, Any]], title: str) -> None:
    """A small CONSORT-style diagram: enrolled, then per condition assigned and how the visits
    ended."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    conds = [r for r in flow if r["condition"] != "all"]
    total = next(r for r in flow if r["condition"] == "all")
    width = max(6.0, 2.3 * len(conds))
    fig, ax = plt.subplots(figsize=(width, 4.2), dpi=110)
    ax.set_axis_off()
    ax.set_xlim(0, len(conds) or 1)
    ax.set_ylim(0, 3)
    box = {"boxstyle": "round,pad=0.4", "facecolor": "#f4f4f4", "edgecolor": "#333333"}
    mid = (len(conds) or 1) / 2
    ax.text(mid, 2.65, f"Enrolled (assigned)\nn = {total['assigned']}", ha="center",
            va="center", fontsize=9, bbox=box)
    for i, r in enumerate(conds):
        x = i + 0.5
        ax.annotate("", xy=(x, 1.95), xytext=(mid, 2.4),
                    arrowprops={"arrowstyle": "->", "color": "#555555"})
        ax.text(x, 1.75, f"{r['condition']}\nassigned n = {r['assigned']}\n"
                         f"consented n = {r['consented']}", ha="center", va="center",
                fontsize=8, bbox=box)
        ax.annotate("", xy=(x, 0.95), xytext=(x, 1.45),
                    arrowprops={"arrowstyle": "->", "color": "#555555"})
        ax.text(x, 0.55, f"completed n = {r['completed']}\nin progress n = {r['in_progress']}\n"
                         f"refused consent n = {r['refused']}\nabandoned n = {r['abandoned']}\n"
                         f"withdrawn n = {r['withdrawn']}", ha="center", va="center",
                fontsize=8, bbox=box)
    ax.set_title(f"Participant flow: {title}", fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def write_package(factory: Any, study: str, out: str | Path, *, with_face: bool = False,
                  participants: str = "all", protocol_dir: Any = None) -> PackageSummary:
    """Write study ``study``'s data package into ``out`` (see the module docstring).
    ``ValueError`` for a study the database does not hold."""
    from sqlalchemy import select

    from services.export.collect import collect_tables
    from storage import repo
    from storage.models import Answer, Assignment, Consent, Participant, Study, Visit
    from storage.visits import study_session_ids

    out = Path(out)
    summary = PackageSummary(out)
    with factory() as db:
        row = db.scalar(select(Study).where(Study.name == study))
        if row is None:
            known = sorted(db.scalars(select(Study.name)))
            raise ValueError(f"no study {study!r} in the database; it holds "
                             f"{', '.join(known) or 'none'}")
        visits = list(db.scalars(select(Visit).where(Visit.study_id == row.id)
                                 .order_by(Visit.id)))
        pids = sorted({v.participant_id for v in visits if v.participant_id is not None})
        people = list(db.scalars(select(Participant).where(Participant.id.in_(pids))
                                 .order_by(Participant.code))) if pids else []
        people = [p for p in people if participants in ("all", p.kind)]
        codes = {p.id: p.code for p in people}
        visits = [v for v in visits if v.participant_id is None or v.participant_id in codes]
        visit_ids = [v.id for v in visits]
        ids = set(study_session_ids(db, study=study))
        sessions = [s for s in repo.list_sessions(db) if s.id in ids
                    and participants in ("all", s.participant.kind)]
        tables, _used = collect_tables(db, sessions, with_face=with_face)
        by_id = {s.id: s for s in sessions}
        for r in tables["sessions"]:
            s = by_id[r["session_id"]]
            r.update(started_at=iso(s.started_at), ended_at=iso(s.ended_at),
                     visit_id=s.visit_id, visit_step=s.visit_step)
        for r in tables["replay_results"]:
            if r.get("created_at"):
                r["created_at"] = r["created_at"].replace("+00:00", "Z")
        study_rows = {
            "participants": participant_rows(people),
            "visits": visit_rows(visits, codes),
            "assignments": assignment_rows(
                a for a in db.scalars(select(Assignment).where(Assignment.study_id == row.id)
                                      .order_by(Assignment.id))
                if participants == "all" or a.visit_id in set(visit_ids)),
            "consents": consent_rows(db.scalars(
                select(Consent).where(Consent.visit_id.in_(visit_ids))
                .order_by(Consent.id)), codes) if visit_ids else [],
            "answers": answer_rows(db.scalars(
                select(Answer).where(Answer.visit_id.in_(visit_ids))
                .order_by(Answer.visit_id, Answer.step_index, Answer.id)), codes)
            if visit_ids else [],
        }
        source, file_sha, version = row.source, row.sha256, row.version
        protocols = sorted({s.protocol for s in sessions}
                           | {st["protocol"] for v in visits for st in (v.steps or [])
                              if st.get("kind") == "run" and st.get("protocol")})
    conditions: list[str] = []
    if source is None:
        from services.studies import study_text

        source, _where = study_text(study)
        file_sha = sha256_of(source.encode("utf-8"))
    try:
        from services.studies import load_study

        spec = load_study(study)
        conditions = [c.name for c in spec.conditions]
        title = spec.title
    except Exception:  # noqa: BLE001 - a study file no longer installed: the record still is
        title = study
    study_rows["participant_flow"] = flow_rows(visits, conditions)
    resources: list[dict[str, Any]] = []
    all_rows = {**{t: tables[t] for t in COLUMNS}, **study_rows}
    for table, rows in all_rows.items():
        columns = dict(COLUMNS.get(table) or STUDY_COLUMNS[table])
        if table == "sessions":
            columns.update(SESSION_VISIT_COLUMNS)
        rel = f"data/{table}.csv"
        summary.rows[table] = write_csv(out / rel, list(columns), rows)
        resources.append({"name": _slug(table), "title": TITLES.get(table, table),
                          "type": "table", "path": rel, "scheme": "file", "format": "csv",
                          "mediatype": "text/csv", "encoding": "utf-8",
                          "schema": _schema(table, columns, rows)})
    data = source.encode("utf-8")
    resources.append(_file_resource(
        out, f"study/{study}.yaml", data, "study-file", "application/yaml", "yaml",
        f"the study file {study!r} as last enrolled with (version {version})", summary))
    if file_sha and file_sha != sha256_of(data):
        raise ValueError(f"study {study!r}: its stored text does not match its SHA-256")
    seen = sorted({(v.study_version, v.study_sha256) for v in visits})
    proto_meta = []
    for name in protocols:
        found = protocol_source(name, protocol_dir)
        if found is None:
            proto_meta.append({"name": name, "found": False})
            continue
        text, where = found
        res = _file_resource(out, f"protocols/{name}.yaml", text.encode("utf-8"),
                             f"protocol-{_slug(name)}", "application/yaml", "yaml",
                             f"protocol {name!r} as found at export ({where})", summary)
        resources.append(res)
        proto_meta.append({"name": name, "found": True, "path": res["path"],
                           "sha256": summary.files[res["path"]]})
    fig = out / "participant_flow.png"
    flow_figure(fig, study_rows["participant_flow"], title)
    resources.append(_file_resource(
        out, "participant_flow.png", fig.read_bytes(), "participant-flow-figure", "image/png",
        "png", "CONSORT-style participant flow (the participant_flow table)", summary))
    descriptor = {
        "name": _slug(f"lunaa-study-{study}"), "title": f"{title}: study data package",
        "description": "Exported by lunaa export --study; column meanings in each schema "
                       "(docs/EXPORT.md). Participants are pseudonymous codes.",
        "version": version or "", "created": iso(datetime.now(UTC)),
        "resources": resources,
        "lunaa": {"study": {"name": study, "version": version,
                            "sha256": sha256_of(data), "path": f"study/{study}.yaml",
                            "versions_enrolled": [{"version": v, "sha256": h}
                                                  for v, h in seen]},
                  "protocols": proto_meta, "software": software(),
                  "with_face": with_face, "participants": participants},
    }
    (out / "datapackage.json").write_text(json.dumps(descriptor, indent=2) + "\n",
                                          encoding="utf-8")
    return summary


def run_package(args: Any) -> int:
    from services.cli import UsageError
    from storage.db import open_existing, session_factory

    if args.sessions:
        raise UsageError("--study selects the study's sessions; give --sessions or --study")
    if args.format != "csv":
        raise UsageError("--study writes a data package of CSV files (no --format parquet)")
    engine = open_existing(args.db)
    try:
        try:
            summary = write_package(session_factory(engine), args.study, args.out,
                                    with_face=args.with_face, participants=args.participants)
        except ValueError as err:
            raise UsageError(str(err)) from None
    finally:
        engine.dispose()
    for table, n in summary.rows.items():
        print(f"{summary.out / 'data' / (table + '.csv')}: {n} rows")
    print(f"{summary.out / 'datapackage.json'}: {len(summary.rows)} tables, "
          f"{len(summary.files)} files with their SHA-256")
    return 0


__all__ = ["FIELD_TYPES", "PackageSummary", "software", "write_package"]
