"""SLTD for continuous states (issue 6, item 5): agents.sltd.continuous."""

from __future__ import annotations

import numpy as np
import pytest
from gymnasium import spaces

from agents import SLTD, DeferralPolicy, EpisodeDataset
from agents.sltd import BoxGrid, ContinuousSampler, ContinuousSLTD, DiscretizedDeferralPolicy, plan, plan_loop
from agents.sltd.continuous import ContinuousPosterior, NormalGammaPrior, as_box_grid, normal_gamma_update
from agents.sltd.posterior import MeanSampler
from sltd_envs.hiv import GridDiscretizer

T, A = 3, 2
GRID = BoxGrid(edges=((0.0,), (-0.5, 0.5)))  # 2 x 3 = 6 cells over two features


def box_dataset(n_episodes: int = 40, seed: int = 0, dim: int = 3) -> EpisodeDataset:
    """A drifting 2-d random walk (plus an unused third column) with action-dependent drift."""
    rng = np.random.default_rng(seed)
    obs, acts, rews, ts = [], [], [], []
    for _ in range(n_episodes):
        x = rng.normal(size=dim) * 0.5
        obs.append(x.copy())
        for t in range(T):
            a = int(rng.integers(A))
            x = 0.8 * x + (0.3 * t if a else -0.2) + 0.3 * rng.normal(size=dim)
            x = np.clip(x, -5, 5)
            obs.append(x.copy())
            acts.append(a)
            rews.append(float(-abs(x[0]) + 0.1 * rng.normal()))
            ts.append(t)
    n = len(acts)
    return EpisodeDataset(
        observations=np.array(obs),
        actions=np.array(acts),
        rewards=np.array(rews),
        timesteps=np.array(ts),
        terminations=np.zeros(n, bool),
        truncations=np.tile([False] * (T - 1) + [True], n_episodes),
        episode_lengths=np.full(n_episodes, T),
        observation_space=spaces.Box(-5.0, 5.0, (dim,), dtype=np.float64),
        action_space=spaces.Discrete(A),
        horizon=T,
    )


def tables(seed: int = 1) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    tar = rng.dirichlet(np.ones(A), size=(T, GRID.n_states))
    exp = rng.dirichlet(np.ones(A), size=(T, GRID.n_states))
    return tar, exp


def test_grid_mass_sums_to_one_and_matches_monte_carlo():
    grid = as_box_grid(GridDiscretizer())
    assert grid.n_states == 100 and grid.features == (0, 1)
    mean = np.array([[3.1, 420.0], [1.8, 150.0]])
    sd = np.array([[0.6, 180.0], [0.05, 30.0]])
    p = grid.cell_probabilities(mean, sd)
    assert p.shape == (2, 100)
    np.testing.assert_allclose(p.sum(axis=1), 1.0, atol=1e-12)
    rng = np.random.default_rng(7)
    n = 200_000
    for i in range(2):
        draws = mean[i] + sd[i] * rng.standard_normal((n, 2))
        freq = np.bincount(grid.transform(draws), minlength=100) / n
        # Binomial s.e. is at most 0.0011 here; 0.005 is > 4 s.e.
        np.testing.assert_allclose(freq, p[i], atol=0.005)
    # Cell order agrees with the env's discretizer.
    obs = np.array([[1.69897, 950.0, 0, 0], [4.8, 175.0, 0, 0], [6.5, 50.0, 0, 0]])
    np.testing.assert_array_equal(grid.transform(obs), GridDiscretizer().transform(obs))


