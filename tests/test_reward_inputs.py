"""Issue 12, item 3: what the reward depends on, the centred reward prior, and item 7's ``unidentified=``.

Oracles: plain loops over the logged steps for every posterior count, direct draws for the
pooled samplers, the planner's loop reference for pinned decisions, and exact values on the
true model of Synthetic-v0.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces

import sltd_envs  # noqa: F401
from agents import SLTD, EpisodeDataset, collect, exact_value, identifiability
from agents.experiments.registry import COSTS, THRESHOLDS
from agents.sltd import _kernels
from agents.sltd.agent import resolve_reward_inputs
from agents.sltd.planner import plan, plan_loop
from agents.sltd.posterior import MeanSampler, NumbaSampler, NumpySampler, TabularPosterior, reward_posterior

RISKY = [2, 3, 4]
T_TOY, S_TOY, A_TOY = 4, 3, 2


class NextStateToy(gym.Env):
    """3 states, 2 actions, 4 steps; the reward of a step is 1 when it lands in state 2, else 0.

    Declares ``reward_inputs="next_state"``; its true model is :meth:`model`.
    """

    reward_inputs = "next_state"

    def __init__(self):
        self.observation_space = spaces.Discrete(S_TOY)
        self.action_space = spaces.Discrete(A_TOY)
        self.horizon = T_TOY
        rng = np.random.default_rng(11)
        self.P = rng.dirichlet(np.ones(S_TOY), size=(T_TOY, S_TOY, A_TOY))

    def model(self):
        """``(P, R)`` with ``R[t, s, a] = P[t, s, a, 2]``: the expected reward of landing in 2."""
        return self.P, self.P[..., 2].copy()

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._t, self._s = 0, 0
        return 0, {"t": 0}

    def step(self, action):
        s2 = int(self.np_random.choice(S_TOY, p=self.P[self._t, self._s, int(action)]))
        self._t += 1
        self._s = s2
        return s2, float(s2 == 2), False, self._t >= T_TOY, {"t": self._t}


class Uniform:
    name = "uniform"

    def action_probs(self, obs, t):
        return np.full(A_TOY, 1.0 / A_TOY)


@pytest.fixture(scope="module")
def synthetic_1000():
    """``(P, R, target, expert, data)``: 1000 expert episodes of Synthetic-v0 (seed 0), the paper's batch."""
    env = gym.make("sltd/Synthetic-v0")
    u = env.unwrapped
    P, R = u.transition_model()
    return P, R, u.target_policy, u.expert_policy, collect(env, u.expert_policy, 1000, seed=0)


@pytest.fixture(scope="module")
def toy_data():
    return collect(NextStateToy(), Uniform(), 300, seed=2)


# --- the declarations and the metadata -----------------------------------------------------
def test_synthetic_declares_its_reward_inputs_and_logging_policy(synthetic_batch):
    env, _, expert, data = synthetic_batch
    u = env.unwrapped
    assert u.reward_inputs == "state" and u.logging_policy is u.expert_policy
    # The declaration is true of the env: R[t, s, a] = r(s) for every action.
    _, R = u.transition_model()
    np.testing.assert_array_equal(R, np.broadcast_to(R[..., :1], R.shape))
    assert data.metadata["reward_inputs"] == "state" and data.metadata["logging_policy"] == "expert"
    for vec in (False, True):
        meta = collect(env, expert, 3, seed=0, vectorized=vec).metadata
        assert meta["reward_inputs"] == "state" and meta["logging_policy"] == "expert"


def test_collect_records_only_what_an_env_declares(tmp_path, toy_data):
    assert toy_data.metadata["reward_inputs"] == "next_state" and "logging_policy" not in toy_data.metadata
    back = EpisodeDataset.load(toy_data.save(tmp_path / "toy.npz"))
    assert back.metadata == toy_data.metadata


def test_reward_inputs_resolution(toy_data):
    assert resolve_reward_inputs(None, toy_data) == "next_state"
    assert resolve_reward_inputs("state", toy_data) == "state"
    bare = toy_data.select(np.arange(5))
    bare.metadata.clear()
    assert resolve_reward_inputs(None, bare) == "state_action"
    bad = toy_data.select(np.arange(3))
    bad.metadata["reward_inputs"] = "action"
    with pytest.raises(ValueError, match="metadata declares an unknown reward_inputs"):
        resolve_reward_inputs(None, bad)


