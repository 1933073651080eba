"""services/study_server/token.py: environment first, else the 0600 file, else a new token."""

from __future__ import annotations

import stat
import string
from pathlib import Path

import pytest

from services.cli import build_parser
from services.study_server.config import TOKEN_ENV
from services.study_server.token import (
    TOKEN_ALPHABET,
    TOKEN_CHARS,
    TokenSource,
    describe,
    new_token,
    resolve_token,
    token_file,
)


def test_generated_tokens_cannot_start_with_a_dash() -> None:
    # every character, the first included, is drawn from TOKEN_ALPHABET: letters and digits
    assert set(TOKEN_ALPHABET) == set(string.ascii_letters + string.digits)
    assert "-" not in TOKEN_ALPHABET and "_" not in TOKEN_ALPHABET
    token = new_token()
    assert len(token) == TOKEN_CHARS and set(token) <= set(TOKEN_ALPHABET)
    args = build_parser().parse_args(["simulate", "--protocol", "ex1a", "--participants", "1",
                                      "--server", "http://x", "--token", token])
    assert args.token == token


def test_generated_once_then_kept_in_a_0600_file(tmp_path: Path,
                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(TOKEN_ENV, raising=False)
    db = str(tmp_path / "study.db")
    token, source, path = resolve_token(db)
    assert source is TokenSource.GENERATED and path == tmp_path / "study.db.token"
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert token in describe(token, source, path)
    again, source2, path2 = resolve_token(db)
    assert (again, source2, path2) == (token, TokenSource.FILE, path)
    assert token not in describe(again, source2, path2)  # printed only when generated


def test_the_environment_wins_and_writes_nothing(tmp_path: Path,
                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(TOKEN_ENV, "from-the-env-0123456789")
    token, source, path = resolve_token(str(tmp_path / "study.db"))
    assert (token, source, path) == ("from-the-env-0123456789", TokenSource.ENVIRONMENT, None)
    assert list(tmp_path.iterdir()) == []
    assert token not in describe(token, source, path)


def test_a_token_file_others_can_read_is_refused(tmp_path: Path,
                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(TOKEN_ENV, raising=False)
    path = token_file(str(tmp_path / "study.db"))
    path.write_text(new_token())
    path.chmod(0o644)
    with pytest.raises(ValueError, match="readable by others"):
        resolve_token(str(tmp_path / "study.db"))


def test_a_database_that_is_not_a_file_keeps_it_in_the_working_directory(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    assert token_file("postgresql+psycopg://u@h/db") == tmp_path / "lunaa.token"
    assert token_file(f"sqlite:///{tmp_path}/x.db") == tmp_path / "x.db.token"
