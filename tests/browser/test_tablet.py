"""Participant tablet in Chromium: rejection, feedback, link drops, server restart, no controls."""

from __future__ import annotations

import re
import time
from typing import Any

import pytest

from services.common.polling import wait_until

from .conftest import (
    DESKTOP_SIZE,
    TABLET_SIZE,
    LinkProxy,
    Stack,
    page_errors,
    screenshot,
)
from .participant import PHASE, Tablet, human

pytestmark = [pytest.mark.browser, pytest.mark.integration, pytest.mark.slow]


def test_ex2_rejected_advice_is_shown_on_the_tablet(stack: Stack, browser: Any) -> None:
    session = stack.new_session("P-ex2", "ex2", seed=1)
    sid = session["id"]
    ctx = browser.new_context(viewport=TABLET_SIZE, has_touch=True)
    tab = ctx.new_page()
    errors = page_errors(tab)
    tab.goto(session["tablet_url"])
    tab.wait_for_selector("#conn[data-state='online']")
    instructions = tab.inner_text("#instructions").strip()
    assert instructions, "the protocol's instructions are shown"
    stack.api("POST", f"/api/sessions/{sid}/start")
    tablet = Tablet(tab, stack, sid)
    notice = tab.locator("#notice[data-kind='rejected']")
    visits: dict[str, int] = {}
    for _ in range(60):
        rid = tablet.wait_choosing()
        assert rid, "session ended before any rejection"
        tablet.tap(rid, human(tablet.state_name(rid), tablet.names(), visits))
        tablet.wait_choosing()  # the decision on this advice arrives before the next request
        if notice.is_visible():
            break
    else:
        raise AssertionError(f"no rejection shown after {len(tablet.taps)} taps")
    text = notice.inner_text()
    rejected = wait_until(lambda: [p for _, t, p in stack.db_rows(sid)
                                   if t == "action" and p["rejected"]], 10, "rejection row",
                          interval=0.1)
    last = rejected[-1]
    rid, action, name = tablet.taps[-1]
    assert last["request_id"] == rid and last["advised_action"] == action
    assert "did not follow your advice" in text
    assert name.startswith(("GO-TO-", "GRASP", "DROP"))
    assert f"\u201c{tablet.labels[rid]}\u201d" in " ".join(text.split())  # what was tapped
    for size in (TABLET_SIZE, DESKTOP_SIZE):
        screenshot(tab, "tablet-rejection", size)
    # Ex.2 shows the outcome after each episode (Ex.1A never does: test_dashboard).
    feedback = tab.locator("#feedback")
    for _ in range(40):
        if feedback.is_visible():
            break
        rid = tablet.wait_choosing()
        assert rid, "session ended before any feedback"
        tablet.tap(rid, human(tablet.state_name(rid), tablet.names()))
        tab.wait_for_timeout(300)
    assert re.fullmatch(r"Object \d+: sorted into the (right|wrong) box\. Points: [+-]?\d+(\.\d+)?",
                        feedback.inner_text().strip()), feedback.inner_text()
    assert any(t == "episode" and p["feedback_shown"] for _, t, p in stack.db_rows(sid))
    stack.api("POST", f"/api/sessions/{sid}/stop")
    assert not errors, errors
    ctx.close()


