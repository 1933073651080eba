"""The learner's session state machine, without a bus: advice handshake, timeouts, rejects."""

from __future__ import annotations

import numpy as np
import pytest

from services.common.messages import (
    Action,
    Advice,
    AdviceRequest,
    Certainty,
    Control,
    Handover,
    Rejected,
    State,
    Transition,
    Trust,
)
from services.learner.config import variant_config
from services.learner.session import UNIFORMS_AHEAD, LearnerSession, SessionRules

SID = "s-test"


def state(episode: int = 0, step: int = 0, s: int = 0, actions: list[int] | None = None) -> State:
    return State(session_id=SID, episode=episode, step=step, state_id=s,
                 actions=actions or [0, 1, 2])


def session(variant: str = "lunaa-bcr", advice_episodes: int | None = 1,
            expect_certainty: bool = True, **kw: object) -> LearnerSession:
    return LearnerSession(SID, variant_config(variant, **kw),  # type: ignore[arg-type]
                          SessionRules(advice_episodes=advice_episodes, advice_timeout_ms=1000,
                                       certainty_wait_ms=100), seed=3,
                          expect_certainty=expect_certainty)


def test_advice_followed_with_certainty_from_cue_fusion() -> None:
    ls = session()
    (req,) = ls.handle(state(), 0.0)
    assert isinstance(req, AdviceRequest) and req.options == [0, 1, 2]
    assert ls.handle(Advice(session_id=SID, request_id=req.request_id, action=2,
                            response_time_ms=900), 10.0) == []  # waits for b_i
    assert ls.next_deadline_ms() == 110.0
    (act,) = ls.handle(Certainty(session_id=SID, request_id=req.request_id, b_i=0.05,
                                 pool="rt_only"), 20.0)
    assert isinstance(act, Action)
    assert (act.action, act.source, act.advised_action, act.b_i) == (2, "advice", 2, 0.05)
    assert act.b_i_source == "cue_fusion"
    assert ls.agent.H[0, 2] == pytest.approx(0.05)  # Eq. (9): min(0.1, b_i)


def test_without_cue_fusion_b_i_is_one_and_said_so() -> None:
    ls = session(expect_certainty=False)
    (req,) = ls.handle(state(), 0.0)
    (act,) = ls.handle(Advice(session_id=SID, request_id=req.request_id, action=1,
                              response_time_ms=500), 5.0)
    assert (act.b_i, act.b_i_source) == (1.0, "default")


def test_certainty_timeout_falls_back_to_default() -> None:
    ls = session()
    (req,) = ls.handle(state(), 0.0)
    ls.handle(Advice(session_id=SID, request_id=req.request_id, action=1,
                     response_time_ms=500), 5.0)
    assert ls.tick(50.0) == []
    (act,) = ls.tick(105.0)
    assert act.b_i_source == "default" and act.action == 1


def test_advice_timeout_acts_on_its_own() -> None:
    ls = session()
    (req,) = ls.handle(state(), 0.0)
    (act,) = ls.tick(1000.0)
    assert act.advice_timed_out and act.source == "policy" and act.request_id == req.request_id
    with pytest.raises(Rejected, match="stale_request"):
        ls.handle(Advice(session_id=SID, request_id=req.request_id, action=1,
                         response_time_ms=5), 1001.0)


def test_without_a_timeout_advice_is_awaited_through_pause_and_resume() -> None:
    ls = LearnerSession(SID, variant_config("lunaa-cr"),
                        SessionRules(advice_episodes=1, advice_timeout_ms=None), seed=3)
    (req,) = ls.handle(state(), 0.0)
    assert isinstance(req, AdviceRequest) and req.timeout_ms is None
    assert ls.next_deadline_ms() is None and ls.tick(1e12) == []
    ls.pause()
    (again,) = ls.resume(5e11)
    assert again.request_id == req.request_id and ls.next_deadline_ms() is None
    (act,) = ls.handle(Advice(session_id=SID, request_id=req.request_id, action=1,
                              response_time_ms=4e11), 1e12)
    assert act.source == "advice" and not act.advice_timed_out


def test_bad_advice_is_rejected_and_session_goes_on() -> None:
    ls = session(expect_certainty=False)
    (req,) = ls.handle(state(actions=[0, 1]), 0.0)
    with pytest.raises(Rejected, match="action_not_offered"):
        ls.handle(Advice(session_id=SID, request_id=req.request_id, action=3,
                         response_time_ms=5), 1.0)
    with pytest.raises(Rejected, match="stale_request"):
        ls.handle(Advice(session_id=SID, request_id="other", action=0, response_time_ms=5), 1.0)
    (act,) = ls.handle(Advice(session_id=SID, request_id=req.request_id, action=0,
                              response_time_ms=5), 2.0)
    assert act.action == 0


