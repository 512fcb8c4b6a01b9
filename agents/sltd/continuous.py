"""SLTD for continuous states (paper, Appendix "Continuous State").

The dynamics of a continuous state are modeled, per step ``t`` and per (discretized
state, action) cell ``(s, a)``, as a Normal distribution of each next-state feature
``x'_f`` (e.g. log10 viral load and CD4 count), independent across features, with a
Normal-Gamma prior on its mean and precision::

    x'_f | mu, tau ~ N(mu, 1 / tau)
    mu | tau       ~ N(mu0_f, 1 / (kappa0 · tau))
    tau            ~ Gamma(alpha0, rate = beta0_f)

The conjugate posterior after ``n`` observations with mean ``x̄`` and sum of squared
deviations ``M2`` is (Murphy 2007, "Conjugate Bayesian analysis of the Gaussian")::

    kappa' = kappa0 + n
    mu'    = (kappa0 · mu0 + n · x̄) / kappa'
    alpha' = alpha0 + n / 2
    beta'  = beta0 + M2 / 2 + kappa0 · n · (x̄ − mu0)² / (2 · kappa')

(the paper prints the same update with two typos in ``beta'``: an extra factor ``n_t``
on the sum of squares and a 2 in the denominator of the shrinkage term; we use the
standard closed form, which is what the paper's derivation gives).

**Empirical-Bayes prior** (one prior for every (t, s, a), as in the paper): ``mu0_f`` is
the pooled mean of feature ``f`` over all next states in the data, ``kappa0 = 1`` (the
prior mean is worth one observation), ``alpha0 = 1`` and ``beta0_f`` the pooled variance
of the feature, so the prior mean precision ``alpha0 / beta0`` is one over the pooled
variance: an unvisited cell predicts "anywhere the data go", as uncertain as the data.

**From continuous models to grid transitions.** A sampled model ``(mu, tau)`` per cell
and feature is a Normal next-state distribution; its probability mass in every grid
cell is computed exactly with Normal CDFs over the grid's bin edges (outer bins open to
±∞), and the independent features multiply into the joint cell probabilities. So every
posterior sample is a tabular MDP on the discretizer's grid and SLTD's planner
(:func:`agents.sltd.planner.plan`) runs unchanged, with every variant (full, stationary,
one_step) and the K=1 ablation (the posterior-mean model: ``mu'`` and the mean precision
``alpha' / beta'``). Rewards keep the tabular posterior of :mod:`agents.sltd.posterior`
over the discretized cells.

Public entry: :class:`ContinuousSLTD` (``discretizer=`` a :class:`BoxGrid` or any object
with per-feature inner ``edges``, e.g. ``env.unwrapped.discretizer`` of the HIV envs),
whose ``fit`` takes a dataset of Box observations and returns a
:class:`DiscretizedDeferralPolicy`, which maps observations to cells in ``defer(obs, t)``.

Limits: episodes that *terminate* are not modeled (the continuous posterior has no
absorbing state); such data raise a ValueError.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from gymnasium import spaces
from scipy.special import ndtr

from agents.data import EpisodeDataset
from agents.deferral import POLICY_KIND, POLICY_FORMAT_VERSION, DeferralPolicy
from agents.sltd.agent import SLTD
from agents.sltd.planner import PlanResult
from agents.sltd.posterior import (
    MAX_DISCRETE_REWARD_VALUES,
    CategoricalRewards,
    MeanSampler,
    NormalGammaRewards,
    NumpySampler,
    contract_mixtures,
    normal_gamma_rewards,
)
from sltd_envs.core.io import load_npz, save_npz
from sltd_envs.core.policies import check_fit_inputs

#: Samples whose grid masses are materialized at once in :meth:`ContinuousSampler.expected_next`
#: (bounds memory at about CHUNK · S · A · S_next · 8 bytes).
CHUNK = 16
#: Smallest standard deviation used when a Normal is mapped onto the grid [feature units];
#: keeps a degenerate (zero-variance) draw a point mass instead of a division by zero.
MIN_SD = 1e-9


# --- the grid ------------------------------------------------------------------------
@dataclass(frozen=True)
class BoxGrid:
    """A product grid over some columns of a continuous observation.

    Cell index is row-major over the gridded features (the first feature varies
    slowest), with the bins of feature ``f`` defined by its inner ``edges[f]`` (a value
    equal to an edge goes to the upper bin, as ``np.searchsorted(..., side="right")``).
    This is the layout of :class:`sltd_envs.hiv.GridDiscretizer`.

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
        # Rounding of the CDF differences only; the bins partition the real line.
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
    if isinstance(discretizer, BoxGrid):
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


