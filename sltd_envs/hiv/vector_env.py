"""Native Gymnasium ``VectorEnv`` of the HIV envs: all patients in one batched integration.

``gym.make_vec("sltd/HIV-CaseI-v0", num_envs=N, vectorization_mode="vector_entry_point")``
returns :class:`HIVVectorEnv`. Sub-env ``i`` is the MDP of
:class:`~sltd_envs.hiv.env.HIVEnv` (same spaces, reward and info keys); one
:class:`~sltd_envs.hiv.cohort.Cohort` advances all of them with the batched Rosenbrock
integrator. Sub-env ``i`` of a vector env reset with ``seed`` draws its patients from
``np.random.default_rng(seed + i)``, exactly as a single env reset with ``seed + i``
(the adaptive step of each patient depends only on that patient).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium.vector import AutoresetMode

from sltd_envs.core.vector import BatchVectorEnv
from sltd_envs.hiv.cases import HORIZON, VISIT_DAYS
from sltd_envs.hiv.cohort import Cohort
from sltd_envs.hiv.env import HIVTask


class HIVVectorEnv(HIVTask, BatchVectorEnv):
    """``num_envs`` HIV patients stepped together (see ``HIVEnv`` for the MDP).

    Args:
        num_envs: Number of sub-envs (patients).
        max_episode_steps: Truncation horizon, at most 28 (``make_vec`` passes 28).
        render_mode: Only ``None``; render single envs instead.
        case, observation, mutation, roles, logging: As for ``HIVEnv``.

    Autoreset follows Gymnasium's default ``AutoresetMode.NEXT_STEP``: a finished sub-env
    resets on the next call, ignoring that call's action (its reward is 0).

    Example:
        >>> import gymnasium as gym, sltd_envs
        >>> envs = gym.make_vec("sltd/HIV-CaseI-v0", num_envs=3, vectorization_mode="vector_entry_point")
        >>> obs, info = envs.reset(seed=0)
        >>> obs.shape, info["t"].tolist()
        ((3, 4), [0, 0, 0])
    """

    metadata = {"render_modes": [], "render_fps": 1, "autoreset_mode": AutoresetMode.NEXT_STEP}
    reset_options = ("replicas",)  #: what ``reset(options=...)`` accepts

    def __init__(
        self,
        num_envs: int = 1,
        max_episode_steps: int = HORIZON,
        render_mode: str | None = None,
        case: str = "I",
        observation: str = "box",
        mutation: bool = True,
        roles: str = "paper",
        logging: str | None = None,
    ) -> None:
        spaces_ = self._init_task(case, observation, mutation, roles, logging)
        self._init_batch(num_envs, max_episode_steps, render_mode, spaces_)
        self._cohort = Cohort(self.case, self.num_envs, mutation=self.mutation)
        self._rngs: list[np.random.Generator] = []
        self._t = np.zeros(self.num_envs, dtype=np.int64)
        self._prev_done = np.zeros(self.num_envs, dtype=bool)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset every sub-env; ``seed`` seeds sub-env ``i`` with ``seed + i``.

        ``options={"replicas": r}`` (r dividing ``num_envs``) repeats the patients of the
        first ``num_envs / r`` sub-envs block-wise: sub-env ``i`` is seeded like sub-env
        ``i mod (num_envs / r)``, so with a seed, block ``j`` holds exactly the patients of a
        lone reset of ``num_envs / r`` sub-envs (common random numbers for comparing
        policies; :func:`agents.evaluate_many` uses it).
        """
        super().reset(seed=seed)
        _, replicas = self._reset_options(options)
        n = self.num_envs
        m = n // replicas
        if seed is not None:
            self._rngs = [np.random.default_rng(int(seed) + i % m) for i in range(n)]
        elif not self._rngs or replicas > 1:
            # Unseeded: independent streams from the vector env's own generator.
            seeds = np.tile(self.np_random.integers(0, 2**63 - 1, size=m), replicas)
            self._rngs = [np.random.default_rng(int(s)) for s in seeds]
        idx = np.arange(self.num_envs)
        self._cohort.reset_patients(idx, self._rngs)
        self._t[:] = 0
        self._prev_done[:] = False
        return self._obs(), self._info()

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """Give every sub-env its regimen for one 180-day visit interval."""
        if not self._rngs:
            raise RuntimeError("call reset() before step()")
        actions = self._check_actions(actions)
        restart = self._prev_done.copy()
        active = np.flatnonzero(~restart)
        rewards = np.zeros(self.num_envs)
        if active.size:
            rewards[active] = self._cohort.step(active, actions[active])
            self._t[active] += 1
        if restart.any():
            ridx = np.flatnonzero(restart)
            self._cohort.reset_patients(ridx, [self._rngs[i] for i in ridx])
            self._t[ridx] = 0
        terminated = np.zeros(self.num_envs, dtype=bool)
        truncated = ~restart & (self._t >= self.max_episode_steps)
        self._prev_done = truncated.copy()
        return self._obs(), rewards, terminated, truncated, self._info()

    # --- helpers -----------------------------------------------------------------
    def _obs(self) -> np.ndarray:
        box = self._cohort.observe()
        return box if self.observation == "box" else self.discretizer.transform(box)

    def _info(self) -> dict[str, Any]:
        m = self._cohort.measurements()
        info = {
            "t": self._t.copy(),
            "day": self._t * VISIT_DAYS,
            "viral_load": m["viral_load"],
            "cd4": m["cd4"],
            "resistant_fraction": m["resistant_fraction"],
            "subtype": self._cohort.subtype.copy(),
        }
        return self._with_masks(info)
