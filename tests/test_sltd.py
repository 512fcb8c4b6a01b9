"""SLTD: the vectorized DP against Algorithm 1's loops, its documented choices, and bad input."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from agents import SLTD, DeferralPolicy, EpisodeDataset, collect, exact_value
from agents.sltd import MeanSampler, NumpySampler, TabularPosterior, _kernels, plan, plan_loop
from agents.sltd import posterior as posterior_module
from sltd_envs.core.policies import TabularPolicy
from sltd_envs.core.tabular import mixture_table, policy_q_values


@pytest.fixture(scope="module")
def synthetic(synthetic_batch):
    return synthetic_batch


def random_problem(seed, T=4, S=4, A=3, n_episodes=30, terminate=False):
    """Random time-indexed MDP, random policies and batch data from it."""
    rng = np.random.default_rng(seed)
    P = rng.dirichlet(np.full(S, 0.7), size=(T, S, A))
    values = np.array([-1.0, 0.0, 2.0])
    reward_of = rng.integers(0, 3, size=(T, S, A))
    tar = rng.dirichlet(np.ones(A), size=(T, S))
    exp = rng.dirichlet(np.ones(A), size=(T, S))
    obs, acts, rews, ts, terms, truncs, lengths = [], [], [], [], [], [], []
    for _ in range(n_episodes):
        s = int(rng.integers(S))
        obs.append(s)
        L = 0
        for t in range(T):
            a = int(rng.choice(A, p=exp[t, s]))
            s2 = int(rng.choice(S, p=P[t, s, a]))
            done = terminate and rng.random() < 0.1
            acts.append(a), rews.append(values[reward_of[t, s, a]]), ts.append(t)
            terms.append(done), truncs.append(t == T - 1 and not done), obs.append(s2)
            L += 1
            s = s2
            if done:
                break
        lengths.append(L)
    data = EpisodeDataset(
        np.array(obs),
        np.array(acts),
        np.array(rews),
        np.array(ts),
        np.array(terms),
        np.array(truncs),
        np.array(lengths),
        spaces.Discrete(S),
        spaces.Discrete(A),
        T,
    )
    return data, tar, exp


def materialize(samplers, T):
    transitions = [[sp.transitions(t) for t in range(T)] for sp in samplers]
    rewards = [[sp.rewards(t) for t in range(T)] for sp in samplers]
    return transitions, rewards


@pytest.mark.parametrize("variant", ["full", "stationary", "one_step"])
@pytest.mark.parametrize("charge", [True, False])
@pytest.mark.parametrize("terminate", [False, True])
def test_vectorized_dp_matches_algorithm1_loops(variant, charge, terminate):
    data, tar, exp = random_problem(1, terminate=terminate)
    posts = [
        TabularPosterior.from_dataset(data.bootstrap(np.random.default_rng(b)), stationary=variant == "stationary")
        for b in range(2)
    ]
    samplers = [NumpySampler(p, 6, np.random.SeedSequence([9, b])) for b, p in enumerate(posts)]
    costs = np.array([0.0, 0.3, 0.3, 2.0])
    taus = np.array([0.0, 0.2, 0.6, 0.4])
    res = plan(samplers, tar, exp, costs, taus, variant=variant, charge_future_costs=charge)
    P, R = materialize(samplers, data.horizon)
    for i, (c, tau) in enumerate(zip(costs, taus, strict=True)):
        g_loop, d_loop = plan_loop(P, R, tar, exp, c, tau, variant=variant, charge_future_costs=charge)
        np.testing.assert_array_equal(res.probabilities[i], g_loop)
        np.testing.assert_array_equal(res.decisions[i], d_loop)


def test_loop_oracle_on_synthetic(synthetic):
    _, tar, exp, data = synthetic
    post = TabularPosterior.from_dataset(data)
    samplers = [NumpySampler(post, 3, np.random.SeedSequence(4))]
    res = plan(samplers, tar.table, exp.table, np.array([0.05]), np.array([0.2]))
    P, R = materialize(samplers, 15)
    g_loop, _ = plan_loop(P, R, tar.table, exp.table, 0.05, 0.2)
    np.testing.assert_array_equal(res.probabilities[0], g_loop)


@pytest.mark.parametrize("charge", [True, False])
def test_future_costs_choice(charge, synthetic):
    """The DP's V_mix(0) is the (penalized when charged) value of the returned policy on its model."""
    _, tar, exp, data = synthetic
    c = 0.3
    agent = SLTD(cost=c, threshold=0.5, n_samples=1, n_bootstraps=1, charge_future_costs=charge, seed=0)
    g = agent.fit(data, tar, exp)
    post = TabularPosterior.from_dataset(data, reward_inputs="state")  # the agent reads the declaration
    P = np.stack([post.mean_transitions(t) for t in range(15)])
    R = np.stack([post.mean_rewards(t) for t in range(15)])
    mix = mixture_table(tar.table, exp.table, g.decisions)
    penalty = c * g.decisions if charge else 0.0
    V = policy_q_values(P, R - penalty[..., None] if charge else R, mix)[1]
    np.testing.assert_allclose(g.arrays["value_mean"], V, atol=1e-9)
    assert g.decisions.any() and not g.decisions.all()


