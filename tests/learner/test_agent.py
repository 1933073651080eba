"""Algorithm 1 behaviours of LunaaAgent, and the named variants of config.variant_config."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from services.learner import config as config_module
from services.learner.agent import LunaaAgent, Uniforms
from services.learner.config import LunaaConfig, all_variants, variant_config
from services.learner.indicators import consistency

N_S, N_A = 6, 4
ALL_VALID = np.ones((N_S, N_A), dtype=bool)
ADVICE_VARIANTS = [v for v in all_variants() if v != "policy"]


def make(variant: str, valid: np.ndarray = ALL_VALID, **kw: object) -> LunaaAgent:
    return LunaaAgent(variant_config(variant, **kw), valid.copy())  # type: ignore[arg-type]


def u(reject: float = 0.5, share: float = 0.5, eps: float = 0.999, action: float = 0.0
      ) -> Uniforms:
    """Default draws: no exploration once v(s) > 1 (eps = 0.999 >= 1/sqrt(v))."""
    return Uniforms(reject, share, eps, action)


def greedy_state(agent: LunaaAgent, s: int, best: int, visits: int = 100) -> None:
    """Make ``best`` the greedy Q action in s and exploration negligible there."""
    agent.Q[s] = np.where(agent.valid[s], -1.0, -np.inf)
    agent.Q[s, best] = 5.0
    agent.v[s] = visits


# --- line 1: Q init, epsilon-greedy over possible actions -----------------------------------------
def test_q_init_minus_inf_for_impossible_actions_and_never_chosen() -> None:
    valid = ALL_VALID.copy()
    valid[2, [0, 3]] = False
    agent = make("lunaa-bcr", valid)
    assert np.all(agent.Q[valid] == 0.0)
    assert np.all(np.isneginf(agent.Q[~valid]))
    chosen = {agent.epsilon_greedy(2, u(eps=0.0, action=x)) for x in np.linspace(0, 0.999, 50)}
    assert chosen == {1, 2}  # uniform exploration only over the possible actions
    agent.Q[2, 1], agent.Q[2, 2] = -50.0, -60.0
    assert agent.epsilon_greedy(2, u(eps=0.999), explore=False) == 1
    with pytest.raises(ValueError, match="not possible"):
        agent.receive_advice(2, 0, 1.0)


def test_exploration_draw_is_uniform_over_valid_actions() -> None:
    agent = make("policy")
    picks = [agent.epsilon_greedy(0, u(eps=0.0, action=x)) for x in (np.arange(400) + 0.5) / 400]
    assert np.bincount(picks, minlength=N_A).tolist() == [100, 100, 100, 100]


def test_greedy_ties_go_to_lowest_index() -> None:
    agent = make("policy")
    agent.Q[0] = [0.0, 3.0, 3.0, 1.0]
    assert agent.epsilon_greedy(0, u(), explore=False) == 1


# --- line 7: the visit is counted before acting ---------------------------------------------------
def test_visit_counted_before_epsilon_is_computed() -> None:
    agent = make("policy")
    greedy_state(agent, 0, best=2, visits=3)
    # After counting, v = 4 and epsilon = 0.5, so eps = 0.55 is greedy; counted after acting
    # (v = 3, epsilon = 0.577) the same draw would explore and pick action 0.
    d = agent.act(0, u(eps=0.55, action=0.0))
    assert agent.v[0] == 4
    assert d.action == 2 and d.source == "policy"
    d = agent.act(0, u(eps=0.49, action=0.0))  # v = 5, epsilon = 0.447: still greedy
    assert d.action == 2
    agent.v[0] = 0
    d = agent.act(0, u(eps=0.99, action=0.0))  # v = 1, epsilon = 1: always explores
    assert agent.v[0] == 1 and d.action == 0


def test_every_act_counts_one_visit_also_with_advice() -> None:
    agent = make("lunaa-bcr")
    for k in range(5):
        agent.act(3, u(), advice=(1, 0.9))
        assert agent.v[3] == k + 1
    assert agent.v.sum() == 5


# --- lines 8-11: advice given ---------------------------------------------------------------------
@pytest.mark.parametrize("variant", ADVICE_VARIANTS)
def test_advice_followed_when_rejection_is_off(variant: str) -> None:
    agent = make(variant)
    agent.episode = 1000  # t_q = 1 for every variant with self-confidence
    greedy_state(agent, 0, best=3)
    for b_i in (0.0, 0.05, 1.0):
        d = agent.act(0, u(reject=0.0, share=0.0), advice=(1, b_i))
        assert (d.action, d.source, d.advised_action, d.rejected) == (1, "advice", 1, False)
        assert d.p_reject is None


def test_policy_variant_ignores_advice() -> None:
    agent = make("policy")
    greedy_state(agent, 0, best=3)
    d = agent.act(0, u(), advice=(1, 1.0))
    assert d.action == 3 and d.source == "policy" and d.advised_action is None
    assert not agent.H.any() and len(agent.history[0]) == 0 and agent.xi == []


def test_rejection_probability_uses_trust_after_storing_the_advice() -> None:
    # Line 10 before line 11: the first advice in a state has c = 1 (history [a_h]), so at
    # episode 0 p_reject = 0; with the history read before storing it, c would be 0, p_reject 1.
    agent = make("lunaa-c", reject_advice=True)
    d = agent.act(0, u(reject=0.0), advice=(2, 1.0))
    assert d.p_reject == 0.0 and not d.rejected and d.action == 2


def test_rejection_per_eq14_and_rejected_advice_goes_epsilon_greedy() -> None:
    agent = make("lunaa-c", reject_advice=True, e_start=0.0, slope=0.01)
    agent.episode = 20  # t_q = 0.2
    greedy_state(agent, 0, best=3)
    for a in (0, 0, 0, 1, 1, 2, 0):  # history after the next advice: 0 x5, 1 x2, 2 x1
        agent.receive_advice(0, a, 1.0)
    c = consistency([0, 0, 0, 1, 1, 2, 0, 0], 0)
    assert c == pytest.approx(0.25)
    expected = max(1.0 - c, 0.2)
    d = agent.act(0, u(reject=expected - 1e-6), advice=(0, 1.0))
    assert d.p_reject == pytest.approx(expected) and d.t_h == pytest.approx(c)
    assert d.t_q == pytest.approx(0.2)
    assert d.rejected and d.source == "policy" and d.action == 3 and d.advised_action == 0
    # Next advice of 0: history 0 x6 of 9, c = 1/3, p_reject = 2/3; a draw above it follows.
    d = agent.act(0, u(reject=2 / 3 + 1e-6), advice=(0, 1.0))
    assert d.p_reject == pytest.approx(2 / 3)
    assert not d.rejected and d.source == "advice" and d.action == 0


def test_rejected_advice_still_updates_the_advice_module() -> None:
    agent = make("lunaa-bcr", reject_advice=True)
    agent.episode = 10_000  # t_q = 1: every advice rejected
    d = agent.act(4, u(reject=0.999), advice=(2, 0.9))
    assert d.rejected
    assert agent.H[4, 2] == pytest.approx(0.1) and list(agent.history[4]) == [2]
    assert agent.xi == [(4, 2)]


def test_rejection_statistics_match_p_reject() -> None:
    agent = make("t-sc", reject_advice=True, e_start=0.0, slope=0.01)
    agent.episode = 30  # t-sc: t_h = 1 so p_reject = t_q = 0.3
    greedy_state(agent, 1, best=0)
    draws = np.random.default_rng(3).random(4000)
    rejected = [agent.act(1, u(reject=x), advice=(2, 1.0)).rejected for x in draws]
    assert np.mean(rejected) == pytest.approx(0.3, abs=0.03)


# --- Eq. (8), (9), Phi ----------------------------------------------------------------------------
def test_h_update_caps_b_i_and_b_is_running_mean() -> None:
    agent = make("lunaa-b")
    for b_i in (0.9, 0.05, 0.2, 0.01):
        agent.receive_advice(0, 1, b_i)
    assert agent.H[0, 1] == pytest.approx(0.1 + 0.05 + 0.1 + 0.01)
    assert agent.b[0, 1] == pytest.approx(np.mean([0.9, 0.05, 0.2, 0.01]))
    assert agent.t_h(0, 1) == pytest.approx(np.mean([0.9, 0.05, 0.2, 0.01]))
    assert agent.n_advised[0, 1] == 4 and agent.H[0].sum() == pytest.approx(agent.H[0, 1])


@pytest.mark.parametrize("variant", ["advice-module", "t-sc", "lunaa-c", "lunaa-r", "lunaa-cr"])
def test_variants_without_b_use_b_i_one(variant: str) -> None:
    agent = make(variant)
    for _ in range(3):
        agent.receive_advice(0, 2, 0.01)
    assert agent.H[0, 2] == pytest.approx(0.3)
    assert agent.b[0, 2] == pytest.approx(1.0)
    assert agent.t_h(0, 2) == pytest.approx(1.0)  # c = 1 (consistent), o = 1 (nothing yet)


def test_b_weight_counts_advice_of_that_action_and_caps_at_ten() -> None:
    agent = make("lunaa-b")
    for _ in range(12):
        agent.receive_advice(0, 0, 1.0)
    agent.receive_advice(0, 1, 0.5)  # first advice of action 1: alpha_b = 1, b = b_i
    assert agent.b[0, 1] == pytest.approx(0.5)
    before = agent.b[0, 0]
    agent.receive_advice(0, 0, 0.0)  # 13th advice of action 0: alpha_b = 1/10
    assert agent.b[0, 0] == pytest.approx(0.9 * before)


def test_history_capped_at_ten_and_consistency_forgets_the_oldest() -> None:
    agent = make("lunaa-c")
    for a in [0, 0] + [1] * 10:
        agent.receive_advice(5, a, 1.0)
    assert list(agent.history[5]) == [1] * 10
    assert agent.t_h(5, 1) == 1.0 and agent.t_h(5, 0) == 0.0
    assert agent.H[5, 0] == pytest.approx(0.2)  # H itself keeps all the advice
    agent.receive_advice(5, 3, 1.0)
    assert len(agent.history[5]) == 10 and agent.t_h(5, 1) == pytest.approx(0.8)
    assert all(len(h) == 0 for i, h in enumerate(agent.history) if i != 5)


def test_history_length_follows_config() -> None:
    agent = LunaaAgent(variant_config("lunaa-c", n_phi=3), ALL_VALID.copy())
    for a in (0, 1, 1, 1):
        agent.receive_advice(0, a, 1.0)
    assert list(agent.history[0]) == [1, 1, 1]


# --- line 13: argmax H with ties by t_h; Eq. (12)-(13) shared control -----------------------------
def test_argmax_h_ties_broken_by_trust() -> None:
    agent = make("lunaa-b")
    agent.receive_advice(0, 1, 0.5)  # H += 0.1, b = 0.5
    agent.receive_advice(0, 2, 0.9)  # H += 0.1, b = 0.9
    assert agent.H[0, 1] == agent.H[0, 2]
    assert agent.advice_module_action(0) == 2  # plain argmax would give 1
    agent.receive_advice(0, 1, 0.5)
    assert agent.advice_module_action(0) == 1  # no tie: H decides even against trust
    # equal H and equal trust: the lower index
    agent.receive_advice(3, 2, 0.7)
    agent.receive_advice(3, 0, 0.7)
    assert agent.advice_module_action(3) == 0


def test_h_all_zero_means_policy() -> None:
    agent = make("advice-module")
    greedy_state(agent, 0, best=1)
    d = agent.shared_control(0, u(share=0.0))
    assert d.source == "policy" and d.action == 1 and d.t_h is None and d.beta is None
    agent.receive_advice(0, 3, 0.0)  # advice-module uses b_i = 1, so H > 0 now
    assert agent.shared_control(0, u(share=0.999)).source == "advice_module"
    lb = make("lunaa-b")
    greedy_state(lb, 0, best=1)
    lb.receive_advice(0, 3, 0.0)  # b_i = 0 adds nothing to H: still "no advice so far"
    assert lb.advice_module_action(0) is None
    assert lb.shared_control(0, u(share=0.0)).source == "policy"


def test_shared_control_threshold_is_one_minus_beta() -> None:
    agent = make("lunaa-b", e_start=0.0, slope=0.1)
    agent.episode = 2  # t_q = 0.2
    greedy_state(agent, 0, best=0)
    agent.receive_advice(0, 3, 0.7)  # t_h = b = 0.7 -> beta = max(0.3, 0.2) = 0.3
    d = agent.shared_control(0, u(share=0.7 - 1e-9))
    assert (d.action, d.source) == (3, "advice_module")
    assert d.beta == pytest.approx(0.3) and d.t_h == pytest.approx(0.7) and d.t_q == 0.2
    d = agent.shared_control(0, u(share=0.7 + 1e-9))
    assert (d.action, d.source) == (0, "policy") and d.beta == pytest.approx(0.3)
    agent.episode = 8  # t_q = 0.8 dominates: beta = 0.8
    assert agent.shared_control(0, u(share=0.19)).source == "advice_module"
    assert agent.shared_control(0, u(share=0.21)).source == "policy"


def test_shared_control_frequencies() -> None:
    agent = make("t-sc", e_start=0.0, slope=0.01)
    agent.episode = 40  # beta = t_q = 0.4: advice module with probability 0.6
    greedy_state(agent, 0, best=0)
    agent.receive_advice(0, 2, 1.0)
    draws = np.random.default_rng(5).random(4000)
    share = [agent.shared_control(0, u(share=x)).source == "advice_module" for x in draws]
    assert np.mean(share) == pytest.approx(0.6, abs=0.03)


def test_act_without_advice_is_the_shared_control() -> None:
    agent = make("t-sc")
    agent.receive_advice(0, 2, 1.0)
    agent.v[0] = 50
    d = agent.act(0, u(share=0.0))
    assert (d.action, d.source) == (2, "advice_module")


def test_t_q_zero_for_advice_module_and_schedule_for_others() -> None:
    am = make("advice-module")
    ts = make("t-sc", e_start=20.0, slope=0.05)
    for e, expected in ((0, 0.0), (20, 0.0), (30, 0.5), (500, 1.0)):
        am.episode = ts.episode = e
        assert am.t_q == 0.0
        assert ts.t_q == pytest.approx(expected)
    am.receive_advice(0, 1, 1.0)
    greedy_state(am, 0, best=0)
    assert am.shared_control(0, u(share=0.999)).action == 1  # full trust forever (Fig. 3b)


# --- lines 26-30: R_max and o ---------------------------------------------------------------------
def test_r_max_keeps_the_maximum() -> None:
    agent = make("lunaa-r")
    for r_xi, expected in ((50.0, 50.0), (-20.0, 50.0), (80.0, 80.0), (80.0, 80.0)):
        agent.receive_advice(0, 3, 1.0)
        agent.end_episode(r_xi)
        assert agent.r_max[(0, 3)] == expected
    assert agent.episode == 4 and agent.xi == []


def test_o_updated_only_for_the_pairs_of_the_episode() -> None:
    agent = make("lunaa-r")
    agent.receive_advice(0, 3, 1.0)
    agent.end_episode(90.0)
    assert agent.o[0, 3] == 1.0  # single entry
    agent.receive_advice(5, 1, 1.0)
    agent.receive_advice(5, 1, 1.0)  # duplicates in xi are harmless
    agent.end_episode(-100.0)
    assert agent.o[5, 1] == 0.0 and agent.o[0, 3] == 1.0
    agent.receive_advice(4, 2, 1.0)
    agent.end_episode(40.0)
    assert agent.o[4, 2] == pytest.approx(140 / 190)  # R_max {90, -100, 40}
    assert agent.t_h(4, 2) == pytest.approx(140 / 190)
    agent.receive_advice(1, 0, 1.0)
    agent.receive_advice(5, 1, 1.0)
    agent.end_episode(200.0)
    # R_max = {(0,3): 90, (5,1): 200, (4,2): 40, (1,0): 200}: min 40, max 200. Only (1,0) and
    # (5,1) are recomputed (Algorithm 1 lines 27-29); the others keep their older values.
    assert agent.r_max[(5, 1)] == 200.0
    assert agent.o[1, 0] == 1.0 and agent.o[5, 1] == 1.0
    assert agent.o[0, 3] == 1.0 and agent.o[4, 2] == pytest.approx(140 / 190)
    assert np.all(agent.o[[2, 3]] == 1.0)  # never advised: untouched
    agent.end_episode(-1000.0)  # no advice in this episode: nothing changes
    assert agent.r_max == {(0, 3): 90.0, (5, 1): 200.0, (4, 2): 40.0, (1, 0): 200.0}


def test_trust_uses_only_the_enabled_indicators() -> None:
    agents = {v: make(v) for v in ("lunaa-c", "lunaa-r", "lunaa-b", "lunaa-bcr", "t-sc")}
    for agent in agents.values():
        agent.receive_advice(2, 1, 1.0)
        agent.end_episode(10.0)
        for a, b_i in ((0, 0.6), (0, 0.6), (0, 0.6), (1, 0.9)):
            agent.receive_advice(0, a, b_i)
        agent.end_episode(-10.0)
    c, o, b = 0.5, 0.0, 0.6  # c: 3 of 4; o: (0,0) has the lowest R_max; b: mean of 0.6s
    assert agents["lunaa-c"].t_h(0, 0) == pytest.approx(c)
    assert agents["lunaa-r"].t_h(0, 0) == pytest.approx(o)
    assert agents["lunaa-b"].t_h(0, 0) == pytest.approx(b)
    assert agents["lunaa-bcr"].t_h(0, 0) == pytest.approx(min(c, o, b))
    assert agents["t-sc"].t_h(0, 0) == 1.0
    table = agents["lunaa-c"].trust_table()
    assert table[0] == pytest.approx(c) and table[2] == 1.0 and np.isnan(table[1])


def test_q_learning_update_eq1() -> None:
    agent = make("policy")
    agent.Q[1] = [2.0, 10.0, -3.0, 0.0]
    agent.Q[0, 3] = 4.0
    agent.update_q(0, 3, -1.0, 1, terminal=False)
    assert agent.Q[0, 3] == pytest.approx(4.0 + 0.1 * (-1.0 + 0.98 * 10.0 - 4.0))
    agent.update_q(0, 2, 100.0, 1, terminal=True)  # terminal s': no bootstrap
    assert agent.Q[0, 2] == pytest.approx(10.0)


# --- variants ------------------------------------------------------------------------------------
def test_all_variant_names() -> None:
    assert all_variants() == ["policy", "advice-module", "t-sc", "lunaa-c", "lunaa-r", "lunaa-b",
                              "lunaa-cr", "lunaa-bc", "lunaa-br", "lunaa-bcr"]
    for name in all_variants():
        cfg = variant_config(name)
        assert isinstance(cfg, LunaaConfig) and cfg.variant == name
        assert not cfg.reject_advice


def test_variant_semantics() -> None:
    policy = variant_config("policy")
    assert not policy.uses_advice and policy.indicators == frozenset()
    am = variant_config("advice-module")
    assert am.uses_advice and not am.self_confidence and am.indicators == frozenset()
    tsc = variant_config("t-sc")
    assert tsc.uses_advice and tsc.self_confidence and tsc.indicators == frozenset()
    for name in all_variants()[3:]:
        cfg = variant_config(name)
        assert cfg.uses_advice and cfg.self_confidence
        assert cfg.indicators == frozenset(name.removeprefix("lunaa-"))
        assert cfg.uses_b == ("b" in name.removeprefix("lunaa-"))
    defaults = variant_config("lunaa-bcr")
    assert (defaults.gamma, defaults.alpha, defaults.n_phi, defaults.h_increment_cap) == (
        0.98, 0.1, 10, 0.1)


def test_variant_options() -> None:
    cfg = variant_config("lunaa-cr", e_start=5.0, slope=0.2, reject_advice=True)
    assert (cfg.e_start, cfg.slope, cfg.reject_advice) == (5.0, 0.2, True)
    assert variant_config("t-sc", alpha=0.5).alpha == 0.5
    for name, (e_start, slope) in config_module.TUNED_SELF_CONFIDENCE.items():
        cfg = variant_config(name)
        assert (cfg.e_start, cfg.slope) == (e_start, slope)


@pytest.mark.parametrize("letters", ["bcr", "cr", "bc", "br"])
def test_any_letter_order_gives_the_canonical_variant(letters: str) -> None:
    canonical = variant_config("lunaa-" + letters)
    for perm in itertools.permutations(letters):
        assert variant_config("lunaa-" + "".join(perm)) == canonical


def test_letter_order_gets_the_canonical_tuned_self_confidence(
        monkeypatch: pytest.MonkeyPatch) -> None:
    # Tuned values are looked up under the canonical name, whatever order the user typed.
    monkeypatch.setitem(config_module.TUNED_SELF_CONFIDENCE, "lunaa-bcr", (7.0, 0.3))
    cfg = variant_config("lunaa-rcb")
    assert (cfg.variant, cfg.e_start, cfg.slope) == ("lunaa-bcr", 7.0, 0.3)


@pytest.mark.parametrize("bad", ["lunaa", "lunaa-", "lunaa-x", "lunaa-cc", "lunaa-bcrb",
                                 "LUNAA-CR", "tsc", "", "policy-only", " lunaa-cr"])
def test_unknown_variant_lists_the_known_names(bad: str) -> None:
    with pytest.raises(ValueError, match="unknown variant") as exc:
        variant_config(bad)
    for name in all_variants():
        assert name in str(exc.value)
