"""Product grids over continuous observations: cells, and the mass of a Normal in each cell.

:class:`BoxGrid` is the one grid discretizer: the HIV envs' 100-cell grid
(:class:`sltd_envs.hiv.GridDiscretizer`) is a BoxGrid, and
:class:`agents.sltd.ContinuousSLTD` maps its sampled Normal next-state models onto one
(:meth:`BoxGrid.cell_probabilities`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.special import ndtr

#: Smallest standard deviation used when a Normal is mapped onto the grid [feature units];
#: keeps a degenerate (zero-variance) draw a point mass instead of a division by zero.
MIN_SD = 1e-9


@dataclass(frozen=True)
class BoxGrid:
    """A product grid over some columns of a continuous observation.

    Cell index is row-major over the gridded features (the first feature varies
    slowest), with the bins of feature ``f`` defined by its inner ``edges[f]`` (a value
    equal to an edge goes to the upper bin, as ``np.searchsorted(..., side="right")``).

    Args:
        edges: Strictly increasing inner edges per gridded feature.
        features: Observation column of each gridded feature (default ``0, 1, ...``).

    Example:
        >>> import numpy as np
        >>> g = BoxGrid(edges=((0.0,), (1.0, 2.0)))
        >>> g.n_states, g(np.array([0.5, 1.5])), g.transform(np.array([[-1.0, 3.0]])).tolist()
        (6, 4, [2])
    """

    edges: tuple[tuple[float, ...], ...]
    features: tuple[int, ...] | None = None

    def __post_init__(self) -> None:
        edges = tuple(tuple(float(e) for e in np.atleast_1d(np.asarray(f, dtype=np.float64))) for f in self.edges)
        if not edges:
            raise ValueError("a BoxGrid needs at least one gridded feature")
        for f, e in enumerate(edges):
            if len(e) == 0 or not np.all(np.isfinite(e)) or np.any(np.diff(e) <= 0):
                raise ValueError(f"edges of feature {f} must be finite and strictly increasing, got {e}")
        feats = tuple(range(len(edges))) if self.features is None else tuple(int(i) for i in self.features)
        if len(feats) != len(edges) or len(set(feats)) != len(feats) or min(feats) < 0:
            raise ValueError(f"features must be {len(edges)} distinct column indices >= 0, got {self.features}")
        object.__setattr__(self, "edges", edges)
        object.__setattr__(self, "features", feats)

    @property
    def shape(self) -> tuple[int, ...]:
        """Bins per gridded feature."""
        return tuple(len(e) + 1 for e in self.edges)

    @property
    def n_states(self) -> int:
        """Number of grid cells."""
        return int(np.prod(self.shape))

    @property
    def n_features(self) -> int:
        """Number of gridded features F."""
        return len(self.edges)

    def select(self, obs: np.ndarray) -> np.ndarray:
        """The gridded feature columns of a batch of observations, (N, D) -> (N, F)."""
        obs = np.asarray(obs, dtype=np.float64)
        if obs.ndim != 2 or obs.shape[1] <= max(self.features):
            raise ValueError(
                f"observations must have shape (N, D) with D > {max(self.features)} "
                f"(the grid reads columns {self.features}), got {obs.shape}"
            )
        return obs[:, list(self.features)]

    def transform(self, obs: np.ndarray) -> np.ndarray:
        """Grid cells of a batch of observations, (N, D) -> (N,) int64."""
        x = self.select(obs)
        bins = [np.searchsorted(np.asarray(e), x[:, f], side="right") for f, e in enumerate(self.edges)]
        return np.ravel_multi_index(bins, self.shape).astype(np.int64)

    def __call__(self, obs: Any) -> int:
        """Grid cell of one observation."""
        return int(self.transform(np.asarray(obs, dtype=np.float64).reshape(1, -1))[0])

    def feature_masses(self, mean: np.ndarray, sd: np.ndarray, f: int) -> np.ndarray:
        """Exact mass of ``N(mean, sd²)`` in each bin of feature ``f``: (...,) -> (..., bins)."""
        e = np.asarray(self.edges[f])
        mean = np.asarray(mean, dtype=np.float64)
        cdf = np.empty((*mean.shape, len(e) + 2))
        cdf[..., 0], cdf[..., -1] = 0.0, 1.0  # the outer bins are open to -inf and +inf
        cdf[..., 1:-1] = ndtr((e - mean[..., None]) / np.maximum(np.asarray(sd), MIN_SD)[..., None])
        return np.maximum(np.diff(cdf, axis=-1), 0.0)

    def cell_probabilities(self, mean: np.ndarray, sd: np.ndarray, *, normalize: bool = True) -> np.ndarray:
        """Mass of independent Normals per feature in every grid cell.

        Args:
            mean, sd: Shape (..., F): per-feature means and standard deviations.
            normalize: Divide by the total, removing the rounding of the CDF differences
                (about 1e-16; the hot loop of the sampler skips it).

        Returns:
            Shape (..., n_states), summing to one over the last axis, in cell order.
        """
        mean, sd = np.asarray(mean, dtype=np.float64), np.asarray(sd, dtype=np.float64)
        if mean.shape[-1] != self.n_features or sd.shape != mean.shape:
            raise ValueError(f"mean and sd must have shape (..., {self.n_features}), got {mean.shape} and {sd.shape}")
        joint = self.feature_masses(mean[..., 0], sd[..., 0], 0)
        for f in range(1, self.n_features):
            m = self.feature_masses(mean[..., f], sd[..., f], f)
            joint = (joint[..., :, None] * m[..., None, :]).reshape(*joint.shape[:-1], -1)
        return joint / joint.sum(axis=-1, keepdims=True) if normalize else joint

    def to_json(self) -> dict[str, Any]:
        """JSON-ready description (for policy files)."""
        return {"edges": [list(e) for e in self.edges], "features": list(self.features)}

    @classmethod
    def from_json(cls, desc: Any) -> BoxGrid:
        """Inverse of :meth:`to_json`; raises ValueError on a malformed description."""
        if not isinstance(desc, dict) or "edges" not in desc:
            raise ValueError(f"a BoxGrid description needs 'edges', got {desc!r}")
        try:
            return cls(tuple(tuple(e) for e in desc["edges"]), desc.get("features"))
        except TypeError as err:
            raise ValueError(f"malformed BoxGrid description: {err}") from None


def as_box_grid(discretizer: Any) -> BoxGrid:
    """A :class:`BoxGrid` from a BoxGrid or any product-grid discretizer with ``.edges``.

    Raises:
        TypeError: if ``discretizer`` describes no product grid (no ``edges``).
    """
    if type(discretizer) is BoxGrid:  # a subclass becomes a plain BoxGrid, which is what files hold
        return discretizer
    edges = getattr(discretizer, "edges", None)
    if edges is None:
        raise TypeError(
            "discretizer must be a BoxGrid or have per-feature inner .edges (and optionally .features), "
            f"got {type(discretizer).__name__}"
        )
    grid = BoxGrid(tuple(edges), getattr(discretizer, "features", None))
    n = getattr(discretizer, "n_states", grid.n_states)
    if n != grid.n_states:
        raise ValueError(f"the discretizer has {n} states but its edges define {grid.n_states}")
    return grid
