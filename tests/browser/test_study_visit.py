"""A study visit on the tablet in Chromium (issue 17 item 3): consent, the questionnaire, every
run through today's session page and back, breaks, the end; the dashboard's Studies view."""

from __future__ import annotations

import json
import sqlite3
from typing import Any

import pytest

from services.common.polling import wait_until

from .conftest import (
    DESKTOP_SIZE,
    TABLET_SIZE,
    TOKEN,
    Stack,
    axe_violations,
    page_errors,
    screenshot,
)
from .participant import PHASE

pytestmark = [pytest.mark.browser, pytest.mark.integration, pytest.mark.slow]

STATE = "document.body.dataset.stepState"

#: What the participant taps, with its size in CSS px: a radio or checkbox counts by its label,
#: which is the whole choice (tapping anywhere on it picks it).
TARGETS = """() => [...document.querySelectorAll('button, summary, a[href], input, select')]
  .filter((n) => n.offsetParent !== null)
  .map((n) => { const r = (n.closest('label.q-choice') || n).getBoundingClientRect();
                return [n.id || n.name || n.tagName, Math.round(r.width),
                        Math.round(r.height)]; })"""


def small_targets(page: Any) -> list[Any]:
    """Tap targets under 44 x 44 CSS px (WCAG 2.5.5, as on the session page)."""
    return [t for t in page.evaluate(TARGETS) if t[1] < 44 or t[2] < 44]


def rows(stack: Stack, sql: str, *args: Any) -> list[tuple[Any, ...]]:
    con = sqlite3.connect(f"file:{stack.db_path}?mode=ro", uri=True)
    try:
        return list(con.execute(sql, args).fetchall())
    finally:
        con.close()


def answers_of(stack: Stack, vid: int) -> dict[str, Any]:
    """The visit's stored answers, item -> value (the JSON column decoded)."""
    return {item: json.loads(v) if isinstance(v, str) else v for item, v in
            rows(stack, "SELECT item, value FROM answers WHERE visit_id = ?", vid)}


def open_visit(stack: Stack, browser: Any, study: str, code: str
               ) -> tuple[dict[str, Any], Any, Any, list[str]]:
    """Enrol ``code`` in ``study`` and open its visit link on a touch tablet: the visit, the
    browser context, the page and its errors."""
    visit = dict(stack.api("POST", f"/api/studies/{study}/visits", {"code": code}))
    ctx = browser.new_context(viewport=TABLET_SIZE, has_touch=True)
    tab = ctx.new_page()
    errors = page_errors(tab)
    tab.goto(visit["visit_url"])
    return visit, ctx, tab, errors


def wait_state(page: Any, *states: str, timeout_ms: float = 30_000) -> str:
    found = page.wait_for_function(f"(s) => s.includes({STATE}) && {STATE}", arg=list(states),
                                   timeout=timeout_ms)
    return str(found.json_value())  # the state seen, not read again (the page may move on)


def pick(names: list[str]) -> str:
    """Advice from the options alone (when the request's state is not known): every episode
    ends, though a wrong box makes Ex.2's robot reject it and ask again."""
    for want in ("GRASP", "DROP"):
        if want in names:
            return want
    boxes = sorted(n for n in names if n.startswith("GO-TO-BOX-"))
    return boxes[0] if boxes else names[0]


#: The options on screen ({rid, names}), {over: true} once the session is over or the page
#: has gone back to the visit (Playwright's wait goes on in the next document: without this it
#: waited out its 60 s timeout there whenever the page went back while it waited), else false.
OPTIONS = f"""() => {{
  const phase = {PHASE};
  if (phase === 'over' || !location.pathname.startsWith('/tablet/')) return {{over: true}};
  if (phase !== 'choosing') return false;
  const box = document.getElementById('options');
  return {{rid: box.dataset.requestId,
           names: [...box.querySelectorAll('button.option')].map((b) => b.dataset.action)}};
}}"""


