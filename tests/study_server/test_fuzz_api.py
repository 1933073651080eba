"""Fuzz the study server's OpenAPI with schemathesis against the real uvicorn server.

``st run`` (schemathesis' own runner, in a subprocess) loads the ``/openapi.json`` the running
server serves and calls every operation with the experimenter token: its coverage phase
(boundary and just-outside values of every parameter, e.g. integers beyond 64 bits) and its
fuzzing phase (valid and invalid inputs), both deterministic. The only check is
``not_a_server_error``: whatever the input, the answer is never 5xx. Half of the cases of a
session operation use a real session id (a schemathesis dictionary), so that a query or body
reaches the handler instead of stopping at the 404 of an unknown id. Afterwards a valid session
is still created, started and read back.
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import httpx
import pytest

from .conftest import TOKEN, ThreadServer, new_session

pytestmark = [pytest.mark.integration, pytest.mark.slow]

#: Fuzzing cases per operation (the coverage phase adds its own): about 20 s for the 16
#: operations on an idle 2-core box, under a minute on a loaded one. 12 found none of the
#: 64-bit overflows this test was written against; 40 found all four.
MAX_EXAMPLES = 40
ST = [sys.executable, "-c", "import sys; from schemathesis.cli import schemathesis; "
      "sys.argv[0] = 'st'; sys.exit(schemathesis())"]


def _config(path: Path, session_id: str) -> Path:
    path.write_text(f"""
[dictionaries.sessions]
values = ["{session_id}"]

[parameters]
"path.session_id" = {{ dictionary = "sessions", probability = 0.5 }}
""")
    return path


def test_no_operation_answers_a_server_error(server: ThreadServer, api: httpx.Client,
                                             tmp_path: Path) -> None:
    real: dict[str, Any] = new_session(api, "FUZZ-REAL")
    config = _config(tmp_path / "schemathesis.toml", real["id"])
    argv = [*ST, "--no-color", "--config-file", str(config), "run", f"{server.url}/openapi.json",
            "--header", f"Authorization: Bearer {TOKEN}", "--checks", "not_a_server_error",
            "--phases", "examples,coverage,fuzzing", "--max-examples", str(MAX_EXAMPLES),
            "--generation-deterministic", "--continue-on-failure", "--workers", "1",
            "--request-timeout", "20", "--warnings", "off"]
    # cwd: schemathesis keeps a cache folder where it runs
    done = subprocess.run(argv, cwd=tmp_path, capture_output=True, text=True, timeout=600)
    out = done.stdout + done.stderr
    assert done.returncode == 0, out[-6000:]
    selected = re.search(r"Selected: (\d+)/(\d+)", out)
    tested = re.search(r"Tested: (\d+)", out)
    assert selected and tested, out[-2000:]
    # every operation of the served schema was called (none skipped)
    assert selected[1] == selected[2] == tested[1] and int(tested[1]) >= 16, out[-2000:]


def test_a_valid_session_still_runs_after_the_fuzzing(server: ThreadServer,
                                                      api: httpx.Client) -> None:
    s = new_session(api, "FUZZ-AFTER")
    r = api.post(f"/api/sessions/{s['id']}/start")
    assert r.status_code == 200, r.text
    assert r.json()["status"] == "running"
    got = api.get(f"/api/sessions/{s['id']}")
    assert got.status_code == 200, got.text
    assert got.json()["status"] == "running" and got.json()["protocol"] == "ex1a"
    events = api.get(f"/api/sessions/{s['id']}/events")
    assert events.status_code == 200, events.text
    assert api.get("/healthz").json() == {"ok": True}
