"""Decomposing the uncertainty of the long-term outcome at SLTD's first deferral.

Section "Decomposing the uncertainty at deferral" of the paper: roll the composed policy
out until it first defers, at step ``t_d`` in state ``s_d``; then the outcome ``Y`` (the
return collected from ``t_d`` to the end, under the expert at ``t_d`` and the learned
mixture afterwards) is uncertain for two reasons, split by the law of total variance:

    Var(Y | s_d, D) = E_mu[ Var(Y | mu, s_d, D) ]  +  Var_mu( E[Y | mu, s_d, D] )
                      (aleatoric)                     (epistemic / modeling)

where ``mu`` is the posterior MDP at the deferral step ``t_d``, as in the paper: the
inner terms marginalize the environment's own noise at ``t_d`` *and* everything later
(future models, future deferrals and rewards). We estimate both by Monte-Carlo: draw
``n_models`` models ``mu_m`` of step ``t_d``, and from each ``n_trajectories`` rollouts
whose later steps draw their transitions and rewards from the posterior predictive
(a fresh posterior model per trajectory and step, which is marginally the same).
Realized rewards are drawn from the (sampled or predictive) reward distributions, so
reward noise is part of the outcome.

:func:`exact_moments` computes the same conditional means and variances exactly, by a
second-moment recursion, and serves as the oracle in the tests.

:func:`exact_decomposition` is the exact, noise-free decomposition (issue 12, item 10):
it conditions on the *whole* sampled MDP (every step's transitions and reward
distributions, the joint draws SLTD plans on) and computes both parts by first- and
second-moment dynamic programs on each draw, with no trajectories simulated. Prefer it for
tables; :func:`decompose_uncertainty` keeps the paper's literal Monte-Carlo estimator.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

from agents.data import EpisodeDataset
from agents.deferral import DeferralPolicy
from agents.sltd.agent import SLTD, resolve_reward_inputs
from agents.sltd.posterior import (
    CategoricalRewards,
    NormalGammaRewards,
    NumpySampler,
    TabularPosterior,
    dirichlet_from_gammas,
)
from sltd_envs.core.checks import check_int, check_seed
from sltd_envs.core.policies import check_fit_inputs, policy_env_ids, policy_table
from sltd_envs.core.sampling import categorical, categorical_one
from sltd_envs.core.tabular import mixture_table


@dataclass(frozen=True)
class UncertaintyDecomposition:
    """Total, epistemic and aleatoric variance of the outcome at a deferral.

    Attributes:
        t, state: Where the first deferral happened.
        mean: Estimated expected outcome E[Y | s_d, D].
        total: Var(Y) over all draws (models and trajectories pooled).
        epistemic: Var over models of the per-model mean outcome (the unbiased ANOVA
            estimate, clipped at 0).
        aleatoric: Mean over models of the per-model outcome variance.
        outcomes: The (n_models, n_trajectories) Monte-Carlo outcomes.
    """

    t: int
    state: int
    mean: float
    total: float
    epistemic: float
    aleatoric: float
    outcomes: np.ndarray = field(repr=False)

    @property
    def epistemic_fraction(self) -> float:
        """Share of the total variance due to modeling uncertainty."""
        return self.epistemic / self.total if self.total > 0 else 0.0


def first_deferral(
    env: gym.Env,
    target_policy: Any,
    expert_policy: Any,
    deferral_policy: DeferralPolicy,
    *,
    seed: int = 0,
    max_episodes: int = 1000,
) -> tuple[int, int]:
    """Roll the composed policy out until it first defers; return ``(t_d, s_d)``.

    Until it defers, the rule's ``acting_policy`` acts (the target when it has none).

    Raises:
        ValueError: if no deferral happens within ``max_episodes`` episodes.
    """
    acting = getattr(deferral_policy, "acting_policy", None)
    actor = target_policy if acting is None else acting
    env_seq, act_seq = np.random.SeedSequence(seed).spawn(2)
    rng = np.random.default_rng(act_seq)
    for ep in range(max_episodes):
        obs, info = env.reset(seed=int(env_seq.generate_state(1)[0]) if ep == 0 else None)
        t, done = int(info.get("t", 0)), False
        while not done:
            if deferral_policy.defer(obs, t):
                return t, int(obs)
            a = categorical_one(actor.action_probs(obs, t), rng.random())
            obs, _, terminated, truncated, info = env.step(int(env.action_space.start) + a)
            t = int(info["t"]) if "t" in info else t + 1
            done = terminated or truncated
    raise ValueError(f"the deferral policy never deferred in {max_episodes} episodes")


def _reward_moments(rw: CategoricalRewards | NormalGammaRewards, m: int) -> tuple[np.ndarray, np.ndarray]:
    """Predictive mean and second moment of the realized reward per (s, a)."""
    if isinstance(rw, CategoricalRewards):
        w = rw.alpha[m] / rw.alpha[m].sum(axis=-1, keepdims=True)
        return w @ rw.values, w @ rw.values**2
    # Student-t predictive: variance rate (kappa + 1) / (kappa (shape - 1)) where defined.
    var = np.where(
        rw.shape[m] > 1, rw.rate[m] * (rw.kappa[m] + 1) / (rw.kappa[m] * np.maximum(rw.shape[m] - 1, 1e-12)), 0.0
    )
    return rw.mu[m], rw.mu[m] ** 2 + var


def _future_moments(posterior: TabularPosterior, mix: np.ndarray, t_from: int) -> tuple[np.ndarray, np.ndarray]:
    """Exact first and second moments of the return from ``t_from`` under the predictive model."""
    T, S, _ = mix.shape
    n_next = posterior.n_next
    m1 = np.zeros(n_next)
    m2 = np.zeros(n_next)
    for t in range(T - 1, t_from - 1, -1):
        P = posterior.mean_transitions(t)
        r1, r2 = _reward_moments(posterior.rewards, posterior.model_step(t))
        e1 = P @ m1
        e2 = P @ m2
        new1 = np.zeros(n_next)
        new2 = np.zeros(n_next)
        new1[:S] = np.einsum("sa,sa->s", mix[t], r1 + e1)
        new2[:S] = np.einsum("sa,sa->s", mix[t], r2 + 2 * r1 * e1 + e2)
        m1, m2 = new1, new2
    return m1, m2


def exact_moments(
    posterior: TabularPosterior,
    P_d: np.ndarray,
    r1_d: np.ndarray,
    r2_d: np.ndarray,
    expert: np.ndarray,
    mix: np.ndarray,
    t_d: int,
    s_d: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Exact ``E[Y | mu_m]`` and ``Var(Y | mu_m)`` for drawn deferral-step models.

    Args:
        posterior: The posterior (for the predictive model after ``t_d``).
        P_d: (M, S, A, S_next) transition draws at ``t_d``.
        r1_d, r2_d: (M, S, A) first and second moments of the realized reward under each draw.
        expert: Expert table (T, S, A); it acts at ``t_d``.
        mix: The mixture table (T, S, A) used after ``t_d``.
        t_d, s_d: The deferral step and state.
    """
    m1, m2 = _future_moments(posterior, mix, t_d + 1)
    pi = expert[t_d, s_d]
    e1 = P_d[:, s_d] @ m1  # (M, A)
    e2 = P_d[:, s_d] @ m2
    mean = (r1_d[:, s_d] + e1) @ pi
    second = (r2_d[:, s_d] + 2 * r1_d[:, s_d] * e1 + e2) @ pi
    return mean, second - mean**2


