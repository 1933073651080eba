"""Where the engine's advice comes from: the simulated teacher or recorded sessions, one interface.

Both sources answer, for the experiments ``e`` standing in states ``s`` at one step of an advising
episode, which advice (a_h, b_i) each gets and whether it gets any (Algorithm 1 line 8). The
simulated teacher always advises; recorded advice exists only where a participant gave it, and
a state without it acts on the shared-control policy (lines 13-20). What the engine does with the
advice (lines 9-11, Eq. 14) is written once, in engine.py.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from services.learner.agent import U_B, U_FLIP, U_TEACHER
from services.robot_sim.teacher import AdviceKind, SimulatedTeacher

Floats = NDArray[np.float64]
Ints = NDArray[np.int64]
Bools = NDArray[np.bool_]


@dataclass(frozen=True)
class RecordedAdvice:
    """Recorded advice (a_h, b_i) per (group, episode, state, k), groups being sessions.

    ``count[g, e, s]`` advice were recorded at s in episode e of group g; ``action[g, e, s, k]``
    and ``b_i[g, e, s, k]`` is the k-th of them. Experiment x replays group ``group[x]``: its
    k-th visit of s in episode e gets advice k, the last one again once they run out, and none
    where ``count`` is 0 or e is beyond the recorded episodes.
    """

    action: Ints
    b_i: Floats
    count: Ints
    group: Ints

    def __post_init__(self) -> None:
        if not (self.action.shape == self.b_i.shape and self.action.ndim == 4
                and self.count.shape == self.action.shape[:3] and self.group.ndim == 1):
            raise ValueError("RecordedAdvice: action, b_i (G, E, S, K), count (G, E, S), "
                             "group (n,) do not fit together")

    @property
    def episodes(self) -> int:
        return int(self.count.shape[1])


def advise_many(teacher: SimulatedTeacher, s: Ints, u_wrong: Floats, u_flip: Floats,
                u_b: Floats) -> tuple[Ints, Floats]:
    """SimulatedTeacher.advise for many states at once: advised actions a_h and cues b_i."""
    wrong = teacher.wrong_actions
    if teacher.kind is AdviceKind.CORRECT:
        at_p = np.zeros(s.shape, dtype=bool)
    else:
        at_p = s == teacher.unreliable_state
    pick = np.minimum((u_wrong * len(wrong)).astype(np.int64), len(wrong) - 1)
    action = np.where(at_p, wrong[pick], teacher.correct_action[s])
    certain = np.where(at_p, u_flip < teacher.p_certain_incorrect,
                       u_flip >= teacher.p_uncertain_correct)
    b_i = np.where(certain, 0.8 + 0.2 * u_b, 0.2 * u_b)
    return action.astype(np.int64), b_i


class AdviceSource:
    """Advice for the experiments of one engine run; subclasses say where it comes from."""

    def begin_episode(self, episode: int) -> None:
        """Called before every advising training episode."""

    def advise(self, episode: int, e: Ints, s: Ints, u: Floats) -> tuple[Ints, Floats, Bools]:
        """a_h, b_i and whether there is advice, for experiments ``e`` in states ``s``; ``u`` is
        their rows of uniforms (columns in agent.py). Entries without advice are ignored."""
        raise NotImplementedError


class SimulatedAdvice(AdviceSource):
    """The simulated teacher of Sec. IV-A: advice at every step, drawn from the step's uniforms."""

    def __init__(self, teacher: SimulatedTeacher) -> None:
        self.teacher = teacher

    def advise(self, episode: int, e: Ints, s: Ints, u: Floats) -> tuple[Ints, Floats, Bools]:
        a_h, b_i = advise_many(self.teacher, s, u[:, U_TEACHER], u[:, U_FLIP], u[:, U_B])
        return a_h, b_i, np.ones(len(e), dtype=bool)


class ReplayedAdvice(AdviceSource):
    """Recorded sessions' advice (:class:`RecordedAdvice`); counts each state's visits per
    episode to pick the k-th recorded advice."""

    def __init__(self, advice: RecordedAdvice, n: int, n_s: int) -> None:
        if len(advice.group) != n:
            raise ValueError(f"RecordedAdvice.group has {len(advice.group)} entries for {n} "
                             "experiments")
        self.advice = advice
        self.visits: Ints = np.zeros((n, n_s), dtype=np.int64)

    def begin_episode(self, episode: int) -> None:
        self.visits[:] = 0

    def advise(self, episode: int, e: Ints, s: Ints, u: Floats) -> tuple[Ints, Floats, Bools]:
        adv = self.advice
        if episode >= adv.episodes:
            none = np.zeros(len(e), dtype=bool)
            return np.zeros(len(e), dtype=np.int64), np.ones(len(e)), none
        g = adv.group[e]
        n = adv.count[g, episode, s]
        k = np.minimum(self.visits[e, s], np.maximum(n - 1, 0))
        self.visits[e, s] += 1
        return adv.action[g, episode, s, k], adv.b_i[g, episode, s, k], n > 0
