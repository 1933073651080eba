"""Per-episode internals at the unreliable state P, for explaining docs/REPRODUCTION.md's misses.

Runs the reference loop (services/learner/reference.py) with the random streams of
``lunaa gridworld run`` (same root seed, same blocks; the evaluation blocks are drawn but not
played) and, after every training episode, records at P (means over the experiments):

- ``visit_P``: fraction of training episodes that visit P; ``advice_P``: advices given at P;
  ``reject_rate_P``: rejected / given there; ``p_reject_P``: mean p_reject (Eq. 14) at P;
- ``t_h_wrong``, ``o_wrong``, ``b_wrong``: t_h, o, b of the wrong action at P after the
  episode; ``rmax_wrong_pos``: fraction of experiments whose R_max(P, wrong) > 0 (a goal
  return); ``t_q``;
- ``p_wrong_eval``: probability that the evaluation policy (Eq. 13, greedy Q part) takes the
  wrong action at P;
- ``exp_return``: the exact expected evaluation return of the agent's evaluation policy
  (finite-horizon DP over its stochastic policy, mean over start states): the noise-free
  version of the curve's point; ``exp_return_fixP``: the same with P's action replaced by
  the optimal one; ``loss_P`` = their difference; ``above``/``above_fixP``: fraction of
  experiments whose expected return is >= the primary threshold (90 % of the optimum);
- ``exp_return_Q``: the same for the greedy Q policy alone (what the agent has learned
  itself, the evaluation policy once t_q = 1);
- ``q_best_P``: fraction of experiments whose greedy Q action at P is the optimal one;
  ``v_P``: visits of P so far (Algorithm 1 line 7);
- ``reject_rate_other``: rejected / given advice in the states other than P (correct advice);
- per variant, the median episodes to convergence (primary criterion) of the noise-free
  curves ``exp_return`` and ``exp_return_fixP``: what P's residual wrong action costs.

    .venv/bin/python bench/diagnose_gridworld.py --layout services/robot_sim/layouts/fire.txt \\
        --advice consistent --wrong-action up --variants policy,t-sc,lunaa-cr,lunaa-bcr \\
        --seeds 1,2,3 --json results/diag/fire.json

Prints one table per variant at a few episodes. No timings; figures go to docs/REPRODUCTION.md.
"""

from __future__ import annotations

import argparse
import json
import warnings
from pathlib import Path

import numpy as np

from services.experiments.gridworld import (
    Setting,
    build_world,
    convergence_threshold,
    episodes_to_convergence,
    optimal_expected_return,
    parse_action,
)
from services.learner.agent import (
    N_UNIFORMS,
    U_B,
    U_FLIP,
    U_START,
    U_TEACHER,
    LunaaAgent,
    Uniforms,
)
from services.learner.config import variant_config
from services.learner.reference import RunSpec, start_state
from services.robot_sim.gridworld import GridWorldEnv
from services.robot_sim.teacher import SimulatedTeacher

WINDOW = 5  # the primary criterion's consecutive evaluation points
FIELDS = ("visit_P", "advice_P", "reject_rate_P", "p_reject_P", "t_h_wrong", "o_wrong",
          "b_wrong", "rmax_wrong_pos", "t_q", "p_wrong_eval", "exp_return", "exp_return_fixP",
          "loss_P", "above", "above_fixP", "reject_rate_other", "exp_return_Q",
          "q_best_P", "v_P")


def eval_policy(agent: LunaaAgent) -> np.ndarray:
    """pi[s, a] of the evaluation policy: advice module with 1 - beta, greedy Q with beta."""
    n_s, n_a = agent.Q.shape
    pi = np.zeros((n_s, n_a))
    for s in range(n_s):
        greedy = int(np.argmax(agent.Q[s]))
        a_h = agent.advice_module_action(s) if agent.config.uses_advice else None
        if a_h is None:
            pi[s, greedy] = 1.0
            continue
        beta = max(1.0 - agent.t_h(s, a_h), agent.t_q)
        pi[s, a_h] += 1.0 - beta
        pi[s, greedy] += beta
    return pi


def expected_return(env: GridWorldEnv, pi: np.ndarray) -> float:
    """Exact mean over start states of the expected undiscounted return under ``pi``."""
    t = env.tables
    v = np.sum(pi * np.where(t.terminal, t.reward, 0.0), axis=1)  # last step: truncation pays 0
    for _ in range(t.max_steps - 1):
        v = np.sum(pi * np.where(t.terminal, t.reward, t.reward + v[t.next_state]), axis=1)
    return float(v[t.start_states].mean())


