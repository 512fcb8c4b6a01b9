"""HIV envs (issue 6, items 3, 4 and 7): spaces, policies, vector env = single envs."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import sltd_envs  # noqa: F401
from sltd_envs.core import TabularPolicy
from sltd_envs.hiv import GridDiscretizer
from sltd_envs.hiv.policies import DiscretizedPolicy, tabular_policies

IDS = ["sltd/HIV-CaseI-v0", "sltd/HIV-CaseII-v0"]


@pytest.mark.parametrize("env_id", IDS)
def test_vector_env_matches_single_envs(env_id):
    envs = gym.make_vec(env_id, num_envs=3, vectorization_mode="vector_entry_point")
    singles = [gym.make(env_id) for _ in range(3)]
    obs, info = envs.reset(seed=40)
    for i, env in enumerate(singles):
        o, _ = env.reset(seed=40 + i)  # sub-env i is the single env seeded seed + i
        np.testing.assert_array_equal(obs[i], o)
    actions = np.array([0, 3, 17])
    for _ in range(2):
        obs, r, _, _, info = envs.step(actions)
        for i, env in enumerate(singles):
            o, ri, _, _, inf = env.step(int(actions[i]))
            np.testing.assert_allclose(obs[i], o, rtol=1e-6)
            assert r[i] == pytest.approx(ri, rel=1e-9)
            assert info["t"][i] == inf["t"]


def test_vector_env_truncates_and_autoresets():
    envs = gym.make_vec("sltd/HIV-CaseI-v0", num_envs=2, vectorization_mode="vector_entry_point", mutation=False)
    envs.reset(seed=50)
    for _ in range(28):
        _, _, term, trunc, info = envs.step(np.zeros(2, dtype=np.int64))
    assert trunc.all() and not term.any() and (info["t"] == 28).all()
    _, r, _, trunc, info = envs.step(np.zeros(2, dtype=np.int64))  # NEXT_STEP autoreset
    assert (info["t"] == 0).all() and not trunc.any() and np.all(r == 0)


def test_grid_variant_and_policies():
    env = gym.make("sltd/HIV-CaseI-v0", observation="grid")
    u = env.unwrapped
    assert env.observation_space == gym.spaces.Discrete(100)
    assert isinstance(u.discretizer, GridDiscretizer)
    for pol in (u.target_policy, u.expert_policy):
        assert isinstance(pol, TabularPolicy) and pol.table.shape == (28, 100, 25)
    box = gym.make("sltd/HIV-CaseI-v0").unwrapped
    assert isinstance(box.target_policy, DiscretizedPolicy) and not hasattr(box.target_policy, "table")
    obs, _ = box.reset(seed=51)
    np.testing.assert_array_equal(
        box.target_policy.action_probs(obs, 0), u.target_policy.action_probs(box.discretizer(obs), 0)
    )


def test_expert_is_the_second_line_and_the_old_switch_stays_available():
    d = GridDiscretizer()
    suppressed, failing = d(np.array([1.7, 500.0])), d(np.array([4.5, 300.0]))
    _, expert = tabular_policies("I")  # the paper's "second line course of therapy"
    assert expert.greedy(suppressed, 3) == expert.greedy(failing, 3) == 2  # 3TC+AZT+LPV/r
    _, old = tabular_policies("I", roles="0.1.0")  # 0.1.0: the memoryless switch
    assert old.greedy(suppressed, 3) == 0  # TDF+FTC+EFV
    assert old.greedy(failing, 3) == 2


def test_bad_arguments_raise():
    with pytest.raises(ValueError, match="unknown case"):
        gym.make("sltd/HIV-CaseI-v0", case="III")
    with pytest.raises(ValueError, match="observation must be one of"):
        gym.make("sltd/HIV-CaseI-v0", observation="pixels")
    with pytest.raises(ValueError, match="unknown case"):
        tabular_policies("III")
    env = gym.make("sltd/HIV-CaseII-v0").unwrapped
    with pytest.raises(RuntimeError, match=r"call reset\(\) before step\(\)"):
        env.step(0)


def test_vector_env_replicas_repeat_a_lone_reset_and_serve_evaluate_many():
    lone = gym.make_vec("sltd/HIV-CaseII-v0", num_envs=2, vectorization_mode="vector_entry_point")
    rep = gym.make_vec("sltd/HIV-CaseII-v0", num_envs=6, vectorization_mode="vector_entry_point")
    o1, _ = lone.reset(seed=61)
    o3, _ = rep.reset(seed=61, options={"replicas": 3})
    np.testing.assert_array_equal(np.tile(o1, (3, 1)), o3)
    a = np.array([0, 3])
    r1, r3 = lone.step(a), rep.step(np.tile(a, 3))
    np.testing.assert_array_equal(np.tile(r1[0], (3, 1)), r3[0])
    np.testing.assert_array_equal(np.tile(r1[1], 3), r3[1])
    with pytest.raises(ValueError, match=r"options\['replicas'\] must be a positive integer dividing"):
        rep.reset(seed=1, options={"replicas": 4})
    with pytest.raises(ValueError, match="unknown reset options"):
        rep.reset(options={"patients": 1})
    # evaluate_many batches the HIV grid env too, and equals evaluate per policy.
    from agents import DeferralPolicy, evaluate, evaluate_many

    env = gym.make("sltd/HIV-CaseII-v0", observation="grid")
    u = env.unwrapped
    tar, exp = u.target_policy, u.expert_policy
    rng = np.random.default_rng(62)
    pols = [DeferralPolicy.never(28, 100), DeferralPolicy(p := rng.random((28, 100)), p < 0.3)]
    many = evaluate_many(env, tar, exp, pols, n_episodes=4, seed=63)
    for pol, got in zip(pols, many, strict=True):
        np.testing.assert_array_equal(got.returns, evaluate(env, tar, exp, pol, n_episodes=4, seed=63).returns)
