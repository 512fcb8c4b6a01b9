"""The vectorized rollout core against the plain single-env loops (its oracles)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import sltd_envs  # noqa: F401
from agents import DeferralPolicy, collect, evaluate


@pytest.mark.parametrize("permanent", [False, True])
def test_vector_core_is_bitwise_the_plain_loop(permanent):
    """With one sub-env per batch the synthetic vector env draws the single env's streams."""
    env = gym.make("sltd/Synthetic-v0")
    u = env.unwrapped
    S = u.observation_space.n
    rule = DeferralPolicy(np.random.default_rng(0).random((u.horizon, S)), threshold=0.6, permanent=permanent)
    kw = {"n_episodes": 8, "seed": 1}
    vec = evaluate(env, u.target_policy, u.expert_policy, rule, **kw, vectorized=True, batch_size=1)
    loop = evaluate(env, u.target_policy, u.expert_policy, rule, **kw, vectorized=False)
    np.testing.assert_array_equal(vec.returns, loop.returns)
    assert (vec.defer_frequency, vec.first_deferral) == (loop.defer_frequency, loop.first_deferral)
    assert loop.defer_frequency > 0
    batched = collect(env, u.expert_policy, 8, seed=1, vectorized=True, batch_size=1)
    assert batched == collect(env, u.expert_policy, 8, seed=1, vectorized=False)
