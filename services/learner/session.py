"""Learner sessions as pure state machines: messages in, messages out, time passed in.

The Zenoh adapter (node.py) feeds every received message and the clock to
:meth:`LearnerSession.handle` / :meth:`LearnerSession.tick` and publishes what they return.
Nothing here does I/O, so the whole decision logic is tested without a bus.
"""

from __future__ import annotations

from array import array
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from services.common.messages import (
    Action,
    Advice,
    AdviceRequest,
    Certainty,
    Handover,
    Message,
    Rejected,
    State,
    TablesReply,
    Transition,
    Trust,
    new_request_id,
)
from services.common.settings import LearnerSettings
from services.learner.agent import Decision, LunaaAgent, Uniforms
from services.learner.config import LunaaConfig

UNIFORMS_AHEAD = 64
"""Uniforms drawn in one go (16 decisions' four each): ``Generator.random(64)`` gives the very
doubles of 16 calls of ``random(4)`` (PCG64 makes one double of each 64-bit output), so the
decisions are the same, and a decision takes its draws from an array instead of a numpy call
(tens of µs on a host whose caches were evicted since the last decision). The node draws the
next block after it has put the decision that used the last one
(:meth:`LearnerSession.draw_ahead`)."""


@dataclass(frozen=True)
class SessionRules:
    """What the protocol decides for the learner."""

    advice_episodes: int | None = 8
    """Advice is asked for in episodes 0 .. advice_episodes-1; None: in every episode."""
    advice_timeout_ms: float | None = 30_000.0
    """Without advice after this long the learner acts on its own (Algorithm 1, no advice);
    None: advice is always awaited."""
    certainty_wait_ms: float = LearnerSettings.model_fields["certainty_wait_ms"].default
    """How long to wait for cue_fusion's b_i after the advice before using b_i = 1 (default:
    the learner settings', 250 ms, the one in effect; declared once there)."""
    n_states: int | None = None
    """States of the protocol's task: a state id at or above is refused (the tables grow
    with the ids they see, so an unbounded id would exhaust memory). None: no bound."""
    n_actions: int | None = None
    """Actions of the protocol's task: an action id at or above is refused. None: no bound."""


def _same(a: State, b: State) -> bool:
    """Whether two states are one message (a copy put again), not two states alike: the same
    step, state and send time."""
    return (a.timestamp_ms == b.timestamp_ms and a.episode == b.episode and a.step == b.step
            and a.state_id == b.state_id and a.actions == b.actions)


@dataclass
class _Pending:
    request: AdviceRequest
    deadline_ms: float | None
    """When the learner acts without advice; None: never."""
    advice: Advice | None = None
    certainty_deadline_ms: float = 0.0


