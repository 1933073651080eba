"""`lunaa export --study NAME`: a Frictionless Data Package of a study's visits, sessions and
their records, which `frictionless validate` passes and pandas reads back with the database's
counts."""

from __future__ import annotations

import hashlib
import json
import sqlite3
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest

from services.common.messages import Action, Advice, AdviceRequest, Episode, FaceAUs, State, encode
from services.export.study_tables import FIELD_TYPES, STUDY_COLUMNS, field_type
from services.export.tables import COLUMNS
from services.studies import load_study, study_text
from services.studies.models import study_sha256
from storage import repo, visits, withdrawal
from storage.db import init_db, session_factory
from storage.models import ReplayResult

ROOT = Path(__file__).resolve().parents[2]
STUDY = "variant-comparison"
BIN = Path(sys.executable).parent


def _record(db: object, visit: object, step: int, protocol: str, i: int) -> str:
    s = repo.create_session(db, participant_id=visit.participant_id,  # type: ignore[attr-defined]
                            protocol=protocol, variant="lunaa-bcr", seed=i)
    s.visit_id, s.visit_step = visit.id, step  # type: ignore[attr-defined]
    db.commit()  # type: ignore[attr-defined]
    sid = s.id
    msgs = [State(session_id=sid, episode=0, step=0, state_id=0, actions=[0, 3],
                  action_names=["GO-TO-OBJECT", "GO-TO-BOX-1"], state_name="EMPTY-HOME"),
            AdviceRequest(session_id=sid, request_id="r1", state_id=0, options=[0, 3],
                          option_names=["GO-TO-OBJECT", "GO-TO-BOX-1"]),
            Advice(session_id=sid, request_id="r1", action=3, response_time_ms=1200.0 + i),
            Action(session_id=sid, request_id="r1", state_id=0, action=3, source="advice",
                   advised_action=3, t_q=0.1, b_i=0.7, b_i_source="cue_fusion"),
            Episode(session_id=sid, episode=0, return_=5.0, steps=1, feedback_shown=True,
                    success=True, object_id="o1", run=1),
            FaceAUs(session_id=sid, frame=1, capture_ms=9.0, confidence=0.9, success=True,
                    intensities={"AU04": 1.5})]
    repo.append_events(db, session_id=sid, events=[  # type: ignore[arg-type]
        (m.topic.value, json.loads(encode(m)), 1000 * k, 5.0 + k) for k, m in enumerate(msgs)])
    return sid


