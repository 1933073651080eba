"""Participant tablet in Chromium: rejection, feedback, link drops, server restart, no controls."""

from __future__ import annotations

import json
import re
import time
from collections.abc import Iterator
from typing import Any

import pytest

from services.common.polling import wait_until

from .conftest import (
    DESKTOP_SIZE,
    TABLET_SIZE,
    LinkProxy,
    Stack,
    axe_violations,
    screenshot,
)
from .participant import PHASE, Tablet, colour_prior, human, open_tablet, protocol_detail

pytestmark = [pytest.mark.browser, pytest.mark.integration, pytest.mark.slow]


def _action_frame(frames: list[str], request_id: str) -> dict[str, Any] | None:
    """The ``action`` frame the tablet received for ``request_id``, if any yet."""
    for f in reversed(frames):
        if '"action"' in f:
            frame = json.loads(f)
            if frame.get("type") == "action" and frame.get("request_id") == request_id:
                return frame  # type: ignore[no-any-return]
    return None


def test_ex2_rejected_advice_is_shown_on_the_tablet(stack: Stack, browser: Any) -> None:
    session = stack.new_session("P-ex2", "ex2", seed=1)
    sid = session["id"]
    frames: list[str] = []
    ctx, tab, errors = open_tablet(browser, session["tablet_url"], frames)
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
        # The decision on this advice: its `action` frame comes from the recorder's commit,
        # which gathers up to 50 ms, so it may come after the next request (which goes to the
        # tablet live); the page then shows its notice above that next question.
        decided = _action_frame(frames, rid)
        deadline = time.monotonic() + 30
        while decided is None:
            assert time.monotonic() < deadline, f"no action frame for {rid}"
            tab.wait_for_timeout(20)  # Playwright hands over the socket's frames in its calls
            decided = _action_frame(frames, rid)
        if decided["rejected"] and decided.get("advised_action") != decided["action"]:
            notice.wait_for(state="visible", timeout=5_000)
            break
        tablet.wait_choosing()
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
    # The tablet receives only what it shows: none of the learner's numbers, in any frame.
    def keys(x: Any) -> set[str]:
        if isinstance(x, dict):
            return set(x) | {k for v in x.values() for k in keys(v)}
        return {k for v in x for k in keys(v)} if isinstance(x, list) else set()
    received = [json.loads(f) for f in frames]
    assert {"action", "episode", "advice_request"} <= {f.get("type") for f in received}
    assert not {"t_h", "t_q", "p_reject", "beta", "b_i"} & keys(received)
    stack.api("POST", f"/api/sessions/{sid}/stop")
    assert not errors, errors
    ctx.close()


def test_tablet_keeps_pending_advice_across_a_network_drop(
        stack: Stack, browser: Any, proxy: LinkProxy) -> None:
    session = stack.new_session("P-drop", "ex1a", seed=5)
    sid = session["id"]
    ctx, tab, errors = open_tablet(browser, f"http://127.0.0.1:{proxy.port}/tablet/{session['join_code']}")
    stack.api("POST", f"/api/sessions/{sid}/start")
    tablet = Tablet(tab, stack, sid)
    rid = tablet.wait_choosing()
    tablet.tap(rid, human(tablet.state_name(rid), tablet.names()))
    tab.locator("#camera").wait_for(state="visible")  # a frame of every state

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
    pressed = {b.get_attribute("data-action"): b.get_attribute("aria-pressed")
               for b in tab.locator("#options button.option").all()}
    assert pressed.pop(name) == "true" and set(pressed.values()) <= {"false"}, pressed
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
    ctx, tab, errors = open_tablet(browser, session["tablet_url"])
    stack.api("POST", f"/api/sessions/{sid}/start")
    tablet = Tablet(tab, stack, sid)
    rid = tablet.wait_choosing()
    tablet.tap(rid, human(tablet.state_name(rid), tablet.names()))
    rid = tablet.wait_choosing()
    assert tab.get_attribute("#conn", "data-connections") == "1"
    stack.restart_server()
    asked = [p["request_id"] for _, t, p in stack.db_rows(sid) if t == "advice_request"]
    tab.wait_for_selector("#conn[data-state='online'][data-connections='2']", timeout=30_000)
    # While no recorder is alive the learner and robot_sim hold the session; when it is back
    # they send it what it had not committed and go on once it is acknowledged. The learner
    # keeps its open request (it is in the record, sent again if the killed server had not
    # committed it), so the restarted server shows the tablet that same request again, and
    # nothing is asked twice (services/common/outbox.py).
    tab.wait_for_selector(f"#options[data-request-id='{rid}']", timeout=30_000)
    assert tablet.wait_choosing() == rid
    tablet.tap(rid, human(tablet.state_name(rid), tablet.names()))
    wait_until(lambda: [p for _, t, p in stack.db_rows(sid)
                        if t == "action" and p.get("request_id") == rid], 15, interval=0.1,
               what="the learner acting on advice given after the restart")
    again = [p["request_id"] for _, t, p in stack.db_rows(sid) if t == "advice_request"]
    assert again[:len(asked)] == asked and again.count(rid) == 1, (asked, again)
    assert tab.locator("#notice[data-kind='error']").count() == 0
    stack.api("POST", f"/api/sessions/{sid}/stop")
    tab.wait_for_function(f"{PHASE} === 'over'", timeout=15_000)
    assert [e for e in errors if "WebSocket connection to" not in e] == [], errors
    ctx.close()


