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
    with pytest.raises(ValueError, match=r"cost must be finite and >= 0, got -1\.0"):
        DeferralWrapper(base, cost=-1.0)
    with pytest.raises(ValueError, match="cost must be finite and >= 0, got nan"):
        DeferralWrapper(base, cost=float("nan"))
    with pytest.raises(TypeError, match="cost must be a real number, got str"):
        DeferralWrapper(base, cost="1")
    with pytest.raises(TypeError, match=r"expert_policy must be a tabular policy .*; got object"):
        DeferralWrapper(base, expert_policy=object())
    env = DeferralWrapper(base)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="not in"):
        env.step(3)


def _wrapped_policy_table(actions: np.ndarray, expert: np.ndarray) -> np.ndarray:
    """The base env's (T, S, A) policy of a wrapped-env rule ``actions[t, s]`` (the last action defers)."""
    A = expert.shape[-1]
    table = np.where((actions == A)[..., None], expert, 0.0)
    t, s = np.nonzero(actions < A)
    table[t, s, actions[t, s]] = 1.0
    return table


def test_sb3_learns_on_wrapped_env():
    """A real PPO agent trains on the wrapped env and beats the uniform policy, in exact values.

    The wrapped env observes the state only, so the trained greedy policy is a stationary
    rule a(s) over {a0, a1, defer}: its exact value on the true model is computed here, and
    the Monte-Carlo returns of SB3's own evaluation agree with it within 3 s.e.
    """
    sb3 = pytest.importorskip("stable_baselines3")
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.monitor import Monitor

    from sltd_envs.core.tabular import policy_q_values

    def make():
        return DeferralWrapper(gym.make("sltd/Synthetic-v0"), cost=0.0)

    torch = pytest.importorskip("torch")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # a tiny network: more threads only contend on a shared machine
    try:
        model = sb3.PPO("MlpPolicy", make(), n_steps=256, batch_size=64, seed=0, device="cpu", verbose=0)
        model.learn(total_timesteps=6000)
    finally:
        torch.set_num_threads(threads)
    eval_env = Monitor(make())
    eval_env.reset(seed=99)
    returns, _ = evaluate_policy(model, eval_env, n_eval_episodes=200, deterministic=True, return_episode_rewards=True)

    u = make().unwrapped
    P, R = u.transition_model()
    expert = u.expert_policy.table
    greedy, _ = model.predict(np.arange(8), deterministic=True)
    trained = policy_q_values(P, R, _wrapped_policy_table(np.tile(greedy, (15, 1)), expert))[1][0, 0]
    uniform = policy_q_values(P, R, (2 * np.full_like(expert, 0.5) + expert) / 3)[1][0, 0]
    se = np.std(returns, ddof=1) / np.sqrt(len(returns))
    assert abs(np.mean(returns) - trained) < 3 * se  # SB3's view of the wrapped env is the true model's
    # Measured (seed 0): the greedy rule plays a0 everywhere, worth 12.78 against -1.26 for the
    # uniform rule (the target is worth -1.79, the expert 5.50); Monte-Carlo 12.57 +- 0.64 (1 s.e.).
    assert trained > uniform + 3.0