def run_one(variant: str, setting: Setting, threshold: float) -> dict[str, np.ndarray]:
    env, teacher = build_world(setting)
    teacher_: SimulatedTeacher = teacher
    config = variant_config(variant, reject_advice=setting.reject_advice)
    spec: RunSpec = setting.spec()
    P = env.layout.unreliable_state
    wrong = parse_action(setting.wrong_action)
    best_P = int(teacher_.correct_action[P])
    M = env.max_steps
    out = {f: np.zeros((setting.experiments, spec.episodes)) for f in FIELDS}
    children = np.random.SeedSequence(setting.seed).spawn(setting.experiments)
    for k, child in enumerate(children):
        rng = np.random.default_rng(child)
        agent = LunaaAgent(config, env.tables.valid)
        while agent.episode < spec.episodes:
            e = agent.episode
            block = rng.random((M, N_UNIFORMS))
            s, _ = env.reset(options={"state": start_state(env, block[0, U_START])})
            i, r_xi, done = 0, 0.0, False
            visited = given = rejected = given_other = rejected_other = 0
            p_rej: list[float] = []
            while not done and i < M:
                row = block[i]
                advice = None
                if config.uses_advice and e < spec.advice_episodes:
                    adv = teacher_.advise(s, row[U_TEACHER], row[U_FLIP], row[U_B])
                    advice = (adv.action, adv.b_i)
                d = agent.act(s, Uniforms.from_row(row), advice)
                if s == P:
                    visited = 1
                    if advice is not None:
                        given += 1
                        rejected += int(d.rejected)
                        if d.p_reject is not None:
                            p_rej.append(d.p_reject)
                elif advice is not None:
                    given_other += 1
                    rejected_other += int(d.rejected)
                s2, r, terminated, truncated, _ = env.step(d.action)
                agent.update_q(s, d.action, r, s2, terminated)
                s, r_xi, i = s2, r_xi + r, i + 1
                done = terminated or truncated
            agent.end_episode(r_xi)
            rng.random((spec.eval_runs, M, N_UNIFORMS))  # keep the CLI's random stream
            pi = eval_policy(agent)
            er = expected_return(env, pi)
            pi_fix = pi.copy()
            pi_fix[P] = 0.0
            pi_fix[P, best_P] = 1.0
            er_fix = expected_return(env, pi_fix)
            pi_q = np.zeros_like(pi)
            pi_q[np.arange(len(pi)), np.argmax(agent.Q, axis=1)] = 1.0
            row_out = {
                "visit_P": visited, "advice_P": given,
                "reject_rate_P": rejected / given if given else np.nan,
                "p_reject_P": float(np.mean(p_rej)) if p_rej else np.nan,
                "t_h_wrong": agent.t_h(P, wrong) if agent.n_advised[P, wrong] else np.nan,
                "o_wrong": float(agent.o[P, wrong]), "b_wrong": float(agent.b[P, wrong]),
                "rmax_wrong_pos": float(agent.r_max.get((P, wrong), -np.inf) > 0),
                "t_q": agent.t_q, "p_wrong_eval": float(pi[P, wrong]),
                "exp_return": er, "exp_return_fixP": er_fix, "loss_P": er_fix - er,
                "above": float(er >= threshold), "above_fixP": float(er_fix >= threshold),
                "exp_return_Q": expected_return(env, pi_q),
                "q_best_P": float(int(np.argmax(agent.Q[P])) == best_P),
                "v_P": float(agent.v[P]),
                "reject_rate_other": rejected_other / given_other if given_other else np.nan,
            }
            for f, val in row_out.items():
                out[f][k, e] = val
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--layout", default=None)
    ap.add_argument("--advice", default="consistent")
    ap.add_argument("--wrong-action", default="up")
    ap.add_argument("--variants", default="policy,t-sc,lunaa-cr,lunaa-bcr")
    ap.add_argument("--seeds", default="1,2,3")
    ap.add_argument("--experiments", type=int, default=100)
    ap.add_argument("--episodes", type=int, nargs="+", default=[1, 5, 10, 20, 30, 40, 50, 60,
                                                                70, 80, 100])
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    result: dict[str, dict[str, dict[str, list[float]]]] = {}
    for seed in (int(x) for x in args.seeds.split(",")):
        setting = Setting(advice=args.advice, experiments=args.experiments, seed=seed,
                          layout=args.layout, wrong_action=args.wrong_action)
        env, _ = build_world(setting)
        threshold = convergence_threshold(optimal_expected_return(env.tables), 0.9)
        for variant in args.variants.split(","):
            out = run_one(variant, setting, threshold)
            with warnings.catch_warnings():  # NaN columns: no advice at P in those episodes
                warnings.simplefilter("ignore", RuntimeWarning)
                means = {f: np.nanmean(v, axis=0) for f, v in out.items()}
            conv = {f: float(np.median(episodes_to_convergence(out[f], threshold, WINDOW)))
                    for f in ("exp_return", "exp_return_fixP")}
            result.setdefault(f"seed{seed}", {})[variant] = {f: m.tolist() for f, m in
                                                            means.items()}
            result[f"seed{seed}"][variant]["median_convergence"] = conv  # type: ignore[assignment]
            print(f"\n# seed {seed} {variant} (threshold {threshold:.2f}); noise-free median "
                  f"episodes to convergence {conv['exp_return']:g}, with P fixed "
                  f"{conv['exp_return_fixP']:g}; after episode:")
            print("field            " + " ".join(f"{e:>6}" for e in args.episodes))
            for f in FIELDS:
                vals = " ".join(f"{means[f][e - 1]:6.2f}" for e in args.episodes)
                print(f"{f:<16} {vals}")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(result))


if __name__ == "__main__":
    main()
