"""Monte-Carlo evaluation against exact values, and the uncertainty decomposition."""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import numpy as np
import pytest

from agents import SLTD, DeferralPolicy, collect, decompose_uncertainty, evaluate, evaluate_many, exact_value
from agents.sltd import NumpySampler, TabularPosterior
from agents.uncertainty import _reward_moments, exact_moments
from sltd_envs.core import TabularPolicy, tabular_model
from sltd_envs.core.tabular import mixture_table


@pytest.fixture(scope="module")
def setup(synthetic_batch):
    env, tar, exp, data = synthetic_batch
    agent = SLTD(cost=0.05, threshold=0.4, n_samples=50, n_bootstraps=2, seed=0)
    return env, tar, exp, data, agent, agent.fit(data, tar, exp)


@pytest.mark.parametrize(
    ("which", "vectorized"),
    [("sltd", None), ("never", None), ("always", None), ("risky", None), ("risky", False)],
)
def test_monte_carlo_agrees_with_exact(setup, which, vectorized):
    env, tar, exp, _, _, policy = setup
    if which == "never":
        policy = DeferralPolicy.never(15, 8)
    elif which == "always":
        policy = DeferralPolicy.always(15, 8)
    elif which == "risky":
        g = np.zeros((15, 8))
        g[:, 2:5] = 1
        policy = DeferralPolicy(g)
    P, R = env.unwrapped.transition_model()
    exact = exact_value(P, R, tar, exp, policy)
    # "Within two standard errors" is a 95% statement, so check it as one: over six
    # independent evaluations at least four must fall within 2 s.e. (a calibrated MC fails
    # this with probability 0.2%), and none may be off by 3.5 s.e.
    within, means, se2s = 0, [], []
    for seed in range(6):
        mc = evaluate(env, tar, exp, policy, n_episodes=1000, seed=100 + seed, vectorized=vectorized)
        err = abs(mc.value_mean - exact.value_mean)
        within += err < mc.value_se2
        assert err < 1.75 * mc.value_se2
        assert abs(mc.defer_frequency - exact.defer_frequency) < 0.03
        if exact.first_deferral is not None:
            assert mc.first_deferral == pytest.approx(exact.first_deferral, abs=0.3)
        means.append(mc.value_mean)
        se2s.append(mc.value_se2)
    assert within >= 4
    # Power: the 6000 pooled episodes sit within 2.5 s.e. of the rule's exact value (a 99%
    # band) and more than 2 s.e. from a slightly wrong rule's (shifted one step later, or
    # per-step <-> permanent), wherever the two exact values differ by more than 0.5.
    pooled, pooled_se2 = float(np.mean(means)), float(np.sqrt(np.sum(np.square(se2s))) / len(se2s))
    assert abs(pooled - exact.value_mean) < 1.25 * pooled_se2
    d = policy.decisions
    perturbed = [exact_value(P, R, tar, exp, np.roll(d, 1, axis=0)), exact_value(P, R, tar, exp, d, permanent=True)]
    distinct = [w for w in perturbed if abs(w.value_mean - exact.value_mean) > 0.5]
    assert distinct or which in ("never", "always")  # the test has power where it matters
    for wrong in distinct:
        assert abs(pooled - wrong.value_mean) > pooled_se2


@pytest.mark.parametrize("vectorized", [None, False])
def test_evaluate_is_seeded_and_never_cost_penalized(setup, vectorized):
    env, tar, exp, _, _, policy = setup
    a = evaluate(env, tar, exp, policy, n_episodes=50, seed=3, vectorized=vectorized)
    b = evaluate(env, tar, exp, policy, n_episodes=50, seed=3, vectorized=vectorized)
    c = evaluate(env, tar, exp, policy, n_episodes=50, seed=4, vectorized=vectorized)
    np.testing.assert_array_equal(a.returns, b.returns)
    assert not np.array_equal(a.returns, c.returns)
    # Returns are sums of env rewards (+1 / -5), whatever the deferral cost was.
    assert np.all(np.isin(a.returns % 1, [0.0]))


def test_evaluate_bad_input(setup):
    env, tar, exp, _, _, policy = setup
    with pytest.raises(ValueError, match="n_episodes must be an integer >= 2, got 1"):
        evaluate(env, tar, exp, policy, n_episodes=1)
    with pytest.raises(TypeError, match=r"deferral_policy must have a defer\(obs, t\) method"):
        evaluate(env, tar, exp, object(), n_episodes=10)
    P, R = env.unwrapped.transition_model()
    with pytest.raises(ValueError, match=r"deferral decisions must have shape \(15, 8\), got \(3, 8\)"):
        exact_value(P, R, tar, exp, np.zeros((3, 8)))
    with pytest.raises(ValueError, match=r"initial_state 9 is outside \[0, 8\)"):
        exact_value(P, R, tar, exp, policy, initial_state=9)


