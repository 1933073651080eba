"""Experimenter dashboard in Chromium: a whole Ex.1A session live, exports, advice verdicts."""

from __future__ import annotations

import csv
import io
import json
import re
import time
from pathlib import Path
from typing import Any

import pytest

from services.common.polling import wait_until

from .conftest import (
    DESKTOP_SIZE,
    TABLET_SIZE,
    TOKEN,
    LinkProxy,
    Stack,
    axe_violations,
    page_errors,
    screenshot,
)
from .participant import PHASE, Tablet, colour_prior, human, protocol_detail

pytestmark = [pytest.mark.browser, pytest.mark.integration, pytest.mark.slow]
RECORDED_TOPICS = {"control", "state", "advice_request", "advice", "action", "transition",
                   "episode", "trust"}


def open_dashboard(browser: Any, stack: Stack) -> tuple[Any, Any, list[str]]:
    """A desktop browser context and the dashboard page, logged in by the URL's token; its
    page errors."""
    ctx = browser.new_context(viewport=DESKTOP_SIZE)
    dash = ctx.new_page()
    errors = page_errors(dash)
    dash.goto(f"{stack.base}/#token={TOKEN}")
    return ctx, dash, errors


def pause_and_resume(dash: Any, row: Any, tab: Any) -> None:
    """Experimenter pauses: the tablet says so and takes no tap; resume gives the options back."""
    row.locator("button[data-command='pause']").click()
    tab.wait_for_selector("body[data-status='paused']", timeout=10_000)
    assert "paused" in tab.inner_text("#prompt").lower()
    assert tab.locator("#options button.option:enabled").count() == 0
    row.locator("button[data-command='resume']").click()
    tab.wait_for_selector("body[data-status='running']", timeout=10_000)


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
    # the select cuts the title at its width: under it, the chosen protocol's in full
    assert dash.inner_text("#protocol-title") == (
        "Ex.1A: sort the blue and orange objects (no feedback)"
    ) == dash.get_attribute("#session-protocol", "title")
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

    # The experimenter starts it, with a double click: the button is disabled while its
    # request is in flight, and the server lets one start through (one `start` control).
    row.locator("button[data-command='start']").dblclick()
    tablet = Tablet(tab, stack, sid)
    said: list[str] = []  # the options' words where a box was among them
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
        # The dashboard's options are the tablet's words: the protocol's box labels.
        words = ", ".join(" ".join(b.inner_text().split())
                          for b in tab.locator("#options button.option").all())
        dash.wait_for_function("(w) => document.getElementById('live-options').textContent "
                               "=== w", arg=words, timeout=10_000)
        if any(n.startswith("GO-TO-BOX-") for n in names):
            said.append(words)
        tablet.tap(rid, human(st.get("state_name"), names, prior_box=prior.get(st["episode"])))
        if len(tablet.taps) == 3:  # live, not afterwards: decisions appear while playing
            wait_until(lambda: dash.locator("#decisions tr").count() >= 2, 10, interval=0.05,
                       what="decisions on the dashboard during the session")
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
    wait_until(caught_up, 15, interval=0.1, what="dashboard caught up with the database")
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
    # Boxes by the protocol's labels, on the tablet and in the dashboard's words alike.
    boxes = [f"Go to the {b['label']} box" for b in detail["boxes"]]
    assert said and all(any(b in w for b in boxes) for w in said), said
    log = dash.inner_text("#decisions")
    assert "Go to box" not in log and any(b in log for b in boxes), log[:500]
    # States too name their boxes by the labels ("HIGH/AT-BOX-1" was shown).
    at_boxes = {f"at the {b['label']} box" for b in detail["boxes"]}
    assert "BOX-" not in log and any(b in log for b in at_boxes), log[:500]
    # Heat-map rows carry the task's state names (sent by the server), every one of them.
    labels = dash.eval_on_selector_all("#trust-map svg text", "ts => ts.map((t) => t.textContent)")
    assert len(labels) == int(dash.get_attribute("#trust-map svg", "data-states") or -1)
    assert all(re.fullmatch(r"(EMPTY|HIGH|LOW), at (home|object|the (blue|orange) box)", t)
               for t in labels), labels
    # Episodes are shown from 1, as the tablet's "Object 1": the oldest decision row is 1/1.
    assert dash.locator("#decisions tr").last.locator("td").first.inner_text() == "1/1"
    last_episode = max(a["episode"] for a in actions)
    assert dash.locator("#decisions tr").first.locator("td").first.inner_text() \
        .startswith(f"{last_episode + 1}/")
    # The robot-alone run: the last advice was cleared, not left on screen.
    assert dash.get_attribute("#live-advice", "data-phase") == "alone"
    assert "acts alone" in dash.inner_text("#live-advice")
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

    # --record-camera kept what the participant saw: the session view steps through it.
    cams = [(s, p) for s, t, p in rows if t == "camera"]
    images = stack.db_images(sid)  # the images as BLOBs, the payloads their headers
    assert cams and all(images[seq] and "data_b64" not in p for seq, p in cams)
    dash.click("#frames-load")
    dash.wait_for_selector(f"#frames[data-count='{len(cams)}']")
    dash.wait_for_selector(f"#frames-image[data-seq='{cams[0][0]}']")
    dash.click("#frames-next")
    dash.wait_for_selector(f"#frames-image[data-seq='{cams[1][0]}']")
    dash.wait_for_function("document.getElementById('frames-image').naturalWidth > 0")
    shown_bytes = dash.evaluate("async () => (await (await fetch("
                                "document.getElementById('frames-image').src)).blob()).size")
    assert shown_bytes == len(images[cams[1][0]] or b"")  # the stored image
    episode, step = int(cams[1][1]["episode"]), int(cams[1][1]["step"])
    assert f"episode {episode + 1}, step {step + 1}" in dash.inner_text("#frames-where")
    dash.fill("#frames-slider", str(len(cams) - 1))
    dash.wait_for_selector(f"#frames-image[data-seq='{cams[-1][0]}']")
    assert dash.locator("#frames-next").is_disabled()

    # Export buttons: the log as CSV without face data (the default), and as JSON lines with
    # it once the "Exports include face data" box is ticked.
    logged = stack.db_rows(sid)
    n_rows, no_face = len(logged), [s for s, t, _ in logged if t != "face_aus"]
    for fmt in ("csv", "jsonl"):
        if fmt == "jsonl":
            dash.check("#export-with-face")
        with dash.expect_download() as info:
            row.locator(f"button[data-export='{fmt}']").click()
        download = info.value
        assert download.suggested_filename == f"lunaa-{sid}.{fmt}"
        text = Path(download.path()).read_text()
        lines = [line for line in text.splitlines() if line.strip()]
        if fmt == "jsonl":
            assert [json.loads(line)["seq"] for line in lines] == list(range(1, n_rows + 1))
        else:
            table = list(csv.DictReader(io.StringIO(text)))
            assert [int(t["seq"]) for t in table] == no_face

    # The database holds every event: consecutive seqs, each tap as an advice with both clocks.
    assert [s for s, _, _ in rows] == list(range(1, len(rows) + 1))
    assert {t for _, t, _ in rows} >= RECORDED_TOPICS
    assert [p["command"] for _, t, p in rows if t == "control"].count("start") == 1
    advice = [p for _, t, p in rows if t == "advice"]
    assert [(a["request_id"], a["action"]) for a in advice] == \
        [(r, a) for r, a, _ in tablet.taps]
    # Every step that asked was answered by a tap (after the resume the learner asks the
    # pending request again, under its own id: the robot sends no state again).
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


