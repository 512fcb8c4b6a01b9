"""The synthetic env against its design and against its own true model."""

from __future__ import annotations

from dataclasses import replace

import gymnasium as gym
import numpy as np
import pytest
from scipy import stats

from sltd_envs.core.tabular import mixture_table, policy_q_values
from sltd_envs.synthetic import SyntheticParams, model


@pytest.fixture(scope="module")
def env():
    return gym.make("sltd/Synthetic-v0")


@pytest.fixture(scope="module")
def true_model(env):
    return env.unwrapped.transition_model()


def fall_prob(P, t, s, a):
    return P[t, s, a, model.TRAP_STATE]


def test_structure(true_model):
    P, R = true_model
    assert P.shape == (15, 8, 2, 8)
    # Rewards: +1 everywhere except the trap.
    expected = np.where(np.arange(8) == 6, -5.0, 1.0)
    np.testing.assert_array_equal(R, np.broadcast_to(expected[None, :, None], R.shape))
    # The sink is absorbing under both actions at every step.
    np.testing.assert_array_equal(P[:, 7, :, 7], 1.0)


@pytest.mark.parametrize("s", model.RISKY_STATES)
def test_safe_action_flips_in_window(true_model, s):
    P, _ = true_model
    for t in range(15):
        a0, a1 = fall_prob(P, t, s, 0), fall_prob(P, t, s, 1)
        if 5 <= t <= 12:
            assert a1 < a0, f"a1 must be the safe action at t={t}"
        else:
            assert a0 < a1, f"a0 must be the safe action at t={t}"


@pytest.mark.parametrize("a", [0, 1])
def test_noise_grows_over_window(true_model, a):
    P, _ = true_model
    falls = np.array([fall_prob(P, t, 2, a) for t in range(5, 13)])
    assert np.all(np.diff(falls) > 0)


def test_target_and_expert_tables():
    tar, exp = model.target_table(), model.expert_table()
    for s in model.RISKY_STATES:
        assert np.all(tar[:5, s, 1] == 1) and np.all(tar[13:, s, 1] == 1)  # a1 outside window
        assert np.all(tar[5:13, s, 0] > 0.5)  # mostly a0 inside it
    P, R = model.transition_model()
    Q_tar, _ = policy_q_values(P, R, tar)
    Q_exp, _ = policy_q_values(P, R, exp)
    # Compare the one-step choice of each policy under a common continuation (the target's).
    _, V_tar = policy_q_values(P, R, tar)
    cont = R + np.einsum("tsax,tx->tsa", P, V_tar[1:])
    gain = np.einsum("tsa,tsa->ts", exp - tar, cont)
    risky = list(model.RISKY_STATES)
    # The last step's action cannot matter (rewards depend on the current state only).
    np.testing.assert_allclose(gain[-1], 0.0, atol=1e-12)
    assert np.all(gain[:-1, risky] > 0), "the expert must be better in 2, 3, 4"
    others = [0, 1, 5]
    assert np.all(gain[:-1, others] < 0), "and worse in the corridor"


def test_exact_values_match_docstring_and_paper():
    v = model.exact_values()
    assert v["target"] == pytest.approx(-1.793, abs=5e-4)
    assert v["expert"] == pytest.approx(5.495, abs=5e-4)
    assert v["defer_in_risky"] == pytest.approx(9.003, abs=5e-4)
    # Near the paper's Table value_results (target -1.80 ± 0.071, expert 5.485 ± 0.035).
    assert abs(v["target"] - -1.80) < 0.1 and abs(v["expert"] - 5.485) < 0.1
    # Neither dominates; deferring in the risky states beats both.
    assert v["defer_in_risky"] > v["expert"] > v["target"]


def transition_counts(env, n_episodes, seed):
    """Counts N[t, s, a, s'] from uniform-random rollouts."""
    rng = np.random.default_rng(seed + 1000)  # never the env's stream (see below)
    counts = np.zeros((15, 8, 2, 8), dtype=np.int64)
    obs, info = env.reset(seed=seed)
    for _ in range(n_episodes):
        obs, info = env.reset()
        for _ in range(15):
            a = int(rng.integers(2))
            nxt, _, _, _, new_info = env.step(a)
            counts[info["t"], obs, a, nxt] += 1
            obs, info = nxt, new_info
    return counts


def pooled_chi_square(counts, P, min_count=30):
    """Chi-square goodness of fit of observed next-state counts to P, pooled over cells."""
    stat, dof = 0.0, 0
    for t, s, a in zip(*np.nonzero(counts.sum(-1) >= min_count), strict=True):
        n = counts[t, s, a]
        support = P[t, s, a] > 0
        assert np.all(n[~support] == 0), f"impossible transition sampled at {(t, s, a)}"
        if support.sum() < 2:
            continue
        expected = n.sum() * P[t, s, a, support]
        stat += float(((n[support] - expected) ** 2 / expected).sum())
        dof += int(support.sum()) - 1
    return stat, dof, float(stats.chi2.sf(stat, dof))


def test_sampled_transitions_match_true_model(env, true_model):
    P, _ = true_model
    counts = transition_counts(env, n_episodes=3000, seed=1)
    stat, dof, p_value = pooled_chi_square(counts, P)
    assert dof > 100
    assert p_value > 1e-3, f"chi2={stat:.1f} on {dof} dof"
    # Power check: the same counts reject a model whose risky-state falls are off by 0.12 (0.40 instead of 0.517).
    P_wrong = model.transition_model(replace(SyntheticParams(), risky_unsafe_fall=0.40))[0]
    assert pooled_chi_square(counts, P_wrong)[2] < 1e-6


def test_exact_value_matches_monte_carlo(env, true_model):
    P, R = true_model
    u = env.unwrapped
    rule = np.zeros((15, 8))
    rule[:, list(model.RISKY_STATES)] = 1
    table = mixture_table(u.target_policy.table, u.expert_policy.table, rule)
    exact = policy_q_values(P, R, table)[1][0, 0]
    # Distinct seeds: default_rng(k) and reset(seed=k) give the *same* stream, which
    # would couple the action draws to the transition draws.
    rng = np.random.default_rng(1003)
    env.reset(seed=3)
    returns = []
    for _ in range(4000):
        obs, info = env.reset()
        total, done = 0.0, False
        while not done:
            a = int(rng.random() > table[info["t"], obs, 0])
            obs, r, term, trunc, info = env.step(a)
            total += r
            done = term or trunc
        returns.append(total)
    returns = np.asarray(returns)
    se = returns.std(ddof=1) / np.sqrt(len(returns))
    assert abs(returns.mean() - exact) < 3 * se


def test_bad_params():
    with pytest.raises(TypeError, match="params must be a SyntheticParams, got dict"):
        gym.make("sltd/Synthetic-v0", params={"stall": 0.1})


def test_stepping_past_horizon_raises():
    env = gym.make("sltd/Synthetic-v0").unwrapped
    env.reset(seed=0)
    for _ in range(15):
        env.step(0)
    with pytest.raises(RuntimeError, match="call reset"):
        env.step(0)