def test_pooled_bootstraps(synthetic):
    """Bootstraps pool into one ensemble: g~ is a fraction of all B*K draws."""
    _, tar, exp, data = synthetic
    g = SLTD(cost=0.0, threshold=0.5, n_samples=1, n_bootstraps=4, seed=3).fit(data, tar, exp)
    assert set(np.unique(g.probabilities * 4).round(9)) <= {0.0, 1.0, 2.0, 3.0, 4.0}
    assert np.any((g.probabilities > 0) & (g.probabilities < 1)), "bootstraps disagree somewhere"
    g = SLTD(cost=0.0, threshold=0.5, n_samples=5, n_bootstraps=3, seed=3).fit(data, tar, exp)
    np.testing.assert_allclose(g.probabilities * 15, np.round(g.probabilities * 15), atol=1e-9)


def test_k1_plans_on_posterior_mean(synthetic):
    _, tar, exp, data = synthetic
    g = SLTD(cost=0.0, threshold=0.5, n_samples=1, n_bootstraps=1, seed=0).fit(data, tar, exp)
    post = TabularPosterior.from_dataset(data, reward_inputs="state")  # the agent reads the declaration
    res = plan([MeanSampler(post)], tar.table, exp.table, np.array([0.0]), np.array([0.5]))
    np.testing.assert_array_equal(g.decisions, res.decisions[0])
    assert set(np.unique(g.probabilities)) <= {0.0, 1.0}


def test_stationary_posterior_pools_steps(synthetic):
    _, _, _, data = synthetic
    full = TabularPosterior.from_dataset(data)
    stat = TabularPosterior.from_dataset(data, stationary=True)
    assert stat.alpha.shape[0] == 1
    np.testing.assert_allclose(stat.alpha[0] - 1.0, (full.alpha - 1.0).sum(axis=0))
    sp = NumpySampler(stat, 4, np.random.SeedSequence(0))
    np.testing.assert_array_equal(sp.transitions(0), sp.transitions(9))
    if _kernels.HAVE_NUMBA:
        from agents.sltd import NumbaSampler

        nb = NumbaSampler(stat, 4, 123, 0)
        np.testing.assert_array_equal(nb.transitions(0), nb.transitions(9))


def test_unvisited_cells_fall_back_to_prior(synthetic):
    _, tar, exp, _ = synthetic
    env = gym.make("sltd/Synthetic-v0")
    tiny = collect(env, exp, n_episodes=2, seed=5)
    post = TabularPosterior.from_dataset(tiny, prior=2.0)
    visited = post.alpha.sum(axis=-1) > 2.0 * 8
    assert not visited.all()
    np.testing.assert_allclose(post.mean_transitions(3)[~visited[3]], 1 / 8)
    for variant in ("full", "stationary", "one_step"):
        g = SLTD(cost=0.1, threshold=0.3, n_samples=20, n_bootstraps=2, variant=variant, seed=0).fit(tiny, tar, exp)
        assert np.all(np.isfinite(g.probabilities)) and np.all(np.isfinite(g.arrays["value_mean"]))


