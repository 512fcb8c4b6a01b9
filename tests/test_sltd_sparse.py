"""SLTD(support="observed"): the structural-zero posterior, its sparse samplers, and the DP on them.

Oracles: the support against a plain loop over the episodes; the sparse counts against the
dense posterior's; the sparse numpy gammas against numpy's dense gammas of a prior that is
0 off the support (same generator, bitwise); the numba rows against their exact Beta
marginals; the vectorized DP on sparse draws against Algorithm 1's loops on the same draws
materialized; and skipping unused actions against not skipping (bitwise).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from agents import SLTD
from agents.sltd import TabularPosterior, plan, plan_loop, sparse
from agents.sltd import _kernels as K
from agents.sltd.sparse import SparseNumbaSampler, SparseNumpySampler, SparsePosterior, Support, sparse_dirichlet_rows
from tests.test_sltd import materialize, random_problem

needs_numba = pytest.mark.skipif(not K.HAVE_NUMBA, reason="numba not installed")


def loop_support(data, terminal):
    """The support as the docstring states it, from a loop over the episodes."""
    S = data.n_states
    seen = [set() for _ in range(S)]
    for ep in data:
        for i in range(len(ep.actions)):
            s = int(ep.observations[i])
            end = bool(ep.terminations[i]) and terminal
            seen[s].add(S if end else int(ep.observations[i + 1]))
    out = []
    for s in range(S):
        row = seen[s] or {s}  # a state never left: a self-loop
        if terminal:
            row = row | {S}
        out.append(sorted(row))
    return out


@pytest.mark.parametrize("terminate", [False, True])
def test_support_matches_a_loop_over_the_episodes(terminate):
    data, _, _ = random_problem(3, S=9, n_episodes=12, terminate=terminate)
    terminal = bool(data.terminations.any())
    sup = Support.observed(data, terminal)
    expect = loop_support(data, terminal)
    got = [list(sup.indices[sup.indptr[s] : sup.indptr[s + 1]]) for s in range(data.n_states)]
    assert got == expect
    assert sup.n_next == data.n_states + terminal
    assert sup.nnz < data.n_states * sup.n_next  # sparse indeed on this problem


@pytest.mark.parametrize("stationary", [False, True])
def test_sparse_counts_equal_the_dense_counts_on_the_support(stationary):
    data, _, _ = random_problem(4, S=7, n_episodes=25, terminate=True)
    sup = Support.observed(data, True)
    sp = SparsePosterior.from_dataset(data, sup, prior=0.25, stationary=stationary)
    dn = TabularPosterior.from_dataset(data, prior=0.25, stationary=stationary, terminal=True)
    mask = sup.dense_mask()[:, None, :]
    for m in range(dn.alpha.shape[0]):
        dense_sparse = sp.dense_alpha(m)
        np.testing.assert_array_equal(
            dense_sparse[np.broadcast_to(mask, dense_sparse.shape)],
            dn.alpha[m][np.broadcast_to(mask, dense_sparse.shape)],
        )
        assert np.all(dense_sparse[~np.broadcast_to(mask, dense_sparse.shape)] == 0)
        assert np.all(dn.alpha[m][~np.broadcast_to(mask, dense_sparse.shape)] == 0.25)  # no count off the support
    np.testing.assert_array_equal(sp.rewards.alpha, dn.rewards.alpha)  # rewards do not depend on the support


def test_sparse_numpy_gammas_are_the_dense_gammas_of_a_zero_off_support_prior():
    """numpy's standard_gamma(0) is 0 and consumes nothing: the same generator gives the same support gammas."""
    data, _, _ = random_problem(5, S=8, n_episodes=15, terminate=True)
    post = SparsePosterior.from_dataset(data, Support.observed(data, True), prior=1.0)
    K_, m = 6, 2
    dense = post.dense_alpha(m)  # 0 off the support
    g_dense = np.random.default_rng(11).standard_gamma(np.broadcast_to(dense, (K_, *dense.shape)))
    g_sparse = np.random.default_rng(11).standard_gamma(np.broadcast_to(post.alpha[m], (K_, post.alpha.shape[1])))
    mask = np.broadcast_to(post.support.dense_mask()[:, None, :], dense.shape)
    np.testing.assert_array_equal(g_sparse, g_dense[:, mask])  # bitwise, in the dense (s, a, j) order
    assert np.all(g_dense[:, ~mask] == 0)
    # the rows: the normalized dense gammas, restricted to the support
    rows = sparse_dirichlet_rows(
        np.random.default_rng(11), np.random.default_rng(12), post.alpha[m], post.row_offsets(), K_
    )
    np.testing.assert_allclose(rows, (g_dense / g_dense.sum(-1, keepdims=True))[:, mask], rtol=1e-14, atol=0)


