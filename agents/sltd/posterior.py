"""Posterior over per-step tabular MDPs (the "posterior" layer of SLTD).

For every step ``t`` (or once, pooled over steps, for the stationary variant):

* transitions: ``P_t(. | s, a) ~ Dir(prior + N_t(s, a, .))`` from the transition counts
  at ``t`` (Appendix "Bayesian RL for Dynamics and Rewards Estimation");
* rewards: for discrete rewards, a Dirichlet over the observed reward *values*,
  ``w_t(s, a) ~ Dir(alpha_0 + C_t(s, a, .))`` with expected reward ``w . values``, whose
  prior ``alpha_0`` is centred on the state's rewards pooled over actions (see
  :func:`reward_posterior`); otherwise a Normal-Gamma posterior over the mean and
  precision of the reward. What the reward depends on (``reward_inputs``) sets the
  cells: (t, s, a), (t, s) pooled over actions, or (t, s') for the landing state, whose
  expected reward enters the DP through the sampled transition (``sum_s' P_k rho_k``).

Episodes that *terminate* (rather than truncate) move into an extra absorbing state
with zero reward, appended as index ``S``; every row's prior includes it, so an
unvisited (s, a, t) keeps some chance of ending the episode.

Samplers turn a posterior into what the planner consumes, per bootstrap and step:
expected rewards ``R_k(s, a)`` and expected next values ``sum_s' P_k(s' | s, a) V(s')``
for K sampled models. Three samplers share one interface:

* :class:`MeanSampler`: the posterior-mean model (the paper's K=1 ablation);
* :class:`NumpySampler`: exact draws with numpy's gamma sampler (always available,
  and the one the loop oracle reads samples from);
* :class:`NumbaSampler`: the same distribution from fused multi-threaded kernels.

Both draw a Dirichlet row as normalised gamma variates, except rows with tiny pseudo-counts
(summing below :data:`LOG_SPACE_BELOW`), which are drawn in log space
(:func:`log_space_dirichlet`): exact for every pseudo-count > 0, with no retry loop.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from agents.data import EpisodeDataset
from agents.sltd import _kernels

#: Up to this many distinct reward values, rewards are treated as discrete.
MAX_DISCRETE_REWARD_VALUES = 16


@dataclass(frozen=True)
class CategoricalRewards:
    """Dirichlet posterior over observed reward values per (t, s, a)."""

    values: np.ndarray  #: (V,) the distinct observed rewards
    alpha: np.ndarray  #: (Tm, S, A, V) posterior pseudo-counts
    #: One reward model per cell shared by every action (``alpha`` is then the same along
    #: the action axis, and samplers draw it once per cell and broadcast it).
    pooled: bool = False

    def __post_init__(self) -> None:
        check_pseudo_counts(self.alpha, "reward pseudo-counts")

    def mean(self, m: int) -> np.ndarray:
        """Posterior-mean expected reward for model step ``m``, shape (S, A)."""
        a = self.alpha[m]
        return (a @ self.values) / a.sum(axis=-1)


@dataclass(frozen=True)
class NormalGammaRewards:
    """Normal-Gamma posterior over the reward mean per (t, s, a)."""

    mu: np.ndarray  #: (Tm, S, A)
    kappa: np.ndarray  #: (Tm, S, A)
    shape: np.ndarray  #: (Tm, S, A)
    rate: np.ndarray  #: (Tm, S, A)
    pooled: bool = False  #: as :attr:`CategoricalRewards.pooled`

    def mean(self, m: int) -> np.ndarray:
        """Posterior-mean expected reward for model step ``m``, shape (S, A)."""
        return self.mu[m]


class StepPosterior:
    """What every posterior shares: sizes, the model of each step and the mean rewards.

    Subclasses are frozen dataclasses with ``rewards``, ``horizon``, ``stationary`` and
    ``n_next``, and a parameter array, named by :attr:`_cells`, whose leading axes are (Tm, S, A).
    """

    _cells: ClassVar[str]

    @property
    def n_states(self) -> int:
        """Number of (non-terminal) states S."""
        return getattr(self, self._cells).shape[1]

    @property
    def n_actions(self) -> int:
        """Number of actions A."""
        return getattr(self, self._cells).shape[2]

    @property
    def has_terminal(self) -> bool:
        """Whether an absorbing terminal state is appended (never for the continuous posterior)."""
        return self.n_next == self.n_states + 1

    def model_step(self, t: int) -> int:
        """Index of the model that governs step ``t``."""
        return 0 if self.stationary else t

    def mean_rewards(self, t: int) -> np.ndarray:
        """Posterior-mean expected rewards ``R_t``, shape (S, A)."""
        return self.rewards.mean(self.model_step(t))


@dataclass(frozen=True)
class TabularPosterior(StepPosterior):
    """Conjugate posterior over a (possibly stationary) sequence of tabular MDPs.

    Attributes:
        alpha: Dirichlet pseudo-counts, shape (Tm, S, A, S_next); ``Tm = T`` per step or
            ``1`` pooled; ``S_next = S + 1`` when an absorbing terminal state is modeled.
        rewards: The reward posterior.
        horizon: T.
        stationary: Whether one model serves every step.
        reward_inputs: What the step reward depends on (see :data:`REWARD_INPUTS`). With
            ``"next_state"`` the reward cells are the landing states: ``rewards`` has shape
            (Tm, S_next, 1[, V]), ``rho_t(s')`` is the expected reward of a step ``t`` that
            lands in ``s'`` (the terminal index collects the terminating steps), and the
            expected reward of (s, a) is ``sum_s' P_t(s' | s, a) rho_t(s')`` under the same
            transition model (:meth:`mean_rewards` for the mean model, the samplers'
            ``rewards`` for each drawn one).
    """

    _cells: ClassVar[str] = "alpha"
    alpha: np.ndarray
    rewards: CategoricalRewards | NormalGammaRewards
    horizon: int
    stationary: bool
    reward_inputs: str = "state_action"

    def __post_init__(self) -> None:
        check_pseudo_counts(self.alpha, "transition pseudo-counts")
        check_reward_inputs(self.reward_inputs)

    def mean_rewards(self, t: int) -> np.ndarray:
        """Posterior-mean expected rewards ``R_t``, shape (S, A).

        With ``reward_inputs="next_state"`` it is ``P̄_t rhō_t``, the mean landing reward
        averaged over the mean model's next states.
        """
        r = self.rewards.mean(self.model_step(t))
        if self.reward_inputs == "next_state":
            return self.mean_transitions(t) @ r[:, 0]
        return r

    @property
    def n_next(self) -> int:
        """S, or S + 1 with the absorbing terminal state."""
        return self.alpha.shape[3]

    def mean_transitions(self, t: int) -> np.ndarray:
        """Posterior-mean ``P_t``, shape (S, A, S_next)."""
        a = self.alpha[self.model_step(t)]
        return a / a.sum(axis=-1, keepdims=True)

    @classmethod
    def from_dataset(
        cls,
        data: EpisodeDataset,
        *,
        prior: float = 1.0,
        reward_prior: float | None = None,
        reward_model: str = "auto",
        stationary: bool = False,
        terminal: bool | None = None,
        reward_inputs: str = "state_action",
    ) -> TabularPosterior:
        """Count the batch data and form the conjugate posterior.

        Args:
            data: Episodes with Discrete observations.
            prior: Dirichlet pseudo-count added to every next-state entry.
            reward_prior: The categorical reward prior (see :func:`reward_posterior`):
                ``None`` or ``"pooled"`` (one pseudo-observation centred on the cell's
                reward distribution pooled over actions), ``"perks"`` (``1 / V`` per value,
                0.1.0's default) or a pseudo-count per value.
            reward_model: ``"categorical"``, ``"normal_gamma"`` or ``"auto"`` (categorical
                when at most 16 distinct reward values occur).
            stationary: Pool all steps into one model.
            terminal: Model the absorbing terminal state; ``None`` does so when ``data``
                has terminations. Bootstrap resamples pass the full dataset's answer so
                that every resample's posterior has the same state space.
            reward_inputs: ``"state_action"`` (a reward model per (t, s, a)), ``"state"``
                (one per (t, s), pooled over actions) or ``"next_state"`` (one per step and
                landing state s_{t+1}); see the class docstring.

        Raises:
            ValueError: for an unknown ``reward_inputs`` or ``reward_prior``.
        """
        check_reward_inputs(reward_inputs)
        if isinstance(prior, str) or not np.isscalar(prior):
            raise TypeError(
                f"prior must be a number here, got {prior!r}; for SLTD(prior='eb') pass the fitted agent's "
                "prior_ (the pseudo-count the evidence chose)"
            )
        T, S, A = data.horizon, data.n_states, data.n_actions
        tr = data.transitions()
        t = tr["t"]
        s = tr["obs"] - data.observation_space.start
        a = tr["action"] - data.action_space.start
        s2 = tr["next_obs"] - data.observation_space.start
        has_terminal = bool(np.any(tr["terminated"])) if terminal is None else bool(terminal)
        n_next = S + 1 if has_terminal else S
        s2 = np.where(tr["terminated"], S, s2) if has_terminal else s2
        Tm = 1 if stationary else T
        m = np.zeros_like(t) if stationary else t
        counts = np.zeros((Tm, S, A, n_next))
        np.add.at(counts, (m, s, a, s2), 1.0)
        alpha = counts + prior
        if reward_inputs == "next_state":
            cells, shape = (m, s2, np.zeros_like(a)), (Tm, n_next, 1)
        else:
            cells, shape = (m, s, a), (Tm, S, A)
        rewards = reward_posterior(
            tr["reward"], cells, shape, reward_prior, reward_model, pool_actions=reward_inputs != "state_action"
        )
        return cls(alpha=alpha, rewards=rewards, horizon=T, stationary=stationary, reward_inputs=reward_inputs)


#: What a step's reward may depend on: the state (``r(s_t)``), the state and action
#: (``r(s_t, a_t)``, the general case) or the state it leads to (``r(s_{t+1})``).
REWARD_INPUTS = ("state", "state_action", "next_state")
#: The named categorical reward priors (:func:`reward_posterior`).
REWARD_PRIORS = ("pooled", "perks")


def check_reward_inputs(value: object) -> str:
    """``value`` if it is one of :data:`REWARD_INPUTS`.

    Raises:
        TypeError: for a value that is not a string.
        ValueError: for an unknown string.
    """
    if not isinstance(value, str):
        raise TypeError(f"reward_inputs must be a string, one of {REWARD_INPUTS}, got {type(value).__name__}")
    if value not in REWARD_INPUTS:
        raise ValueError(f"reward_inputs must be one of {REWARD_INPUTS}, got {value!r}")
    return value


def check_reward_prior(value: object) -> float | str | None:
    """``None``, one of :data:`REWARD_PRIORS` or a finite pseudo-count > 0.

    Raises:
        TypeError: for a value of another type (a bool included).
        ValueError: for an unknown name or a pseudo-count that is not finite and > 0.
    """
    if value is None:
        return None
    if isinstance(value, str):
        if value not in REWARD_PRIORS:
            raise ValueError(f"reward_prior must be None, one of {REWARD_PRIORS} or a number > 0, got {value!r}")
        return value
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise TypeError(f"reward_prior must be None, one of {REWARD_PRIORS} or a number, got {type(value).__name__}")
    x = float(value)
    if not np.isfinite(x) or x <= 0:
        raise ValueError(f"prior and reward_prior must be > 0, got reward_prior={value}")
    return x


def reward_posterior(
    r: np.ndarray,
    cells: tuple[np.ndarray, ...],
    shape: tuple[int, ...],
    prior: float | str | None,
    model: str,
    *,
    pool_actions: bool = False,
) -> CategoricalRewards | NormalGammaRewards:
    """The reward posterior of every posterior, per (model step, state or grid cell, action).

    ``cells`` are the ``(m, s, a)`` indices of the rewards ``r`` into ``shape = (Tm, S, A)``.
    ``"normal_gamma"`` is :func:`normal_gamma_update` under :meth:`NormalGammaPrior.empirical`,
    so an unvisited cell's expected reward is as uncertain as one observation; ``"auto"`` is
    categorical for at most :data:`MAX_DISCRETE_REWARD_VALUES` values. ``"categorical"`` is
    a Dirichlet over the V observed values whose prior is, by ``prior``:

    * ``None`` or ``"pooled"`` (the default): **one pseudo-observation centred on the
      reward distribution of the cell's state, pooled over actions**,
      ``alpha_0(t, s, a, v) = (C_t(s, v) + 1 / V) / (n_t(s) + 1)`` with ``C_t(s, v)`` the
      logged rewards of value ``v`` at (t, s) over every action and ``n_t(s)`` their number
      (the ``1 / V`` keeps every pseudo-count > 0 and makes an unvisited state uniform).
      An action never logged at (t, s) gets the state's pooled estimate, not the mean of
      the reward *values*. Why: a per-value prior of ``1 / V`` (Perks') pulls every cell
      towards the average of the values, so a rarely logged action of a state that always
      pays +1 (a +1 cell seen n times has mean (n - 2) / (n + 1) on Synthetic's {-5, +1})
      looked worse than the logging policy's actions, though the true gap is 0: a count
      bias that made the expert's actions look better wherever the expert logged the data.
      The centred prior keeps one pseudo-observation in all (as Perks') and only moves its
      location, so well-logged cells barely change.
    * ``"perks"``: ``1 / V`` per value (0.1.0's default, kept to reproduce it).
    * a number ``x > 0``: ``x`` per value.

    With ``pool_actions`` one reward model serves every action of a (m, s) cell: the data
    are pooled over actions, the prior is the per-value one (``None``/``"pooled"`` and
    ``"perks"`` both give ``1 / V``, so the pooled posterior is the very distribution the
    default centres the per-action prior on), and the arrays are broadcast back to
    ``shape`` with ``pooled=True``, so samplers draw one value per cell for all actions.

    Raises:
        ValueError: for an unknown ``model`` or ``prior``.
    """
    prior = check_reward_prior(prior)
    values = np.unique(r)
    if model == "auto":
        model = "categorical" if len(values) <= MAX_DISCRETE_REWARD_VALUES else "normal_gamma"
    if model not in ("categorical", "normal_gamma"):
        raise ValueError(f"reward_model must be 'auto', 'categorical' or 'normal_gamma', got {model!r}")
    full = tuple(shape)
    if pool_actions:  # one cell per (m, s): the action index is dropped, then broadcast back
        cells = (cells[0], cells[1], np.zeros_like(cells[2]))
        shape = (*full[:2], 1)
    if model == "categorical":
        if len(values) == 0:
            values = np.zeros(1)
        V = len(values)
        rc = np.zeros((*shape, V))
        np.add.at(rc, (*cells, np.searchsorted(values, r)), 1.0)
        if isinstance(prior, float):
            alpha = rc + prior
        elif prior == "perks" or pool_actions:
            alpha = rc + (1.0 / V)  # the expression of 0.1.0, for its bits
        else:  # centred on the state's pooled distribution
            pooled = rc.sum(axis=2, keepdims=True)
            alpha = rc + (pooled + 1.0 / V) / (pooled.sum(axis=-1, keepdims=True) + 1.0)
        if pool_actions:
            alpha = np.broadcast_to(alpha, (*full, V)).copy()
        return CategoricalRewards(values, alpha, pooled=pool_actions)
    x = np.asarray(r, dtype=np.float64)[:, None]
    post = normal_gamma_update(
        x, np.ravel_multi_index(cells, shape), int(np.prod(shape)), NormalGammaPrior.empirical(x)
    )
    mu, kappa, shape_, rate = (np.broadcast_to(v.reshape(shape), full).copy() for v in post)
    return NormalGammaRewards(mu=mu, kappa=kappa, shape=shape_, rate=rate, pooled=pool_actions)


@dataclass(frozen=True)
class NormalGammaPrior:
    """One Normal-Gamma prior per feature, shared by every (t, s, a)."""

    mu0: np.ndarray  #: (F,)
    kappa0: float
    alpha0: float
    beta0: np.ndarray  #: (F,)

    @classmethod
    def empirical(cls, x: np.ndarray) -> NormalGammaPrior:
        """Empirical-Bayes prior from pooled observations ``x`` (N, F): mean, 1, 1, variance."""
        x = np.asarray(x, dtype=np.float64)
        mu0 = x.mean(axis=0) if len(x) else np.zeros(x.shape[1])
        var = x.var(axis=0) if len(x) > 1 else np.ones(x.shape[1])
        return cls(mu0=mu0, kappa0=1.0, alpha0=1.0, beta0=np.maximum(var, 1e-12))


def normal_gamma_update(
    x: np.ndarray, group: np.ndarray, n_groups: int, prior: NormalGammaPrior
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Conjugate Normal-Gamma posterior of each group's features (rewards, continuous dynamics).

    The closed form is in :mod:`agents.sltd.continuous`; the sum of squared deviations is
    computed in two passes (about the group means), which keeps it exact for data far from 0.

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


# --- Dirichlet draws -----------------------------------------------------------------
#: Rows whose pseudo-counts sum below this are drawn in log space. Every gamma variate of a
#: row underflows to 0 with probability about ``(1e-300) ** sum(alpha)``, so above it (the
#: default prior, data counts, Perks' reward prior) the ordinary draws are exact to double
#: precision and keep the bits of every earlier version.
LOG_SPACE_BELOW = _kernels.LOG_SPACE_BELOW


def check_pseudo_counts(alpha: np.ndarray, name: str = "Dirichlet pseudo-counts") -> np.ndarray:
    """``alpha`` as a float array, every entry finite and > 0.

    Raises:
        ValueError: for an entry <= 0 or non-finite (the only ones no draw can serve).
    """
    a = np.asarray(alpha, dtype=np.float64)
    if not np.all(np.isfinite(a)) or np.any(a <= 0):
        bad = a[~(np.isfinite(a) & (a > 0))].flat[0]
        raise ValueError(f"{name} must be finite and > 0, got {bad}")
    return a


def log_space_dirichlet(rng: np.random.Generator, alpha: np.ndarray) -> np.ndarray:
    """Exact ``Dir(alpha)`` rows (over the last axis) for any finite ``alpha > 0``, however tiny.

    ``log G(a) = log G(1 + a) + log(U) / a`` with ``G(1 + a) ~ Gamma(1 + a)`` and
    ``U ~ U(0, 1]``, normalised with logsumexp: nothing underflows, so no draw is retried.
    Where every log-gamma of a row is ``-inf`` (pseudo-counts below about 1e-307), the row's
    largest gamma beats the others by a factor of ``exp(1e300)``: the row is one-hot on it,
    found from ``log(-log U) - log a`` without overflow.

    Raises:
        ValueError: for a pseudo-count <= 0 or non-finite.
    """
    a = check_pseudo_counts(alpha)
    e = -np.log1p(-rng.random(a.shape))  # -log U, U in (0, 1]
    with np.errstate(over="ignore", divide="ignore"):
        z = np.log(rng.standard_gamma(1.0 + a)) - e / a
        zmax = z.max(axis=-1, keepdims=True)
        p = np.exp(z - np.where(np.isfinite(zmax), zmax, 0.0))
        one_hot = ~np.isfinite(zmax[..., 0])
        if np.any(one_hot):
            win = np.argmin(np.log(e[one_hot]) - np.log(a[one_hot]), axis=-1)
            p[one_hot] = np.eye(a.shape[-1])[win]
    return p / p.sum(axis=-1, keepdims=True)


def dirichlet_from_gammas(g: np.ndarray, alpha: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """``Dir(alpha)`` rows from ordinary gamma draws ``g`` of ``alpha``, tiny rows redrawn in log space.

    Rows with ``sum(alpha) < LOG_SPACE_BELOW``, and any row whose gammas all underflowed
    (about ``1e-150`` likely above it), come from :func:`log_space_dirichlet` with ``rng``
    instead; every other row is ``g / sum(g)``, unchanged.
    """
    tot = g.sum(axis=-1, keepdims=True)
    need = (alpha.sum(axis=-1) < LOG_SPACE_BELOW) | (tot[..., 0] == 0)
    p = np.divide(g, tot, out=np.zeros_like(g), where=tot > 0)
    if np.any(need):
        p[need] = log_space_dirichlet(rng, alpha[need])
    return p


# --- samplers -----------------------------------------------------------------------
def _expected_reward(sampler: Any, t: int, drawn: np.ndarray) -> np.ndarray:
    """(K, S, A) expected rewards from the drawn reward cells ``drawn`` (K, cells, A or 1).

    Pooled cells are broadcast over the actions. For ``reward_inputs="next_state"`` the
    cells are landing states: ``R_k(s, a) = sum_s' P_k(s' | s, a) rho_k(s')``, contracted
    with the sampler's own transition draws of step ``t`` (``expected_next`` re-draws the
    same rows from the same streams, so they are the rows the continuation uses).
    """
    post = sampler.posterior
    if getattr(post, "reward_inputs", "state_action") == "next_state":
        return sampler.expected_next(t, drawn[None, :, :, 0])[0]
    if drawn.shape[-1] == post.n_actions:
        return drawn
    return np.ascontiguousarray(np.broadcast_to(drawn, (*drawn.shape[:-1], post.n_actions)))


class MeanSampler:
    """The posterior-mean model as a single "sample" (K = 1)."""

    n_samples = 1

    def __init__(self, posterior: TabularPosterior) -> None:
        self.posterior = posterior

    def rewards(self, t: int) -> np.ndarray:
        """(1, S, A) expected rewards."""
        return self.posterior.mean_rewards(t)[None]

    def transitions(self, t: int) -> np.ndarray:
        """(1, S, A, S_next) transition rows."""
        return self.posterior.mean_transitions(t)[None]

    def expected_next(self, t: int, values: np.ndarray) -> np.ndarray:
        """``(G, 1, S, A)`` from ``values`` of shape (G, 1, S_next)."""
        return np.einsum("saj,gkj->gksa", self.posterior.mean_transitions(t), values)


class NumpySampler:
    """Exact posterior draws with numpy; the draws for (bootstrap, step) are reproducible.

    Each (step, kind) pair gets its own generator spawned from ``seed``, so asking twice
    for step ``t`` gives the same draws, and the stationary variant (one model for all
    steps) simply asks for step 0 every time.
    """

    def __init__(self, posterior: TabularPosterior, n_samples: int, seed: np.random.SeedSequence) -> None:
        self.posterior = posterior
        self.n_samples = n_samples
        self._seed = seed
        self._cache: dict[tuple[str, int], np.ndarray] = {}

    def _rng(self, kind: int, m: int) -> np.random.Generator:
        return np.random.default_rng(
            np.random.SeedSequence(self._seed.entropy, spawn_key=(*self._seed.spawn_key, kind, m))
        )

    def transitions(self, t: int) -> np.ndarray:
        """(K, S, A, S_next) Dirichlet draws for step ``t``."""
        m = self.posterior.model_step(t)
        key = ("P", m)
        if key in self._cache:  # stationary models are reused at every step
            return self._cache[key]
        alpha = np.broadcast_to(self.posterior.alpha[m], (self.n_samples, *self.posterior.alpha[m].shape))
        p = dirichlet_from_gammas(self._rng(0, m).standard_gamma(alpha), alpha, self._rng(2, m))
        if self.posterior.stationary:
            self._cache[key] = p
        return p

    def rewards(self, t: int) -> np.ndarray:
        """(K, S, A) expected-reward draws for step ``t``."""
        m = self.posterior.model_step(t)
        rng = self._rng(1, m)
        rw = self.posterior.rewards
        K = self.n_samples
        cols = slice(0, 1) if rw.pooled else slice(None)  # a pooled cell is drawn once for all actions
        if isinstance(rw, CategoricalRewards):
            a_m = rw.alpha[m][:, cols]
            alpha = np.broadcast_to(a_m, (K, *a_m.shape))
            out = dirichlet_from_gammas(rng.standard_gamma(alpha), alpha, self._rng(4, m)) @ rw.values
        else:
            shp, rate, mu, kappa = (x[m][:, cols] for x in (rw.shape, rw.rate, rw.mu, rw.kappa))
            tau = rng.standard_gamma(np.broadcast_to(shp, (K, *shp.shape))) / rate
            out = mu + rng.standard_normal(tau.shape) / np.sqrt(kappa * np.maximum(tau, 1e-300))
        return _expected_reward(self, t, out)

    def expected_next(self, t: int, values: np.ndarray) -> np.ndarray:
        """``(G, K, S, A)`` expected next values from ``values`` of shape (G, K, S_next)."""
        return np.einsum("ksaj,gkj->gksa", self.transitions(t), values)


#: Contract each distinct value vector of a (c, tau) grid once (:func:`contract_mixtures`).
DEDUP_COLUMNS = True


@functools.lru_cache(maxsize=8)
def _hash_weights(n: int) -> np.ndarray:
    """``n`` fixed odd 64-bit multipliers (a seeded generator: the same on every run)."""
    rng = np.random.default_rng(0x5EED)
    return rng.integers(0, 2**63, size=n, dtype=np.uint64) * np.uint64(2) + np.uint64(1)


def unique_value_rows(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The distinct (bit for bit) leading-axis rows of ``values`` (G, ...): ``(first, inverse)``.

    ``values[first[inverse[g]]]`` has the same bits as ``values[g]``; ``first`` is in order of
    first appearance. Rows are bucketed by a wrapping 64-bit multiply-add hash of their bit
    patterns, then compared bit for bit, so equal floats of different bits (``0.0`` and
    ``-0.0``) stay distinct and a hash collision can never merge two rows.
    """
    G = values.shape[0]
    bits = np.ascontiguousarray(values, dtype=np.float64).reshape(G, -1).view(np.uint64)
    keys = (bits * _hash_weights(bits.shape[1])).sum(axis=1)  # wraps modulo 2**64
    first: list[int] = []
    buckets: dict[int, list[int]] = {}
    inverse = np.empty(G, dtype=np.intp)
    for g in range(G):
        for u in buckets.get(int(keys[g]), ()):
            if np.array_equal(bits[g], bits[first[u]]):
                inverse[g] = u
                break
        else:
            buckets.setdefault(int(keys[g]), []).append(len(first))
            inverse[g] = len(first)
            first.append(g)
    return np.asarray(first, dtype=np.intp), inverse


def contract_mixtures(mixed: np.ndarray, values: np.ndarray) -> np.ndarray:
    """``out[p, g, k, s] = sum_j mixed[k, p, s, j] * values[g, k, j]`` (batched BLAS).

    Grid points whose value vectors are the same (bit for bit: the same decisions so far
    and, where they defer, the same charged cost) are contracted once and copied
    (:data:`DEDUP_COLUMNS`); on Synthetic- and HIV-sized (c, tau) grids about half the
    columns are duplicates. This is done with the numba contraction only, whose every
    output column is a loop of its own, so the result is bitwise that of the full
    contraction; numpy's ``matmul`` (without numba) keeps every column, as its blocking may
    round a column differently with a different number of columns.

    Args:
        mixed: Policy-mixed transition rows, shape (K, P, S, J).
        values: Next-state values, shape (G, K, J).
    """
    if DEDUP_COLUMNS and _kernels.HAVE_NUMBA and values.shape[0] > 1:
        first, inverse = unique_value_rows(values)
        if len(first) < values.shape[0]:
            return _contract(mixed, values[first], inverse)
    return _contract(mixed, values)


def _contract(mixed: np.ndarray, values: np.ndarray, inverse: np.ndarray | None = None) -> np.ndarray:
    """:func:`contract_mixtures` for every column of ``values``, then column ``inverse[g]`` as column g."""
    K, P, S, J = mixed.shape
    a = np.ascontiguousarray(mixed.reshape(K, P * S, J), dtype=np.float64)
    b = np.ascontiguousarray(np.transpose(values, (1, 2, 0)), dtype=np.float64)  # (K, J, G)
    if _kernels.HAVE_NUMBA:
        prod = np.empty((K, P * S, b.shape[2]))
        _kernels.batched_matmul(a, b, prod)
    else:
        prod = np.matmul(a, b)  # (K, P·S, G)
    if inverse is not None:
        # Copy the columns back along the contiguous axis, before the transposed view: gathering
        # through the view instead reads with a stride and cost more than the contraction saved.
        prod = np.take(prod, inverse, axis=2)
    return np.transpose(prod.reshape(K, P, S, -1), (1, 3, 0, 2))


def policy_expected_next(sampler: Any, t: int, values: np.ndarray, policies: np.ndarray) -> np.ndarray:
    """``(P, G, K, S)`` policy-averaged expected next values of any sampler.

    ``out[p, g, k, s] = sum_a policies[p, s, a] * sum_j theta_k(j | s, a) * values[g, k, j]``:
    what the planner needs (the values of following each policy for one step), computed
    by the sampler's own ``policy_expected_next`` when it has one, else from its
    ``transitions`` (materialized rows), else from ``expected_next``.

    Args:
        sampler: A sampler (see the module docstring).
        t: Step.
        values: Next-state values, shape (G, K, S_next).
        policies: Action probabilities, shape (P, S, A).
    """
    fast = getattr(sampler, "policy_expected_next", None)
    if fast is not None:
        return fast(t, values, policies)
    if hasattr(sampler, "transitions"):
        mixed = np.einsum("ksaj,psa->kpsj", sampler.transitions(t), policies)
        return contract_mixtures(mixed, values)
    return np.einsum("gksa,psa->pgks", sampler.expected_next(t, values), policies)


#: The largest policy-mixture array (bytes) the numba sampler keeps for the stationary model.
STATIONARY_CACHE_BYTES = 512 * 2**20


class NumbaSampler:
    """The same posterior draws as :class:`NumpySampler` in distribution, from fused kernels.

    Streams are keyed by (seed, bootstrap, model step, sample), so the stationary model is
    re-drawn identically at every step without being stored.
    """

    def __init__(self, posterior: TabularPosterior, n_samples: int, base_seed: int, bootstrap: int) -> None:
        if not _kernels.HAVE_NUMBA:
            raise ImportError("the numba sampler needs numba: pip install 'sltd[fast]'")
        self.posterior = posterior
        self.n_samples = n_samples
        self._base = np.uint64(base_seed)
        self._b = bootstrap
        # The stationary model's last policy mixtures: (model step, policies, mixed rows).
        self._mixed: tuple[int, np.ndarray, np.ndarray] | None = None

    def _seeds(self, kind: int, m: int) -> np.ndarray:
        return _kernels.stream_seeds(self._base, self._b, 2 * m + kind, self.n_samples)

    def transitions(self, t: int) -> np.ndarray:
        """(K, S, A, S_next) materialized draws from the same streams (tests, diagnostics)."""
        m = self.posterior.model_step(t)
        alpha = self.posterior.alpha[m]
        out = np.empty((self.n_samples, *alpha.shape))
        _kernels.dirichlet_rows(alpha, self._seeds(0, m), out, _kernels.KE, _kernels.WE, _kernels.FE)
        return out

    def expected_next(self, t: int, values: np.ndarray) -> np.ndarray:
        """``(G, K, S, A)`` without materializing the transition draws."""
        m = self.posterior.model_step(t)
        alpha = self.posterior.alpha[m]
        out = np.empty((values.shape[0], self.n_samples, alpha.shape[0], alpha.shape[1]))
        vals = np.ascontiguousarray(values, dtype=np.float64)
        _kernels.dirichlet_expectations(alpha, vals, self._seeds(0, m), out, _kernels.KE, _kernels.WE, _kernels.FE)
        return out

    def policy_expected_next(self, t: int, values: np.ndarray, policies: np.ndarray) -> np.ndarray:
        """``(P, G, K, S)``: :func:`policy_expected_next` from the same draws, fused.

        Each drawn row is folded into the P policy mixtures as it is drawn
        (:func:`_kernels.dirichlet_policy_rows`), then one batched matrix product
        contracts the mixtures with all G value vectors: the work no longer scales with
        G·A, which is what makes a whole (c, tau) grid cheap.

        The stationary model is one draw for every step, and its policies are usually the
        same table at every step, so its mixtures are kept (up to
        :data:`STATIONARY_CACHE_BYTES`) and reused while the policies are equal: the very
        numbers a re-draw from the same streams gives, without the gamma variates (on the
        HIV grid, 28 re-draws of 5·10⁷ variates per bootstrap).
        """
        m = self.posterior.model_step(t)
        alpha = self.posterior.alpha[m]
        S, _, J = alpha.shape
        pol = np.ascontiguousarray(policies, dtype=np.float64)
        hit = self._mixed
        if hit is not None and hit[0] == m and np.array_equal(hit[1], pol):
            return contract_mixtures(hit[2], values)
        mixed = np.empty((self.n_samples, pol.shape[0], S, J))
        _kernels.dirichlet_policy_rows(alpha, pol, self._seeds(0, m), mixed, _kernels.KE, _kernels.WE, _kernels.FE)
        if self.posterior.stationary and mixed.nbytes <= STATIONARY_CACHE_BYTES:
            self._mixed = (m, pol.copy(), mixed)
        return contract_mixtures(mixed, values)

    def rewards(self, t: int) -> np.ndarray:
        """(K, S, A) expected-reward draws for step ``t``."""
        m = self.posterior.model_step(t)
        rw = self.posterior.rewards
        seeds = self._seeds(1, m)
        cols = slice(0, 1) if rw.pooled else slice(None)  # a pooled cell is drawn once for all actions
        if isinstance(rw, CategoricalRewards):
            a_m = np.ascontiguousarray(rw.alpha[m][:, cols])
            out = np.empty((1, self.n_samples, *a_m.shape[:2]))
            vals = np.ascontiguousarray(np.broadcast_to(rw.values, (1, self.n_samples, len(rw.values))))
            _kernels.dirichlet_expectations(a_m, vals, seeds, out, _kernels.KE, _kernels.WE, _kernels.FE)
            return _expected_reward(self, t, out[0])
        mu, kappa, shp, rate = (np.ascontiguousarray(x[m][:, cols]) for x in (rw.mu, rw.kappa, rw.shape, rw.rate))
        out = np.empty((self.n_samples, *mu.shape))
        _kernels.normal_gamma_means(mu, kappa, shp, rate, seeds, out, _kernels.KE, _kernels.WE, _kernels.FE)
        return _expected_reward(self, t, out)
