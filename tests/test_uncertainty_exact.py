"""The exact uncertainty decomposition at a deferral (issue 12, item 10), against independent oracles.

* :func:`return_moments` against a brute-force enumeration of every trajectory of a tiny
  MDP (exact), and against a large Monte-Carlo on a fixed small MDP;
* the law of total variance over the posterior draws against a Monte-Carlo that draws an
  MDP and then a trajectory in it;
* the draws are SLTD's own: same reward means bit for bit, and the decomposition's mean
  and spread at a deferred cell equal the planner's ``value_mean`` / ``value_std``;
* the composed policy: acting policies and permanent rules are honoured;
* the data-size study (a fast version by default, the declared one marked slow).
"""

from __future__ import annotations

import itertools
import re
import warnings

import gymnasium as gym
import numpy as np
import pytest

import sltd_envs  # noqa: F401
from agents import SLTD, DeferralPolicy, collect, decompose_uncertainty
from agents.experiments.decomposition import BATCH_SIZES, data_size_study, format_decomposition_table
from agents.uncertainty import (
    ExactDecomposition,
    _drawn_mdps,
    continuation_policy,
    exact_decomposition,
    exact_moments,
    posterior_samplers,
    return_moments,
)
from sltd_envs.core.policies import TabularPolicy
from sltd_envs.core.tabular import mixture_table


def _random_mdp(rng, K, T, S, A, J, V):
    """K random MDPs with categorical rewards over V values; states >= S are absorbing."""
    P = rng.dirichlet(np.full(J, 0.7), size=(K, T, S, A))
    w = rng.dirichlet(np.ones(V), size=(K, T, S, A))
    values = rng.normal(0, 3, size=V)
    pi = rng.dirichlet(np.ones(A), size=(T, S))
    return P, w, values, pi


def _reward_moments(w, values):
    r1 = w @ values
    return r1, w @ values**2 - r1**2


def _enumerate(P, w, values, pi, t, s):
    """Every (probability, return) of the trajectories from (t, s) in one MDP, by brute force."""
    T, S, A, J = P.shape
    out = [(1.0, 0.0, s)]
    for u in range(t, T):
        nxt = []
        for p, y, st in out:
            if st >= S:  # absorbing: nothing more
                nxt.append((p, y, st))
                continue
            for a, v, j in itertools.product(range(A), range(len(values)), range(J)):
                q = p * pi[u, st, a] * w[u, st, a, v] * P[u, st, a, j]
                if q > 0:
                    nxt.append((q, y + values[v], j))
        out = nxt
    return np.array([o[0] for o in out]), np.array([o[1] for o in out])


def test_return_moments_match_brute_force_enumeration():
    rng = np.random.default_rng(0)
    K, T, S, A, J, V = 2, 3, 2, 2, 3, 2  # J = S + 1: one absorbing terminal state
    P, w, values, pi = _random_mdp(rng, K, T, S, A, J, V)
    r1, rv = _reward_moments(w, values)
    for t, s in ((0, 0), (1, 1), (2, 0)):
        mean, var, second = return_moments(P, r1, rv, pi, t, s)
        for k in range(K):
            p, y = _enumerate(P[k], w[k], values, pi, t, s)
            assert p.sum() == pytest.approx(1.0, abs=1e-12)
            m = p @ y
            assert mean[k] == pytest.approx(m, abs=1e-12)
            assert var[k] == pytest.approx(p @ (y - m) ** 2, abs=1e-12)
            assert second[k] == pytest.approx(p @ y**2, abs=1e-12)
        assert np.all(var > 0.1)  # not vacuous