def test_decision_reasons_and_numbering_in_the_page(stack: Stack, browser: Any) -> None:
    """The page's wording of the learner's reasons; episodes shown from 1 like the tablet."""
    page = browser.new_page()
    page.goto(f"{stack.base}/")
    reasons = page.evaluate(
        "async () => { const m = await import('/static/dashboard/live.js'); return ["
        "m.decisionReason({source: 'advice', rejected: false}).key,"
        "m.decisionReason({source: 'policy', rejected: true}).key,"
        "m.decisionReason({source: 'advice_module', rejected: false}).key,"
        "m.decisionReason({source: 'policy', rejected: false, advice_timed_out: true}).text,"
        "m.shown(0), m.shown(11), m.shown(undefined)]; }")
    assert reasons == ["followed", "rejected", "advice_module", "own policy (advice timed out)",
                       1, 12, "\u2013"]
    page.close()


def test_the_sessions_table_lists_the_newest_first(stack: Stack, browser: Any) -> None:
    older = stack.new_session("P-order-1", "ex1a")
    newer = stack.new_session("P-order-2", "ex1a")
    ctx, dash, errors = open_dashboard(browser, stack)
    dash.locator(f"#sessions tr[data-session-id='{newer['id']}']").wait_for()
    ids = dash.eval_on_selector_all("#sessions tr", "rs => rs.map((r) => r.dataset.sessionId)")
    assert ids.index(newer["id"]) < ids.index(older["id"]), ids
    listed = [s["id"] for s in stack.api("GET", "/api/sessions")]
    assert ids == listed[::-1]  # every session, newest first
    assert not errors, errors
    ctx.close()