def test_transition_learns_and_episode_end_publishes_trust() -> None:
    ls = session(advice_episodes=None, expect_certainty=False)
    (req,) = ls.handle(state(s=0, actions=[0, 1]), 0.0)
    (act,) = ls.handle(Advice(session_id=SID, request_id=req.request_id, action=1,
                              response_time_ms=5), 1.0)
    with pytest.raises(Rejected, match="unexpected_transition"):
        ls.handle(Transition(session_id=SID, episode=0, step=0, state_id=0, action=0,
                             reward=1, next_state_id=4, done=False), 2.0)
    (trust,) = ls.handle(Transition(session_id=SID, episode=0, step=0, state_id=0, action=1,
                                    reward=10, next_state_id=4, done=True), 2.0)
    assert isinstance(trust, Trust) and trust.trust[0] == pytest.approx(1.0)
    assert ls.agent.Q[0, 1] == pytest.approx(1.0)  # alpha * r, terminal
    assert ls.agent.episode == 1
    tables = ls.tables()
    assert len(tables.q) == len(tables.trust) == 5


def test_after_the_advice_phase_the_learner_decides_alone() -> None:
    ls = session(advice_episodes=1)
    (act,) = ls.handle(state(episode=1), 0.0)
    assert isinstance(act, Action) and act.request_id is None


def test_pause_holds_decisions_until_resume() -> None:
    ls = session(advice_episodes=0)
    ls.pause()
    assert ls.handle(state(), 0.0) == []
    (act,) = ls.resume(5.0)
    assert isinstance(act, Action)


def test_rejection_where_the_protocol_allows_it() -> None:
    ls = session("lunaa-c", advice_episodes=None, expect_certainty=False, reject_advice=True)
    # Two different advices in one state: c = 0 for both, so p_reject = 1 (Eq. 14).
    for a in (0, 1):
        (req,) = ls.handle(state(actions=[0, 1, 2]), 0.0)
        (act,) = ls.handle(Advice(session_id=SID, request_id=req.request_id, action=a,
                                  response_time_ms=5), 1.0)
        ls.handle(Transition(session_id=SID, episode=0, step=0, state_id=0, action=act.action,
                             reward=-1, next_state_id=0, done=False), 2.0)
    assert act.rejected and act.p_reject == 1.0 and act.source == "policy"


def test_an_episode_played_again_from_its_start_drops_the_interrupted_run() -> None:
    """A restarted robot_sim re-attaches by playing the episode again: the learner keeps what
    it learnt (Q) but not the interrupted run's return and advised pairs."""
    ls = session(advice_episodes=None, expect_certainty=False)
    (req,) = ls.handle(state(s=0, actions=[0, 1]), 0.0)
    ls.handle(Advice(session_id=SID, request_id=req.request_id, action=1, response_time_ms=5),
              1.0)
    ls.handle(Transition(session_id=SID, episode=0, step=0, state_id=0, action=1, reward=-1,
                         next_state_id=2, done=False), 2.0)
    (req,) = ls.handle(state(step=1, s=2, actions=[0, 1]), 3.0)
    ls.handle(Advice(session_id=SID, request_id=req.request_id, action=0, response_time_ms=5),
              4.0)  # acted on; the robot dies before the transition
    assert ls.episode_return == -1 and len(ls.agent.xi) == 2
    q = ls.agent.Q.copy()
    (req,) = ls.handle(state(step=0, s=0, actions=[0, 1]), 5.0)  # episode 0 again
    assert isinstance(req, AdviceRequest) and (req.episode, req.step) == (0, 0)
    assert ls.episode_return == 0 and ls.agent.xi == [] and ls.last_action is None
    assert np.array_equal(ls.agent.Q, q)
    # the same state published again at a later step (a plain re-attach) changes nothing
    ls.handle(Advice(session_id=SID, request_id=req.request_id, action=1, response_time_ms=5),
              6.0)
    assert len(ls.agent.xi) == 1
    ls.handle(state(step=0, s=0, actions=[0, 1]), 7.0)
    assert len(ls.agent.xi) == 1


