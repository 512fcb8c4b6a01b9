"""Permanent hand-over policies through evaluate (loop and vector paths) against exact_value."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import sltd_envs  # noqa: F401
from agents import AugmentedMDP, DeferralPolicy, evaluate, exact_value


def make_synthetic_vec(num_envs: int, **kwargs):
    """A vector-entry-point stand-in for Synthetic-v0 (used if it has no native vector env)."""
    return gym.vector.SyncVectorEnv([lambda: gym.make("sltd/Synthetic-v0", **kwargs) for _ in range(num_envs)])


# evaluate's vector path needs an env with a vector_entry_point and a true model to check
# against: Synthetic-v0's native one, or a SyncVectorEnv stand-in registered here.
if gym.spec("sltd/Synthetic-v0").vector_entry_point is not None:
    VEC_ID = "sltd/Synthetic-v0"
else:
    VEC_ID = "sltd-test/SyntheticVec-v0"
    if VEC_ID not in gym.registry:
        gym.register(
            id=VEC_ID,
            entry_point="sltd_envs.synthetic.env:SyntheticEnv",
            vector_entry_point=f"{__name__}:make_synthetic_vec",
            max_episode_steps=15,
        )


@pytest.fixture(scope="module")
def setup(synthetic_batch):
    env, tar, exp, data = synthetic_batch
    P, R = env.unwrapped.transition_model()
    aug = AugmentedMDP(cost=0.1).fit(data, tar, exp)
    g = np.zeros((15, 8))
    g[3:6, [2, 3, 4]] = 1  # hand over on the way through the risky states
    risky = DeferralPolicy(g, permanent=True)
    return env, tar, exp, P, R, {"augmented": aug, "risky": risky}


@pytest.mark.parametrize("which", ["augmented", "risky"])
@pytest.mark.parametrize("path", ["loop", "vector"])
def test_monte_carlo_agrees_with_exact_for_permanent_rules(setup, which, path):
    env, tar, exp, P, R, policies = setup
    policy = policies[which]
    exact = exact_value(P, R, tar, exp, policy)
    per_step = exact_value(P, R, tar, exp, policy, permanent=False)
    assert abs(exact.value_mean - per_step.value_mean) > 0.3  # the flag changes the policy
    target = env if path == "loop" else VEC_ID
    reps = 2 if path == "loop" else 4  # the plain loop is the slow one
    within, means, se2s = 0, [], []
    for k in range(reps):
        mc = evaluate(target, tar, exp, policy, n_episodes=1000, seed=200 + k, vectorized=path == "vector")
        err = abs(mc.value_mean - exact.value_mean)
        within += err < mc.value_se2
        assert err < 1.75 * mc.value_se2
        assert abs(mc.defer_frequency - exact.defer_frequency) < 0.03
        assert mc.first_deferral == pytest.approx(exact.first_deferral, abs=0.3)
        means.append(mc.value_mean)
        se2s.append(mc.value_se2)
    assert within >= reps // 2  # "within two s.e." is a 95% statement: allow one miss in two
    # Power: the pooled episodes sit within 2.5 s.e. of the rule's exact value and more than
    # 2 s.e. from each slightly wrong rule's (hand-over region shifted one step later or
    # earlier, or the same table read as a per-step rule) that differs from it by > 0.5.
    pooled, pooled_se2 = float(np.mean(means)), float(np.sqrt(np.sum(np.square(se2s))) / len(se2s))
    assert abs(pooled - exact.value_mean) < 1.25 * pooled_se2
    d = policy.decisions
    wrong = {
        "one step later": exact_value(P, R, tar, exp, np.roll(d, 1, axis=0), permanent=True),
        "one step earlier": exact_value(P, R, tar, exp, np.roll(d, -1, axis=0), permanent=True),
        "per-step": per_step,
    }
    distinct = {k: w.value_mean for k, w in wrong.items() if abs(w.value_mean - exact.value_mean) > 0.5}
    assert len(distinct) >= 2, distinct  # the check has power on both rules
    for name, value in distinct.items():
        assert abs(pooled - value) > pooled_se2, name


def test_vector_env_stand_in_matches_the_loop_for_per_step_rules(setup):
    """The stand-in itself is faithful: a per-step rule gives the same exact value either way."""
    _, tar, exp, P, R, policies = setup
    g = DeferralPolicy(policies["risky"].probabilities)
    exact = exact_value(P, R, tar, exp, g)
    mc = evaluate(VEC_ID, tar, exp, g, n_episodes=1000, seed=300, vectorized=True)
    assert abs(mc.value_mean - exact.value_mean) < 1.75 * mc.value_se2


def test_after_hand_over_the_expert_acts_even_where_g_says_no(setup):
    env, tar, exp, P, R, _ = setup
    g = np.zeros((15, 8))
    g[0, 0] = 1  # hand over at the very first step only
    once = DeferralPolicy(g, permanent=True)
    always = DeferralPolicy.always(15, 8)
    assert exact_value(P, R, tar, exp, once).value_mean == pytest.approx(exact_value(P, R, tar, exp, always).value_mean)
    for vectorized in (False, True):
        mc = evaluate(env, tar, exp, once, n_episodes=20, seed=1, vectorized=vectorized)
        assert mc.defer_frequency == 1.0
        assert mc.first_deferral == 0.0
