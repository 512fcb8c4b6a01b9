"""Native Gymnasium ``VectorEnv`` of ``sltd/Synthetic-v0``: N copies stepped in one numpy call."""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium.vector import AutoresetMode

from sltd_envs.core.sampling import categorical
from sltd_envs.core.vector import BatchVectorEnv
from sltd_envs.synthetic import model
from sltd_envs.synthetic.env import SyntheticTask
from sltd_envs.synthetic.model import SyntheticParams


class SyntheticVectorEnv(SyntheticTask, BatchVectorEnv):
    """``num_envs`` independent copies of :class:`~sltd_envs.synthetic.env.SyntheticEnv`.

    ``gym.make_vec("sltd/Synthetic-v0", num_envs=N, vectorization_mode="vector_entry_point")``
    returns it. Every sub-env follows the same true model; all draws come from the vector
    env's ``np_random``. Episodes last ``max_episode_steps`` (the horizon, 15) and end by
    truncation; the autoreset mode is Gymnasium's default NEXT_STEP (a finished sub-env
    resets on the next call and ignores that call's action) or SAME_STEP.

    Example:
        >>> import gymnasium as gym, sltd_envs
        >>> envs = gym.make_vec("sltd/Synthetic-v0", num_envs=3, vectorization_mode="vector_entry_point")
        >>> obs, info = envs.reset(seed=0)
        >>> obs.tolist(), info["t"].tolist()
        ([0, 0, 0], [0, 0, 0])
    """

    metadata = {"render_modes": [], "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(
        self,
        num_envs: int = 1,
        max_episode_steps: int = model.HORIZON,
        render_mode: str | None = None,
        params: SyntheticParams | None = None,
        autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
    ) -> None:
        self._init_batch(num_envs, max_episode_steps, render_mode, self._init_task(params), autoreset_mode)
        P, R = self._model.transition_model(self.params)
        self._P = P
        self._R = R
        self._state = np.zeros(self.num_envs, dtype=np.int64)
        self._t = np.zeros(self.num_envs, dtype=np.int64)
        self._needs_reset = np.zeros(self.num_envs, dtype=bool)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Reset every sub-env to state 0 at step 0."""
        super().reset(seed=seed)
        self._state[:] = self._model.START_STATE
        self._t[:] = 0
        self._needs_reset[:] = False
        return self._state.copy(), self._with_masks({"t": self._t.copy()})

    def step(self, actions: np.ndarray):
        """Step every sub-env with its action (ignored for sub-envs being auto-reset)."""
        a = self._check_actions(actions)
        reset_now = self._needs_reset.copy()
        s, t = self._state, np.minimum(self._t, self.horizon - 1)
        rewards = self._R[t, s, a]
        nxt = categorical(self._P[t, s, a], self.np_random.random(self.num_envs), check=False)  # P validated once
        self._state = np.where(reset_now, self._model.START_STATE, nxt)
        self._t = np.where(reset_now, 0, self._t + 1)
        rewards = np.where(reset_now, 0.0, rewards)
        truncated = (~reset_now) & (self._t >= self.max_episode_steps)
        terminated = np.zeros(self.num_envs, dtype=bool)
        info = self._with_masks({"t": self._t.copy()})
        obs = self._state.copy()
        if self.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP and truncated.any():
            info["final_obs"] = np.where(truncated, obs, 0)
            info["_final_obs"] = truncated.copy()
            info["final_info"] = self._with_masks({"t": self._t.copy()}, truncated)
            info["_final_info"] = truncated.copy()
            self._state = np.where(truncated, self._model.START_STATE, self._state)
            self._t = np.where(truncated, 0, self._t)
            obs = self._state.copy()
            info["t"] = self._t.copy()
            self._needs_reset[:] = False
        else:
            self._needs_reset = truncated
        return obs, rewards.astype(np.float64), terminated, truncated, info
