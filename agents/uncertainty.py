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
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

from agents.data import EpisodeDataset
from agents.deferral import DeferralPolicy
from agents.sltd.agent import SLTD
from agents.sltd.posterior import (
    CategoricalRewards,
    NormalGammaRewards,
    NumpySampler,
    TabularPosterior,
    dirichlet_from_gammas,
)
from sltd_envs.core.policies import check_fit_inputs, policy_env_ids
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

    Raises:
        ValueError: if no deferral happens within ``max_episodes`` episodes.
    """
    env_seq, act_seq = np.random.SeedSequence(seed).spawn(2)
    rng = np.random.default_rng(act_seq)
    for ep in range(max_episodes):
        obs, info = env.reset(seed=int(env_seq.generate_state(1)[0]) if ep == 0 else None)
        t, done = int(info.get("t", 0)), False
        while not done:
            if deferral_policy.defer(obs, t):
                return t, int(obs)
            a = categorical_one(target_policy.action_probs(obs, t), rng.random())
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
    """Total, epistemic and aleatoric variance of the outcome at the first deferral.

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
    posterior = TabularPosterior.from_dataset(
        dataset,
        prior=agent.prior,
        reward_prior=agent.reward_prior,
        reward_model=agent.reward_model,
        stationary=agent.variant == "stationary",
    )
    mix = mixture_table(tar, exp, deferral_policy.decisions)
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
