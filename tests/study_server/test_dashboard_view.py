"""The dashboard's server-side labels: names, plan, status after a control, advice verdicts."""

from __future__ import annotations

import pytest

from services.protocols import load_protocol, parse_protocol
from services.robot_sim.sorting import SortingEnv
from services.study_server.dashboard_view import DashboardView


@pytest.mark.parametrize("name", ["ex1a", "ex2"])
def test_hello_names_every_state_and_plans_every_episode(name: str) -> None:
    protocol = load_protocol(name)
    hello = DashboardView(protocol).hello(session_id="s-1", status="running", last_seq=7)
    n_boxes = len(protocol.boxes)
    assert len(hello["state_names"]) == 3 * (n_boxes + 2)  # 12 states with 2 boxes, 15 with 3
    assert "HIGH/AT-BOX-2" in hello["state_names"] and "GO-TO-BOX-1" in hello["action_names"]
    assert hello["active_statuses"] == ["running", "paused"]  # the pages read these
    plan = protocol.plan()
    assert [e["episode"] for e in hello["episodes"]] == list(range(len(plan)))
    assert [e["advice"] for e in hello["episodes"]] == [p.advice for p in plan]
    assert (hello["type"], hello["status"], hello["last_seq"]) == ("session", "running", 7)
    # the tablet's hello has the same labels: both pages name a box the protocol's way
    assert hello["boxes"] == [{"id": b.id, "label": b.label} for b in protocol.boxes]
    assert {b["label"] for b in hello["boxes"]} == (
        {"blue", "orange"} if name == "ex1a" else {"light", "medium", "heavy"})
    # every name in words, boxes by their labels (the page shows these, parsing nothing)
    labels = hello["labels"]
    assert set(labels["actions"]) == set(hello["action_names"])
    assert set(labels["states"]) == set(hello["state_names"])
    box1 = protocol.boxes[0].label
    assert labels["actions"]["GO-TO-BOX-1"] == f"Go to the {box1} box"
    assert labels["states"]["HIGH/AT-BOX-1"] == f"HIGH, at the {box1} box"
    assert labels["states"]["EMPTY/AT-HOME"] == "EMPTY, at home"


def test_a_session_without_its_protocol_has_no_labels_and_a_gridworld_names_its_moves() -> None:
    none = DashboardView(None).hello(session_id="s", status="stopped", last_seq=0)
    assert none["labels"] == {"actions": {}, "states": {}} and none["action_names"] == []
    from services.study_server.protocol_catalog import labels

    grid = labels(parse_protocol(
        "name: grid\ntitle: gridworld\ntask: gridworld\ngridworld: {layout: default, episodes: 2}"
        "\nfeedback_after_episode: false\nmay_reject_advice: false\ninstructions: go\n",
        "grid.yaml", name="grid"))
    assert grid == {"actions": {"UP": "Up", "DOWN": "Down", "LEFT": "Left", "RIGHT": "Right"},
                    "states": {}}


@pytest.mark.parametrize("name", ["ex1a", "ex2"])
def test_advice_and_actions_are_judged_by_the_tasks_optimal_action(name: str) -> None:
    protocol = load_protocol(name)
    view = DashboardView(protocol)
    names = view.hello(session_id="s", status="running", last_seq=0)["state_names"]
    boxes = {w: b for w, b in protocol.correct_box.items()}
    # Independent of SortingEnv: the protocol's correct box for a held object, Sec. IV-B.
    for s, state in enumerate(names):
        weight, where = state.split("/")
        if weight == "EMPTY":
            right = "GRASP" if where == "AT-OBJECT" else "GO-TO-OBJECT"
        else:
            box = boxes[weight]
            right = "DROP" if where == f"AT-BOX-{box}" else f"GO-TO-BOX-{box}"
        env = SortingEnv(n_boxes=len(protocol.boxes), correct_box=boxes)
        for a, action in enumerate(env.action_names):
            rid = f"r-{s}-{a}"
            view.frames(1, "advice_request", {"request_id": rid, "state_id": s, "options": [a]})
            advice, _timing = view.frames(2, "advice", {"request_id": rid, "action": a})
            [act] = view.frames(3, "action", {"state_id": s, "action": a, "advised_action": a})
            assert advice["advice_correct"] is act["advice_correct"] is (action == right), \
                (state, action)
    [own] = view.frames(4, "action", {"state_id": 0, "action": 0, "advised_action": None})
    assert own["advice_correct"] is None  # no advice, no verdict
    unknown, _timing = view.frames(5, "advice", {"request_id": "never-asked", "action": 0})
    assert unknown["advice_correct"] is None


def test_a_control_is_followed_by_the_status_it_leads_to_and_camera_data_is_dropped() -> None:
    view = DashboardView(None)  # no protocol file: events still go out, nothing is judged
    event, status = view.frames(3, "control", {"command": "pause"})
    assert event == {"type": "event", "seq": 3, "topic": "control",
                     "payload": {"command": "pause"}}
    assert status == {"type": "status", "status": "paused"}
    view.set_status("finished")  # the server marked it finished, then put a stop on the bus
    assert [f["type"] for f in view.frames(4, "control", {"command": "stop"})] == ["event"]
    assert view.status == "finished"
    [cam] = view.frames(4, "camera", {"episode": 0, "step": 0, "data_len": 3})
    assert cam["payload"] == {"episode": 0, "step": 0, "data_len": 3}  # the header, no image
    assert view.frames(5, "advice", {"request_id": "r", "action": 1})[0]["advice_correct"] is None
    assert view.hello(session_id="s", status="created", last_seq=0)["state_names"] == []
    assert view.hello(session_id="s", status="created", last_seq=0)["boxes"] == []