def decompose_uncertainty(
    env: gym.Env | str,
    dataset: EpisodeDataset,
    target_policy: Any,
    expert_policy: Any,
    deferral_policy: DeferralPolicy,
    *,
    agent: SLTD | None = None,
    n_models: int = 200,
    n_trajectories: int = 50,
    start: tuple[int, int] | None = None,
    seed: int = 0,
) -> UncertaintyDecomposition:
    """Total, epistemic and aleatoric variance of the outcome at the first deferral (Monte-Carlo).

    The paper's estimator, conditioned on the deferral step's model only (see the module
    docstring); where the rule does not defer, its ``acting_policy`` acts (the target when
    it has none). :func:`exact_decomposition` is the exact, noise-free alternative that
    conditions on the whole sampled MDP; use it for tables.

    Args:
        env: The env (or its id) to roll out in until the first deferral.
        dataset: The batch data the posterior is built from.
        target_policy, expert_policy: Tabular policies.
        deferral_policy: The learned deferral policy (its decisions define the mixture).
        agent: The SLTD agent whose posterior settings (variant, priors) to use; a
            default ``SLTD()`` when omitted.
        n_models: Models of the deferral step drawn from the posterior (M).
        n_trajectories: Rollouts per model (J); the paper uses M·J = 10,000.
        start: ``(t_d, s_d)`` to skip the rollout and decompose there.
        seed: Seed of the rollout and of every draw.

    Returns:
        An :class:`UncertaintyDecomposition`.

    Raises:
        ValueError: for arguments of different envs (ids or sizes), checked before any
            rollout: the dataset, the policies, the deferral policy and ``env``.
    """
    if isinstance(env, str):
        env = gym.make(env)
    tar, exp = check_fit_inputs(dataset, target_policy, expert_policy, who="decompose_uncertainty")
    _check_env(env, dataset, tar.shape, target_policy, expert_policy)
    rule_shape = np.shape(getattr(deferral_policy, "decisions", None))
    if rule_shape != tar.shape[:2]:
        raise ValueError(
            f"deferral_policy.decisions has shape {rule_shape} but the policies' (T, S) is {tar.shape[:2]}"
        )
    acting_table(deferral_policy, tar)  # a bad acting policy is refused before any rollout
    if n_models < 2 or n_trajectories < 2:
        raise ValueError("n_models and n_trajectories must both be >= 2")
    if getattr(deferral_policy, "permanent", False):
        raise ValueError(
            "decompose_uncertainty follows a per-step deferral rule (SLTD's mixture); "
            "a permanent hand-over policy is not supported"
        )
    agent = agent or SLTD()
    roll_seq, model_seq, traj_seq = np.random.SeedSequence(seed).spawn(3)
    if start is None:
        start = first_deferral(
            env, target_policy, expert_policy, deferral_policy, seed=int(roll_seq.generate_state(1)[0])
        )
    t_d, s_d = int(start[0]), int(start[1])
    T, S, A = tar.shape
    if not (0 <= t_d < T and 0 <= s_d < S):
        raise ValueError(f"start {start} is outside the horizon/state space")
    if getattr(agent, "support", "dense") != "dense":
        raise ValueError("decompose_uncertainty models the dense posterior: fit with support='dense'")
    prior = agent.prior
    if prior == "eb":  # the pseudo-count the fit chose by marginal likelihood
        prior = getattr(agent, "prior_", None)
        if prior is None:
            raise ValueError("an SLTD with prior='eb' must be fitted first (its chosen prior_ is used)")
    posterior = TabularPosterior.from_dataset(
        dataset,
        prior=prior,
        reward_prior=agent.reward_prior,
        reward_model=agent.reward_model,
        stationary=agent.variant == "stationary",
        reward_inputs=resolve_reward_inputs(agent.reward_inputs, dataset),  # the model the agent planned on
    )
    mix = mixture_table(acting_table(deferral_policy, tar), exp, deferral_policy.decisions)
    M, J = n_models, n_trajectories
    sampler = NumpySampler(posterior, M, model_seq)
    P_d = sampler.transitions(t_d)  # (M, S, A, S_next)
    rng = np.random.default_rng(traj_seq)
    rw = posterior.rewards
    m_d = posterior.model_step(t_d)
    # Reward distribution of each drawn model at t_d, for the realized first reward.
    if isinstance(rw, CategoricalRewards):
        alpha_d = np.broadcast_to(rw.alpha[m_d][s_d], (M, A, len(rw.values)))
        w = dirichlet_from_gammas(rng.standard_gamma(alpha_d), alpha_d, rng)  # tiny reward priors too
    else:
        tau = rng.standard_gamma(np.broadcast_to(rw.shape[m_d][s_d], (M, A))) / rw.rate[m_d][s_d]
        mu = rw.mu[m_d][s_d] + rng.standard_normal((M, A)) / np.sqrt(rw.kappa[m_d][s_d] * tau)
        sd = 1.0 / np.sqrt(tau)

    # Step t_d under the drawn models: the expert acts.
    a = _draw(rng, np.broadcast_to(exp[t_d, s_d], (M, J, A)))
    m_idx = np.repeat(np.arange(M)[:, None], J, axis=1)
    if isinstance(rw, CategoricalRewards):
        y = rw.values[_draw(rng, w[m_idx, a])]
    else:
        y = mu[m_idx, a] + sd[m_idx, a] * rng.standard_normal((M, J))
    s = _draw(rng, P_d[m_idx, s_d, a])
    # Later steps: the posterior predictive, under the mixture.
    for t in range(t_d + 1, T):
        alive = s < S  # the terminal state (index S) collects nothing more
        if not np.any(alive):
            break
        sa = np.where(alive, s, 0)
        a = _draw(rng, mix[t][sa])
        m_t = posterior.model_step(t)
        if isinstance(rw, CategoricalRewards):
            pr = rw.alpha[m_t][sa, a]
            r = rw.values[_draw(rng, pr / pr.sum(axis=-1, keepdims=True))]
        else:
            tau = rng.standard_gamma(rw.shape[m_t][sa, a]) / rw.rate[m_t][sa, a]
            mu_t = rw.mu[m_t][sa, a] + rng.standard_normal(sa.shape) / np.sqrt(rw.kappa[m_t][sa, a] * tau)
            r = mu_t + rng.standard_normal(sa.shape) / np.sqrt(tau)
        y = y + np.where(alive, r, 0.0)
        nxt = _draw(rng, posterior.mean_transitions(t)[sa, a])
        s = np.where(alive, nxt, S)
    per_model_mean = y.mean(axis=1)
    return UncertaintyDecomposition(
        t=t_d,
        state=s_d,
        mean=float(y.mean()),
        total=float(y.var(ddof=1)),
        # ANOVA estimator: the variance of per-model means, less their own sampling noise.
        epistemic=float(max(per_model_mean.var(ddof=1) - y.var(axis=1, ddof=1).mean() / J, 0.0)),
        aleatoric=float(y.var(axis=1, ddof=1).mean()),
        outcomes=y,
    )


