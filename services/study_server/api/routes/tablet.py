"""Participant tablet: the page at /tablet/{join_code} and its WebSocket (own session only)."""

from __future__ import annotations

import asyncio
import functools
import logging
import re
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import TYPE_CHECKING, Annotated, Any

from fastapi import (
    APIRouter,
    Path,
    Request,
    Response,
    WebSocket,
    WebSocketDisconnect,
    status,
)
from fastapi.responses import FileResponse, RedirectResponse

from services.common.messages import Advice, AdviceTimingFields, now_ms
from services.protocols import load_protocol_cached, planned_episodes
from services.study_server import protocol_catalog
from services.study_server.api.routes._ws import (
    pump,
    queue_error,
    read_frames,
    refuse,
)
from services.study_server.bridge import Bridge, Listener, Send
from services.study_server.deps import (
    DbDep,
    Experimenter,
    SettingsDep,
    client_address,
    origin_ok,
    too_many_failures,
    ws_state,
)
from services.study_server.frames import (
    AdviceFrame,
    ClockFrame,
    ErrorCode,
    PingFrame,
    TabletView,
    error,
)
from services.study_server.guards import CLOSE_IN_USE, CLOSE_MOVED, DEVICE, TabletSeats
from services.study_server.schemas import JOIN_CODE_PATTERN, MAX_ID_LENGTH, SESSION_ID_PATTERN
from services.timing.bound import advice_timing
from storage import repo
from storage.models import FINAL_STATUSES, StudySession

if TYPE_CHECKING:
    from pathlib import Path as FilePath

    from sqlalchemy.orm import Session, sessionmaker

    from services.protocols import Protocol, SortObject
    from services.study_server.config import ServerSettings

log = logging.getLogger("services.study_server")
router = APIRouter(tags=["tablet"])
#: Topics that decide the tablet's view (status, pending request, state name).
VIEW_TOPICS = ("control", "state", "advice_request", "advice", "action")
#: Committed topics the tablet's socket shows (:meth:`TabletView.apply`): the others (certainty,
#: transition, camera metadata, trust) never wake the event loop for a tablet.
TABLET_TOPICS = (*VIEW_TOPICS, "episode")
#: The timing fields of an advice frame, as copied into the Advice.
_TIMING = set(AdviceTimingFields.model_fields)
#: The thread the tablet sockets' database lookups run on (the session of a join code, the log
#: its view is made of), one at a time. On AnyIO's pool (up to 40 threads), 200 tablets
#: joining at once ran ~10-15 of them together, each taking the GIL from the recorder's writer
#: between its SQLite calls: the first rounds' commits (their acks, their advice's put) waited
#: behind the joins (bench_study_server, 200 tablets: the first round's ack p99 157-422 ms on
#: AnyIO's pool, 28-119 ms on this one thread).
_LOOKUPS = ThreadPoolExecutor(max_workers=1, thread_name_prefix="tablet-lookup")


async def _lookup(fn: Callable[..., Any], *args: Any) -> Any:
    """``fn(*args)`` on the lookup thread (:data:`_LOOKUPS`), awaited."""
    return await asyncio.get_running_loop().run_in_executor(_LOOKUPS,
                                                            functools.partial(fn, *args))


def _live_session(db: Session, join_code: str) -> StudySession | None:
    """The session of a join code while it has not ended (a code stops working then)."""
    if not re.match(JOIN_CODE_PATTERN, join_code):
        return None
    s = repo.get_session_by_join_code(db, join_code=join_code)
    return None if s is None or s.status in FINAL_STATUSES else s


@router.get("/tablet/{join_code}", include_in_schema=False)
def tablet_page(join_code: str, db: DbDep, settings: SettingsDep,
                request: Request) -> Response:
    limiter, addr = request.app.state.join_limiter, client_address(request)
    blocked = too_many_failures(limiter, addr)  # before the lookup: no answer tells more
    if blocked is not None:
        raise blocked
    if _live_session(db, join_code) is None:
        visit = request.query_params.get("visit") or ""
        if re.match(JOIN_CODE_PATTERN, visit) and re.match(JOIN_CODE_PATTERN, join_code) \
                and repo.get_session_by_join_code(db, join_code=join_code) is not None:
            # A study visit's run that has ended (a reload after its end): back to the visit,
            # whose page shows its next step.
            return RedirectResponse(f"/visit/{visit}", status_code=status.HTTP_303_SEE_OTHER)
        limiter.fail(addr)
        # A page the participant can read (the API's JSON was shown on the tablet), still 404
        return FileResponse(settings.web_dir / "no-session.html", media_type="text/html",
                            status_code=status.HTTP_404_NOT_FOUND)
    # Asked again at every load (never a browser's cached copy): the answer depends on the
    # session, which ends (then a visit's run leads back to its visit, above).
    return FileResponse(settings.web_dir / "tablet.html", media_type="text/html",
                        headers={"Cache-Control": "no-cache"})