def test_stop_asks_first_and_a_new_tab_watches_the_running_session(stack: Stack,
                                                                    browser: Any) -> None:
    s = stack.new_session("P-stop", "ex1a")
    ctx, dash, errors = open_dashboard(browser, stack)
    row = dash.locator(f"#sessions tr[data-session-id='{s['id']}']")
    stop = row.locator("button[data-command='stop']")
    dash.once("dialog", lambda d: d.dismiss())
    stop.click()
    other = stack.new_session("P-stop-2", "ex1a")  # a later refresh would show a stop by now
    dash.locator(f"#sessions tr[data-session-id='{other['id']}']").wait_for()
    assert stack.api("GET", f"/api/sessions/{s['id']}")["status"] == "created"
    dash.once("dialog", lambda d: d.accept())
    stop.click()
    row.locator(".status[data-status='stopped']").wait_for(timeout=10_000)
    assert row.locator("button[data-command]").count() == 0  # the server's commands: none

    # A session running while a dashboard is opened in a new tab: that tab watches it.
    stack.api("POST", f"/api/sessions/{other['id']}/start")
    tab = ctx.new_page()
    tab.goto(f"{stack.base}/#token={TOKEN}")
    tab.wait_for_selector("#live:not([hidden])")
    assert tab.inner_text("#live-title").strip() == other["id"]
    tab.wait_for_selector("#conn[data-state='online']")
    # The learner waits for advice (Ex.1A has no timeout): the server's state names label the
    # whole heat map's rows once a trust table comes; here at least the state shown is named.
    tab.wait_for_function("document.getElementById('live-state').textContent.includes(', at ')")
    # The robot's picture of that state was sent before the tab opened: it is shown at once.
    tab.wait_for_selector("#live-camera:not([hidden])")
    assert tab.inner_text("#live-where").startswith("Episode 1, step 1")
    stack.api("POST", f"/api/sessions/{other['id']}/stop")
    tab.wait_for_selector("#live-status[data-status='stopped']")
    # A failed action shows its error; the next success clears it (no old error stays).
    dash.fill("#participant-code", "P-stop")  # taken
    dash.click("#participant-form button[type=submit]")
    dash.wait_for_selector("#participant-error:text('exists')")
    dash.fill("#participant-code", "P stop 3")  # the browser refuses it and says why
    dash.click("#participant-form button[type=submit]")
    why = dash.eval_on_selector("#participant-code", "e => e.validationMessage")
    assert "letters, digits, - and _" in why, why
    dash.fill("#participant-code", "P-stop-3")
    dash.click("#participant-form button[type=submit]")
    dash.wait_for_function("document.getElementById('participant-error').textContent === ''")
    assert not [e for e in errors if "409" not in e], errors  # the taken code's 409 is logged
    ctx.close()


def test_simulated_participants_are_marked(stack: Stack, browser: Any) -> None:
    """`lunaa simulate`'s participants (kind simulated) carry a badge; people do not."""
    sim = stack.api("POST", "/api/participants", {"code": "P-sim-mark", "kind": "simulated"})
    sim_session = stack.api("POST", "/api/sessions", {"participant_id": sim["id"],
                                                      "protocol": "ex1a"})
    real_session = stack.new_session("P-real-mark", "ex1a")
    ctx, dash, errors = open_dashboard(browser, stack)
    sim_row = dash.locator(f"#sessions tr[data-session-id='{sim_session['id']}']")
    real_row = dash.locator(f"#sessions tr[data-session-id='{real_session['id']}']")
    sim_row.wait_for()
    real_row.wait_for()
    assert sim_row.get_attribute("data-participant-kind") == "simulated"
    assert sim_row.locator(".badge-simulated").inner_text() == "simulated"
    assert real_row.locator(".badge-simulated").count() == 0
    people = dash.locator(f"#participants tr[data-participant-id='{sim['id']}']")
    assert people.locator(".badge-simulated").count() == 1
    sim_row.locator("button.watch").click()
    dash.wait_for_selector("#live-kind .badge-simulated")
    real_row.locator("button.watch").click()
    dash.wait_for_function("!document.querySelector('#live-kind .badge-simulated')")
    assert not errors, errors
    ctx.close()