def test_full_support_makes_the_sparse_posterior_the_dense_one():
    """Where every (s, s') was observed the structural zeros are void: the same posterior and draws."""
    data, tar, exp = random_problem(6, S=3, A=2, n_episodes=200)
    sup = Support.observed(data, False)
    assert sup.nnz == 9
    sp = SparsePosterior.from_dataset(data, sup, prior=0.7)
    dn = TabularPosterior.from_dataset(data, prior=0.7)
    for m in range(dn.alpha.shape[0]):
        np.testing.assert_array_equal(sp.dense_alpha(m), dn.alpha[m])
    seed = np.random.SeedSequence(9)
    from agents.sltd import NumpySampler
    from agents.sltd.posterior import dirichlet_from_gammas

    a, b = SparseNumpySampler(sp, 5, seed), NumpySampler(dn, 5, seed)
    for t in range(dn.horizon):
        # each row is the dense sampler's Dirichlet construction from that row's own generator
        P = a.transitions(t)
        for s in range(3):
            for act in range(2):
                rng = a._row_rng(t, s * 2 + act)
                alpha = np.broadcast_to(dn.alpha[t, s, act], (5, 3))
                expect = dirichlet_from_gammas(rng.standard_gamma(alpha), alpha, rng)
                np.testing.assert_allclose(P[:, s, act], expect, rtol=1e-14, atol=0)
        np.testing.assert_array_equal(a.rewards(t), b.rewards(t))


@needs_numba
@pytest.mark.parametrize("prior", [1.0, 0.3, 0.05, 1e-4])
def test_numba_sparse_rows_have_the_exact_beta_marginals(prior):
    """Each drawn entry of Dir(alpha) is Beta(alpha_j, sum - alpha_j); prior 0.05 includes log-space rows."""
    data, _, _ = random_problem(7, S=5, A=2, n_episodes=6, terminate=True)
    post = SparsePosterior.from_dataset(data, Support.observed(data, True), prior=prior)
    n = 4000
    P = SparseNumbaSampler(post, n, 2024, 0).transitions(1)
    alpha = post.dense_alpha(1)
    assert np.all(P[:, alpha == 0] == 0)  # structural zeros
    pvals, z = [], []
    for s in range(post.n_states):
        for a in range(post.n_actions):
            a0 = alpha[s, a].sum()
            for j in np.flatnonzero(alpha[s, a]):
                aj = alpha[s, a, j]
                if aj == a0:
                    continue
                # the mean, against the closed form, in standard errors (every coordinate)
                sd = np.sqrt(aj * (a0 - aj) / (a0**2 * (a0 + 1)))
                z.append((P[:, s, a, j].mean() - aj / a0) / (sd / np.sqrt(n)))
                marginal = stats.beta(aj, a0 - aj)
                if marginal.sf(1 - 1e-12) > 1e-3 or marginal.cdf(1e-300) > 1e-3:
                    # float64 rounds these draws to 1 (or 0): KS cannot apply, the mean test does
                    continue
                pvals.append(stats.kstest(P[:, s, a, j], marginal.cdf).pvalue)
    assert np.max(np.abs(z)) < 4.5
    # Bonferroni over all the coordinates tested; fixed seed, so the test is deterministic
    assert min(pvals) > 1e-3 / len(pvals)
    if prior == 1e-4:  # unvisited rows: their gammas underflow, so the log-space path drew them
        tiny = alpha.sum(-1) < 1e-3
        assert tiny.any()
        assert np.mean(P[:, tiny].max(-1) > 1 - 1e-9) > 0.99  # Dir(1e-4, ...) is one-hot but for ~1e-4


def sparse_samplers(data, kind, variant, prior=0.4, n_samples=4):
    terminal = bool(data.terminations.any())
    sup = Support.observed(data, terminal)
    out = []
    for b in range(2):
        post = SparsePosterior.from_dataset(
            data.bootstrap(np.random.default_rng(b)), sup, prior=prior, stationary=variant == "stationary"
        )
        if kind == "numpy":
            out.append(SparseNumpySampler(post, n_samples, np.random.SeedSequence([5, b])))
        else:
            out.append(SparseNumbaSampler(post, n_samples, 77, b))
    return out


