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
@pytest.mark.parametrize("shape", [0.07, 0.5, 1.0, 3.0, 7.5, 16.0, 17.0, 250.0])
def test_gamma_shapes(shape):
    x = K.variates(2, 60_000, 777, shape, K.KE, K.WE, K.FE)
    assert stats.kstest(x, stats.gamma(shape).cdf).pvalue > 1e-3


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
