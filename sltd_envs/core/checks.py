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


def check_index(obs: Any, t: Any, horizon: int, n_states: int) -> tuple[int, int]:
    """The ``(s, t)`` of a tabular lookup, ``0 <= t < horizon`` and ``0 <= s < n_states``, else ValueError."""
    s, t = int(obs), int(t)
    if not 0 <= t < horizon:
        raise ValueError(f"step t={t} is outside the policy horizon [0, {horizon})")
    if not 0 <= s < n_states:
        raise ValueError(f"state {s} is outside [0, {n_states})")
    return s, t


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