def _check_env(env: gym.Env, dataset: EpisodeDataset, shape: tuple[int, ...], *policies: Any) -> None:
    """Refuse an ``env`` of another id or size than the dataset and the (T, S, A) policy tables."""
    env_id = getattr(env.spec, "id", None)
    data_id = dataset.metadata.get("env_id")
    if isinstance(env_id, str) and isinstance(data_id, str) and env_id != data_id:
        raise ValueError(f"the dataset was collected on env {data_id!r} but env is {env_id!r}")
    ids = policy_env_ids(("target_policy", policies[0]), ("expert_policy", policies[1]))
    for name, pol_id in ids.items():
        if isinstance(env_id, str) and pol_id != env_id:
            raise ValueError(f"the {name} belongs to env {pol_id!r} but env is {env_id!r}")
    for what, space, n in (("states", env.observation_space, shape[1]), ("actions", env.action_space, shape[2])):
        if not isinstance(space, gym.spaces.Discrete):
            raise ValueError(f"decompose_uncertainty needs an env with Discrete {what}, got {space}")
        if int(space.n) != n:
            raise ValueError(f"env has {int(space.n)} {what} but the policies have {n}")


def _draw(rng: np.random.Generator, probs: np.ndarray) -> np.ndarray:
    """One categorical draw per leading index of ``probs`` (..., n)."""
    return categorical(probs, rng.random(probs.shape[:-1]))


# --- the exact decomposition (issue 12, item 10) ------------------------------------------
#: Returns a step's ``(P, r_mean, r_var)`` for every drawn MDP: (K, S, A, J), (K, S, A), (K, S, A).
StepModel = Callable[[int], tuple[np.ndarray, np.ndarray, np.ndarray]]
#: What :func:`exact_decomposition` conditions the epistemic part on.
CONDITIONS = ("mdp", "step")