def shows(obj: SortObject) -> str:
    """What the participant can see of an object, in words (never its weight)."""
    if obj.filling and obj.filling != "opaque":
        return f"filled with {obj.filling}"
    return f"the {obj.colour} object"


#: (protocol name, lab directory) -> the protocol object the rules were made of, and the rules:
#: the same for every session of a protocol, made again only when its file changed.
_RULES: dict[tuple[str, str | None], tuple[object, dict[str, Any]]] = {}


def tablet_rules(name: str, protocol_dir: FilePath | None) -> dict[str, Any]:
    """The protocol's share of the tablet's ``hello``: texts, box labels, the words of its
    actions (``labels``), runs, time pressure. Made once per protocol (and version of its
    file): at 200 tablets joining at once each made them again (0.6 ms of the server's CPU
    and GIL each, and the first one imported the task's env: 0.3 s)."""
    proto = load_protocol_cached(name, protocol_dir)
    key = (name, None if protocol_dir is None else str(protocol_dir))
    made = _RULES.get(key)
    if made is None or made[0] is not proto:
        made = _RULES[key] = (proto, _tablet_rules(name, proto, protocol_dir))
    return dict(made[1])


def warm_tablet_rules(protocol_dir: FilePath | None) -> None:
    """Make every protocol's tablet rules before the server is up, so that the first tablet to
    join does not import the task's env (gymnasium, numpy) while the others wait for the GIL.
    A protocol that does not load is left to the join that names it (which says so)."""
    from services.protocols import list_protocols

    for name in list_protocols(protocol_dir):
        try:
            tablet_rules(name, protocol_dir)
        except Exception:  # noqa: BLE001 - a broken file: its sessions' joins log it
            log.debug("tablet rules of protocol %r not made", name, exc_info=True)


def _tablet_rules(name: str, proto: Protocol, protocol_dir: FilePath | None) -> dict[str, Any]:
    public = protocol_catalog.load(name, protocol_dir)
    plan = proto.plan()
    runs = []
    for r, run in enumerate(proto.runs):
        indices = [p.index for p in planned_episodes(proto, r)]
        runs.append({"name": run.name, "first_episode": min(indices), "episodes": len(indices),
                     "familiarisation": run.familiarisation,
                     "advice": any(plan[i].advice for i in indices),
                     "instructions": run.instructions or ""})
    return {"instructions": public.instructions, "feedback": public.feedback,
            "may_reject": public.may_reject,
            "boxes": [{"id": b.id, "label": b.label} for b in proto.boxes],
            "labels": protocol_catalog.labels(proto), "runs": runs,
            "episodes": [shows(proto.object(p.object_id)) if p.object_id else "" for p in plan],
            "timeout_ms": proto.advice.timeout_ms, "countdown_ms": proto.advice.countdown_ms}


#: The hello of a session whose protocol file is gone or broken: the tablet still works.
NO_RULES: dict[str, Any] = {"instructions": "", "feedback": False, "may_reject": False,
                            "boxes": [], "labels": {"actions": {}, "states": {}},
                            "runs": [], "episodes": [], "timeout_ms": None,
                            "countdown_ms": None}


