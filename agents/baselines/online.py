"""Online, model-free deferral: a stable-baselines3 agent on :class:`~sltd_wrappers.DeferralWrapper`.

The agent interacts with the env instead of learning from batch data. Its actions are
{0: follow the target, 1: defer} (:class:`TargetOrDeferWrapper`, over
``DeferralWrapper``, which executes the expert's draw on a deferral and charges the
cost ``c`` in the reward the agent sees), and it observes a one-hot encoding of
(state, step), so an ordinary Markov policy over that observation *is* a time-indexed
deferral rule ``g(s, t)``. After training, the model is queried on every (s, t) and
exported as a :class:`~agents.DeferralPolicy`, so it is evaluated like every other
agent (with cost-free values).

stable-baselines3 is an optional extra (``pip install 'sltd[sb3]'``); it is imported
only when an :class:`OnlineDeferral` is fitted.
"""

from __future__ import annotations

from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from agents.baselines._common import check_cost, prepare
from agents.data import EpisodeDataset
from agents.deferral import DeferralPolicy
from agents.sltd.agent import _count, policy_table
from sltd_envs.core.sampling import categorical_one
from sltd_wrappers import DeferralWrapper

#: stable-baselines3 algorithms OnlineDeferral can train.
ALGOS = ("DQN", "PPO")
FOLLOW, DEFER = 0, 1

#: Defaults tuned for short-horizon tabular envs: undiscounted (gamma = 1, the objective
#: the evaluation measures; the horizon is finite and part of the observation), small
#: networks, and target updates / rollouts short enough for budgets of ~10^4 steps.
DEFAULT_KWARGS: dict[str, dict[str, Any]] = {
    "DQN": {
        "learning_rate": 1e-3,
        "buffer_size": 50_000,
        "learning_starts": 500,
        "batch_size": 64,
        "gamma": 1.0,
        "train_freq": 4,
        "target_update_interval": 500,
        "exploration_fraction": 0.3,
        "exploration_final_eps": 0.02,
        "policy_kwargs": {"net_arch": [64]},
    },
    "PPO": {
        "learning_rate": 1e-3,
        "n_steps": 512,
        "batch_size": 64,
        "gamma": 1.0,
        "gae_lambda": 0.95,
        "ent_coef": 0.01,
        "policy_kwargs": {"net_arch": [64]},
    },
}