def test_return_moments_match_a_large_monte_carlo():
    """A fixed small MDP with a terminal state: the exact second-moment DP against 200k rollouts."""
    rng = np.random.default_rng(1)
    T, S, A, J, V = 6, 3, 2, 4, 3
    P, w, values, pi = _random_mdp(rng, 1, T, S, A, J, V)
    r1, rv = _reward_moments(w, values)
    t0, s0 = 1, 2
    mean, var, second = return_moments(P, r1, rv, pi, t0, s0)
    n = 200_000
    sim = np.random.default_rng(2)
    s = np.full(n, s0)
    y = np.zeros(n)
    for u in range(t0, T):
        alive = s < S
        sa = np.where(alive, s, 0)
        a = (sim.random(n)[:, None] > np.cumsum(pi[u, sa], axis=1)).sum(axis=1)
        a = np.minimum(a, A - 1)
        v = np.minimum((sim.random(n)[:, None] > np.cumsum(w[0, u, sa, a], axis=1)).sum(axis=1), V - 1)
        j = np.minimum((sim.random(n)[:, None] > np.cumsum(P[0, u, sa, a], axis=1)).sum(axis=1), J - 1)
        y += np.where(alive, values[v], 0.0)
        s = np.where(alive, j, s)
    se_mean = y.std() / np.sqrt(n)
    se_var = np.sqrt((np.mean((y - y.mean()) ** 4) - y.var() ** 2) / n)
    assert abs(y.mean() - mean[0]) < 4 * se_mean
    assert abs(y.var() - var[0]) < 4 * se_var
    assert abs(np.mean(y**2) - second[0]) < 4 * np.std(y**2) / np.sqrt(n)
    assert var[0] > 100 * se_var  # the comparison is not vacuous


@pytest.fixture(scope="module")
def synthetic():
    env = gym.make("sltd/Synthetic-v0")
    tar, exp = env.unwrapped.target_policy, env.unwrapped.expert_policy
    data = collect(env, exp, n_episodes=40, seed=3)
    agent = SLTD(cost=0.0, threshold=0.2, n_samples=30, n_bootstraps=1, sampler="numpy", seed=4)
    rule = agent.fit(data, tar, exp)
    return env, tar, exp, data, agent, rule


def _deferred_cell(rule):
    t, s = np.argwhere(rule.decisions)[0]
    return int(t), int(s)


def test_total_is_epistemic_plus_aleatoric_and_matches_a_posterior_monte_carlo(synthetic):
    """Law of total variance: draw an MDP, then a trajectory in it; the pooled variance is the total."""
    env, tar, exp, data, agent, rule = synthetic
    start = _deferred_cell(rule)
    dec = exact_decomposition(data, tar, exp, rule, start=start, agent=agent, n_models=40, seed=7)
    assert dec.total == dec.epistemic + dec.aleatoric
    # The raw second-moment recursion is a separate computation of the same total.
    assert dec.total == pytest.approx(dec.total_from_second_moments, rel=1e-10)
    assert np.all(dec.variances >= 0)
    # Monte-Carlo over the same K drawn MDPs (rewards drawn with each MDP's mean and
    # variance: the return's first two moments depend on no more).
    _, _, samplers = posterior_samplers(data, tar, exp, agent=agent, n_models=40, seed=7)
    step, K, J = _drawn_mdps(samplers)
    T, S, A = tar.table.shape
    pol = continuation_policy(tar.table, exp.table, rule, start[0])
    n = 120_000
    rng = np.random.default_rng(11)
    k = rng.integers(0, K, n)
    s = np.full(n, start[1])
    y = np.zeros(n)
    for u in range(start[0], T):
        P, r1, rv = step(u)
        alive = s < S
        sa = np.where(alive, s, 0)
        a = np.minimum((rng.random(n)[:, None] > np.cumsum(pol[u, sa], axis=1)).sum(axis=1), A - 1)
        r = r1[k, sa, a] + np.sqrt(rv[k, sa, a]) * rng.standard_normal(n)
        j = np.minimum((rng.random(n)[:, None] > np.cumsum(P[k, sa, a], axis=1)).sum(axis=1), J - 1)
        y += np.where(alive, r, 0.0)
        s = np.where(alive, j, s)
    mixture_var = dec.means.var() + dec.variances.mean()  # the K-component mixture's variance
    se_var = np.sqrt((np.mean((y - y.mean()) ** 4) - y.var() ** 2) / n)
    assert abs(y.var() - mixture_var) < 4 * se_var
    assert abs(y.mean() - dec.mean) < 4 * y.std() / np.sqrt(n)
    # Per draw: the between-draw spread of the simulated means is the epistemic part.
    per = np.array([y[k == i].mean() for i in range(K)])
    noise = np.mean([y[k == i].var() / np.sum(k == i) for i in range(K)])
    assert per.var(ddof=1) - noise == pytest.approx(dec.epistemic, rel=0.3)
    assert dec.epistemic > 0.02 * dec.aleatoric  # little data: a visible epistemic part


