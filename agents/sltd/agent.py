"""The public SLTD agent (the "agent" layer): posterior ▸ planner ▸ DeferralPolicy."""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces

from agents.base import DeferralAgent
from agents.data import EpisodeDataset
from agents.sltd import _kernels
from agents.sltd.planner import VARIANTS, plan
from agents.sltd.posterior import (
    REWARD_PRIORS,
    MeanSampler,
    NumbaSampler,
    NumpySampler,
    TabularPosterior,
    check_reward_inputs,
)
from agents.sltd.sparse import (
    SUPPORTS,
    SparseNumbaSampler,
    SparseNumpySampler,
    SparsePosterior,
    Support,
    empirical_bayes_prior,
    gamma_variates,
)
from sltd_envs.core.checks import check_cost, check_int, check_real, check_seed
from sltd_envs.core.policies import check_fit_inputs

SAMPLERS = ("auto", "numba", "numpy")
#: The cost model of the up-front estimate: seconds per transition gamma variate (about
#: 5 ns for integer pseudo-counts and 25 ns below 1 on one core, measured; the DP adds to it).
SECONDS_PER_VARIATE = 2e-8
#: ``progress=None`` shows a bar when the estimate exceeds this many seconds.
PROGRESS_AFTER_S = 5.0
#: What SLTD does in the cells the batch data do not identify (:func:`agents.identifiability`).
UNIDENTIFIED = ("prior", "defer", "target")
#: :func:`agents.identifiability`'s arguments for ``unidentified=`` (issue 12, item 7).
IDENTIFIABILITY_MIN_COUNT = 1
IDENTIFIABILITY_MASS = 0.95


def resolve_reward_inputs(declared: str | None, dataset: EpisodeDataset) -> str:
    """``declared`` if given, else the dataset's ``metadata["reward_inputs"]``, else ``"state_action"``.

    ``"state_action"`` is the safe fallback: it assumes nothing about the reward, at the
    price of one reward model per action.

    Raises:
        ValueError: for a dataset whose declaration is not one of the known ones.
    """
    if declared is not None:
        return declared
    meta = dataset.metadata.get("reward_inputs")
    if meta is None:
        return "state_action"
    try:
        return check_reward_inputs(meta)
    except (TypeError, ValueError) as err:
        raise ValueError(f"the dataset's metadata declares an unknown reward_inputs: {err}") from err


