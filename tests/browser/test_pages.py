"""Tablet and dashboard in headless Chromium against the real study server and services."""

from __future__ import annotations

import csv
import io
import json
import re
import time
from pathlib import Path
from typing import Any

import pytest

from .conftest import (
    DESKTOP_SIZE,
    TABLET_SIZE,
    TOKEN,
    LinkProxy,
    Stack,
    page_errors,
    screenshot,
    wait_until,
)

pytestmark = [pytest.mark.browser, pytest.mark.integration, pytest.mark.slow]
PHASE = "document.body.dataset.phase"
RECORDED_TOPICS = {"control", "state", "advice_request", "advice", "action", "transition",
                   "episode", "trust"}


def human(state_name: str | None, names: list[str], visits: dict[str, int] | None = None,
          prior_box: str | None = None) -> str:
    """A plausible participant: task structure right, the box by a prior.

    ``prior_box`` is the box the participant believes in (Ex.1A: the one labelled with the
    object's colour, the paper's false prior). With ``visits`` the participant is unsure: each
    time a state comes back it names the next box, so its advice there is inconsistent
    (consistency c = 0, Eq. 2).
    """
    weight, _, where = (state_name or "").partition("/")
    boxes = sorted(n for n in names if n.startswith("GO-TO-BOX-"))
    if weight == "EMPTY" and where == "AT-OBJECT" and "GRASP" in names:
        return "GRASP"
    if weight == "EMPTY" and "GO-TO-OBJECT" in names:
        return "GO-TO-OBJECT"
    if weight in {"HIGH", "LOW"} and where.startswith("AT-BOX") and "DROP" in names:
        return "DROP"
    if weight in {"HIGH", "LOW"} and boxes:
        if prior_box in boxes:
            return prior_box
        if visits is None:
            return boxes[0] if weight == "HIGH" else boxes[-1]
        n = visits[state_name or ""] = visits.get(state_name or "", -1) + 1
        return boxes[n % len(boxes)]
    return names[0]


class Tablet:
    """The participant's page: read the options on screen, tap one."""

    def __init__(self, page: Any, stack: Stack, session_id: str) -> None:
        self.page, self.stack, self.session_id = page, stack, session_id
        self.taps: list[tuple[str, int, str]] = []  # (request_id, action id, action name)
        self.where: dict[str, str | None] = {}  # request_id -> state name
        self.labels: dict[str, str] = {}  # request_id -> text of the tapped button

    def phase(self) -> str:
        return str(self.page.evaluate(PHASE) or "")

    def wait_choosing(self, timeout_ms: float = 20_000) -> str:
        """Wait until options are on screen (or the session is over); the request id or ''."""
        self.page.wait_for_function(f"['choosing', 'over'].includes({PHASE})", timeout=timeout_ms)
        if self.phase() == "over":
            return ""
        return str(self.page.get_attribute("#options", "data-request-id"))

    def try_choosing(self, timeout_ms: float) -> str:
        """Like :meth:`wait_choosing`, '' when no options came within ``timeout_ms``."""
        try:
            return self.wait_choosing(timeout_ms)
        except Exception:  # noqa: BLE001 - playwright's TimeoutError
            return ""

    def names(self) -> list[str]:
        return [str(b.get_attribute("data-action"))
                for b in self.page.locator("#options button.option").all()]

    def state_name(self, request_id: str) -> str | None:
        name = self.where[request_id] = self.state(request_id).get("state_name")
        return name

    def state(self, request_id: str) -> dict[str, Any]:
        """The state the request was made in, from the server's committed log."""
        def find() -> Any:
            events = self.stack.events(self.session_id)
            req = next((e for e in events if e["topic"] == "advice_request"
                        and e["payload"]["request_id"] == request_id), None)
            if req is None:
                return None
            states = [e["payload"] for e in events if e["topic"] == "state"
                      and e["seq"] < req["seq"]
                      and e["payload"]["state_id"] == req["payload"]["state_id"]]
            return states[-1] if states else {"state_name": None, "episode": None}
        return dict(wait_until(find, 10, 0.05, f"state of request {request_id}"))

    def tap(self, request_id: str, name: str) -> None:
        button = self.page.locator(f"#options button[data-action='{name}']")
        action = int(button.get_attribute("data-action-id") or -1)
        self.labels[request_id] = " ".join(button.inner_text().split())
        button.tap()
        self.taps.append((request_id, action, name))
        self.page.wait_for_function(f"{PHASE} !== 'choosing' || document.getElementById("
                                    f"'options').dataset.requestId !== '{request_id}'")


