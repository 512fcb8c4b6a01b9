"""Native Gymnasium ``VectorEnv`` of ``sltd/DiabetesDrift-v0``: all patients in one numpy batch.

``gym.make_vec("sltd/DiabetesDrift-v0", num_envs=N, vectorization_mode="vector_entry_point")``
returns :class:`DiabetesDriftVectorEnv`. Sub-env ``i`` is the MDP of
:class:`~sltd_envs.glucose.env.DiabetesDriftEnv` (same spaces, reward, termination and
info keys); one :class:`~sltd_envs.glucose.simulator.BatchSimulator` steps all of them,
drawing every random number from the vector env's ``np_random``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from gymnasium.vector import AutoresetMode

from sltd_envs.core.checks import check_bool_array
from sltd_envs.core.vector import BatchVectorEnv
from sltd_envs.glucose import task
from sltd_envs.glucose.env import DEFAULT_SPEED, RESET_OPTIONS, DiabetesTask, check_speed, pair_from_option
from sltd_envs.glucose.params import ADOLESCENTS
from sltd_envs.glucose.simulator import BatchSimulator, patient_indices

_INFO_KEYS = ("t", "cgm", "bg", "risk", "drift_weight", "insulin", "cho", "patient_a", "patient_b")


class DiabetesDriftVectorEnv(DiabetesTask, BatchVectorEnv):
    """``num_envs`` drifting patients stepped together (see ``DiabetesDriftEnv`` for the MDP).

    Args:
        num_envs: Number of sub-envs (patients).
        max_episode_steps: Truncation horizon, at most 96 (``make_vec`` passes the
            registered 96).
        render_mode: Only ``None``; render single envs instead.
        speed, reward, patients, drift, original_patient: As for ``DiabetesDriftEnv``
            (``make_vec`` passes the registered ``original_patient="adolescent#001"``).
        autoreset_mode: ``AutoresetMode.NEXT_STEP`` (Gymnasium's default: a finished
            sub-env resets on the next call, ignoring that call's action) or
            ``AutoresetMode.SAME_STEP`` (it resets at once; ``info["final_obs"]`` and
            ``info["final_info"]`` hold the last observation and info).

    ``reset(options=...)`` takes ``patients`` as one pair for all sub-envs or an (N, 2)
    array of names, ``speed`` and ``drift`` as scalars or (N,) arrays, and ``replicas``
    (an integer r dividing N, default 1): the patient pairs, meals and sensor noise are
    drawn for N / r sub-envs and repeated block-wise, so sub-envs ``i`` and
    ``i + j·N/r`` live the same day (common random numbers for comparing r policies on
    the same patients; :func:`agents.evaluate_many` uses it). With a seed, block 0 is
    exactly the day of a reset of N / r sub-envs with that seed. Only this reset is
    replicated; sub-envs that autoreset later draw independent days.

    Example:
        >>> import gymnasium as gym, sltd_envs
        >>> envs = gym.make_vec("sltd/DiabetesDrift-v0", num_envs=4, vectorization_mode="vector_entry_point")
        >>> obs, info = envs.reset(seed=0)
        >>> obs.shape, info["cgm"].shape
        ((4,), (4,))
    """

    metadata = {"render_modes": [], "render_fps": 4, "autoreset_mode": AutoresetMode.NEXT_STEP}
    reset_options = (*RESET_OPTIONS, "replicas")  #: the single env's reset options, plus ``replicas``

    def __init__(
        self,
        num_envs: int = 1,
        max_episode_steps: int = task.HORIZON,
        render_mode: str | None = None,
        speed: float = DEFAULT_SPEED,
        reward: str = "risk_diff",
        patients: Sequence[str] = ADOLESCENTS,
        drift: bool = True,
        original_patient: str | None = None,
        autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
    ) -> None:
        single_spaces = self._init_task(speed, reward, patients, drift, original_patient)
        self._init_batch(num_envs, max_episode_steps, render_mode, single_spaces, autoreset_mode)
        self._sim = BatchSimulator(self.num_envs)
        n = self.num_envs
        self._t = np.zeros(n, dtype=np.int64)
        self._cgm = np.zeros(n)
        self._prev_done = np.zeros(n, dtype=bool)
        self._episode_speed = np.full(n, self.speed)
        self._episode_drift = np.full(n, self.drift)
        self._reset_called = False

    # --- Gymnasium API -------------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset every sub-env (a seeded reset fixes all of them)."""
        super().reset(seed=seed)
        options, replicas = self._reset_options(options)
        n = self.num_envs
        speed = np.broadcast_to(np.asarray(options.get("speed", self.speed), dtype=object), (n,))
        self._episode_speed = np.array([check_speed(s) for s in speed])
        self._episode_drift = check_bool_array(options.get("drift", self.drift), "options['drift']", n)
        if "patients" in options:
            value = options["patients"]
            arr = np.asarray(value, dtype=object)
            pairs_in = [value] * n if arr.ndim <= 1 else list(arr)
            if len(pairs_in) != n:
                raise ValueError(f"options['patients'] must be one pair or {n} pairs, got {len(pairs_in)}")
            rows = patient_indices([pair_from_option(tuple(p) if not isinstance(p, str) else p) for p in pairs_in])
        else:
            rows = None
        self._reset_rows(np.ones(n, dtype=bool), rows, replicas=replicas)
        self._prev_done[:] = False
        self._reset_called = True
        return self._obs(), self._info(np.zeros(n), np.zeros(n), self._sim.bg.copy())

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """Step every sub-env by 15 simulated minutes (see the class docstring for autoreset)."""
        if not self._reset_called:
            raise RuntimeError("call reset() before step()")
        actions = self._check_actions(actions)
        n = self.num_envs
        restart = self._prev_done.copy() if self.autoreset_mode is AutoresetMode.NEXT_STEP else np.zeros(n, bool)
        active = ~restart
        bolus, basal = task.action_doses(actions)
        trace = self._sim.advance(bolus, basal, task.STEP_MINUTES, active=active)
        cgm, bg = trace.cgm.mean(axis=0), trace.bg.mean(axis=0)
        terminated = active & task.severe(bg)
        rewards = np.where(active, task.step_reward(self.reward_kind, self._cgm, cgm, self._t, terminated), 0.0)
        self._cgm = np.where(active, cgm, self._cgm)
        self._t = np.where(active, self._t + 1, self._t)
        truncated = active & ~terminated & (self._t >= self.max_episode_steps)
        insulin, cho = trace.insulin.mean(axis=0), trace.cho.sum(axis=0)
        obs = self._obs()
        info = self._info(insulin, cho, bg)
        done = terminated | truncated
        if restart.any():
            self._restart(restart, obs, info)
        if self.autoreset_mode is AutoresetMode.SAME_STEP and done.any():
            info["final_obs"] = obs.copy()
            info["_final_obs"] = done.copy()
            info["final_info"] = self._with_masks({key: info[key].copy() for key in _INFO_KEYS}, done)
            info["_final_info"] = done.copy()
            self._restart(done, obs, info)
        self._prev_done = done
        return obs, rewards, terminated, truncated, info

    # --- helpers -----------------------------------------------------------------
    def _restart(self, mask: np.ndarray, obs: np.ndarray, info: dict[str, Any]) -> None:
        """Reset the sub-envs in ``mask``, writing their first observation and info into ``obs`` and ``info``."""
        self._reset_rows(mask, None)
        obs[mask] = self._obs()[mask]
        first = self._info(np.zeros(self.num_envs), np.zeros(self.num_envs), self._sim.bg.copy())
        for key in _INFO_KEYS:
            info[key][mask] = first[key][mask]

    def _reset_rows(self, mask: np.ndarray, rows: np.ndarray | None, replicas: int = 1) -> None:
        n_all = int(mask.sum())
        k = n_all // replicas  # pairs are drawn for one block, then repeated
        if rows is not None:
            rows = rows[mask]
        elif self._original_row is not None:
            # The original patient a, and b drawn from the others.
            second = self._b_rows[self.np_random.integers(0, len(self._b_rows), size=k)]
            rows = np.stack([np.full(k, self._original_row), second], axis=1)
        else:
            # Distinct pairs from the pool: draw a, then b among the others.
            m = len(self._pool_rows)
            first = self.np_random.integers(0, m, size=k)
            second = (first + self.np_random.integers(1, m, size=k)) % m
            rows = np.stack([self._pool_rows[first], self._pool_rows[second]], axis=1)
        if len(rows) != n_all:
            rows = np.tile(rows, (replicas, 1))
        self._sim.reset(
            self.np_random, rows, self._episode_speed[mask], self._episode_drift[mask], mask=mask, replicas=replicas
        )
        self._cgm[mask] = self._sim.cgm[mask]
        self._t[mask] = 0

    def _obs(self) -> np.ndarray:
        return task.glucose_bin(self._cgm)

    def _info(self, insulin: np.ndarray, cho: np.ndarray, bg: np.ndarray) -> dict[str, Any]:
        info = {
            "t": self._t.copy(),
            "cgm": self._cgm.copy(),
            "bg": np.asarray(bg, dtype=np.float64).copy(),
            "risk": task.risk(self._cgm),
            "drift_weight": self._sim.last_weights(),
            "insulin": np.asarray(insulin, dtype=np.float64).copy(),
            "cho": np.asarray(cho, dtype=np.float64).copy(),
            "patient_a": self._sim.pair[:, 0].copy(),
            "patient_b": self._sim.pair[:, 1].copy(),
        }
        return self._with_masks(info)