class TargetOrDeferWrapper(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Actions {0: follow the target, 1: defer}; observations one-hot in (state, step).

    Wraps ``DeferralWrapper(env, expert_policy, cost)``: action 1 is its deferral action
    ⊥ (the expert's draw is executed and the agent sees ``raw_reward - cost``); action 0
    draws the target's action from ``target_policy.action_probs(obs, t)`` with the env's
    own seeded generator, so ``reset(seed=...)`` fixes every draw.

    The observation is the indicator of ``t * S + s`` in ``Box(0, 1, (T * S,))``
    (gymnasium's ``TimeAwareObservation`` appends ``t`` as a number instead, which a
    small network would have to learn to split into steps). Because the step is part of
    the observation, reaching the horizon is a true terminal state, so the wrapper
    reports the time-limit truncation at ``t = T`` as a *termination*: value-based
    learners then do not bootstrap past the end of the episode. ``info`` keeps
    ``DeferralWrapper``'s keys (``deferred``, ``executed_action``, ``raw_reward``).

    Args:
        env: Env with Discrete observations and actions, and ``info["t"]``.
        target_policy, expert_policy: Policies with ``action_probs(obs, t)``; ``None``
            uses ``env.unwrapped.target_policy`` / ``expert_policy``.
        cost: Deferral cost, charged in the reward the agent sees.
        horizon: T; ``None`` reads ``env.unwrapped.horizon``.

    Raises:
        TypeError: for non-Discrete observations or missing policies.
        ValueError: for a bad cost or horizon.

    Example:
        >>> import gymnasium as gym, sltd_envs
        >>> env = TargetOrDeferWrapper(gym.make("sltd/Synthetic-v0"), cost=0.1)
        >>> env.action_space, env.observation_space.shape
        (Discrete(2), (120,))
    """

    def __init__(
        self,
        env: gym.Env,
        target_policy: Any = None,
        expert_policy: Any = None,
        cost: float = 0.0,
        horizon: int | None = None,
    ) -> None:
        gym.utils.RecordConstructorArgs.__init__(
            self, target_policy=target_policy, expert_policy=expert_policy, cost=cost, horizon=horizon
        )
        if not isinstance(env.observation_space, spaces.Discrete):
            raise TypeError(
                f"TargetOrDeferWrapper needs Discrete observations, got {type(env.observation_space).__name__}"
            )
        inner = DeferralWrapper(env, expert_policy, cost)
        gym.Wrapper.__init__(self, inner)
        if target_policy is None:
            target_policy = getattr(env.unwrapped, "target_policy", None)
        if not callable(getattr(target_policy, "action_probs", None)):
            raise TypeError("target_policy must have an action_probs(obs, t) method (or pass an env that has one)")
        self.target_policy = target_policy
        horizon = getattr(env.unwrapped, "horizon", None) if horizon is None else horizon
        if horizon is None:
            raise ValueError("horizon is unknown: pass horizon= or use an env whose unwrapped has .horizon")
        self.horizon = _count(horizon, "horizon")
        self.n_states = int(env.observation_space.n)
        self._s0 = int(env.observation_space.start)
        self._a0 = int(env.action_space.start)
        self.action_space = spaces.Discrete(2)
        self.observation_space = spaces.Box(0.0, 1.0, shape=(self.horizon * self.n_states,), dtype=np.float32)
        self._obs: Any = None
        self._t = 0

    def encode(self, obs: Any, t: int) -> np.ndarray:
        """The one-hot observation of state ``obs`` at step ``t`` (``t`` clipped to T - 1)."""
        x = np.zeros(self.horizon * self.n_states, dtype=np.float32)
        x[min(int(t), self.horizon - 1) * self.n_states + int(obs) - self._s0] = 1.0
        return x

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        """Reset and return the encoded first observation."""
        obs, info = self.env.reset(seed=seed, options=options)
        self._obs, self._t = obs, int(info.get("t", 0))
        return self.encode(obs, self._t), info

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        """Follow the target (0) or defer (1)."""
        if not self.action_space.contains(action):
            raise ValueError(f"action {action!r} is not in {self.action_space}")
        if int(action) == DEFER:
            executed = self.env.defer_action
        else:
            p = np.asarray(self.target_policy.action_probs(self._obs, self._t), dtype=np.float64)
            executed = self._a0 + categorical_one(p, self.np_random.random())
        obs, reward, terminated, truncated, info = self.env.step(executed)
        self._obs = obs
        self._t = int(info["t"]) if "t" in info else self._t + 1
        if truncated and self._t >= self.horizon:
            terminated, truncated = True, False
        return self.encode(obs, self._t), reward, terminated, truncated, info


def _import_algo(algo: str) -> Any:
    try:
        import stable_baselines3
    except ImportError as err:  # optional extra
        raise ImportError("OnlineDeferral needs stable-baselines3: pip install 'sltd[sb3]'") from err
    return getattr(stable_baselines3, algo)


class OnlineDeferral:
    """Model-free online deferral: train a stable-baselines3 model, export it as g(s, t).

    Unlike the other agents it learns from interaction with ``env`` (through
    :class:`TargetOrDeferWrapper`), not from the batch data; ``fit`` keeps the common
    signature so it slots into the same sweeps, and uses the dataset only to check sizes.

    Args:
        env: A registered env id or an env with Discrete observations (the agent trains
            on its own instance made from the id, or on the env given).
        cost: Deferral cost c >= 0 charged in the training reward.
        algo: ``"DQN"`` or ``"PPO"``.
        total_timesteps: Environment steps of training.
        seed: Seed of the model, its exploration and the env (SB3 seeds the env on its
            first reset); same seed, same policy (on CPU).
        algo_kwargs: Keyword arguments for the SB3 algorithm, merged over
            :data:`DEFAULT_KWARGS`.

    Attributes:
        model: The trained SB3 model, after :meth:`fit`.

    Example:
        >>> from agents import OnlineDeferral
        >>> agent = OnlineDeferral("sltd/Synthetic-v0", cost=0.05, total_timesteps=2000, seed=0)
        >>> import gymnasium as gym, sltd_envs
        >>> u = gym.make("sltd/Synthetic-v0").unwrapped
        >>> agent.fit(None, u.target_policy, u.expert_policy).probabilities.shape
        (15, 8)
    """

    def __init__(
        self,
        env: str | gym.Env = "sltd/Synthetic-v0",
        cost: float = 0.0,
        algo: str = "DQN",
        total_timesteps: int = 20_000,
        seed: int = 0,
        *,
        algo_kwargs: dict[str, Any] | None = None,
    ) -> None:
        if not isinstance(env, (str, gym.Env)):
            raise TypeError(f"env must be an env id or a gymnasium.Env, got {type(env).__name__}")
        self.env = env
        self.cost = check_cost(cost)
        if algo not in ALGOS:
            raise ValueError(f"algo must be one of {ALGOS}, got {algo!r}")
        self.algo = algo
        self.total_timesteps = _count(total_timesteps, "total_timesteps")
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
        self.seed = int(seed)
        if algo_kwargs is not None and not isinstance(algo_kwargs, dict):
            raise TypeError(f"algo_kwargs must be a dict, got {type(algo_kwargs).__name__}")
        self.algo_kwargs = dict(algo_kwargs or {})
        self.model: Any = None

    @property
    def name(self) -> str:
        """Display name, e.g. ``"Online-DQN"``."""
        return f"Online-{self.algo}"

    def fit(self, dataset: EpisodeDataset | None, target_policy: Any, expert_policy: Any) -> DeferralPolicy:
        """Train online and export the deferral rule.

        Args:
            dataset: Ignored for learning; when given, checked against the policies'
                sizes like the offline agents do. ``None`` is accepted.
            target_policy, expert_policy: Tabular policies (``.table`` of shape (T, S, A))
                of the env.

        Returns:
            A :class:`~agents.DeferralPolicy`: for DQN ``probabilities`` are
            ``sigmoid(Q_defer - Q_follow)``, for PPO the policy's probability of
            deferring; ``decisions`` are the model's greedy actions.

        Raises:
            ImportError: without stable-baselines3.
            TypeError, ValueError: for a bad dataset, policies or env.
        """
        if dataset is not None:
            target, _ = prepare(dataset, target_policy, expert_policy, self.name)
        else:
            target = policy_table(target_policy, "target_policy")
            if policy_table(expert_policy, "expert_policy").shape != target.shape:
                raise ValueError("target and expert policy tables differ in shape")
        algo_cls = _import_algo(self.algo)
        env = gym.make(self.env) if isinstance(self.env, str) else self.env
        wrapped = TargetOrDeferWrapper(env, target_policy, expert_policy, cost=self.cost, horizon=target.shape[0])
        if (wrapped.horizon, wrapped.n_states) != target.shape[:2]:
            raise ValueError(f"the env has {wrapped.n_states} states but the policies' table has shape {target.shape}")
        kwargs = {**DEFAULT_KWARGS[self.algo], **self.algo_kwargs}
        self.model = algo_cls("MlpPolicy", wrapped, seed=self.seed, device="cpu", verbose=0, **kwargs)
        self.model.learn(total_timesteps=self.total_timesteps)
        return self._export(wrapped)

    def _export(self, wrapped: TargetOrDeferWrapper) -> DeferralPolicy:
        import torch  # stable-baselines3 depends on it

        T, S = wrapped.horizon, wrapped.n_states
        obs = np.eye(T * S, dtype=np.float32)  # row t * S + s is (s, t)
        with torch.no_grad():
            x = self.model.policy.obs_to_tensor(obs)[0]
            if self.algo == "DQN":
                q = self.model.q_net(x).cpu().numpy().astype(np.float64)
                margin = q[:, DEFER] - q[:, FOLLOW]
                score = 0.5 * (1 + np.tanh(margin / 2))
                arrays = {"q_follow": q[:, FOLLOW].reshape(T, S), "q_defer": q[:, DEFER].reshape(T, S)}
            else:
                probs = self.model.policy.get_distribution(x).distribution.probs.cpu().numpy().astype(np.float64)
                margin = probs[:, DEFER] - probs[:, FOLLOW]
                score = probs[:, DEFER]
                arrays = {}
        return DeferralPolicy(
            np.clip(score, 0.0, 1.0).reshape(T, S),
            (margin > 0).reshape(T, S),  # the greedy action; ties follow the target
            threshold=0.5,
            method=self.name,
            params={"cost": self.cost, "algo": self.algo, "total_timesteps": self.total_timesteps, "seed": self.seed},
            arrays=arrays,
        )

    def __repr__(self) -> str:
        return (
            f"OnlineDeferral(env={self.env!r}, cost={self.cost}, algo={self.algo!r}, "
            f"total_timesteps={self.total_timesteps}, seed={self.seed})"
        )