def test_ids_beyond_the_task_are_refused_and_tables_do_not_grow() -> None:
    ls = LearnerSession(SID, variant_config("lunaa-bcr"),
                        SessionRules(advice_episodes=0, n_states=12, n_actions=5), seed=3)
    with pytest.raises(Rejected) as info:
        ls.handle(state(s=10**8), 0.0)
    assert info.value.reason == "state_out_of_range"
    with pytest.raises(Rejected) as info:
        ls.handle(state(s=0, actions=[0, 10**8]), 0.0)
    assert info.value.reason == "action_out_of_range"
    assert ls.agent.Q.size == 0  # nothing grown
    (act,) = ls.handle(state(s=11, actions=[0, 4]), 0.0)  # the task's last ids are fine
    assert ls.agent.Q.shape == (12, 5)
    with pytest.raises(Rejected) as info:
        ls.handle(Transition(session_id=SID, episode=0, step=0, state_id=11, action=act.action,
                             reward=0, next_state_id=12, done=False), 1.0)
    assert info.value.reason == "state_out_of_range" and ls.agent.Q.shape == (12, 5)


def test_take_up_a_handed_over_step_without_the_state_again() -> None:
    """A learner taking a session over (a resume's handover) decides the step the robot waits
    on: the pending request is asked again under its own id and answered once; the advice
    given while no learner was alive is acted on at once; a step never asked is asked."""
    st = state(episode=0, step=2, s=1)
    req = AdviceRequest(session_id=SID, request_id="r-old", state_id=1, options=[0, 1, 2],
                        episode=0, step=2)
    ls = session()
    assert ls.take_up(Handover(state=st, request=req), 0.0) == [req]  # the same request
    (act,) = ls.handle(Advice(session_id=SID, request_id="r-old", action=2,
                              response_time_ms=900), 5.0) + ls.tick(200.0)
    assert (act.request_id, act.episode, act.step, act.action) == ("r-old", 0, 2, 2)
    with pytest.raises(Rejected, match="stale_request"):  # one action per request
        ls.handle(Advice(session_id=SID, request_id="r-old", action=1, response_time_ms=9), 6.0)

    given = Advice(session_id=SID, request_id="r-old", action=1, response_time_ms=700)
    certainty = Certainty(session_id=SID, request_id="r-old", b_i=0.4, pool="rt_only")
    (act,) = session().take_up(Handover(state=st, request=req, advice=given,
                                        certainty=certainty), 0.0)
    assert (act.request_id, act.advised_action, act.b_i, act.b_i_source) == (
        "r-old", 1, 0.4, "cue_fusion")

    (asked,) = session().take_up(Handover(state=st), 0.0)
    assert isinstance(asked, AdviceRequest) and (asked.episode, asked.step) == (0, 2)
    (alone,) = session(advice_episodes=0).take_up(Handover(state=st), 0.0)
    assert isinstance(alone, Action) and alone.request_id is None


def test_a_resume_acts_on_recorded_advice_the_learner_never_heard() -> None:
    """The learner holds the session with its request open; the resume's handover has advice
    recorded for that request (a study server wrote it ahead and was killed before its put):
    it is acted on, once; a handover of another request, or none, asks again as before."""
    ls = session(variant="lunaa-cr")
    (req,) = ls.handle(state(), 0.0)
    assert isinstance(req, AdviceRequest)
    given = Advice(session_id=SID, request_id=req.request_id, action=1, response_time_ms=800)
    ls.pause()
    assert ls.resume(1.0, handover=Handover(state=state())) == [req]  # no advice: asked again
    ls.pause()
    (act,) = ls.resume(2.0, handover=Handover(state=state(), request=req, advice=given))
    assert (act.request_id, act.advised_action) == (req.request_id, 1)
    with pytest.raises(Rejected, match="stale_request"):  # its bus copy, if it comes
        ls.handle(given, 3.0)


def test_a_handover_must_agree_with_itself() -> None:
    st = state(episode=0, step=2, s=1)
    other = AdviceRequest(session_id=SID, request_id="r", state_id=1, options=[0, 1, 2],
                          episode=0, step=3)
    with pytest.raises(ValueError, match="not for its state"):
        Handover(state=st, request=other)
    with pytest.raises(ValueError, match="not for its request"):
        Handover(state=st, advice=Advice(session_id=SID, request_id="r", action=0,
                                         response_time_ms=1))
    with pytest.raises(ValueError, match="only a resume"):
        Control(session_id=SID, command="pause", handover=Handover(state=st))
    with pytest.raises(ValueError, match="another session"):
        Control(session_id="s-other", command="resume", handover=Handover(state=st))


def test_uniforms_drawn_ahead_are_the_stream_of_four_at_a_time() -> None:
    # The decisions' draws come in blocks (UNIFORMS_AHEAD, refilled by draw_ahead after a put
    # or when used up): they must be the very doubles of one random(4) call per decision.
    ls = session()
    ref = np.random.default_rng(3)
    for i in range(3 * UNIFORMS_AHEAD // 4 + 5):
        if i % 3 == 0:
            ls.draw_ahead()  # what the node does after each message: no draw out of order
        assert tuple(ls._uniforms()) == tuple(ref.random(4).tolist()), i