def pause_and_resume(dash: Any, row: Any, tab: Any) -> None:
    """Experimenter pauses: the tablet says so and takes no tap; resume gives the options back."""
    row.locator("button[data-command='pause']").click()
    tab.wait_for_selector("body[data-status='paused']", timeout=10_000)
    assert "paused" in tab.inner_text("#prompt").lower()
    assert tab.locator("#options button.option:enabled").count() == 0
    row.locator("button[data-command='resume']").click()
    tab.wait_for_selector("body[data-status='running']", timeout=10_000)


def protocol_detail(stack: Stack, protocol: str) -> dict[str, Any]:
    for p in stack.api("GET", "/api/protocols"):
        if p["name"] == protocol:
            return dict(p["detail"])
    raise AssertionError(f"protocol {protocol} not listed")


def colour_prior(detail: dict[str, Any]) -> dict[int, str]:
    """Episode -> the box labelled with that episode's object colour (``GO-TO-BOX-<id>``)."""
    colour = {o["id"]: o["colour"] for o in detail["objects"]}
    box = {b["colour"]: b["id"] for b in detail["boxes"]}
    episodes = [e for run in detail["runs"] for e in run["episodes"]]
    return {i: f"GO-TO-BOX-{box[colour[obj]]}" for i, obj in enumerate(episodes)
            if colour.get(obj) in box}


