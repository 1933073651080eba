"""The built wheel, installed non-editable in a fresh venv, serves its pages (web_tablet/ ships).

The fresh venv gets its dependencies from this test's own venv through a ``.pth`` line (no
download); a path added that way has its own ``.pth`` files ignored, so this checkout's
editable install does not leak in, and the test checks that ``services`` and the pages are
imported and served from the new venv's site-packages.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import sysconfig
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from services.common.polling import free_port, wait_until

ROOT = Path(__file__).resolve().parents[1]
TOKEN = "wheel-test-token-0123456789"
pytestmark = [pytest.mark.integration, pytest.mark.slow]

#: ``<script src="/static/x.js">`` / ``<link href="/static/x.css">`` in pages, and
#: ``import ... from "/static/x.js"`` in modules.
ASSET = re.compile(r'(?:src|href)="(/static/[^"]+)"|from\s+"(/static/[^"]+)"')


def _run(argv: list[str], cwd: Path | str | None = None) -> subprocess.CompletedProcess[str]:
    r = subprocess.run(argv, capture_output=True, text=True, timeout=300, cwd=cwd)
    assert r.returncode == 0, f"{argv}: {r.stdout[-2000:]}{r.stderr[-2000:]}"
    return r


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A fresh venv with the wheel installed (not editable); its directory."""
    tmp = tmp_path_factory.mktemp("wheel")
    _run([sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "--no-build-isolation",
          "--wheel-dir", str(tmp / "dist"), str(ROOT)])
    (wheel,) = (tmp / "dist").glob("lunaa_study-*.whl")
    venv = tmp / "venv"
    _run([sys.executable, "-m", "venv", "--without-pip", str(venv)])
    py = venv / "bin" / "python"
    site = Path(_run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"]
                     ).stdout.strip())
    ours = {sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]}
    (site / "_test_deps.pth").write_text("".join(f"{p}\n" for p in sorted(ours)))
    _run([str(py), "-m", "pip", "install", "--quiet", "--no-deps", "--no-index",
          "--force-reinstall", str(wheel)], cwd=tmp)
    return venv


@pytest.fixture(scope="module")
def server(installed: Path, router: str, tmp_path_factory: pytest.TempPathFactory
           ) -> Iterator[str]:
    tmp = tmp_path_factory.mktemp("served")
    port = free_port()
    log = tmp / "serve.log"
    with open(log, "wb") as out:
        proc = subprocess.Popen(
            [str(installed / "bin" / "lunaa"), "serve", "--db", str(tmp / "study.db"), "--port",
             str(port), "--mode", "client", "--connect", router],
            stdout=out, stderr=subprocess.STDOUT, cwd=tmp,
            env={**os.environ, "LUNAA_EXPERIMENTER_TOKEN": TOKEN, "PYTHONUNBUFFERED": "1"})
    base = f"http://127.0.0.1:{port}"

    def healthy() -> bool:
        if proc.poll() is not None:
            raise AssertionError(f"lunaa serve exited: {log.read_text()[-2000:]}")
        try:
            return httpx.get(f"{base}/healthz", timeout=1).is_success
        except httpx.HTTPError:
            return False

    try:
        wait_until(healthy, 60, "the installed study server", interval=0.1)
        yield base
    finally:
        proc.terminate()
        proc.wait(30)
    assert "Traceback" not in log.read_text(), log.read_text()[-3000:]


def test_the_install_is_not_this_checkout(installed: Path) -> None:
    r = _run([str(installed / "bin" / "python"), "-c",
              "import services, services.study_server.config as c; "
              "print(services.__file__); print(c.WEB_DIR)"], cwd="/")
    services_file, web_dir = r.stdout.split()
    assert services_file.startswith(str(installed)), services_file
    assert web_dir.startswith(str(installed)) and (Path(web_dir) / "tablet.html").is_file()


def _assets(client: httpx.Client, page: str) -> set[str]:
    """Every /static/ file a page loads, following the modules' imports."""
    seen: set[str] = set()
    todo = [m.group(1) or m.group(2) for m in ASSET.finditer(page)]
    while todo:
        path = todo.pop()
        if path in seen:
            continue
        seen.add(path)
        r = client.get(path)
        assert r.status_code == 200 and r.content, f"{path}: {r.status_code}"
        if path.endswith(".js"):
            todo += [m.group(1) or m.group(2) for m in ASSET.finditer(r.text)]
    return seen


def test_dashboard_and_tablet_pages_and_their_scripts(server: str) -> None:
    auth = {"Authorization": f"Bearer {TOKEN}"}
    with httpx.Client(base_url=server, timeout=10) as client:
        dashboard = client.get("/")
        assert dashboard.status_code == 200, dashboard.text[:300]
        assert "text/html" in dashboard.headers["content-type"]
        assert {"/static/dashboard/dashboard.js", "/static/common.js", "/static/style.css"} <= \
            _assets(client, dashboard.text)

        p = client.post("/api/participants", json={"code": "wheel-01"}, headers=auth)
        assert p.status_code == 201, p.text
        s = client.post("/api/sessions", json={"participant_id": p.json()["id"],
                                               "protocol": "ex1a"}, headers=auth)
        assert s.status_code == 201, s.text
        tablet = client.get(f"/tablet/{s.json()['join_code']}")
        assert tablet.status_code == 200, tablet.text[:300]
        assert {"/static/tablet.js", "/static/common.js"} <= _assets(client, tablet.text)