def test_normal_gamma_matches_closed_form_and_sequential_updates():
    rng = np.random.default_rng(3)
    x = rng.normal(2.0, 1.5, size=(9, 2))
    group = np.array([0, 0, 0, 1, 1, 1, 1, 1, 0])
    prior = NormalGammaPrior(mu0=np.array([0.5, -1.0]), kappa0=2.0, alpha0=1.5, beta0=np.array([0.7, 1.3]))
    mu, kappa, alpha, beta = normal_gamma_update(x, group, 3, prior)
    for g in range(2):
        xs = x[group == g]
        n, xbar = len(xs), xs.mean(axis=0)
        np.testing.assert_allclose(kappa[g], prior.kappa0 + n)
        np.testing.assert_allclose(mu[g], (prior.kappa0 * prior.mu0 + n * xbar) / (prior.kappa0 + n))
        np.testing.assert_allclose(alpha[g], prior.alpha0 + n / 2)
        ss = ((xs - xbar) ** 2).sum(axis=0)
        shrink = prior.kappa0 * n * (xbar - prior.mu0) ** 2 / (2 * (prior.kappa0 + n))
        np.testing.assert_allclose(beta[g], prior.beta0 + ss / 2 + shrink)
        # Independent oracle: one observation at a time (Bayes' rule applied n times).
        m, k, a, b = prior.mu0.copy(), prior.kappa0, prior.alpha0, prior.beta0.copy()
        for xi in xs:
            b = b + k * (xi - m) ** 2 / (2 * (k + 1))
            m = (k * m + xi) / (k + 1)
            k, a = k + 1, a + 0.5
        np.testing.assert_allclose([mu[g], beta[g]], [m, b])
    # An empty group keeps the prior.
    np.testing.assert_allclose(mu[2], prior.mu0)
    np.testing.assert_allclose(beta[2], prior.beta0)


def test_empirical_prior_is_pooled_mean_and_variance():
    data = box_dataset()
    post = ContinuousPosterior.from_dataset(data, GRID)
    x2 = data.transitions()["next_obs"][:, :2]
    np.testing.assert_allclose(post.prior.mu0, x2.mean(axis=0))
    np.testing.assert_allclose(post.prior.beta0, x2.var(axis=0))
    assert post.prior.kappa0 == 1.0 and post.prior.alpha0 == 1.0
    P = post.mean_transitions(0)
    assert P.shape == (6, A, 6)
    np.testing.assert_allclose(P.sum(axis=-1), 1.0, atol=1e-12)


@pytest.mark.parametrize("variant", ["full", "stationary", "one_step"])
def test_continuous_sampler_through_plan_agrees_with_plan_loop(variant):
    data = box_dataset()
    tar, exp = tables()
    posts = [
        ContinuousPosterior.from_dataset(d, GRID, stationary=variant == "stationary")
        for d in (data, data.bootstrap(np.random.default_rng(11)))
    ]
    samplers = [ContinuousSampler(p, 6, np.random.SeedSequence(5, spawn_key=(b,))) for b, p in enumerate(posts)]
    costs, taus = np.array([0.0, 0.05, 0.3]), np.array([0.2, 0.5, 0.0])
    res = plan(samplers, tar, exp, costs, taus, variant=variant)
    trans = [[sp.transitions(t) for t in range(T)] for sp in samplers]
    rews = [[sp.rewards(t) for t in range(T)] for sp in samplers]
    for sp_trans in trans:
        for P in sp_trans:
            np.testing.assert_allclose(P.sum(axis=-1), 1.0, atol=1e-12)
    for g in range(3):
        g_tilde, dec = plan_loop(trans, rews, tar, exp, costs[g], taus[g], variant=variant)
        np.testing.assert_allclose(res.probabilities[g], g_tilde)
        np.testing.assert_array_equal(res.decisions[g], dec)


def test_sampler_draws_follow_the_posterior():
    post = ContinuousPosterior.from_dataset(box_dataset(), GRID)
    sp = ContinuousSampler(post, 4000, np.random.SeedSequence(9))
    mean, sd = sp._params(1)
    # E[mu] = mu', E[tau] = alpha'/beta' for every (cell, action, feature).
    np.testing.assert_allclose(mean.mean(axis=0), post.mu[1], atol=0.15 * np.sqrt(post.beta[1] / post.alpha[1]).max())
    tau = 1 / sd**2
    np.testing.assert_allclose(tau.mean(axis=0), post.alpha[1] / post.beta[1], rtol=0.15)
    np.testing.assert_array_equal(sp.transitions(1), sp.transitions(1))  # reproducible per step


