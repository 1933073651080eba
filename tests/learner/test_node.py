"""The learner's node (services/learner/node.py) without the bus: decoded messages in, what it
would publish out (as bench/bench_nodes.py drives it). The Zenoh side is in the integration
tests; here the routing: start, ownership in a learner pool, re-attach, unknown sessions."""

from __future__ import annotations

from pathlib import Path

import pytest

from services import protocols
from services.common.keys import SessionKey, Topic
from services.common.messages import AdviceRequest, Control, Rejected, State
from services.common.settings import load_settings
from services.common.variants import DEFAULT_VARIANT
from services.learner.node import LearnerNode

S = "s-node"


@pytest.fixture
def node() -> LearnerNode:
    return LearnerNode(None, load_settings(instance="L1"))  # type: ignore[arg-type]


def control(n: LearnerNode, command: str, **kw: object) -> list[object]:
    c = Control(session_id=S, command=command, **kw)  # type: ignore[arg-type]
    return list(n.handle(SessionKey(S, Topic.CONTROL), c, 1000.0))


def first_state(n: LearnerNode) -> list[object]:
    st = State(session_id=S, episode=0, step=0, state_id=0, actions=[0, 1],
               state_name="EMPTY/AT-HOME")
    return list(n.handle(SessionKey(S, Topic.STATE), st, 1000.0))


def test_a_started_session_asks_for_advice(node: LearnerNode) -> None:
    assert control(node, "start", protocol="ex1a", variant="lunaa-bcr", seed=1) == []
    out = first_state(node)
    assert [type(m) for m in out] == [AdviceRequest]
    assert out[0].session_id == S and out[0].options  # type: ignore[attr-defined]
    control(node, "stop")
    assert S not in node.sessions


def test_a_session_of_another_learner_is_freed_and_then_ignored(node: LearnerNode) -> None:
    control(node, "start", protocol="ex1a", learner="L1")
    assert S in node.sessions
    assert control(node, "resume", protocol="ex1a", learner="L2") == []
    assert S not in node.sessions
    assert first_state(node) == []  # another learner's session: silently nothing


def test_unknown_sessions_are_rejected_and_a_resume_re_attaches(node: LearnerNode) -> None:
    assert first_state(node) == []  # kept a while for a start (below), not taken up by a resume
    with pytest.raises(Rejected) as err:
        control(node, "pause")
    assert err.value.reason == "unknown_session"
    assert control(node, "resume", protocol="ex1a") == []  # no handover: waits for a state
    assert node.rejects["unknown_session"] == 1 and not node.early  # the kept state refused
    assert S in node.sessions
    assert [type(m) for m in first_state(node)] == [AdviceRequest]


def test_a_state_before_its_start_is_taken_up_by_the_start(node: LearnerNode) -> None:
    """A start and the robot's first state come from two producers: the router may hand the
    state over first. It is kept, and the start takes it up (the session asks for advice)."""
    assert first_state(node) == [] and S not in node.sessions
    out = control(node, "start", protocol="ex1a", variant="lunaa-bcr", seed=1)
    assert [type(m) for m in out] == [AdviceRequest] and out[0].state_id == 0  # type: ignore[attr-defined]
    assert node.early_taken_up == 1 and not node.early and node.rejects.total == 0


def test_a_kept_state_without_a_start_is_refused_once_too_old(node: LearnerNode) -> None:
    from services.learner.node import EARLY_STATE_MS, EARLY_STATES_KEPT

    first_state(node)
    node.tick(1000.0 + EARLY_STATE_MS - 1)
    assert S in node.early and node.rejects.total == 0
    node.tick(1000.0 + EARLY_STATE_MS)
    assert not node.early and node.rejects["unknown_session"] == 1
    assert control(node, "start", protocol="ex1a") == []  # nothing left to take up
    for i in range(EARLY_STATES_KEPT + 2):  # bounded: the oldest go first, refused
        sid = f"s-many-{i}"
        node.handle(SessionKey(sid, Topic.STATE), State(
            session_id=sid, episode=0, step=0, state_id=0, actions=[0, 1]), 1000.0)
    assert len(node.early) == EARLY_STATES_KEPT and "s-many-0" not in node.early
    assert node.rejects["unknown_session"] == 3


