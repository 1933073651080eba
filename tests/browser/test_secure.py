"""A whole Ex.1A session under ``lunaa up --secure``, in Chromium over HTTPS trusting the lab CA.

Chromium is made to trust exactly our server certificate with
``--ignore-certificate-errors-spki-list=<base64 SHA-256 of its public key>`` (a pin, not "ignore
every error": contexts keep ``ignore_https_errors=False``, and the unpinned browser of the other
tests refuses the same page). Everything else is the real secured stack: the TLS router with
credentials and the access list, each service with its own config, the server over HTTPS.
"""

from __future__ import annotations

import ssl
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


@pytest.fixture(scope="module")
def pinned(secure_stack: SecureStack, browser: Any) -> Iterator[Any]:
    """A second Chromium (one Playwright per process: the session's) pinning our cert."""
    pin = secure.spki_sha256_b64((secure_stack.dir / "https-cert.pem").read_bytes())
    b = browser.browser_type.launch(executable_path=CHROMIUM, headless=True, args=[
        *CHROMIUM_ARGS, f"--ignore-certificate-errors-spki-list={pin}"])
    try:
        yield b
    finally:
        b.close()


def test_unpinned_chromium_refuses_the_lab_certificate(secure_stack: SecureStack,
                                                       browser: Any) -> None:
    """The control: without the pin the same page is a certificate error (so the pin, not a
    lax browser, is what lets the secured session below through)."""
    from playwright.sync_api import Error as PlaywrightError

    page = browser.new_page(ignore_https_errors=False)
    with pytest.raises(PlaywrightError, match="ERR_CERT_AUTHORITY_INVALID"):
        page.goto(f"{secure_stack.base}/")
    page.close()


def test_ex1a_session_over_https_and_wss(secure_stack: SecureStack, pinned: Any) -> None:
    stack = secure_stack
    detail = protocol_detail(stack, "ex1a")
    n_advice = int(detail["advice"]["episodes"])
    prior = colour_prior(detail)
    sockets: list[str] = []

    dash_ctx = pinned.new_context(viewport=DESKTOP_SIZE, ignore_https_errors=False)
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

    tab_ctx = pinned.new_context(viewport=TABLET_SIZE, has_touch=True,
                                 ignore_https_errors=False)
    tab = tab_ctx.new_page()
    tab.on("websocket", lambda ws: sockets.append(ws.url))
    tab_errors = page_errors(tab)
    tab.goto(session["tablet_url"])
    tab.wait_for_selector("#conn[data-state='online']")
    row.locator("button[data-command='start']").click()
    tablet = Tablet(tab, stack, sid)
    deadline = time.monotonic() + 120
    while sum(1 for e in stack.events(sid) if e["topic"] == "episode") < n_advice:
        assert time.monotonic() < deadline, f"session did not progress\n{stack.logs()}"
        rid = tablet.try_choosing(5_000)
        if not rid:
            continue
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