@pytest.mark.parametrize(
    ("variant", "reward_model", "bootstraps"),
    [("full", "auto", 1), ("stationary", "auto", 2), ("full", "normal_gamma", 2)],
)
def test_draws_are_sltds_own(synthetic, variant, reward_model, bootstraps):
    """The reward means are SLTD's sampler draws bit for bit; mean and spread are the planner's."""
    env, tar, exp, data, _, _ = synthetic
    agent = SLTD(
        cost=0.0,
        threshold=0.2,
        n_samples=12,
        n_bootstraps=bootstraps,
        variant=variant,
        reward_model=reward_model,
        sampler="numpy",
        seed=5,
    )
    rule = agent.fit(data, tar, exp)
    _, _, samplers = posterior_samplers(data, tar, exp, agent=agent, n_models=12, n_bootstraps=bootstraps, seed=5)
    heavy = reward_model == "normal_gamma"  # unvisited cells have shape 1: warned, see below
    step, K, _ = _drawn_mdps(samplers)
    assert K == 12 * bootstraps
    for t in (0, 7, 14):
        P, r1, rv = step(t)
        np.testing.assert_array_equal(r1, np.concatenate([s.rewards(t) for s in samplers]))
        np.testing.assert_array_equal(P, np.concatenate([s.transitions(t) for s in samplers]))
        assert np.all(rv >= 0) and np.all(np.isfinite(rv))
        if reward_model == "auto":  # categorical on Synthetic's two values {-5, 1}: Var = (1 - m)(m + 5)
            np.testing.assert_allclose(rv, (1 - r1) * (r1 + 5), rtol=1e-9, atol=1e-12)
    # At a deferred cell with c = 0, E_k[Y | mu_k] is the planner's V_mix,k, so the
    # decomposition's mean and (ddof=0) spread are the fit's value_mean and value_std.
    t, s = _deferred_cell(rule)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore" if heavy else "error", RuntimeWarning)
        dec = exact_decomposition(
            data, tar, exp, rule, start=(t, s), agent=agent, n_models=12, n_bootstraps=bootstraps, seed=5
        )
    assert dec.mean == pytest.approx(rule.arrays["value_mean"][t, s], rel=1e-9, abs=1e-9)
    assert np.sqrt(dec.epistemic * (K - 1) / K) == pytest.approx(rule.arrays["value_std"][t, s], rel=1e-6)


def test_normal_gamma_reward_variance_is_the_drawn_precisions_inverse(synthetic):
    """E[1 / tau] = rate / (shape - 1) under Gamma(shape, rate), checked where its variance is finite."""
    env, tar, exp, data, _, _ = synthetic
    agent = SLTD(n_samples=4000, n_bootstraps=1, reward_model="normal_gamma", sampler="numpy", seed=0)
    _, _, samplers = posterior_samplers(data, tar, exp, agent=agent, n_models=4000, seed=0)
    step, _, _ = _drawn_mdps(samplers)
    rw = samplers[0].posterior.rewards
    _, r1, rv = step(2)
    cells = rw.shape[2] > 3
    assert cells.sum() >= 3
    want = rw.rate[2][cells] / (rw.shape[2][cells] - 1)
    se = rv[:, cells].std(axis=0) / np.sqrt(len(rv))
    assert np.all(np.abs(rv[:, cells].mean(axis=0) - want) < 5 * se)
    # And the mean's spread given tau: Var(mu) = E[1 / (kappa tau)].
    var_mu = r1[:, cells].var(axis=0)
    np.testing.assert_allclose(var_mu, want / rw.kappa[2][cells], rtol=0.15)


