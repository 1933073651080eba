"""Reference loop: Algorithm 1 line by line, one experiment at a time, on a Gymnasium env.

Readable, slow, and the ground truth the vectorised engine (engine.py) is tested against.
Random draws: each experiment owns a ``numpy.random.Generator``; every training episode takes
one block ``rng.random((M, N_UNIFORMS))`` (one row per step, columns in agent.py), then the
evaluation after it takes ``rng.random((eval_runs, M, N_UNIFORMS))``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.learner.agent import (
    N_UNIFORMS,
    U_B,
    U_FLIP,
    U_START,
    U_TEACHER,
    LunaaAgent,
    Uniforms,
)
from services.learner.config import LunaaConfig
from services.robot_sim.gridworld import GridWorldEnv
from services.robot_sim.teacher import SimulatedTeacher


@dataclass(frozen=True)
class RunSpec:
    """One comparison's budget: episodes E, advice episodes, evaluation runs after each episode."""

    episodes: int = 100
    advice_episodes: int = 20
    eval_runs: int = 50
    eval_explore: bool = False
    """Keep epsilon-greedy exploration in the Q part of evaluation runs (default: greedy Q part;
    the H/Q sharing of Eq. 13 is always kept, which is what makes Fig. 3b fail)."""


def start_state(env: GridWorldEnv, u: float) -> int:
    """Line 5: a random start state, chosen by one uniform."""
    starts = env.tables.start_states
    return int(starts[int(u * len(starts))])


def evaluate(agent: LunaaAgent, env: GridWorldEnv, block: np.ndarray, explore: bool) -> float:
    """Mean return of ``len(block)`` evaluation runs on the agent's shared-control policy."""
    total = 0.0
    for run in block:
        s, _ = env.reset(options={"state": start_state(env, run[0, U_START])})
        for i in range(env.max_steps):
            a = agent.eval_action(s, Uniforms.from_row(run[i]), explore)
            s, r, terminated, truncated, _ = env.step(a)
            total += r
            if terminated or truncated:
                break
    return total / len(block)


def run_experiment(config: LunaaConfig, env: GridWorldEnv, teacher: SimulatedTeacher,
                   spec: RunSpec, rng: np.random.Generator) -> np.ndarray:
    """Algorithm 1 for one experiment; returns the evaluation return after every episode."""
    M = env.max_steps
    agent = LunaaAgent(config, env.tables.valid)  # lines 1-3
    curve = np.empty(spec.episodes)
    while agent.episode < spec.episodes:  # line 4
        block = rng.random((M, N_UNIFORMS))
        s, _ = env.reset(options={"state": start_state(env, block[0, U_START])})  # line 5
        i, r_xi, done = 0, 0.0, False
        while not done and i < M:  # line 6
            row = block[i]
            advice = None
            if config.uses_advice and agent.episode < spec.advice_episodes:  # line 8
                given = teacher.advise(s, row[U_TEACHER], row[U_FLIP], row[U_B])
                advice = (given.action, given.b_i)
            decision = agent.act(s, Uniforms.from_row(row), advice)  # lines 7-21
            s2, r, terminated, truncated, _ = env.step(decision.action)  # line 22
            agent.update_q(s, decision.action, r, s2, terminated)  # line 23
            s, r_xi, i = s2, r_xi + r, i + 1  # line 24
            done = terminated or truncated
        e = agent.episode
        agent.end_episode(r_xi)  # lines 26-30
        block = rng.random((spec.eval_runs, M, N_UNIFORMS))
        curve[e] = evaluate(agent, env, block, spec.eval_explore)
    return curve


def run_experiments(config: LunaaConfig, env: GridWorldEnv, teacher: SimulatedTeacher,
                    spec: RunSpec, seed: int, n_experiments: int) -> np.ndarray:
    """Curves of shape (experiments, episodes); experiment k draws from the k-th child seed."""
    children = np.random.SeedSequence(seed).spawn(n_experiments)
    return np.stack([
        run_experiment(config, env, teacher, spec, np.random.default_rng(child))
        for child in children
    ])