def begin_and_play_run(page: Any, protocol: str) -> int:
    """Tap Begin, then on the run's session page tap the right advice (the state of each
    request from the frames the page's socket receives, the protocol's optimal action) until
    the run is over and the page is back at the visit (it goes there by itself, at any moment
    once the run has ended); the taps."""
    from playwright.sync_api import Error as PlaywrightError

    from services.protocols import load_protocol
    from services.simulate.tablet import SortingOracle

    optimal = SortingOracle(load_protocol(protocol)).action_name
    states: dict[str, str | None] = {}

    def on_frame(payload: str | bytes) -> None:
        if isinstance(payload, str) and '"advice_request"' in payload:
            frame = json.loads(payload)
            if frame.get("type") == "advice_request":
                states[str(frame["request_id"])] = frame.get("state_name")

    def on_socket(ws: Any) -> None:
        ws.on("framereceived", on_frame)

    page.on("websocket", on_socket)
    try:
        page.locator("#run-begin").tap()
        page.wait_for_url("**/tablet/**", timeout=20_000)
        taps = 0
        while "/visit/" not in page.url:
            try:
                shown = page.wait_for_function(OPTIONS, timeout=60_000).json_value()
                if shown.get("over"):
                    break
                rid, names = str(shown["rid"]), list(shown["names"])
                if rid not in states:  # its frame's event not handled yet
                    page.wait_for_timeout(50)
                want = optimal(states.get(rid))
                choice = want if want in names else pick(names)
                page.locator(f"#options button[data-action='{choice}']").tap()
                taps += 1
                page.wait_for_function(f"{PHASE} !== 'choosing' || document.getElementById("
                                       f"'options').dataset.requestId !== '{rid}'")
            except PlaywrightError as err:  # the page navigated away under the call
                if "context was destroyed" not in str(err) and "/visit/" not in page.url:
                    raise
                break
        page.wait_for_url("**/visit/**", timeout=20_000)  # handed back to the visit
    finally:
        page.remove_listener("websocket", on_socket)
    return taps


def studies_view(stack: Stack, browser: Any, study: str, vid: int
                 ) -> tuple[Any, Any, Any, list[str]]:
    """The dashboard's Studies view of ``study``: the context, the page, the visit's row and
    the page's errors."""
    dctx = browser.new_context(viewport=DESKTOP_SIZE)
    dash = dctx.new_page()
    derrors = page_errors(dash)
    dash.goto(f"{stack.base}/#token={TOKEN}")
    dash.wait_for_selector("#studies:not([hidden])")
    dash.select_option("#study-select", study)
    row = dash.locator(f"#visits tr[data-visit-id='{vid}']")
    row.wait_for()
    return dctx, dash, row, derrors


