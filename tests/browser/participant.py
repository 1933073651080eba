"""The scripted participant of the browser tests: a policy, the tablet page driven by taps, and
opening a tablet page (shared by the tablet tests; the socket-level client of the other tests
is services/simulate/tablet.py)."""

from __future__ import annotations

from typing import Any

from services.common.polling import wait_until

from .conftest import TABLET_SIZE, Stack, page_errors

PHASE = "document.body.dataset.phase"
#: 'over' once the session is over, the request id of the options on screen, else false.
CHOOSING = f"""() => {{
  const phase = {PHASE};
  if (phase === 'over') return 'over';
  return phase === 'choosing' && (document.getElementById('options').dataset.requestId || '');
}}"""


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
        found = self.page.wait_for_function(CHOOSING, timeout=timeout_ms).json_value()
        return "" if found == "over" else str(found)

    def try_choosing(self, timeout_ms: float) -> str:
        """Like :meth:`wait_choosing`, '' when no options came within ``timeout_ms``."""
        try:
            return self.wait_choosing(timeout_ms)
        except Exception:  # noqa: BLE001 - playwright's TimeoutError
            return ""

    def names(self) -> list[str]:
        return [str(n) for n in self.page.eval_on_selector_all(
            "#options button.option", "bs => bs.map((b) => b.getAttribute('data-action'))")]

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
        return dict(wait_until(find, 10, interval=0.05, what=f"state of request {request_id}"))

    def tap(self, request_id: str, name: str) -> None:
        button = self.page.locator(f"#options button[data-action='{name}']")
        action_id, text = button.evaluate("(b) => [b.getAttribute('data-action-id'), b.innerText]")
        action = int(action_id or -1)
        self.labels[request_id] = " ".join(str(text).split())
        button.tap()
        self.taps.append((request_id, action, name))
        self.page.wait_for_function(f"{PHASE} !== 'choosing' || document.getElementById("
                                    f"'options').dataset.requestId !== '{request_id}'")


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


def open_tablet(browser: Any, url: str,
                frames: list[str] | None = None) -> tuple[Any, Any, list[str]]:
    """A touch tablet's browser context and page at ``url``, connected; its page errors.
    With ``frames``, every text frame its sockets receive is appended there."""
    ctx = browser.new_context(viewport=TABLET_SIZE, has_touch=True)
    tab = ctx.new_page()
    errors = page_errors(tab)
    if frames is not None:
        tab.on("websocket", lambda ws: ws.on(
            "framereceived", lambda f: frames.append(f) if isinstance(f, str) else None))
    tab.goto(url)
    tab.wait_for_selector("#conn[data-state='online']")
    return ctx, tab, errors
