"""One LUNAA learner (Algorithm 1) over tabular states: tables, indicators and action choice.

The agent takes its randomness as explicit uniforms (:class:`Uniforms`) so that the reference
loop, the vectorised engine and the learner service can be fed identical random draws.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Literal, NamedTuple

import numpy as np

from services.learner.config import LunaaConfig
from services.learner.indicators import (
    advice_module_increment,
    behavioural_certainty_update,
    consistency,
    exploration_epsilon,
    rejection_probability,
    retro_optimality,
    self_confidence,
    shared_control_beta,
    trust,
)

Source = Literal["advice", "advice_module", "policy"]

# Columns of one step's block of uniforms; the order is the contract between the reference loop
# and the vectorised engine (see services/learner/engine.py).
U_TEACHER, U_FLIP, U_B, U_REJECT, U_SHARE, U_EPS, U_ACTION, U_START = range(8)
N_UNIFORMS = 8


class Uniforms(NamedTuple):
    """The agent's four draws for one decision, each uniform in [0, 1)."""

    reject: float
    share: float
    eps: float
    action: float

    @classmethod
    def from_row(cls, row: np.ndarray) -> Uniforms:
        return cls(float(row[U_REJECT]), float(row[U_SHARE]), float(row[U_EPS]),
                   float(row[U_ACTION]))


@dataclass(frozen=True)
class Decision:
    """An action and why it was chosen: the explanation the learner publishes."""

    action: int
    source: Source
    advised_action: int | None = None
    rejected: bool = False
    t_h: float | None = None
    t_q: float = 0.0
    beta: float | None = None
    p_reject: float | None = None


