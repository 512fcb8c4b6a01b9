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
from typing import Any, ClassVar

import numpy as np
from gymnasium import spaces

from agents.data import EpisodeDataset
from agents.deferral import DeferralPolicy
from agents.sltd.agent import SLTD, resolve_reward_inputs
from agents.sltd.posterior import (
    CategoricalRewards,
    NormalGammaPrior,
    NormalGammaRewards,
    NumpySampler,
    StepPosterior,
    check_reward_inputs,
    contract_mixtures,
    normal_gamma_update,
    reward_posterior,
)
from sltd_envs.core.discretize import BoxGrid, as_box_grid
from sltd_envs.core.policies import check_fit_inputs

#: Samples whose grid masses are materialized at once in :meth:`ContinuousSampler.expected_next`
#: (bounds memory at about CHUNK · S · A · S_next · 8 bytes).
CHUNK = 16


# --- posterior -----------------------------------------------------------------------
@dataclass(frozen=True)
class ContinuousPosterior(StepPosterior):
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
        reward_inputs: As :class:`~agents.sltd.posterior.TabularPosterior`'s; with
            ``"next_state"`` the reward cells are the grid cells of ``s_{t+1}``.
    """

    _cells: ClassVar[str] = "mu"
    mu: np.ndarray
    kappa: np.ndarray
    alpha: np.ndarray
    beta: np.ndarray
    rewards: CategoricalRewards | NormalGammaRewards
    grid: BoxGrid
    prior: NormalGammaPrior
    horizon: int
    stationary: bool
    reward_inputs: str = "state_action"

    def __post_init__(self) -> None:
        check_reward_inputs(self.reward_inputs)

    @property
    def n_next(self) -> int:
        """Next-state columns: S (episodes never terminate here)."""
        return self.n_states

    def mean_rewards(self, t: int) -> np.ndarray:
        """Posterior-mean expected rewards (S, A); through the mean grid transitions for ``"next_state"``."""
        r = self.rewards.mean(self.model_step(t))
        if self.reward_inputs == "next_state":
            return self.mean_transitions(t) @ r[:, 0]
        return r

    def mean_transitions(self, t: int) -> np.ndarray:
        """Grid transitions of the posterior-mean model (``mu'``, mean precision), (S, A, S)."""
        m = self.model_step(t)
        sd = np.sqrt(self.beta[m] / self.alpha[m])
        return self.grid.cell_probabilities(self.mu[m], sd)

    @classmethod
    def from_dataset(
        cls,
        data: EpisodeDataset,
        grid: BoxGrid,
        *,
        n_actions: int | None = None,
        reward_prior: float | str | None = None,
        reward_model: str = "auto",
        stationary: bool = False,
        reward_inputs: str = "state_action",
    ) -> ContinuousPosterior:
        """Discretize the states, collect next-state features per cell, form the posterior.

        ``reward_prior`` and ``reward_inputs`` are those of
        :meth:`~agents.sltd.posterior.TabularPosterior.from_dataset`.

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
        check_reward_inputs(reward_inputs)
        if reward_inputs == "next_state":
            cells, shape = (m, grid.transform(tr["next_obs"].reshape(len(tr["t"]), -1)), np.zeros_like(a)), (Tm, S, 1)
        else:
            cells, shape = (m, s, a), (Tm, S, A)
        rewards = reward_posterior(
            tr["reward"], cells, shape, reward_prior, reward_model, pool_actions=reward_inputs != "state_action"
        )
        return cls(mu, kappa, alpha, beta, rewards, grid, prior, T, stationary, reward_inputs)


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

    def _chunks(self, t: int):
        """``(samples, grid transitions)`` per :data:`CHUNK` samples; the step's draws are dropped after."""
        mean, sd = self._params(t)
        for k0 in range(0, self.n_samples, CHUNK):
            k = slice(k0, k0 + CHUNK)
            yield k, self.posterior.grid.cell_probabilities(mean[k], sd[k], normalize=False)
        if not self.posterior.stationary:
            self._cache.pop(("theta", self.posterior.model_step(t)), None)  # one step at a time

    def expected_next(self, t: int, values: np.ndarray) -> np.ndarray:
        """``(G, K, S, A)`` expected next values from ``values`` of shape (G, K, S)."""
        K, S, A = self.n_samples, self.posterior.n_states, self.posterior.n_actions
        G, J = values.shape[0], values.shape[2]
        out = np.empty((G, K, S, A))
        for k, P in self._chunks(t):
            # One BLAS matmul per sample: (S·A, J) @ (J, G).
            res = P.reshape(P.shape[0], S * A, J) @ values[:, k].transpose(1, 2, 0)
            out[:, k] = res.transpose(2, 0, 1).reshape(G, P.shape[0], S, A)
        return out

    def policy_expected_next(self, t: int, values: np.ndarray, policies: np.ndarray) -> np.ndarray:
        """``(P, G, K, S)`` policy-averaged expected next values, in chunks of samples."""
        out = np.empty((policies.shape[0], values.shape[0], self.n_samples, self.posterior.n_states))
        for k, P in self._chunks(t):
            out[:, :, k] = contract_mixtures(np.einsum("ksaj,psa->kpsj", P, policies), values[:, k])
        return out


# --- deferral policy on observations ---------------------------------------------------
class DiscretizedDeferralPolicy(DeferralPolicy):
    """A :class:`~agents.DeferralPolicy` over grid cells that acts on continuous observations.

    ``defer(obs, t)`` maps a Box observation through :attr:`grid` (an integer is taken
    as a cell index already, so the policy also serves the grid variant of an env).
    :meth:`save` writes the grid's edges into the JSON metadata (no pickle);
    :meth:`load` restores them (a file without a grid raises ValueError), and
    :meth:`DeferralPolicy.load` still reads the file as a plain tabular policy.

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

    def _metadata(self) -> dict[str, Any]:
        return {**super()._metadata(), "discretizer": self.grid.to_json()}

    @classmethod
    def _from_file(
        cls, path: str | os.PathLike, meta: dict[str, Any], *args: Any, **kwargs: Any
    ) -> DiscretizedDeferralPolicy:
        if "discretizer" not in meta:
            raise ValueError(f"{path} has no discretizer: load it with DeferralPolicy.load")
        return cls(BoxGrid.from_json(meta["discretizer"]), *args, **kwargs)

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
        if self.unidentified != "prior":
            # agents.identifiability counts Discrete observations; a grid version is not written yet.
            raise ValueError("ContinuousSLTD supports unidentified='prior' only")
        if self.support != "dense":
            raise ValueError("ContinuousSLTD supports support='dense' only")
        self.grid = as_box_grid(discretizer)

    def _check_inputs(self, dataset: EpisodeDataset, target_policy: Any, expert_policy: Any):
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
        return check_fit_inputs(dataset, target_policy, expert_policy, n_states=self.grid.n_states)

    def _posterior(self, data: EpisodeDataset, terminal: bool) -> ContinuousPosterior:
        del terminal  # the continuous posterior rejects terminating episodes instead
        return ContinuousPosterior.from_dataset(
            data,
            self.grid,
            reward_prior=self.reward_prior,
            reward_model=self.reward_model,
            stationary=self.variant == "stationary",
            reward_inputs=resolve_reward_inputs(self.reward_inputs, data),
        )

    def _draw_sampler(self, posterior: ContinuousPosterior, b: int, seed: np.random.SeedSequence):
        return ContinuousSampler(posterior, self.n_samples, seed)

    def _policy(self, point: tuple[float, ...], *args: Any, **kwargs: Any) -> DiscretizedDeferralPolicy:
        extra = {"discretizer": self.grid.to_json(), "dynamics": "normal_gamma", **kwargs.pop("params", {})}
        return super()._policy(point, self.grid, *args, policy=DiscretizedDeferralPolicy, params=extra, **kwargs)