@pytest.mark.parametrize(
    ("kwargs", "err", "match"),
    [
        ({"reward_inputs": "action"}, ValueError, r"reward_inputs must be one of \('state', 'state_action'"),
        ({"reward_inputs": 1}, TypeError, "reward_inputs must be a string"),
        ({"reward_prior": "jeffreys"}, ValueError, "reward_prior must be None, one of"),
        ({"reward_prior": 0.0}, ValueError, "prior and reward_prior must be > 0"),
        ({"unidentified": "expert"}, ValueError, r"unidentified must be one of \('prior', 'defer', 'target'\)"),
    ],
)
def test_bad_options_are_refused(kwargs, err, match):
    with pytest.raises(err, match=match):
        SLTD(**kwargs)


def test_reward_posterior_refuses_unknown_prior_names():
    with pytest.raises(ValueError, match="reward_prior must be None, one of"):
        reward_posterior(np.zeros(2), (np.zeros(2, int),) * 3, (1, 1, 1), "flat", "categorical")


# --- the posterior counts, against plain loops --------------------------------------------
def _loop_counts(data, cell, n_cells, values):
    """Reward-value counts per cell from a plain loop over the logged steps."""
    tr = data.transitions()
    out = np.zeros((*n_cells, len(values)))
    for i in range(len(tr["t"])):
        out[cell(tr, i)][list(values).index(tr["reward"][i])] += 1
    return out


def test_centred_prior_against_a_loop(synthetic_batch):
    _, _, _, data = synthetic_batch
    post = TabularPosterior.from_dataset(data)  # the default: state_action, centred prior
    values = post.rewards.values
    V = len(values)
    c = _loop_counts(data, lambda tr, i: (tr["t"][i], tr["obs"][i], tr["action"][i]), (15, 8, 2), values)
    want = np.zeros_like(c)
    for t in range(15):
        for s in range(8):
            pooled = c[t, s].sum(axis=0)
            for a in range(2):
                want[t, s, a] = c[t, s, a] + (pooled + 1 / V) / (pooled.sum() + 1)
    np.testing.assert_allclose(post.rewards.alpha, want, rtol=1e-14)
    assert not post.rewards.pooled
    # One pseudo-observation in all, as Perks' prior: only its location moved.
    np.testing.assert_allclose(post.rewards.alpha.sum(-1), c.sum(-1) + 1, rtol=1e-14)
    perks = TabularPosterior.from_dataset(data, reward_prior="perks").rewards.alpha
    np.testing.assert_array_equal(perks, c + 1 / V)


def test_centred_prior_removes_the_count_bias(synthetic_batch):
    """A rarely logged action of a +1 state is not made to look worse than the logged one.

    In a +1 state seen n times in all, both actions' centred means lie between the state's pooled
    mean (n - 2) / (n + 1) and 1, so their gap is at most 3 / (n + 1); 0.1.0's prior gave an action
    logged m times the mean (m - 2) / (m + 1) whatever the state's data.
    """
    _, _, _, data = synthetic_batch
    new = TabularPosterior.from_dataset(data)
    old = TabularPosterior.from_dataset(data, reward_prior="perks")
    n = old.rewards.alpha.sum(-1) - 1.0  # logged steps per (t, s, a)
    checked, worst_old = 0, 0.0
    for t in range(15):
        for s in range(8):
            tot = n[t, s].sum()
            if s == 6 or tot < 20:
                continue  # +1 states with data
            rare, seen = int(np.argmin(n[t, s])), int(np.argmax(n[t, s]))
            gap_new = new.mean_rewards(t)[s, seen] - new.mean_rewards(t)[s, rare]
            assert abs(gap_new) <= 3 / (tot + 1) + 1e-12, (t, s)
            worst_old = max(worst_old, old.mean_rewards(t)[s, seen] - old.mean_rewards(t)[s, rare])
            checked += 1
    assert checked >= 10
    assert worst_old > 0.5  # the bias the centring removes was there