@pytest.mark.parametrize("kind", ["numpy", pytest.param("numba", marks=needs_numba)])
@pytest.mark.parametrize("variant", ["full", "stationary", "one_step"])
@pytest.mark.parametrize("terminate", [False, True])
def test_dp_on_sparse_draws_matches_algorithm1_loops(kind, variant, terminate):
    data, tar, exp = random_problem(8, S=6, terminate=terminate)
    samplers = sparse_samplers(data, kind, variant)
    costs, taus = np.array([0.0, 0.05, 0.3]), np.array([0.5, 0.2, 0.1])
    res = plan(samplers, tar, exp, costs, taus, variant=variant)
    P, R = materialize(samplers, data.horizon)
    for i in range(len(costs)):
        g, d = plan_loop(P, R, tar, exp, costs[i], taus[i], variant=variant)
        np.testing.assert_allclose(res.probabilities[i], g, atol=1e-12)
        np.testing.assert_array_equal(res.decisions[i], d)


@pytest.mark.parametrize("kind", ["numpy", pytest.param("numba", marks=needs_numba)])
def test_skipping_unused_actions_is_bitwise_exact(monkeypatch, kind):
    data, tar, exp = random_problem(9, S=6, A=4, terminate=True)
    tar, exp = tar.copy(), exp.copy()
    tar[..., 3] = exp[..., 3] = 0.0  # action 3 unused everywhere
    tar[:, 2, 1] = exp[:, 2, 1] = 0.0  # action 1 unused in state 2
    tar /= tar.sum(-1, keepdims=True)
    exp /= exp.sum(-1, keepdims=True)
    costs, taus = np.array([0.0, 0.1]), np.array([0.3, 0.3])
    out = {}
    for skip in (False, True):
        monkeypatch.setattr(sparse, "SKIP_UNUSED_ACTIONS", skip)
        res = plan(sparse_samplers(data, kind, "full"), tar, exp, costs, taus)
        out[skip] = res
    for field in ("probabilities", "decisions", "value_mean", "value_std"):
        np.testing.assert_array_equal(getattr(out[True], field), getattr(out[False], field))


@pytest.mark.parametrize("stationary", [False, True])
def test_numpy_sampler_draws_only_the_rows_some_policy_uses(monkeypatch, stationary):
    """The rows of unused actions are never drawn, the others once (cached when stationary)."""
    data, tar, exp = random_problem(16, S=5, A=3, terminate=True)
    tar, exp = tar.copy(), exp.copy()
    tar[..., 2] = exp[..., 2] = 0.0  # action 2 unused everywhere
    tar[:, 1, 0] = exp[:, 1, 0] = 0.0  # action 0 unused in state 1
    tar /= tar.sum(-1, keepdims=True)
    exp /= exp.sum(-1, keepdims=True)
    sampler = sparse_samplers(data, "numpy", "stationary" if stationary else "full")[0]
    drawn = []
    original = SparseNumpySampler._row_rng

    def spy(self, m, r):
        drawn.append((m, r))
        return original(self, m, r)

    monkeypatch.setattr(SparseNumpySampler, "_row_rng", spy)
    plan([sampler], tar, exp, np.array([0.0]), np.array([0.5]))
    rows = {r for _, r in drawn}
    A = 3
    assert all(r % A != 2 for r in rows) and 1 * A + 0 not in rows
    assert rows == {s * A + a for s in range(5) for a in range(2) if (s, a) != (1, 0)}
    assert len(drawn) == len(set(drawn))  # no row drawn twice (the stationary cache)
    steps = {m for m, _ in drawn}
    assert steps == ({0} if stationary else set(range(data.horizon)))


