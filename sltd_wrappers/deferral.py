"""Action-space wrappers that add a "defer to the expert" action (the paper's ⊥)."""

from __future__ import annotations

from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.error import ResetNeeded

from sltd_envs.core.checks import check_int
from sltd_envs.core.policies import Policy, as_policy, check_policy_horizon, env_horizon
from sltd_envs.core.sampling import categorical_one

#: The actions of :class:`TargetOrDeferWrapper`.
FOLLOW, DEFER = 0, 1


class DeferralWrapper(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Add a deferral action ⊥ that hands the step to an expert policy.

    A ``Discrete(n)`` action space becomes ``Discrete(n + 1)`` (same ``start``); the last
    action, ``start + n``, means *defer*. On a deferral step the wrapper draws the
    executed action from ``expert_policy.action_probs(obs, t)`` with the env's own
    seeded generator (``env.np_random``), so ``reset(seed=...)`` fixes every draw.

    The agent sees ``raw_reward - cost`` on a deferral step and ``raw_reward``
    otherwise; ``info`` always carries ``deferred`` (bool), ``executed_action`` (int)
    and ``raw_reward`` (float), so evaluation can report cost-free values as the paper
    does.

    The step index handed to the expert is ``info["t"]`` when the env provides it
    (every sltd env does), and the wrapper's own step count otherwise.

    Args:
        env: Env with a ``Discrete`` action space.
        expert_policy: Any policy form (:data:`sltd_envs.core.policies.POLICY_FORMS`:
            an (S, A) or (T, S, A) table, a ``TabularPolicy``, a callable, an SB3 model),
            or ``None`` (the default) to use ``env.unwrapped.expert_policy``. A table
            shorter than the env's episodes (``max_episode_steps``) is refused. Passing ``None`` keeps the env spec
            free of callables.
        cost: Non-negative price of one deferral, subtracted from the reward the agent
            sees.

    Raises:
        TypeError: if the action space is not ``Discrete`` or the expert has no
            ``action_probs``.
        ValueError: if ``cost`` is negative or not finite.

    Example:
        >>> import gymnasium as gym, sltd_envs
        >>> from sltd_wrappers import DeferralWrapper
        >>> env = DeferralWrapper(gym.make("sltd/Synthetic-v0"), cost=0.1)
        >>> env.action_space
        Discrete(3)
        >>> obs, info = env.reset(seed=0)
        >>> obs, reward, terminated, truncated, info = env.step(2)  # defer
        >>> info["deferred"], reward == info["raw_reward"] - 0.1
        (True, True)
    """

    def __init__(self, env: gym.Env, expert_policy: Policy | None = None, cost: float = 0.0):
        gym.utils.RecordConstructorArgs.__init__(self, expert_policy=expert_policy, cost=cost)
        gym.Wrapper.__init__(self, env)
        if not isinstance(env.action_space, spaces.Discrete):
            raise TypeError(f"DeferralWrapper needs a Discrete action space, got {type(env.action_space).__name__}")
        if isinstance(cost, bool) or not isinstance(cost, (int, float, np.integer, np.floating)):
            raise TypeError(f"cost must be a real number, got {type(cost).__name__}")
        if not np.isfinite(cost) or cost < 0:
            raise ValueError(f"cost must be finite and >= 0, got {cost}")
        if expert_policy is None:
            expert_policy = getattr(env.unwrapped, "expert_policy", None)
            if expert_policy is None:
                raise TypeError("env.unwrapped has no expert_policy; pass expert_policy=")
        expert_policy = as_policy(
            expert_policy, horizon=env_horizon(env), n_actions=int(env.action_space.n), name="expert_policy"
        )
        if not callable(getattr(expert_policy, "action_probs", None)):
            raise TypeError("expert_policy must have an action_probs(obs, t) method")
        check_policy_horizon(expert_policy, env_horizon(env), "expert_policy")
        self.expert_policy = expert_policy
        self.cost = float(cost)
        self._n = int(env.action_space.n)
        self._start = int(env.action_space.start)
        self.defer_action = self._start + self._n
        self.action_space = spaces.Discrete(self._n + 1, start=self._start)
        self._obs: Any = None
        self._t = 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        """Reset the env and remember the first observation and step for the expert."""
        obs, info = self.env.reset(seed=seed, options=options)
        self._obs, self._t = obs, int(info.get("t", 0))
        return obs, info

    def expert_action(self) -> int:
        """Draw the expert's action for the current observation and step."""
        p = np.asarray(self.expert_policy.action_probs(self._obs, self._t), dtype=np.float64)
        if p.shape != (self._n,):
            raise ValueError(f"expert action_probs must have shape ({self._n},), got {p.shape}")
        return self._start + categorical_one(p, self.np_random.random(), "expert action_probs")

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        """Execute ``action``, or the expert's draw when ``action`` is the deferral action."""
        if self._obs is None:  # the expert would have no observation to act on
            raise ResetNeeded("call reset() before step() on a DeferralWrapper")
        if not self.action_space.contains(action):
            raise ValueError(f"action {action!r} is not in {self.action_space}")
        deferred = int(action) == self.defer_action
        executed = self.expert_action() if deferred else int(action)
        obs, raw_reward, terminated, truncated, info = self.env.step(executed)
        self._obs = obs
        self._t = int(info["t"]) if "t" in info else self._t + 1
        info = dict(info)
        info.update(deferred=deferred, executed_action=executed, raw_reward=float(raw_reward))
        reward = float(raw_reward) - self.cost if deferred else float(raw_reward)
        return obs, reward, terminated, truncated, info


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
        target_policy, expert_policy: Any policy form, as for :class:`DeferralWrapper`;
            ``None`` uses ``env.unwrapped.target_policy`` / ``expert_policy``.
        cost: Deferral cost, charged in the reward the agent sees.
        horizon: T; ``None`` reads ``env.unwrapped.horizon``, else the spec's ``max_episode_steps``.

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
        horizon = env_horizon(env) if horizon is None else horizon
        if horizon is None:
            raise ValueError("horizon is unknown: pass horizon= or use an env with .horizon or max_episode_steps")
        self.horizon = check_int(horizon, "horizon")
        if target_policy is None:
            target_policy = getattr(env.unwrapped, "target_policy", None)
        if target_policy is not None:
            target_policy = as_policy(
                target_policy, horizon=self.horizon, n_actions=int(env.action_space.n), name="target_policy"
            )
        if not callable(getattr(target_policy, "action_probs", None)):
            raise TypeError("target_policy must have an action_probs(obs, t) method (or pass an env that has one)")
        check_policy_horizon(target_policy, self.horizon, "target_policy")
        self.target_policy = target_policy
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