# --- posterior -----------------------------------------------------------------------
@dataclass(frozen=True)
class NormalGammaPrior:
    """One Normal-Gamma prior per feature, shared by every (t, s, a)."""

    mu0: np.ndarray  #: (F,)
    kappa0: float
    alpha0: float
    beta0: np.ndarray  #: (F,)

    @classmethod
    def empirical(cls, x: np.ndarray) -> NormalGammaPrior:
        """Empirical-Bayes prior from the pooled next-state features ``x`` (N, F) (see module doc)."""
        x = np.asarray(x, dtype=np.float64)
        mu0 = x.mean(axis=0) if len(x) else np.zeros(x.shape[1])
        var = x.var(axis=0) if len(x) > 1 else np.ones(x.shape[1])
        return cls(mu0=mu0, kappa0=1.0, alpha0=1.0, beta0=np.maximum(var, 1e-12))


def normal_gamma_update(
    x: np.ndarray, group: np.ndarray, n_groups: int, prior: NormalGammaPrior
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Conjugate Normal-Gamma posterior of each group's features.

    Args:
        x: Observations, shape (N, F).
        group: Group index of each observation in ``[0, n_groups)``, shape (N,).
        n_groups: Number of groups G.
        prior: The shared prior.

    Returns:
        ``(mu, kappa, alpha, beta)``, each of shape (G, F) (kappa and alpha broadcast).
    """
    x = np.asarray(x, dtype=np.float64)
    F = x.shape[1]
    n = np.bincount(group, minlength=n_groups).astype(np.float64)[:, None]
    tot = np.stack([np.bincount(group, weights=x[:, f], minlength=n_groups) for f in range(F)], axis=1)
    mean = np.divide(tot, n, out=np.broadcast_to(prior.mu0, tot.shape).copy(), where=n > 0)
    dev = x - mean[group]
    m2 = np.stack([np.bincount(group, weights=dev[:, f] ** 2, minlength=n_groups) for f in range(F)], axis=1)
    kappa = prior.kappa0 + n
    mu = (prior.kappa0 * prior.mu0 + n * mean) / kappa
    alpha = prior.alpha0 + n / 2.0
    beta = prior.beta0 + 0.5 * m2 + prior.kappa0 * n * (mean - prior.mu0) ** 2 / (2.0 * kappa)
    return mu, np.broadcast_to(kappa, mu.shape).copy(), np.broadcast_to(alpha, mu.shape).copy(), beta


@dataclass(frozen=True)
class ContinuousPosterior:
    """Normal-Gamma dynamics per (t, cell, action, feature) and tabular rewards per (t, cell, action).

    It offers the posterior interface the samplers and :func:`agents.sltd.planner.plan`
    read: ``n_states``, ``n_actions``, ``n_next`` (= ``n_states``: no terminal state),
    ``model_step(t)``, ``mean_transitions(t)``, ``mean_rewards(t)`` and ``rewards``.

    Attributes:
        mu, kappa, alpha, beta: Posterior parameters, shape (Tm, S, A, F).
        rewards: Reward posterior over cells (as in :class:`~agents.sltd.posterior.TabularPosterior`).
        grid: The grid the models are mapped onto.
        prior: The empirical-Bayes prior used.
        horizon: T.
        stationary: Whether one model serves every step.
    """

    mu: np.ndarray
    kappa: np.ndarray
    alpha: np.ndarray
    beta: np.ndarray
    rewards: CategoricalRewards | NormalGammaRewards
    grid: BoxGrid
    prior: NormalGammaPrior
    horizon: int
    stationary: bool

    @property
    def n_states(self) -> int:
        """Grid cells S."""
        return self.mu.shape[1]

    @property
    def n_actions(self) -> int:
        """Actions A."""
        return self.mu.shape[2]

    @property
    def n_next(self) -> int:
        """Next-state columns: S (episodes never terminate here)."""
        return self.n_states

    @property
    def has_terminal(self) -> bool:
        """Always False: no absorbing terminal state is modeled."""
        return False

    def model_step(self, t: int) -> int:
        """Index of the model that governs step ``t``."""
        return 0 if self.stationary else t

    def mean_transitions(self, t: int) -> np.ndarray:
        """Grid transitions of the posterior-mean model (``mu'``, mean precision), (S, A, S)."""
        m = self.model_step(t)
        sd = np.sqrt(self.beta[m] / self.alpha[m])
        return self.grid.cell_probabilities(self.mu[m], sd)

    def mean_rewards(self, t: int) -> np.ndarray:
        """Posterior-mean expected rewards, (S, A)."""
        return self.rewards.mean(self.model_step(t))

    @classmethod
    def from_dataset(
        cls,
        data: EpisodeDataset,
        grid: BoxGrid,
        *,
        n_actions: int | None = None,
        reward_prior: float | None = None,
        reward_model: str = "auto",
        stationary: bool = False,
    ) -> ContinuousPosterior:
        """Discretize the states, collect next-state features per cell, form the posterior.

        Raises:
            ValueError: for non-Box observations, terminating episodes, or observations
                with fewer columns than the grid reads.
        """
        if not isinstance(data.observation_space, spaces.Box):
            raise ValueError(
                f"the continuous posterior needs Box observations, got {type(data.observation_space).__name__}"
            )
        tr = data.transitions()
        if np.any(tr["terminated"]):
            raise ValueError("the continuous posterior does not model terminating episodes (no absorbing state)")
        T, S = data.horizon, grid.n_states
        A = data.n_actions if n_actions is None else n_actions
        s = grid.transform(tr["obs"].reshape(len(tr["t"]), -1))
        x2 = grid.select(tr["next_obs"].reshape(len(tr["t"]), -1))
        a = tr["action"] - data.action_space.start
        Tm = 1 if stationary else T
        m = np.zeros_like(tr["t"]) if stationary else tr["t"]
        prior = NormalGammaPrior.empirical(x2)
        group = np.ravel_multi_index((m, s, a), (Tm, S, A))
        mu, kappa, alpha, beta = (
            v.reshape(Tm, S, A, grid.n_features) for v in normal_gamma_update(x2, group, Tm * S * A, prior)
        )
        rewards = _reward_posterior(tr["reward"], m, s, a, (Tm, S, A), reward_prior, reward_model)
        return cls(mu, kappa, alpha, beta, rewards, grid, prior, T, stationary)


def _reward_posterior(r, m, s, a, shape, reward_prior, reward_model):
    """The reward posterior of :meth:`TabularPosterior.from_dataset`, on grid cells."""
    values = np.unique(r)
    if reward_model == "auto":
        reward_model = "categorical" if len(values) <= MAX_DISCRETE_REWARD_VALUES else "normal_gamma"
    if reward_model == "categorical":
        if len(values) == 0:
            values = np.zeros(1)
        rc = np.zeros((*shape, len(values)))
        np.add.at(rc, (m, s, a, np.searchsorted(values, r)), 1.0)
        pseudo = 1.0 / len(values) if reward_prior is None else reward_prior
        return CategoricalRewards(values, rc + pseudo)
    if reward_model == "normal_gamma":
        return normal_gamma_rewards(r, m, s, a, shape)
    raise ValueError(f"reward_model must be 'auto', 'categorical' or 'normal_gamma', got {reward_model!r}")


# --- sampler -------------------------------------------------------------------------
class ContinuousSampler(NumpySampler):
    """Posterior draws of Normal dynamics, mapped onto the grid, with the sampler interface.

    Per (step, sample, cell, action, feature): ``tau ~ Gamma(alpha', rate beta')``,
    ``mu ~ N(mu', 1 / (kappa' tau))``; the sampled next-state law ``N(mu, 1/tau)`` is
    mapped onto the grid (:meth:`BoxGrid.cell_probabilities`). Draws for a step are
    reproducible (one generator per (kind, step), as :class:`NumpySampler`), rewards are
    drawn as in :class:`NumpySampler`, and :meth:`expected_next` works in chunks of
    :data:`CHUNK` samples, so the (K, S, A, S) array is never held at once.

    Args:
        posterior: A :class:`ContinuousPosterior`.
        n_samples: K.
        seed: Seed sequence of this bootstrap's draws.
    """

    def _params(self, t: int) -> tuple[np.ndarray, np.ndarray]:
        """Sampled means and standard deviations, each (K, S, A, F)."""
        m = self.posterior.model_step(t)
        key = ("theta", m)
        if key in self._cache:
            return self._cache[key]
        p = self.posterior
        rng = self._rng(3, m)
        K = self.n_samples
        shape = (K, *p.mu[m].shape)
        tau = rng.standard_gamma(np.broadcast_to(p.alpha[m], shape)) / p.beta[m]
        tau = np.maximum(tau, np.finfo(float).tiny)
        mean = p.mu[m] + rng.standard_normal(shape) / np.sqrt(p.kappa[m] * tau)
        out = (mean, 1.0 / np.sqrt(tau))
        self._cache[key] = out  # small (K·S·A·F); reused by transitions and expected_next
        return out

    def transitions(self, t: int) -> np.ndarray:
        """(K, S, A, S) grid transitions of the K sampled models at step ``t``."""
        mean, sd = self._params(t)
        return self.posterior.grid.cell_probabilities(mean, sd)

    def expected_next(self, t: int, values: np.ndarray) -> np.ndarray:
        """``(G, K, S, A)`` expected next values from ``values`` of shape (G, K, S)."""
        mean, sd = self._params(t)
        K, S, A, _ = mean.shape
        G, J = values.shape[0], values.shape[2]
        out = np.empty((G, K, S, A))
        for k0 in range(0, K, CHUNK):
            P = self.posterior.grid.cell_probabilities(mean[k0 : k0 + CHUNK], sd[k0 : k0 + CHUNK], normalize=False)
            kc = P.shape[0]
            # One BLAS matmul per sample: (S·A, J) @ (J, G).
            res = P.reshape(kc, S * A, J) @ values[:, k0 : k0 + CHUNK].transpose(1, 2, 0)
            out[:, k0 : k0 + CHUNK] = res.transpose(2, 0, 1).reshape(G, kc, S, A)
        if not self.posterior.stationary:
            self._cache.pop(("theta", self.posterior.model_step(t)), None)  # one step at a time
        return out

    def policy_expected_next(self, t: int, values: np.ndarray, policies: np.ndarray) -> np.ndarray:
        """``(P, G, K, S)`` policy-averaged expected next values, in chunks of samples."""
        mean, sd = self._params(t)
        K, S, A, _ = mean.shape
        G = values.shape[0]
        out = np.empty((policies.shape[0], G, K, S))
        for k0 in range(0, K, CHUNK):
            P = self.posterior.grid.cell_probabilities(mean[k0 : k0 + CHUNK], sd[k0 : k0 + CHUNK], normalize=False)
            mixed = np.einsum("ksaj,psa->kpsj", P, policies)
            out[:, :, k0 : k0 + CHUNK] = contract_mixtures(mixed, values[:, k0 : k0 + CHUNK])
        if not self.posterior.stationary:
            self._cache.pop(("theta", self.posterior.model_step(t)), None)  # one step at a time
        return out


# --- deferral policy on observations ---------------------------------------------------
class DiscretizedDeferralPolicy(DeferralPolicy):
    """A :class:`~agents.DeferralPolicy` over grid cells that acts on continuous observations.

    ``defer(obs, t)`` maps a Box observation through :attr:`grid` (an integer is taken
    as a cell index already, so the policy also serves the grid variant of an env).
    :meth:`save` writes the grid's edges into the JSON metadata (no pickle);
    :meth:`load` restores them, and :meth:`DeferralPolicy.load` still reads the file as a
    plain tabular policy.

    Args:
        grid: The discretizer (a :class:`BoxGrid` or anything :func:`as_box_grid` takes).
        *args, **kwargs: As :class:`~agents.DeferralPolicy`.
    """

    def __init__(self, grid: Any, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.grid = as_box_grid(grid)
        if self.grid.n_states != self.n_states:
            raise ValueError(f"the grid has {self.grid.n_states} cells but the policy {self.n_states} states")

    def _cells(self, obs: Any) -> np.ndarray:
        arr = np.asarray(obs)
        if arr.ndim == 0 or (arr.ndim == 1 and np.issubdtype(arr.dtype, np.integer)):
            return arr.astype(np.int64)
        return self.grid.transform(arr.reshape(-1, arr.shape[-1]) if arr.ndim > 1 else arr.reshape(1, -1))

    def defer(self, obs: Any, t: int) -> bool:
        """Whether to hand step ``t`` to the expert, for a Box observation (or a cell index)."""
        return super().defer(int(self._cells(obs).reshape(-1)[0]), t)

    def defer_batch(self, obs: np.ndarray, t: np.ndarray) -> np.ndarray:
        """Vectorized :meth:`defer` for (N, D) observations or (N,) cells."""
        return super().defer_batch(self._cells(obs), t)

    def save(self, path: str | os.PathLike) -> Path:
        """Write ``.npz`` + JSON metadata, the grid included (never pickle)."""
        arrays = {"probabilities": self.probabilities, "decisions": self.decisions}
        arrays.update({f"extra_{k}": v for k, v in self.arrays.items()})
        meta = {
            "threshold": self.threshold,
            "method": self.method,
            "params": self.params,
            "permanent": self.permanent,
            "discretizer": self.grid.to_json(),
        }
        return save_npz(path, arrays, meta, kind=POLICY_KIND, version=POLICY_FORMAT_VERSION)

    @classmethod
    def load(cls, path: str | os.PathLike) -> DiscretizedDeferralPolicy:
        """Read a policy written by :meth:`save`.

        Raises:
            ValueError: for a corrupt file, a wrong version or a file without a grid.
        """
        base = DeferralPolicy.load(path)
        _, meta = load_npz(path, kind=POLICY_KIND, version=POLICY_FORMAT_VERSION)
        if "discretizer" not in meta:
            raise ValueError(f"{path} has no discretizer: load it with DeferralPolicy.load")
        return cls(
            BoxGrid.from_json(meta["discretizer"]),
            base.probabilities,
            base.decisions,
            threshold=base.threshold,
            method=base.method,
            params=base.params,
            arrays=base.arrays,
            permanent=base.permanent,
        )

    def __eq__(self, other: object) -> bool:
        same = super().__eq__(other)
        if same is NotImplemented or not same:
            return same
        return not isinstance(other, DiscretizedDeferralPolicy) or other.grid == self.grid


# --- the agent -----------------------------------------------------------------------
class ContinuousSLTD(SLTD):
    """SLTD on continuous (Box) observations through a grid discretizer.

    The posterior is a :class:`ContinuousPosterior` (Normal-Gamma dynamics per step,
    cell, action and feature; see the module docstring), each posterior sample is mapped
    onto the grid, and the planner and every other choice are those of
    :class:`~agents.SLTD` (pooled bootstraps, charged future costs, variants, K=1
    ablation on the posterior-mean model). The target and expert are tabular policies
    over the grid's cells (``.table`` of shape (T, S, A), e.g. ``.tabular`` of the HIV
    envs' :class:`~sltd_envs.hiv.policies.DiscretizedPolicy`).

    Args:
        discretizer: A :class:`BoxGrid`, or a product-grid discretizer with per-feature
            inner ``edges`` (and ``features``), such as ``env.unwrapped.discretizer`` of
            the HIV envs. Required.
        *args, **kwargs: As :class:`~agents.SLTD` (``prior`` is unused: it is the
            Dirichlet pseudo-count of the discrete posterior); ``sampler`` may be
            ``"auto"`` or ``"numpy"`` (draws are numpy's).

    Example:
        >>> import gymnasium as gym, sltd_envs
        >>> from agents import collect
        >>> from agents.sltd import ContinuousSLTD
        >>> env = gym.make("sltd/HIV-CaseI-v0")
        >>> u = env.unwrapped
        >>> data = collect(env, u.expert_policy, n_episodes=4, seed=0)
        >>> agent = ContinuousSLTD(discretizer=u.discretizer, cost=0.1, n_samples=4, n_bootstraps=1, seed=0)
        >>> g = agent.fit(data, u.target_policy.tabular, u.expert_policy.tabular)
        >>> g.probabilities.shape, isinstance(g.defer(data.observations[0], 0), bool)
        ((28, 100), True)
    """

    def __init__(self, *args: Any, discretizer: Any = None, **kwargs: Any) -> None:
        if discretizer is None:
            raise TypeError("ContinuousSLTD needs a discretizer (a BoxGrid or an object with per-feature .edges)")
        if kwargs.get("sampler", "auto") not in ("auto", "numpy"):
            raise ValueError("ContinuousSLTD draws with numpy: sampler must be 'auto' or 'numpy'")
        super().__init__(*args, **kwargs)
        self.grid = as_box_grid(discretizer)

    def _prepare(self, dataset: EpisodeDataset, target_policy: Any, expert_policy: Any):
        if not isinstance(dataset, EpisodeDataset):
            raise TypeError(f"dataset must be an EpisodeDataset, got {type(dataset).__name__}")
        if not isinstance(dataset.observation_space, spaces.Box):
            raise ValueError(
                "ContinuousSLTD needs Box observations; use SLTD for Discrete ones, got "
                f"{type(dataset.observation_space).__name__}"
            )
        obs_dim = int(np.prod(dataset.observation_space.shape))
        if obs_dim <= max(self.grid.features):
            raise ValueError(
                f"the discretizer reads observation columns {self.grid.features} but the dataset's "
                f"observations have {obs_dim} column(s)"
            )
        target, expert = check_fit_inputs(dataset, target_policy, expert_policy, n_states=self.grid.n_states)
        root = np.random.SeedSequence(self.seed)
        boot_seq, sample_seq = root.spawn(2)
        boot_rng = np.random.default_rng(boot_seq)
        datasets = (
            [dataset] if self.n_bootstraps == 1 else [dataset.bootstrap(boot_rng) for _ in range(self.n_bootstraps)]
        )
        posteriors = [
            ContinuousPosterior.from_dataset(
                d,
                self.grid,
                n_actions=dataset.n_actions,
                reward_prior=self.reward_prior,
                reward_model=self.reward_model,
                stationary=self.variant == "stationary",
            )
            for d in datasets
        ]
        return target, expert, posteriors, sample_seq

    def _sampler(self, posterior: ContinuousPosterior, b: int, seeds: np.random.SeedSequence):
        if self.n_samples == 1:
            return MeanSampler(posterior)
        child = np.random.SeedSequence(seeds.entropy, spawn_key=(*seeds.spawn_key, b))
        return ContinuousSampler(posterior, self.n_samples, child)

    def _policy(self, res: PlanResult, i: int, pair: tuple[float, float]) -> DiscretizedDeferralPolicy:
        base = super()._policy(res, i, pair)
        return DiscretizedDeferralPolicy(
            self.grid,
            base.probabilities,
            base.decisions,
            threshold=base.threshold,
            method=base.method,
            params={**base.params, "discretizer": self.grid.to_json(), "dynamics": "normal_gamma"},
            arrays=base.arrays,
        )

    def __repr__(self) -> str:
        return super().__repr__().replace("SLTD(", "ContinuousSLTD(", 1)