@pytest.mark.parametrize("sampler", ["numpy", pytest.param("numba", marks=needs_numba)])
def test_agent_fits_with_the_observed_support(sampler):
    data, tar, exp = random_problem(10, S=6, terminate=True)
    kw = dict(n_samples=8, n_bootstraps=2, seed=3, sampler=sampler, prior=0.2, support="observed")
    grid = SLTD(**kw).fit_grid(data, tar, exp, cost=[0.0, 0.1], threshold=[0.2, 0.5])
    for pol in grid.values():
        assert np.all(np.isfinite(pol.probabilities))
        assert pol.params["support"] == "observed"
    # one (c, tau) at a time gives the same rule as the grid (common random numbers)
    one = SLTD(cost=0.1, threshold=0.5, **kw).fit(data, tar, exp)
    np.testing.assert_array_equal(one.probabilities, grid[(0.1, 0.5)].probabilities)
    # K = 1: the posterior-mean model on the support
    mean = SLTD(cost=0.1, threshold=0.5, **{**kw, "n_samples": 1}).fit(data, tar, exp)
    assert np.all(np.isfinite(mean.probabilities))


def test_observed_support_with_next_state_rewards():
    data, tar, exp = random_problem(11, S=5, terminate=True)
    pol = SLTD(n_samples=6, n_bootstraps=2, seed=0, sampler="numpy", support="observed", reward_inputs="next_state")
    assert np.all(np.isfinite(pol.fit(data, tar, exp).probabilities))


@pytest.mark.parametrize("bad", ["sparse", "", 3, None])
def test_bad_support_is_a_clear_error(bad):
    with pytest.raises(ValueError, match="support must be one of"):
        SLTD(support=bad)


def test_continuous_sltd_rejects_the_observed_support():
    from agents.sltd import BoxGrid, ContinuousSLTD

    with pytest.raises(ValueError, match="support='dense' only"):
        ContinuousSLTD(discretizer=BoxGrid(edges=((0.0,),)), support="observed")


def test_a_support_that_misses_a_transition_is_rejected():
    data, _, _ = random_problem(12, S=5, n_episodes=20)
    small, _, _ = random_problem(13, S=5, n_episodes=2)
    with pytest.raises(ValueError, match="outside the support"):
        SparsePosterior.from_dataset(data, Support.observed(small, False))


def test_progress_bar_is_opt_in_below_the_threshold_and_changes_nothing(capsys):
    data, tar, exp = random_problem(14, S=5)
    kw = dict(n_samples=6, n_bootstraps=2, seed=1, sampler="numpy")
    quiet = SLTD(**kw).fit(data, tar, exp)  # progress=None: a tiny fit shows nothing
    assert capsys.readouterr().err == ""
    shown = SLTD(progress=True, **kw).fit(data, tar, exp)
    err = capsys.readouterr().err
    assert "gamma variates" in err and f"{data.horizon}/{data.horizon}" in err
    n = sparse.gamma_variates(TabularPosterior.from_dataset(data), 6, 2)
    assert n == data.horizon * 5 * 3 * 5 * 6 * 2 and f"{n:.2e}" in err  # T * S * A * S_next * K * B
    np.testing.assert_array_equal(quiet.probabilities, shown.probabilities)
    SLTD(progress=False, **kw).fit(data, tar, exp)
    assert capsys.readouterr().err == ""


@pytest.mark.parametrize("bad", ["yes", 1, 0.0])
def test_bad_progress_is_a_type_error(bad):
    with pytest.raises(TypeError, match="progress must be None, True or False"):
        SLTD(progress=bad)