@pytest.mark.parametrize("prior", [None, "perks", 0.3])
def test_state_pooled_posterior_against_a_loop(synthetic_batch, prior):
    _, _, _, data = synthetic_batch
    post = TabularPosterior.from_dataset(data, reward_inputs="state", reward_prior=prior)
    values = post.rewards.values
    c = _loop_counts(data, lambda tr, i: (tr["t"][i], tr["obs"][i]), (15, 8), values)
    base = 0.3 if prior == 0.3 else 1 / len(values)
    want = np.broadcast_to((c + base)[:, :, None], post.rewards.alpha.shape)
    np.testing.assert_allclose(post.rewards.alpha, want, rtol=1e-14)
    assert post.rewards.pooled and post.reward_inputs == "state"


def test_next_state_posterior_against_a_loop(toy_data):
    post = TabularPosterior.from_dataset(toy_data, reward_inputs="next_state")
    values = post.rewards.values
    np.testing.assert_array_equal(values, [0.0, 1.0])
    c = _loop_counts(toy_data, lambda tr, i: (tr["t"][i], tr["next_obs"][i], 0), (T_TOY, S_TOY, 1), values)
    np.testing.assert_allclose(post.rewards.alpha, c + 0.5, rtol=1e-14)
    # The landing state alone decides the reward: every cell saw one value only.
    assert np.all((c[..., 0] == 0) | (c[..., 1] == 0))
    # The mean model's expected reward is P̄ rhō, and it approaches the truth with data.
    P, R = NextStateToy().model()
    for t in range(T_TOY):
        rho = (post.rewards.alpha[t, :, 0] @ values) / post.rewards.alpha[t, :, 0].sum(-1)
        np.testing.assert_allclose(post.mean_rewards(t), post.mean_transitions(t) @ rho, rtol=1e-14)
    big = collect(NextStateToy(), Uniform(), 4000, seed=5)
    post_big = TabularPosterior.from_dataset(big, reward_inputs="next_state")
    assert np.abs(post_big.mean_rewards(1) - R[1]).max() < 0.1  # about 4 s.e. of ~1000 visits per cell


# --- the samplers ------------------------------------------------------------------------
SAMPLER_KINDS = ["numpy", pytest.param("numba", marks=pytest.mark.skipif(not _kernels.HAVE_NUMBA, reason="numba"))]


def _sampler(kind, post, K, seed=3):
    if kind == "numpy":
        return NumpySampler(post, K, np.random.SeedSequence(seed))
    return NumbaSampler(post, K, seed, 0)


@pytest.mark.parametrize("kind", SAMPLER_KINDS)
def test_state_pooled_rewards_are_one_draw_for_every_action(synthetic_batch, kind):
    _, _, _, data = synthetic_batch
    post = TabularPosterior.from_dataset(data, reward_inputs="state")
    K = 4000
    R = _sampler(kind, post, K).rewards(3)
    assert R.shape == (K, 8, 2)
    np.testing.assert_array_equal(R[..., 0], R[..., 1])
    # Each draw is w . values with w ~ Dir(alpha): its exact mean and variance.
    a = post.rewards.alpha[3, :, 0]
    v = post.rewards.values
    a0 = a.sum(-1)
    mean = a @ v / a0
    var = (a @ v**2 / a0 - mean**2) / (a0 + 1)
    np.testing.assert_array_less(np.abs(R[..., 0].mean(0) - mean), 5 * np.sqrt(var / K) + 1e-12)
    np.testing.assert_allclose(R[..., 0].var(0), var, rtol=0.15, atol=1e-12)


