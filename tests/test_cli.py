"""The ``lunaa`` command as a user meets it: the real CLI in a subprocess, real SQLite files."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def lunaa(*args: str, cwd: Path = ROOT) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run([sys.executable, "-m", "services.cli", *args], capture_output=True,
                          text=True, cwd=cwd, env=env, timeout=120)


def one_error_line(res: subprocess.CompletedProcess[str]) -> str:
    """The single ``lunaa: error:`` line of a failed command (no traceback, nothing else)."""
    assert res.returncode == 2, (res.stdout, res.stderr)
    assert "Traceback" not in res.stderr, res.stderr
    lines = [ln for ln in res.stderr.splitlines() if "error:" in ln]
    assert len(lines) == 1, res.stderr
    return lines[0]


READERS = {
    "replay": ["replay", "--db", "{db}", "--no-progress", "--out", "{tmp}/out"],
    "analyze": ["analyze", "cues", "--db", "{db}"],
    "export": ["export", "--db", "{db}", "--out", "{tmp}/out"],
    "play": ["play", "--db", "{db}", "--session", "s-1"],
    "import": ["import", "openface", "--db", "{db}", "--session", "s-1", "--csv", __file__],
}


@pytest.mark.parametrize("name", sorted(READERS))
def test_a_missing_database_is_one_line_naming_it_and_no_file_is_made(
        name: str, tmp_path: Path) -> None:
    db = tmp_path / "sub" / "typo.db"
    argv = [a.format(db=db, tmp=tmp_path) for a in READERS[name]]
    line = one_error_line(lunaa(*argv))
    assert f"--db {db}: no such database file" in line
    assert not db.exists() and not db.parent.exists()


HEAVY = ("numpy", "scipy", "matplotlib", "pandas", "sqlalchemy", "fastapi", "uvicorn", "zenoh",
         "pybullet", "tqdm", "pydantic_settings")


def test_building_the_parser_imports_no_heavy_library() -> None:
    """Every `lunaa service` child builds the whole parser at each start: the libraries load in
    the commands that use them (timings: bench/bench_cli_start.py, docs/PERFORMANCE.md)."""
    code = ("import sys\nfrom services.cli import build_parser\nbuild_parser()\n"
            f"print(sorted(m for m in {HEAVY!r} if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=ROOT, check=True).stdout
    assert out.strip() == "[]", out