def test_tablet_keeps_pending_advice_across_a_network_drop(
        stack: Stack, browser: Any, proxy: LinkProxy) -> None:
    session = stack.new_session("P-drop", "ex1a", seed=5)
    sid = session["id"]
    ctx = browser.new_context(viewport=TABLET_SIZE, has_touch=True)
    tab = ctx.new_page()
    errors = page_errors(tab)
    tab.goto(f"http://127.0.0.1:{proxy.port}/tablet/{session['join_code']}")
    tab.wait_for_selector("#conn[data-state='online']")
    stack.api("POST", f"/api/sessions/{sid}/start")
    tablet = Tablet(tab, stack, sid)
    rid = tablet.wait_choosing()
    tablet.tap(rid, human(tablet.state_name(rid), tablet.names()))
    tab.locator("#camera").wait_for(state="visible")  # sent after each action
    for size in (TABLET_SIZE, DESKTOP_SIZE):
        tablet.wait_choosing()
        screenshot(tab, "tablet", size)

    # 1) The link drops while options are shown; they stay, and a tap after reconnecting counts.
    rid = tablet.wait_choosing()
    proxy.cut()
    tab.wait_for_selector("#conn[data-state='offline']", timeout=10_000)
    proxy.restore()
    tab.wait_for_selector("#conn[data-state='online']", timeout=20_000)
    assert tablet.wait_choosing() == rid, "the pending request survives the reconnect"
    tablet.tap(rid, human(tablet.state_name(rid), tablet.names()))

    # 2) The tap happens while offline: queued, then sent once the link is back.
    rid2 = tablet.wait_choosing()
    assert rid2 != rid
    name = human(tablet.state_name(rid2), tablet.names())
    proxy.cut()
    tab.wait_for_selector("#conn[data-state='offline']", timeout=10_000)
    offline_at = time.monotonic()
    tablet.tap(rid2, name)
    assert tablet.phase() == "queued"
    assert "sent as soon as" in tab.inner_text("#prompt")
    time.sleep(1.0)
    offline_ms = (time.monotonic() - offline_at) * 1000
    proxy.restore()
    tab.wait_for_selector("#conn[data-state='online']", timeout=20_000)
    given = wait_until(lambda: [p for _, t, p in stack.db_rows(sid)
                                if t == "advice" and p["request_id"] == rid2], 15, interval=0.1,
                       what="the advice tapped offline recorded")
    assert len(given) == 1, "sent exactly once"
    assert given[0]["action"] == tablet.taps[-1][1]
    # Response time is the participant's (options shown -> tap), not the time spent offline.
    assert given[0]["response_time_ms"] < given[0]["client_sent_at_ms"] - \
        given[0]["options_shown_at_ms"] - offline_ms * 0.5
    wait_until(lambda: tablet.phase() in {"acked", "waiting", "choosing"}, 10, interval=0.05,
               what="the page settled after resending")
    stack.api("POST", f"/api/sessions/{sid}/stop")
    tab.wait_for_function(f"{PHASE} === 'over'", timeout=15_000)
    # Chromium logs each reconnect attempt refused while the link was down; nothing else.
    assert [e for e in errors if "WebSocket connection to" not in e] == [], errors
    ctx.close()


def test_tablet_reaches_no_experimenter_control(stack: Stack, browser: Any) -> None:
    session = stack.new_session("P-sec", "ex1a")
    ctx = browser.new_context(viewport=TABLET_SIZE)
    tab = ctx.new_page()
    tab.goto(session["tablet_url"])
    tab.wait_for_selector("#conn[data-state='online']")
    assert tab.locator("a, form, input, select").count() == 0
    assert tab.locator("button:not([data-action])").count() == 0
    # The page's own code never names the experimenter API, and the API refuses it anyway.
    for src in ("/static/tablet.js", "/static/common.js"):
        assert "/api/" not in tab.evaluate(f"fetch('{src}').then(r => r.text())")
    status = tab.evaluate(f"fetch('/api/sessions/{session['id']}/start', {{method: 'POST'}})"
                          ".then(r => r.status)")
    assert status == 401
    assert stack.api("GET", f"/api/sessions/{session['id']}")["status"] == "created"
    bad = ctx.new_page()
    resp = bad.goto(f"{stack.base}/tablet/ZZZZZZZZ")
    assert resp is not None and resp.status == 404
    ctx.close()


def test_tablet_reconnects_to_a_restarted_server(stack: Stack, browser: Any) -> None:
    """SIGKILL the study server with options on screen: the page comes back by itself."""
    session = stack.new_session("P-kill", "ex1a", seed=7)
    sid = session["id"]
    ctx = browser.new_context(viewport=TABLET_SIZE, has_touch=True)
    tab = ctx.new_page()
    errors = page_errors(tab)
    tab.goto(session["tablet_url"])
    tab.wait_for_selector("#conn[data-state='online']")
    stack.api("POST", f"/api/sessions/{sid}/start")
    tablet = Tablet(tab, stack, sid)
    rid = tablet.wait_choosing()
    tablet.tap(rid, human(tablet.state_name(rid), tablet.names()))
    rid = tablet.wait_choosing()
    assert tab.get_attribute("#conn", "data-connections") == "1"
    stack.restart_server()
    tab.wait_for_selector("#conn[data-state='online'][data-connections='2']", timeout=30_000)
    assert tablet.wait_choosing() == rid, "the restarted server re-sends the pending request"
    tablet.tap(rid, human(tablet.state_name(rid), tablet.names()))
    wait_until(lambda: [p for _, t, p in stack.db_rows(sid)
                        if t == "action" and p.get("request_id") == rid], 15, interval=0.1,
               what="the learner acting on advice given after the restart")
    assert tab.locator("#notice[data-kind='error']").count() == 0
    stack.api("POST", f"/api/sessions/{sid}/stop")
    tab.wait_for_function(f"{PHASE} === 'over'", timeout=15_000)
    assert [e for e in errors if "WebSocket connection to" not in e] == [], errors
    ctx.close()
