"""Categorical draws from uniforms: the one sampling convention of every policy and env.

A draw maps a uniform ``u`` in [0, 1) to the number of cdf entries ``<= u * cdf[-1]``, so
rows need not sum to exactly one. At the float edge (``u * cdf[-1] >= cdf[-1]``) it
returns the last action with positive probability, never a zero-probability action.
The caller draws ``u`` from its own generator, so every site keeps its random stream.
"""

from __future__ import annotations

import numpy as np


def _last_positive(p: np.ndarray) -> np.ndarray:
    """Index of the last positive entry along the last axis (the last index for an all-zero row)."""
    return p.shape[-1] - 1 - np.argmax(p[..., ::-1] > 0, axis=-1)


def categorical(p: np.ndarray, u: np.ndarray) -> np.ndarray:
    """One draw per row of ``p`` (..., A) with the uniforms ``u`` (...).

    Example:
        >>> categorical(np.array([[0.5, 0.5, 0.0], [0.0, 1.0, 0.0]]), np.array([0.7, 0.2]))
        array([1, 1])
    """
    p = np.asarray(p, dtype=np.float64)
    cdf = np.cumsum(p, axis=-1)
    k = (np.asarray(u)[..., None] * cdf[..., -1:] >= cdf).sum(axis=-1)
    edge = k == p.shape[-1]
    return np.where(edge, _last_positive(p), k) if edge.any() else k


def categorical_one(p: np.ndarray, u: float) -> int:
    """One draw from the probabilities ``p`` (A,) with the uniform ``u``; see :func:`categorical`."""
    p = np.asarray(p, dtype=np.float64)
    cdf = np.cumsum(p)
    k = int(np.searchsorted(cdf, u * cdf[-1], side="right"))  # cdf is sorted: the count of entries <= u
    return k if k < len(p) else int(_last_positive(p))