@pytest.mark.parametrize("kind", SAMPLER_KINDS)
def test_next_state_rewards_go_through_the_same_transition_draws(toy_data, kind):
    post = TabularPosterior.from_dataset(toy_data, reward_inputs="next_state")
    K = 50
    sp = _sampler(kind, post, K)
    P = sp.transitions(1)  # the very rows the continuation uses
    R = sp.rewards(1)
    # The landing rewards rho_k of this step, drawn from the reward streams of the sampler.
    state = TabularPosterior.from_dataset(toy_data, reward_inputs="state")
    alpha_rho = post.rewards.alpha[1]  # (S_next, 1, V)
    if kind == "numpy":
        g = np.random.default_rng(np.random.SeedSequence(3, spawn_key=(1, 1))).standard_gamma(
            np.broadcast_to(alpha_rho, (K, *alpha_rho.shape))
        )
        rho = (g / g.sum(-1, keepdims=True)) @ post.rewards.values
    else:
        out = np.empty((1, K, S_TOY, 1))
        vals = np.ascontiguousarray(np.broadcast_to(post.rewards.values, (1, K, 2)))
        _kernels.dirichlet_expectations(
            np.ascontiguousarray(alpha_rho), vals, sp._seeds(1, 1), out, _kernels.KE, _kernels.WE, _kernels.FE
        )
        rho = out[0]
    want = np.einsum("ksaj,kj->ksa", P, rho[..., 0])
    np.testing.assert_allclose(R, want, rtol=1e-12, atol=1e-15)
    assert state.reward_inputs == "state"  # (a different model: the same data, pooled per state)
    # The mean model does the same with the posterior means.
    np.testing.assert_allclose(MeanSampler(post).rewards(1)[0], post.mean_rewards(1), rtol=1e-15)


def test_next_state_plan_matches_the_loop(toy_data):
    post = TabularPosterior.from_dataset(toy_data, reward_inputs="next_state")
    rng = np.random.default_rng(0)
    tar = rng.dirichlet(np.ones(A_TOY), size=(T_TOY, S_TOY))
    exp = rng.dirichlet(np.ones(A_TOY), size=(T_TOY, S_TOY))
    samplers = [NumpySampler(post, 6, np.random.SeedSequence(b)) for b in range(2)]
    for variant in ("full", "one_step"):
        res = plan(samplers, tar, exp, np.array([0.01]), np.array([0.4]), variant=variant)
        P = [[sp.transitions(t) for t in range(T_TOY)] for sp in samplers]
        R = [[sp.rewards(t) for t in range(T_TOY)] for sp in samplers]
        g, d = plan_loop(P, R, tar, exp, 0.01, 0.4, variant=variant)
        np.testing.assert_allclose(res.probabilities[0], g, atol=1e-12)
        np.testing.assert_array_equal(res.decisions[0], d)


# --- SLTD on Synthetic-v0: the one-step ablation is no longer an artifact --------------------
def _best(P, R, tar, exp, grid):
    vals = {k: exact_value(P, R, tar, exp, g).value_mean for k, g in grid.items()}
    k = max(vals, key=vals.get)
    return k, vals[k]


def test_one_step_is_not_pre_emptive_on_synthetic(synthetic_1000):
    P, R, tar, exp, data = synthetic_1000
    grid = SLTD(n_samples=200, n_bootstraps=5, variant="one_step", seed=0).fit_grid(data, tar, exp, COSTS, THRESHOLDS)
    assert len(grid) == 66
    for point, g in grid.items():
        assert g.params["reward_inputs"] == "state"  # taken from the dataset's declaration
        assert not g.decisions[:5, RISKY].any(), point
    _, value = _best(P, R, tar, exp, grid)
    target = exact_value(P, R, tar, exp, np.zeros((15, 8))).value_mean
    assert target == pytest.approx(-1.793, abs=5e-4)
    assert value == pytest.approx(target, abs=1e-12)
    # 0.1.0's reward model made it pre-emptive, through the count bias alone.
    old = SLTD(
        n_samples=200, n_bootstraps=5, variant="one_step", seed=0, reward_inputs="state_action", reward_prior="perks"
    )
    old_grid = old.fit_grid(data, tar, exp, COSTS, THRESHOLDS)
    assert any(g.decisions[:5, RISKY].any() for g in old_grid.values())


def test_full_sltd_still_finds_the_risky_states(synthetic_1000):
    """Full SLTD with the new reward model: best exact 8.882 at seed 0 (0.1.0's model: 8.958).

    Measured over data seeds 0-4 (K = 200, B = 5, paper grids): 8.882 / 8.991 / 8.999 / 9.003 /
    8.940 (mean 8.963) against 0.1.0's 8.958 / 8.972 / 8.999 / 9.003 / 8.979 (mean 8.982); paired
    difference -0.019 (s.e. 0.017), i.e. unchanged within the seed noise. The bound (within 0.2 of
    the oracle rule's 9.003) was set after these measurements; it fails if the deferral in the risky
    states is lost.
    """
    P, R, tar, exp, data = synthetic_1000
    grid = SLTD(n_samples=200, n_bootstraps=5, seed=0).fit_grid(data, tar, exp, COSTS, THRESHOLDS)
    k, value = _best(P, R, tar, exp, grid)
    assert value > 9.003 - 0.2
    assert grid[k].decisions[:, RISKY].mean() > 0.8  # it defers in the risky states, pre-emptively too
    assert grid[k].decisions[:5, RISKY].any()


