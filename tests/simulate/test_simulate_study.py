"""`lunaa simulate --study variant-comparison --participants 12 --dropout 0.25` through the
real stack (router, learner, robot_sim on the logic simulation at pace 0, cue_fusion, study
server) into a SQLite file: the completed visits per condition differ by at most one, and the
assignment audit explains every visit.

Twelve visits with seed 1 are enough for the balance to be able to fail:
the seed's draws abandon 4 of the 12 visits, and were an abandoned visit to keep its slot
(not freed), the completed visits would end 3, 2, 1, 2 per condition (a difference of 2).
Checked with the rule itself (services/studies/assignment.assign, abandoned visits counted as
under way) and once through this test with that change made in assignment.counts: it failed at
``report["difference"] <= 1``. 24 visits took twice as long (132 s of a 21-minute suite run)."""

from __future__ import annotations

import json
import sqlite3
import subprocess
import sys
from collections import Counter
from pathlib import Path
from typing import Any

import pytest

pytestmark = [pytest.mark.integration, pytest.mark.slow]
ROOT = Path(__file__).resolve().parents[2]


def rows(db: Path, sql: str) -> list[tuple[Any, ...]]:
    con = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    try:
        return con.execute(sql).fetchall()
    finally:
        con.close()


@pytest.mark.timeout(900)  # 12 whole visits, one after the other: a minute, not seconds
def test_12_simulated_visits_with_dropouts_end_balanced_and_explained(tmp_path: Path) -> None:
    db, out = tmp_path / "pilot.db", tmp_path / "sim.json"
    r = subprocess.run([sys.executable, "-m", "services.cli", "simulate", "--study",
                        "variant-comparison", "--participants", "12", "--dropout", "0.25",
                        "--speed", "instant", "--seed", "1", "--db", str(db), "--json", str(out),
                        "--log-dir", str(tmp_path / "logs")],
                       cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    report = json.loads(out.read_text())
    assert report["unexplained"] == [] and report["difference"] <= 1
    assert "audit explains every visit" in r.stdout
    visits = rows(db, "SELECT id, condition, status FROM visits ORDER BY id")
    assert len(visits) == 12
    status = Counter(s for _i, _c, s in visits)
    assert set(status) <= {"completed", "abandoned"} and status["abandoned"] >= 1
    done = Counter(c for _i, c, s in visits if s == "completed")
    per = [done[c] for c in ("bcr-ex1b-first", "bcr-ex2-first", "tsc-ex1b-first",
                             "tsc-ex2-first")]
    assert max(per) - min(per) <= 1 and per == list(report["completed"].values())
    # the audit: one assignment per visit naming its condition, a freed slot per dropout
    audit = rows(db, "SELECT visit_id, event, result, reason FROM assignments ORDER BY id")
    assigned = {v: c for v, e, c, _r in audit if e == "assigned"}
    assert assigned == {i: c for i, c, _s in visits}
    freed = {v for v, e, _c, reason in audit if e == "freed"}
    assert freed == {i for i, _c, s in visits if s == "abandoned"}
    assert all(reason == "simulated dropout" for _v, e, _c, reason in audit if e == "freed")
    # completed visits: both runs finished in the condition's order and variant, answers kept
    order = {"bcr-ex1b-first": ["ex1b", "ex2"], "bcr-ex2-first": ["ex2", "ex1b"],
             "tsc-ex1b-first": ["ex1b", "ex2"], "tsc-ex2-first": ["ex2", "ex1b"]}
    for vid, cond, st in visits:
        sessions = rows(db, f"SELECT protocol, variant, status FROM sessions WHERE visit_id = "
                            f"{vid} ORDER BY visit_step")
        if st == "completed":
            assert [p for p, _v, _s in sessions] == order[cond]
            assert {v for _p, v, _s in sessions} == {"lunaa-bcr" if cond.startswith("bcr")
                                                     else "t-sc"}
            assert {s for _p, _v, s in sessions} == {"finished"}
            items = {i for (i,) in rows(db, f"SELECT item FROM answers WHERE visit_id = {vid}")}
            assert {"robot_contact", "robot_listened", "unsure_count"} <= items
            assert rows(db, f"SELECT count(*) FROM consents WHERE visit_id = {vid}") == [(1,)]
        else:
            assert all(s in ("finished", "stopped") for _p, _v, s in sessions)