def test_a_whole_lunaa_2022_visit_on_the_tablet(stack: Stack, browser: Any) -> None:
    visit, ctx, tab, errors = open_visit(stack, browser, "lunaa-2022", "P-visit")
    vid = visit["id"]

    # Consent: nothing is recorded before it.
    assert wait_state(tab, "consent") == "consent"
    assert "TEMPLATE" in tab.inner_text("#step-body")
    assert small_targets(tab) == []
    assert axe_violations(tab) == []
    screenshot(tab, "visit-consent", TABLET_SIZE)
    assert rows(stack, "SELECT count(*) FROM consents WHERE visit_id = ?", vid) == [(0,)]
    assert rows(stack, "SELECT count(*) FROM answers WHERE visit_id = ?", vid) == [(0,)]
    tab.reload()  # a reload stays at the same step
    wait_state(tab, "consent")
    tab.locator("#consent-agree").tap()

    # The questionnaire: required items are said, not sent; a reload keeps the step.
    wait_state(tab, "questionnaire")
    items = tab.eval_on_selector_all("fieldset.q-item", "fs => fs.map((f) => f.dataset.item)")
    assert items == ["robot_contact", "age_band", "gender"], items
    assert small_targets(tab) == []
    assert axe_violations(tab) == []
    tab.locator("#questionnaire-submit").tap()
    tab.wait_for_selector("fieldset.q-item.invalid")
    assert tab.locator("fieldset.q-item.invalid").count() == 3
    assert "Please answer" in tab.inner_text("fieldset[data-item='robot_contact'] .q-error")
    assert rows(stack, "SELECT count(*) FROM answers WHERE visit_id = ?", vid) == [(0,)]
    tab.locator("fieldset[data-item='robot_contact'] label.q-choice", has_text="Never").tap()
    tab.reload()  # what was ticked is kept in the tab (sessionStorage) with its step
    wait_state(tab, "questionnaire")
    assert tab.locator("input[name='q-robot_contact'][value='never']").is_checked()
    tab.locator("fieldset[data-item='age_band'] label.q-choice", has_text="25 to 34").tap()
    tab.locator("fieldset[data-item='gender'] label.q-choice", has_text="prefer not").tap()
    screenshot(tab, "visit-questionnaire", TABLET_SIZE)
    assert axe_violations(tab) == []
    tab.locator("#questionnaire-submit").tap()

    # The three runs, each with its instructions and Begin, then today's session page.
    played = []
    for title, protocol in (("Part 1", "ex1a"), ("Part 2", "ex1b"), ("Part 3", "ex2")):
        wait_state(tab, "ready")
        assert tab.inner_text("#step-title").strip() == title
        assert tab.inner_text("#step-body").strip(), "the run's instructions"
        assert small_targets(tab) == []
        played.append(begin_and_play_run(tab, protocol))
    assert all(n > 0 for n in played), played

    # The end.
    assert wait_state(tab, "done") == "done"
    assert stack.api("GET", f"/api/visits/{vid}")["status"] == "completed"
    assert axe_violations(tab) == []
    screenshot(tab, "visit-end", TABLET_SIZE)

    # What was stored: the answers, one consent, three sessions in the visit's order.
    answers = answers_of(stack, vid)
    assert answers == {"age_band": "25-34", "gender": "prefer_not", "robot_contact": "never"}, \
        answers
    assert rows(stack, "SELECT consent_version FROM consents WHERE visit_id = ?", vid) == \
        [("template-1",)]
    sessions = rows(stack, "SELECT protocol, visit_step, status, variant FROM sessions "
                    "WHERE visit_id = ? ORDER BY created_at", vid)
    assert [(p, st) for p, _, st, _ in sessions] == [
        ("ex1a", "finished"), ("ex1b", "finished"), ("ex2", "finished")], sessions
    assert [s for _, s, _, _ in sessions] == sorted(s for _, s, _, _ in sessions)
    assert {v for *_, v in sessions} == {"lunaa-bcr"}
    # A reload of a run's page once its session has ended leads back to the visit (the
    # session's own code gives the "no session" page then).
    join = rows(stack, "SELECT join_code FROM sessions WHERE visit_id = ? ORDER BY created_at",
                vid)[0][0]
    tab.goto(f"{stack.base}/tablet/{join}?visit={visit['join_code']}")
    tab.wait_for_url("**/visit/**")
    wait_state(tab, "done")
    assert [e for e in errors if "WebSocket connection to" not in e] == [], errors
    ctx.close()

    # The dashboard's Studies view: the chart and the completed visit.
    dctx, dash, row, derrors = studies_view(stack, browser, "lunaa-2022", vid)
    assert row.get_attribute("data-status") == "completed"
    bar = dash.locator("#study-chart g[data-condition='paper']")
    assert bar.get_attribute("data-completed") == "1"
    assert bar.get_attribute("data-target") == "28"
    screenshot(dash, "studies", DESKTOP_SIZE)
    assert axe_violations(dash) == []
    assert not derrors, derrors
    dctx.close()


def test_a_refused_consent_ends_the_visit_and_records_nothing(stack: Stack,
                                                               browser: Any) -> None:
    visit, ctx, tab, errors = open_visit(stack, browser, "lunaa-2022", "P-refuse")
    vid = visit["id"]
    wait_state(tab, "consent")
    tab.locator("#consent-refuse").tap()
    tab.wait_for_selector("#refuse-question")
    tab.locator("#consent-refuse-confirm").tap()
    wait_state(tab, "ended")
    assert "Thank you" in tab.inner_text("#card")
    tab.reload()
    wait_state(tab, "ended")
    assert stack.api("GET", f"/api/visits/{vid}")["status"] == "refused"
    assert rows(stack, "SELECT count(*) FROM consents WHERE visit_id = ?", vid) == [(0,)]
    assert rows(stack, "SELECT count(*) FROM answers WHERE visit_id = ?", vid) == [(0,)]
    assert rows(stack, "SELECT count(*) FROM sessions WHERE visit_id = ?", vid) == [(0,)]
    freed = [r for r in stack.api("GET", "/api/studies/lunaa-2022/assignments")
             if r["visit_id"] == vid]
    assert [r["event"] for r in freed] == ["assigned", "freed"], freed
    # The visit page reaches only its own visit's REST: no experimenter API, no token.
    assert tab.locator("a, form").count() == 0
    page_js = tab.evaluate("fetch('/static/visit.js').then(r => r.text())")
    assert "/api/visit/" in page_js
    assert [w for w in ("/api/visits", "/api/studies", "/api/sessions", "Authorization")
            if w in page_js] == []
    assert not errors, errors
    ctx.close()