class SLTD(DeferralAgent):
    """Sequential Learning-to-Defer (Algorithm 1 of the paper), for discrete states.

    SLTD keeps a posterior over the per-step MDPs of the batch data, draws K joint
    samples of the whole non-stationary MDP sequence for each bootstrap resample of the
    episodes, and runs a backward DP (see :mod:`agents.sltd.planner`) that compares
    "target now, mixture later" with "expert now, mixture later - c" in every sample.
    It defers where the fraction of samples in which the target is worse, ``g~(s, t)``,
    exceeds the threshold ``tau``. :meth:`fit_grid` fits a whole (c, tau) grid from one set
    of posterior draws (common random numbers), so the sampling, which dominates the cost,
    is paid once. The dataset needs Discrete observations (e.g. from :func:`agents.collect`).

    Choices the paper leaves open, and what we do:

    * **How bootstraps combine: pooled.** The B·K samples of all bootstraps form one
      ensemble (a bagged posterior), and ``g~`` is the fraction over all of them. The
      backward pass needs one deferral policy for ``t+1..T`` to define the mixture at
      ``t``; pooling makes that policy the very one returned, so the DP is internally
      consistent. Averaging per-bootstrap ``g~`` instead would evaluate each bootstrap's
      continuation under its own decisions, which are not the decisions returned.
    * **Future deferral costs: charged** (``charge_future_costs=True``). The continuation
      ``V_mix`` subtracts ``c`` at every future deferral, so the backward pass evaluates
      the cost-penalized objective of the policy it returns, and the comparison at ``t``
      is a policy-improvement step on that objective; otherwise paths that lead to costly
      future hand-overs would look free. With ``c = 0`` both choices coincide. Reported
      values (``agents.evaluate``) are never cost-penalized, as in the paper.
    * **Ties** (``V_tar == V_0 - c`` up to a relative 1e-9) do not defer.

    Args:
        cost: Deferral cost c >= 0.
        threshold: tau in [0, 1]; defer where ``g~ > tau``.
        n_samples: K posterior samples per bootstrap. ``n_samples=1`` is the paper's K=1
            ablation: it plans on the posterior-mean model and ignores modeling
            uncertainty.
        n_bootstraps: B episode resamples. With ``B = 1`` the data itself is used.
        variant: ``"full"`` (per-step posteriors), ``"stationary"`` (one posterior pooled
            over all steps, still a finite-horizon DP with a time-indexed deferral policy)
            or ``"one_step"`` (myopic: it draws the same models and runs the same backward
            pass, so its value estimates include the dynamics and future deferrals, but
            it defers on the immediate expected reward only).
        prior: Dirichlet pseudo-count per next state. The default 1 is the uniform
            (Laplace) prior: every row of an unvisited (s, a, t) is uniform on the simplex.
            Integer pseudo-counts also keep the fast sampler on its fastest path.
            ``"eb"`` (empirical Bayes): the pseudo-count of
            :data:`agents.sltd.sparse.EB_GRID` (10^k, k = -3..1) that maximises the
            marginal likelihood of the logged next states (the Dirichlet-multinomial
            evidence, :func:`agents.sltd.sparse.log_evidence`), computed once on the full
            dataset, on the rows the variant uses and on the chosen ``support``; the
            choice is ``self.prior_`` after a fit and ``params["prior_eb"]`` of the rule.
            Pooling and bias: the ``"full"`` variant splits the data T ways (a row per
            step), so on sparse data most rows are empty or nearly so and their evidence
            says little; ``"stationary"`` pools the steps, T times the counts per row,
            at the price of a bias wherever the dynamics do change with t. A tiny
            pseudo-count with ``"full"`` on sparse data leaves each step's rows to a
            handful of transitions, and the default prior 1 on hundreds of next states
            drowns them; prefer ``"stationary"`` with ``"eb"`` (and ``support="observed"``)
            unless the data have many episodes per step and state.
        reward_prior: The Dirichlet prior of categorical rewards (see
            :func:`agents.sltd.posterior.reward_posterior`). ``None`` (the default, also
            ``"pooled"``): one pseudo-observation centred on the reward distribution of
            the cell's state pooled over actions, so an action the expert rarely logged
            is not made to look worse by the prior (the count bias of a per-value prior:
            a +1 cell seen n times has mean (n - 2) / (n + 1) among {-5, +1}).
            ``"perks"``: ``1 / V`` per value for V distinct values, 0.1.0's default. A
            number: that pseudo-count per value. The Normal-Gamma prior of continuous
            rewards is unchanged (:mod:`agents.sltd.posterior`).
        reward_inputs: What the step reward depends on. ``None`` (the default) takes the
            dataset's declaration (``metadata["reward_inputs"]``, recorded by
            :func:`agents.collect` from ``env.unwrapped.reward_inputs``), else
            ``"state_action"``. ``"state_action"``: a reward model per (t, s, a).
            ``"state"``: the reward is ``r(s_t)``, one model per (t, s) pooled over
            actions, drawn once per sample for every action, so the target and the
            expert get the same immediate reward in each sampled MDP (the one-step
            variant can then never defer on a reward that cannot differ). ``"next_state"``:
            the reward of step t is a function of ``s_{t+1}``; a model per (t, s') (the
            absorbing terminal index collecting the steps that terminate) enters the DP
            as the expected reward through the *same* sampled transition,
            ``R_k(t, s, a) = sum_s' P_k(t, s' | s, a) rho_k(t, s')``, so the immediate
            reward of the one-step variant is this expectation too.
        unidentified: What to decide in the cells (t, s) the data do not identify,
            i.e. where less than 95% of the target's probability falls on actions logged
            there at least once (:func:`agents.identifiability` with ``min_count=1``,
            ``mass=0.95``, counted on the whole dataset before bootstrapping, and pooled
            over steps for the stationary variant, whose model is). ``"prior"`` (the
            default, 0.1.0's behaviour): whatever the posterior says, i.e. mostly the
            prior. ``"defer"``: always defer there. ``"target"``: never defer there.
            The pinned decisions are used by the backward pass (the continuation of
            earlier steps follows them) and ``probabilities`` still report ``g~``. Needs
            Discrete observations (not ContinuousSLTD).
        reward_model: ``"auto"`` (categorical for at most 16 distinct reward values, else
            Normal-Gamma), ``"categorical"`` or ``"normal_gamma"``.
        support: ``"dense"`` (the default, 0.1.0's): the Dirichlet prior of every row
            ``P_t(. | s, a)`` is ``prior`` on every next state (and the terminal sink).
            ``"observed"``: a **structural-zero prior** on the next states observed from
            ``s`` in the whole dataset (any action, any step) plus the terminal sink:
            next states never seen from ``s`` are impossible in every sampled model, an
            action never logged at ``s`` inherits the support of the other actions, and a
            state never left in the data gets a self-loop (see :mod:`agents.sltd.sparse`).
            It is stored as CSR and sampled on the support only (about ``A * nnz``
            gamma variates per step and sample instead of ``A * S * (S + 1)``), and
            transition rows of actions that neither policy uses are skipped exactly: what
            makes hundreds of states feasible. It assumes the data have shown every
            possible move; on small data sets that miss real transitions, keep ``"dense"``.
        progress: A tqdm progress bar over the backward pass, headed by the cost estimated
            up front (the number of transition gamma variates, :func:`agents.sltd.sparse.gamma_variates`,
            and the seconds it suggests at :data:`SECONDS_PER_VARIATE`). ``None`` (the
            default): shown when tqdm is installed and the estimate exceeds
            :data:`PROGRESS_AFTER_S`; ``True``: always (tqdm needed); ``False``: never.
            It changes no result.
        charge_future_costs: See above.
        sampler: ``"numba"`` (fused multi-threaded kernels), ``"numpy"`` or ``"auto"``
            (numba when installed). Both draw from the same posterior.
        seed: Seed of every random draw (bootstraps and posterior samples); ``None``
            draws fresh entropy.

    Example:
        >>> import gymnasium as gym, sltd_envs
        >>> from agents import SLTD, collect
        >>> env = gym.make("sltd/Synthetic-v0")
        >>> tar, exp = env.unwrapped.target_policy, env.unwrapped.expert_policy
        >>> data = collect(env, exp, n_episodes=200, seed=0)
        >>> g = SLTD(cost=0.01, threshold=0.2, n_samples=50, n_bootstraps=2, seed=0).fit(data, tar, exp)
        >>> g.probabilities.shape
        (15, 8)
    """

    grid_params = ("cost", "threshold")

    def __init__(
        self,
        cost: float = 0.0,
        threshold: float = 0.5,
        n_samples: int = 200,
        n_bootstraps: int = 5,
        variant: str = "full",
        *,
        prior: float = 1.0,
        reward_prior: float | str | None = None,
        reward_model: str = "auto",
        charge_future_costs: bool = True,
        sampler: str = "auto",
        seed: int | None = None,
        reward_inputs: str | None = None,
        unidentified: str = "prior",
        support: str = "dense",
        progress: bool | None = None,
    ) -> None:
        self.cost = check_cost(cost)
        self.threshold = check_real(threshold, "threshold")
        if not 0.0 <= self.threshold <= 1.0:
            raise ValueError(f"threshold (tau) must lie in [0, 1], got {threshold}")
        self.n_samples = check_int(n_samples, "n_samples (K)")
        self.n_bootstraps = check_int(n_bootstraps, "n_bootstraps")
        if variant not in VARIANTS:
            raise ValueError(f"variant must be one of {VARIANTS}, got {variant!r}")
        self.variant = variant
        self.prior = "eb" if isinstance(prior, str) and prior == "eb" else check_real(prior, "prior")
        if reward_prior is None or isinstance(reward_prior, str):
            if reward_prior is not None and reward_prior not in REWARD_PRIORS:
                raise ValueError(
                    f"reward_prior must be None, one of {REWARD_PRIORS} or a number > 0, got {reward_prior!r}"
                )
            self.reward_prior = reward_prior
        else:
            self.reward_prior = check_real(reward_prior, "reward_prior")
        if (self.prior != "eb" and self.prior <= 0) or (
            isinstance(self.reward_prior, float) and self.reward_prior <= 0
        ):
            raise ValueError("prior and reward_prior must be > 0")
        self.reward_inputs = None if reward_inputs is None else check_reward_inputs(reward_inputs)
        if not isinstance(unidentified, str) or unidentified not in UNIDENTIFIED:
            raise ValueError(f"unidentified must be one of {UNIDENTIFIED}, got {unidentified!r}")
        self.unidentified = unidentified
        if not isinstance(support, str) or support not in SUPPORTS:
            raise ValueError(f"support must be one of {SUPPORTS}, got {support!r}")
        self.support = support
        if progress is not None and not isinstance(progress, bool):
            raise TypeError(f"progress must be None, True or False, got {type(progress).__name__}")
        self.progress = progress
        if reward_model not in ("auto", "categorical", "normal_gamma"):
            raise ValueError(f"reward_model must be 'auto', 'categorical' or 'normal_gamma', got {reward_model!r}")
        self.reward_model = reward_model
        self.charge_future_costs = bool(charge_future_costs)
        if sampler not in SAMPLERS:
            raise ValueError(f"sampler must be one of {SAMPLERS}, got {sampler!r}")
        if sampler == "numba" and not _kernels.HAVE_NUMBA:
            raise ImportError("sampler='numba' needs numba: pip install 'sltd[fast]'")
        self.sampler = sampler
        self.seed = check_seed(seed, optional=True)

    # --- public API -------------------------------------------------------------------
    @property
    def name(self) -> str:
        """Display name, e.g. ``"SLTD-stationary (K=1)"``."""
        base = {"full": "SLTD", "stationary": "SLTD-stationary", "one_step": "SLTD-one_step"}[self.variant]
        return base + (" (K=1)" if self.n_samples == 1 else "")

    def _fit_grid(self, dataset: EpisodeDataset, target_policy: Any, expert_policy: Any, grid: dict) -> dict:
        """Fit every (c, tau) of a grid from one set of posterior draws."""
        target, expert, posteriors, seeds = self._prepare(dataset, target_policy, expert_policy)
        pairs = self._grid(grid)
        if any(c < 0 for c, _ in pairs) or any(not 0 <= x <= 1 for _, x in pairs):
            raise ValueError("costs must be >= 0 and thresholds must lie in [0, 1]")
        samplers = [self._sampler(p, b, seeds) for b, p in enumerate(posteriors)]
        bar = self._progress_bar(posteriors[0], len(pairs))
        res = plan(
            samplers,
            target,
            expert,
            np.array([c for c, _ in pairs]),
            np.array([x for _, x in pairs]),
            variant=self.variant,
            charge_future_costs=self.charge_future_costs,
            forced=self._forced(dataset, target),
            on_step=None if bar is None else bar.update,
        )
        if bar is not None:
            bar.close()
        arrays = [{"value_mean": res.value_mean[i], "value_std": res.value_std[i]} for i in range(len(pairs))]
        # The resolved declaration, so a saved rule says which reward model it was fitted with.
        extra = {"reward_inputs": resolve_reward_inputs(self.reward_inputs, dataset)}
        if self.prior == "eb":  # the pseudo-count the evidence chose
            extra["prior_eb"] = self.prior_
        return {
            pair: self._policy(
                pair, res.probabilities[i], res.decisions[i], threshold=pair[1], arrays=arrays[i], params=extra
            )
            for i, pair in enumerate(pairs)
        }

    def _progress_bar(self, posterior: Any, n_grid: int):
        """A tqdm bar over the backward pass's steps, or None (see ``progress``)."""
        if self.progress is False or self.n_samples == 1:
            return None
        try:
            from tqdm.auto import tqdm
        except ImportError:
            if self.progress:
                raise ImportError("SLTD(progress=True) needs tqdm: pip install tqdm") from None
            return None
        n = gamma_variates(posterior, self.n_samples, self.n_bootstraps)
        seconds = n * SECONDS_PER_VARIATE
        if self.progress is None and seconds <= PROGRESS_AFTER_S:
            return None
        return tqdm(
            total=posterior.horizon,
            desc=f"{self.name}: {n:.2e} gamma variates, ~{seconds:.0f} s, {n_grid} grid points",
            unit="step",
        )

    def _forced(self, dataset: EpisodeDataset, target: np.ndarray) -> np.ndarray | None:
        """The decisions pinned by ``unidentified`` (T, S): 1 defer, 0 never, -1 free; None for ``"prior"``."""
        if self.unidentified == "prior":
            return None
        from agents.identifiability import identifiability  # a leaf module; imported late against cycles

        ident = identifiability(
            dataset,
            target,
            min_count=IDENTIFIABILITY_MIN_COUNT,
            mass=IDENTIFIABILITY_MASS,
            pool_steps=self.variant == "stationary",
        )
        return np.where(ident, -1, 1 if self.unidentified == "defer" else 0).astype(np.int8)

    # --- hooks (ContinuousSLTD overrides _check_inputs, _posterior and _draw_sampler) -----
    def _prepare(self, dataset: EpisodeDataset, target_policy: Any, expert_policy: Any):
        """The policy tables, one posterior per bootstrap resample, and the seeds of the draws."""
        if not isinstance(dataset, EpisodeDataset):
            raise TypeError(f"dataset must be an EpisodeDataset, got {type(dataset).__name__}")
        target, expert = self._check_inputs(dataset, target_policy, expert_policy)
        boot_seq, sample_seq = np.random.SeedSequence(self.seed).spawn(2)
        boot_rng = np.random.default_rng(boot_seq)
        datasets = (
            [dataset] if self.n_bootstraps == 1 else [dataset.bootstrap(boot_rng) for _ in range(self.n_bootstraps)]
        )
        # One state space for every bootstrap: a resample may miss every terminating episode.
        terminal = bool(dataset.terminations.any())
        support = Support.observed(dataset, terminal) if self.support == "observed" else None
        self.prior_ = self.prior
        if self.prior == "eb":  # chosen once on the full dataset, used by every bootstrap
            self.prior_, self.evidence_ = empirical_bayes_prior(
                dataset, stationary=self.variant == "stationary", terminal=terminal, support=support
            )
        if support is not None:  # one support too, counted on the full dataset
            return target, expert, [self._sparse_posterior(d, support) for d in datasets], sample_seq
        return target, expert, [self._posterior(d, terminal) for d in datasets], sample_seq

    def _check_inputs(self, dataset: EpisodeDataset, target_policy: Any, expert_policy: Any):
        """The (T, S, A) target and expert tables, after checking them against the dataset."""
        if not isinstance(dataset.observation_space, spaces.Discrete):
            raise ValueError(
                "SLTD needs Discrete observations; for Box observations use "
                "agents.sltd.ContinuousSLTD(discretizer=...) or discretize the states first"
            )
        return check_fit_inputs(dataset, target_policy, expert_policy)

    def _posterior(self, data: EpisodeDataset, terminal: bool) -> TabularPosterior:
        """The posterior of one bootstrap resample (``terminal``: model the absorbing state)."""
        return TabularPosterior.from_dataset(
            data,
            prior=self.prior_,
            reward_prior=self.reward_prior,
            reward_model=self.reward_model,
            stationary=self.variant == "stationary",
            terminal=terminal,
            reward_inputs=resolve_reward_inputs(self.reward_inputs, data),  # resamples keep the metadata
        )

    def _sparse_posterior(self, data: EpisodeDataset, support: Support) -> SparsePosterior:
        """The structural-zero posterior of one bootstrap resample on the full data's ``support``."""
        return SparsePosterior.from_dataset(
            data,
            support,
            prior=self.prior_,
            reward_prior=self.reward_prior,
            reward_model=self.reward_model,
            stationary=self.variant == "stationary",
            reward_inputs=resolve_reward_inputs(self.reward_inputs, data),
        )

    def _sampler(self, posterior: Any, b: int, seeds: np.random.SeedSequence):
        """The sampler of bootstrap ``b``: the posterior mean for K = 1, else :meth:`_draw_sampler`."""
        if self.n_samples == 1:
            return MeanSampler(posterior)
        return self._draw_sampler(posterior, b, np.random.SeedSequence(seeds.entropy, spawn_key=(*seeds.spawn_key, b)))

    def _draw_sampler(self, posterior: TabularPosterior, b: int, seed: np.random.SeedSequence):
        """K posterior draws for bootstrap ``b`` from its own ``seed``."""
        numba = self.sampler == "numba" or (self.sampler == "auto" and _kernels.HAVE_NUMBA)
        if isinstance(posterior, SparsePosterior):
            if numba:
                return SparseNumbaSampler(posterior, self.n_samples, int(seed.generate_state(1, np.uint64)[0]), b)
            return SparseNumpySampler(posterior, self.n_samples, seed)
        if self.sampler == "numba" or (self.sampler == "auto" and _kernels.HAVE_NUMBA):
            return NumbaSampler(posterior, self.n_samples, int(seed.generate_state(1, np.uint64)[0]), b)
        return NumpySampler(posterior, self.n_samples, seed)

    def _check_grid(self, name: str, value: Any) -> float:
        return check_real(value, name)

    def _params(self) -> dict[str, Any]:
        return {
            "cost": self.cost,
            "threshold": self.threshold,
            "n_samples": self.n_samples,
            "n_bootstraps": self.n_bootstraps,
            "variant": self.variant,
            "prior": self.prior,
            "reward_prior": self.reward_prior,
            "reward_model": self.reward_model,
            "charge_future_costs": self.charge_future_costs,
            "reward_inputs": self.reward_inputs,
            "unidentified": self.unidentified,
            "support": self.support,
            "seed": self.seed,
        }
