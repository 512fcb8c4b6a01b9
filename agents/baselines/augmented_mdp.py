"""Augmented-MDP baseline: value iteration with a permanent hand-over action ⊥.

The MDP's action space is augmented with ⊥, which moves the episode into an absorbing
"deferred" mode; the cost ``c`` is paid once, on entry. The deferral policy is judged for
a *fixed* target, so outside the deferred mode the target acts and the only choice is
"⊥ now or not": an optimal stopping problem, solved by finite-horizon value iteration
(one backward pass)::

    C_t(s)   = sum_a pi_tar(a | s, t) [R_t(s, a) + sum_s' P_t(s' | s, a) V_{t+1}(s')]
    V_t(s)   = max(C_t(s), D_t(s) - c),    V_T = 0,

and ⊥ is taken where ``D_t(s) - c > C_t(s)``. What the deferred mode is worth, ``D``,
depends on what the planner may know about the expert (``expert_model``):

* ``"none"`` (the paper's: "knowledge of an expert policy is not assumed"): ``D = 0``.
  The deferred mode is an absorbing state of value 0, so ⊥ is a *stopping* action that
  trades the target's future rewards for ``-c``. The rule therefore depends on where the
  reward's zero lies: it hands over only where the target's expected future return is
  below ``-c``; with positive per-step rewards (or any reward shifted up enough) it never
  defers, as in the paper's Diabetes row, and shifting every reward by a constant changes
  its decisions although it changes no policy's ranking.
* ``"known"``: ``D = V^0``, the value of the ``expert_policy`` passed to ``fit`` on the same
  model, ``V^0_t(s) = sum_a pi_0(a | s, t) [R_t(s, a) + sum_s' P_t(s' | s, a) V^0_{t+1}(s')]``
  (0.1.0's planning, which knows the expert; ``"policy"`` is its old name).
* ``"behavior"``: ``D = V^b``, the same with the action frequencies of the batch data
  (:func:`behavior_policy`) in place of the expert's table.

Whatever ``D`` is, evaluating the rule (``permanent=True``) hands the episode to the
expert at the first ⊥, for good. It models the non-stationary dynamics, but once it
defers control never returns, so it cannot defer *pre-emptively* through a risky stretch
and hand back afterwards as SLTD does.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import numpy as np

from agents.base import DeferralAgent
from agents.baselines._common import logged_steps
from agents.data import EpisodeDataset
from agents.sltd.agent import resolve_reward_inputs
from agents.sltd.posterior import TabularPosterior, check_reward_inputs, check_reward_prior
from sltd_envs.core.checks import check_cost, check_real
from sltd_envs.core.policies import check_fit_inputs

#: Relative tolerance under which "defer" and "continue" count as a tie (ties do not defer).
TIE_RTOL = 1e-9
#: What the deferred mode is worth (see the module docstring); ``"policy"`` is the old
#: name of ``"known"``, kept as an alias.
EXPERT_MODELS = ("none", "known", "behavior", "policy")


def plan_augmented(
    P: np.ndarray, R: np.ndarray, target: np.ndarray, expert: np.ndarray | None, costs: Iterable[float]
) -> dict[str, np.ndarray]:
    """Optimal-stopping DP of the augmented MDP on a given per-step model.

    Args:
        P: Transitions (T, S, A, S_next) with ``S_next >= S``; next states ``>= S`` are
            absorbing terminal states worth 0 (the posterior's terminal state).
        R: Expected rewards (T, S, A).
        target: Policy table (T, S, A).
        expert: Policy table (T, S, A) whose value the deferred mode earns, or ``None``
            for an absorbing deferred mode of value 0 (no expert model).
        costs: Deferral costs, one plan per cost.

    Returns:
        Dict of arrays with a leading cost axis G: ``decisions`` (G, T, S) bool (⊥ at
        (s, t) when not handed over yet), ``value`` (G, T + 1, S) = ``V``,
        ``continue_value`` (G, T, S) = ``C`` and ``defer_value`` (T, S) = ``D``, i.e.
        ``V^0`` or 0 (before subtracting the cost).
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
        if expert is not None:  # else the deferred mode is worth 0 and v0 stays 0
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

    It plans on the **posterior-mean per-step model** of the batch data, SLTD's ``K = 1``
    model with the same priors, without bootstraps: for every step ``t`` the mean of SLTD's
    Dirichlet transition posterior (``prior`` pseudo-counts per next state, so unvisited
    rows are uniform) and the posterior-mean expected reward under SLTD's reward prior and
    ``reward_inputs`` (:meth:`agents.sltd.TabularPosterior.mean_transitions` /
    ``mean_rewards``; episodes that terminate early move to an absorbing terminal state
    worth 0). See :mod:`agents.baselines.augmented_mdp` for the DP. The returned policy is
    ``permanent``: :func:`agents.evaluate` and :func:`agents.exact_value` keep the expert
    acting after the first deferral. Its ``probabilities`` are the 0/1 decisions (the DP is
    deterministic) and its ``arrays`` hold ``defer_value`` (``D - c``) and
    ``continue_value`` (``C``); :meth:`fit_grid` computes the model and ``D`` once for a
    whole grid of costs.

    Args:
        cost: Deferral cost c >= 0, paid once on hand-over.
        prior: Dirichlet pseudo-count per next state of the transition posterior.
        expert_model: What the deferred mode is worth. ``"none"`` (the default, the
            paper's "knowledge of an expert policy is not assumed"): an absorbing state of
            value 0, so the rule depends on where the reward's zero lies and **never
            defers when every per-step reward is positive** (it hands over only where
            the target's expected future return falls below ``-c``). ``"known"``: the
            value of the ``expert_policy`` passed to :meth:`fit` (0.1.0's default, which
            plans against the expert's value; ``"policy"`` is accepted as its old name).
            ``"behavior"``: the value of the action frequencies of the batch data.
        reward_prior: SLTD's reward prior (:class:`agents.SLTD`); ``None`` is SLTD's
            default.
        reward_inputs: What the step reward depends on, as in :class:`agents.SLTD`
            (``None``: the dataset's declaration, else ``"state_action"``).

    Example:
        >>> import gymnasium as gym, sltd_envs
        >>> from agents import AugmentedMDP, collect
        >>> env = gym.make("sltd/Synthetic-v0")
        >>> tar, exp = env.unwrapped.target_policy, env.unwrapped.expert_policy
        >>> data = collect(env, exp, n_episodes=100, seed=0)
        >>> g = AugmentedMDP(cost=0.01).fit(data, tar, exp)
        >>> g.permanent, g.params["cost"], g.params["expert_model"]
        (True, 0.01, 'none')
    """

    def __init__(
        self,
        cost: float = 0.0,
        *,
        prior: float = 1.0,
        expert_model: str = "none",
        reward_prior: float | str | None = None,
        reward_inputs: str | None = None,
    ) -> None:
        self.cost = check_cost(cost)
        self.prior = check_real(prior, "prior", minimum=0, strict=True)
        if not isinstance(expert_model, str) or expert_model not in EXPERT_MODELS:
            raise ValueError(f"expert_model must be one of {EXPERT_MODELS}, got {expert_model!r}")
        self.expert_model = "known" if expert_model == "policy" else expert_model
        if reward_prior is not None and not isinstance(reward_prior, str):
            reward_prior = check_real(reward_prior, "reward_prior", minimum=0, strict=True)
        self.reward_prior = check_reward_prior(reward_prior)
        self.reward_inputs = None if reward_inputs is None else check_reward_inputs(reward_inputs)

    @property
    def name(self) -> str:
        """``"Augmented-MDP"``, ``"Augmented-MDP (expert known)"`` or ``"Augmented-MDP (behaviour)"``."""
        return {"none": "Augmented-MDP", "known": "Augmented-MDP (expert known)"}.get(
            self.expert_model, "Augmented-MDP (behaviour)"
        )

    def _fit_grid(self, dataset: EpisodeDataset, target_policy: Any, expert_policy: Any, grid: dict) -> dict:
        """Plan on the posterior-mean model for every cost of a grid (the model and ``D`` once)."""
        target, expert = check_fit_inputs(dataset, target_policy, expert_policy, who=self.name)
        points = self._grid(grid)
        deferred = {"none": None, "known": expert}.get(self.expert_model)
        if self.expert_model == "behavior":
            deferred = behavior_policy(dataset)
        reward_inputs = resolve_reward_inputs(self.reward_inputs, dataset)
        post = TabularPosterior.from_dataset(
            dataset, prior=self.prior, reward_prior=self.reward_prior, reward_inputs=reward_inputs
        )
        T = dataset.horizon
        P = np.stack([post.mean_transitions(t) for t in range(T)])
        R = np.stack([post.mean_rewards(t) for t in range(T)])
        res = plan_augmented(P, R, target, deferred, [c for (c,) in points])
        out = {}
        for i, (c,) in enumerate(points):
            d = res["decisions"][i]
            arrays = {"defer_value": res["defer_value"] - c, "continue_value": res["continue_value"][i]}
            out[(c,)] = self._policy(
                (c,), d.astype(np.float64), d, arrays=arrays, permanent=True, params={"reward_inputs": reward_inputs}
            )
        return out

    def _params(self) -> dict[str, Any]:
        return {
            "cost": self.cost,
            "prior": self.prior,
            "expert_model": self.expert_model,
            "reward_prior": self.reward_prior,
            "reward_inputs": self.reward_inputs,
        }
