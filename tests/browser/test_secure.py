"""A whole Ex.1A session under ``lunaa up --secure``, in Chromium over HTTPS trusting the lab CA.

Chromium trusts the lab CA the way a lab's Linux machine or tablet does: ``ca.pem`` of
``lunaa secure init`` is imported as an authority (``certutil -A -t "C,,"``) into the NSS
database of the browser's own throwaway ``$HOME`` (``$HOME/.pki/nssdb``, where Chromium on
Linux keeps its user's trusted authorities; docs/SECURITY.md tells a lab the same). No
certificate-error flag, every context ``ignore_https_errors=False``. The control is the same
launch with an NSS database without the CA: it refuses the page. Everything else is the real
secured stack: the TLS router with credentials and the access list, each service with its own
config, the server over HTTPS.
"""

from __future__ import annotations

import os
import shutil
import ssl
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from services import secure
from services.common.polling import free_port, wait_until

from .conftest import (
    CHROMIUM,
    CHROMIUM_ARGS,
    DESKTOP_SIZE,
    TABLET_SIZE,
    TOKEN,
    Proc,
    Stack,
    page_errors,
)
from .participant import PHASE, Tablet, colour_prior, human, protocol_detail

pytestmark = [pytest.mark.browser, pytest.mark.integration, pytest.mark.slow]


class SecureStack(Stack):
    """``lunaa secure init`` then ``lunaa up --secure`` (logic robot, no pacing)."""

    def __init__(self, tmp: Path) -> None:  # noqa: D107 - a different start than Stack's
        self.tmp = tmp
        self.dir = secure.init(tmp / "lab")
        self.endpoint = f"tls/127.0.0.1:{free_port()}"
        self.db_path = tmp / "study.db"
        self.port = free_port()
        self.base = f"https://127.0.0.1:{self.port}"
        self.ssl_context = ssl.create_default_context(cafile=str(self.dir / "ca.pem"))
        env = {"LUNAA_EXPERIMENTER_TOKEN": TOKEN, "LUNAA__ROBOT_SIM__ACTION_PACE_S": "0"}
        self.server = Proc("up", [sys.executable, "-m", "services.cli", "up", "--secure",
                                  str(self.dir), "--sim", "logic", "--listen", self.endpoint,
                                  "--port", str(self.port), "--db", str(self.db_path)],
                           tmp / "up.log", env)
        self.procs = [self.server]
        wait_until(lambda: "[up] ready" in self.server.log() or not self.server.alive(), 60,
                   interval=0.2, what="lunaa up --secure ready")
        assert self.server.alive(), self.server.log()


@pytest.fixture(scope="module")
def secure_stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[SecureStack]:
    s = SecureStack(tmp_path_factory.mktemp("secure-stack"))
    try:
        yield s
    finally:
        s.close()


def nss_home(home: Path, ca: Path | None) -> Path:
    """A ``$HOME`` whose NSS database (``.pki/nssdb``) trusts ``ca`` as an authority for web
    sites, by docs/SECURITY.md's two commands for a Linux machine (``None``: the directory
    only, as before a first Chromium run)."""
    certutil = shutil.which("certutil")
    if certutil is None:
        pytest.fail("certutil is absent: apt-get install libnss3-tools (.ci/run installs it)")
    db = home / ".pki" / "nssdb"
    db.mkdir(parents=True)
    if ca is not None:
        subprocess.run([certutil, "-d", f"sql:{db}", "-A", "-t", "C,,", "-n", "lunaa-lab-ca",
                        "-i", str(ca)], check=True, capture_output=True, timeout=60,
                       stdin=subprocess.DEVNULL)
        listed = subprocess.run([certutil, "-d", f"sql:{db}", "-L"], capture_output=True,
                                text=True, timeout=60, stdin=subprocess.DEVNULL).stdout
        assert "lunaa-lab-ca" in listed and "C,," in listed, listed
    return home


def launch_with_home(browser: Any, home: Path) -> Any:
    """Chromium (a second one: one Playwright per process, the session's) with ``$HOME`` set
    to ``home``, and no certificate flag."""
    return browser.browser_type.launch(executable_path=CHROMIUM, headless=True,
                                       args=CHROMIUM_ARGS, env={**os.environ, "HOME": str(home)})


@pytest.fixture(scope="module")
def trusting(secure_stack: SecureStack, browser: Any,
             tmp_path_factory: pytest.TempPathFactory) -> Iterator[Any]:
    """Chromium whose NSS database trusts the lab CA ``ca.pem``."""
    home = nss_home(tmp_path_factory.mktemp("home-with-ca"), secure_stack.dir / "ca.pem")
    b = launch_with_home(browser, home)
    try:
        yield b
    finally:
        b.close()