@dataclass(frozen=True)
class ExactDecomposition:
    """Exact conditional moments of the return from the first deferral, one per sampled MDP.

    Conditioned on: the step ``t`` and the state ``s`` of the deferral, the expert acting
    at ``t``, and from ``t + 1`` on the composed policy (the deferral rule's decisions,
    with the rule's acting policy, or the target, where it does not defer). For each of
    the K posterior MDPs ``mu_k`` (all steps' transitions and reward distributions, drawn
    jointly), ``means[k] = E[Y | s, t, mu_k]`` and ``variances[k] = Var(Y | s, t, mu_k)``
    are exact, with ``Y`` the realized return ``r_t + ... + r_{T-1}``. (With
    ``condition="step"``, ``mu_k`` is the deferral step's model only, and the later steps
    are marginalized through the posterior predictive.)

    The parts are estimates over the K draws (the draws are a sample of the posterior):

    * ``epistemic = Var_k(means[k])`` with ``ddof=1`` (unbiased for the posterior variance
      of the conditional mean);
    * ``aleatoric = mean_k(variances[k])``;
    * ``total = epistemic + aleatoric``, which equals the unbiased estimate of
      ``Var(Y | s, t, D)`` from the raw second moments, ``mean_k(E[Y^2 | mu_k]) -
      mean_k(means)^2 + epistemic / K`` (:attr:`total_from_second_moments`, a second,
      independent recursion; the tests check the two agree to rounding).

    Attributes:
        t, state: Where the deferral happens.
        means, variances, second_moments: (K,) per drawn MDP.
        n_bootstraps: Bootstrap resamples the K draws were pooled over (1: the posterior of
            the data itself).
        n_episodes: Episodes of batch data behind the posterior.
        condition: ``"mdp"`` (the whole sampled MDP) or ``"step"`` (the deferral step's model).
        heavy_tailed_cells: Cells the continuation uses whose Normal-Gamma reward posterior
            has shape <= 1 (infinite expected reward variance; see :func:`exact_decomposition`).
    """

    t: int
    state: int
    means: np.ndarray = field(repr=False)
    variances: np.ndarray = field(repr=False)
    second_moments: np.ndarray = field(repr=False)
    n_bootstraps: int = 1
    n_episodes: int = 0
    condition: str = "mdp"
    heavy_tailed_cells: int = 0

    @property
    def n_models(self) -> int:
        """K, the number of sampled MDPs."""
        return len(self.means)

    @property
    def mean(self) -> float:
        """``E[Y | s, t, D]`` estimated over the draws."""
        return float(self.means.mean())

    @property
    def epistemic(self) -> float:
        """Variance over the draws of the conditional mean (``ddof=1``)."""
        return float(self.means.var(ddof=1))

    @property
    def aleatoric(self) -> float:
        """Mean over the draws of the conditional variance."""
        return float(self.variances.mean())

    @property
    def total(self) -> float:
        """``epistemic + aleatoric`` (the law of total variance)."""
        return self.epistemic + self.aleatoric

    @property
    def total_from_second_moments(self) -> float:
        """The same total from the raw second-moment recursion (a consistency check)."""
        m = self.means.mean()
        return float(self.second_moments.mean() - m**2 + self.epistemic / self.n_models)

    @property
    def epistemic_fraction(self) -> float:
        """Share of the total variance due to modeling uncertainty."""
        return self.epistemic / self.total if self.total > 0 else 0.0

    def standard_errors(self) -> dict[str, float]:
        """Jackknife standard errors over the K draws of each reported quantity.

        The K draws are i.i.d. posterior samples, so the estimates above carry Monte-Carlo
        error from the finite K alone (the moments of each draw are exact). Leave-one-out
        estimates are formed in closed form; for the two means (``mean``, ``aleatoric``)
        the jackknife equals ``sd / sqrt(K)`` exactly. With ``n_bootstraps > 1`` the draws
        are grouped by resample; the s.e. still treats them as i.i.d., so it leaves out the
        randomness of the B resamples themselves.

        Returns:
            ``{"mean", "epistemic", "aleatoric", "total", "epistemic_fraction"}`` to s.e.
        """
        K = self.n_models
        x = self.means - self.means.mean()  # the variance is shift-invariant; centring avoids cancellation
        v = self.variances
        loo_mean = (x.sum() - x) / (K - 1)
        loo_epi = ((x**2).sum() - x**2 - (K - 1) * loo_mean**2) / (K - 2)
        loo_ale = (v.sum() - v) / (K - 1)
        loo_tot = loo_epi + loo_ale
        loo_share = np.divide(loo_epi, loo_tot, out=np.zeros(K), where=loo_tot > 0)
        out = {}
        for name, loo in (
            ("mean", loo_mean),
            ("epistemic", loo_epi),
            ("aleatoric", loo_ale),
            ("total", loo_tot),
            ("epistemic_fraction", loo_share),
        ):
            out[name] = float(np.sqrt((K - 1) / K * np.sum((loo - loo.mean()) ** 2)))
        return out