def test_step_conditioning_matches_the_old_recursion_and_the_stationary_mdp(synthetic):
    """condition="step" (the paper's mu_{t_d}) against exact_moments, an independent raw-moment code."""
    env, tar, exp, data, agent, rule = synthetic
    t, s = _deferred_cell(rule)
    dec = exact_decomposition(data, tar, exp, rule, start=(t, s), agent=agent, n_models=30, condition="step", seed=3)
    _, _, samplers = posterior_samplers(data, tar, exp, agent=agent, n_models=30, seed=3)
    drawn, _, _ = _drawn_mdps(samplers)
    P_d, r1, rv = drawn(t)
    post = samplers[0].posterior
    mix = mixture_table(tar.table, exp.table, rule.decisions)
    mean, var = exact_moments(post, P_d, r1, rv + r1**2, exp.table, mix, t, s)
    np.testing.assert_allclose(dec.means, mean, rtol=1e-10)
    np.testing.assert_allclose(dec.variances, var, rtol=1e-8)
    assert dec.condition == "step"
    # Conditioning on less moves variance from the epistemic part to the aleatoric one.
    full = exact_decomposition(data, tar, exp, rule, start=(t, s), agent=agent, n_models=30, seed=3)
    assert dec.epistemic < full.epistemic
    assert dec.total == pytest.approx(full.total, rel=0.1)
    # Stationary: mu_{t_d} is the whole MDP, so the two conditionings coincide.
    stat = SLTD(variant="stationary", n_samples=8, sampler="numpy", seed=0)
    a = exact_decomposition(data, tar, exp, rule, start=(t, s), agent=stat, n_models=8, condition="step")
    b = exact_decomposition(data, tar, exp, rule, start=(t, s), agent=stat, n_models=8, condition="mdp")
    np.testing.assert_array_equal(a.means, b.means)
    with pytest.raises(ValueError, match="condition='step' needs n_bootstraps=1"):
        exact_decomposition(data, tar, exp, rule, start=(t, s), n_models=5, n_bootstraps=2, condition="step")
    with pytest.raises(ValueError, match="condition must be one of"):
        exact_decomposition(data, tar, exp, rule, start=(t, s), n_models=5, condition="posterior")


def test_normal_gamma_unvisited_cells_are_flagged(synthetic):
    """Shape <= 1 (the empirical prior's unvisited cells): E[1/tau] is infinite; warn (mdp) or refuse (step)."""
    env, tar, exp, data, _, rule = synthetic
    ng = SLTD(reward_model="normal_gamma", n_samples=5, sampler="numpy", seed=0)
    with pytest.warns(RuntimeWarning, match=r"shape <= 1 .* heavy-tailed"):
        dec = exact_decomposition(data, tar, exp, rule, start=(0, 0), agent=ng, n_models=5)
    assert dec.heavy_tailed_cells > 0 and np.isfinite(dec.aleatoric)
    with pytest.raises(ValueError, match="the predictive reward variance is infinite"):
        exact_decomposition(data, tar, exp, rule, start=(0, 0), agent=ng, n_models=5, condition="step")
    cat = exact_decomposition(data, tar, exp, rule, start=(0, 0), n_models=5)
    assert cat.heavy_tailed_cells == 0


