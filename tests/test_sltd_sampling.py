"""The fast samplers draw from the exact posterior (fixed-seed statistical tests)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from agents.sltd import NumpySampler, TabularPosterior
from agents.sltd import _kernels as K
from agents.sltd.posterior import CategoricalRewards, NormalGammaRewards

needs_numba = pytest.mark.skipif(not K.HAVE_NUMBA, reason="numba not installed")
ALPHA_ROWS = np.array(
    [
        [1.0, 1.0, 1.0, 1.0],  # the default prior, unvisited: the exponential path
        [1.0, 4.0, 2.0, 9.0],  # integer counts: sums of exponentials
        [0.5, 0.5, 30.5, 3.5],  # half-integer and large shapes: Marsaglia-Tsang
        [0.05, 0.2, 0.1, 1.3],  # tiny shapes: the boosted path
    ]
)


def make_posterior(alpha_rows, n_actions=1, T=1):
    S = alpha_rows.shape[0]
    alpha = np.broadcast_to(alpha_rows[None, :, None, :], (T, S, n_actions, alpha_rows.shape[1])).copy()
    rewards = CategoricalRewards(values=np.array([-5.0, 1.0]), alpha=np.ones((T, S, n_actions, 2)))
    return TabularPosterior(alpha=alpha, rewards=rewards, horizon=T, stationary=False)


def ks_dirichlet_marginals(rows, alpha_rows):
    """Min KS p-value of each coordinate against its exact Beta marginal."""
    pvals = []
    for s, alpha in enumerate(alpha_rows):
        a0 = alpha.sum()
        for j, a in enumerate(alpha):
            pvals.append(stats.kstest(rows[:, s, 0, j], stats.beta(a, a0 - a).cdf).pvalue)
    return min(pvals), len(pvals)


@needs_numba
def test_ziggurat_exponential():
    x = K.variates(0, 200_000, 12345, 1.0, K.KE, K.WE, K.FE)
    assert stats.kstest(x, "expon").pvalue > 1e-3
    # the tail beyond the ziggurat's base layer is drawn too
    assert x.max() > 9.0


@needs_numba
def test_ziggurat_normal():
    x = K.variates(1, 400_000, 4321, 1.0, K.KE, K.WE, K.FE)
    assert stats.kstest(x, "norm").pvalue > 1e-3
    # The tail beyond the base layer (|x| > 3.654) has the right mass.
    tail = np.mean(np.abs(x) > 3.7)
    expected = 2 * stats.norm.sf(3.7)
    assert abs(tail - expected) < 4 * np.sqrt(expected / x.size)


@needs_numba
@pytest.mark.parametrize("shape", [0.01, 0.07, 0.5, 1.0, 1.01, 3.0, 3.01, 7.5, 16.0, 17.0, 30.01, 250.0])
def test_gamma_shapes(shape):
    """KS and the first two moments against scipy's Gamma(shape): the inlined Marsaglia-Tsang
    path (non-integer shapes >= 1, e.g. count + 0.01) and its U^(1/a) boost below 1."""
    x = K.variates(2, 60_000, 777, shape, K.KE, K.WE, K.FE)
    if shape >= 0.05:  # below, float64 rounds a visible share of draws to ~0: the moments test them
        assert stats.kstest(x, stats.gamma(shape).cdf).pvalue > 1e-3
    se_mean = np.sqrt(shape / x.size)  # Var = shape
    assert abs(x.mean() - shape) < 5 * se_mean
    se_var = np.sqrt((2 * shape**2 + 6 * shape) / x.size)  # (mu_4 - sigma^4) / n, mu_4 = 3k^2 + 6k
    assert abs(x.var() - shape) < 5 * se_var


@pytest.mark.parametrize("path", ["numpy", "numba"])
def test_dirichlet_rows_have_exact_marginals(path):
    post = make_posterior(ALPHA_ROWS)
    n = 20_000
    if path == "numba":
        if not K.HAVE_NUMBA:
            pytest.skip("numba not installed")
        from agents.sltd import NumbaSampler

        rows = NumbaSampler(post, n, base_seed=99, bootstrap=0).transitions(0)
    else:
        rows = NumpySampler(post, n, np.random.SeedSequence(99)).transitions(0)
    np.testing.assert_allclose(rows.sum(axis=-1), 1.0)
    p_min, m = ks_dirichlet_marginals(rows, ALPHA_ROWS)
    assert p_min > 1e-3 / m  # Bonferroni over the coordinates
    # Covariances of a Dirichlet: -a_i a_j / (a0^2 (a0 + 1)).
    a = ALPHA_ROWS[1]
    a0 = a.sum()
    cov = np.cov(rows[:, 1, 0, :].T)
    np.testing.assert_allclose(cov[0, 1], -a[0] * a[1] / (a0**2 * (a0 + 1)), atol=4e-4)


@needs_numba
def test_fused_expectations_equal_materialized_rows():
    from agents.sltd import NumbaSampler

    post = make_posterior(ALPHA_ROWS, n_actions=2)
    sp = NumbaSampler(post, 50, base_seed=5, bootstrap=1)
    values = np.random.default_rng(0).normal(size=(3, 50, 4))
    fused = sp.expected_next(0, values)
    rows = sp.transitions(0)
    np.testing.assert_allclose(fused, np.einsum("ksaj,gkj->gksa", rows, values), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("path", ["numpy", "numba"])
def test_reward_samplers(path):
    if path == "numba" and not K.HAVE_NUMBA:
        pytest.skip("numba not installed")
    T, S, A = 1, 2, 1
    cat = CategoricalRewards(values=np.array([-5.0, 1.0]), alpha=np.array([[[[2.0, 6.0]], [[0.5, 0.5]]]]))
    ng = NormalGammaRewards(
        mu=np.full((T, S, A), 1.5),
        kappa=np.full((T, S, A), 4.0),
        shape=np.full((T, S, A), 3.0),
        rate=np.full((T, S, A), 2.0),
    )
    alpha = np.ones((T, S, A, 2))
    n = 40_000
    for rewards in (cat, ng):
        post = TabularPosterior(alpha=alpha, rewards=rewards, horizon=T, stationary=False)
        if path == "numba":
            from agents.sltd import NumbaSampler

            r = NumbaSampler(post, n, base_seed=3, bootstrap=0).rewards(0)
        else:
            r = NumpySampler(post, n, np.random.SeedSequence(3)).rewards(0)
        if rewards is cat:
            # E[w . v] with w ~ Dir(2, 6): -5 * 2/8 + 1 * 6/8; w_1 ~ Beta(2, 6) exactly.
            w1 = (r[:, 0, 0] + 5.0) / 6.0
            assert stats.kstest(w1, stats.beta(6.0, 2.0).cdf).pvalue > 1e-3
        else:
            # The marginal of mu is Student-t with 2*shape dof, scale sqrt(rate / (shape kappa)).
            t = stats.t(df=6.0, loc=1.5, scale=np.sqrt(2.0 / (3.0 * 4.0)))
            assert stats.kstest(r[:, 0, 0], t.cdf).pvalue > 1e-3


@needs_numba
def test_streams_do_not_depend_on_threads():
    import numba

    from agents.sltd import NumbaSampler

    post = make_posterior(ALPHA_ROWS, n_actions=3)
    values = np.random.default_rng(1).normal(size=(1, 64, 4))
    n = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        one = NumbaSampler(post, 64, 11, 0).expected_next(0, values)
        numba.set_num_threads(n)
        many = NumbaSampler(post, 64, 11, 0).expected_next(0, values)
    finally:
        numba.set_num_threads(n)
    np.testing.assert_array_equal(one, many)
    other = NumbaSampler(post, 64, 12, 0).expected_next(0, values)
    assert not np.array_equal(one, other)


@pytest.mark.parametrize("sampler_kind", ["numba", "numpy", "mean"])
def test_policy_expected_next_matches_the_per_action_contraction(sampler_kind):
    # What the planner uses (policy-averaged, summed over actions before the G value
    # vectors) against the per-action contraction written out: sum_a pi(a|s) E_theta[V].
    from agents.sltd.posterior import MeanSampler, NumbaSampler, policy_expected_next

    if sampler_kind == "numba" and not K.HAVE_NUMBA:
        pytest.skip("numba not installed")
    rng = np.random.default_rng(17)
    alpha_rows = np.vstack([ALPHA_ROWS, 1.0 + rng.integers(0, 5, (2, 4))])
    post = make_posterior(alpha_rows, n_actions=3, T=2)
    S, A, J = 6, 3, 4
    sp = {
        "numba": lambda: NumbaSampler(post, 7, 99, 0),
        "numpy": lambda: NumpySampler(post, 7, np.random.SeedSequence(99)),
        "mean": lambda: MeanSampler(post),
    }[sampler_kind]()
    n_k = sp.n_samples
    values = rng.normal(size=(5, n_k, J))
    pols = rng.dirichlet(np.ones(A), size=(2, S))
    pols[1, 0] = [0.0, 1.0, 0.0]  # a deterministic row (zero weights are skipped)
    got = policy_expected_next(sp, 1, values, pols)
    rows = sp.transitions(1)  # (K, S, A, J), the same draws
    want = np.einsum("psa,ksaj,gkj->pgks", pols, rows, values)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
    # The generic fallbacks (materialized rows; per-action expected_next) agree too.
    np.testing.assert_allclose(
        np.einsum("gksa,psa->pgks", sp.expected_next(1, values), pols), want, rtol=1e-12, atol=1e-12
    )


# --- tiny pseudo-counts (issue 14, item 2): log-space rows, no retry loop -------------------
TINY_ROWS = np.array(
    [
        [1e-4, 2e-4, 3e-4, 4e-4],  # SLTD(prior=1e-4) on unvisited cells
        [1e-300, 2e-300, 3e-300, 4e-300],  # every ordinary gamma underflows
        [1e-300, 2e-300, 1e-4, 0.3],  # mixed, still below LOG_SPACE_BELOW
        [0.1, 0.1, 0.1, 0.2],  # at LOG_SPACE_BELOW: the ordinary draws
    ]
)
#: Thresholds x of the checks P(p_j <= x) = Beta cdf: they see the fine structure a
#: rounded (one-hot) sampler would miss, e.g. P(p_j <= 1e-250) = 0.850 vs 0.9 for one-hot.
CDF_POINTS = (1e-250, 1e-100, 1e-20, 0.5, 1 - 1e-10)


def beta_cdf(x, a, b):
    """The Beta(a, b) cdf at ``x`` in (0, 1), with the a -> 0 limit where scipy's loses it."""
    if a < 1e-200:  # X is 1 with probability a / (a + b) and 0 otherwise, up to O(a)
        return 1.0 - a / (a + b)
    return stats.beta(a, b).cdf(x)