def return_moments(
    transitions: np.ndarray,
    reward_mean: np.ndarray,
    reward_var: np.ndarray,
    policy: np.ndarray,
    t: int,
    state: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact mean, variance and second moment of the return from ``(t, state)`` in given MDPs.

    The return is ``Y = r_t + ... + r_{T-1}`` with ``a_u ~ policy[u, s_u]``, ``r_u`` drawn
    with mean ``reward_mean[u, s_u, a_u]`` and variance ``reward_var[u, s_u, a_u]``
    independently of ``s_{u+1} ~ transitions[u, s_u, a_u]`` (the model's assumption).
    Next-state indices ``>= S`` are absorbing and pay nothing (the terminal state).

    Two backward recursions run side by side, per MDP ``k``:

    * central: ``V_u(s) = sum_a pi(a|s) [ Var(r|s,a) + sum_j P(j|s,a) (V_{u+1}(j)
      + (r̄(s,a) + M_{u+1}(j) - M_u(s))^2) ]``, the law of total variance over (a, j),
      a sum of non-negative terms (no cancellation);
    * raw: ``Q_u(s) = sum_a pi(a|s) [ E[r^2|s,a] + 2 r̄ E_j M_{u+1} + E_j Q_{u+1} ]``.

    Args:
        transitions: (K, T, S, A, J) transition rows, ``J >= S``.
        reward_mean, reward_var: (K, T, S, A) the reward's mean and variance.
        policy: (T, S, A) action probabilities (only steps ``>= t`` are used).
        t, state: The start.

    Returns:
        ``(mean, variance, second_moment)``, each of shape (K,).

    Raises:
        ValueError: for shapes that disagree, rows that are not distributions, negative or
            non-finite variances, or a start outside the MDP.
    """
    P = np.asarray(transitions, dtype=np.float64)
    r1 = np.asarray(reward_mean, dtype=np.float64)
    rv = np.asarray(reward_var, dtype=np.float64)
    pi = np.asarray(policy, dtype=np.float64)
    if P.ndim != 5:
        raise ValueError(f"transitions must have shape (K, T, S, A, J), got {P.shape}")
    K, T, S, A, J = P.shape
    if J < S:
        raise ValueError(f"transitions must reach at least the S = {S} states, got J = {J}")
    for name, arr in (("reward_mean", r1), ("reward_var", rv)):
        if arr.shape != (K, T, S, A):
            raise ValueError(f"{name} must have shape {(K, T, S, A)}, got {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{name} must be finite")
    if np.any(rv < 0):
        raise ValueError("reward_var must be >= 0")
    if pi.shape != (T, S, A):
        raise ValueError(f"policy must have shape {(T, S, A)}, got {pi.shape}")
    for name, arr in (("transitions", P), ("policy", pi)):
        if not np.all(np.isfinite(arr)) or np.any(arr < 0) or not np.allclose(arr.sum(axis=-1), 1.0, atol=1e-9):
            raise ValueError(f"{name} rows must be probability distributions")
    t, state = _check_start(t, state, T, S)
    return _backward(lambda u: (P[:, u], r1[:, u], rv[:, u]), pi, t, state, K, J)


def _check_start(t: Any, state: Any, T: int, S: int) -> tuple[int, int]:
    """``(t, state)`` as ints inside the horizon and the state space."""
    for name, v in (("t", t), ("state", state)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
            raise TypeError(f"{name} must be an integer, got {type(v).__name__}")
    if not (0 <= t < T and 0 <= state < S):
        raise ValueError(f"start (t={t}, state={state}) is outside the horizon T={T} / state space S={S}")
    return int(t), int(state)


def _backward(
    step_model: StepModel, policy: np.ndarray, t_d: int, s_d: int, K: int, J: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The two recursions of :func:`return_moments`, from step ``T - 1`` down to ``t_d``."""
    T, S, _ = policy.shape
    m1 = np.zeros((K, J))  # E[Y_{u+1} | s_{u+1} = j]; 0 beyond the horizon and in absorbing states
    var = np.zeros((K, J))
    m2 = np.zeros((K, J))
    for u in range(T - 1, t_d - 1, -1):
        P, r1, rv = step_model(u)
        pi = policy[u]
        e1 = np.einsum("ksaj,kj->ksa", P, m1)
        q1 = r1 + e1  # E[Y_u | s, a]
        mean = np.einsum("sa,ksa->ks", pi, q1)
        spread = np.einsum("ksaj,ksaj->ksa", P, (m1[:, None, None, :] - e1[..., None]) ** 2)  # Var_j M_{u+1}
        q_var = rv + np.einsum("ksaj,kj->ksa", P, var) + spread  # Var(Y_u | s, a)
        new_var = np.einsum("sa,ksa->ks", pi, q_var + (q1 - mean[..., None]) ** 2)
        new_m2 = np.einsum("sa,ksa->ks", pi, rv + r1**2 + 2 * r1 * e1 + np.einsum("ksaj,kj->ksa", P, m2))
        m1, var, m2 = (np.pad(x, ((0, 0), (0, J - S))) for x in (mean, new_var, new_m2))
    return m1[:, s_d], var[:, s_d], m2[:, s_d]


def acting_table(deferral_policy: Any, target: np.ndarray) -> np.ndarray:
    """The table that acts where ``deferral_policy`` does not defer: its ``acting_policy``, or the target.

    Raises:
        ValueError: for an acting policy of another shape than the target's table.
        TypeError: for an acting policy without a (T, S, A) table.
    """
    acting = getattr(deferral_policy, "acting_policy", None)
    if acting is None:
        return target
    table = policy_table(acting, "deferral_policy.acting_policy")
    if table.shape != target.shape:
        raise ValueError(f"deferral_policy.acting_policy has shape {table.shape} but the target's is {target.shape}")
    return table


def continuation_policy(
    target: np.ndarray, expert: np.ndarray, deferral_policy: DeferralPolicy, t_d: int
) -> np.ndarray:
    """The (T, S, A) policy the outcome follows: the expert at ``t_d``, the composed policy later.

    After ``t_d`` the expert acts where the rule defers, the rule's acting policy (or the
    target) elsewhere; for a :attr:`~agents.DeferralPolicy.permanent` rule the hand-over
    at ``t_d`` is for good, so the expert acts at every later step. Rows before ``t_d``
    are the composed policy too, but no recursion from ``t_d`` reads them.
    """
    pol = mixture_table(acting_table(deferral_policy, target), expert, deferral_policy.decisions)
    pol[t_d] = expert[t_d]
    if getattr(deferral_policy, "permanent", False):
        pol[t_d:] = expert[t_d:]
    return pol


def _drawn_mdps(samplers: list[NumpySampler]) -> tuple[StepModel, int, int]:
    """The step models of SLTD's posterior draws, pooled over ``samplers`` (bootstraps).

    Transitions are each sampler's own (:meth:`NumpySampler.transitions`). Reward
    distributions are redrawn from the very streams :meth:`NumpySampler.rewards` uses, so
    their means are the draws SLTD plans on, bit for bit, and their spread (the realized
    reward's variance within each drawn MDP) comes with them: for categorical rewards the
    drawn weights ``w`` give ``Var = w . (v - w . v)^2``; for Normal-Gamma rewards the
    drawn precision ``tau`` gives ``Var = 1 / tau``.
    """

    def step(t: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        Ps, r1s, rvs = [], [], []
        for smp in samplers:
            post = smp.posterior
            m = post.model_step(t)
            rw = post.rewards
            K = smp.n_samples
            if getattr(post, "reward_inputs", "state_action") == "next_state":
                # The realized reward then belongs to the landing state, which the continuation
                # also depends on: the moment recursion's independence of the two fails.
                raise ValueError("the exact decomposition needs rewards of (s, a) or s, not reward_inputs='next_state'")
            # A pooled cell (reward_inputs="state") is drawn once for all actions, as SLTD draws it.
            cols = slice(0, 1) if getattr(rw, "pooled", False) else slice(None)
            if isinstance(rw, CategoricalRewards):
                a_m = rw.alpha[m][:, cols]
                alpha = np.broadcast_to(a_m, (K, *a_m.shape))
                w = dirichlet_from_gammas(smp._rng(1, m).standard_gamma(alpha), alpha, smp._rng(4, m))
                r1 = w @ rw.values
                rv = np.einsum("ksav,ksav->ksa", w, (rw.values - r1[..., None]) ** 2)
            else:
                rng = smp._rng(1, m)
                shp, rate, mu, kappa = (x[m][:, cols] for x in (rw.shape, rw.rate, rw.mu, rw.kappa))
                tau = rng.standard_gamma(np.broadcast_to(shp, (K, *shp.shape))) / rate
                tau = np.maximum(tau, 1e-300)
                r1 = mu + rng.standard_normal(tau.shape) / np.sqrt(kappa * tau)
                rv = 1.0 / tau
            A = post.n_actions
            r1, rv = (np.ascontiguousarray(np.broadcast_to(x, (*x.shape[:-1], A))) for x in (r1, rv))
            Ps.append(smp.transitions(t))
            r1s.append(r1)
            rvs.append(rv)
        return np.concatenate(Ps), np.concatenate(r1s), np.concatenate(rvs)

    return step, sum(s.n_samples for s in samplers), samplers[0].posterior.n_next


def _predictive_steps(posterior: TabularPosterior, K: int) -> StepModel:
    """The posterior-predictive model of each step, repeated for the K draws.

    With per-step posteriors that are independent across steps, and a trajectory that
    meets each step once, the steps after ``t_d`` marginalize exactly to the posterior-mean
    transitions and the predictive reward (categorical: the mean weights; Normal-Gamma:
    Student-t with variance ``rate (kappa + 1) / (kappa (shape - 1))``, infinite for
    ``shape <= 1``).
    """
    rw = posterior.rewards

    def step(t: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        m = posterior.model_step(t)
        P = posterior.mean_transitions(t)
        if isinstance(rw, CategoricalRewards):
            w = rw.alpha[m] / rw.alpha[m].sum(axis=-1, keepdims=True)
            r1 = w @ rw.values
            rv = np.einsum("sav,sav->sa", w, (rw.values - r1[..., None]) ** 2)
        else:
            r1 = rw.mu[m]
            df = np.maximum(rw.shape[m] - 1, 1e-300)
            rv = np.where(rw.shape[m] > 1, rw.rate[m] * (rw.kappa[m] + 1) / (rw.kappa[m] * df), np.inf)
        return tuple(np.broadcast_to(x, (K, *x.shape)) for x in (P, r1, rv))

    return step


def _heavy_cells(posteriors: list[TabularPosterior], policy: np.ndarray, t_d: int, s_d: int) -> np.ndarray:
    """(T, S, A) cells the continuation can use where a Normal-Gamma reward has ``shape <= 1``.

    Every state is reachable (the Dirichlet prior gives every next state mass), so these are
    the cells with policy weight at a step ``> t_d``, or at ``(t_d, s_d)``. There the
    reward's variance ``1 / tau`` has infinite posterior expectation (``E[1 / tau] =
    rate / (shape - 1)``).
    """
    T, S, A = policy.shape
    heavy = np.zeros((T, S, A), dtype=bool)
    for post in posteriors:
        rw = post.rewards
        if isinstance(rw, CategoricalRewards):
            continue
        for t in range(t_d, T):
            cells = (rw.shape[post.model_step(t)] <= 1) & (policy[t] > 0)
            if t == t_d:
                cells[np.arange(S) != s_d] = False
            heavy[t] |= cells
    return heavy


def posterior_samplers(
    dataset: EpisodeDataset,
    target_policy: Any,
    expert_policy: Any,
    *,
    agent: SLTD | None = None,
    n_models: int = 200,
    n_bootstraps: int = 1,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray, list[NumpySampler]]:
    """SLTD's posteriors and numpy samplers, built exactly as :meth:`SLTD.fit` builds them.

    An ``SLTD`` with ``agent``'s posterior settings (variant, priors, reward model),
    ``n_samples=n_models``, ``n_bootstraps``, ``sampler="numpy"`` and ``seed`` forms the
    same bootstrap resamples, posteriors and sampler streams its ``fit`` would.

    Returns:
        ``(target, expert, samplers)``: the (T, S, A) tables and one sampler per bootstrap.
    """
    agent = SLTD() if agent is None else agent
    if not isinstance(agent, SLTD) or type(agent)._posterior is not SLTD._posterior:
        raise TypeError(f"agent must be a tabular SLTD (its posterior settings are used), got {type(agent).__name__}")
    if getattr(agent, "support", "dense") != "dense":
        raise ValueError("the exact decomposition draws the dense posterior: fit with support='dense'")
    clone = SLTD(
        n_samples=n_models,
        n_bootstraps=n_bootstraps,
        variant=agent.variant,
        prior=agent.prior,
        reward_prior=agent.reward_prior,
        reward_model=agent.reward_model,
        reward_inputs=agent.reward_inputs,  # the dataset's declaration when None, as in fit
        sampler="numpy",
        seed=seed,
    )
    target, expert, posteriors, seeds = clone._prepare(dataset, target_policy, expert_policy)
    return target, expert, [clone._sampler(p, b, seeds) for b, p in enumerate(posteriors)]


def exact_decomposition(
    dataset: EpisodeDataset,
    target_policy: Any,
    expert_policy: Any,
    deferral_policy: DeferralPolicy,
    *,
    start: tuple[int, int] | None = None,
    env: gym.Env | str | None = None,
    agent: SLTD | None = None,
    n_models: int = 200,
    n_bootstraps: int = 1,
    condition: str = "mdp",
    seed: int = 0,
) -> ExactDecomposition:
    """Epistemic and aleatoric variance of the return from a deferral, by exact DPs on sampled MDPs.

    The outcome is the return ``Y`` from the deferral step ``t`` to the end of the
    episode. We draw K MDPs ``mu_k`` from SLTD's posterior (every step's transitions and
    reward distributions jointly, as SLTD plans on them) and, on each, compute
    ``E[Y | s, t, mu_k]`` and ``Var(Y | s, t, mu_k)`` exactly by first- and second-moment
    dynamic programs (:func:`return_moments`). Conditioned on: the state ``s`` at ``t``,
    the expert acting at ``t`` (a deferral), and from ``t + 1`` on the composed policy of
    ``deferral_policy`` (the expert where it defers; elsewhere its ``acting_policy``, or
    the target when it has none; a permanent rule keeps the expert). Then, by the law of
    total variance over the draws,

        Var(Y | s, t, D) = E_k[ Var(Y | mu_k) ]  +  Var_k( E[Y | mu_k] )
                           aleatoric                epistemic

    with no simulated trajectory anywhere: the only Monte-Carlo error is that of the K
    draws, reported by :meth:`ExactDecomposition.standard_errors`.

    Choices, where the paper is vague:

    * **Which model is conditioned on.** ``condition="mdp"`` (the default) conditions on
      the whole MDP, so that everything more data would resolve is epistemic and the
      aleatoric part is the environment's own noise (transitions, rewards and the
      policies' own randomness) under a known MDP. The paper's eq. (unc_decom_app)
      conditions on ``mu_{t_d}``, the model of the deferral step only, and so counts the
      later models' uncertainty as aleatoric: ``condition="step"`` does that, exactly,
      drawing ``mu_{t_d}`` and marginalizing every later step through the posterior
      predictive (exact because the per-step posteriors are independent and a trajectory
      meets each step once; it needs ``n_bootstraps=1``). :func:`decompose_uncertainty`
      estimates the same by Monte-Carlo. For the stationary variant the two coincide:
      ``mu_{t_d}`` is the MDP.
    * **Bootstraps.** ``n_bootstraps=1`` (the default) draws from the posterior of the
      data itself, as the paper's "one estimate of theta". SLTD's own ensemble pools B
      bootstrap resamples; that bagged posterior adds the resamples' spread to the
      posterior's and roughly doubles the epistemic part (``../shared/notes/fidelity.md``
      §8 measured 2.14 on one cell). Pass ``n_bootstraps=B`` to decompose that ensemble:
      then ``n_models`` draws per resample are pooled.
    * **Reward noise** is part of the outcome: each drawn MDP's reward distribution
      (categorical weights, or Normal-Gamma mean and precision) gives the realized
      reward's variance, independent of the next state given (s, a), as the model assumes.
    * **Normal-Gamma rewards** with shape <= 1 (every unvisited cell under the empirical
      prior) have ``E[1 / tau] = inf``: where the continuation uses such cells the
      aleatoric part has no finite posterior expectation. ``condition="mdp"`` still
      reports the K-draw estimate (finite, heavy-tailed) with a ``RuntimeWarning`` and
      :attr:`ExactDecomposition.heavy_tailed_cells`; ``condition="step"``, whose predictive
      variance is then infinite, refuses with a ValueError. Categorical rewards are bounded.
    * **The start need not be a deferral of the rule**: the expert acts at ``t`` regardless
      (a "what if we deferred here"); pass the rule's own first deferral to decompose it.

    With ``agent``'s settings, ``n_models=agent.n_samples``, ``n_bootstraps=agent.n_bootstraps``,
    ``seed=agent.seed`` and an agent built with ``sampler="numpy"``, the draws are exactly
    those its ``fit`` planned on.

    Args:
        dataset: The batch data the posterior is built from.
        target_policy, expert_policy: Tabular policies (or (T, S, A) arrays).
        deferral_policy: The deferral rule (its ``decisions``; ``acting_policy`` honoured).
        start: ``(t, s)`` of the deferral; ``None`` rolls ``env`` out to the rule's first
            deferral (:func:`first_deferral`, with ``seed``).
        env: The env (or its id) to roll out in when ``start`` is ``None``.
        agent: The SLTD whose posterior settings to use (default ``SLTD()``).
        n_models: K, the MDPs drawn per bootstrap (>= 3, for the jackknife).
        n_bootstraps: Bootstrap resamples pooled (1: none).
        condition: ``"mdp"`` or ``"step"`` (see above).
        seed: Seed of the resamples, the draws and the rollout.

    Returns:
        An :class:`ExactDecomposition`.

    Raises:
        ValueError: for neither ``start`` nor ``env``, a start outside the MDP, ``n_models < 3``,
            a rule or acting policy of another shape, arguments of another env, an unknown
            ``condition``, or ``condition="step"`` with bootstraps or an infinite predictive variance.
        TypeError: for an agent that is not a tabular SLTD.
    """
    n_models = check_int(n_models, "n_models")
    n_bootstraps = check_int(n_bootstraps, "n_bootstraps")
    if condition not in CONDITIONS:
        raise ValueError(f"condition must be one of {CONDITIONS}, got {condition!r}")
    if n_models * n_bootstraps < 3:
        raise ValueError(f"exact_decomposition needs at least 3 drawn MDPs, got {n_models * n_bootstraps}")
    seed = check_seed(seed)
    tar, exp, samplers = posterior_samplers(
        dataset, target_policy, expert_policy, agent=agent, n_models=n_models, n_bootstraps=n_bootstraps, seed=seed
    )
    rule_shape = np.shape(getattr(deferral_policy, "decisions", None))
    if rule_shape != tar.shape[:2]:
        raise ValueError(
            f"deferral_policy.decisions has shape {rule_shape} but the policies' (T, S) is {tar.shape[:2]}"
        )
    acting_table(deferral_policy, tar)  # refuse a bad acting policy before any rollout
    T, S, _ = tar.shape
    if start is None:
        if env is None:
            raise ValueError("exact_decomposition needs a start (t, s) or an env to roll out to the first deferral")
        env = gym.make(env) if isinstance(env, str) else env
        _check_env(env, dataset, tar.shape, target_policy, expert_policy)
        start = first_deferral(env, target_policy, expert_policy, deferral_policy, seed=seed)
    if not isinstance(start, (tuple, list)) or len(start) != 2:
        raise ValueError(f"start must be a pair (t, s), got {start!r}")
    t_d, s_d = _check_start(start[0], start[1], T, S)
    policy = continuation_policy(tar, exp, deferral_policy, t_d)
    posteriors = [smp.posterior for smp in samplers]
    drawn, K, J = _drawn_mdps(samplers)
    step = drawn
    if condition == "step" and not posteriors[0].stationary:  # stationary: mu_{t_d} is the whole MDP
        if n_bootstraps != 1:
            raise ValueError(
                "condition='step' needs n_bootstraps=1: in a bagged posterior the later steps' models "
                "depend on the deferral step's through the shared resample"
            )
        future = _predictive_steps(posteriors[0], K)
        heavy_future = _heavy_cells(posteriors, policy, t_d + 1, 0) if t_d + 1 < T else np.zeros(0, dtype=bool)
        if np.any(heavy_future):
            t_h, s_h, a_h = np.argwhere(heavy_future)[0]
            raise ValueError(
                f"condition='step': the predictive reward variance is infinite (Normal-Gamma shape <= 1) in "
                f"{int(heavy_future.sum())} cells the continuation uses, e.g. (t={t_h}, s={s_h}, a={a_h}); "
                "use condition='mdp'"
            )

        def step(t: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
            return drawn(t) if t == t_d else future(t)

    heavy = _heavy_cells(posteriors, policy, t_d, s_d)
    if np.any(heavy):
        warnings.warn(
            f"{int(heavy.sum())} cells the continuation uses have a Normal-Gamma reward posterior with shape <= 1 "
            "(unvisited cells under the empirical prior): the aleatoric part's posterior expectation is infinite "
            "there (E[1/tau] = inf), so its K-draw estimate and s.e. are heavy-tailed",
            RuntimeWarning,
            stacklevel=2,
        )
    mean, var, second = _backward(step, policy, t_d, s_d, K, J)
    return ExactDecomposition(
        t=t_d,
        state=s_d,
        means=mean,
        variances=var,
        second_moments=second,
        n_bootstraps=n_bootstraps,
        n_episodes=int(dataset.n_episodes),
        condition=condition,
        heavy_tailed_cells=int(heavy.sum()),
    )
