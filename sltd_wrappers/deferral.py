"""Action-space wrappers that add a "defer to the expert" action (the paper's ⊥)."""

from __future__ import annotations

from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sltd_envs.core.policies import Policy
from sltd_envs.core.sampling import categorical_one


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
        expert_policy: Object with ``action_probs(obs, t)``, or ``None`` (the default)
            to use ``env.unwrapped.expert_policy``. Passing ``None`` keeps the env spec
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
        if not callable(getattr(expert_policy, "action_probs", None)):
            raise TypeError("expert_policy must have an action_probs(obs, t) method")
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
        return self._start + categorical_one(p, self.np_random.random())

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        """Execute ``action``, or the expert's draw when ``action`` is the deferral action."""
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
