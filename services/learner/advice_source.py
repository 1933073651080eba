"""Where the engine's advice comes from: the simulated teacher or recorded sessions, one interface.

Both become one :class:`~services.learner.kernels.AdviceArrays`, from which kernels.advice answers,
for experiment x in state s at one step of an advising episode, whether there is advice and which
(a_h, b_i) (Algorithm 1 line 8). The simulated teacher always advises; recorded advice exists only
where a participant gave it, and a state without it acts on the shared-control policy (lines
13-20). What the engine does with the advice (lines 9-11, Eq. 14) is written once, in
kernels.train_episode.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from services.learner.kernels import RECORDED, SIMULATED, AdviceArrays
from services.robot_sim.teacher import AdviceKind, SimulatedTeacher

Floats = NDArray[np.float64]
Ints = NDArray[np.int64]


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


class AdviceSource:
    """Advice for the experiments of one engine run; subclasses say where it comes from."""

    def arrays(self, n: int, n_s: int) -> AdviceArrays:
        """The source as the kernels read it, for n experiments over n_s states."""
        raise NotImplementedError


class SimulatedAdvice(AdviceSource):
    """The simulated teacher of Sec. IV-A: advice at every step, drawn from the step's uniforms
    (kernels.advice is SimulatedTeacher.advise)."""

    def __init__(self, teacher: SimulatedTeacher) -> None:
        self.teacher = teacher

    def arrays(self, n: int, n_s: int) -> AdviceArrays:
        t = self.teacher
        p = -1 if t.kind is AdviceKind.CORRECT else int(t.unreliable_state)
        return AdviceArrays(
            SIMULATED, _ints(t.correct_action), _ints(t.wrong_actions), p,
            float(t.p_uncertain_correct), float(t.p_certain_incorrect),
            np.zeros((1, 0, 1, 1), dtype=np.int64), np.zeros((1, 0, 1, 1)),
            np.zeros((1, 0, 1), dtype=np.int64), np.zeros(n, dtype=np.int64),
            np.zeros((n, n_s), dtype=np.int64))


class ReplayedAdvice(AdviceSource):
    """Recorded sessions' advice (:class:`RecordedAdvice`); the kernels count each state's
    visits per episode to pick the k-th recorded advice."""

    def __init__(self, advice: RecordedAdvice) -> None:
        self.advice = advice

    def arrays(self, n: int, n_s: int) -> AdviceArrays:
        adv = self.advice
        if len(adv.group) != n:
            raise ValueError(f"RecordedAdvice.group has {len(adv.group)} entries for {n} "
                             "experiments")
        return AdviceArrays(
            RECORDED, np.zeros(n_s, dtype=np.int64), np.zeros(1, dtype=np.int64), -1, 0.0, 0.0,
            _ints(adv.action), np.ascontiguousarray(adv.b_i, dtype=np.float64),
            _ints(adv.count), _ints(adv.group), np.zeros((n, n_s), dtype=np.int64))


def _ints(a: NDArray[np.generic]) -> Ints:
    return np.ascontiguousarray(a, dtype=np.int64)
