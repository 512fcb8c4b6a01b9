"""The DeferralAgent contract: fit is the fit_grid entry of the agent's own point, one keyword form."""

from __future__ import annotations

import itertools

import gymnasium as gym
import pytest

import sltd_envs  # noqa: F401
from agents import (
    SLTD,
    AugmentedMDP,
    DeferralAgent,
    MadrasDefer,
    MozannarDefer,
    OnlineDeferral,
    collect,
)
from agents.sltd import ContinuousSLTD, DiscretizedDeferralPolicy
from agents.sltd._kernels import HAVE_NUMBA

#: One instance per agent, away from its default grid point (so "omitted = own value" shows).
AGENTS = {
    "SLTD": lambda: SLTD(cost=0.05, threshold=0.3, n_samples=8, n_bootstraps=2, sampler="numpy", seed=1),
    "SLTD-numba": lambda: SLTD(cost=0.05, threshold=0.3, n_samples=8, n_bootstraps=2, sampler="numba", seed=1),
    "SLTD-K1": lambda: SLTD(cost=0.05, threshold=0.3, n_samples=1, n_bootstraps=1, variant="stationary"),
    "AugmentedMDP": lambda: AugmentedMDP(cost=0.05),
    "MozannarDefer": lambda: MozannarDefer(cost=0.05, alpha=0.5),
    "MadrasDefer": lambda: MadrasDefer(cost=0.05),
}


@pytest.fixture(scope="module")
def synth():
    env = gym.make("sltd/Synthetic-v0")
    u = env.unwrapped
    return collect(env, u.expert_policy, n_episodes=60, seed=0), u.target_policy, u.expert_policy


@pytest.fixture(scope="module")
def hiv():
    env = gym.make("sltd/HIV-CaseI-v0")
    u = env.unwrapped
    return collect(env, u.expert_policy, n_episodes=4, seed=0), u


def _make(name):
    if name == "SLTD-numba" and not HAVE_NUMBA:
        pytest.skip("numba is not installed")
    return AGENTS[name]()


@pytest.mark.parametrize("name", list(AGENTS))
def test_fit_is_the_fit_grid_entry_of_the_own_point(synth, name):
    data, tar, exp = synth
    agent = _make(name)
    assert isinstance(agent, DeferralAgent)
    own = tuple(getattr(agent, p) for p in agent.grid_params)
    grid = agent.fit_grid(data, tar, exp, **{p: [v] for p, v in zip(agent.grid_params, own, strict=True)})
    g = agent.fit(data, tar, exp)
    assert list(grid) == [own]
    assert g == grid[own] and g.arrays.keys() == grid[own].arrays.keys()
    assert g.probabilities.tobytes() == grid[own].probabilities.tobytes()
    assert all(g.arrays[k].tobytes() == grid[own].arrays[k].tobytes() for k in g.arrays)
    assert g.method == agent.name and {k: g.params[k] for k in agent.grid_params} == dict(
        zip(agent.grid_params, own, strict=True)
    )


def test_continuous_fit_is_the_fit_grid_entry(hiv):
    data, u = hiv
    agent = ContinuousSLTD(discretizer=u.discretizer, cost=0.1, threshold=0.4, n_samples=4, n_bootstraps=2, seed=0)
    tar, exp = u.target_policy.tabular, u.expert_policy.tabular
    grid = agent.fit_grid(data, tar, exp, cost=[0.1, 0.2])
    g = agent.fit(data, tar, exp)
    assert list(grid) == [(0.1, 0.4), (0.2, 0.4)]
    assert isinstance(g, DiscretizedDeferralPolicy) and g == grid[(0.1, 0.4)]
    assert g.probabilities.tobytes() == grid[(0.1, 0.4)].probabilities.tobytes()
    assert g.params["dynamics"] == "normal_gamma" and g.params["discretizer"] == agent.grid.to_json()


def test_online_fit_is_the_fit_grid_entry(synth):
    pytest.importorskip("stable_baselines3")
    _, tar, exp = synth
    agent = OnlineDeferral("sltd/Synthetic-v0", cost=0.1, algo="PPO", total_timesteps=512, seed=3)
    grid = agent.fit_grid(None, tar, exp)
    assert list(grid) == [(0.1,)]
    g = agent.fit(None, tar, exp)
    assert g == grid[(0.1,)] and g.probabilities.tobytes() == grid[(0.1,)].probabilities.tobytes()
    assert repr(agent).startswith("OnlineDeferral(env='sltd/Synthetic-v0', cost=0.1, algo='PPO'")