def tiny_rows(path, n):
    post = make_posterior(TINY_ROWS)
    if path == "numba":
        if not K.HAVE_NUMBA:
            pytest.skip("numba not installed")
        from agents.sltd import NumbaSampler

        return NumbaSampler(post, n, base_seed=7, bootstrap=0).transitions(0)
    return NumpySampler(post, n, np.random.SeedSequence(7)).transitions(0)


@pytest.mark.parametrize("path", ["numpy", "numba"])
def test_tiny_pseudo_counts_have_exact_marginals(path):
    n = 20_000
    rows = tiny_rows(path, n)
    assert np.all(np.isfinite(rows)) and np.all(rows >= 0)
    np.testing.assert_allclose(rows.sum(axis=-1), 1.0)
    checks = [(s, j, x) for s in range(len(TINY_ROWS)) for j in range(4) for x in CDF_POINTS]
    for s, j, x in checks:
        a = TINY_ROWS[s]
        want = beta_cdf(x, a[j], a.sum() - a[j])
        got = np.mean(rows[:, s, 0, j] <= x)
        # 4.5 s.e. of a binomial frequency: Bonferroni over the checks at level ~1e-3
        assert abs(got - want) <= 4.5 * np.sqrt(want * (1 - want) / n) + 1.0 / n, (s, j, x, got, want)


