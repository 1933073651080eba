"""TabletView: a live advice request is shown once, whichever copy (live, committed) comes first."""

from __future__ import annotations

from services.study_server.frames import TabletView


def _request(rid: str, state_name: str | None = "EMPTY/AT-HOME") -> dict:
    return {"request_id": rid, "state_id": 0, "options": [0, 3],
            "option_names": ["GO-TO-OBJECT", "GO-TO-BOX-1"], "state_name": state_name,
            "episode": 0, "step": 0}


def test_live_request_first_then_committed_copy_is_dropped() -> None:
    view = TabletView("running", feedback=False)
    (frame,) = view.apply_live("advice_request", _request("r1"))
    assert frame["request_id"] == "r1" and frame["state_name"] == "EMPTY/AT-HOME"
    assert [o["name"] for o in frame["options"]] == ["GO-TO-OBJECT", "GO-TO-BOX-1"]
    assert view.apply("advice_request", _request("r1")) == []  # the committed copy
    assert view.pending is not None and view.pending["request_id"] == "r1"


def test_committed_first_then_live_copy_is_dropped_even_after_the_answer() -> None:
    view = TabletView("running", feedback=False)
    assert len(view.apply("advice_request", _request("r2"))) == 1
    view.apply("action", {"request_id": "r2", "action": 0})
    assert view.pending is None
    assert view.apply_live("advice_request", _request("r2")) == []
    assert view.pending is None  # an answered request never comes back


def test_live_request_without_a_state_name_waits_for_the_committed_one() -> None:
    view = TabletView("running", feedback=False)
    assert view.apply_live("advice_request", _request("r3", state_name=None)) == []
    view.apply("state", {"state_id": 0, "state_name": "EMPTY/AT-HOME"})
    (frame,) = view.apply("advice_request", _request("r3", state_name=None))
    assert frame["state_name"] == "EMPTY/AT-HOME"
    assert view.apply_live("control", {"command": "pause"}) == []  # only requests go live


def test_a_live_request_means_the_session_runs_before_its_start_is_committed() -> None:
    view = TabletView("created", feedback=False)
    status, frame = view.apply_live("advice_request", _request("r4"))
    assert status == {"type": "status", "status": "running"} and view.status == "running"
    assert frame["request_id"] == "r4"
    stopped = TabletView("stopped", feedback=False)
    assert stopped.apply_live("advice_request", _request("r5")) == []


def test_refused_advice_raises_a_typed_error_whose_frame_carries_its_code() -> None:
    from services.study_server.frames import (
        AdviceFrame,
        ErrorCode,
        FrameTooBig,
        NotAnOption,
        NotPending,
        NotRunning,
        parse_frame,
    )

    def advice(rid: str, action: int) -> AdviceFrame:
        return AdviceFrame(type="advice", request_id=rid, action=action, response_time_ms=5.0)

    view = TabletView("paused", feedback=False)
    view.apply("advice_request", _request("r6"))
    cases: list[tuple[str, AdviceFrame, type]] = [
        ("paused", advice("r6", 0), NotRunning), ("running", advice("r7", 0), NotPending),
        ("running", advice("r6", 9), NotAnOption)]
    for status, frame, kind in cases:
        view.set_status(status)
        try:
            view.check_advice(frame)
        except kind as err:
            sent = err.frame()
            assert sent["type"] == "error" and sent["code"] == kind.code.value
            assert sent["request_id"] == frame.request_id and sent["detail"] == str(err)
        else:
            raise AssertionError(f"{kind.__name__} not raised")
    view.check_advice(advice("r6", 3))  # the pending request, one of its options
    try:
        parse_frame("x" * 11, max_bytes=10)
    except FrameTooBig as err:
        assert err.frame()["code"] == ErrorCode.TOO_BIG == "too_big"
    else:
        raise AssertionError("FrameTooBig not raised")


def test_a_finished_session_stays_finished_after_the_servers_stop() -> None:
    view = TabletView("running", feedback=False)
    view.apply("advice_request", _request("r8"))
    view.set_status("finished")  # the server marked it finished, then put a stop on the bus
    assert view.apply("control", {"session_id": "s", "command": "stop"}) == []
    assert view.status == "finished" and view.pending is None
    running = TabletView("running", feedback=False)  # an experimenter's stop still stops
    assert running.apply("control", {"session_id": "s", "command": "stop"}) == [
        {"type": "status", "status": "stopped"}]
    assert running.apply("control", {"session_id": "s", "command": "resume"}) == []
    assert running.status == "stopped"


def test_action_frame_keeps_its_type_and_carries_only_what_the_tablet_shows() -> None:
    view = TabletView("running", feedback=False)
    view.apply("advice_request", _request("r4"))
    (frame,) = view.apply("action", {"type": "status", "status": "stopped", "request_id": "r4",
                                     "episode": 0, "step": 0, "state_id": 0, "action": 3,
                                     "advised_action": 0, "rejected": True, "t_h": 0.1,
                                     "p_reject": 0.9, "beta": 0.5, "t_q": 0.7,
                                     "advice_timed_out": False})
    assert frame["type"] == "action" and "status" not in frame
    assert not {"t_h", "p_reject", "beta", "t_q"} & set(frame)
    assert (frame["action"], frame["advised_action"], frame["rejected"]) == (3, 0, True)