def test_decomposition_total_is_epistemic_plus_aleatoric(setup):
    env, tar, exp, data, agent, policy = setup
    dec = decompose_uncertainty(env, data, tar, exp, policy, agent=agent, n_models=400, n_trajectories=60, seed=0)
    assert policy.defer(dec.state, dec.t)
    assert dec.outcomes.shape == (400, 60)
    # Law of total variance, within sampling error (the variance of a variance estimate).
    y = dec.outcomes.ravel()
    se_total = np.sqrt((np.mean((y - y.mean()) ** 4) - y.var() ** 2) / y.size)
    assert abs(dec.total - (dec.epistemic + dec.aleatoric)) < 3 * se_total


def test_decomposition_matches_exact_moments(setup):
    """MC epistemic/aleatoric against the exact second-moment recursion on many drawn models."""
    env, tar, exp, _, _, _ = setup
    small = collect(env, exp, n_episodes=10, seed=8)  # little data: visible epistemic share
    # The oracle below counts per (s, a) rewards: drop the env's reward_inputs="state" declaration.
    small = dataclasses.replace(small, metadata={k: v for k, v in small.metadata.items() if k != "reward_inputs"})
    agent = SLTD(cost=0.0, threshold=0.5, n_samples=30, n_bootstraps=1, seed=1)
    policy = agent.fit(small, tar, exp)
    start = (3, 2)
    dec = decompose_uncertainty(
        env, small, tar, exp, policy, agent=agent, n_models=600, n_trajectories=80, start=start, seed=5
    )
    post = TabularPosterior.from_dataset(small)
    n = 20_000
    P_d = NumpySampler(post, n, np.random.SeedSequence(77)).transitions(start[0])
    rng = np.random.default_rng(78)
    rw = post.rewards
    w = rng.standard_gamma(np.broadcast_to(rw.alpha[start[0]], (n, *rw.alpha[start[0]].shape)))
    w /= w.sum(axis=-1, keepdims=True)
    r1, r2 = w @ rw.values, w @ rw.values**2
    mix = mixture_table(tar.table, exp.table, policy.decisions)
    mean, var = exact_moments(post, P_d, r1, r2, exp.table, mix, *start)
    exact_epi, exact_ale = mean.var(), var.mean()
    assert dec.mean == pytest.approx(mean.mean(), abs=0.25)
    assert dec.aleatoric == pytest.approx(exact_ale, rel=0.08)
    assert dec.epistemic == pytest.approx(exact_epi, rel=0.35, abs=0.05)
    assert exact_epi > 0.01 * exact_ale  # the check is not vacuous
    # The predictive reward moments used after t_d are those of the categorical posterior.
    m1, m2 = _reward_moments(rw, 0)
    assert np.all(m2 >= m1**2 - 1e-12)


def test_decomposition_bad_input(setup):
    env, tar, exp, data, agent, policy = setup
    with pytest.raises(ValueError, match="n_models and n_trajectories must both be >= 2"):
        decompose_uncertainty(env, data, tar, exp, policy, n_models=1)
    with pytest.raises(ValueError, match="never deferred"):
        decompose_uncertainty(env, data, tar, exp, DeferralPolicy.never(15, 8))
    with pytest.raises(ValueError, match=r"start \(20, 0\) is outside the horizon/state space"):
        decompose_uncertainty(env, data, tar, exp, policy, start=(20, 0))
    permanent = DeferralPolicy(policy.probabilities, policy.decisions, permanent=True)
    with pytest.raises(ValueError, match="a permanent hand-over policy is not supported"):
        decompose_uncertainty(env, data, tar, exp, permanent)


class _RuleOnly:
    """A deferral rule with only ``defer(obs, t)`` (no table to stack)."""

    def __init__(self, table: np.ndarray) -> None:
        self.table = table

    def defer(self, obs, t) -> bool:
        return bool(self.table[min(t, len(self.table) - 1), obs])


def _random_policies(rng, T, S, n):
    pols = [DeferralPolicy.never(T, S), DeferralPolicy.always(T, S)]
    for i in range(n):
        probs = rng.random((T, S))
        pols.append(DeferralPolicy(probs, probs < 0.3, permanent=i == n - 1))
    return [*pols, pols[2]]  # a duplicate is evaluated once and reported twice


