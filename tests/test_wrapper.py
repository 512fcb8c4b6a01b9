"""DeferralWrapper semantics, checkers and a real stable-baselines3 client."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from gymnasium.utils.env_checker import check_env

from sltd_envs.core.policies import TabularPolicy
from sltd_wrappers import DeferralWrapper
from tests.conftest import ENV_IDS


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_action_space_and_checkers(env_id):
    base = gym.make(env_id)
    env = DeferralWrapper(base, cost=0.5)
    assert env.action_space == spaces.Discrete(base.action_space.n + 1, start=base.action_space.start)
    assert env.defer_action == base.action_space.start + base.action_space.n
    check_env(env, skip_render_check=True)
    sb3_checker = pytest.importorskip("stable_baselines3.common.env_checker")
    sb3_checker.check_env(DeferralWrapper(gym.make(env_id), cost=0.5))
    # The spec records every constructor argument, so the env can be remade from it.
    remade = env.spec.make()
    assert isinstance(remade, DeferralWrapper) and remade.cost == 0.5


def test_defer_executes_expert_and_charges_cost():
    # An expert that always plays a1 and a target-free env: every deferral must execute a1.
    base = gym.make("sltd/Synthetic-v0")
    always_a1 = TabularPolicy(np.tile([0.0, 1.0], (15, 8, 1)), name="a1")
    env = DeferralWrapper(base, expert_policy=always_a1, cost=0.25)
    env.reset(seed=0)
    for _ in range(5):
        _, reward, _, _, info = env.step(env.defer_action)
        assert info["deferred"] is True
        assert info["executed_action"] == 1
        assert reward == pytest.approx(info["raw_reward"] - 0.25)
    _, reward, _, _, info = env.step(0)
    assert info["deferred"] is False and info["executed_action"] == 0
    assert reward == info["raw_reward"]
    assert set(info) >= {"t", "deferred", "executed_action", "raw_reward"}


def test_deferral_draws_follow_expert_probabilities():
    base = gym.make("sltd/Synthetic-v0")
    env = DeferralWrapper(base)  # the env's own expert: P(a1 | s=0, t=0) = 0.175
    p_a1 = base.unwrapped.expert_policy.action_probs(0, 0)[1]
    env.reset(seed=11)
    draws = []
    for _ in range(4000):
        env.reset()
        draws.append(env.step(env.defer_action)[4]["executed_action"])
    k, n = int(np.sum(draws)), len(draws)
    assert abs(k / n - p_a1) < 4 * np.sqrt(p_a1 * (1 - p_a1) / n)


def test_deferral_is_seeded():
    def run(seed):
        env = DeferralWrapper(gym.make("sltd/Synthetic-v0"))
        env.reset(seed=seed)
        return [env.step(env.defer_action)[4]["executed_action"] for _ in range(15)]

    assert run(3) == run(3)
    assert len({tuple(run(s)) for s in range(6)}) > 1


def test_expert_sees_current_step():
    seen = []

    class Recorder:
        n_actions = 2

        def action_probs(self, obs, t):
            seen.append((obs, t))
            return np.array([1.0, 0.0])

    env = DeferralWrapper(gym.make("sltd/Synthetic-v0"), expert_policy=Recorder())
    obs, _ = env.reset(seed=0)
    for _ in range(3):
        expected = (obs, len(seen))
        obs, *_ = env.step(env.defer_action)
        assert seen[-1] == expected


def test_bad_inputs():
    box_env = gym.make("Pendulum-v1")
    with pytest.raises(TypeError, match="Discrete action space"):
        DeferralWrapper(box_env, expert_policy=TabularPolicy(np.full((1, 1, 1), 1.0)))
    base = gym.make("sltd/Synthetic-v0")
    with pytest.raises(ValueError, match="cost"):
        DeferralWrapper(base, cost=-1.0)
    with pytest.raises(ValueError, match="cost"):
        DeferralWrapper(base, cost=float("nan"))
    with pytest.raises(TypeError, match="cost"):
        DeferralWrapper(base, cost="1")
    with pytest.raises(TypeError, match="action_probs"):
        DeferralWrapper(base, expert_policy=object())
    env = DeferralWrapper(base)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="not in"):
        env.step(3)


def test_sb3_learns_on_wrapped_env():
    """A real PPO agent trains on the wrapped env and beats the uniform policy."""
    sb3 = pytest.importorskip("stable_baselines3")
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.monitor import Monitor

    def make():
        return DeferralWrapper(gym.make("sltd/Synthetic-v0"), cost=0.0)

    model = sb3.PPO("MlpPolicy", make(), n_steps=256, batch_size=64, seed=0, device="cpu", verbose=0)
    model.learn(total_timesteps=6000)
    eval_env = Monitor(make())
    eval_env.reset(seed=99)
    trained, _ = evaluate_policy(model, eval_env, n_eval_episodes=200, deterministic=True)

    env = make()
    env.reset(seed=5)
    rng = np.random.default_rng(105)
    returns = []
    for _ in range(200):
        env.reset()
        total, done = 0.0, False
        while not done:
            _, r, term, trunc, _ = env.step(int(rng.integers(3)))
            total, done = total + r, term or trunc
        returns.append(total)
    assert trained > np.mean(returns) + 1.0