def test_chromium_without_the_lab_ca_refuses_the_page(secure_stack: SecureStack, browser: Any,
                                                      tmp_path: Path) -> None:
    """The control: the same launch whose NSS directory lacks the CA gets a certificate error
    (so the imported CA, not a lax browser, is what lets the secured session below through)."""
    from playwright.sync_api import Error as PlaywrightError

    b = launch_with_home(browser, nss_home(tmp_path / "home-without-ca", None))
    try:
        page = b.new_page(ignore_https_errors=False)
        with pytest.raises(PlaywrightError, match="ERR_CERT_AUTHORITY_INVALID"):
            page.goto(f"{secure_stack.base}/")
    finally:
        b.close()


def test_ex1a_session_over_https_and_wss(secure_stack: SecureStack, trusting: Any) -> None:
    stack = secure_stack
    detail = protocol_detail(stack, "ex1a")
    n_advice = int(detail["advice"]["episodes"])
    prior = colour_prior(detail)
    sockets: list[str] = []

    dash_ctx = trusting.new_context(viewport=DESKTOP_SIZE, ignore_https_errors=False)
    dash = dash_ctx.new_page()
    dash.on("websocket", lambda ws: sockets.append(ws.url))
    dash_errors = page_errors(dash)
    dash.goto(f"{stack.base}/#token={TOKEN}")
    assert dash.evaluate("location.protocol") == "https:"
    dash.fill("#participant-code", "P-secure")
    dash.click("#participant-form button[type=submit]")
    dash.locator("#participants td:text-is('P-secure')").wait_for()
    dash.select_option("#session-protocol", "ex1a")
    dash.fill("#session-seed", "5")
    dash.click("#session-form button[type=submit]")
    dash.wait_for_selector("#live:not([hidden])")
    sid = str(dash.inner_text("#live-title")).strip()
    session = stack.api("GET", f"/api/sessions/{sid}")
    assert session["tablet_url"].startswith("https://")
    row = dash.locator(f"#sessions tr[data-session-id='{sid}']")

    tab_ctx = trusting.new_context(viewport=TABLET_SIZE, has_touch=True,
                                 ignore_https_errors=False)
    tab = tab_ctx.new_page()
    tab.on("websocket", lambda ws: sockets.append(ws.url))
    tab_errors = page_errors(tab)
    tab.goto(session["tablet_url"])
    tab.wait_for_selector("#conn[data-state='online']")
    row.locator("button[data-command='start']").click()
    assert tab.evaluate("location.protocol") == "https:" and tab.evaluate("isSecureContext")
    tablet = Tablet(tab, stack, sid)
    shot = stack.tmp / "tablet-https.png"
    deadline = time.monotonic() + 120
    while sum(1 for e in stack.events(sid) if e["topic"] == "episode") < n_advice:
        assert time.monotonic() < deadline, f"session did not progress\n{stack.logs()}"
        rid = tablet.try_choosing(5_000)
        if not rid:
            continue
        if not shot.exists():  # the tablet over HTTPS, options on screen (look at it)
            tab.screenshot(path=str(shot))
        st = tablet.state(rid)
        tablet.tap(rid, human(st.get("state_name"), tablet.names(),
                              prior_box=prior.get(st["episode"])))
    tab.wait_for_function(f"{PHASE} === 'over'", timeout=60_000)
    assert stack.api("GET", f"/api/sessions/{sid}")["status"] == "finished"

    # every step went through the secured bus into the database, and the dashboard saw it live
    rows = stack.db_rows(sid)
    assert {"control", "state", "advice_request", "advice", "action", "transition",
            "episode", "trust"} <= {t for _, t, _ in rows}
    advice = [p for _, t, p in rows if t == "advice"]
    assert [(a["request_id"], a["action"]) for a in advice] == \
        [(r, a) for r, a, _ in tablet.taps] and advice
    last = max(s for s, t, _ in rows if t != "camera")
    wait_until(lambda: int(dash.get_attribute("#live", "data-last-seq") or 0) >= last, 15,
               interval=0.1, what="dashboard caught up over wss")
    # both pages spoke wss, and no URL carried the token
    assert sockets and all(u.startswith("wss://") for u in sockets), sockets
    assert not any(TOKEN in u or "token=" in u for u in sockets), sockets
    assert not dash_errors and not tab_errors, dash_errors + tab_errors
    assert TOKEN not in (stack.tmp / "up.log").read_text()
    tab_ctx.close()
    dash_ctx.close()

