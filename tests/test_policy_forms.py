"""Every entry point accepts the same policy forms (issue 13, item 1), on an env from outside sltd."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from agents import SLTD, collect, evaluate
from sltd_envs.core.policies import SB3Policy, TabularPolicy, as_policy, policy_table, tabulate
from sltd_wrappers import DeferralWrapper, TargetOrDeferWrapper

S, A, T = 16, 4, 100  # FrozenLake-v1 (4x4, slippery): max_episode_steps = 100


@pytest.fixture(scope="module")
def tables():
    rng = np.random.default_rng(0)
    expert = rng.dirichlet(np.ones(A), size=S)
    target = np.roll(expert, 1, axis=1)
    return target, expert


def _forms(table):
    return {
        "(S, A) array": table,
        "(T, S, A) array": np.tile(table, (T, 1, 1)),
        "TabularPolicy.stationary": TabularPolicy.stationary(table, T),
        "callable": lambda obs, t: table[int(obs)],
    }


def test_collect_gives_the_same_data_for_every_form(tables):
    _, expert = tables
    datasets = {name: collect("FrozenLake-v1", pol, n_episodes=30, seed=3) for name, pol in _forms(expert).items()}
    first = next(iter(datasets.values()))
    assert first.horizon == T
    for name, d in datasets.items():
        assert d == first, name


def test_fit_and_evaluate_accept_every_form(tables):
    target, expert = tables
    data = collect("FrozenLake-v1", expert, n_episodes=40, seed=0)
    agent = SLTD(0.0, 0.5, n_samples=3, n_bootstraps=1, variant="stationary", seed=0)
    ref = agent.fit(data, np.tile(target, (T, 1, 1)), np.tile(expert, (T, 1, 1)))
    for name, (tar, exp) in {k: (v, _forms(expert)[k]) for k, v in _forms(target).items()}.items():
        assert agent.fit(data, tar, exp) == ref, name
    env = gym.make("FrozenLake-v1")
    res = evaluate(env, as_policy(target, horizon=T), as_policy(expert, horizon=T), ref, n_episodes=20, seed=1)
    assert 0.0 <= res.value_mean <= 1.0


def test_wrappers_accept_tables_and_refuse_short_ones(tables):
    target, expert = tables
    env = DeferralWrapper(gym.make("FrozenLake-v1"), expert, cost=0.1)
    env.reset(seed=0)
    _, _, _, _, info = env.step(A)  # defer
    assert info["deferred"]
    wrapped = TargetOrDeferWrapper(gym.make("FrozenLake-v1"), target, expert)
    assert wrapped.horizon == T and wrapped.observation_space.shape == (T * S,)
    short = TabularPolicy(np.tile(expert, (10, 1, 1)))
    with pytest.raises(ValueError, match=r"covers 10 steps but the env runs up to 100 .*horizon=100"):
        DeferralWrapper(gym.make("FrozenLake-v1"), short)
    with pytest.raises(ValueError, match=r"covers 10 steps but the env runs up to 100"):
        collect("FrozenLake-v1", short, n_episodes=2, seed=0)


def test_bad_forms_are_refused():
    with pytest.raises(ValueError, match=r"needs the horizon T"):
        as_policy(np.full((3, 2), 0.5))
    with pytest.raises(ValueError, match=r"shape \(S, A\) or \(T, S, A\), got \(2,\)"):
        as_policy(np.array([0.5, 0.5]))
    with pytest.raises(ValueError, match="needs the action count"):
        as_policy(lambda obs, t: [1.0])
    with pytest.raises(TypeError, match="must be a tabular policy"):
        as_policy("greedy")
    bad = as_policy(lambda obs, t: [0.7, 0.7], n_actions=2)
    with pytest.raises(ValueError, match=r"returned \[0.7 0.7\], not probabilities"):
        bad.action_probs(0, 0)
    with pytest.raises(ValueError, match=r"returned shape \(3,\), expected \(2,\)"):
        as_policy(lambda obs, t: [0.2, 0.3, 0.5], n_actions=2).action_probs(0, 0)


def test_sb3_models_give_their_probabilities():
    pytest.importorskip("stable_baselines3")
    import torch as th
    from stable_baselines3 import DQN, PPO

    env = gym.make("FrozenLake-v1")
    ppo = PPO("MlpPolicy", env, seed=0, device="cpu")
    pol = as_policy(ppo)
    assert isinstance(pol, SB3Policy) and pol.distributional
    obs, _ = ppo.policy.obs_to_tensor(np.arange(S))
    with th.no_grad():
        want = ppo.policy.get_distribution(obs).distribution.probs.numpy()
    table = tabulate(ppo, 5, S).table
    np.testing.assert_allclose(table[3], want, rtol=1e-6)
    np.testing.assert_allclose(pol.action_probs(7, 0), want[7], rtol=1e-6)
    dqn = DQN("MlpPolicy", env, seed=0, device="cpu", learning_starts=0)
    greedy = np.array([dqn.predict(s, deterministic=True)[0] for s in range(S)])
    np.testing.assert_array_equal(policy_table(dqn, "expert", horizon=4, n_states=S)[2], np.eye(A)[greedy])
    # A whole collect with an SB3 model: seeded, so reproducible.
    d1 = collect(env, ppo, n_episodes=5, seed=0)
    assert d1 == collect(env, ppo, n_episodes=5, seed=0)