def _open(factory: sessionmaker[Session], join_code: str, settings: ServerSettings
          ) -> tuple[dict[str, Any], TabletView, int, str] | None:
    """The session behind ``join_code``, its protocol's rules, the view its log leads to and
    the advisor its advice is published as (``tablet``; ``simulated`` for a simulated
    participant, so offline jobs can tell them apart)."""
    with factory() as db:
        s = repo.get_session_by_join_code(db, join_code=join_code)
        if s is None:
            return None
        try:
            info = tablet_rules(s.protocol, settings.protocol_dir)
        except Exception:  # noqa: BLE001 - a protocol file gone since: the tablet still works
            log.exception("protocol %r of session %s", s.protocol, s.id)
            info = dict(NO_RULES)
        view = TabletView(s.status, feedback=bool(info["feedback"]))
        last, after = 0, 0
        while True:
            events = repo.list_events(db, session_id=s.id, after_seq=after, topics=VIEW_TOPICS)
            for e in events:
                view.apply(e.topic, e.payload)
                last = e.seq
            if len(events) < 10_000:
                break
            after = events[-1].seq
        db.refresh(s)  # the row's status is the truth (controls are committed after it)
        view.set_status(s.status)
        hello = {"type": "hello", "session_id": s.id, "protocol": s.protocol, **info,
                 "picture_wait_ms": settings.picture_wait_ms, "status": view.status,
                 "station": s.station, "final_statuses": sorted(FINAL_STATUSES)}
        advisor = "simulated" if s.participant.kind == "simulated" else "tablet"
        return hello, view, last, advisor


@router.post("/api/sessions/{session_id}/tablet/move", dependencies=[Experimenter],
             tags=["sessions"])
async def move_tablet(session_id: Annotated[str, Path(pattern=SESSION_ID_PATTERN,
                                                     max_length=MAX_ID_LENGTH)],
                      request: Request) -> dict[str, Any]:
    """"Move tablet": free the session's tablet seat, so the next device that opens the join
    code takes it; the device that held it is told (code ``tablet_moved``) and stops."""
    seats = request.app.state.tablet_seats
    held = seats.release(session_id) is not None
    for ws in seats.sockets(session_id):
        try:
            await ws.send_json(error(ErrorCode.TABLET_MOVED, "the experimenter moved this "
                                     "session to another tablet"))
            await ws.close(code=CLOSE_MOVED, reason="tablet moved")
        except Exception:  # noqa: BLE001 - a socket closing by itself meanwhile
            log.debug("closing a moved tablet of %s", session_id, exc_info=True)
    return {"session_id": session_id, "released": held}


@router.websocket("/ws/tablet/{join_code}")
async def tablet_socket(ws: WebSocket, join_code: str) -> None:
    settings, factory, bridge = ws_state(ws)
    if not origin_ok(ws, settings):
        await refuse(ws, "origin not allowed")
        return
    limiter, addr = ws.app.state.join_limiter, client_address(ws)
    if limiter.retry_after(addr) is not None:
        await refuse(ws, "too many failed join codes")
        return
    sid = await _lookup(_session_id, factory, join_code)
    if sid is None:
        limiter.fail(addr)
        await refuse(ws, "unknown or ended join code")
        return
    seats = ws.app.state.tablet_seats
    device = ws.query_params.get("device") or ""
    if not DEVICE.match(device) or not seats.take(sid, device):
        # Another device holds the session: a clear page (code tablet_in_use) until the
        # experimenter moves the tablet; the page retries now and then.
        await ws.accept()
        await ws.send_json(error(ErrorCode.TABLET_IN_USE, "this session is open on another "
                                 "tablet; the experimenter can move it here"))
        await ws.close(code=CLOSE_IN_USE, reason="tablet in use")
        return
    seats.connected(sid, ws)
    lst = bridge.listen(sid, TABLET_TOPICS)  # before reading the log: nothing is missed
    try:
        await _serve(ws, lst, factory, join_code, settings, bridge)
    except WebSocketDisconnect:
        pass
    finally:
        seats.disconnected(sid, ws)
        bridge.unlisten(lst)
        if not seats.sockets(sid):  # its last socket: an ended session's seat is freed
            await _free_seat_if_ended(seats, factory, sid, join_code)


async def _free_seat_if_ended(seats: TabletSeats, factory: sessionmaker[Session], sid: str,
                              join_code: str) -> None:
    """Forget the tablet seat of a session that has ended (no device can join it again), so
    a server running many sessions does not keep one per session (docs/PERFORMANCE.md)."""
    try:
        ended = await _lookup(_session_id, factory, join_code) is None
    except Exception:  # noqa: BLE001 - the database is away: the seat stays, as before
        log.warning("could not read session %s at its tablet's disconnect", sid, exc_info=True)
        return
    if ended:
        seats.release(sid)


