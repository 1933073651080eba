"""The simulated teacher of Sec. IV-A: correct advice everywhere but the purple state P."""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from services.robot_sim.gridworld import Action, Tables, optimal_actions


class AdviceKind(StrEnum):
    """What the teacher advises at P: optimal, random wrong, or one fixed wrong action."""

    CORRECT = "correct"
    INCONSISTENT = "inconsistent"
    CONSISTENT = "consistent"


@dataclass(frozen=True)
class TeacherAdvice:
    action: int
    b_i: float
    correct: bool


@dataclass(frozen=True)
class SimulatedTeacher:
    """Advice and behavioural certainty b_i for one gridworld.

    - Correct advice is one fixed optimal action per state (the first optimal one in
      :class:`Action` order), so correct advice is consistent.
    - At P: ``inconsistent`` draws uniformly among the actions that are not optimal there;
      ``consistent`` always gives ``wrong_action`` (default UP, refused if optimal at P).
    - b_i ~ U[0.8, 1.0] when the teacher is certain, U[0, 0.2] when uncertain. Correct advice is
      uncertain with probability ``p_uncertain_correct`` (false negative), incorrect advice is
      certain with probability ``p_certain_incorrect`` (false positive); both 0.05 by default.

    The teacher is deterministic given its uniforms: :meth:`advise` takes three draws in [0, 1)
    (which wrong action, certainty flip, certainty value), so the reference loop and the
    vectorised engine can feed it the same random numbers.
    """

    correct_action: np.ndarray
    wrong_actions: np.ndarray
    unreliable_state: int
    kind: AdviceKind = AdviceKind.INCONSISTENT
    p_uncertain_correct: float = 0.05
    p_certain_incorrect: float = 0.05

    @classmethod
    def for_tables(cls, tables: Tables, unreliable_state: int, kind: AdviceKind | str,
                   wrong_action: int = Action.UP, gamma: float = 0.98,
                   p_uncertain_correct: float = 0.05,
                   p_certain_incorrect: float = 0.05) -> SimulatedTeacher:
        kind = AdviceKind(kind)
        optimal = optimal_actions(tables, gamma)
        n_a = tables.next_state.shape[1]
        correct = np.array([acts[0] if acts else 0 for acts in optimal], dtype=np.int64)
        at_p = optimal[unreliable_state]
        if kind is AdviceKind.CONSISTENT:
            if not 0 <= wrong_action < n_a:
                raise ValueError(f"wrong action {wrong_action} is not an action (0..{n_a - 1})")
            if wrong_action in at_p:
                names = ", ".join(Action(a).name.lower() for a in at_p)
                raise ValueError(
                    f"wrong action {Action(wrong_action).name.lower()!r} is optimal at P "
                    f"(optimal there: {names}); pick another"
                )
            wrong = np.array([wrong_action], dtype=np.int64)
        else:
            wrong = np.array([a for a in range(n_a) if a not in at_p], dtype=np.int64)
        for p in (p_uncertain_correct, p_certain_incorrect):
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"probability {p} outside [0, 1]")
        return cls(correct, wrong, unreliable_state, kind, p_uncertain_correct,
                   p_certain_incorrect)

    def advise(self, s: int, u_wrong: float, u_flip: float, u_b: float) -> TeacherAdvice:
        """Advice and certainty for state ``s`` from three uniforms in [0, 1)."""
        if s == self.unreliable_state and self.kind is not AdviceKind.CORRECT:
            action = int(self.wrong_actions[int(u_wrong * len(self.wrong_actions))])
            correct = False
            certain = u_flip < self.p_certain_incorrect
        else:
            action = int(self.correct_action[s])
            correct = True
            certain = u_flip >= self.p_uncertain_correct
        b_i = 0.8 + 0.2 * u_b if certain else 0.2 * u_b
        return TeacherAdvice(action, b_i, correct)