@dataclass
class LunaaAgent:
    """Tables of Algorithm 1 for one learner: Q, H, v, Phi, b, R_max, o.

    ``valid[s, a]`` says which actions are possible in s (Algorithm 1, line 1: others get -inf).
    """

    config: LunaaConfig
    valid: np.ndarray
    episode: int = 0
    Q: np.ndarray = field(init=False)
    H: np.ndarray = field(init=False)
    v: np.ndarray = field(init=False)
    b: np.ndarray = field(init=False)
    n_advised: np.ndarray = field(init=False)
    o: np.ndarray = field(init=False)
    history: list[deque[int]] = field(init=False)
    r_max: dict[tuple[int, int], float] = field(init=False)
    xi: list[tuple[int, int]] = field(init=False)

    def __post_init__(self) -> None:
        n_s, n_a = self.valid.shape
        # Line 1: Q = 0 where a is possible in s, else -inf.
        self.Q = np.where(self.valid, 0.0, -np.inf)
        self.H = np.zeros((n_s, n_a))
        # Line 2: visits per state.
        self.v = np.zeros(n_s, dtype=np.int64)
        self.b = np.zeros((n_s, n_a))
        self.n_advised = np.zeros((n_s, n_a), dtype=np.int64)
        self.o = np.ones((n_s, n_a))
        self.history = [deque(maxlen=self.config.n_phi) for _ in range(n_s)]
        self.r_max = {}
        self.xi = []

    def grow(self, n_states: int, n_actions: int) -> None:
        """Enlarge every table to (n_states, n_actions); new entries as Algorithm 1, line 1.

        For services that learn the state and action sets from the robot's messages; new
        actions start impossible until :meth:`set_valid` says otherwise.
        """
        old_s, old_a = self.valid.shape
        if n_states < old_s or n_actions < old_a:
            raise ValueError("tables can only grow")
        shape = (n_states, n_actions)
        self.valid = _enlarged(self.valid, shape, False)
        self.Q = _enlarged(self.Q, shape, -np.inf)
        self.H = _enlarged(self.H, shape, 0.0)
        self.b = _enlarged(self.b, shape, 0.0)
        self.n_advised = _enlarged(self.n_advised, shape, 0)
        self.o = _enlarged(self.o, shape, 1.0)
        self.v = _enlarged(self.v, (n_states,), 0)
        self.history += [deque(maxlen=self.config.n_phi) for _ in range(n_states - old_s)]

    def set_valid(self, s: int, valid_row: np.ndarray) -> None:
        """Declare which actions are possible in s; newly possible ones get Q = 0 (line 1)."""
        newly = valid_row & ~self.valid[s]
        self.Q[s, newly] = 0.0
        self.Q[s, ~valid_row] = -np.inf
        self.valid[s] = valid_row

    # --- indicators and trust -------------------------------------------------------------
    def t_h(self, s: int, a: int) -> float:
        """Trust t_h(s, a), Eq. (10), over the enabled indicators (1.0 for those switched off)."""
        ind = self.config.indicators
        c = consistency(self.history[s], a) if "c" in ind else 1.0
        o = float(self.o[s, a]) if "r" in ind else 1.0
        b = float(self.b[s, a]) if "b" in ind else 1.0
        return trust(c, o, b)

    @property
    def t_q(self) -> float:
        """Self-confidence t_q for the current episode, Eq. (11); 0 for the advice module."""
        if not self.config.self_confidence:
            return 0.0
        return self_confidence(self.episode, self.config.e_start, self.config.slope)

    def advice_module_action(self, s: int) -> int | None:
        """argmax_a H(s, a), ties broken by the larger t_h (then the lower index); None if H = 0."""
        h = self.H[s]
        if not h.any():
            return None
        best = np.flatnonzero(h == h.max())
        if len(best) == 1:
            return int(best[0])
        trusts = [self.t_h(s, int(a)) for a in best]
        return int(best[int(np.argmax(trusts))])

    # --- action selection ----------------------------------------------------------------
    def epsilon_greedy(self, s: int, u: Uniforms, explore: bool = True) -> int:
        """epsilon-greedy on Q with epsilon = 1/sqrt(v(s)), Eq. (13); ties -> lowest index.

        ``explore=False`` is the greedy limit (epsilon = 0), used by evaluation runs."""
        valid = np.flatnonzero(self.valid[s])
        if explore and u.eps < exploration_epsilon(int(self.v[s])):
            return int(valid[int(u.action * len(valid))])
        return int(np.argmax(self.Q[s]))

    def shared_control(self, s: int, u: Uniforms, explore: bool = True) -> Decision:
        """Shared-control policy without advice, Eq. (12)-(13) and Algorithm 1 lines 13-20."""
        t_q = self.t_q
        a_h = self.advice_module_action(s) if self.config.uses_advice else None
        if a_h is None:
            return Decision(self.epsilon_greedy(s, u, explore), "policy", t_q=t_q)
        t_h = self.t_h(s, a_h)
        beta = shared_control_beta(t_h, t_q)
        if u.share < 1.0 - beta:
            return Decision(a_h, "advice_module", t_h=t_h, t_q=t_q, beta=beta)
        return Decision(self.epsilon_greedy(s, u, explore), "policy", t_h=t_h, t_q=t_q,
                        beta=beta)

    def receive_advice(self, s: int, a_h: int, b_i: float = 1.0) -> None:
        """Algorithm 1 lines 9-10: store (s, a_h) in xi_e, update H (9), b (8) and Phi for c (2).

        Variants without the behavioural indicator use b_i = 1 (Sec. III-D).
        """
        if not self.valid[s, a_h]:
            raise ValueError(f"advised action {a_h} is not possible in state {s}")
        if not self.config.uses_b:
            b_i = 1.0
        self.xi.append((s, a_h))
        self.H[s, a_h] += advice_module_increment(b_i, self.config.h_increment_cap)
        self.n_advised[s, a_h] += 1
        self.b[s, a_h] = behavioural_certainty_update(
            float(self.b[s, a_h]), b_i, int(self.n_advised[s, a_h]))
        self.history[s].append(a_h)

    def act(self, s: int, u: Uniforms, advice: tuple[int, float] | None = None) -> Decision:
        """Algorithm 1 lines 7-21 for one step: count the visit, then follow/reject advice or
        act on the shared-control policy. ``advice`` is ``(a_h, b_i)`` or None."""
        self.v[s] += 1  # line 7
        if advice is None or not self.config.uses_advice:
            return self.shared_control(s, u)  # lines 13-20
        a_h, b_i = advice
        self.receive_advice(s, a_h, b_i)  # lines 9-10
        t_h, t_q = self.t_h(s, a_h), self.t_q
        if not self.config.reject_advice:
            return Decision(a_h, "advice", a_h, False, t_h, t_q)
        p_reject = rejection_probability(t_h, t_q)  # line 11, Eq. (14)
        if u.reject < p_reject:
            # Rejected: the agent "instead follows its learned policy", the epsilon-greedy Q.
            return Decision(self.epsilon_greedy(s, u), "policy", a_h, True, t_h, t_q,
                            p_reject=p_reject)
        return Decision(a_h, "advice", a_h, False, t_h, t_q, p_reject=p_reject)

    def eval_action(self, s: int, u: Uniforms, explore: bool) -> int:
        """The shared-control policy (Eq. 13) as evaluation runs use it: no visit is counted;
        ``explore`` keeps epsilon = 1/sqrt(v(s)) in the Q part, otherwise it is greedy."""
        return self.shared_control(s, u, explore).action

    # --- learning ------------------------------------------------------------------------
    def update_q(self, s: int, a: int, r: float, s2: int, terminal: bool) -> None:
        """Q-learning, Eq. (1) (Algorithm 1 line 23); a terminal s2 has value 0."""
        target = r if terminal else r + self.config.gamma * float(np.max(self.Q[s2]))
        self.Q[s, a] += self.config.alpha * (target - self.Q[s, a])

    def end_episode(self, r_xi: float) -> None:
        """Algorithm 1 lines 26-30: R_max for the advised pairs of the episode, o by Eq. (3)."""
        for key in self.xi:  # line 26: keep the highest return seen for (s, a_h)
            if key not in self.r_max or r_xi > self.r_max[key]:
                self.r_max[key] = r_xi
        for s, a in self.xi:  # lines 27-29
            self.o[s, a] = retro_optimality(self.r_max, (s, a))
        self.xi = []
        self.episode += 1  # line 30

    def trust_table(self) -> np.ndarray:
        """t_h(s, argmax H(s, .)) per state, NaN where no advice was ever given."""
        out = np.full(self.H.shape[0], np.nan)
        for s in range(self.H.shape[0]):
            a = self.advice_module_action(s)
            if a is not None:
                out[s] = self.t_h(s, a)
        return out


def _enlarged(a: np.ndarray, shape: tuple[int, ...], fill: float | bool) -> np.ndarray:
    """``a`` in the top-left corner of a new array of ``shape`` filled with ``fill`` (what
    ``np.pad`` does, several times faster for the small tables a session grows state by state)."""
    out = np.full(shape, fill, dtype=a.dtype)
    out[tuple(slice(0, n) for n in a.shape)] = a
    return out
