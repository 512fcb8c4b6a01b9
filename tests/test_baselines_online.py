"""Online deferral with stable-baselines3: the two-action wrapper, export, determinism, validation."""

from __future__ import annotations

import sys

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import sltd_envs  # noqa: F401
from agents import OnlineDeferral, exact_value
from agents.baselines.online import DEFER, FOLLOW, TargetOrDeferWrapper

pytest.importorskip("stable_baselines3")
torch = pytest.importorskip("torch")


@pytest.fixture(scope="module", autouse=True)
def one_torch_thread():
    # Tiny networks: threads only add contention (and the CI box is shared).
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def policies():
    u = gym.make("sltd/Synthetic-v0").unwrapped
    return u.target_policy, u.expert_policy


def test_wrapper_passes_check_env_and_encodes_state_and_step():
    env = TargetOrDeferWrapper(gym.make("sltd/Synthetic-v0"), cost=0.25)
    check_env(env, skip_render_check=True)
    obs, info = env.reset(seed=3)
    assert obs.shape == (120,) and obs[0] == 1.0 and obs.sum() == 1.0  # state 0 at t = 0
    # Corridor state 0: the target takes a0 with probability 1.
    obs, r, terminated, truncated, info = env.step(FOLLOW)
    assert not info["deferred"] and info["executed_action"] == 0 and r == info["raw_reward"]
    obs, r, terminated, truncated, info = env.step(DEFER)
    assert info["deferred"] and r == pytest.approx(info["raw_reward"] - 0.25)
    assert np.flatnonzero(obs)[0] // 8 == 2  # the step index is encoded
    n = 2
    while not (terminated or truncated):
        obs, r, terminated, truncated, info = env.step(FOLLOW)
        n += 1
    # The horizon is part of the observation, so its end is a true termination.
    assert n == 15 and terminated and not truncated
    with pytest.raises(ValueError, match="not in"):
        env.step(2)


def test_wrapper_is_seeded():
    def roll(seed):
        env = TargetOrDeferWrapper(gym.make("sltd/Synthetic-v0"))
        env.reset(seed=seed)
        return [int(np.flatnonzero(env.step(k % 2)[0])[0]) for k in range(14)]

    assert roll(5) == roll(5)
    assert any(roll(5) != roll(s) for s in range(6, 12))


def test_wrapper_bad_input():
    with pytest.raises(TypeError, match="Discrete observations"):
        TargetOrDeferWrapper(gym.make("CartPole-v1"))
    with pytest.raises(TypeError, match="target_policy must be a tabular policy .*; got object"):
        TargetOrDeferWrapper(gym.make("sltd/Synthetic-v0"), target_policy=object())
    with pytest.raises(ValueError, match="cost must be finite and >= 0"):
        TargetOrDeferWrapper(gym.make("sltd/Synthetic-v0"), cost=-1.0)


@pytest.mark.parametrize(("algo", "steps"), [("DQN", 2000), ("PPO", 1024)])
def test_online_fit_exports_the_greedy_policy_deterministically(policies, algo, steps):
    tar, exp = policies
    agent = OnlineDeferral("sltd/Synthetic-v0", cost=0.1, algo=algo, total_timesteps=steps, seed=4)
    g = agent.fit(None, tar, exp)
    assert g.probabilities.shape == (15, 8) and g.method == f"Online-{algo}"
    assert g.params == {"cost": 0.1, "algo": algo, "total_timesteps": steps, "seed": 4}
    # The exported table is what the model itself would do on each one-hot (s, t).
    actions, _ = agent.model.predict(np.eye(120, dtype=np.float32), deterministic=True)
    np.testing.assert_array_equal(g.decisions.ravel(), actions == DEFER)
    # The exported score is the model's own, recomputed from its network here.
    obs = agent.model.policy.obs_to_tensor(np.eye(120, dtype=np.float32))[0]
    with torch.no_grad():
        if algo == "DQN":
            q = agent.model.q_net(obs).numpy().astype(np.float64)
            score = 1 / (1 + np.exp(q[:, FOLLOW] - q[:, DEFER]))
        else:
            score = agent.model.policy.get_distribution(obs).distribution.probs.numpy()[:, DEFER]
    np.testing.assert_allclose(g.probabilities.ravel(), score, rtol=1e-6, atol=1e-7)
    again = OnlineDeferral("sltd/Synthetic-v0", cost=0.1, algo=algo, total_timesteps=steps, seed=4).fit(None, tar, exp)
    assert again == g
    np.testing.assert_allclose(again.probabilities, g.probabilities)


def test_online_dqn_learns_to_beat_target_and_expert(policies):
    """After a fixed budget the exported rule's exact value beats both base policies.

    Measured (DQN, c = 0, 6000 steps, exact values; target -1.793, expert 5.495): seeds 0-3
    give 7.920, 6.750, 8.016, 7.672. Before training (1 step) seed 0 defers everywhere (5.495).
    """
    tar, exp = policies
    P, R = gym.make("sltd/Synthetic-v0").unwrapped.transition_model()
    never, always = (exact_value(P, R, tar, exp, np.full((15, 8), float(d))).value_mean for d in (0, 1))
    untrained = OnlineDeferral("sltd/Synthetic-v0", cost=0.0, total_timesteps=1, seed=0).fit(None, tar, exp)
    trained = OnlineDeferral("sltd/Synthetic-v0", cost=0.0, total_timesteps=6000, seed=0).fit(None, tar, exp)
    value = exact_value(P, R, tar, exp, trained).value_mean
    assert always > never and value > always + 1.0
    assert value > exact_value(P, R, tar, exp, untrained).value_mean + 1.0
    assert 0 < trained.decisions.mean() < 1  # it learned where to defer, not "always"


def test_online_fit_checks_the_dataset_like_offline_agents(policies):
    from agents import collect
    from sltd_envs.core.policies import TabularPolicy

    tar, exp = policies
    data = collect(gym.make("sltd/Synthetic-v0"), exp, n_episodes=5, seed=1)
    short = TabularPolicy(np.full((3, 8, 2), 0.5))
    agent = OnlineDeferral(total_timesteps=10)
    with pytest.raises(ValueError, match="horizon is 15 but the policies' is 3"):
        agent.fit(data, short, short)
    with pytest.raises(TypeError, match="dataset must be an EpisodeDataset"):
        agent.fit([1, 2], tar, exp)


@pytest.mark.parametrize(
    ("kwargs", "err", "match"),
    [
        ({"algo": "SAC"}, ValueError, "algo must be one of"),
        ({"total_timesteps": 0}, ValueError, "total_timesteps must be >= 1"),
        ({"total_timesteps": 1.5}, TypeError, "total_timesteps must be an integer"),
        ({"seed": -1}, ValueError, "seed must be a non-negative integer"),
        ({"cost": -0.1}, ValueError, "cost must be >= 0"),
        ({"env": 3}, TypeError, "env must be an env id"),
        ({"algo_kwargs": [1]}, TypeError, "algo_kwargs must be a dict"),
    ],
)
def test_online_bad_arguments(kwargs, err, match):
    with pytest.raises(err, match=match):
        OnlineDeferral(**kwargs)


def test_online_without_sb3_names_the_extra(policies, monkeypatch):
    monkeypatch.setitem(sys.modules, "stable_baselines3", None)  # makes the import fail
    with pytest.raises(ImportError, match=r"pip install 'sltd\[sb3\]'"):
        OnlineDeferral(total_timesteps=10).fit(None, *policies)