@dataclass
class LearnerSession:
    """One study session's learner: a :class:`LunaaAgent` plus the advice handshake."""

    session_id: str
    config: LunaaConfig
    rules: SessionRules
    seed: int = 0
    expect_certainty: bool = True
    """Whether a cue_fusion service is alive; without it b_i = 1 and decisions say so."""
    paused: bool = False
    agent: LunaaAgent = field(init=False)
    rng: np.random.Generator = field(init=False)
    pending: _Pending | None = None
    certainties: dict[str, Certainty] = field(default_factory=dict)
    last_state: State | None = None
    last_action: Action | None = None
    episode_return: float = 0.0
    decisions: int = 0
    _actions_of: dict[int, list[int]] = field(default_factory=dict, repr=False)
    _drawn: array[float] = field(default_factory=lambda: array("d"), repr=False)
    """Uniforms drawn ahead (:data:`UNIFORMS_AHEAD`); ``_drawn[_next:]`` are still unused."""
    _next: int = field(default=0, repr=False)

    def __post_init__(self) -> None:
        self.agent = LunaaAgent(self.config, np.zeros((0, 0), dtype=bool))
        self.rng = np.random.default_rng(self.seed)

    # --- table capacity: states and actions are learnt from the robot's messages ------------
    def _check_ids(self, states: tuple[int, ...], actions: list[int] | tuple[int, ...]) -> None:
        n_s, n_a = self.rules.n_states, self.rules.n_actions
        if n_s is not None and max(states) >= n_s:
            raise Rejected("state_out_of_range",
                           f"state {max(states)} is not in the task (0..{n_s - 1})")
        if n_a is not None and actions and max(actions) >= n_a:
            raise Rejected("action_out_of_range",
                           f"action {max(actions)} is not in the task (0..{n_a - 1})")

    def _ensure(self, state: int, actions: list[int]) -> None:
        if self._actions_of.get(state) == actions:
            return  # the usual case: a state seen before offers the same actions
        self._check_ids((state,), actions)
        self._actions_of[state] = list(actions)
        a = self.agent
        n_s = max(a.valid.shape[0], state + 1)
        n_a = max(a.valid.shape[1], max(actions) + 1)
        if (n_s, n_a) != a.valid.shape:
            a.grow(n_s, n_a)
        row = np.zeros(n_a, dtype=bool)
        row[actions] = True
        a.set_valid(state, row)

    def _uniforms(self) -> Uniforms:
        """The next four draws of the session's stream (drawn ahead, :data:`UNIFORMS_AHEAD`)."""
        i = self._next
        d = self._drawn
        if i >= len(d):
            self.draw_ahead()
            i, d = 0, self._drawn
        self._next = i + 4
        return Uniforms(d[i], d[i + 1], d[i + 2], d[i + 3])

    def draw_ahead(self) -> None:
        """Draw the next :data:`UNIFORMS_AHEAD` uniforms if those drawn are used up (the node
        calls it after putting what a message led to, so no decision waits for the draw)."""
        if self._next >= len(self._drawn):
            self._drawn = array("d", self.rng.random(UNIFORMS_AHEAD).tobytes())
            self._next = 0

    def _in_advice_phase(self, episode: int) -> bool:
        if not self.config.uses_advice:
            return False
        n = self.rules.advice_episodes
        return n is None or episode < n

    # --- message handling ----------------------------------------------------------------
    def handle(self, msg: Message, now_ms: float) -> list[Message]:
        """React to one decoded message; raise :class:`Rejected` for one that does not fit."""
        if isinstance(msg, State):
            return self._on_state(msg, now_ms)
        if isinstance(msg, Advice):
            return self._on_advice(msg, now_ms)
        if isinstance(msg, Certainty):
            return self._on_certainty(msg, now_ms)
        if isinstance(msg, Transition):
            return self._on_transition(msg)
        return []

    def _on_state(self, msg: State, now_ms: float) -> list[Message]:
        last = self.last_state
        if last is not None and _same(msg, last):
            return []  # the robot put the state it waits on again (a start sent again): had it
        if last is not None and msg.episode == last.episode and msg.step == 0 < last.step:
            # The robot plays this episode again from its start (a restarted robot_sim
            # re-attached): its transitions so far stay learnt (Q), but the interrupted run
            # has no return, so its return and advised pairs (xi) are dropped.
            self.episode_return = 0.0
            self.agent.xi = []
            self.last_action = None
        self._ensure(msg.state_id, msg.actions)
        self.last_state = msg
        self.pending = None
        if self.paused:
            return []
        return self._decide_or_ask(msg, now_ms)

    def _decide_or_ask(self, msg: State, now_ms: float) -> list[Message]:
        if not self._in_advice_phase(msg.episode):
            return [self._decide(msg, None)]
        request = AdviceRequest(
            session_id=self.session_id, request_id=new_request_id(), state_id=msg.state_id,
            options=msg.actions, option_names=msg.action_names, state_name=msg.state_name,
            episode=msg.episode,
            step=msg.step, timeout_ms=self.rules.advice_timeout_ms)
        self.pending = _Pending(request, self._advice_deadline(now_ms))
        return [request]

    def _on_advice(self, msg: Advice, now_ms: float) -> list[Message]:
        p = self.pending
        if p is None or p.request.request_id != msg.request_id:
            raise Rejected("stale_request", f"no pending advice request {msg.request_id!r}")
        if p.advice is not None:
            raise Rejected("duplicate_advice", f"request {msg.request_id!r} already answered")
        if msg.action not in p.request.options:
            raise Rejected("action_not_offered",
                           f"action {msg.action} not among options {p.request.options}")
        p.advice = msg
        if self.expect_certainty and self.config.uses_b and msg.request_id not in self.certainties:
            p.certainty_deadline_ms = now_ms + self.rules.certainty_wait_ms
            return []
        return self._answer_pending()

    def _on_certainty(self, msg: Certainty, now_ms: float) -> list[Message]:
        self.certainties[msg.request_id] = msg
        if len(self.certainties) > 64:  # certainties of long-gone requests
            self.certainties.pop(next(iter(self.certainties)))
        p = self.pending
        if p is not None and p.advice is not None and p.request.request_id == msg.request_id:
            return self._answer_pending()
        return []

    def _answer_pending(self) -> list[Message]:
        p = self.pending
        assert p is not None and p.advice is not None and self.last_state is not None
        certainty = self.certainties.pop(p.request.request_id, None)
        self.pending = None
        return [self._decide(self.last_state, p.advice, certainty, p.request.request_id)]

    def tick(self, now_ms: float) -> list[Message]:
        """Act on expired deadlines: no advice in time, or no certainty in time."""
        p = self.pending
        if p is None or self.paused or self.last_state is None:
            return []
        if p.advice is None and p.deadline_ms is not None and now_ms >= p.deadline_ms:
            self.pending = None
            return [self._decide(self.last_state, None, request_id=p.request.request_id,
                                 timed_out=True)]
        if p.advice is not None and now_ms >= p.certainty_deadline_ms:
            return self._answer_pending()
        return []

    def _advice_deadline(self, now_ms: float) -> float | None:
        timeout = self.rules.advice_timeout_ms
        return None if timeout is None else now_ms + timeout

    def next_deadline_ms(self) -> float | None:
        p = self.pending
        if p is None or self.paused:
            return None
        return p.deadline_ms if p.advice is None else p.certainty_deadline_ms

    def _decide(self, state: State, advice: Advice | None, certainty: Certainty | None = None,
                request_id: str | None = None, timed_out: bool = False) -> Action:
        given = None
        b_i: float | None = None
        b_source: Literal["cue_fusion", "default"] | None = None
        if advice is not None:
            b_i, b_source = (certainty.b_i, "cue_fusion") if certainty else (1.0, "default")
            given = (advice.action, b_i)
        d: Decision = self.agent.act(state.state_id, self._uniforms(), given)
        self.decisions += 1
        action = Action(
            session_id=self.session_id, request_id=request_id, episode=state.episode,
            step=state.step, state_id=state.state_id, action=d.action, source=d.source,
            advised_action=d.advised_action, rejected=d.rejected, t_h=d.t_h, t_q=d.t_q,
            beta=d.beta, p_reject=d.p_reject, b_i=b_i, b_i_source=b_source,
            advice_timed_out=timed_out)
        self.last_action = action
        return action

    def _on_transition(self, msg: Transition) -> list[Message]:
        last = self.last_action
        if last is None or (last.state_id, last.action) != (msg.state_id, msg.action):
            raise Rejected("unexpected_transition",
                           f"transition for state {msg.state_id} action {msg.action} does not "
                           "follow the learner's last action")
        s2 = msg.next_state_id
        self._check_ids((s2,), ())
        if s2 >= self.agent.valid.shape[0]:
            self.agent.grow(s2 + 1, self.agent.valid.shape[1])
        # A next state never seen has Q = 0 for all its actions (Algorithm 1, line 1): value 0.
        unseen = not self.agent.valid[s2].any()
        self.agent.update_q(msg.state_id, msg.action, msg.reward, s2, msg.done or unseen)
        self.episode_return += msg.reward
        self.last_action = None
        if not (msg.done or msg.truncated):
            return []
        self.agent.end_episode(self.episode_return)
        self.episode_return = 0.0
        return [self.trust_message(msg.episode)]

    # --- explanation --------------------------------------------------------------------
    def trust_message(self, episode: int) -> Trust:
        agent = self.agent
        advised = [agent.advice_module_action(s) for s in range(agent.H.shape[0])]
        return Trust(session_id=self.session_id, episode=episode,
                     trust=[None if a is None else agent.t_h(s, a) for s, a in enumerate(advised)],
                     advised_actions=advised, t_q=agent.t_q)

    def tables(self) -> TablesReply:
        q = np.where(np.isfinite(self.agent.Q), self.agent.Q, -1e308)
        return TablesReply(session_id=self.session_id, episode=self.agent.episode,
                           q=q.tolist(), h=self.agent.H.tolist(),
                           trust=self.trust_message(self.agent.episode).trust,
                           t_q=self.agent.t_q, variant=self.config.variant)

    def take_up(self, h: Handover, now_ms: float) -> list[Message]:
        """Take the session up at the step its robot waits on (a resume's handover, for a
        learner that did not hold the session): no ``state`` is sent again. A pending request
        is answered under its own id: asked again on the tablet, or, with advice given while
        no learner was alive, acted on now (after the certainty wait, as any advice)."""
        state = h.state
        self._ensure(state.state_id, state.actions)
        self.last_state, self.pending, self.last_action = state, None, None
        if h.request is None:
            return [] if self.paused else self._decide_or_ask(state, now_ms)
        self.pending = _Pending(h.request, self._advice_deadline(now_ms))
        if h.certainty is not None:
            self.certainties[h.request.request_id] = h.certainty
        if h.advice is not None:
            return self._on_advice(h.advice, now_ms)
        return [] if self.paused else [h.request]

    def pause(self) -> None:
        self.paused = True

    def resume(self, now_ms: float, *, ask_again: bool = True,
               handover: Handover | None = None) -> list[Message]:
        """Continue; a state that arrived while paused is answered now. An open advice request
        gets its whole timeout again and is sent again (``ask_again=False``: not sent again,
        e.g. after a recorder gap, when it is in the record and the tablet has it), unless
        the resume's ``handover`` has advice recorded for it that never reached this learner
        (written ahead by a study server killed before it put it on the bus): that is acted on
        now, as the tablet, which saw it acknowledged, does not ask again."""
        self.paused = False
        if self.last_state is not None and self.last_action is None:
            p = self.pending
            if (p is not None and p.advice is None and handover is not None
                    and handover.advice is not None and handover.request is not None
                    and handover.request.request_id == p.request.request_id):
                if handover.certainty is not None:
                    self.certainties.setdefault(p.request.request_id, handover.certainty)
                return self._on_advice(handover.advice, now_ms)
            if self.pending is not None:
                self.pending.deadline_ms = self._advice_deadline(now_ms)
                return [self.pending.request] if ask_again else []
            return self._decide_or_ask(self.last_state, now_ms)
        return []
