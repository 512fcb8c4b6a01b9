"""Argument checks shared by envs, wrappers and agents, so one mistake gives one message.

Each check takes the argument's name as the caller's messages spell it (e.g.
``"n_samples (K)"``) and returns a plain Python number. Bools are never numbers here:
``True`` for ``1`` is almost always a mistake.
"""

from __future__ import annotations

from typing import Any

import numpy as np


def check_real(value: Any, name: str, *, minimum: float | None = None, strict: bool = False) -> float:
    """A finite real number, ``>= minimum`` (``> minimum`` when ``strict``) if given.

    Raises:
        TypeError: if ``value`` is not a real number.
        ValueError: if it is not finite or is below ``minimum``.
    """
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise TypeError(f"{name} must be a real number, got {type(value).__name__}")
    if not np.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value}")
    if minimum is not None and (value <= minimum if strict else value < minimum):
        raise ValueError(f"{name} must be {'>' if strict else '>='} {minimum}, got {value}")
    return float(value)


def check_cost(value: Any, name: str = "cost") -> float:
    """A finite, non-negative deferral cost."""
    return check_real(value, name, minimum=0)


def _is_int(value: Any) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, bool)


def check_int(value: Any, name: str, minimum: int = 1) -> int:
    """An integer ``>= minimum`` (a count by default): TypeError if not an integer, else ValueError."""
    if not _is_int(value):
        raise TypeError(f"{name} must be an integer, got {type(value).__name__}")
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}")
    return int(value)


def check_count(value: Any, name: str, *, minimum: int = 1, expected: str = "a positive integer") -> int:
    """An integer ``>= minimum``; anything else raises one ValueError, ``"{name} must be {expected}"``."""
    if not _is_int(value) or value < minimum:
        raise ValueError(f"{name} must be {expected}, got {value!r}")
    return int(value)


def check_seed(seed: Any, *, optional: bool = False) -> int | None:
    """A non-negative integer seed (or ``None`` when ``optional``)."""
    if optional and seed is None:
        return None
    return check_count(seed, "seed", minimum=0, expected="a non-negative integer" + (" or None" if optional else ""))


def _as_index(value: Any, what: str) -> int:
    """One integer index: ``int()`` would truncate 3.7 to 3, so only integers pass."""
    arr = np.asarray(value)
    if arr.dtype.kind not in "iu" or arr.size != 1:
        raise ValueError(f"{what} must be an integer, got {value!r}")
    return int(arr.reshape(-1)[0])


def check_index(obs: Any, t: Any, horizon: int, n_states: int) -> tuple[int, int]:
    """The ``(s, t)`` of a tabular lookup: integers, ``0 <= t < horizon`` and ``0 <= s < n_states``, else ValueError."""
    s, t = _as_index(obs, "a discrete state"), _as_index(t, "the step t")
    if not 0 <= t < horizon:
        raise ValueError(f"step t={t} is outside the policy horizon [0, {horizon})")
    if not 0 <= s < n_states:
        raise ValueError(f"state {s} is outside [0, {n_states})")
    return s, t


def check_indices(obs: Any, t: Any, horizon: int, n_states: int) -> tuple[np.ndarray, np.ndarray]:
    """:func:`check_index` for arrays of states and steps: numpy would wrap -1 and truncate 3.7.

    Raises:
        ValueError: for non-integer arrays, indices out of range, or shapes that do not broadcast.
    """
    s, tt = np.asarray(obs), np.asarray(t)
    for arr, what in ((s, "discrete states"), (tt, "steps t")):
        if arr.dtype.kind not in "iu":
            raise ValueError(f"{what} must be integers, got dtype {arr.dtype}")
    if tt.size and not (0 <= tt.min() and tt.max() < horizon):
        bad = tt[(tt < 0) | (tt >= horizon)].flat[0]
        raise ValueError(f"step t={bad} is outside the policy horizon [0, {horizon})")
    if s.size and not (0 <= s.min() and s.max() < n_states):
        bad = s[(s < 0) | (s >= n_states)].flat[0]
        raise ValueError(f"state {bad} is outside [0, {n_states})")
    try:
        np.broadcast_shapes(s.shape, tt.shape)
    except ValueError:
        raise ValueError(f"states of shape {s.shape} and steps of shape {tt.shape} do not broadcast") from None
    return s.astype(np.int64, copy=False), tt.astype(np.int64, copy=False)


def check_bool(value: Any, name: str) -> bool:
    """A genuine boolean flag: ``bool()`` would turn the strings ``"False"`` and ``"no"`` into True."""
    if not isinstance(value, (bool, np.bool_)):
        raise TypeError(f"{name} must be a bool (True or False), got {value!r}")
    return bool(value)


def check_bool_array(value: Any, name: str, n: int) -> np.ndarray:
    """One flag, or one flag per sub-env, as a boolean array of shape (n,)."""
    arr = np.asarray(value)
    if arr.dtype != bool:
        raise TypeError(f"{name} must be a bool or an array of bools, got {value!r}")
    try:
        return np.broadcast_to(arr, (n,)).copy()
    except ValueError:
        raise ValueError(f"{name} must be one flag or {n} flags, got shape {arr.shape}") from None