def test_stations_listed_picked_and_named_on_the_tablet(stack: Stack, browser: Any) -> None:
    """Two booths (real robot_sim processes with --station): the dashboard lists them, the new
    session takes a free one, a busy one cannot be picked, and the tablet names its station."""
    import sys

    booths = [stack._spawn(f"robot-{b}", [
        sys.executable, "-m", "services.cli", "service", "robot_sim", "--mode", "client",
        "--connect", stack.endpoint, "--sim", "logic", "--station", b],
        {"LUNAA__ROBOT_SIM__ACTION_PACE_S": "0"}) for b in ("booth-a", "booth-b")]
    ctx = browser.new_context(viewport=DESKTOP_SIZE)
    session: dict[str, Any] = {}
    try:
        wait_until(lambda: sum(s["ready"] for s in stack.api("GET", "/api/stations")) == 2, 40,
                   "both booths")
        stack.api("POST", "/api/participants", {"code": "P-booth"})
        dash = ctx.new_page()
        errors = page_errors(dash)
        dash.goto(f"{stack.base}/#token={TOKEN}")
        dash.locator("#stations tr[data-station='booth-b']").wait_for()
        assert dash.locator("#session-station-label").is_visible()
        dash.select_option("#session-participant", label="P-booth")
        dash.select_option("#session-protocol", "ex1a")
        dash.select_option("#session-station", "booth-a")
        dash.click("#session-form button[type='submit']")
        row = dash.locator("#sessions tr", has_text="booth-a")
        row.wait_for()
        session = next(s for s in stack.api("GET", "/api/sessions") if s["station"] == "booth-a")
        row.locator("button[data-command='start']").click()
        dash.locator("#stations tr[data-station='booth-a'][data-busy='true']").wait_for()
        busy = dash.locator("#session-station option[value='booth-a']")
        assert busy.is_disabled() and "busy" in busy.inner_text()
        assert dash.locator("#session-station").input_value() == "booth-b"  # the free one
        screenshot(dash, "dashboard-stations", DESKTOP_SIZE)
        tab = ctx.new_page()
        tab.set_viewport_size(TABLET_SIZE)
        tab.goto(session["tablet_url"])
        tab.wait_for_function("document.getElementById('station').textContent === "
                              "'Station booth-a'")
        assert tab.locator("#station").is_visible()
        screenshot(tab, "tablet-station", TABLET_SIZE)
        assert not errors, errors
    finally:
        ctx.close()
        if session:
            stack.api("POST", f"/api/sessions/{session['id']}/stop")
        for p in booths:
            p.stop()
            stack.procs.remove(p)
        wait_until(lambda: stack.api("GET", "/api/stations") == [], 20, "the booths to go")


def test_a_dead_learner_is_shown_and_a_resume_hands_the_session_over(stack: Stack,
                                                                     browser: Any) -> None:
    """A second learner (named to sort first, so the start picks it) serves a session at a
    booth and is SIGKILLed: the dashboard says so, and pause + resume give the session to the
    stack's learner."""
    import sys

    mine = "-learner-under-test"  # '-' sorts before any host name: the least-loaded tie-break
    robot = stack._spawn("robot-booth-c", [
        sys.executable, "-m", "services.cli", "service", "robot_sim", "--mode", "client",
        "--connect", stack.endpoint, "--sim", "logic", "--station", "booth-c"],
        {"LUNAA__ROBOT_SIM__ACTION_PACE_S": "0"})
    learner = stack._spawn("learner-under-test", [
        sys.executable, "-m", "services.cli", "service", "learner", "--mode", "client",
        "--connect", stack.endpoint], {"LUNAA__INSTANCE": mine})
    ctx, dash, errors = open_dashboard(browser, stack)
    sid = ""
    try:
        wait_until(lambda: mine in [x["instance"] for x in stack.api("GET", "/api/learners")]
                   and any(s["ready"] for s in stack.api("GET", "/api/stations")), 40,
                   "the booth and the second learner")
        p = stack.api("POST", "/api/participants", {"code": "P-learner-gone"})
        sid = stack.api("POST", "/api/sessions", {"participant_id": p["id"], "protocol": "ex1a",
                                                  "station": "booth-c"})["id"]
        assert stack.api("POST", f"/api/sessions/{sid}/start")["learner"] == mine
        row = dash.locator(f"#sessions tr[data-session-id='{sid}']")
        row.wait_for()
        assert row.locator(".learner-gone").count() == 0
        assert learner.proc is not None
        learner.proc.kill()
        learner.proc.wait(10)
        row.locator(".learner-gone", has_text="pause, then resume").wait_for()
        screenshot(dash, "dashboard-learner-gone", DESKTOP_SIZE)
        row.locator("button[data-command='pause']").click()
        row.locator(".learner-gone", has_text="learner gone: resume").wait_for()
        row.locator("button[data-command='resume']").click()
        dash.wait_for_function(f"!document.querySelector(\"tr[data-session-id='{sid}'] "
                               ".learner-gone\")")
        after = stack.api("GET", f"/api/sessions/{sid}")
        assert after["status"] == "running" and after["learner"] not in (mine, None)
        assert not errors, errors
    finally:
        ctx.close()
        if sid:
            stack.api("POST", f"/api/sessions/{sid}/stop")
        for p in (robot, learner):
            p.stop()
            stack.procs.remove(p)
        wait_until(lambda: stack.api("GET", "/api/stations") == [], 20, "the booth to go")


