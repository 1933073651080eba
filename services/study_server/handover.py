"""Where a session stands in its record: the step its robot waits on, for a resume's handover
(docs/PROTOCOL.md, resume and take-over) and for advice written ahead by a server that was
killed before it put it on the bus (:meth:`services.study_server.bridge.Bridge.start`)."""

from __future__ import annotations

from typing import Any

from services.common.messages import Advice, AdviceRequest, Certainty, Handover, State
from storage import repo
from storage.models import Event, StudySession

HANDOVER_LOOKBACK = 64
"""Recorded requests, advice, certainties and actions looked at for a resume's handover (a
step has one of each; a request may be recorded just before its state)."""

_STEP_TOPICS = ("advice_request", "advice", "certainty", "action")


def resumed_at(db: Any, s: StudySession) -> tuple[int | None, Handover | None]:
    """From the record: the episode of the session's last state, so that a robot_sim restarted
    while the session was paused re-attaches there (docs/OPERATIONS.md), and the handover for
    a learner that does not hold the session: that state unless an action answered it, its
    pending request, and the advice and certainty recorded for that request."""
    episode, handover, _ = _at_last_state(db, s)
    return episode, handover


def unanswered_advice(db: Any, s: StudySession) -> Event | None:
    """The recorded advice of the session's pending request (its last state's, which no action
    answered), if there is one: a learner may never have heard it."""
    _, handover, recent = _at_last_state(db, s)
    if handover is None or handover.advice is None or handover.request is None:
        return None
    rid = handover.request.request_id
    return next((e for e in reversed(recent) if e.topic == "advice"
                 and e.payload.get("request_id") == rid), None)


def _at_last_state(db: Any, s: StudySession) -> tuple[int | None, Handover | None, list[Event]]:
    last = repo.last_event(db, session_id=s.id, topic="state")
    if last is None:
        return None, None, []
    episode = last.payload.get("episode")
    episode = episode if isinstance(episode, int) and episode >= 0 else None
    try:
        state = State.model_validate(last.payload)
    except ValueError:  # recorded by an older version, or not ours: no handover
        return episode, None, []
    recent = repo.latest_events(db, session_id=s.id, n=HANDOVER_LOOKBACK, topics=_STEP_TOPICS)
    return episode, handover_at(state, [(e.topic, e.payload) for e in recent]), recent


def handover_at(state: State, recent: list[tuple[str, dict[str, Any]]]) -> Handover | None:
    """The handover at ``state`` from the recorded events after (and just before) it: None
    when an action answered it (the robot sends the next state to whoever serves it)."""
    at = (state.episode, state.step)

    def of(topic: str) -> list[dict[str, Any]]:
        return [p for t, p in recent if t == topic]

    if any((a.get("episode"), a.get("step"), a.get("state_id")) == (*at, state.state_id)
           for a in of("action")):
        return None
    asked = [r for r in of("advice_request") if (r.get("episode"), r.get("step")) == at
             and r.get("state_id") == state.state_id]
    if not asked:
        return Handover(state=state)
    rid = asked[-1].get("request_id")
    advice = [a for a in of("advice") if a.get("request_id") == rid]
    certainty = [c for c in of("certainty") if c.get("request_id") == rid]
    try:
        return Handover(state=state, request=AdviceRequest.model_validate(asked[-1]),
                        advice=Advice.model_validate(advice[-1]) if advice else None,
                        certainty=Certainty.model_validate(certainty[-1]) if certainty
                        else None)
    except ValueError:  # a recorded part that no longer validates: the state alone
        return Handover(state=state)
