from __future__ import annotations

import gymnasium as gym
import pytest

import sltd_envs
from agents import collect

ENV_IDS = list(sltd_envs.ENV_IDS)


def make_unwrapped(env_id: str, **kwargs) -> gym.Env:
    return gym.make(env_id, **kwargs).unwrapped


@pytest.fixture(params=ENV_IDS)
def env_id(request) -> str:
    return request.param


@pytest.fixture(scope="session")
def synthetic_batch():
    """``(env, target, expert, data)``: 300 expert episodes of sltd/Synthetic-v0 (seed 0).

    One batch for every agent test, collected once per session; tests must not mutate it.
    """
    env = gym.make("sltd/Synthetic-v0")
    u = env.unwrapped
    return env, u.target_policy, u.expert_policy, collect(env, u.expert_policy, n_episodes=300, seed=0)


@pytest.fixture(scope="session")
def synthetic_repro():
    """The synthetic reproduction at the paper's protocol (K=200, 5 bootstraps, full grids, seed 0)."""
    from agents.experiments.synthetic import reproduce_synthetic

    return reproduce_synthetic(n_episodes=1000, n_samples=200, n_bootstraps=5, n_eval=1000, seed=0)