#: In the page: the live picture's drawn part (pixels off the schematic's grey 235) as shares of
#: the picture's width and height, and the picture's shown width as a share of its column's.
PICTURE_FILL = """() => {
  const img = document.getElementById('live-camera');
  const c = document.createElement('canvas');
  c.width = img.naturalWidth; c.height = img.naturalHeight;
  const g = c.getContext('2d');
  g.drawImage(img, 0, 0);
  const d = g.getImageData(0, 0, c.width, c.height).data;
  let top = c.height, bottom = -1, left = c.width, right = -1;
  for (let y = 0; y < c.height; y += 1) for (let x = 0; x < c.width; x += 1) {
    const i = 4 * (y * c.width + x);
    if (Math.max(Math.abs(d[i] - 235), Math.abs(d[i + 1] - 235), Math.abs(d[i + 2] - 235)) > 24) {
      top = Math.min(top, y); bottom = Math.max(bottom, y);
      left = Math.min(left, x); right = Math.max(right, x);
    }
  }
  return [(bottom - top) / c.height, (right - left) / c.width,
          img.getBoundingClientRect().width / img.parentElement.getBoundingClientRect().width];
}"""


def test_live_picture_fills_its_area_and_is_the_current_one(stack: Stack, browser: Any) -> None:
    """The logic sim's schematic fills the live view's picture area as the pybullet picture
    does (it sat small at the top once the gripper and the object were at a box), and the
    picture shown is that of the step shown."""
    s = stack.new_session("P-picture", "ex1a")
    ctx, dash, errors = open_dashboard(browser, stack)
    tab_ctx = browser.new_context(viewport=TABLET_SIZE, has_touch=True)
    tab = tab_ctx.new_page()
    tab.goto(s["tablet_url"])
    tab.wait_for_selector("#conn[data-state='online']")
    stack.api("POST", f"/api/sessions/{s['id']}/start")
    tablet = Tablet(tab, stack, s["id"])
    for _ in range(3):  # to the object, grasp, to a box: gripper and object at the box
        rid = tablet.wait_choosing()
        names = tablet.names()
        tablet.tap(rid, next(n for n in ("GO-TO-OBJECT", "GRASP", "GO-TO-BOX-1") if n in names))
    tablet.wait_choosing()
    dash.wait_for_selector("#live-camera[data-step='3']:not([hidden])")
    dash.wait_for_function("document.getElementById('live-camera').complete")
    assert dash.inner_text("#live-where").startswith("Episode 1, step 4")
    assert dash.inner_text("#live-state").endswith(", at the blue box")  # ex1a's box 1
    tall, wide, column = dash.evaluate(PICTURE_FILL)
    assert tall > 0.8 and wide > 0.8, (tall, wide)
    assert column > 0.95, column
    # WCAG 2 A/AA (axe-core) on the dashboard as the experimenter has it during a session
    assert axe_violations(dash) == []
    screenshot(dash, "dashboard-live", DESKTOP_SIZE)
    screenshot(tab, "tablet-ex1a-logic", TABLET_SIZE)
    stack.api("POST", f"/api/sessions/{s['id']}/stop")
    assert not errors, errors
    tab_ctx.close()
    ctx.close()


