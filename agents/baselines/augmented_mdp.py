"""Augmented-MDP baseline: value iteration with a permanent hand-over action ⊥.

The MDP's action space is augmented with ⊥, which moves the episode into an absorbing
"deferred" mode in which the expert acts for the rest of the episode; the cost ``c`` is
paid once, on hand-over. The deferral policy is judged for a *fixed* target, so outside
the deferred mode the target acts and the only choice is "⊥ now or not": an optimal
stopping problem, solved by finite-horizon value iteration (one backward pass)::

    V^0_t(s) = sum_a pi_0(a | s, t) [R_t(s, a) + sum_s' P_t(s' | s, a) V^0_{t+1}(s')]
    C_t(s)   = sum_a pi_tar(a | s, t) [R_t(s, a) + sum_s' P_t(s' | s, a) V_{t+1}(s')]
    V_t(s)   = max(C_t(s), V^0_t(s) - c),    V_T = V^0_T = 0,

and ⊥ is taken where ``V^0_t(s) - c > C_t(s)``. It models the non-stationary dynamics,
but once it defers control never returns, so it cannot defer *pre-emptively* through a
risky stretch and hand back afterwards as SLTD does.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import numpy as np

from agents.base import DeferralAgent
from agents.baselines._common import logged_steps
from agents.data import EpisodeDataset
from agents.sltd.posterior import TabularPosterior
from sltd_envs.core.checks import check_cost, check_real
from sltd_envs.core.policies import check_fit_inputs

#: Relative tolerance under which "defer" and "continue" count as a tie (ties do not defer).
TIE_RTOL = 1e-9
#: Where the deferred mode's policy comes from.
EXPERT_MODELS = ("policy", "behavior")


def plan_augmented(
    P: np.ndarray, R: np.ndarray, target: np.ndarray, expert: np.ndarray, costs: Iterable[float]
) -> dict[str, np.ndarray]:
    """Optimal-stopping DP of the augmented MDP on a given per-step model.

    Args:
        P: Transitions (T, S, A, S_next) with ``S_next >= S``; next states ``>= S`` are
            absorbing terminal states worth 0 (the posterior's terminal state).
        R: Expected rewards (T, S, A).
        target, expert: Policy tables (T, S, A).
        costs: Deferral costs, one plan per cost.

    Returns:
        Dict of arrays with a leading cost axis G: ``decisions`` (G, T, S) bool (⊥ at
        (s, t) when not handed over yet), ``value`` (G, T + 1, S) = ``V``,
        ``continue_value`` (G, T, S) = ``C`` and ``defer_value`` (T, S) = ``V^0``
        (before subtracting the cost).
    """
    P = np.asarray(P, dtype=np.float64)
    R = np.asarray(R, dtype=np.float64)
    T, S, A = R.shape
    if P.shape[:3] != (T, S, A) or P.shape[3] < S:
        raise ValueError(f"P must have shape (T, S, A, S_next >= S) = {(T, S, A)} + (>= {S},), got {P.shape}")
    c = np.asarray(list(costs), dtype=np.float64)
    G, pad = len(c), P.shape[3] - S
    v0 = np.zeros((T + 1, S))
    value = np.zeros((G, T + 1, S))
    cont = np.empty((G, T, S))
    decisions = np.empty((G, T, S), dtype=bool)
    for t in range(T - 1, -1, -1):
        nxt0 = np.concatenate([v0[t + 1], np.zeros(pad)])
        v0[t] = np.einsum("sa,sa->s", expert[t], R[t] + P[t] @ nxt0)
        nxt = np.concatenate([value[:, t + 1], np.zeros((G, pad))], axis=1)  # (G, S_next)
        q = R[t][None] + np.einsum("saj,gj->gsa", P[t], nxt)
        cont[:, t] = np.einsum("sa,gsa->gs", target[t], q)
        defer_now = v0[t][None] - c[:, None]
        tol = TIE_RTOL * np.maximum(np.abs(defer_now), np.abs(cont[:, t])) + 1e-12
        decisions[:, t] = defer_now > cont[:, t] + tol
        value[:, t] = np.where(decisions[:, t], defer_now, cont[:, t])
    return {"decisions": decisions, "value": value, "continue_value": cont, "defer_value": v0[:T]}


def behavior_policy(dataset: EpisodeDataset) -> np.ndarray:
    """The logging policy estimated from the batch data: action frequencies per (t, s).

    States never visited at a step get the uniform distribution.
    """
    T, S, A = dataset.horizon, dataset.n_states, dataset.n_actions
    d = logged_steps(dataset)
    n = np.zeros((T, S, A))
    np.add.at(n, (d["t"], d["s"], d["a"]), 1.0)
    tot = n.sum(axis=-1, keepdims=True)
    return np.divide(n, tot, out=np.full((T, S, A), 1.0 / A), where=tot > 0)


class AugmentedMDP(DeferralAgent):
    """Value iteration on the MDP augmented with a permanent hand-over action ⊥.

    It plans on the **posterior-mean per-step model** of the batch data: for every step
    ``t`` the mean of SLTD's Dirichlet transition posterior (``prior`` pseudo-counts per
    next state, so unvisited rows are uniform) and the posterior-mean expected reward
    (:meth:`agents.sltd.TabularPosterior.mean_transitions` / ``mean_rewards``; episodes
    that terminate early move to an absorbing terminal state worth 0). This is SLTD's
    ``K = 1`` model, without bootstraps. See :mod:`agents.baselines.augmented_mdp` for
    the DP. The returned policy is ``permanent``: :func:`agents.evaluate` and
    :func:`agents.exact_value` keep the expert acting after the first deferral. Its
    ``probabilities`` are the 0/1 decisions (the DP is deterministic) and its ``arrays``
    hold ``defer_value`` (``V^0 - c``) and ``continue_value`` (``C``); :meth:`fit_grid`
    computes the model and ``V^0`` once for a whole grid of costs.

    Args:
        cost: Deferral cost c >= 0, paid once on hand-over.
        prior: Dirichlet pseudo-count per next state of the transition posterior.
        expert_model: How the deferred mode's value ``V^0`` is computed: ``"policy"``
            (the default) evaluates the ``expert_policy`` passed to :meth:`fit`;
            ``"behavior"`` evaluates the action frequencies of the batch data instead,
            the reading of the paper's "knowledge of an expert policy is not assumed"
            (the batch data were logged by the expert).

    Example:
        >>> import gymnasium as gym, sltd_envs
        >>> from agents import AugmentedMDP, collect
        >>> env = gym.make("sltd/Synthetic-v0")
        >>> tar, exp = env.unwrapped.target_policy, env.unwrapped.expert_policy
        >>> data = collect(env, exp, n_episodes=100, seed=0)
        >>> g = AugmentedMDP(cost=0.01).fit(data, tar, exp)
        >>> g.permanent, g.params["cost"]
        (True, 0.01)
    """

    name = "Augmented-MDP"

    def __init__(self, cost: float = 0.0, *, prior: float = 1.0, expert_model: str = "policy") -> None:
        self.cost = check_cost(cost)
        self.prior = check_real(prior, "prior", minimum=0, strict=True)
        if expert_model not in EXPERT_MODELS:
            raise ValueError(f"expert_model must be one of {EXPERT_MODELS}, got {expert_model!r}")
        self.expert_model = expert_model

    def _fit_grid(self, dataset: EpisodeDataset, target_policy: Any, expert_policy: Any, grid: dict) -> dict:
        """Plan on the posterior-mean model for every cost of a grid (the model and ``V^0`` once)."""
        target, expert = check_fit_inputs(dataset, target_policy, expert_policy, who=self.name)
        points = self._grid(grid)
        if self.expert_model == "behavior":
            expert = behavior_policy(dataset)
        post = TabularPosterior.from_dataset(dataset, prior=self.prior)
        T = dataset.horizon
        P = np.stack([post.mean_transitions(t) for t in range(T)])
        R = np.stack([post.mean_rewards(t) for t in range(T)])
        res = plan_augmented(P, R, target, expert, [c for (c,) in points])
        out = {}
        for i, (c,) in enumerate(points):
            d = res["decisions"][i]
            arrays = {"defer_value": res["defer_value"] - c, "continue_value": res["continue_value"][i]}
            out[(c,)] = self._policy((c,), d.astype(np.float64), d, arrays=arrays, permanent=True)
        return out

    def _params(self) -> dict[str, Any]:
        return {"cost": self.cost, "prior": self.prior, "expert_model": self.expert_model}