def test_terminal_state_is_modeled():
    data, tar, exp = random_problem(2, terminate=True)
    post = TabularPosterior.from_dataset(data)
    assert post.has_terminal and post.n_next == data.n_states + 1
    g = SLTD(cost=0.1, threshold=0.3, n_samples=10, n_bootstraps=2, seed=0).fit(data, tar, exp)
    assert np.all(np.isfinite(g.arrays["value_mean"]))


def test_normal_gamma_rewards():
    data, tar, exp = random_problem(3)
    noisy = EpisodeDataset(
        data.observations,
        data.actions,
        data.rewards + np.random.default_rng(0).normal(size=data.n_transitions),
        data.timesteps,
        data.terminations,
        data.truncations,
        data.episode_lengths,
        data.observation_space,
        data.action_space,
        data.horizon,
    )
    post = TabularPosterior.from_dataset(noisy)
    assert type(post.rewards).__name__ == "NormalGammaRewards"
    g = SLTD(cost=0.1, threshold=0.3, n_samples=20, n_bootstraps=2, seed=0).fit(noisy, tar, exp)
    assert np.all(np.isfinite(g.probabilities))


def test_numba_and_numpy_samplers_agree_on_synthetic(synthetic):
    """Both samplers give g~ equal up to Monte-Carlo noise (same posterior)."""
    if not _kernels.HAVE_NUMBA:
        pytest.skip("numba not installed")
    _, tar, exp, data = synthetic
    a = SLTD(cost=0.05, threshold=0.2, n_samples=400, n_bootstraps=1, seed=0, sampler="numpy").fit(data, tar, exp)
    b = SLTD(cost=0.05, threshold=0.2, n_samples=400, n_bootstraps=1, seed=0, sampler="numba").fit(data, tar, exp)
    # g~(s, t) is the fraction of K = 400 draws in which deferring wins, given the decisions
    # after t (they feed back into the DP). Wherever both fits decided alike after t, the two
    # are independent binomial estimates of one probability: they must agree within 4 s.e.
    # of their difference (a 6e-5 two-sided tail per cell, over about 80 cells).
    n, compared = 400, 0
    for t in range(15):
        if not np.array_equal(a.decisions[t + 1 :], b.decisions[t + 1 :]):
            continue
        p = (a.probabilities[t] + b.probabilities[t]) / 2
        se = np.sqrt(2 * p * (1 - p) / n)
        np.testing.assert_array_less(np.abs(a.probabilities[t] - b.probabilities[t]), 4 * se + 1e-12)
        compared += int(np.sum((p > 0) & (p < 1)))
    assert compared >= 40  # measured: 73 non-degenerate cells over the last 10 steps


def test_same_seed_same_result_different_seed_different(synthetic):
    _, tar, exp, data = synthetic
    kw = dict(cost=0.05, threshold=0.2, n_samples=30, n_bootstraps=2)
    a = SLTD(**kw, seed=1).fit(data, tar, exp)
    b = SLTD(**kw, seed=1).fit(data, tar, exp)
    c = SLTD(**kw, seed=2).fit(data, tar, exp)
    assert a == b
    np.testing.assert_array_equal(a.probabilities, b.probabilities)
    assert not np.array_equal(a.probabilities, c.probabilities)