def test_continuous_sltd_fits_saves_and_defers_on_observations(tmp_path):
    data = box_dataset()
    tar, exp = tables()
    agent = ContinuousSLTD(discretizer=GRID, cost=0.01, threshold=0.3, n_samples=8, n_bootstraps=2, seed=4)
    g = agent.fit(data, tar, exp)
    assert isinstance(g, DiscretizedDeferralPolicy) and g.probabilities.shape == (T, 6)
    assert g == agent.fit(data, tar, exp)  # deterministic for a seed
    obs = data.observations[:5]
    cells = GRID.transform(obs)
    assert [g.defer(o, 1) for o in obs] == [bool(g.decisions[1, c]) for c in cells]
    np.testing.assert_array_equal(g.defer_batch(obs, np.ones(5, int)), g.decisions[1, cells])
    assert g.defer(int(cells[0]), 1) == bool(g.decisions[1, cells[0]])
    path = g.save(tmp_path / "g")
    back = DiscretizedDeferralPolicy.load(path)
    assert back == g and back.grid == GRID
    assert isinstance(DeferralPolicy.load(path), DeferralPolicy)  # plain readers still work
    # K=1 ablation: the posterior-mean model.
    k1 = ContinuousSLTD(discretizer=GRID, n_samples=1, n_bootstraps=1, seed=0)
    assert k1.name == "SLTD (K=1)"
    assert isinstance(k1._sampler(ContinuousPosterior.from_dataset(data, GRID), 0, None), MeanSampler)
    assert k1.fit(data, tar, exp).probabilities.shape == (T, 6)


def test_bad_input_raises_clear_errors(tmp_path):
    data = box_dataset()
    tar, exp = tables()
    with pytest.raises(
        ValueError, match=r"for Box observations use agents\.sltd\.ContinuousSLTD\(discretizer=\.\.\.\)"
    ):
        SLTD(n_samples=2, n_bootstraps=1).fit(data, tar, exp)
    with pytest.raises(TypeError, match="needs a discretizer"):
        ContinuousSLTD(n_samples=2)
    with pytest.raises(TypeError, match=r"discretizer must be a BoxGrid or have per-feature inner \.edges"):
        ContinuousSLTD(discretizer=lambda obs: 0)
    with pytest.raises(
        ValueError,
        match=r"the discretizer reads observation columns \(0, 7\) but the dataset's observations have 3 column\(s\)",
    ):
        ContinuousSLTD(discretizer=BoxGrid(((0.0,), (1.0,)), features=(0, 7))).fit(data, tar, exp)
    with pytest.raises(ValueError, match="state count"):
        ContinuousSLTD(discretizer=BoxGrid(((0.0,),))).fit(data, tar, exp)
    with pytest.raises(ValueError, match="ContinuousSLTD draws with numpy: sampler must be 'auto' or 'numpy'"):
        ContinuousSLTD(discretizer=GRID, sampler="numba")
    with pytest.raises(ValueError, match="strictly increasing"):
        BoxGrid(((1.0, 0.0),))
    with pytest.raises(
        ValueError,
        match=r"observations must have shape \(N, D\) with D > 1 \(the grid reads columns \(0, 1\)\), got \(3, 1\)",
    ):
        GRID.transform(np.zeros((3, 1)))
    discrete = EpisodeDataset(
        observations=np.zeros(2, int),
        actions=np.zeros(1, int),
        rewards=np.zeros(1),
        timesteps=np.zeros(1, int),
        terminations=np.zeros(1, bool),
        truncations=np.ones(1, bool),
        episode_lengths=np.ones(1, int),
        observation_space=spaces.Discrete(6),
        action_space=spaces.Discrete(A),
        horizon=1,
    )
    with pytest.raises(ValueError, match="Box observations"):
        ContinuousSLTD(discretizer=GRID).fit(discrete, tar[:1], exp[:1])
    with pytest.raises(ValueError, match="the grid has 6 cells but the policy 5 states"):
        DiscretizedDeferralPolicy(GRID, np.zeros((T, 5)))
    plain = DeferralPolicy(np.zeros((T, 6))).save(tmp_path / "plain")
    with pytest.raises(ValueError, match="no discretizer"):
        DiscretizedDeferralPolicy.load(plain)