def test_standard_errors_are_the_jackknife(synthetic):
    env, tar, exp, data, agent, rule = synthetic
    dec = exact_decomposition(data, tar, exp, rule, start=_deferred_cell(rule), agent=agent, n_models=25, seed=1)
    se = dec.standard_errors()
    K = dec.n_models
    assert se["aleatoric"] == pytest.approx(dec.variances.std(ddof=1) / np.sqrt(K), rel=1e-10)
    assert se["mean"] == pytest.approx(dec.means.std(ddof=1) / np.sqrt(K), rel=1e-10)
    # The plain jackknife loop, as written in textbooks.
    loo = []
    for i in range(K):
        keep = np.arange(K) != i
        e = dec.means[keep].var(ddof=1)
        a = dec.variances[keep].mean()
        loo.append((e, a + e, e / (a + e)))
    loo = np.array(loo)
    jack = np.sqrt((K - 1) / K * ((loo - loo.mean(axis=0)) ** 2).sum(axis=0))
    assert se["epistemic"] == pytest.approx(jack[0], rel=1e-8)
    assert se["total"] == pytest.approx(jack[1], rel=1e-8)
    assert se["epistemic_fraction"] == pytest.approx(jack[2], rel=1e-8)


def test_acting_policy_and_permanent_rules_are_honoured(synthetic):
    env, tar, exp, data, agent, rule = synthetic
    start = _deferred_cell(rule)
    T, S, A = tar.table.shape
    other = TabularPolicy(np.random.default_rng(0).dirichlet(np.ones(A), size=(T, S)), name="recommender")
    with_acting = DeferralPolicy(rule.probabilities, rule.decisions)
    with_acting.acting_policy = other  # the attribute another helper adds to DeferralPolicy
    kw = {"start": start, "agent": agent, "n_models": 10, "seed": 2}
    a = exact_decomposition(data, tar, exp, with_acting, **kw)
    b = exact_decomposition(data, other, exp, rule, **kw)
    c = exact_decomposition(data, tar, exp, rule, **kw)
    np.testing.assert_array_equal(a.means, b.means)
    np.testing.assert_array_equal(a.variances, b.variances)
    assert not np.allclose(a.means, c.means)  # the acting policy matters here
    # The Monte-Carlo decomposition follows the acting policy too (rollout and mixture).
    mc = {"n_models": 3, "n_trajectories": 4, "seed": 0}
    np.testing.assert_array_equal(
        decompose_uncertainty(env, data, tar, exp, with_acting, **mc).outcomes,
        decompose_uncertainty(env, data, other, exp, rule, **mc).outcomes,
    )
    # A permanent hand-over keeps the expert after t: the same as "always defer".
    permanent = DeferralPolicy(rule.probabilities, rule.decisions, permanent=True)
    p = exact_decomposition(data, tar, exp, permanent, **kw)
    q = exact_decomposition(data, tar, exp, DeferralPolicy.always(T, S), **kw)
    np.testing.assert_array_equal(p.means, q.means)
    np.testing.assert_array_equal(p.variances, q.variances)
    bad = DeferralPolicy(rule.probabilities, rule.decisions)
    bad.acting_policy = TabularPolicy(np.full((T, S, 3), 1 / 3))
    with pytest.raises(ValueError, match=r"acting_policy has shape \(15, 8, 3\) but the target's is \(15, 8, 2\)"):
        exact_decomposition(data, tar, exp, bad, **kw)
    with pytest.raises(ValueError, match="acting_policy has shape"):
        decompose_uncertainty(env, data, tar, exp, bad, **mc)


def test_rollout_start_is_the_first_deferral(synthetic):
    env, tar, exp, data, agent, rule = synthetic
    dec = exact_decomposition(data, tar, exp, rule, env="sltd/Synthetic-v0", agent=agent, n_models=5, seed=0)
    assert rule.defer(dec.state, dec.t)
    assert isinstance(dec, ExactDecomposition) and dec.n_episodes == 40