@needs_numba
@pytest.mark.parametrize(
    ("variant", "prior"),
    [("full", 0.05), ("stationary", 0.05), ("one_step", 0.05), ("full", 1e-4), ("full", 1.0), ("full", 17.0)],
)
def test_fused_planner_step_is_bitwise_the_two_kernel_step(monkeypatch, variant, prior):
    """The fused draw-mix-contract kernel against the materialized mixtures and product, bitwise.

    A grid with duplicate columns (the deduplicated path) and one of distinct ones; a zero
    policy column (skipped rows) too. The priors reach every gamma branch of the fused
    kernels' row drawer (boosted below 1, Marsaglia-Tsang above, sums of exponentials for
    integers up to 16, Marsaglia-Tsang for integers above, tiny rows in log space).
    """
    data, tar, exp = random_problem(15, S=7, A=4, terminate=True)
    tar, exp = tar.copy(), exp.copy()
    tar[..., 3] = exp[..., 3] = 0.0
    tar /= tar.sum(-1, keepdims=True)
    exp /= exp.sum(-1, keepdims=True)
    costs = np.array([0.0, 0.0, 0.05, 0.05, 0.3, 0.3])  # equal costs: duplicate value columns
    taus = np.array([0.1, 0.1, 0.2, 0.6, 0.1, 0.5])
    sampler = sparse_samplers(data, "numba", variant, prior=prior, n_samples=5)[0]
    rng = np.random.default_rng(3)
    values = rng.normal(size=(4, 5, sampler.posterior.n_next))
    values[2] = values[0]  # a duplicate row
    pols = np.stack([tar[1], exp[1]])
    out = {}
    for fused in (False, True):
        monkeypatch.setattr(sparse, "FUSED_STEP", fused)
        out[fused] = (
            sampler.policy_expected_next(1, values, pols),
            sampler.policy_expected_next(1, values[:1], pols),
            plan(sparse_samplers(data, "numba", variant, prior=prior), tar, exp, costs, taus, variant=variant),
        )
    for a, b in zip(out[True][:2], out[False][:2], strict=True):
        assert a.shape == b.shape
        np.testing.assert_array_equal(a, b)
    # and against a plain numpy contraction of the materialized draws (rounding aside)
    P = sampler.transitions(1)
    ref = np.einsum("ksaj,psa,gkj->pgks", P, pols, values)
    np.testing.assert_allclose(out[True][0], ref, rtol=1e-12, atol=1e-12)
    for field in ("probabilities", "decisions", "value_mean", "value_std"):
        np.testing.assert_array_equal(getattr(out[True][2], field), getattr(out[False][2], field))


@needs_numba
def test_numba_unique_rows_match_unique_value_rows():
    """The kernel's (first, inverse) against posterior.unique_value_rows: duplicates, -0.0 and NaN bits."""
    from agents.sltd.posterior import unique_value_rows

    rng = np.random.default_rng(4)
    values = rng.normal(size=(9, 3, 5))
    values[[2, 5, 8]] = values[1]
    values[4] = values[0]
    values[6] = values[0]
    values[7] = values[3]
    values[7, 0, 0] = np.nextafter(values[3, 0, 0], 1.0)  # one ulp apart: distinct
    values[3, 2, 4] = values[7, 2, 4] = np.nan
    first, inverse = sparse._unique_rows(values)
    f2, i2 = unique_value_rows(values)
    np.testing.assert_array_equal(first, f2)
    np.testing.assert_array_equal(inverse, i2)
    assert len(first) == 4
    zero = np.zeros((3, 2))
    zero[1] = -0.0  # equal floats, different bits: distinct
    np.testing.assert_array_equal(sparse._unique_rows(zero)[1], [0, 1, 0])


@needs_numba
def test_fast_row_drawer_is_bitwise_the_plain_one():
    """``_sparse_row_fast`` (constants once per run of equal pseudo-counts) against ``_sparse_row``.

    Rows that reach every branch: 1.0 (one exponential), integers up to 16 and above,
    non-integers above and below 1 (boosted), runs of equal and alternating values, and
    rows of 1e-5 whose gammas underflow (the log-space redraw).
    """
    rng = np.random.default_rng(8)
    pools = [[1.0], [2.0, 3.0, 16.0], [17.0, 40.0], [1.01, 2.5, 7.25], [0.01, 0.3, 0.999], [1e-5], [1e-300]]
    rows = []
    for _ in range(300):
        pool = np.concatenate([pools[i] for i in rng.choice(len(pools), size=rng.integers(1, 3), replace=False)])
        n = int(rng.integers(1, 9))
        row = rng.choice(pool, size=n)
        if rng.random() < 0.5:
            row = np.sort(row)  # runs of equal pseudo-counts
        rows.append(row)
    alpha = np.concatenate(rows)
    offsets = np.concatenate([[0], np.cumsum([len(r) for r in rows])]).astype(np.int64)
    out = {}
    for fast in (False, True):
        o = np.full((len(rows), 8), np.nan)
        K.sparse_row_draws(alpha, offsets, np.uint64(99), fast, o, K.KE, K.WE, K.FE)
        out[fast] = o
    np.testing.assert_array_equal(out[True], out[False])
    lengths = np.diff(offsets)
    for r in range(len(rows)):
        np.testing.assert_allclose(out[True][r, : lengths[r]].sum(), 1.0, rtol=1e-12)  # rows are distributions
    tiny = np.array([np.all(r < 1e-3) and len(r) > 1 for r in rows])
    assert tiny.any()  # rows whose gammas underflow (Gamma(1e-5) ~ U^1e5): they take the log-space branch