#: Every visible thing a participant can tap on the page, with its size in CSS px.
TARGETS = """() => [...document.querySelectorAll('button, summary, a[href], input, select')]
  .filter((n) => n.offsetParent !== null)
  .map((n) => { const r = n.getBoundingClientRect();
                return [n.id || n.dataset.action || n.tagName, Math.round(r.width),
                        Math.round(r.height)]; })"""


#: Text contrast of each option button as drawn: its colours with its opacity over the page's
#: white panel (WCAG 2 relative luminance).
OPTION_CONTRAST = """() => {
  const rgb = (c) => c.match(/[\\d.]+/g).slice(0, 3).map(Number);
  const over = (c, a) => c.map((v) => a * v + (1 - a) * 255);
  const lum = (c) => { const l = c.map((v) => { v /= 255;
      return v <= 0.03928 ? v / 12.92 : ((v + 0.055) / 1.055) ** 2.4; });
    return 0.2126 * l[0] + 0.7152 * l[1] + 0.0722 * l[2]; };
  return [...document.querySelectorAll('#options button.option')].map((b) => {
    const st = getComputedStyle(b), a = Number(st.opacity);
    const fg = lum(over(rgb(st.color), a)), bg = lum(over(rgb(st.backgroundColor), a));
    return [b.dataset.action, b.disabled, (Math.max(fg, bg) + 0.05) / (Math.min(fg, bg) + 0.05)];
  });
}"""


#: The notice, episode feedback and countdown the tablet shows, filled with their longest texts.
EVERYTHING_AT_ONCE = """() => {
  const show = (id, text) => { const n = document.getElementById(id); n.textContent = text;
                               n.hidden = false; return n; };
  show('notice', 'The robot did not follow your advice. You said \u201cGo to the medium box\u201d;'
       + ' it chose \u201cGo to the light box\u201d instead.').dataset.kind = 'rejected';
  show('feedback', 'Object 22: sorted into the wrong box. Points: -10');
  show('countdown', 'The robot goes on by itself in 10 s.');
}"""


def small_targets(page: Any) -> list[Any]:
    """Tap targets under 44 x 44 CSS px (WCAG 2.5.5's size, and the options' own)."""
    return [t for t in page.evaluate(TARGETS) if t[1] < 44 or t[2] < 44]