def test_bad_input(synthetic):
    env, tar, exp, data, agent, rule = synthetic
    with pytest.raises(ValueError, match="needs at least 3 drawn MDPs, got 2"):
        exact_decomposition(data, tar, exp, rule, start=(0, 0), n_models=2)
    with pytest.raises(ValueError, match=r"needs a start \(t, s\) or an env"):
        exact_decomposition(data, tar, exp, rule, n_models=5)
    with pytest.raises(ValueError, match=r"start \(t=15, state=0\) is outside the horizon T=15"):
        exact_decomposition(data, tar, exp, rule, start=(15, 0), n_models=5)
    with pytest.raises(TypeError, match="t must be an integer, got float"):
        exact_decomposition(data, tar, exp, rule, start=(1.5, 0), n_models=5)
    with pytest.raises(ValueError, match=r"start must be a pair \(t, s\)"):
        exact_decomposition(data, tar, exp, rule, start=3, n_models=5)
    with pytest.raises(ValueError, match=r"decisions has shape \(3, 8\)"):
        exact_decomposition(data, tar, exp, DeferralPolicy.never(3, 8), start=(0, 0), n_models=5)
    with pytest.raises(TypeError, match="agent must be a tabular SLTD"):
        exact_decomposition(data, tar, exp, rule, start=(0, 0), agent=object(), n_models=5)
    with pytest.raises(ValueError, match="never deferred"):
        exact_decomposition(data, tar, exp, DeferralPolicy.never(15, 8), env=env, n_models=5)
    P, w, values, pi = _random_mdp(np.random.default_rng(0), 1, 2, 2, 2, 2, 2)
    r1, rv = _reward_moments(w, values)
    with pytest.raises(ValueError, match="reward_var must be >= 0"):
        return_moments(P, r1, -np.abs(rv) - 1, pi, 0, 0)
    with pytest.raises(ValueError, match="transitions rows must be probability distributions"):
        return_moments(2 * P, r1, rv, pi, 0, 0)
    with pytest.raises(ValueError, match="reward_mean must be finite"):
        return_moments(P, np.full_like(r1, np.nan), rv, pi, 0, 0)
    with pytest.raises(ValueError, match=r"policy must have shape \(2, 2, 2\)"):
        return_moments(P, r1, rv, pi[:1], 0, 0)


def _parse(table: str) -> list[list[float]]:
    rows = []
    for line in table.splitlines()[4:]:
        if "true MDP" in line:
            continue
        rows.append([float(x) for x in re.findall(r"-?\d+\.\d+", line)])
    return rows


def test_data_size_study_fast():
    """A small version of the declared study: the parts add up as printed, the share grows as data shrink."""
    study = data_size_study(batch_sizes=(300, 15), n_models=40, n_samples=20, n_bootstraps=1, seed=0)
    assert list(study.rows) == [15, 300]
    small, large = study.rows[15], study.rows[300]
    assert (small.t, small.state) == (large.t, large.state) == (study.t, study.state)
    assert small.epistemic_fraction > 3 * large.epistemic_fraction
    table = format_decomposition_table(study)
    for _mean, _, epi, _, ale, _, tot, _, share, _ in _parse(table):
        assert abs(epi + ale - tot) <= 0.0015
        assert share == pytest.approx(100 * epi / tot, abs=0.01)
    assert study.truth is not None and study.truth[1] > 0
    assert "the true MDP" in table
    recs = study.records()
    assert recs[0]["n_episodes"] == 15 and recs[0]["epistemic_se"] > 0
    with pytest.raises(ValueError, match="batch_sizes must be distinct"):
        data_size_study(batch_sizes=(30, 30))
    with pytest.raises(ValueError, match="rule must be one of"):
        data_size_study(batch_sizes=(30,), rule="mine")
    with pytest.raises(ValueError, match="batch size must be >= 2, got 1"):
        data_size_study(batch_sizes=(1, 30))


@pytest.mark.slow
def test_data_size_study_declared():
    """The declared study: the epistemic share grows at every step down in data, beyond 2 s.e."""
    study = data_size_study()
    assert tuple(study.rows) == BATCH_SIZES
    decs = [study.rows[n] for n in BATCH_SIZES]
    for smaller, larger in zip(decs, decs[1:], strict=False):
        se = np.hypot(smaller.standard_errors()["epistemic_fraction"], larger.standard_errors()["epistemic_fraction"])
        assert smaller.epistemic_fraction - larger.epistemic_fraction > 2 * se
    for _mean, _, epi, _, ale, _, tot, _, _share, _ in _parse(study.table()):
        assert abs(epi + ale - tot) <= 0.0015