def test_a_break_waits_for_the_experimenters_continue(stack: Stack, browser: Any) -> None:
    """variant-comparison: its first run, then the break: the tablet asks to wait until the
    experimenter's one button continues the visit."""
    visit, ctx, tab, errors = open_visit(stack, browser, "variant-comparison", "P-break")
    vid = visit["id"]
    while (state := wait_state(tab, "consent", "questionnaire", "ready")) != "ready":
        if state == "consent":
            tab.locator("#consent-agree").tap()
            wait_state(tab, "questionnaire", "ready")
            continue
        for box in tab.locator("fieldset.q-item").all():  # the first choice of each item
            first = box.locator("label.q-choice").first
            if first.count():
                first.tap()
            else:
                box.locator("input").fill("3")
        step = tab.evaluate("document.getElementById('progress').textContent")
        tab.locator("#questionnaire-submit").tap()
        tab.wait_for_function("(s) => document.getElementById('progress').textContent !== s",
                              arg=step)
    first = stack.api("GET", f"/api/visits/{vid}")["step"]["protocol"]
    begin_and_play_run(tab, first)
    while (state := wait_state(tab, "waiting", "questionnaire")) == "questionnaire":
        for box in tab.locator("fieldset.q-item").all():
            first = box.locator("label.q-choice").first
            if first.count():
                first.tap()
        tab.locator("#questionnaire-submit").tap()
        tab.wait_for_function(f"{STATE} !== 'questionnaire'")
    assert "wait for the experimenter" in tab.inner_text("#step-body").lower()
    screenshot(tab, "visit-break", TABLET_SIZE)
    assert axe_violations(tab) == []

    dctx, dash, row, derrors = studies_view(stack, browser, "variant-comparison", vid)
    assert row.get_attribute("data-step-state") == "waiting"
    assert dash.locator("#study-chart g[data-condition]").count() == 4
    screenshot(dash, "studies-break", DESKTOP_SIZE)
    assert axe_violations(dash) == []
    row.locator("button[data-visit-command='continue']").click()
    wait_until(lambda: stack.api("GET", f"/api/visits/{vid}")["step_state"] != "waiting", 10,
               interval=0.1, what="the visit continued")
    wait_state(tab, "ready", "questionnaire")  # the page moves on by itself
    assert not errors and not derrors, errors + derrors
    dctx.close()
    ctx.close()


def test_every_kind_of_item_says_what_is_wrong_and_stores_typed_answers(
        stack: Stack, browser: Any) -> None:
    """tests/browser/studies/ui-items.yaml: single, multiple (at most two), Likert, a bounded
    whole number and a short text on one page; wrong answers are named at their item and
    nothing is stored until all are right; the answers are stored with their types."""
    visit, ctx, tab, errors = open_visit(stack, browser, "ui-items", "P-items")
    vid = visit["id"]
    wait_state(tab, "consent")
    tab.locator("#consent-agree").tap()
    wait_state(tab, "questionnaire")
    kinds = tab.eval_on_selector_all("fieldset.q-item", "fs => fs.map((f) => f.dataset.type)")
    assert kinds == ["single", "multiple", "likert", "number", "text"], kinds
    assert "Strongly disagree" in tab.inner_text("fieldset[data-item='agree']")
    assert small_targets(tab) == []
    assert axe_violations(tab) == []

    def item(name: str) -> Any:
        return tab.locator(f"fieldset[data-item='{name}']")

    item("pick_one").locator("label.q-choice", has_text="Beta").tap()
    for label in ("Ex", "Why", "Zed"):
        item("pick_some").locator("label.q-choice", has_text=label).tap()
    item("agree").locator("label.q-choice").nth(3).tap()
    item("how_many").locator("input").fill("25")
    tab.locator("#questionnaire-submit").tap()
    tab.wait_for_selector("fieldset[data-item='how_many'].invalid")
    assert "At most 20" in item("how_many").inner_text()
    assert "at most 2" in item("pick_some").inner_text()
    assert tab.locator("fieldset.q-item.invalid").count() == 2
    screenshot(tab, "visit-questionnaire-errors", TABLET_SIZE)
    assert axe_violations(tab) == []
    assert rows(stack, "SELECT count(*) FROM answers WHERE visit_id = ?", vid) == [(0,)]

    item("pick_some").locator("label.q-choice", has_text="Zed").tap()  # untick the third
    item("how_many").locator("input").fill("3")
    item("words").locator("input").fill("fine")
    tab.locator("#questionnaire-submit").tap()
    wait_state(tab, "done")
    stored = answers_of(stack, vid)
    assert stored == {"pick_one": "b", "pick_some": ["x", "y"], "agree": 4, "how_many": 3,
                      "words": "fine"}, stored
    assert not errors, errors
    ctx.close()