def test_grid_discretizer_is_the_old_hiv_grid():
    """GridDiscretizer is a BoxGrid now; its cells, masks and edges are those of the former class."""
    from sltd_envs.core.discretize import BoxGrid as CoreBoxGrid
    from sltd_envs.core.policies import DiscretizedPolicy
    from sltd_envs.hiv import policies as hiv_policies

    vl_edges = (1.85, 2.30, 3.00, 3.50, 4.00, 4.50, 5.00, 5.50, 6.00)
    cd4_edges = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 750.0, 900.0, 1100.0)

    def old_transform(obs):  # the former GridDiscretizer.transform, verbatim
        obs = np.asarray(obs, dtype=np.float64)
        vl = np.searchsorted(np.asarray(vl_edges), obs[:, 0], side="right")
        cd4 = np.searchsorted(np.asarray(cd4_edges), obs[:, 1], side="right")
        return (vl * 10 + cd4).astype(np.int64)

    d = GridDiscretizer()
    assert BoxGrid is CoreBoxGrid and isinstance(d, BoxGrid) and d.edges == (vl_edges, cd4_edges)
    assert d.features == (0, 1) and d.shape == (10, 10) and d.n_states == 100
    rng = np.random.default_rng(11)
    obs = np.column_stack([rng.uniform(0, 7, 5000), rng.uniform(0, 2000, 5000), rng.normal(size=(5000, 2))])
    obs[:9, 0], obs[9:18, 1] = vl_edges, cd4_edges  # values on an edge go to the upper bin
    for x in (obs, obs.astype(np.float32)):
        np.testing.assert_array_equal(d.transform(x), old_transform(x))
        assert [d(o) for o in x[:50]] == old_transform(x[:50]).tolist()
    vl_bin, cd4_bin = np.divmod(np.arange(100), 10)
    np.testing.assert_array_equal(d.failing(), vl_bin >= 3)  # >= 1000 copies/mL
    np.testing.assert_array_equal(d.cd4_low(), cd4_bin <= 1)
    # Files hold a plain BoxGrid, so fitted policies compare equal after a round trip.
    assert type(as_box_grid(d)) is BoxGrid and as_box_grid(d) == BoxGrid((vl_edges, cd4_edges), (0, 1))
    assert hiv_policies.DiscretizedPolicy is DiscretizedPolicy


def test_discretized_policy_file_is_read_once(tmp_path, monkeypatch):
    import agents.deferral

    g = DiscretizedDeferralPolicy(GRID, np.linspace(0, 1, T * 6).reshape(T, 6), method="m", params={"cost": 0.1})
    path = g.save(tmp_path / "g")
    reads = []
    real = agents.deferral.load_npz
    monkeypatch.setattr(agents.deferral, "load_npz", lambda *a, **k: reads.append(a) or real(*a, **k))
    back = DiscretizedDeferralPolicy.load(path)
    assert back == g and back.grid == GRID and len(reads) == 1
    assert type(DeferralPolicy.load(path)) is DeferralPolicy


# --- issue 12, item 3: what the reward depends on, on the grid ----------------------------------
@pytest.mark.parametrize("inputs", ["state", "next_state"])
def test_reward_inputs_on_the_grid(inputs):
    """The rewards here depend on the next state (-|x'_0|); each declaration builds its own cells."""
    data = box_dataset()
    post = ContinuousPosterior.from_dataset(data, GRID, reward_inputs=inputs, reward_model="normal_gamma")
    tr = data.transitions()
    s = GRID.transform(tr["obs"])
    s2 = GRID.transform(tr["next_obs"])
    cell = s if inputs == "state" else s2
    r = post.rewards
    assert r.pooled and post.reward_inputs == inputs
    mu0 = tr["reward"].mean()  # the empirical-Bayes prior mean, worth one observation
    for t in range(T):
        for c in range(GRID.n_states):
            x = tr["reward"][(tr["t"] == t) & (cell == c)]
            want = (mu0 + x.sum()) / (1 + len(x))  # the conjugate posterior mean, from a loop over cells
            np.testing.assert_allclose(r.mu[t, c], want, rtol=1e-12)
    if inputs == "state":
        np.testing.assert_array_equal(r.mu, np.broadcast_to(r.mu[..., :1], r.mu.shape))
    else:
        for t in range(T):
            np.testing.assert_allclose(post.mean_rewards(t), post.mean_transitions(t) @ r.mu[t, :, 0], rtol=1e-14)
        tar, exp = tables()
        g = ContinuousSLTD(discretizer=GRID, n_samples=6, n_bootstraps=2, seed=0, reward_inputs=inputs)
        pol = g.fit(data, tar, exp)
        assert pol.params["reward_inputs"] == "next_state" and np.isfinite(pol.arrays["value_mean"]).all()