def test_a_duplicate_start_is_ignored_a_different_one_starts_afresh(node: LearnerNode) -> None:
    """The same start again (a re-sent one) keeps the running session and its open request;
    a start naming something else makes the session anew, as before."""
    control(node, "start", protocol="ex1a", variant="lunaa-bcr", seed=1)
    [request] = first_state(node)
    running = node.sessions[S]
    assert control(node, "start", protocol="ex1a", variant="lunaa-bcr", seed=1) == []
    assert node.sessions[S] is running and running.pending is not None
    assert running.pending.request == request and node.duplicate_starts == 1
    control(node, "start", protocol="ex1a", variant="lunaa-bcr", seed=2)
    assert node.sessions[S] is not running and node.duplicate_starts == 1


def test_an_unknown_protocol_rejects_the_start_only(node: LearnerNode) -> None:
    with pytest.raises(Rejected) as err:
        control(node, "start", protocol="no-such-protocol")
    assert err.value.reason == "bad_protocol" and S not in node.sessions


def test_the_variant_is_the_controls_else_the_protocol_files(tmp_path: Path) -> None:
    """The variant a learner runs: the start's (the study server always names the one it
    recorded in the session's row), else the protocol file's ``default_variant`` (ex1a names
    lunaa-cr), else DEFAULT_VARIANT for a lab's file that names none. The learner has no
    default of its own (a setting of one was never read, and would have run a variant no
    session row records)."""
    text = (Path(protocols.__file__).parent / "ex1a.yaml").read_text()
    assert "default_variant: lunaa-cr\n" in text
    (tmp_path / "mine.yaml").write_text(text.replace("name: ex1a", "name: mine").replace(
        "default_variant: lunaa-cr\n", ""))
    n = LearnerNode(None, load_settings(instance="L1", protocol_dir=tmp_path))  # type: ignore[arg-type]
    for protocol, variant, runs in (("ex1a", "t-sc", "t-sc"), ("ex1a", None, "lunaa-cr"),
                                    ("mine", None, DEFAULT_VARIANT)):
        control(n, "start", protocol=protocol, variant=variant)
        assert n.sessions[S].config.variant == runs, (protocol, variant)
        control(n, "stop")
    assert DEFAULT_VARIANT == "lunaa-bcr"  # the last case tells the file's default apart


def test_a_state_put_again_is_ignored_a_new_one_alike_is_not(node: LearnerNode) -> None:
    """A robot puts the state it waits on again, as it was, when its start is sent again: the
    learner that has it asks nothing more; a new state at the same step (a robot that plays
    the episode again) is a new state, as before."""
    control(node, "start", protocol="ex1a", variant="lunaa-bcr", seed=1)
    st = State(session_id=S, episode=0, step=0, state_id=0, actions=[0, 1], timestamp_ms=5.0)
    key = SessionKey(S, Topic.STATE)
    [request] = node.handle(key, st, 1000.0)
    assert node.handle(key, State.model_validate_json(st.model_dump_json()), 1001.0) == []
    assert node.sessions[S].pending is not None
    assert node.sessions[S].pending.request == request
    again = node.handle(key, st.model_copy(update={"timestamp_ms": 6.0}), 1002.0)
    assert [type(m) for m in again] == [AdviceRequest] and again[0] != request


def test_a_start_without_a_state_is_logged_once(node: LearnerNode,
                                                caplog: pytest.LogCaptureFixture) -> None:
    from services.learner.node import NO_STATE_WARN_MS

    control(node, "start", protocol="ex1a")
    started = node.no_state_yet[S]
    node.tick(started + NO_STATE_WARN_MS - 1)
    assert node.stalled_starts == 0
    with caplog.at_level("WARNING", logger="services.learner"):
        node.tick(started + NO_STATE_WARN_MS)
        node.tick(started + 2 * NO_STATE_WARN_MS)
    assert node.stalled_starts == 1 and "no state from its robot" in caplog.text
    control(node, "stop")
    control(node, "start", protocol="ex1a")
    first_state(node)  # a state in time: nothing to say
    assert not node.no_state_yet
