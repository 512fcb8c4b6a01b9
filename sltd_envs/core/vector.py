"""One base for the native vector envs: the argument, action and reset-option checks they share.

Each family's ``VectorEnv`` steps all its sub-envs in one numpy batch; what is not
physics (validating ``num_envs`` and the horizon, refusing bad or float actions,
``reset(options=...)`` with ``replicas``, Gymnasium's ``_key`` info masks) lives here,
so one mistake gives one message in every env.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from sltd_envs.core.checks import check_count


class BatchVectorEnv(VectorEnv):
    """A ``VectorEnv`` whose sub-envs are rows of numpy arrays (the base of every native vector env).

    Subclasses call :meth:`_init_batch` and :meth:`_set_spaces` in ``__init__``,
    :meth:`_check_actions` first in ``step`` and, when they take reset options,
    :meth:`_reset_options` in ``reset``.
    """

    reset_options: tuple[str, ...] = ()  #: what ``reset(options=...)`` accepts

    def _init_batch(
        self,
        num_envs: int,
        max_episode_steps: int,
        horizon: int,
        render_mode: str | None,
        autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
    ) -> None:
        """Check and set ``num_envs``, ``max_episode_steps`` (in [1, horizon]), ``render_mode`` and the autoreset mode.

        Raises:
            ValueError: for a bad count, horizon, render mode (only None) or autoreset mode
                (NEXT_STEP or SAME_STEP).
        """
        self.num_envs = check_count(num_envs, "num_envs")
        if int(max_episode_steps) != max_episode_steps or not 1 <= max_episode_steps <= horizon:
            raise ValueError(f"max_episode_steps must be an integer in [1, {horizon}], got {max_episode_steps!r}")
        if render_mode is not None:
            raise ValueError(f"render_mode must be None for the vector env, got {render_mode!r}")
        mode = AutoresetMode(autoreset_mode)
        if mode not in (AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP):
            raise ValueError(f"autoreset_mode must be NEXT_STEP or SAME_STEP, got {mode}")
        self.max_episode_steps = int(max_episode_steps)
        self.horizon = horizon
        self.render_mode = None
        self.autoreset_mode = mode
        self.metadata = {**self.metadata, "autoreset_mode": mode}

    def _set_spaces(self, observation_space: spaces.Space, action_space: spaces.Space) -> None:
        """Set the single-env spaces and their batched versions."""
        self.single_observation_space = observation_space
        self.single_action_space = action_space
        self.observation_space = batch_space(observation_space, self.num_envs)
        self.action_space = batch_space(action_space, self.num_envs)

    def _check_actions(self, actions: Any) -> np.ndarray:
        """The (num_envs,) integer actions as int64; floats are refused even when whole.

        Raises:
            ValueError: for a wrong shape, an action outside the space or a non-integer dtype.
        """
        actions = np.asarray(actions)
        if actions.shape != (self.num_envs,) or not self.action_space.contains(actions.astype(np.int64, copy=False)):
            raise ValueError(f"actions {actions!r} are not in {self.action_space}")
        if actions.dtype.kind not in "iu":
            raise ValueError(f"actions must be integers, got dtype {actions.dtype} (not in {self.action_space})")
        return actions.astype(np.int64, copy=False)

    def _reset_options(self, options: dict[str, Any] | None) -> tuple[dict[str, Any], int]:
        """The checked ``options`` (a copy) and its ``replicas`` (default 1).

        Raises:
            ValueError: for an option outside :attr:`reset_options`, or ``replicas`` that is
                not a positive integer dividing ``num_envs``.
        """
        options = dict(options or {})
        unknown = set(options) - set(self.reset_options)
        if unknown:
            raise ValueError(f"unknown reset options {sorted(unknown)}; expected some of {list(self.reset_options)}")
        n = self.num_envs
        replicas = options.get("replicas", 1)
        if isinstance(replicas, bool) or not isinstance(replicas, (int, np.integer)) or replicas < 1 or n % replicas:
            raise ValueError(f"options['replicas'] must be a positive integer dividing num_envs={n}, got {replicas!r}")
        return options, int(replicas)

    def _with_masks(self, info: dict[str, Any], mask: np.ndarray | None = None) -> dict[str, Any]:
        """``info`` with Gymnasium's ``_key`` mask beside each key (every sub-env unless ``mask``)."""
        mask = np.ones(self.num_envs, dtype=bool) if mask is None else mask
        info.update({f"_{key}": mask.copy() for key in list(info)})
        return info
