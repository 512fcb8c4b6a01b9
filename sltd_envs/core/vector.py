"""One base for the native vector envs, so that one mistake gives one message in every env.

Each family's ``VectorEnv`` steps all its sub-envs in one numpy batch; what is not the
task (checking ``num_envs``, the horizon, the actions and ``reset(options=...)``,
Gymnasium's ``_key`` info masks) lives here.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from sltd_envs.core.checks import check_count


def check_reset_options(options: dict[str, Any] | None, allowed: Iterable[str]) -> dict[str, Any]:
    """A copy of ``options`` (``{}`` for None); ValueError for a key not in ``allowed``."""
    options, allowed = dict(options or {}), list(allowed)
    unknown = set(options) - set(allowed)
    if unknown:
        raise ValueError(f"unknown reset options {sorted(unknown)}; expected some of {allowed}")
    return options


class BatchVectorEnv(VectorEnv):
    """A ``VectorEnv`` whose sub-envs are rows of numpy arrays (the base of every native vector env).

    Subclasses set ``horizon`` and call :meth:`_init_batch` in ``__init__``,
    :meth:`_check_actions` first in ``step`` and, when they take reset options,
    :meth:`_reset_options` in ``reset``.
    """

    reset_options: tuple[str, ...] = ()  #: what ``reset(options=...)`` accepts
    horizon: int  #: the longest episode, in steps

    def _init_batch(
        self,
        num_envs: int,
        max_episode_steps: int,
        render_mode: str | None,
        single_spaces: tuple[spaces.Space, spaces.Space],
        autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
    ) -> None:
        """Check and set the counts, modes and (observation, action) spaces of the batch.

        Raises:
            ValueError: for a bad ``num_envs``, ``max_episode_steps`` outside
                ``[1, horizon]``, a ``render_mode`` (only None) or an autoreset mode other
                than NEXT_STEP and SAME_STEP.
        """
        self.num_envs = check_count(num_envs, "num_envs")
        if int(max_episode_steps) != max_episode_steps or not 1 <= max_episode_steps <= self.horizon:
            raise ValueError(f"max_episode_steps must be an integer in [1, {self.horizon}], got {max_episode_steps!r}")
        if render_mode is not None:
            raise ValueError(f"render_mode must be None for the vector env, got {render_mode!r}")
        mode = AutoresetMode(autoreset_mode)
        if mode not in (AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP):
            raise ValueError(f"autoreset_mode must be NEXT_STEP or SAME_STEP, got {mode}")
        self.max_episode_steps = int(max_episode_steps)
        self.render_mode = None
        self.autoreset_mode = mode
        self.metadata = {**self.metadata, "autoreset_mode": mode}
        self.single_observation_space, self.single_action_space = single_spaces
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)

    def _check_actions(self, actions: Any) -> np.ndarray:
        """The (num_envs,) actions as int64; ValueError for a wrong shape, value or dtype (floats too)."""
        actions = np.asarray(actions)
        if actions.shape != (self.num_envs,) or not self.action_space.contains(actions.astype(np.int64, copy=False)):
            raise ValueError(f"actions {actions!r} are not in {self.action_space}")
        if actions.dtype.kind not in "iu":
            raise ValueError(f"actions must be integers, got dtype {actions.dtype} (not in {self.action_space})")
        return actions.astype(np.int64, copy=False)

    def _reset_options(self, options: dict[str, Any] | None) -> tuple[dict[str, Any], int]:
        """The checked ``options`` and their ``replicas`` (default 1), which must divide ``num_envs``."""
        options = check_reset_options(options, self.reset_options)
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