def test_ex1a_session_by_taps_dashboard_live_and_every_event_stored(
        stack: Stack, browser: Any) -> None:
    detail = protocol_detail(stack, "ex1a")
    n_advice = int(detail["advice"]["episodes"])
    prior = colour_prior(detail)

    # The experimenter: token, a participant and an Ex.1A session, all from the dashboard.
    dash_ctx = browser.new_context(viewport=DESKTOP_SIZE, accept_downloads=True)
    dash = dash_ctx.new_page()
    dash_errors = page_errors(dash)
    dash.goto(f"{stack.base}/")
    dash.fill("#token", "not-the-token-at-all")
    dash.click("#login-form button[type=submit]")
    dash.wait_for_selector("#login-error:text('not accepted')")
    dash_errors.clear()  # the browser logs the 401 of the wrong token
    dash.fill("#token", TOKEN)
    dash.click("#login-form button[type=submit]")
    dash.fill("#participant-code", "P-ex1a")
    dash.click("#participant-form button[type=submit]")
    dash.locator("#participants td:text-is('P-ex1a')").wait_for()
    dash.select_option("#session-protocol", "ex1a")
    dash.fill("#session-seed", "3")
    dash.click("#session-form button[type=submit]")
    dash.wait_for_selector("#live:not([hidden])")  # a new session is watched at once
    sid = str(dash.inner_text("#live-title")).strip()
    session = stack.api("GET", f"/api/sessions/{sid}")
    assert (session["protocol"], session["seed"], session["status"]) == ("ex1a", 3, "created")
    row = dash.locator(f"#sessions tr[data-session-id='{sid}']")
    row.wait_for()

    tab_ctx = browser.new_context(viewport=TABLET_SIZE, has_touch=True, is_mobile=False)
    tab = tab_ctx.new_page()
    tab_errors = page_errors(tab)
    tab.goto(session["tablet_url"])
    tab.wait_for_selector("#conn[data-state='online']")
    assert tab.locator("#options button").count() == 0

    row.locator("button[data-command='start']").click()  # the experimenter starts it
    tablet = Tablet(tab, stack, sid)
    deadline = time.monotonic() + 120
    while sum(1 for e in stack.events(sid) if e["topic"] == "episode") < n_advice:
        assert time.monotonic() < deadline, f"session did not progress\n{stack.logs()}"
        rid = tablet.try_choosing(5_000)  # the last advice episode may end without a request
        if not rid:
            continue
        names = tablet.names()
        assert names and all(re.fullmatch(r"[A-Z0-9-]+", n) for n in names), names
        st = tablet.state(rid)
        tablet.where[rid] = st.get("state_name")
        tablet.tap(rid, human(st.get("state_name"), names, prior_box=prior.get(st["episode"])))
        if len(tablet.taps) == 3:  # live, not afterwards: decisions appear while playing
            wait_until(lambda: dash.locator("#decisions tr").count() >= 2, 10, 0.05,
                       "decisions on the dashboard during the session")
            pause_and_resume(dash, row, tab)

    assert tab.locator("#camera").is_visible(), "the robot's camera image is on the tablet"
    assert dash.locator("#live-camera").is_visible(), "and on the dashboard"
    # After the advice phase the learner plays the protocol's remaining episodes on its own;
    # the server marks the session finished and the tablet says so.
    tab.wait_for_function(f"{PHASE} === 'over'", timeout=60_000)
    assert "over" in tab.inner_text("#prompt").lower()
    assert tab.locator("#feedback").is_hidden(), "Ex.1A shows no episode feedback"
    assert stack.api("GET", f"/api/sessions/{sid}")["status"] == "finished"
    row.locator(".status[data-status='finished']").wait_for(timeout=10_000)

    # The dashboard showed it live: every committed event, decisions, returns, trust heat map.
    def caught_up() -> bool:
        last = max(s for s, t, _ in stack.db_rows(sid) if t != "camera")
        return int(dash.get_attribute("#live", "data-last-seq") or 0) >= last
    wait_until(caught_up, 15, 0.1, "dashboard caught up with the database")
    rows = stack.db_rows(sid)
    actions = [p for _, t, p in rows if t == "action"]
    episode_rows = [p for _, t, p in rows if t == "episode"]
    trust_rows = [p for _, t, p in rows if t == "trust"]
    assert dash.locator("#decisions tr").count() == min(len(actions), 300)
    followed = sum(1 for a in actions if a["source"] == "advice" and not a["rejected"])
    assert dash.locator("#decisions tr[data-reason='followed']").count() == followed > 0
    assert int(dash.get_attribute("#returns-plot svg", "data-points") or -1) == \
        len({e["episode"] for e in episode_rows}) > n_advice
    assert trust_rows, "the learner sends its trust table after each episode"
    assert int(dash.get_attribute("#trust-map svg", "data-episodes") or -1) == \
        min(len({t["episode"] for t in trust_rows}), 40)
    assert dash.locator("#live-decision").inner_text().strip() not in {"", "\u2013"}
    # Correctness of each advice as the protocol defines it (colour prior: partly wrong boxes).
    def is_wrong(request_id: str, name: str) -> bool:
        weight, _, where = str(tablet.where[request_id]).partition("/")
        box = detail["correct_box"].get(weight)
        if name.startswith("GO-TO-BOX-"):
            return name != f"GO-TO-BOX-{box}"
        return name == "DROP" and where != f"AT-BOX-{box}"  # into the wrong box
    wrong = sum(1 for r, _, n in tablet.taps if is_wrong(r, n))
    assert 0 < wrong < len(tablet.taps)
    assert dash.locator("#decisions .verdict-wrong").count() == wrong
    assert dash.locator("#decisions .verdict-correct").count() == len(tablet.taps) - wrong, \
        [r.inner_text() for r in dash.locator("#decisions tr").all()]
    for size in (TABLET_SIZE, DESKTOP_SIZE):
        screenshot(dash, "dashboard", size)
    dash.set_viewport_size(DESKTOP_SIZE)

    # Export buttons: the whole log as CSV and as JSON lines.
    n_rows = len(stack.db_rows(sid))
    for fmt in ("csv", "jsonl"):
        with dash.expect_download() as info:
            row.locator(f"button[data-export='{fmt}']").click()
        download = info.value
        assert download.suggested_filename == f"lunaa-{sid}.{fmt}"
        text = Path(download.path()).read_text()
        lines = [line for line in text.splitlines() if line.strip()]
        if fmt == "jsonl":
            assert [json.loads(line)["seq"] for line in lines] == list(range(1, n_rows + 1))
        else:
            assert len(list(csv.DictReader(io.StringIO(text)))) == n_rows

    # The database holds every event: consecutive seqs, each tap as an advice with both clocks.
    assert [s for s, _, _ in rows] == list(range(1, len(rows) + 1))
    assert {t for _, t, _ in rows} >= RECORDED_TOPICS
    advice = [p for _, t, p in rows if t == "advice"]
    assert [(a["request_id"], a["action"]) for a in advice] == \
        [(r, a) for r, a, _ in tablet.taps]
    # Every step that asked was answered by a tap (after the resume the learner re-asks the
    # step with a new request, which supersedes the one shown before the pause).
    asked = {p["request_id"]: (p["episode"], p["step"]) for _, t, p in rows
             if t == "advice_request"}
    assert {r for r, _, _ in tablet.taps} <= set(asked)
    assert set(asked.values()) == {asked[r] for r, _, _ in tablet.taps}
    for a in advice:
        assert a["advisor"] == "tablet"
        assert 0 < a["response_time_ms"] < 60_000
        # Page clock: shown <= sent; the server's receipt follows (same host, ms tolerance).
        assert a["options_shown_at_ms"] <= a["client_sent_at_ms"] <= \
            a["server_received_at_ms"] + 50
        assert a["client_sent_at_ms"] - a["options_shown_at_ms"] >= a["response_time_ms"] - 50
    answered = {a["request_id"] for a in actions if a.get("request_id")}
    assert {r for r, _, _ in tablet.taps} <= answered
    assert len(stack.events(sid)) == len(rows)
    assert not dash_errors and not tab_errors, dash_errors + tab_errors
    tab_ctx.close()
    dash_ctx.close()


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
                                   if t == "action" and p["rejected"]], 10, 0.1, "rejection row")
    last = rejected[-1]
    rid, action, name = tablet.taps[-1]
    assert last["request_id"] == rid and last["advised_action"] == action
    assert "did not follow your advice" in text
    assert name.startswith(("GO-TO-", "GRASP", "DROP"))
    assert f"\u201c{tablet.labels[rid]}\u201d" in " ".join(text.split())  # what was tapped
    for size in (TABLET_SIZE, DESKTOP_SIZE):
        screenshot(tab, "tablet-rejection", size)
    # Ex.2 shows the outcome after each episode (Ex.1A never does, see above).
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
                                if t == "advice" and p["request_id"] == rid2], 15, 0.1,
                       "the advice tapped offline recorded")
    assert len(given) == 1, "sent exactly once"
    assert given[0]["action"] == tablet.taps[-1][1]
    # Response time is the participant's (options shown -> tap), not the time spent offline.
    assert given[0]["response_time_ms"] < given[0]["client_sent_at_ms"] - \
        given[0]["options_shown_at_ms"] - offline_ms * 0.5
    wait_until(lambda: tablet.phase() in {"acked", "waiting", "choosing"}, 10, 0.05,
               "the page settled after resending")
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