def test_keyword_form_keys_in_row_major_order(synth):
    data, tar, exp = synth
    costs, taus, alphas = [0.2, 0.0, 0.1], [0.6, 0.2], [2.0, 0.0]
    sltd = _make("SLTD")
    kw = sltd.fit_grid(data, tar, exp, cost=costs, threshold=taus)
    assert list(kw) == list(itertools.product(costs, taus))
    positional = sltd.fit_grid(data, tar, exp, costs, taus)  # the older form: the same call
    assert list(positional) == list(kw) and all(positional[k] == kw[k] for k in kw)
    # An omitted grid parameter is the agent's own value.
    assert list(sltd.fit_grid(data, tar, exp, threshold=taus)) == [(0.05, x) for x in taus]
    moz = MozannarDefer(cost=0.05, alpha=0.5)
    kw = moz.fit_grid(data, tar, exp, cost=costs, alpha=alphas)
    assert list(kw) == list(itertools.product(costs, alphas))
    assert list(moz.fit_grid(data, tar, exp, alpha=alphas)) == [(0.05, a) for a in alphas]
    old = moz.fit_grid(data, tar, exp, costs, alphas)
    assert list(old) == list(kw) and all(old[k] == kw[k] for k in kw)
    for cls in (AugmentedMDP, MadrasDefer):
        agent = cls(cost=0.05)
        kw = agent.fit_grid(data, tar, exp, cost=costs)
        assert list(kw) == [(c,) for c in costs]
        assert list(agent.fit_grid(data, tar, exp)) == [(0.05,)]
        old = agent.fit_grid(data, tar, exp, costs)  # the older positional form: scalar keys
        assert list(old) == costs and all(old[c] == kw[(c,)] for c in costs)


@pytest.mark.parametrize(
    ("make", "bad"),
    [
        (lambda: SLTD(n_samples=2, n_bootstraps=1), "alpha"),
        (lambda: MozannarDefer(), "threshold"),
        (lambda: AugmentedMDP(), "threshold"),
        (lambda: MadrasDefer(), "alpha"),
        (lambda: AugmentedMDP(), "costs"),
    ],
)
def test_unknown_grid_keyword_is_named(synth, make, bad):
    data, tar, exp = synth
    with pytest.raises(TypeError, match=rf"fit_grid got an unexpected keyword argument '{bad}'"):
        make().fit_grid(data, tar, exp, **{bad: [0.5]})


def test_bad_grid_values(synth):
    data, tar, exp = synth
    with pytest.raises(TypeError, match="not both"):
        AugmentedMDP().fit_grid(data, tar, exp, [0.1], cost=[0.1])
    with pytest.raises(ValueError, match="thresholds must lie in"):
        SLTD(n_samples=2, n_bootstraps=1).fit_grid(data, tar, exp, threshold=[1.5])
    with pytest.raises(ValueError, match="alphas must be >= 0"):
        MozannarDefer().fit_grid(data, tar, exp, alpha=[-1.0])
    with pytest.raises(TypeError, match="cost must be a real number"):
        SLTD(n_samples=2, n_bootstraps=1).fit_grid(data, tar, exp, cost=["0.1"])


def test_repr_is_built_from_the_parameters():
    assert repr(AugmentedMDP(cost=0.1)) == (
        "AugmentedMDP(cost=0.1, prior=1.0, expert_model='none', reward_prior=None, reward_inputs=None)"
    )
    assert repr(MozannarDefer(alpha=2.0)) == (
        "MozannarDefer(cost=0.0, alpha=2.0, label='expert_action', act='recommender', unidentified='prior', "
        "features='onehot', l2=0.001)"
    )
    assert repr(MadrasDefer()) == (
        "MadrasDefer(cost=0.0, label='expert_action', unidentified='prior', features='onehot', l2=0.001)"
    )
    assert repr(SLTD(seed=3)).startswith("SLTD(cost=0.0, threshold=0.5, n_samples=200, n_bootstraps=5, variant='full'")
    assert repr(SLTD(seed=3)).endswith("seed=3)")
    with pytest.raises(TypeError, match="instantiate abstract class DeferralAgent"):
        DeferralAgent()