@pytest.mark.parametrize("env_id", ["sltd/DiabetesDrift-v0", "sltd/Synthetic-v0"])
def test_evaluate_many_is_exactly_evaluate_per_policy(env_id):
    # Diabetes: one replicated vector env for all policies (max_envs forces two chunks);
    # synthetic (no replicas option): the per-policy fallback. Both must equal evaluate().
    env = gym.make(env_id)
    u = env.unwrapped
    T, S = u.horizon if hasattr(u, "horizon") else 96, env.observation_space.n
    pols = _random_policies(np.random.default_rng(3), T, S, 3)
    many = evaluate_many(env, u.target_policy, u.expert_policy, pols, n_episodes=12, seed=4, max_envs=40)
    assert len(many) == len(pols)
    # A rule without a table goes through its own defer() per block.
    mixed = evaluate_many(env, u.target_policy, u.expert_policy, [pols[2], _RuleOnly(pols[3].decisions)], 12, 4)
    np.testing.assert_array_equal(mixed[0].returns, many[2].returns)
    np.testing.assert_array_equal(mixed[1].returns, many[3].returns)
    for pol, got in zip(pols, many, strict=True):
        want = evaluate(env, u.target_policy, u.expert_policy, pol, n_episodes=12, seed=4)
        np.testing.assert_array_equal(got.returns, want.returns)
        assert (got.defer_frequency, got.first_deferral, got.value_se2) == (
            want.defer_frequency,
            want.first_deferral,
            want.value_se2,
        )
    assert many[1].defer_frequency == 1.0 and many[0].defer_frequency == 0.0
    other = evaluate_many(env, u.target_policy, u.expert_policy, pols[:2], n_episodes=12, seed=5)
    assert not np.array_equal(other[0].returns, many[0].returns)


def test_evaluate_many_bad_input(setup):
    env, tar, exp, *_ = setup
    with pytest.raises(ValueError, match="n_episodes must be an integer >= 2"):
        evaluate_many(env, tar, exp, [DeferralPolicy.never(10, 8)], n_episodes=1)
    with pytest.raises(ValueError, match="max_envs must be a positive integer"):
        evaluate_many(env, tar, exp, [DeferralPolicy.never(10, 8)], max_envs=0)
    with pytest.raises(TypeError, match=r"every deferral policy must have a defer\(obs, t\) method"):
        evaluate_many(env, tar, exp, [DeferralPolicy.never(10, 8), object()])


# --- issue 13, item 2: exact figures on toy-text models agree with Monte-Carlo ----------------------