@pytest.fixture(scope="module")
def study_db(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Six visits of variant-comparison through storage.visits: two completed (consent, both
    questionnaires, two recorded runs), one under way, one refused, one abandoned, one withdrawn
    with its records deleted (the visit's shell stays)."""
    path = tmp_path_factory.mktemp("pkg") / "study.db"
    engine = init_db(f"sqlite:///{path}")
    study = load_study(STUDY)
    text, _ = study_text(STUDY)
    sha = study_sha256(text)
    with session_factory(engine)() as db:
        vs = [visits.enrol_visit(db, study=study, source=text, sha256=sha, code=f"P{i:02d}",
                                 actor="cli test") for i in range(6)]

        def step_kind(v: object, k: int) -> str:
            return v.steps[k]["kind"]  # type: ignore[attr-defined, no-any-return]

        def consent(v: object) -> object:
            return visits.give_consent(db, visit=v, step=0, version=study.consent.version,
                                       text_sha256=study.consent.sha256,
                                       next_kind=step_kind(v, 1))
        for n, v in enumerate(vs[:2]):  # completed
            v = consent(v)
            v = visits.save_answers(db, visit=v, step=1, questionnaire="background",
                                    answers={"robot_contact": "never"},
                                    next_kind=step_kind(v, 2))
            for k in range(2, 5):
                if step_kind(v, k) == "run":
                    sid = _record(db, v, k, v.steps[k]["protocol"], 10 * n + k)
                    if n == 0 and k == 2:
                        db.add(ReplayResult(session_id=sid, variant="lunaa-cr", seed=3,
                                            params_key="k1", params={"episodes": 2},
                                            curve=[1.0, 5.0], mean_return=3.0))
                        db.commit()
                v = visits.advance(db, visit=v, step=k, next_kind=step_kind(v, k + 1))
            v = visits.save_answers(db, visit=v, step=5, questionnaire="post",
                                    answers={"robot_listened": 4, "unsure_moments": ["colour"],
                                             "unsure_count": 3, "comment": "fine, \"ok\""},
                                    next_kind="end")
            assert v.status == "completed"
        consent(vs[2])  # in progress
        visits.refuse_consent(db, visit=vs[3], step=0, rule=study.assignment.rule)
        a = consent(vs[4])
        visits.end_visit(db, visit=a, status="abandoned", rule=study.assignment.rule,
                         reason="fire alarm", actor="cli test")
        w = consent(vs[5])
        _record(db, w, 2, w.steps[2]["protocol"], 99)
        withdrawal.delete_participant(db, participant_id=w.participant_id, actor="cli test")
    engine.dispose()
    return path


def lunaa(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "services.cli", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=180)


def q(db: Path, sql: str) -> list[tuple]:
    con = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    try:
        return con.execute(sql).fetchall()
    finally:
        con.close()


@pytest.fixture(scope="module")
def package(study_db: Path) -> Path:
    out = study_db.parent / "package"
    r = lunaa("export", "--study", STUDY, "--db", str(study_db), "--out", str(out))
    assert r.returncode == 0, r.stderr[-3000:]
    return out


def test_package_passes_frictionless_validate(package: Path) -> None:
    r = subprocess.run([str(BIN / "frictionless"), "validate", "--json",
                        str(package / "datapackage.json")], capture_output=True, text=True,
                       timeout=300, cwd=package)
    report = json.loads(r.stdout)
    assert r.returncode == 0 and report["valid"], json.dumps(report["tasks"], indent=1)[:4000]
    assert len(report["tasks"]) >= 13


def test_package_read_back_with_pandas_has_the_database_counts(study_db: Path,
                                                               package: Path) -> None:
    desc = json.loads((package / "datapackage.json").read_text())
    tables = {r["name"]: pd.read_csv(package / r["path"], keep_default_na=True)
              for r in desc["resources"] if r["type"] == "table"}
    assert set(tables) == {n.replace("_", "-") for n in (*COLUMNS, *STUDY_COLUMNS)}
    count = {t: q(study_db, f"SELECT COUNT(*) FROM {t}")[0][0]
             for t in ("visits", "assignments", "consents", "answers", "replay_results")}
    assert count["visits"] == len(tables["visits"]) == 6
    assert count["assignments"] == len(tables["assignments"]) == 6 + 3  # 3 freed slots
    assert count["consents"] == len(tables["consents"]) == 4  # the withdrawn one deleted
    assert count["answers"] == len(tables["answers"]) == 2 * 5
    assert count["replay_results"] == len(tables["replay-results"]) == 1
    sessions = q(study_db, "SELECT id FROM sessions WHERE visit_id IS NOT NULL")
    assert len(tables["sessions"]) == len(sessions) == 4
    no_face = q(study_db, "SELECT COUNT(*) FROM events e JOIN sessions s ON s.id = "
                          "e.session_id WHERE s.visit_id IS NOT NULL AND topic != 'face_aus'")
    assert len(tables["events"]) == no_face[0][0] == 4 * 5
    assert "face_aus" not in set(tables["events"]["topic"])
    assert len(tables["participants"]) == 5  # the deleted one is gone
    assert tables["visits"]["participant_code"].isna().sum() == 1
    assert sorted(tables["visits"]["status"]) == sorted(
        s for (s,) in q(study_db, "SELECT status FROM visits"))
    flow = tables["participant-flow"].set_index("condition")
    db_flow = dict(q(study_db, "SELECT status, COUNT(*) FROM visits GROUP BY status"))
    total = flow.loc["all"]
    assert total["assigned"] == 6 and total["consented"] == 5
    for status in ("completed", "refused", "abandoned", "withdrawn"):
        assert total[status] == db_flow.get(status, 0)
    assert total["in_progress"] == db_flow.get("in_progress", 0) + db_flow.get("enrolled", 0)
    per = dict(q(study_db, "SELECT condition, COUNT(*) FROM visits GROUP BY condition"))
    assert {c: int(flow.loc[c, "assigned"]) for c in per} == per
    post = tables["answers"][tables["answers"]["item"] == "unsure_moments"]
    assert [json.loads(v) for v in post["value_json"]] == [["colour"], ["colour"]]
    assert tables["sessions"]["visit_id"].notna().all()


def test_package_records_files_hashes_and_software(study_db: Path, package: Path) -> None:
    desc = json.loads((package / "datapackage.json").read_text())
    files = {r["name"]: r for r in desc["resources"] if r["type"] == "file"}
    study_file = files["study-file"]
    data = (package / study_file["path"]).read_bytes()
    (stored,) = q(study_db, "SELECT sha256 FROM studies")[0]
    assert study_file["hash"] == f"sha256:{hashlib.sha256(data).hexdigest()}" == \
        f"sha256:{stored}"
    assert {"protocol-ex1b", "protocol-ex2", "participant-flow-figure"} <= set(files)
    for r in files.values():
        assert r["hash"] == "sha256:" + hashlib.sha256(
            (package / r["path"]).read_bytes()).hexdigest()
    png = (package / "participant_flow.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    meta = desc["lunaa"]
    assert meta["study"]["name"] == STUDY and meta["with_face"] is False
    versions = meta["software"]["versions"]
    assert {"lunaa-study", "numpy", "sqlalchemy", "frictionless", "python"} <= set(versions)
    assert meta["software"]["git_commit"] is None or len(meta["software"]["git_commit"]) == 40
    for r in desc["resources"]:
        if r["type"] == "table":
            table = r["path"][5:-4]
            for f in r["schema"]["fields"]:  # every column typed, none left to "any"
                assert f["description"] and f["type"] == field_type(table, f["name"], []), f
                assert f["type"] != "any", f
    assert field_type("advice", "frames_dropped", []) == "integer"  # from the Advice model
    assert field_type("advice", "cross_origin_isolated", []) == "boolean"
    assert FIELD_TYPES["visits"]["enrolled_at"] == "datetime"


def test_with_face_keeps_face_frames_and_bad_study_is_one_line(study_db: Path,
                                                               tmp_path: Path) -> None:
    out = tmp_path / "face"
    r = lunaa("export", "--study", STUDY, "--db", str(study_db), "--out", str(out),
              "--with-face")
    assert r.returncode == 0, r.stderr[-2000:]
    events = pd.read_csv(out / "data" / "events.csv")
    assert (events["topic"] == "face_aus").sum() == 4
    bad = lunaa("export", "--study", "nope", "--db", str(study_db), "--out", str(tmp_path / "x"))
    assert bad.returncode == 2 and "no study 'nope' in the database" in bad.stderr, bad.stderr
    assert not (tmp_path / "x").exists()


def test_analyze_and_replay_take_the_study_s_sessions_only(study_db: Path,
                                                           tmp_path: Path) -> None:
    """``--study NAME`` selects the sessions of the study's visits: a session outside the
    study (same database, same protocol) is left out; an unknown study is one line."""
    import shutil

    db = tmp_path / "copy.db"
    shutil.copy(study_db, db)
    engine = init_db(f"sqlite:///{db}")
    with session_factory(engine)() as s:
        p = repo.create_participant(s, code="OUTSIDE")
        other = _record(s, type("V", (), {"participant_id": p.id, "id": None})(), 0, "ex1b", 7)
    engine.dispose()
    study_ids = {i for (i,) in q(db, "SELECT id FROM sessions WHERE visit_id IS NOT NULL")}
    out = tmp_path / "cues.json"
    r = lunaa("analyze", "cues", "--db", str(db), "--study", STUDY, "--include-partial",
              "--json", str(out))
    assert r.returncode == 0, r.stderr + r.stdout
    used = set(json.loads(out.read_text())["sessions"])
    assert used == study_ids and other not in used
    r = lunaa("analyze", "cues", "--db", str(db), "--include-partial", "--json", str(out))
    assert other in json.loads(out.read_text())["sessions"]  # without --study it is there
    for cmd in (["analyze", "cues"], ["replay", "--seeds", "1"]):
        bad = lunaa(*cmd, "--db", str(db), "--study", "nope")
        assert bad.returncode == 2 and "--study nope: not in" in bad.stderr, bad.stderr
    both = lunaa("replay", "--db", str(db), "--study", STUDY, "--sessions", other)
    assert both.returncode == 2 and "--sessions or --study" in both.stderr, both.stderr


@pytest.mark.integration
@pytest.mark.slow
def test_package_of_simulated_visits_through_the_real_stack(tmp_path: Path) -> None:
    """`lunaa simulate --study lunaa-2022` (router, services, study server, tablets; one visit
    abandoned by the seeded dropout), then the package: valid, and its tables hold the
    database's rows."""
    db, out = tmp_path / "pilot.db", tmp_path / "pkg"
    sim = lunaa("simulate", "--study", "lunaa-2022", "--participants", "2", "--dropout", "0.3",
                "--seed", "3", "--speed", "instant", "--db", str(db))
    assert sim.returncode == 0, sim.stderr[-3000:]
    r = lunaa("export", "--study", "lunaa-2022", "--db", str(db), "--out", str(out))
    assert r.returncode == 0, r.stderr[-3000:]
    v = subprocess.run([str(BIN / "frictionless"), "validate", "--json",
                        str(out / "datapackage.json")], capture_output=True, text=True,
                       timeout=300, cwd=out)
    assert v.returncode == 0 and json.loads(v.stdout)["valid"], v.stdout[-3000:]
    desc = json.loads((out / "datapackage.json").read_text())
    tables = {r["name"]: pd.read_csv(out / r["path"]) for r in desc["resources"]
              if r["type"] == "table"}
    for table in ("visits", "consents", "answers", "assignments"):
        assert len(tables[table]) == q(db, f"SELECT COUNT(*) FROM {table}")[0][0] > 0, table
    assert len(tables["sessions"]) == q(db, "SELECT COUNT(*) FROM sessions")[0][0] >= 3
    (n_events,) = q(db, "SELECT COUNT(*) FROM events WHERE topic != 'face_aus'")[0]
    assert len(tables["events"]) == n_events
    (n_advice,) = q(db, "SELECT COUNT(*) FROM events WHERE topic = 'advice'")[0]
    assert len(tables["advice"]) == n_advice > 0
    flow = tables["participant-flow"].set_index("condition").loc["all"]
    statuses = dict(q(db, "SELECT status, COUNT(*) FROM visits GROUP BY status"))
    assert flow["completed"] == statuses.get("completed", 0) >= 1
    assert flow["abandoned"] == statuses.get("abandoned", 0)
    assert {"protocol-ex1a", "protocol-ex1b", "protocol-ex2"} <= {r["name"] for r in
                                                                  desc["resources"]}


def test_protocol_source_finds_a_labs_file_first(tmp_path: Path) -> None:
    """The protocol text a package keeps is the one the loaders read: a lab directory's file
    first, else the built-in one (protocols.models.protocol_location, the loaders' lookup)."""
    from services.export.package import protocol_source
    from services.protocols import load_protocol

    builtin = protocol_source("ex1a")
    assert builtin is not None and builtin[1] == "built-in ex1a.yaml"
    mine = builtin[0].replace('title: "Ex.1A', 'title: "Lab Ex.1A', 1)
    assert mine != builtin[0]
    (tmp_path / "ex1a.yaml").write_text(mine)
    assert protocol_source("ex1a", tmp_path) == (mine, str(tmp_path / "ex1a.yaml"))
    assert load_protocol("ex1a", tmp_path).title.startswith("Lab Ex.1A")  # the file read
    assert protocol_source("no-such", tmp_path) is None