@pytest.mark.parametrize("protocol", ["ex1a", "ex2"])
def test_dashboard_judges_advice_like_the_sorting_env(stack: Stack, browser: Any,
                                                      protocol: str) -> None:
    """The page's rule for correct advice agrees with SortingEnv.optimal_action in every state."""
    from services.robot_sim.sorting import SortingEnv

    detail = protocol_detail(stack, protocol)
    env = SortingEnv(n_boxes=len(detail["boxes"]), correct_box=detail["correct_box"])
    page = browser.new_page()
    page.goto(f"{stack.base}/")
    judged = page.evaluate(
        "async ([names, box]) => { const m = await import('/static/live.js');"
        " return names.map((n) => m.sortingOptimal(n, box)); }",
        [list(env.state_names), detail["correct_box"]])
    for s, right in zip(env.state_names, judged, strict=True):
        assert right == [env.action_names[env.optimal_action(env.state_by_name(s))]], s
    reasons = page.evaluate(
        "async () => { const m = await import('/static/live.js'); return ["
        "m.decisionReason({source: 'advice', rejected: false}).key,"
        "m.decisionReason({source: 'policy', rejected: true}).key,"
        "m.decisionReason({source: 'advice_module', rejected: false}).key,"
        "m.decisionReason({source: 'policy', rejected: false, advice_timed_out: true}).text]; }")
    assert reasons == ["followed", "rejected", "advice_module", "own policy (advice timed out)"]
    page.close()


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
                        if t == "action" and p.get("request_id") == rid], 15, 0.1,
               "the learner acting on advice given after the restart")
    assert tab.locator("#notice[data-kind='error']").count() == 0
    stack.api("POST", f"/api/sessions/{sid}/stop")
    tab.wait_for_function(f"{PHASE} === 'over'", timeout=15_000)
    assert [e for e in errors if "WebSocket connection to" not in e] == [], errors
    ctx.close()