def test_touch_targets_are_44_px_and_the_run_note_ends_with_the_session(
        stack: Stack, browser: Any) -> None:
    """Whatever the participant taps is at least 44 px (the folded "Instructions" were 21 px
    tall), and a run's note ("please watch" and the like) does not outlive the session."""
    session = stack.new_session("P-targets", "ex2", seed=2)
    ctx, tab, errors = open_tablet(browser, session["tablet_url"])
    assert tab.locator("#instructions-box summary").is_visible()
    assert small_targets(tab) == []
    stack.api("POST", f"/api/sessions/{session['id']}/start")
    tablet = Tablet(tab, stack, session["id"])
    assert tablet.wait_choosing()
    assert tab.locator("#run-note").is_visible()  # Ex.2's familiarisation run says what it is
    assert tab.get_attribute("#instructions-box", "open") is None  # folded once running
    targets = tab.evaluate(TARGETS)
    assert "SUMMARY" in [t[0] for t in targets] and len(targets) > 2, targets
    assert small_targets(tab) == []
    # Paused, the options stay readable (text contrast >= 4.5:1), disabled as they are.
    stack.api("POST", f"/api/sessions/{session['id']}/pause")
    tab.wait_for_selector("body[data-status='paused']")
    contrast = tab.evaluate(OPTION_CONTRAST)
    assert contrast and all(disabled and ratio >= 4.5 for _, disabled, ratio in contrast), \
        contrast
    screenshot(tab, "tablet-paused", TABLET_SIZE)
    # Ex.2's most at once: its run's note, a rejection on the episode's last step, that
    # episode's feedback and the countdown, over four options: all in a 1024x768 view (the
    # feedback ended below it). The texts are the page's own longest ones.
    tab.evaluate(EVERYTHING_AT_ONCE)
    bottoms = tab.evaluate("() => ['notice', 'feedback', 'options', 'countdown'].map((id) => "
                           "document.getElementById(id).getBoundingClientRect().bottom)")
    assert tab.locator("#run-note").is_visible() and len(tablet.names()) == 4
    assert max(bottoms) <= TABLET_SIZE["height"], bottoms
    assert tab.evaluate("document.scrollingElement.scrollHeight") <= TABLET_SIZE["height"]
    tab.evaluate("() => ['notice', 'feedback', 'countdown'].forEach((id) => "
                 "{ document.getElementById(id).hidden = true; })")
    stack.api("POST", f"/api/sessions/{session['id']}/stop")
    tab.wait_for_function(f"{PHASE} === 'over'")
    assert tab.locator("#run-note").is_hidden()
    assert "over" in tab.inner_text("#prompt").lower()
    screenshot(tab, "tablet-over", TABLET_SIZE)
    # The link of an ended session, or a mistyped one: a sentence, not the API's JSON.
    for url in (session["tablet_url"], f"{stack.base}/tablet/ZZZZZZZZ"):
        gone = browser.new_page(viewport=TABLET_SIZE)  # not this context's cached page
        response = gone.goto(url)
        assert response is not None and response.status == 404
        assert "ask the experimenter" in gone.inner_text("#gone")
        assert "{" not in gone.inner_text("body")
        assert axe_violations(gone) == []
        screenshot(gone, "tablet-no-session", TABLET_SIZE)
        gone.close()
    assert not errors, errors
    ctx.close()


# --- whole sessions on the pybullet stack: the picture of the moment, labelled boxes ----------


@pytest.fixture(scope="module")
def pybullet_stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    s = Stack(tmp_path_factory.mktemp("pybullet"), sim="pybullet")
    try:
        yield s
    finally:
        s.close()


#: Collects every text #where and #run-note showed (the robot-alone run passes without a tap).
SEEN_TEXTS = """() => {
  window.seenTexts = {where: new Set(), note: new Set()};
  for (const [id, key] of [['where', 'where'], ['run-note', 'note']]) {
    const node = document.getElementById(id);
    new MutationObserver(() => {
      const text = node.innerText.split(/\\s+/).join(' ').trim();
      if (text) window.seenTexts[key].add(text);
    }).observe(node, {childList: true, subtree: true, characterData: true, attributes: true});
  }
}"""


#: The options' picture, the camera's, whether it and the countdown are visible (as
#: Playwright's is_visible: a box of some size, not visibility: hidden) and the option
#: buttons (action, text), in one call.
SCREEN = """() => {
  const box = document.getElementById('options');
  const camera = document.getElementById('camera');
  const visible = (n) => {
    const r = n.getBoundingClientRect();
    return r.width > 0 && r.height > 0 && getComputedStyle(n).visibility !== 'hidden';
  };
  return {
    picture: [box.getAttribute('data-picture-episode'), box.getAttribute('data-picture-step')],
    camera: [camera.getAttribute('data-episode'), camera.getAttribute('data-step')],
    camera_visible: visible(camera),
    countdown_visible: visible(document.getElementById('countdown')),
    buttons: [...box.querySelectorAll('button.option')].map(
      (b) => [b.getAttribute('data-action'), b.innerText]),
  };
}"""