def _session_id(factory: sessionmaker[Session], join_code: str) -> str | None:
    with factory() as db:
        s = _live_session(db, join_code)
        return None if s is None else s.id


async def _serve(ws: WebSocket, lst: Listener, factory: sessionmaker[Session], join_code: str,
                 settings: ServerSettings, bridge: Bridge) -> None:
    opened = await _lookup(_open, factory, join_code, settings)
    if opened is None:
        await refuse(ws, "unknown join code")
        return
    hello, view, last_seq, advisor = opened
    sid = hello["session_id"]
    await ws.accept()
    await ws.send_json(hello)
    picture = bridge.latest_camera(sid)  # a page that (re)connects sees the scene at once
    if picture is not None:
        await ws.send_bytes(picture.data)
    if view.pending is not None:
        await ws.send_json(view.pending)
    sender = asyncio.create_task(pump(ws, lst, last_seq, lambda _s, t, p: view.apply(t, p),
                                      view.set_status, view.apply_live))
    loop = asyncio.get_running_loop()

    def handle(frame: AdviceFrame | ClockFrame | PingFrame) -> None:
        if isinstance(frame, ClockFrame):  # the page's clock offset (timing.js ClockSync)
            lst.offer(Send({"type": "clock", "id": frame.id, "server_ms": now_ms()}))
            return
        if not isinstance(frame, AdviceFrame):
            lst.offer(Send({"type": "pong"}))
            return
        view.check_advice(frame)  # FrameError: not the pending request, not an option, ...
        _publish_advice(bridge, sid, frame, view, lst, loop, settings.ack_timeout_s, advisor)

    await read_frames(ws, lst, sender, settings.max_frame_bytes, handle)


def _publish_advice(bridge: Bridge, sid: str, frame: AdviceFrame, view: TabletView, lst: Listener,
                    loop: asyncio.AbstractEventLoop, timeout_s: float,
                    advisor: str = "tablet") -> None:
    received = now_ms()
    timing = frame.model_dump(include=_TIMING)
    bounds = advice_timing(timing)
    msg = Advice(session_id=sid, request_id=frame.request_id, action=frame.action,
                 response_time_ms=frame.response_time_ms,
                 options_shown_at_ms=frame.options_shown_at_ms, advisor=advisor,
                 client_sent_at_ms=frame.client_sent_at_ms,
                 picture_episode=frame.picture_episode, picture_step=frame.picture_step,
                 server_received_at_ms=received, **timing, rt_bound_ms=bounds.rt_bound_ms,
                 onset_server_ms=bounds.onset_server_ms,
                 onset_server_bound_ms=bounds.onset_server_bound_ms)
    view.awaiting_ack.add(frame.request_id)

    def not_sent(err: BaseException) -> None:
        view.awaiting_ack.discard(frame.request_id)
        bridge.release_advice(sid, frame.request_id)
        queue_error(lst, ErrorCode.NOT_SENT, f"advice not sent: {err}",
                    request_id=frame.request_id)

    if bridge.claim_advice(sid, frame.request_id):
        # Written ahead: the recorder commits it (its commit acks the page), then the bridge
        # puts it on the bus; the event loop does not wait for either.
        try:
            sent = bridge.publish(msg)
        except Exception as err:  # noqa: BLE001 - not started or closing: tell the page
            not_sent(err)
            return
        sent.add_done_callback(lambda f: _on_loop(loop, not_sent, f.exception()))
    # else: a previous connection's advice for this request is on its way; ack on its commit

    def _late() -> None:
        if frame.request_id in view.awaiting_ack:
            view.awaiting_ack.discard(frame.request_id)
            bridge.release_advice(sid, frame.request_id)
            queue_error(lst, ErrorCode.NOT_RECORDED, f"advice for {frame.request_id!r} was not "
                        f"recorded within {timeout_s:g} s; send it again",
                        request_id=frame.request_id)

    loop.call_later(timeout_s, _late)


def _on_loop(loop: asyncio.AbstractEventLoop, fn: Callable[[BaseException], None],
             err: BaseException | None) -> None:
    """``fn(err)`` on the event loop if ``err`` (a done callback's, from another thread)."""
    if err is None:
        return
    try:
        loop.call_soon_threadsafe(fn, err)
    except RuntimeError:  # the loop is closed: the server is stopping
        log.debug("advice error after the loop closed: %s", err)