def fill_first_choices(tab: Any) -> None:
    """Answer a questionnaire page with each item's first choice (a number: 3) and send it."""
    for box in tab.locator("fieldset.q-item").all():
        first = box.locator("label.q-choice").first
        if first.count():
            first.tap()
        else:
            box.locator("input").fill("3")
    tab.locator("#questionnaire-submit").tap()


def test_an_interrupted_run_continues_at_another_station(stack: Stack, browser: Any) -> None:
    """Two booths: the visit is enrolled at booth-a from the Studies panel; its run is stopped
    before its end (the tablet goes back to the visit and asks to wait); the experimenter's
    Continue, with booth-b picked beside it, moves the visit there and the tablet offers the
    run again, whose new session is at booth-b."""
    import sys

    booths = [stack._spawn(f"robot-visit-{b}", [
        sys.executable, "-m", "services.cli", "service", "robot_sim", "--mode", "client",
        "--connect", stack.endpoint, "--sim", "logic", "--station", b],
        {"LUNAA__ROBOT_SIM__ACTION_PACE_S": "0"}) for b in ("booth-a", "booth-b")]
    dctx = browser.new_context(viewport=DESKTOP_SIZE)
    ctx = browser.new_context(viewport=TABLET_SIZE, has_touch=True)
    vid = None
    try:
        wait_until(lambda: sum(s["ready"] for s in stack.api("GET", "/api/stations")) == 2, 40,
                   "both booths")
        dash = dctx.new_page()
        derrors = page_errors(dash)
        dash.goto(f"{stack.base}/#token={TOKEN}")
        dash.wait_for_selector("#studies:not([hidden])")
        dash.select_option("#study-select", "lunaa-2022")
        dash.wait_for_selector("#enrol-station-label:not([hidden])")
        dash.fill("#enrol-code", "P-moved")
        dash.select_option("#enrol-station", "booth-a")
        dash.click("#enrol-form button[type='submit']")
        visit = wait_until(lambda: next((v for v in stack.api(
            "GET", "/api/studies/lunaa-2022/visits") if v["participant_code"] == "P-moved"),
            None), 10, "the enrolled visit", interval=0.1)
        vid = visit["id"]
        assert visit["station"] == "booth-a"
        tab = ctx.new_page()
        errors = page_errors(tab)
        tab.goto(visit["visit_url"])
        wait_state(tab, "consent")
        tab.locator("#consent-agree").tap()
        wait_state(tab, "questionnaire")
        fill_first_choices(tab)
        wait_state(tab, "ready")
        tab.locator("#run-begin").tap()
        tab.wait_for_url("**/tablet/**")
        tab.wait_for_selector("#station:has-text('booth-a')")
        first = stack.api("GET", f"/api/visits/{vid}")["session"]
        stack.api("POST", f"/api/sessions/{first['id']}/stop")
        tab.wait_for_url("**/visit/**", timeout=20_000)  # back to the visit, which waits
        wait_state(tab, "interrupted")
        assert "wait for the experimenter" in tab.inner_text("#step-body").lower()

        row = dash.locator(f"#visits tr[data-visit-id='{vid}'][data-step-state='interrupted']")
        row.wait_for(timeout=10_000)
        picker = row.locator(f"select[data-visit-station='{vid}']")
        assert picker.input_value() == "booth-a"
        picker.select_option("booth-b")
        old = picker.element_handle()
        dash.wait_for_function("(e) => !e.isConnected", arg=old, timeout=10_000)  # redrawn
        assert picker.input_value() == "booth-b"  # the table's refresh keeps the pick
        row.locator("button[data-visit-command='continue']").click()
        wait_until(lambda: stack.api("GET", f"/api/visits/{vid}")["station"] == "booth-b", 10,
                   "the visit moved to booth-b", interval=0.1)
        wait_state(tab, "ready")  # the tablet offers the run again by itself
        tab.locator("#run-begin").tap()
        tab.wait_for_url("**/tablet/**")
        tab.wait_for_selector("#station:has-text('booth-b')")
        sessions = stack.api("GET", f"/api/visits/{vid}")["sessions"]
        assert [s["status"] for s in sessions][0] == "stopped" and len(sessions) == 2, sessions
        assert not derrors, derrors
        assert [e for e in errors if "WebSocket connection to" not in e] == [], errors
    finally:
        if vid is not None:
            stack.api("POST", f"/api/visits/{vid}/abandon", {})
        ctx.close()
        dctx.close()
        for p in booths:
            p.stop()
            stack.procs.remove(p)
        wait_until(lambda: stack.api("GET", "/api/stations") == [], 20, "the booths to go")