def play_whole_session(stack: Stack, browser: Any, protocol: str, seed: int) -> dict[str, Any]:
    """Tap every decision of a whole session until the tablet says it is over; for each one
    assert that the request's own picture was on screen before its options, and that every
    box button names its box by the protocol's label."""
    detail = protocol_detail(stack, protocol)
    labels = [b["label"] for b in detail["boxes"]]
    prior = colour_prior(detail)
    session = stack.new_session(f"P-whole-{protocol}", protocol, seed=seed)
    sid = session["id"]
    ctx, tab, errors = open_tablet(browser, session["tablet_url"])
    tab.evaluate(SEEN_TEXTS)
    stack.api("POST", f"/api/sessions/{sid}/start")
    tablet = Tablet(tab, stack, sid)
    first_run = detail["runs"][0].get("instructions")
    if first_run:  # the familiarisation run's instructions, at its start
        tab.wait_for_selector(f"#run-note:has-text('{first_run[:30]}')")
    seen_words: set[str] = set()
    shot = False
    visits: dict[str, int] = {}
    while rid := tablet.wait_choosing(240_000):  # the robot-alone run has no decision
        req = wait_until(lambda: next((p for _, t, p in stack.db_rows(sid)
                                       if t == "advice_request" and p["request_id"] == rid),
                                      None), 10, f"request {rid} recorded", interval=0.05)
        here = [str(req["episode"]), str(req["step"])]
        screen = tab.evaluate(SCREEN)  # what is on screen, read at once
        assert screen["picture"] == here, \
            f"options of {here} appeared with the picture of {screen['picture']}"
        assert screen["camera_visible"]
        assert screen["camera"] == here
        names = [name for name, _text in screen["buttons"]]
        for name, text in screen["buttons"]:
            if not name.startswith("GO-TO-BOX-"):
                continue
            label = labels[int(name.rsplit("-", 1)[1]) - 1]
            assert " ".join(text.split()) == f"Go to the {label} box", text
            seen_words.add(label)
        if detail["advice"].get("timeout_ms") is None:
            assert not screen["countdown_visible"], "advice is awaited: no countdown"
        elif not tablet.taps:  # once: the countdown appears for the last countdown_ms
            tab.wait_for_selector("#countdown:visible", timeout=60_000)
            left = int(re.findall(r"\d+", tab.inner_text("#countdown"))[0])
            assert left <= detail["advice"]["countdown_ms"] / 1000
        if not shot and any(n.startswith("GO-TO-BOX-") for n in names):
            screenshot(tab, f"tablet-{protocol}-decision", TABLET_SIZE)
            assert axe_violations(tab) == []
            shot = True
        st = {"state_name": req.get("state_name"), "episode": req["episode"]}
        tablet.where[rid] = st["state_name"]
        if protocol == "ex2":
            choice = human(st["state_name"], names, visits)
        else:
            choice = human(st["state_name"], names, prior_box=prior.get(req["episode"]))
        tablet.tap(rid, choice)
    assert tab.locator("#notice[data-kind='timeout']").count() == 0
    assert "over" in tab.inner_text("#prompt").lower()
    rows = stack.db_rows(sid)
    advice = [p for _, t, p in rows if t == "advice"]
    asked = {p["request_id"]: (p["episode"], p["step"]) for _, t, p in rows
             if t == "advice_request"}
    assert len(advice) == len(tablet.taps) > 0
    for a in advice:  # the record says which picture was on screen: the request's own
        assert (a["picture_episode"], a["picture_step"]) == asked[a["request_id"]]
    assert seen_words == set(labels)
    seen = tab.evaluate("({where: [...window.seenTexts.where], note: [...window.seenTexts.note]})")
    n = sum(len(r["episodes"]) for r in detail["runs"])
    for run in detail["runs"]:  # every run's instructions appeared at its start
        if run.get("instructions"):
            assert " ".join(run["instructions"].split()) in seen["note"], seen["note"]
    # The object being sorted is shown in every episode, the robot-alone run's included.
    assert {f"Object {i + 1} of {n}" for i in range(n)} <= {w.split(":")[0] for w in seen["where"]}
    assert [e for e in errors if "WebSocket connection to" not in e] == [], errors
    ctx.close()
    return {"sid": sid, "taps": len(tablet.taps), "rows": rows}


def test_whole_ex1a_session_every_decision_with_its_picture_and_box_colours(
        pybullet_stack: Stack, browser: Any) -> None:
    out = play_whole_session(pybullet_stack, browser, "ex1a", seed=2)
    episodes = {p["episode"] for _, t, p in out["rows"] if t == "episode"}
    assert len(episodes) == 20  # the advice run and the robot-alone run


def test_whole_ex2_session_every_decision_with_its_picture_and_box_labels(
        pybullet_stack: Stack, browser: Any) -> None:
    out = play_whole_session(pybullet_stack, browser, "ex2", seed=4)
    episodes = {p["episode"] for _, t, p in out["rows"] if t == "episode"}
    assert len(episodes) == 22