def test_the_sessions_row_follows_the_live_status_at_once(stack: Stack, browser: Any) -> None:
    """A status the live socket hears (a start or stop from elsewhere, a session finishing)
    updates the session's row and its buttons at once. The page's clock is paused, so its
    3-s poll never runs: without the live socket's word the row kept the old status. (The
    start comes while the socket's replay may still be read: that replay once sent the row's
    status from before its events, and the page stayed "created".)"""
    s = stack.new_session("P-row", "ex1a")
    ctx = browser.new_context(viewport=DESKTOP_SIZE)
    dash = ctx.new_page()
    errors = page_errors(dash)
    dash.clock.install()
    dash.goto(f"{stack.base}/#token={TOKEN}")
    row = dash.locator(f"#sessions tr[data-session-id='{s['id']}']")
    row.locator("button.watch").click()
    dash.wait_for_selector("#conn[data-state='online']")
    # Python's clock takes seconds; from here on no timer of the page fires
    dash.clock.pause_at(dash.evaluate("Date.now()") / 1000 + 1)
    assert row.locator(".status").inner_text() == "created"
    # The session id reads as one word (it broke after "s-"), and the picture's place is kept
    # before the first picture (the facts under it jumped down when it came).
    assert "1\u20132" not in dash.inner_text("#returns-plot")  # no episode yet: no range
    # (on the locator, found again at the call: a refresh in flight may redraw the row)
    lines = row.locator("button.watch").evaluate(
        "(b) => { const r = document.createRange(); r.selectNodeContents(b); "
        "return r.getClientRects().length; }")
    assert lines == 1, lines
    # The tablet link in full (the table shows the join code), with a word that a tablet
    # cannot open this machine's loopback address.
    assert dash.inner_text("#live-tablet") == s["tablet_url"]
    # and no link to it: a click would make this browser the session's tablet
    assert dash.locator("a[href*='/tablet/']").count() == 0
    assert row.locator(".join-code").inner_text() == s["join_code"]
    assert s["tablet_url"].startswith("http://127.0.0.1:")
    assert dash.locator("#live-tablet-note").is_visible()
    before = dash.locator("#live-camera-placeholder").bounding_box()
    stack.api("POST", f"/api/sessions/{s['id']}/start")
    row.locator(".status[data-status='running']").wait_for(timeout=10_000)
    row.locator("button[data-command='pause']").wait_for()
    assert dash.get_attribute("#live-status", "data-status") == "running"
    dash.wait_for_selector("#live-camera:not([hidden])")
    dash.wait_for_function("document.getElementById('live-camera').complete")
    after = dash.locator("#live-camera").bounding_box()
    assert before and after and abs(before["height"] - after["height"]) <= 2, (before, after)
    stack.api("POST", f"/api/sessions/{s['id']}/stop")
    row.locator(".status[data-status='stopped']").wait_for(timeout=10_000)
    assert row.locator("button[data-command]").count() == 0
    assert dash.get_attribute("#live-status", "data-status") == "stopped"
    assert dash.inner_text("#live-tablet") == "\u2013"  # an ended session's link works no more
    assert not errors, errors
    ctx.close()