@pytest.mark.parametrize("path", ["numpy", "numba"])
@pytest.mark.parametrize("row", [0, 1], ids=["1e-4", "1e-300"])
def test_tiny_pseudo_counts_put_the_mass_on_one_coordinate(path, row):
    # Dir(c * a) for c -> 0 is one-hot on coordinate i with probability a_i / sum(a).
    n = 20_000
    p = tiny_rows(path, n)[:, row, 0]
    a = TINY_ROWS[row]
    near_one = p.max(axis=-1) > 1 - 1e-6
    assert near_one.mean() > (0.98 if row == 0 else 1 - 1e-12)
    counts = np.bincount(p.argmax(axis=-1), minlength=4)
    assert stats.chisquare(counts, a / a.sum() * n).pvalue > 1e-3


@needs_numba
def test_fused_kernels_draw_the_same_tiny_rows():
    from agents.sltd import NumbaSampler

    post = make_posterior(TINY_ROWS, n_actions=2)
    sp = NumbaSampler(post, 40, base_seed=5, bootstrap=1)
    rows = sp.transitions(0)
    for g in (1, 3):  # the on-the-fly contraction and the buffered one
        values = np.random.default_rng(g).normal(size=(g, 40, 4))
        want = np.einsum("ksaj,gkj->gksa", rows, values)
        np.testing.assert_allclose(sp.expected_next(0, values), want, rtol=1e-12, atol=1e-12)
    pols = np.random.default_rng(0).dirichlet(np.ones(2), size=(2, len(TINY_ROWS)))
    values = np.random.default_rng(3).normal(size=(3, 40, 4))
    from agents.sltd.posterior import policy_expected_next

    want = np.einsum("psa,ksaj,gkj->pgks", pols, rows, values)
    np.testing.assert_allclose(policy_expected_next(sp, 0, values, pols), want, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("path", ["numpy", "numba"])
@pytest.mark.parametrize("scale", [1e-4, 1e-300])
def test_tiny_reward_prior_draws_reward_values(path, scale):
    # w ~ Dir(scale * (1, 3)) over values (-5, 1): E[w . v] is -5 or 1 (nearly), 1 with probability 3/4.
    if path == "numba" and not K.HAVE_NUMBA:
        pytest.skip("numba not installed")
    cat = CategoricalRewards(values=np.array([-5.0, 1.0]), alpha=np.array([[[[scale, 3 * scale]]]]))
    post = TabularPosterior(alpha=np.ones((1, 1, 1, 2)), rewards=cat, horizon=1, stationary=False)
    n = 20_000
    if path == "numba":
        from agents.sltd import NumbaSampler

        r = NumbaSampler(post, n, base_seed=3, bootstrap=0).rewards(0)[:, 0, 0]
    else:
        r = NumpySampler(post, n, np.random.SeedSequence(3)).rewards(0)[:, 0, 0]
    near = np.isclose(r, 1.0, atol=1e-3) | np.isclose(r, -5.0, atol=1e-3)
    assert near.mean() > 0.99
    hi = np.mean(r > -2.0)
    assert abs(hi - 0.75) < 4.5 * np.sqrt(0.75 * 0.25 / n)


@pytest.mark.parametrize(
    ("alpha", "message"),
    [
        (0.0, "transition pseudo-counts must be finite and > 0, got 0.0"),
        (-1.0, "transition pseudo-counts must be finite and > 0, got -1.0"),
        (np.nan, "transition pseudo-counts must be finite and > 0, got nan"),
        (np.inf, "transition pseudo-counts must be finite and > 0, got inf"),
    ],
)
def test_posterior_refuses_pseudo_counts_no_draw_can_serve(alpha, message):
    rows = ALPHA_ROWS.copy()
    rows[2, 1] = alpha
    with pytest.raises(ValueError, match=message):
        make_posterior(rows)


def test_log_space_dirichlet_refuses_bad_pseudo_counts():
    from agents.sltd.posterior import log_space_dirichlet

    with pytest.raises(ValueError, match="Dirichlet pseudo-counts must be finite and > 0, got -0.5"):
        log_space_dirichlet(np.random.default_rng(0), np.array([[1.0, -0.5]]))


@needs_numba
def test_stationary_mixtures_are_reused_bitwise(monkeypatch):
    """The stationary model's policy mixtures are drawn once while the policies repeat.

    Oracle: the same fit with the cache disabled, which re-draws the mixtures from the same
    streams at every step; a step whose policies change is drawn afresh.
    """
    import gymnasium as gym

    from agents import SLTD, collect
    from agents.sltd import posterior as post

    env = gym.make("sltd/Synthetic-v0")
    u = env.unwrapped
    data = collect(env, u.expert_policy, n_episodes=40, seed=0)
    T, S, A = u.target_policy.table.shape
    stationary_target = np.broadcast_to(u.target_policy.table[0], (T, S, A)).copy()
    calls = []
    draw = K.dirichlet_policy_rows
    monkeypatch.setattr(K, "dirichlet_policy_rows", lambda *a: (calls.append(1), draw(*a))[1])

    def fit(target, cache):
        monkeypatch.setattr(post, "STATIONARY_CACHE_BYTES", cache)
        calls.clear()
        agent = SLTD(variant="stationary", n_samples=30, n_bootstraps=2, seed=3)
        grid = agent.fit_grid(data, target, u.expert_policy, [0.0, 1.0], [0.2, 0.6])
        return np.stack([g.probabilities for g in grid.values()]), len(calls)

    expert = u.expert_policy.table
    default = post.STATIONARY_CACHE_BYTES
    for target in (stationary_target, u.target_policy.table):
        cached, n_cached = fit(target, default)
        fresh, n_fresh = fit(target, 0)
        assert np.array_equal(cached, fresh)
        assert n_fresh == 2 * T  # a draw per bootstrap and step without the cache
        draws = 1 + sum(  # the backward pass draws afresh where step t's policies differ from t + 1's
            not (np.array_equal(target[t], target[t + 1]) and np.array_equal(expert[t], expert[t + 1]))
            for t in range(T - 1)
        )
        assert n_cached == 2 * draws  # 3 of Synthetic-v0's 15 steps: the policies change twice