# --- item 7: unidentified cells ------------------------------------------------------------
def test_forced_decisions_match_the_loop():
    rng = np.random.default_rng(4)
    T, S, A = 4, 3, 2
    alpha = rng.integers(1, 5, size=(T, S, A, S)).astype(float)
    from agents.sltd.posterior import CategoricalRewards

    post = TabularPosterior(alpha, CategoricalRewards(np.array([-1.0, 1.0]), np.ones((T, S, A, 2))), T, False)
    tar = rng.dirichlet(np.ones(A), size=(T, S))
    exp = rng.dirichlet(np.ones(A), size=(T, S))
    forced = rng.integers(-1, 2, size=(T, S))
    samplers = [NumpySampler(post, 5, np.random.SeedSequence(b)) for b in range(2)]
    res = plan(samplers, tar, exp, np.array([0.1]), np.array([0.5]), forced=forced)
    P = [[sp.transitions(t) for t in range(T)] for sp in samplers]
    R = [[sp.rewards(t) for t in range(T)] for sp in samplers]
    g, d = plan_loop(P, R, tar, exp, 0.1, 0.5, forced=forced)
    np.testing.assert_allclose(res.probabilities[0], g, atol=1e-12)
    np.testing.assert_array_equal(res.decisions[0], d)
    np.testing.assert_array_equal(d[forced == 1], True)
    np.testing.assert_array_equal(d[forced == 0], False)
    with pytest.raises(ValueError, match="forced must be a"):
        plan(samplers, tar, exp, np.array([0.1]), np.array([0.5]), forced=np.full((T, S), 2))


def test_unidentified_options(synthetic_batch):
    _, tar, exp, data = synthetic_batch
    costs, taus = [0.0, 0.5], [0.2, 0.6]
    kw = {"n_samples": 20, "n_bootstraps": 2, "seed": 1}
    ident = identifiability(data, tar, min_count=1, mass=0.95)
    assert 0 < ident.sum() < ident.size  # both kinds of cell occur
    prior = SLTD(**kw).fit_grid(data, tar, exp, costs, taus)
    default = SLTD(unidentified="prior", **kw).fit_grid(data, tar, exp, costs, taus)
    for variant in ("defer", "target"):
        pinned = SLTD(unidentified=variant, **kw).fit_grid(data, tar, exp, costs, taus)
        for point, g in pinned.items():
            assert g.params["unidentified"] == variant
            np.testing.assert_array_equal(g.decisions[~ident], variant == "defer")
            # The last step has no continuation: its identified cells decide as without pinning.
            last = ident[-1]
            np.testing.assert_array_equal(g.decisions[-1, last], prior[point].decisions[-1, last])
            np.testing.assert_array_equal(g.probabilities[-1], prior[point].probabilities[-1])
    for point, g in default.items():
        np.testing.assert_array_equal(g.probabilities, prior[point].probabilities)
        np.testing.assert_array_equal(g.decisions, prior[point].decisions)


def test_unidentified_pools_steps_for_the_stationary_variant(synthetic_batch):
    _, tar, exp, data = synthetic_batch
    g = SLTD(variant="stationary", unidentified="defer", n_samples=5, n_bootstraps=1, seed=0).fit(data, tar, exp)
    pooled = identifiability(data, tar, pool_steps=True)
    np.testing.assert_array_equal(g.decisions[~pooled], True)


def test_continuous_sltd_refuses_unidentified():
    from agents.sltd import ContinuousSLTD
    from sltd_envs.core.discretize import BoxGrid

    grid = BoxGrid(edges=((0.0,),))
    with pytest.raises(ValueError, match="ContinuousSLTD supports unidentified='prior' only"):
        ContinuousSLTD(discretizer=grid, unidentified="defer")