def test_a_killed_server_is_explained_and_the_hold_is_listed(stack: Stack, browser: Any) -> None:
    """SIGKILL the study server while the dashboard watches a running session: the banner says
    that the services hold the session until the server is back; once it is, the session's view
    lists the hold both services recorded ("held HH:MM:SS-HH:MM:SS: no recorder was alive")."""
    s = stack.new_session("P-server-lost", "ex1a")
    sid = s["id"]
    stack.api("POST", f"/api/sessions/{sid}/start")
    ctx, dash, errors = open_dashboard(browser, stack)
    try:
        dash.locator(f"#sessions tr[data-session-id='{sid}'] button.watch").click()
        dash.wait_for_selector("#conn[data-state='online']")
        dash.wait_for_selector("#live-status[data-status='running']")
        dash.wait_for_function("document.getElementById('live-state').textContent"
                               ".includes(', at ')")
        assert dash.locator("#live-server-lost").is_hidden()
        stack.kill_server()
        dash.wait_for_selector("#live-server-lost:not([hidden])", timeout=15_000)
        assert "hold this session" in dash.inner_text("#live-server-lost")
        screenshot(dash, "dashboard-server-lost", DESKTOP_SIZE)
        stack.start_server()
        dash.wait_for_selector("#conn[data-state='online']", timeout=30_000)
        hold = dash.locator("#live-holds li[data-reason='no_recorder']")
        hold.filter(has_text="learner, robot_sim").wait_for(timeout=30_000)
        assert dash.locator("#live-server-lost").is_hidden()
        text = hold.inner_text()
        assert text.startswith("held ") and "no recorder was alive" in text, text
        rows = [p for _, t, p in stack.db_rows(sid) if t == "hold"]
        assert {p["service"] for p in rows} == {"learner", "robot_sim"}, rows
        screenshot(dash, "dashboard-held", DESKTOP_SIZE)
        # A new tab (the session frame carries every hold) shows the same line.
        tab = ctx.new_page()
        tab.goto(f"{stack.base}/#token={TOKEN}")
        tab.locator(f"#sessions tr[data-session-id='{sid}'] button.watch").click()
        tab.locator("#live-holds li[data-reason='no_recorder']").wait_for(timeout=15_000)
        assert tab.locator("#live-holds li").inner_text() == text
        assert not [e for e in errors if "WebSocket connection to" not in e
                    and "Failed to load resource" not in e and "Failed to fetch" not in e], errors
    finally:
        ctx.close()
        stack.api("POST", f"/api/sessions/{sid}/stop")


def test_move_tablet_says_what_it_did_and_the_waiting_tablet_takes_over(
        stack: Stack, browser: Any) -> None:
    """A second tablet opens a session held by a first one; the experimenter presses "Move
    tablet": the dashboard says what that did (it said nothing), the first tablet is told to
    put itself away and the second one takes the session."""
    s = stack.new_session("P-move", "ex1a")
    ctx, dash, errors = open_dashboard(browser, stack)
    tablets = []
    for n in range(2):  # two devices: each context has its own stored device id
        t_ctx = browser.new_context(viewport=TABLET_SIZE, has_touch=True)
        page = t_ctx.new_page()
        page.goto(s["tablet_url"])
        if n == 0:  # the first holds the session before the second comes
            page.wait_for_selector("#conn[data-state='online']")
        tablets.append((t_ctx, page))
    (first_ctx, first), (second_ctx, second) = tablets
    second.wait_for_function("document.getElementById('prompt').textContent"
                             ".includes('open on another tablet')")
    row = dash.locator(f"#sessions tr[data-session-id='{s['id']}']")
    row.locator("button[data-move-tablet]").click()
    dash.wait_for_selector("#sessions-note:has-text('the next device that opens')")
    first.wait_for_selector("#conn[data-state='dead']")
    assert "moved to another tablet" in first.inner_text("#prompt")
    second.wait_for_selector("#conn[data-state='online']", timeout=30_000)  # its next retry
    second.wait_for_function("document.getElementById('prompt').textContent"
                             ".includes('Waiting for the experimenter')")
    stack.api("POST", f"/api/sessions/{s['id']}/stop")
    assert not errors, errors
    for c in (first_ctx, second_ctx, ctx):
        c.close()


def test_a_lost_server_is_said_in_words_and_cleared_when_it_is_back(
        stack: Stack, browser: Any, proxy: LinkProxy) -> None:
    """The link to the server drops (a relay cut, as Wi-Fi going away): the sessions panel says
    the server cannot be reached (it said "Refresh failed: Failed to fetch"), and the next
    refresh that works clears it (it stayed up to 10 s more). The page's clock is driven by
    the test, so each poll runs when the test says."""
    ctx = browser.new_context(viewport=DESKTOP_SIZE)
    dash = ctx.new_page()
    dash.clock.install()
    dash.goto(f"http://127.0.0.1:{proxy.port}/#token={TOKEN}")
    dash.wait_for_selector("#app:not([hidden])")
    dash.clock.pause_at(dash.evaluate("Date.now()") / 1000 + 1)  # seconds, in Python
    proxy.cut()
    dash.clock.run_for(3000)  # one poll, through the cut link
    dash.wait_for_selector("#sessions-error:has-text('cannot be reached')")
    assert "Failed to fetch" not in dash.inner_text("#sessions-error")
    proxy.restore()
    dash.clock.run_for(3000)  # the next poll gets through
    dash.wait_for_function("document.getElementById('sessions-error').textContent === ''")
    ctx.close()
