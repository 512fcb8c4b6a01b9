"""Categorical draws from uniforms: the one sampling convention of every policy and env.

A draw maps a uniform ``u`` in [0, 1) to the number of cdf entries ``<= u * cdf[-1]``, so
rows need not sum to exactly one. At the float edge (``u * cdf[-1] >= cdf[-1]``) it
returns the last action with positive probability, never a zero-probability action.
The caller draws ``u`` from its own generator, so every site keeps its random stream.

Every draw first checks its rows (finite, non-negative, summing to one within
:data:`SUM_TOLERANCE`): a NaN row would otherwise silently draw action 0, and an
unnormalised one would be renormalised without a word.
"""

from __future__ import annotations

import numpy as np

#: How far a row of probabilities may sum from one.
SUM_TOLERANCE = 1e-6


def check_probabilities(p: np.ndarray, what: str = "probabilities") -> np.ndarray:
    """``p`` (..., A) as float64, refusing rows that are not probability distributions.

    Raises:
        ValueError: naming ``what`` and the first bad row, if a row has a NaN or an
            infinite entry, a negative entry, or sums further than 1e-6 from one.
    """
    p = np.asarray(p, dtype=np.float64)
    # Fast path, two reductions: NaN fails both comparisons and +-inf the sum's, so a row
    # that passes is a distribution; only a failure pays for the row-by-row diagnosis.
    if p.size and np.all(np.abs(p.sum(axis=-1) - 1.0) <= SUM_TOLERANCE) and p.min() >= 0.0:
        return p
    finite = np.isfinite(p).all(axis=-1)
    bad = ~finite | (p < 0).any(axis=-1) | (np.abs(p.sum(axis=-1) - 1.0) > SUM_TOLERANCE)
    if np.any(bad):
        row = p[np.unravel_index(int(np.argmax(bad)), bad.shape)] if p.ndim > 1 else p
        raise ValueError(
            f"{what} must be finite, >= 0 and sum to 1 (within {SUM_TOLERANCE:g}); got the row {np.array2string(row)}"
        )
    return p


def _last_positive(p: np.ndarray) -> np.ndarray:
    """Index of the last positive entry along the last axis (the last index for an all-zero row)."""
    return p.shape[-1] - 1 - np.argmax(p[..., ::-1] > 0, axis=-1)


def categorical(p: np.ndarray, u: np.ndarray, what: str = "probabilities", *, check: bool = True) -> np.ndarray:
    """One draw per row of ``p`` (..., A) with the uniforms ``u`` (...).

    ``what`` names the rows in the error a bad row raises (:func:`check_probabilities`);
    ``check=False`` skips the check for rows validated where they were built (an env's own
    transition table), which keeps it out of the envs' per-step hot path.

    Example:
        >>> categorical(np.array([[0.5, 0.5, 0.0], [0.0, 1.0, 0.0]]), np.array([0.7, 0.2]))
        array([1, 1])
    """
    p = check_probabilities(p, what) if check else np.asarray(p, dtype=np.float64)
    cdf = np.cumsum(p, axis=-1)
    k = (np.asarray(u)[..., None] * cdf[..., -1:] >= cdf).sum(axis=-1)
    edge = k == p.shape[-1]
    return np.where(edge, _last_positive(p), k) if edge.any() else k


def categorical_one(p: np.ndarray, u: float, what: str = "probabilities", *, check: bool = True) -> int:
    """One draw from the probabilities ``p`` (A,) with the uniform ``u``; see :func:`categorical`."""
    p = check_probabilities(p, what) if check else np.asarray(p, dtype=np.float64)
    cdf = np.cumsum(p)
    k = int(np.searchsorted(cdf, u * cdf[-1], side="right"))  # cdf is sorted: the count of entries <= u
    return k if k < len(p) else int(_last_positive(p))