def _expert_and_corrupted(P, R, n_corrupt, seed=1):
    """A finite-horizon value-iteration expert over the env's S states, and a target that errs in some cells."""
    T, S1, A, _ = P.shape
    V, expert = np.zeros(S1), np.zeros((T, S1 - 1, A))
    for t in range(T - 1, -1, -1):
        Q = R[t] + P[t] @ V
        expert[t, np.arange(S1 - 1), Q[:-1].argmax(axis=1)] = 1.0
        V = Q.max(axis=1)
    cells = np.random.default_rng(seed).choice(S1 - 1, n_corrupt, replace=False)
    target = expert.copy()
    target[:, cells] = np.roll(expert[:, cells], 1, axis=-1)  # a wrong action where it matters
    g = np.zeros((T, S1 - 1), dtype=bool)
    g[:, cells[: n_corrupt // 2]] = True  # defer in half of the corrupted cells
    return TabularPolicy(target, "target"), TabularPolicy(expert, "expert"), g


def _monte_carlo(env, tar, exp, rule, n_batches=16, n_episodes=250):
    """Mean and standard error of the value and of Σ deferred / Σ steps, over independently seeded batches."""
    res = [evaluate(env, tar, exp, rule, n_episodes=n_episodes, seed=b) for b in range(n_batches)]
    value = np.array([r.value_mean for r in res])
    freq = np.array([r.defer_frequency for r in res])
    root_b = np.sqrt(n_batches)
    return value.mean(), value.std(ddof=1) / root_b, freq.mean(), freq.std(ddof=1) / root_b


@pytest.mark.parametrize(
    ("env_id", "kwargs", "n_corrupt", "permanent"),
    [
        ("FrozenLake-v1", {"is_slippery": True}, 6, False),
        ("FrozenLake-v1", {"is_slippery": True}, 6, True),
        ("Taxi-v4", {"is_rainy": True, "max_episode_steps": 30}, 60, False),
    ],
)
def test_exact_value_on_tabular_model_agrees_with_monte_carlo(env_id, kwargs, n_corrupt, permanent):
    env = gym.make(env_id, **kwargs)
    P, R, p0 = tabular_model(env, env.spec.max_episode_steps)
    S = P.shape[1] - 1
    tar, exp, g = _expert_and_corrupted(P, R, n_corrupt)
    rule = DeferralPolicy(g.astype(float), permanent=permanent)
    # Policies and rule over the env's S states: exact_value pads the sink and leaves its steps out.
    exact = exact_value(P, R, tar, exp, rule, p0)
    value, value_se, freq, freq_se = _monte_carlo(env, tar, exp, rule)
    assert abs(exact.value_mean - value) < 3 * value_se
    assert abs(exact.defer_frequency - freq) < 3 * freq_se
    # (T, S + 1) tables naming the sink give the same figures ...
    uniform = 1 / P.shape[2]
    full = tuple(
        np.insert(np.asarray(x, dtype=float), S, v, axis=1)
        for x, v in ((tar.table, uniform), (exp.table, uniform), (g, 0.0))
    )
    same = exact_value(P, R, *full, p0, sink=S, permanent=permanent)
    assert same.value_mean == pytest.approx(exact.value_mean, abs=1e-12)
    assert same.defer_frequency == pytest.approx(exact.defer_frequency, abs=1e-12)
    assert same.first_deferral == pytest.approx(exact.first_deferral, abs=1e-12)
    # ... and without the sink they read E[deferred] / T, the figure that disagreed with evaluate (0.536 vs 0.693).
    old = exact_value(P, R, *full, p0, permanent=permanent)
    assert old.value_mean == pytest.approx(exact.value_mean, abs=1e-12)
    assert abs(old.defer_frequency - freq) > 3 * freq_se


def test_exact_value_sink_bad_input():
    env = gym.make("FrozenLake-v1", is_slippery=True)
    P, R, p0 = tabular_model(env, 100)
    tar, exp, g = _expert_and_corrupted(P, R, 6)
    with pytest.raises(ValueError, match="state 3 is not an absorbing zero-reward sink"):
        exact_value(
            P, R, np.insert(tar.table, 16, 0.25, axis=1), np.insert(exp.table, 16, 0.25, axis=1), 0 * p0, 0, sink=3
        )
    with pytest.raises(ValueError, match="tables over 16 states leave out state 16, but sink=2"):
        exact_value(P, R, tar, exp, g, p0, sink=2)
    with pytest.raises(ValueError, match=r"sink must be a state index in \[0, 17\), got 17"):
        exact_value(P, R, tar, exp, g, p0, sink=17)
    with pytest.raises(ValueError, match="sink must be a state index"):
        exact_value(P, R, tar, exp, g, p0, sink=True)
    with pytest.raises(ValueError, match="initial_state puts mass on the sink state 16"):
        exact_value(P, R, tar, exp, g, 16)
    # A start distribution over the env's 16 states is padded too.
    assert exact_value(P, R, tar, exp, g, p0[:16]).value_mean == exact_value(P, R, tar, exp, g, p0).value_mean
    # Tables one state short of a model whose last state is not a sink keep the plain shape error.
    Q, Rq = np.array(P[:, :16, :, :16]), np.array(R[:, :16])
    Q[:, :, :, 0] += 1 - Q.sum(axis=-1)  # the sink's mass back to state 0: no sink any more
    with pytest.raises(ValueError, match=r"policy tables must have shape \(100, 16, 4\), got \(100, 15, 4\)"):
        exact_value(Q, Rq, tar.table[:, :15], exp.table[:, :15], g[:, :15])


def test_exact_values_equal_exact_value_bit_for_bit():
    """The grid form checks the model once and returns each rule's exact_value unchanged."""
    import gymnasium as gym

    from agents import exact_value, exact_values
    from agents.deferral import DeferralPolicy

    u = gym.make("sltd/Synthetic-v0").unwrapped
    P, R = u.transition_model()
    T, S = P.shape[:2]
    rng = np.random.default_rng(0)
    rules = [DeferralPolicy(rng.random((T, S)), threshold=0.5) for _ in range(4)] + [rng.random((T, S)) < 0.3]
    rules += [DeferralPolicy(rules[0].probabilities, threshold=0.5, permanent=True), rules[1], rules[4].copy()]
    many = exact_values(P, R, u.target_policy, u.expert_policy, rules)
    one = [exact_value(P, R, u.target_policy, u.expert_policy, g) for g in rules]
    key = ("value_mean", "defer_frequency", "first_deferral")
    assert [[getattr(r, k) for k in key] for r in many] == [[getattr(r, k) for k in key] for r in one]
    with pytest.raises(ValueError, match="must sum to 1"):
        exact_values(P * 2, R, u.target_policy, u.expert_policy, rules)