def test_fit_grid_matches_single_fits(synthetic):
    _, tar, exp, data = synthetic
    agent = SLTD(n_samples=20, n_bootstraps=2, seed=4)
    grid = agent.fit_grid(data, tar, exp, [0.0, 0.5], [0.2, 0.6])
    assert set(grid) == {(0.0, 0.2), (0.0, 0.6), (0.5, 0.2), (0.5, 0.6)}
    single = SLTD(cost=0.5, threshold=0.6, n_samples=20, n_bootstraps=2, seed=4).fit(data, tar, exp)
    np.testing.assert_array_equal(grid[(0.5, 0.6)].probabilities, single.probabilities)


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 10_000),
    cost=st.floats(0.0, 3.0),
    tau=st.floats(0.0, 1.0),
    variant=st.sampled_from(["full", "stationary", "one_step"]),
)
def test_properties(seed, cost, tau, variant):
    data, tar, exp = random_problem(seed, n_episodes=15)
    kw = dict(n_samples=8, n_bootstraps=2, variant=variant, seed=seed)
    g = SLTD(cost=cost, threshold=tau, **kw).fit(data, tar, exp)
    assert np.all((g.probabilities >= 0) & (g.probabilities <= 1))
    np.testing.assert_array_equal(g.decisions, g.probabilities > tau)
    same = SLTD(cost=max(cost, 1e-3), threshold=tau, **kw).fit(data, tar, tar)
    assert not same.decisions.any(), "identical policies with c > 0 never defer"
    assert same.probabilities.max() == 0.0
    huge = SLTD(cost=1e6, threshold=tau, **kw).fit(data, tar, exp)
    assert not huge.decisions.any(), "a very large cost never defers"
    assert g == SLTD(cost=cost, threshold=tau, **kw).fit(data, tar, exp)


def test_bad_input(synthetic):
    _, tar, exp, data = synthetic
    with pytest.raises(ValueError, match="cost must be >= 0"):
        SLTD(cost=-0.1)
    with pytest.raises(ValueError, match=r"threshold \(tau\) must lie in \[0, 1\]"):
        SLTD(threshold=1.5)
    with pytest.raises(ValueError, match=r"n_samples \(K\) must be >= 1, got 0"):
        SLTD(n_samples=0)
    with pytest.raises(ValueError, match="n_bootstraps must be >= 1, got 0"):
        SLTD(n_bootstraps=0)
    with pytest.raises(ValueError, match=r"variant must be one of \('full', 'stationary', 'one_step'\), got 'greedy'"):
        SLTD(variant="greedy")
    with pytest.raises(ValueError, match="prior and reward_prior must be > 0"):
        SLTD(prior=0.0)
    with pytest.raises(TypeError, match="cost must be a real number"):
        SLTD(cost="0.1")
    with pytest.raises(ValueError, match="cost must be finite, got nan"):
        SLTD(cost=float("nan"))
    agent = SLTD(n_samples=2, n_bootstraps=1, seed=0)
    short = TabularPolicy(tar.table[:10])
    with pytest.raises(ValueError, match="horizon is 15 but the policies' is 10"):
        agent.fit(data, short, TabularPolicy(exp.table[:10]))
    with pytest.raises(ValueError, match="state count"):
        agent.fit(data, TabularPolicy(tar.table[:, :5]), TabularPolicy(exp.table[:, :5]))
    three = np.full((15, 8, 3), 1 / 3)
    with pytest.raises(ValueError, match="action count"):
        agent.fit(data, three, three)
    with pytest.raises(ValueError, match="differ in shape"):
        agent.fit(data, tar, TabularPolicy(exp.table[:10]))
    bad = tar.table.copy()
    bad[0, 0] = [0.7, 0.7]
    with pytest.raises(ValueError, match="sum to 1"):
        agent.fit(data, bad, exp)
    with pytest.raises(TypeError, match="dataset must be an EpisodeDataset, got dict"):
        agent.fit({"obs": []}, tar, exp)
    with pytest.raises(TypeError, match="tabular policy"):
        agent.fit(data, object(), exp)


def test_deferral_policy_round_trip_and_errors(tmp_path, synthetic):
    _, tar, exp, data = synthetic
    g = SLTD(cost=0.05, threshold=0.2, n_samples=10, n_bootstraps=2, seed=0).fit(data, tar, exp)
    path = g.save(tmp_path / "g")
    h = DeferralPolicy.load(path)
    assert h == g and h.params["cost"] == 0.05
    np.testing.assert_array_equal(h.arrays["value_mean"], g.arrays["value_mean"])
    assert h.defer(3, 2) == bool(g.decisions[2, 3])
    with pytest.raises(ValueError, match="outside the policy horizon"):
        g.defer(0, 15)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        DeferralPolicy(np.full((2, 2), 1.5))
    with pytest.raises(ValueError, match=r"decisions must have shape \(2, 2\), got \(2, 3\)"):
        DeferralPolicy(np.zeros((2, 2)), np.zeros((2, 3), bool))
    path.write_bytes(b"garbage")
    with pytest.raises(ValueError, match=r"g\.npz is corrupt"):
        DeferralPolicy.load(path)
    data.save(tmp_path / "d")
    with pytest.raises(ValueError, match="not a sltd.DeferralPolicy"):
        DeferralPolicy.load(tmp_path / "d.npz")


