"""Batch data: the :class:`EpisodeDataset` container and :func:`collect`.

An :class:`EpisodeDataset` stores whole episodes in the Minari layout, concatenated:
episode ``i`` with ``L_i`` steps owns ``L_i + 1`` observations (the last is the final
observation) and ``L_i`` actions, rewards, step indices, terminations and truncations.
Flat arrays plus ``episode_lengths`` keep ragged episodes (early termination) cheap and
make the per-step counts that model-based agents need a single vectorized pass.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from agents._rollout import env_horizon, rollout_batches, sample_action, vector_spec
from sltd_envs.core.checks import check_count
from sltd_envs.core.io import load_npz, save_npz
from sltd_envs.core.policies import as_policy, check_policy_horizon

#: Version of the on-disk layout written by :meth:`EpisodeDataset.save`.
DATASET_FORMAT_VERSION = 1
_KIND = "sltd.EpisodeDataset"
#: The per-step arrays of an episode (the :class:`Episode` fields), then the dataset's episode lengths.
_STEP_ARRAYS = ("observations", "actions", "rewards", "timesteps", "terminations", "truncations")
_ARRAYS = (*_STEP_ARRAYS, "episode_lengths")


def space_to_json(space: spaces.Space) -> dict[str, Any]:
    """Describe a Discrete or Box space as JSON-ready data."""
    if isinstance(space, spaces.Discrete):
        return {"type": "Discrete", "n": int(space.n), "start": int(space.start)}
    if isinstance(space, spaces.Box):
        return {
            "type": "Box",
            "shape": list(space.shape),
            "low": np.asarray(space.low, dtype=np.float64).ravel().tolist(),
            "high": np.asarray(space.high, dtype=np.float64).ravel().tolist(),
            "dtype": str(space.dtype),
        }
    raise TypeError(f"only Discrete and Box spaces are supported, got {type(space).__name__}")


def space_from_json(desc: Any) -> spaces.Space:
    """Inverse of :func:`space_to_json`.

    Raises:
        ValueError: for anything :func:`space_to_json` does not write: not a JSON object,
            an unknown type, a missing field, a non-integer ``n``/``start``/``shape`` entry,
            or bounds and dtypes Gymnasium refuses.
    """
    if not isinstance(desc, dict):
        raise ValueError(f"a space description must be a JSON object, got {desc!r}")
    try:
        if desc["type"] == "Discrete":
            # int() would accept 3.7, "3" and True: a description holds genuine integers.
            n = check_count(desc["n"], "Discrete n")
            start = desc.get("start", 0)
            if isinstance(start, bool) or not isinstance(start, (int, np.integer)):
                raise ValueError(f"Discrete start must be an integer, got {start!r}")
            return spaces.Discrete(n, start=int(start))
        if desc["type"] == "Box":
            shape = desc["shape"]
            if not isinstance(shape, list):
                raise ValueError(f"Box shape must be a list of sizes, got {shape!r}")
            shape = tuple(
                check_count(d, "Box shape entry", minimum=0, expected="a non-negative integer") for d in shape
            )
            dtype = np.dtype(desc["dtype"])
            # The bounds were written from the space's own dtype: cast back to it, so Box does
            # not warn that float64 bounds lose precision in a float32 space.
            low = np.array(desc["low"], dtype=np.float64).reshape(shape).astype(dtype)
            high = np.array(desc["high"], dtype=np.float64).reshape(shape).astype(dtype)
            return spaces.Box(low, high, shape=shape, dtype=dtype)
    except (KeyError, TypeError, ValueError, OverflowError) as err:
        raise ValueError(f"malformed space description {desc!r}: {err}") from err
    raise ValueError(f"unknown space type {desc.get('type')!r}")


@dataclass(frozen=True)
class Episode:
    """Read-only views of one episode of an :class:`EpisodeDataset`."""

    observations: np.ndarray  #: (L + 1, *obs_shape)
    actions: np.ndarray  #: (L,)
    rewards: np.ndarray  #: (L,)
    timesteps: np.ndarray  #: (L,) step index t of each action
    terminations: np.ndarray  #: (L,)
    truncations: np.ndarray  #: (L,)

    def __len__(self) -> int:
        return len(self.actions)


@dataclass
class EpisodeDataset:
    """Episodes of batch data ``D*`` in the Minari layout, stored flat.

    Attributes:
        observations: (sum_i (L_i + 1), *obs_shape); int64 for Discrete spaces.
        actions: (sum_i L_i,) int64.
        rewards: (sum_i L_i,) float64.
        timesteps: (sum_i L_i,) int64, the step index ``t`` at which each action was taken.
        terminations, truncations: (sum_i L_i,) bool.
        episode_lengths: (N,) int64, the ``L_i``.
        observation_space, action_space: the env's spaces (Discrete or Box; Discrete actions).
        horizon: the env's horizon T (step indices lie in ``[0, T)``).
        metadata: free-form JSON-ready information (env id, policy, seed, ...).

    Raises:
        ValueError: on construction, if the dataset is empty, the horizon is not a
            positive integer, arrays are ragged (their lengths disagree with
            ``episode_lengths``), contain NaN or inf, hold states, actions or step indices
            out of range, or break the episode layout: a termination or truncation before an
            episode's last step, or step indices that do not count 0, 1, ... in each episode.
    """

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    timesteps: np.ndarray
    terminations: np.ndarray
    truncations: np.ndarray
    episode_lengths: np.ndarray
    observation_space: spaces.Space
    action_space: spaces.Discrete
    horizon: int
    metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.action_space, spaces.Discrete):
            raise TypeError(f"actions must come from a Discrete space, got {type(self.action_space).__name__}")
        space_to_json(self.observation_space)  # raises TypeError for unsupported spaces
        # int() would turn 15.7 into 15 and fail on "abc" with numpy's words, not ours.
        self.horizon = check_count(self.horizon, "horizon")
        self.episode_lengths = _as_int("episode_lengths", self.episode_lengths)
        if self.episode_lengths.ndim != 1 or np.any(self.episode_lengths < 1):
            raise ValueError("episode_lengths must be a 1-d array of positive lengths")
        if self.episode_lengths.size == 0:
            raise ValueError("an EpisodeDataset needs at least one episode; this one is empty (no episode_lengths)")
        n_steps = int(self.episode_lengths.sum())
        n_obs = n_steps + len(self.episode_lengths)
        self.actions = _as_int("actions", self.actions)
        self.timesteps = _as_int("timesteps", self.timesteps)
        self.rewards = _as_float("rewards", self.rewards)
        self.terminations = np.asarray(self.terminations, dtype=bool)
        self.truncations = np.asarray(self.truncations, dtype=bool)
        for name in ("actions", "rewards", "timesteps", "terminations", "truncations"):
            arr = getattr(self, name)
            if arr.shape != (n_steps,):
                raise ValueError(
                    f"ragged episodes: {name} has shape {arr.shape}, but episode_lengths sum to {n_steps} steps"
                )
        if isinstance(self.observation_space, spaces.Discrete):
            self.observations = _as_int("observations", self.observations)
            obs_shape: tuple[int, ...] = ()
        else:
            self.observations = _as_float("observations", self.observations)
            obs_shape = tuple(self.observation_space.shape)
        if self.observations.shape != (n_obs, *obs_shape):
            raise ValueError(
                f"ragged episodes: observations has shape {self.observations.shape}, expected "
                f"{(n_obs, *obs_shape)} (L_i + 1 rows per episode)"
            )
        self._check_ranges()
        self._check_layout()

    def _check_ranges(self) -> None:
        a_lo = self.action_space.start
        a_hi = a_lo + self.action_space.n
        if self.actions.size and (self.actions.min() < a_lo or self.actions.max() >= a_hi):
            raise ValueError(f"actions out of range: expected values in [{a_lo}, {a_hi})")
        if self.timesteps.size and (self.timesteps.min() < 0 or self.timesteps.max() >= self.horizon):
            raise ValueError(f"timesteps out of range: expected values in [0, {self.horizon})")
        space = self.observation_space
        if isinstance(space, spaces.Discrete):
            lo, hi = space.start, space.start + space.n
            if self.observations.min() < lo or self.observations.max() >= hi:
                raise ValueError(f"states out of range: expected observations in [{lo}, {hi})")
        else:
            low = np.broadcast_to(space.low, space.shape)
            high = np.broadcast_to(space.high, space.shape)
            if np.any(self.observations < low) or np.any(self.observations > high):
                raise ValueError("states out of range: observations lie outside the Box bounds")

    def _check_layout(self) -> None:
        """Each episode counts its steps 0, 1, ... and only its last step may end it."""
        step_start, _ = self._offsets()
        episode_of_step = np.repeat(np.arange(self.n_episodes), self.episode_lengths)
        step_in_episode = np.arange(self.n_transitions) - step_start[episode_of_step]
        last = step_in_episode == self.episode_lengths[episode_of_step] - 1
        for name in ("terminations", "truncations"):
            early = np.flatnonzero(getattr(self, name) & ~last)
            if early.size:
                j = early[0]
                i, k, L = episode_of_step[j], step_in_episode[j], self.episode_lengths[episode_of_step[j]]
                raise ValueError(
                    f"{name} end episode {i} at step {k}, before its last step {L - 1}: "
                    "only an episode's last step may be terminated or truncated"
                )
        wrong = np.flatnonzero(self.timesteps != step_in_episode)
        if wrong.size:
            j = wrong[0]
            raise ValueError(
                f"timesteps must count 0, 1, ... within each episode: episode {episode_of_step[j]} "
                f"has t={self.timesteps[j]} at step {step_in_episode[j]}"
            )

    # --- sizes and views -----------------------------------------------------
    @property
    def n_episodes(self) -> int:
        """Number of episodes N."""
        return len(self.episode_lengths)

    @property
    def n_transitions(self) -> int:
        """Total number of steps, ``sum_i L_i``."""
        return len(self.actions)

    @property
    def n_states(self) -> int:
        """Number of discrete states (Discrete observation spaces only)."""
        if not isinstance(self.observation_space, spaces.Discrete):
            raise TypeError("n_states is defined for Discrete observation spaces only")
        return int(self.observation_space.n)

    @property
    def n_actions(self) -> int:
        """Number of discrete actions."""
        return int(self.action_space.n)

    def __len__(self) -> int:
        return self.n_episodes

    def _offsets(self) -> tuple[np.ndarray, np.ndarray]:
        step_start = np.concatenate([[0], np.cumsum(self.episode_lengths)[:-1]])
        obs_start = step_start + np.arange(self.n_episodes)
        return step_start, obs_start

    def episode(self, i: int) -> Episode:
        """Read-only views of episode ``i``."""
        if not -self.n_episodes <= i < self.n_episodes:
            raise IndexError(f"episode {i} out of range for {self.n_episodes} episodes")
        i %= self.n_episodes
        step_start, obs_start = self._offsets()
        s0, o0, L = step_start[i], obs_start[i], self.episode_lengths[i]
        views = [self.observations[o0 : o0 + L + 1], *(getattr(self, n)[s0 : s0 + L] for n in _STEP_ARRAYS[1:])]
        for v in views:
            v.flags.writeable = False
        return Episode(*views)

    def __iter__(self) -> Iterator[Episode]:
        return (self.episode(i) for i in range(self.n_episodes))

    def transitions(self) -> dict[str, np.ndarray]:
        """Flat ``(t, s, a, r, s')`` arrays over all steps, for counting.

        Returns:
            Dict with keys ``t``, ``obs``, ``action``, ``reward``, ``next_obs``,
            ``terminated``, each with one row per step.
        """
        # Observation row of step j in episode i is j + i (one extra final row per episode).
        episode_of_step = np.repeat(np.arange(self.n_episodes), self.episode_lengths)
        obs_idx = np.arange(self.n_transitions) + episode_of_step
        return {
            "t": self.timesteps,
            "obs": self.observations[obs_idx],
            "action": self.actions,
            "reward": self.rewards,
            "next_obs": self.observations[obs_idx + 1],
            "terminated": self.terminations,
        }

    def select(self, indices: np.ndarray) -> EpisodeDataset:
        """A new dataset made of the given episodes (repeats allowed, as in a bootstrap)."""
        indices = np.asarray(indices, dtype=np.int64)
        if indices.ndim != 1 or indices.size == 0:
            raise ValueError("indices must be a non-empty 1-d array of episode numbers")
        if indices.min() < -self.n_episodes or indices.max() >= self.n_episodes:
            raise IndexError("episode index out of range")
        indices %= self.n_episodes
        step_start, obs_start = self._offsets()
        L = self.episode_lengths[indices]
        step_idx = _ranges(step_start[indices], L)
        obs_idx = _ranges(obs_start[indices], L + 1)
        return EpisodeDataset(
            observations=self.observations[obs_idx],
            **{k: getattr(self, k)[step_idx] for k in _STEP_ARRAYS[1:]},
            episode_lengths=L,
            observation_space=self.observation_space,
            action_space=self.action_space,
            horizon=self.horizon,
            metadata=dict(self.metadata),
        )

    def bootstrap(self, rng: np.random.Generator) -> EpisodeDataset:
        """Resample whole episodes with replacement (same number of episodes)."""
        return self.select(rng.integers(0, self.n_episodes, size=self.n_episodes))

    # --- builders ---------------------------------------------------------------
    @classmethod
    def from_episodes(
        cls,
        episodes: Iterable[Episode | Mapping[str, Any]],
        *,
        observation_space: spaces.Space,
        action_space: spaces.Discrete,
        horizon: int,
        metadata: dict[str, Any] | None = None,
    ) -> EpisodeDataset:
        """A dataset of whole episodes: :class:`Episode` objects or mappings of its fields to arrays or lists.

        Raises:
            ValueError: for no episodes, or arrays the dataset's checks reject.
        """
        eps = [e if isinstance(e, Episode) else Episode(*(np.asarray(e[n]) for n in _STEP_ARRAYS)) for e in episodes]
        if not eps:
            raise ValueError("a dataset needs at least one episode")
        return cls(
            **{k: np.concatenate([getattr(ep, k) for ep in eps]) for k in _STEP_ARRAYS},
            episode_lengths=np.array([len(ep) for ep in eps]),
            observation_space=observation_space,
            action_space=action_space,
            horizon=horizon,
            metadata=dict(metadata or {}),
        )

    @classmethod
    def concatenate(cls, parts: Iterable[EpisodeDataset], metadata: dict[str, Any] | None = None) -> EpisodeDataset:
        """The episodes of several datasets, in order, as one dataset.

        Raises:
            ValueError: for no parts, or parts whose spaces or horizons differ.
        """
        parts = list(parts)
        if not parts:
            raise ValueError("concatenate needs at least one dataset")
        first = parts[0]
        if any(p.horizon != first.horizon or not p._same_spaces(first) for p in parts[1:]):
            raise ValueError("datasets to concatenate must share their spaces and horizon")
        return cls(
            **{k: np.concatenate([getattr(p, k) for p in parts]) for k in _ARRAYS},
            observation_space=first.observation_space,
            action_space=first.action_space,
            horizon=first.horizon,
            metadata=dict(metadata or {}),
        )

    @classmethod
    def from_records(
        cls,
        records: Any,
        *,
        observation_space: spaces.Space | None = None,
        action_space: spaces.Discrete | None = None,
        horizon: int | None = None,
        metadata: dict[str, Any] | None = None,
        columns: Mapping[str, Any] | None = None,
    ) -> EpisodeDataset:
        """A dataset from a table of logged rows, one row per step.

        Each row holds an episode id, the step index within the episode, the state, the
        action, the reward, the next state and separate ``terminated`` and ``truncated``
        flags; the default column names are :data:`RECORD_COLUMNS` (``"episode"``,
        ``"step"``, ``"state"``, ``"action"``, ``"reward"``, ``"next_state"``,
        ``"terminated"``, ``"truncated"``). Rows may come in any order: they are sorted by
        episode id, then step (a stable sort), so the episodes follow their sorted ids.
        :meth:`to_records` is the inverse.

        Args:
            records: A pandas ``DataFrame`` (pandas is not needed otherwise) or any mapping
                of column names to equal-length arrays or lists, e.g. a dict of arrays.
            observation_space: The state space. ``None`` infers ``Discrete(m + 1)``, with
                ``m`` the largest state or next state in the records: pass the env's space
                when some states were never logged, since the state count shapes the model.
                A ``Box`` space takes state columns of shape (rows, ``*space.shape``).
            action_space: The (Discrete) action space; ``None`` infers ``Discrete(m + 1)``
                from the largest action, likewise.
            horizon: The horizon T (steps lie in ``[0, T)``); ``None`` takes the longest episode.
            metadata: Free-form JSON-ready information for the dataset.
            columns: Maps a default name to the records' own, e.g. ``{"state": "obs"}``.

        Returns:
            An :class:`EpisodeDataset`.

        Raises:
            TypeError: if ``records`` is not a mapping or DataFrame, or a space is of a kind
                the dataset does not hold.
            ValueError: for no rows, missing columns, columns of unequal lengths or
                non-numeric values, and, naming the episode and the row (its position in
                the input), steps that do not count 0, 1, ... (a gap, a duplicate, a start
                other than 0), a step beyond ``horizon``, non-integer or out-of-space states
                and actions, a NaN or infinite reward, a flag that is not 0/1, a
                ``next_state`` that disagrees with the next row's state, or a terminated or
                truncated flag before an episode's last step.

        Example:
            >>> rows = {"episode": [1, 0, 0], "step": [0, 1, 0], "state": [2, 1, 0],
            ...         "action": [0, 1, 1], "reward": [0.0, 1.0, 0.5], "next_state": [3, 3, 1],
            ...         "terminated": [True, True, False], "truncated": [False, False, False]}
            >>> data = EpisodeDataset.from_records(rows)
            >>> data.episode_lengths.tolist(), data.observations.tolist(), data.n_states
            ([2, 1], [0, 1, 3, 2, 3], 4)
        """
        return cls(
            **_Records(records, columns).arrays(observation_space, action_space, horizon),
            metadata=dict(metadata or {}),
        )

    def to_records(self, columns: Mapping[str, Any] | None = None) -> dict[str, np.ndarray]:
        """The dataset as a table of rows, one per step: the inverse of :meth:`from_records`.

        Args:
            columns: Maps a default name of :data:`RECORD_COLUMNS` to the name to write.

        Returns:
            A dict of fresh column arrays (``pandas.DataFrame(data.to_records())`` makes a
            frame of a Discrete-state dataset); episodes are numbered 0, 1, ... in order.
        """
        names = _record_names(columns)
        tr = self.transitions()
        rows = {
            "episode": np.repeat(np.arange(self.n_episodes), self.episode_lengths),
            "step": self.timesteps.copy(),
            "state": tr["obs"],
            "action": self.actions.copy(),
            "reward": self.rewards.copy(),
            "next_state": tr["next_obs"],
            "terminated": self.terminations.copy(),
            "truncated": self.truncations.copy(),
        }
        return {names[k]: v for k, v in rows.items()}

    def _same_spaces(self, other: EpisodeDataset) -> bool:
        spaces_of = ("observation_space", "action_space")
        return all(space_to_json(getattr(self, k)) == space_to_json(getattr(other, k)) for k in spaces_of)

    # --- files -----------------------------------------------------------------
    def save(self, path: str | os.PathLike) -> Path:
        """Write the dataset as ``.npz`` with JSON metadata (no pickle); return the path."""
        arrays = {name: getattr(self, name) for name in _ARRAYS}
        meta = {
            "observation_space": space_to_json(self.observation_space),
            "action_space": space_to_json(self.action_space),
            "horizon": self.horizon,
            "metadata": self.metadata,
        }
        return save_npz(path, arrays, meta, kind=_KIND, version=DATASET_FORMAT_VERSION)

    @classmethod
    def load(cls, path: str | os.PathLike) -> EpisodeDataset:
        """Read a dataset written by :meth:`save`, validating everything.

        Raises:
            ValueError: naming the file, for a corrupt file, a wrong format version, missing
                arrays, bad metadata (naming the key), NaN values, out-of-range states or
                actions, ragged episodes, or any other break of the dataset's layout.
        """
        arrays, meta = load_npz(path, kind=_KIND, version=DATASET_FORMAT_VERSION)
        missing = [n for n in _ARRAYS if n not in arrays]
        if missing:
            raise ValueError(f"{path} is corrupt: missing arrays {missing}")
        fields = {key: _meta_field(path, meta, key, parse) for key, parse in _META_FIELDS.items()}
        try:
            return cls(**{n: arrays[n] for n in _ARRAYS}, **fields)
        except (TypeError, ValueError) as err:
            # The constructor's message says what is wrong; the file is what to look at.
            raise ValueError(f"{path} is corrupt: {err}") from err

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, EpisodeDataset):
            return NotImplemented
        return (
            all(np.array_equal(getattr(self, n), getattr(other, n)) for n in _ARRAYS)
            and self._same_spaces(other)
            and self.horizon == other.horizon
        )

    def __repr__(self) -> str:
        return (
            f"EpisodeDataset(n_episodes={self.n_episodes}, n_transitions={self.n_transitions}, "
            f"horizon={self.horizon}, observation_space={self.observation_space}, "
            f"action_space={self.action_space})"
        )


def _discrete_actions(desc: Any) -> spaces.Discrete:
    space = space_from_json(desc)
    if not isinstance(space, spaces.Discrete):
        raise ValueError(f"actions must come from a Discrete space, got {type(space).__name__}")
    return space


def _json_object(value: Any) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise ValueError(f"must be a JSON object, got {type(value).__name__}")
    return value


#: How :meth:`EpisodeDataset.load` reads each metadata key into a constructor argument.
_META_FIELDS: dict[str, Any] = {
    "observation_space": space_from_json,
    "action_space": _discrete_actions,
    "horizon": lambda v: check_count(v, "horizon"),
    "metadata": _json_object,
}


def _meta_field(path: str | os.PathLike, meta: dict[str, Any], key: str, parse: Any) -> Any:
    """``parse(meta[key])``, or a ValueError naming the file and the key."""
    if key not in meta:
        if key == "metadata":  # free-form and optional
            return {}
        raise ValueError(f"{path} is corrupt: its metadata has no {key!r}")
    try:
        return parse(meta[key])
    except (TypeError, ValueError) as err:
        raise ValueError(f"{path} is corrupt: bad metadata {key!r}: {err}") from err


def _as_int(name: str, arr: Any) -> np.ndarray:
    arr = np.asarray(arr)
    if arr.dtype.kind == "f":
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{name} contains NaN or inf")
        if not np.all(arr == np.round(arr)):
            raise ValueError(f"{name} must hold integers")
    elif arr.dtype.kind not in "iub":
        raise ValueError(f"{name} must be numeric, got dtype {arr.dtype}")
    return arr.astype(np.int64)


def _as_float(name: str, arr: Any) -> np.ndarray:
    arr = np.asarray(arr)
    if arr.dtype.kind not in "iubf":
        raise ValueError(f"{name} must be numeric, got dtype {arr.dtype}")
    arr = arr.astype(np.float64)
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or inf")
    return arr


def _ranges(starts: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """Concatenate ``arange(s, s + l)`` for each pair, vectorized."""
    total = int(lengths.sum())
    offsets = np.repeat(starts - np.concatenate([[0], np.cumsum(lengths)[:-1]]), lengths)
    return np.arange(total) + offsets


#: Default column names of :meth:`EpisodeDataset.from_records` and :meth:`EpisodeDataset.to_records`.
RECORD_COLUMNS = ("episode", "step", "state", "action", "reward", "next_state", "terminated", "truncated")


def _record_names(columns: Mapping[str, Any] | None) -> dict[str, Any]:
    """Each default record column name mapped to the caller's name for it."""
    if columns is None:
        columns = {}
    if not isinstance(columns, Mapping):
        raise TypeError(f"columns must map default column names to yours, got {type(columns).__name__}")
    unknown = [k for k in columns if k not in RECORD_COLUMNS]
    if unknown:
        raise ValueError(
            f"columns= has unknown key(s) {unknown}; the keys are the default names {list(RECORD_COLUMNS)}"
        )
    names = {k: columns.get(k, k) for k in RECORD_COLUMNS}
    theirs = list(names.values())
    shared = sorted({str(v) for v in theirs if theirs.count(v) > 1})
    if shared:
        raise ValueError(f"columns= maps two fields to the same column(s) {shared}")
    return names


def _py(value: Any) -> Any:
    """A numpy scalar as the Python value it holds, so messages read ``3``, not ``np.int64(3)``."""
    return value.item() if isinstance(value, np.generic) else value


class _Records:
    """The columns of :meth:`EpisodeDataset.from_records`, with messages naming episodes and input rows."""

    def __init__(self, records: Any, columns: Mapping[str, Any] | None) -> None:
        self.names = _record_names(columns)
        self.index: Any = None  # a DataFrame's row labels, for messages
        if isinstance(records, Mapping):
            raw = records
        elif hasattr(records, "columns") and hasattr(records, "index") and hasattr(records, "__getitem__"):
            # A pandas DataFrame, duck-typed: pandas stays optional.
            raw = {c: records[c] for c in records.columns}
            self.index = records.index
        else:
            raise TypeError(f"records must be a pandas DataFrame or a mapping of columns, got {type(records).__name__}")
        missing = [theirs for theirs in self.names.values() if theirs not in raw]
        if missing:
            found = [str(c) for c in raw]
            raise ValueError(f"records lack the column(s) {missing} (found {found}); columns= maps other names")
        self.cols: dict[str, np.ndarray] = {}
        for ours, theirs in self.names.items():
            col = raw[theirs]
            if hasattr(col, "to_numpy"):
                col = col.to_numpy()
            elif not isinstance(col, np.ndarray):
                # numpy would turn [1, "a"] into ["1", "a"]: lists holding strings stay objects, checked as such.
                col = np.asarray(col)
                if col.dtype.kind in "US":
                    col = np.asarray(raw[theirs], dtype=object)
            if col.ndim == 0:
                raise ValueError(f"column {theirs!r} must hold one value per row, got a scalar")
            self.cols[ours] = col
        lengths = {self.names[k]: len(v) for k, v in self.cols.items()}
        if len(set(lengths.values())) > 1:
            raise ValueError(f"record columns differ in length: {lengths}")
        self.n = len(self.cols["episode"])
        if self.n == 0:
            raise ValueError("records hold no rows; a dataset needs at least one episode")
        self.codes = self._episode_codes()

    # --- messages ------------------------------------------------------------------
    def row(self, i: int) -> str:
        """Input row ``i``, with its DataFrame label when that differs from the position."""
        label = None if self.index is None else _py(self.index[i])
        return f"row {i}" if label is None or label == i else f"row {i} (index {label!r})"

    def where(self, i: int) -> str:
        return f"episode {_py(self.cols['episode'][i])!r}, {self.row(i)}"

    # --- columns -------------------------------------------------------------------
    def _episode_codes(self) -> np.ndarray:
        """Episode numbers 0..N-1 in the order of the sorted episode ids."""
        ep, name = self.cols["episode"], self.names["episode"]
        if ep.ndim != 1:
            raise ValueError(f"column {name!r} must hold one value per row, got shape {ep.shape}")
        if ep.dtype.kind == "O":
            # Object columns (pandas strings, lists of ids): sortable only if all strings or all numbers.
            kinds = {"str" if isinstance(v, str) else "num" if isinstance(_py(v), (int, float)) else "?" for v in ep}
            if len(kinds) != 1 or "?" in kinds:
                raise ValueError(f"episode ids (column {name!r}) must be all numbers or all strings, to be sorted")
            ep = np.asarray(ep.tolist())
        if ep.dtype.kind not in "biufUS":
            raise ValueError(f"episode ids (column {name!r}) must be numbers or strings, got dtype {ep.dtype}")
        if ep.dtype.kind == "f" and not np.all(np.isfinite(ep)):
            i = int(np.flatnonzero(~np.isfinite(ep))[0])
            raise ValueError(f"episode ids (column {name!r}) must be finite: {self.row(i)} has {_py(ep[i])}")
        return np.unique(ep, return_inverse=True)[1].reshape(-1)

    def ints(self, key: str) -> np.ndarray:
        """A 1-d integer column, or a ValueError naming the first bad row."""
        arr, name = self.cols[key], self.names[key]
        if arr.ndim != 1:
            hint = "; vector states need a Box observation_space=" if key in ("state", "next_state") else ""
            raise ValueError(f"column {name!r} must hold one value per row, got shape {arr.shape}{hint}")
        if arr.dtype.kind == "f":
            bad = ~np.isfinite(arr) | (arr != np.round(arr))
            if bad.any():
                i = int(np.flatnonzero(bad)[0])
                raise ValueError(f"column {name!r} must hold integers: {self.where(i)} has {_py(arr[i])}")
        elif arr.dtype.kind not in "iub":
            raise ValueError(f"column {name!r} must be numeric, got dtype {arr.dtype}")
        return arr.astype(np.int64)

    def floats(self, key: str, shape: tuple[int, ...] = ()) -> np.ndarray:
        """A finite float column of rows of ``shape``, or a ValueError naming the first bad row."""
        arr, name = self.cols[key], self.names[key]
        if arr.dtype.kind == "O" and shape:
            try:  # a DataFrame column of arrays
                arr = np.stack([np.asarray(v, dtype=np.float64) for v in arr])
            except (TypeError, ValueError) as err:
                raise ValueError(f"column {name!r} must hold arrays of shape {shape}: {err}") from err
        if arr.dtype.kind not in "iubf":
            raise ValueError(f"column {name!r} must be numeric, got dtype {arr.dtype}")
        if arr.shape[1:] != shape:
            raise ValueError(f"column {name!r} must hold rows of shape {shape}, got {arr.shape[1:]}")
        arr = arr.astype(np.float64)
        bad = ~np.isfinite(arr.reshape(self.n, -1)).all(axis=1)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise ValueError(f"{name!r} must be finite (no NaN or inf): {self.where(i)} has {arr[i].tolist()}")
        return arr

    def flags(self, key: str) -> np.ndarray:
        """A 1-d boolean column (bools, or numbers that are 0 or 1)."""
        arr, name = self.cols[key], self.names[key]
        if arr.ndim != 1:
            raise ValueError(f"column {name!r} must hold one value per row, got shape {arr.shape}")
        if arr.dtype.kind == "b":
            return arr.astype(bool)
        if arr.dtype.kind not in "iuf":
            raise ValueError(f"column {name!r} must hold booleans, got dtype {arr.dtype}")
        bad = (arr != 0) & (arr != 1)  # NaN is neither
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise ValueError(f"column {name!r} must hold booleans (or 0/1): {self.where(i)} has {_py(arr[i])}")
        return arr == 1

    def in_discrete(self, key: str, values: np.ndarray, space: spaces.Discrete) -> None:
        lo, hi = int(space.start), int(space.start + space.n)
        bad = (values < lo) | (values >= hi)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise ValueError(
                f"{self.names[key]!r} {values[i]} is outside the space {space} "
                f"(values in [{lo}, {hi})): {self.where(i)}"
            )

    # --- the dataset -----------------------------------------------------------------
    def states(self, space: spaces.Space | None) -> tuple[spaces.Space, np.ndarray, np.ndarray]:
        """The observation space and the state and next-state columns, checked against it."""
        if space is None or isinstance(space, spaces.Discrete):
            s, s2 = self.ints("state"), self.ints("next_state")
            # A state never logged cannot be inferred: Discrete(max + 1) is the smallest space that fits.
            space = space if space is not None else spaces.Discrete(max(int(s.max()), int(s2.max()), 0) + 1)
            self.in_discrete("state", s, space)
            self.in_discrete("next_state", s2, space)
            return space, s, s2
        space_to_json(space)  # TypeError for kinds the dataset does not hold
        shape = tuple(space.shape)
        low = np.broadcast_to(space.low, shape).reshape(-1)
        high = np.broadcast_to(space.high, shape).reshape(-1)
        out = []
        for key in ("state", "next_state"):
            arr = self.floats(key, shape)
            flat = arr.reshape(self.n, -1)
            bad = ((flat < low) | (flat > high)).any(axis=1)
            if bad.any():
                i = int(np.flatnonzero(bad)[0])
                raise ValueError(f"{self.names[key]!r} lies outside the Box bounds: {self.where(i)}")
            out.append(arr)
        return space, out[0], out[1]

    def arrays(
        self, observation_space: spaces.Space | None, action_space: spaces.Discrete | None, horizon: int | None
    ) -> dict[str, Any]:
        """The :class:`EpisodeDataset` constructor's arguments (all but ``metadata``)."""
        steps = self.ints("step")
        order = np.lexsort((steps, self.codes))  # stable: by episode, then step
        codes, t = self.codes[order], steps[order]
        first = np.r_[True, codes[1:] != codes[:-1]]
        last = np.r_[codes[1:] != codes[:-1], True]
        step_name = self.names["step"]
        starts = np.flatnonzero(first & (t != 0))
        if starts.size:
            i = int(order[starts[0]])
            raise ValueError(f"{self.where(i)}: the episode starts at {step_name} {t[starts[0]]}, not 0")
        jump = np.r_[0, np.diff(t)]
        bad = np.flatnonzero(~first & (jump != 1))
        if bad.size:
            k = int(bad[0])
            i, j = int(order[k - 1]), int(order[k])
            ep = f"episode {_py(self.cols['episode'][i])!r}"
            if jump[k] == 0:
                raise ValueError(f"{ep} has {step_name} {t[k]} twice: {self.row(i)} and {self.row(j)}")
            raise ValueError(
                f"{ep} jumps from {step_name} {t[k - 1]} ({self.row(i)}) to {t[k]} ({self.row(j)}): "
                f"steps {t[k - 1] + 1}..{t[k] - 1} are missing"
            )
        lengths = np.bincount(codes)
        if horizon is None:
            horizon = int(lengths.max())
        horizon = check_count(horizon, "horizon")
        beyond = np.flatnonzero(t >= horizon)
        if beyond.size:
            i = int(order[beyond[0]])
            raise ValueError(f"{self.where(i)}: {step_name} {t[beyond[0]]} is beyond the horizon {horizon}")

        actions = self.ints("action")
        if action_space is None:
            action_space = spaces.Discrete(max(int(actions.max()), 0) + 1)
        if not isinstance(action_space, spaces.Discrete):
            raise TypeError(f"actions must come from a Discrete space, got {type(action_space).__name__}")
        self.in_discrete("action", actions, action_space)
        observation_space, s, s2 = self.states(observation_space)
        rewards = self.floats("reward")
        terminated, truncated = self.flags("terminated"), self.flags("truncated")

        s, s2 = s[order], s2[order]
        differs = (s2[:-1] != s[1:]).reshape(self.n - 1, -1).any(axis=1) & ~last[:-1]
        if differs.any():
            k = int(np.flatnonzero(differs)[0])
            i, j = int(order[k]), int(order[k + 1])
            raise ValueError(
                f"{self.where(i)}: {self.names['next_state']!r} {s2[k].tolist()} at {step_name} {t[k]} disagrees "
                f"with the {self.names['state']!r} {s[k + 1].tolist()} of the next step ({self.row(j)})"
            )
        end_of = np.flatnonzero(last)[codes]  # each sorted row's episode's last row
        for key, flag in (("terminated", terminated), ("truncated", truncated)):
            early = np.flatnonzero(flag[order] & ~last)
            if early.size:
                k = int(early[0])
                raise ValueError(
                    f"{self.where(int(order[k]))}: {self.names[key]!r} at {step_name} {t[k]}, before the episode's "
                    f"last step {t[end_of[k]]} ({self.row(int(order[end_of[k]]))}): only the last step may end it"
                )
        # Step k of episode i is observation row k + i; each episode's final row follows its last step.
        observations = np.empty((self.n + len(lengths), *s.shape[1:]), dtype=s.dtype)
        observations[np.arange(self.n) + codes] = s
        ends = np.flatnonzero(last)
        observations[ends + codes[ends] + 1] = s2[ends]
        return {
            "observations": observations,
            "actions": actions[order],
            "rewards": rewards[order],
            "timesteps": t,
            "terminations": terminated[order],
            "truncations": truncated[order],
            "episode_lengths": lengths,
            "observation_space": observation_space,
            "action_space": action_space,
            "horizon": horizon,
        }


def collect(
    env: gym.Env | str,
    policy: Any,
    n_episodes: int,
    seed: int | None = 0,
    *,
    max_steps: int | None = None,
    vectorized: bool | None = None,
    batch_size: int = 1000,
) -> EpisodeDataset:
    """Roll a behaviour policy out in an env and return the episodes.

    The first ``reset`` is seeded and later episodes continue the env's generator, as
    Gymnasium intends; actions are drawn from a separate generator derived from the same
    ``seed``, so one seed fixes the whole dataset. Envs registered with a native
    ``vector_entry_point`` are rolled out in batches through it (each batch resets every
    sub-env and keeps each one's first episode), unless ``vectorized=False``; the two paths
    draw different (equally valid) random streams.

    Args:
        env: An env (Discrete actions) or a registered env id.
        policy: The behaviour policy ``pi_0``, in any form of
            :data:`sltd_envs.core.policies.POLICY_FORMS` (an (S, A) table is tiled over
            the episode length; an SB3 model gives its action distribution, or a greedy
            one-hot for DQN); sampled with our generator. Other objects with an SB3-style
            ``predict`` are sampled through it.
        n_episodes: Number of episodes, >= 1.
        seed: Seed for the env and the action draws.
        max_steps: Safety cap on an episode's length; defaults to the env's horizon.
        vectorized: Force (``True``) or forbid (``False``) the vector-env path; ``None``
            uses it when the env has one.
        batch_size: Sub-envs per batch on the vector path.

    Returns:
        An :class:`EpisodeDataset`. Its metadata holds the env id, the ``policy`` that
        logged it (its ``name``), the seed and the number of episodes, and, where the
        env declares them on ``env.unwrapped``, ``reward_inputs`` (``"state"``,
        ``"state_action"`` or ``"next_state"``: what the step reward depends on) and
        ``logging_policy`` (the name of the env's declared logging policy pi_b).

    Raises:
        ValueError: if ``n_episodes < 1`` or the env has no known horizon and no
            ``max_steps`` is given.

    Example:
        >>> import gymnasium as gym, sltd_envs
        >>> from agents import collect
        >>> env = gym.make("sltd/Synthetic-v0")
        >>> data = collect(env, env.unwrapped.expert_policy, n_episodes=5, seed=0)
        >>> data.n_episodes, data.n_transitions
        (5, 75)
    """
    if isinstance(env, str):
        env = gym.make(env)
    check_count(n_episodes, "n_episodes")
    if not isinstance(env.action_space, spaces.Discrete):
        raise TypeError(f"collect needs a Discrete action space, got {type(env.action_space).__name__}")
    if max_steps is not None:
        check_count(max_steps, "max_steps")
    check_count(batch_size, "batch_size")
    horizon = env_horizon(env)
    cap = max_steps if max_steps is not None else horizon
    if cap is None:
        raise ValueError("the env has no horizon or max_episode_steps; pass max_steps=")
    # Any policy form: (S, A) tables are tiled over the episode length, callables and SB3
    # models wrapped; a table too short for the env's episodes is refused up front.
    policy = as_policy(policy, horizon=cap, n_actions=int(env.action_space.n), name="policy")
    check_policy_horizon(policy, cap)
    spec = vector_spec(env, vectorized)
    n = int(n_episodes)
    if spec is not None:
        arrays = _collect_vector(spec, policy, n, seed, cap, batch_size)
    else:
        arrays = _collect_loop(env, policy, n, seed, cap)
    metadata = {
        "env_id": env.spec.id if env.spec is not None else None,
        "policy": getattr(policy, "name", type(policy).__name__),
        "seed": None if seed is None else int(seed),
        "n_episodes": int(n_episodes),
    }
    # The env's own declarations, recorded only where it makes them (so that other envs'
    # metadata is unchanged): what its reward depends on, which SLTD reads to pool its reward
    # posterior, and which policy it declares as the logger of its batch data (pi_b), beside
    # the ``policy`` that actually logged this one.
    declared = env.unwrapped
    if isinstance(getattr(declared, "reward_inputs", None), str):
        metadata["reward_inputs"] = declared.reward_inputs
    if getattr(declared, "logging_policy", None) is not None:
        pi_b = declared.logging_policy
        metadata["logging_policy"] = getattr(pi_b, "name", type(pi_b).__name__)
    return EpisodeDataset(
        **arrays,
        observation_space=env.observation_space,
        action_space=env.action_space,
        horizon=horizon if horizon is not None else cap,
        metadata={**metadata, "vectorized": True} if spec is not None else metadata,
    )


def _collect_loop(env: gym.Env, policy: Any, n_episodes: int, seed: int | None, cap: int) -> dict[str, Any]:
    """The arrays of :func:`collect` from a plain loop over one env (the vector path's oracle)."""
    env_seq, act_seq = np.random.SeedSequence(seed).spawn(2)
    rng = np.random.default_rng(act_seq)
    n_actions, start = int(env.action_space.n), int(env.action_space.start)
    obs_rows, acts, rews, ts, terms, truncs, lengths = [], [], [], [], [], [], []
    for ep in range(n_episodes):
        obs, info = env.reset(seed=int(env_seq.generate_state(1)[0]) if ep == 0 else None)
        t = int(info.get("t", 0))
        obs_rows.append(obs)
        length = 0
        while True:
            a = start + sample_action(policy, obs, t, rng, n_actions)
            obs, r, terminated, truncated, info = env.step(a)
            acts.append(a)
            rews.append(float(r))
            ts.append(t)
            length += 1
            t = int(info["t"]) if "t" in info else t + 1
            truncated = bool(truncated) or (length >= cap and not terminated)
            terms.append(bool(terminated))
            truncs.append(truncated)
            obs_rows.append(obs)
            if terminated or truncated:
                break
        lengths.append(length)
    cols = (obs_rows, acts, rews, ts, terms, truncs, lengths)
    return {name: np.asarray(col) for name, col in zip(_ARRAYS, cols, strict=True)}


def _collect_vector(
    spec: Any, policy: Any, n_episodes: int, seed: int | None, cap: int, batch_size: int
) -> dict[str, Any]:
    """The arrays of :func:`collect` through the env's native ``VectorEnv``, batch by batch."""
    parts = []
    for k, roll in rollout_batches(spec, policy, None, (), n_episodes, seed, batch_size, record=True, max_steps=cap):
        rec = roll.record
        alive = rec["alive"][:k]  # each episode's steps: a prefix of its row
        kept = np.concatenate([np.ones((k, 1), dtype=bool), alive], axis=1)  # and its final observation
        steps = [rec[name][:k][alive] for name in ("actions", "rewards", "t", "terminated", "truncated")]
        parts.append([rec["observations"][:k][kept], *steps, alive.sum(axis=1)])
    return {name: np.concatenate(col) for name, col in zip(_ARRAYS, zip(*parts, strict=True), strict=True)}