def test_exact_value_of_never_and_always(synthetic):
    env, tar, exp, _ = synthetic
    P, R = env.unwrapped.transition_model()
    never = exact_value(P, R, tar, exp, DeferralPolicy.never(15, 8))
    always = exact_value(P, R, tar, exp, DeferralPolicy.always(15, 8))
    assert never.value_mean == pytest.approx(-1.793, abs=1e-3) and never.defer_frequency == 0
    assert always.value_mean == pytest.approx(5.495, abs=1e-3) and always.defer_frequency == 1
    assert always.first_deferral == 0 and never.first_deferral is None


@pytest.mark.parametrize("n_samples", [1, 5])
def test_bootstraps_share_the_terminal_state(n_samples):
    """A resample without terminating episodes still gets the absorbing terminal state."""
    data, tar, exp = random_problem(6, n_episodes=20, terminate=True)
    ended = np.flatnonzero(np.add.reduceat(data.terminations, np.r_[0, np.cumsum(data.episode_lengths)[:-1]]))
    assert 0 < len(ended) < data.n_episodes
    keep = np.setdiff1d(np.arange(data.n_episodes), ended[1:])  # exactly one terminating episode
    one = data.select(keep)
    for seed in range(8):
        g = SLTD(cost=0.1, threshold=0.3, n_samples=n_samples, n_bootstraps=4, seed=seed).fit(one, tar, exp)
        assert np.all(np.isfinite(g.arrays["value_mean"]))


# --- issue 12, item 11: duplicate value columns of a (c, tau) grid are contracted once -------
def test_unique_value_rows_against_byte_grouping():
    rng = np.random.default_rng(0)
    base = rng.normal(size=(4, 3, 5))
    base[3] = 0.0
    neg = -base[3]  # -0.0 everywhere: equal as floats, other bits
    values = np.concatenate([base, base[[1, 0, 1]], neg[None], base[[3]]])
    first, inverse = posterior_module.unique_value_rows(values)
    groups: dict[bytes, int] = {}
    want_inverse = [groups.setdefault(v.tobytes(), len(groups)) for v in values]
    np.testing.assert_array_equal(inverse, want_inverse)
    np.testing.assert_array_equal(first, [want_inverse.index(u) for u in range(len(groups))])
    assert len(first) == 5  # four rows, and -0.0 kept apart from 0.0


@pytest.mark.skipif(not _kernels.HAVE_NUMBA, reason="the deduplicated contraction runs with numba only")
@pytest.mark.parametrize("sampler", ["numba", "numpy"])
def test_deduplicated_grid_contraction_is_bitwise(synthetic, monkeypatch, sampler):
    _, tar, exp, data = synthetic
    costs, taus = [0.0, 0.01, 0.5, 5.0], [0.0, 0.2, 0.6, 1.0]
    agent = SLTD(n_samples=20, n_bootstraps=2, sampler=sampler, seed=2)
    calls = []
    real = posterior_module.unique_value_rows

    def spy(values):
        out = real(values)
        calls.append((values.shape[0], len(out[0])))
        return out

    monkeypatch.setattr(posterior_module, "unique_value_rows", spy)
    fast = agent.fit_grid(data, tar, exp, costs, taus)
    assert any(u < g for g, u in calls)  # duplicates occurred and were skipped
    monkeypatch.setattr(posterior_module, "DEDUP_COLUMNS", False)
    full = agent.fit_grid(data, tar, exp, costs, taus)
    for point, g in full.items():
        np.testing.assert_array_equal(fast[point].probabilities, g.probabilities)
        np.testing.assert_array_equal(fast[point].decisions, g.decisions)
        for name, arr in g.arrays.items():
            np.testing.assert_array_equal(fast[point].arrays[name], arr)
