"""Mozannar & Sontag (2020) baseline: the consistent surrogate L_CE^α, applied step by step.

"Consistent Estimators for Learning to Defer to an Expert" trains one softmax over the
K labels plus a deferral output ⊥. With ``p = softmax(z)``, label ``y`` and the expert's
prediction ``m``::

    L_CE^α = -(α·1[m = y] + 1[m ≠ y]) log p_y - 1[m = y] log p_⊥,

and the model defers when the ⊥ logit is the largest (α = 1 is the consistent case);
otherwise its own classifier's prediction, the argmax label, is what it recommends
("defer or recommend treatment", the paper's wording). For a general cost vector
``c(i)`` over the K + 1 options the cost-sensitive form is ``L = -sum_i (max_j c(j) -
c(i)) log p_i``, which reduces to the above for 0-1 costs.

**Sequential adaptation (our definition).** Options are the A actions plus ⊥; features
are the (state, step) of a logged step ``i = (t, s, a_i)`` of the batch data (logged by
the expert). The cost vector depends on ``label``:

* ``"expert_action"`` (the default: "classifiers are trained on the samples of an
  expert's decisions"). The label is the logged action ``y_i = a_i``; ``c_i(a) = 1[a ≠
  y_i]`` and ``c_i(⊥) = 1 - pi_0(y_i | s, t) + c``: the expert's prediction ``m`` is a
  fresh draw from pi_0, which agrees with the label with probability ``pi_0(y_i)``. The
  loss is L_CE^α's expectation over that draw: the cost-sensitive weights ``w_i(k) =
  max_j c_i(j) - c_i(k)``, the action terms times ``κ_i = α pi_0(y_i) + 1 - pi_0(y_i)``
  (α on the expert-right share). At c = 0 that is exactly ``-(α π + 1 - π) log p_y - π
  log p_⊥`` with π = pi_0(y_i) (tested).
* a reward label (``"next_reward"``, ``"return_to_go"``, ``"immediate_reward"``; see
  :func:`~agents.baselines._common.step_labels`): ``c_i(a) = -ŷ(t, s, a)``, the mean
  logged label of action a in the cell, and ``c_i(⊥) = -ŷ(t, s, a_i) + c`` (deferring
  executes the expert's own action and pays c). The expert is *right* (``m = y``) when
  ``a_i`` is a best action, ``c_i(a_i) = min_a c_i(a)``; on those steps the action terms
  are weighted by α. An action never logged in the cell has no observed outcome: it gets
  weight 0 (it is never recommended on evidence) and takes no part in the max. A cell
  where the target's greedy action was never logged carries no training weight and
  follows ``unidentified``; ``unidentified="pooled"`` is 0.1.0's literal choice instead
  (the cell's mean over the expert's actions stands in for every unlogged action).

**Per-cell optimum.** With one-hot features the objective separates by cell: cell (t, s)
minimizes ``-sum_k W_k log softmax(z)_k + l2 ||z||^2`` with ``W_k = sum_i w_i(k)`` over its
logged steps. At the minimizer ``z_k = (W_k - W p_k) / (2 l2)``, which orders the logits
as the weights, strictly: the model defers exactly where ``W_⊥ > max_a W_a``, and
recommends ``argmax_a W_a``. For ``"expert_action"`` with ``c <= pi_0(y_i)`` on every
step, ``W_a = sum_{i: y_i = a} κ_i`` and ``W_⊥ = sum_i (pi_0(y_i) - c)``; at α = 1 it
defers iff ``mean_i pi_0(y_i) - c > max_a n_a / n``, which (the empirical frequencies
being close to pi_0, and ``sum_a pi_0(a)^2 <= max_a pi_0(a)``) almost never happens: the
greedy clone of a stochastic expert predicts its actions better than a fresh draw of the
expert does, so at α = 1 the model *is* the greedy expert clone (the "expert clone
(greedy)" row, :class:`ExpertClone`). At α < 1 the action terms shrink and it defers
where the expert is nearly deterministic, i.e. varies from cell to cell wherever
``pi_0`` does (tested on Synthetic-v0 and Diabetes); on HIV's fixed ε-soft regimens the
expected weights are the same in every cell.

**Who acts.** ``act="recommender"`` (the default): where the model does not defer, its
own recommendation acts (``DeferralPolicy.acting_policy``, a deterministic
:class:`~sltd_envs.TabularPolicy`); in cells with no training weight (no logged step, or
unidentified for a reward label) the recommender plays the target's own row.
``act="target"`` is 0.1.0's reading: only the ⊥ decision is used and the target acts.

**Unidentified cells** (never visited for ``"expert_action"``): ``unidentified="prior"``
(default) keeps the fitted model, all-zero logits with one-hot features, which does not
defer (ties do not); with ``"additive"`` features the model's extrapolation from other
cells. ``"defer"`` and ``"target"`` force the decision. With a reward label the model
decides on the first reward(s) only, so it is myopic (``"return_to_go"`` aside).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from agents.base import DeferralAgent
from agents.baselines._common import (
    LABELS,
    UNIDENTIFIED,
    check_choice,
    check_counterfactual,
    feature_matrix,
    greedy_table,
    label_estimates,
    label_identified,
    lbfgs,
    logged_steps,
    myopic_rewards,
    pooled_means,
    sigmoid,
    step_labels,
)
from agents.data import EpisodeDataset
from sltd_envs.core.checks import check_cost, check_real
from sltd_envs.core.policies import TabularPolicy, check_fit_inputs

#: Who acts where the model does not defer (``act=``).
ACTS = ("recommender", "target")

#: The paper's grid for α (Appendix "Hyperparameters and Settings").
ALPHAS = (0.0, 0.2, 0.5, 1.0, 2.0, 5.0, 10.0)
#: The ⊥ logit must beat every action logit by more than this to defer (ties do not).
MARGIN_TOL = 1e-6
#: Relative tolerance for "the expert's action is a myopically best one".
_COST_RTOL = 1e-12


def ce_alpha_weights(costs: np.ndarray, expert_actions: np.ndarray, cost: float, alpha: float) -> np.ndarray:
    """Per-sample weights of the K + 1 options in the cost-sensitive L_CE^α.

    Args:
        costs: (N, A) myopic cost of each action on each sample.
        expert_actions: (N,) the expert's action (its "prediction" m) on each sample.
        cost: Deferral cost c added to the expert's cost for ⊥.
        alpha: α, the weight of the action terms on samples where the expert is right.

    Returns:
        (N, A + 1) non-negative weights ``w_i(k)``; the last column is ⊥.
    """
    costs = np.asarray(costs, dtype=np.float64)
    n = costs.shape[0]
    expert_cost = costs[np.arange(n), expert_actions]
    full = np.concatenate([costs, (expert_cost + cost)[:, None]], axis=1)
    w = full.max(axis=1, keepdims=True) - full
    scale = np.maximum(np.abs(costs).max(axis=1), 1.0)
    right = expert_cost <= costs.min(axis=1) + _COST_RTOL * scale
    w[right, :-1] *= alpha
    return w


def expert_action_weights(
    labels: np.ndarray, expert_prob: np.ndarray, n_actions: int, cost: float, alpha: float
) -> np.ndarray:
    """Per-sample weights of the K + 1 options for the ``"expert_action"`` label.

    Costs ``c(a) = 1[a ≠ y]`` and ``c(⊥) = 1 - pi_0(y) + c``; weights ``w(k) = max_j c(j)
    - c(k)``, the action terms times ``κ = α pi_0(y) + 1 - pi_0(y)`` (L_CE^α's expectation
    over the expert's draw; see the module docstring).

    Args:
        labels: (N,) the logged actions y.
        expert_prob: (N,) ``pi_0(y | s, t)`` of each sample.
        n_actions: A.
        cost: Deferral cost c.
        alpha: α.

    Returns:
        (N, A + 1) non-negative weights; the last column is ⊥.
    """
    n = len(labels)
    costs = np.ones((n, n_actions + 1))
    costs[np.arange(n), labels] = 0.0
    costs[:, -1] = 1.0 - expert_prob + cost
    w = costs.max(axis=1, keepdims=True) - costs
    w[:, :-1] *= (alpha * expert_prob + 1.0 - expert_prob)[:, None]
    return w


def reward_label_weights(costs: np.ndarray, expert_actions: np.ndarray, cost: float, alpha: float) -> np.ndarray:
    """:func:`ce_alpha_weights` for costs with unobserved (NaN) actions: those get weight 0 and no say in the max.

    Args:
        costs: (N, A) cost of each action, NaN where the action was never logged in the cell
            (the expert's own action always was).
        expert_actions, cost, alpha: As for :func:`ce_alpha_weights`.
    """
    costs = np.asarray(costs, dtype=np.float64)
    n = costs.shape[0]
    expert_cost = costs[np.arange(n), expert_actions]
    full = np.concatenate([costs, (expert_cost + cost)[:, None]], axis=1)
    w = np.nanmax(full, axis=1, keepdims=True) - full
    scale = np.maximum(np.nanmax(np.abs(costs), axis=1), 1.0)
    right = expert_cost <= np.nanmin(costs, axis=1) + _COST_RTOL * scale
    w[right, :-1] *= alpha
    return np.nan_to_num(w, nan=0.0)


def ce_alpha_objective(
    params: np.ndarray, features: np.ndarray, cell_weights: np.ndarray, l2: float, n_samples: int
) -> tuple[float, np.ndarray]:
    """Mean cost-sensitive cross-entropy plus ``l2 / N * ||W||^2``, and its gradient.

    Args:
        params: Flat parameters ``W`` of shape (F * (A + 1),).
        features: (C, F) features of the C cells.
        cell_weights: (C, A + 1) per-cell sums of the per-sample weights.
        l2: L2 penalty on the scale of the summed loss.
        n_samples: N, the number of logged steps (the loss is averaged over them).

    Returns:
        ``(value, gradient)``; the objective is convex in ``W``.
    """
    K1 = cell_weights.shape[1]
    W = params.reshape(features.shape[1], K1)
    z = features @ W
    z = z - z.max(axis=1, keepdims=True)
    log_p = z - np.log(np.exp(z).sum(axis=1, keepdims=True))
    value = -(cell_weights * log_p).sum() / n_samples + l2 / n_samples * (W * W).sum()
    dz = np.exp(log_p) * cell_weights.sum(axis=1, keepdims=True) - cell_weights
    grad = features.T @ dz / n_samples + 2 * l2 / n_samples * W
    return float(value), grad.ravel()


def fit_softmax(
    features: np.ndarray, cell_weights: np.ndarray, l2: float, n_samples: int, *, method: str = "auto"
) -> np.ndarray:
    """Minimize :func:`ce_alpha_objective`; returns the (C, A + 1) logits.

    With one-hot features (``features`` is the identity, the default ``"onehot"``
    model) the objective separates into one small strictly convex problem per cell,
    solved to machine precision by :func:`fit_softmax_per_cell` (vectorized Newton; a
    diabetes-sized fit takes 0.05 s instead of about a minute of L-BFGS on the joint
    problem). Shared features use L-BFGS from zero on the joint problem.

    Args:
        features, cell_weights, l2, n_samples: As for :func:`ce_alpha_objective`.
        method: ``"auto"`` (Newton per cell when the features are one-hot and
            ``l2 > 0``, else L-BFGS), ``"newton"`` or ``"lbfgs"``.
    """
    if method not in ("auto", "newton", "lbfgs"):
        raise ValueError(f"method must be 'auto', 'newton' or 'lbfgs', got {method!r}")
    onehot = features.shape[0] == features.shape[1] and np.array_equal(features, np.eye(features.shape[0]))
    if method == "newton" and not (onehot and l2 > 0):
        raise ValueError("method='newton' needs one-hot features and l2 > 0")
    if method == "newton" or (method == "auto" and onehot and l2 > 0):
        return fit_softmax_per_cell(cell_weights, l2)
    F, K1 = features.shape[1], cell_weights.shape[1]
    W = lbfgs(ce_alpha_objective, F * K1, features, cell_weights, l2, max(n_samples, 1))
    return features @ W.reshape(F, K1)


def fit_softmax_per_cell(cell_weights: np.ndarray, l2: float, *, tol: float = 1e-10, max_iter: int = 500) -> np.ndarray:
    """Per-cell minimizers of ``-sum_k w_k log softmax(z)_k + l2 ||z||^2`` (one-hot L_CE^α).

    For one-hot features :func:`ce_alpha_objective` is, up to the factor 1/N, a sum of
    these independent problems, one per (t, s) cell. Each is strictly convex (``l2 >
    0``), so damped Newton steps (gradient ``W p - w + 2 l2 z``, Hessian
    ``W (diag p - p p^T) + 2 l2 I`` with ``W = sum_k w_k``, Armijo backtracking) reach
    the unique minimizer; all cells are iterated at once. Cells without data stay at 0,
    their exact minimizer.

    Args:
        cell_weights: (C, K) non-negative per-cell weights.
        l2: The L2 penalty, > 0.
        tol: Stop when every gradient entry is below ``tol · max(1, W)``.
        max_iter: Newton iterations at most.

    Returns:
        (C, K) logits.

    Raises:
        RuntimeError: if some cell has not converged after ``max_iter`` iterations.
    """
    w = np.asarray(cell_weights, dtype=np.float64)
    C, K = w.shape
    z = np.zeros((C, K))
    total = w.sum(axis=1)
    live = np.flatnonzero(total > 0)
    eye = np.eye(K)

    def objective(zz: np.ndarray, ww: np.ndarray) -> np.ndarray:
        m = zz.max(axis=1, keepdims=True)
        lse = m[:, 0] + np.log(np.exp(zz - m).sum(axis=1))
        return -(ww * zz).sum(axis=1) + ww.sum(axis=1) * lse + l2 * (zz * zz).sum(axis=1)

    for _ in range(max_iter):
        if live.size == 0:
            return z
        zz, ww, W = z[live], w[live], total[live, None]
        p = np.exp(zz - zz.max(axis=1, keepdims=True))
        p /= p.sum(axis=1, keepdims=True)
        g = W * p - ww + 2 * l2 * zz
        done = np.abs(g).max(axis=1) <= tol * np.maximum(1.0, W[:, 0])
        if done.all():
            return z
        H = W[:, :, None] * (p[:, :, None] * eye - p[:, :, None] * p[:, None, :]) + 2 * l2 * eye
        d = -np.linalg.solve(H, g[:, :, None])[:, :, 0]
        f0, slope = objective(zz, ww), (g * d).sum(axis=1)
        step = np.ones(len(live))
        # Armijo backtracking per cell; the last term forgives rounding in f, so that
        # near the minimizer, where f no longer resolves the decrease, full Newton
        # steps (quadratic convergence) are taken instead of stalling.
        slack = 1e-13 * np.maximum(np.abs(f0), 1.0)
        for _ in range(60):
            bad = objective(zz + step[:, None] * d, ww) > f0 + 1e-4 * step * slope + slack
            if not bad.any():
                break
            step[bad] *= 0.5
        z[live] = zz + step[:, None] * d
        live = live[~done]
    raise RuntimeError(f"the per-cell softmax fit did not converge in {max_iter} Newton iterations")


class MozannarDefer(DeferralAgent):
    """L_CE^α learning-to-defer (Mozannar & Sontag 2020), per step, with its own recommender.

    See :mod:`agents.baselines.mozannar` for the exact labels and costs, the per-cell
    optimum and who acts. The model is a softmax over the actions plus ⊥, linear in
    features of (state, step), trained on the batch data on the convex loss with a small
    L2 penalty. It defers at (s, t) when the ⊥ logit is the largest (by more than
    :data:`MARGIN_TOL`; cells the data never visit keep all logits at 0 and do not defer).

    Args:
        cost: Deferral cost c >= 0 added to the expert's cost.
        alpha: α >= 0 of L_CE^α (the paper sweeps :data:`ALPHAS`).
        label: The training label (:data:`~agents.baselines._common.LABELS`):
            ``"expert_action"`` (default), ``"next_reward"``, ``"return_to_go"`` (not
            myopic) or ``"immediate_reward"`` (0.1.0's).
        act: ``"recommender"`` (default: the model's argmax action acts where it does not
            defer, as the returned rule's ``acting_policy``) or ``"target"`` (0.1.0: the
            target acts).
        unidentified: ``"prior"`` (default), ``"defer"``, ``"target"`` or, for reward
            labels, ``"pooled"`` (0.1.0's fallback); see the module docstring. With
            ``label="immediate_reward", act="target", unidentified="pooled"`` the fit is
            0.1.0's Mozannar bit for bit.
        counterfactual: ``None`` (default) or ``"additive"`` (reward labels only: unlogged
            actions' outcomes estimated from (state, action) + step features, as for
            :class:`~agents.MadrasDefer`). Left out of ``params`` when ``None``.
        features: ``"onehot"`` (one indicator per (state, step): a tabular model, the
            default) or ``"additive"`` (state and step indicators plus a bias).
        l2: L2 penalty, on the scale of the summed per-sample loss.

    The fit has no random draws: it is a deterministic function of the data. The policies'
    ``probabilities`` are ``sigmoid(z_⊥ - max_a z_a)`` (above 0.5 exactly where ⊥ is the
    largest logit; 1 or 0 where ``unidentified`` forces the decision);
    ``arrays["p_defer"]`` is the softmax probability of ⊥, ``arrays["identified"]`` marks
    the cells that carried training weight.

    Raises:
        ValueError: for an unknown label, act or ``unidentified`` value, or ``"pooled"``
            with the ``"expert_action"`` label.

    Example:
        >>> import gymnasium as gym, sltd_envs
        >>> from agents import MozannarDefer, collect
        >>> env = gym.make("sltd/Synthetic-v0")
        >>> tar, exp = env.unwrapped.target_policy, env.unwrapped.expert_policy
        >>> data = collect(env, exp, n_episodes=50, seed=0)
        >>> g = MozannarDefer(cost=0.1, alpha=0.0).fit(data, tar, exp)
        >>> g.params["cost"], g.params["alpha"], g.acting_policy.name
        (0.1, 0.0, 'Mozannar-recommender')
    """

    name = "Mozannar"
    grid_params = ("cost", "alpha")

    def __init__(
        self,
        cost: float = 0.0,
        alpha: float = 1.0,
        *,
        label: str = "expert_action",
        act: str = "recommender",
        unidentified: str = "prior",
        counterfactual: str | None = None,
        features: str = "onehot",
        l2: float = 1e-3,
    ) -> None:
        self.cost = check_cost(cost)
        self.alpha = check_real(alpha, "alpha", minimum=0)
        self.label = check_choice(label, "label", LABELS)
        self.counterfactual = check_counterfactual(counterfactual, label, unidentified)
        self.act = check_choice(act, "act", ACTS)
        self.unidentified = check_choice(unidentified, "unidentified", UNIDENTIFIED)
        if label == "expert_action" and unidentified == "pooled":
            raise ValueError("unidentified='pooled' fills unlogged rewards; the 'expert_action' label has none")
        feature_matrix(1, 1, features)  # validates the name
        self.features = features
        self.l2 = check_real(l2, "l2", minimum=0, strict=True)  # keeps cells without data at logit 0

    def _sample_weights(
        self, dataset: EpisodeDataset, target: np.ndarray, expert: np.ndarray
    ) -> tuple[Any, np.ndarray, np.ndarray]:
        """``(weights(c, α) -> (N, A + 1), kept (N,) bool, identified (T, S))`` for the label."""
        d = logged_steps(dataset)
        A = dataset.n_actions
        counts = np.zeros(target.shape)
        np.add.at(counts, (d["t"], d["s"], d["a"]), 1.0)
        if self.label == "expert_action":
            p0 = expert[d["t"], d["s"], d["a"]]
            identified = label_identified(self.label, counts, target)
            return (lambda c, a: expert_action_weights(d["a"], p0, A, c, a)), np.ones(len(p0), bool), identified
        y = step_labels(dataset, self.label)
        if self.unidentified == "pooled":
            if self.label == "immediate_reward":
                r_hat = myopic_rewards(dataset)
            else:
                r_hat = pooled_means(dataset, y)
            costs_i = -r_hat[d["t"], d["s"]]  # (N, A)
            visited = counts.sum(axis=-1) > 0
            return (lambda c, a: ce_alpha_weights(costs_i, d["a"], c, a)), np.ones(len(y), bool), visited
        mean, known = label_estimates(dataset, y, self.counterfactual)
        identified = label_identified(self.label, known.astype(np.float64), target) & (counts.sum(axis=-1) > 0)
        keep = identified[d["t"], d["s"]]
        costs_i = np.where(known, -mean, np.nan)[d["t"], d["s"]][keep]
        return (lambda c, a: reward_label_weights(costs_i, d["a"][keep], c, a)), keep, identified

    def _fit_grid(self, dataset: EpisodeDataset, target_policy: Any, expert_policy: Any, grid: dict) -> dict:
        """Train for every (c, α) of a grid (the labels once)."""
        target, expert = check_fit_inputs(dataset, target_policy, expert_policy, who=self.name)
        pairs = self._grid(grid)
        T, S, A = dataset.horizon, dataset.n_states, dataset.n_actions
        weights, keep, identified = self._sample_weights(dataset, target, expert)
        d = logged_steps(dataset)
        cell = (d["t"] * S + d["s"])[keep]
        phi = feature_matrix(T, S, self.features)
        forced = None if self.unidentified in ("prior", "pooled") else ~identified
        out = {}
        for pair in pairs:
            w = weights(*pair)
            cell_w = np.zeros((T * S, A + 1))
            np.add.at(cell_w, cell, w)
            # n_samples stays the number of logged steps, so dropped cells do not rescale the L2 penalty.
            z = fit_softmax(phi, cell_w, self.l2, len(d["t"])).reshape(T, S, A + 1)
            margin = z[..., -1] - z[..., :-1].max(axis=-1)
            p = np.exp(z - z.max(axis=-1, keepdims=True))
            p /= p.sum(axis=-1, keepdims=True)
            prob, dec = sigmoid(margin), margin > MARGIN_TOL
            if forced is not None:
                value = self.unidentified == "defer"
                prob, dec = np.where(forced, float(value), prob), np.where(forced, value, dec)
            arrays = {"p_defer": p[..., -1], "margin": margin}
            legacy = self.label == "immediate_reward" and self.unidentified == "pooled" and self.act == "target"
            if not legacy:
                arrays["identified"] = identified.astype(np.float64)
            out[pair] = self._policy(pair, prob, dec, arrays=arrays, acting_policy=self._recommender(z, target, cell_w))
        return out

    def _recommender(self, z: np.ndarray, target: np.ndarray, cell_w: np.ndarray) -> TabularPolicy | None:
        """The model's argmax action where its cell carried weight, else the target's row (``act="recommender"``)."""
        if self.act == "target":
            return None
        T, S, A = target.shape
        trained = (cell_w.sum(axis=1) > 0).reshape(T, S)
        table = np.where(trained[..., None], greedy_table(np.argmax(z[..., :-1], axis=-1), A), target)
        return TabularPolicy(table, name=f"{self.name}-recommender")

    def _params(self) -> dict[str, Any]:
        return {
            "cost": self.cost,
            "alpha": self.alpha,
            "label": self.label,
            "act": self.act,
            "unidentified": self.unidentified,
            **({} if self.counterfactual is None else {"counterfactual": self.counterfactual}),
            "features": self.features,
            "l2": self.l2,
        }


class ExpertClone(DeferralAgent):
    """The greedy expert clone: never defers, and acts with the expert's most frequent logged action.

    A fixed rule beside Mozannar's (the row "expert clone (greedy)"): at every (t, s) it
    plays the action the expert logged most often there (ties to the lowest index), the
    behaviour-cloning classifier of the ``"expert_action"`` label without a deferral
    option; where the data never visit (t, s) it plays the target's own row, as Mozannar's
    recommender does. It is returned as a never-deferring :class:`~agents.DeferralPolicy`
    whose ``acting_policy`` is the clone, so the evaluation code composes it like any
    rule. No grid parameters (:attr:`grid_params` is empty); deterministic.

    Example:
        >>> import gymnasium as gym, sltd_envs
        >>> from agents import collect
        >>> env = gym.make("sltd/Synthetic-v0")
        >>> tar, exp = env.unwrapped.target_policy, env.unwrapped.expert_policy
        >>> data = collect(env, exp, n_episodes=20, seed=0)
        >>> g = ExpertClone().fit(data, tar, exp)
        >>> bool(g.decisions.any()), g.acting_policy.name
        (False, 'expert-clone')
    """

    grid_params = ()

    def _fit_grid(self, dataset: EpisodeDataset, target_policy: Any, expert_policy: Any, grid: dict) -> dict:
        """The one rule, after the agents' shared input checks."""
        target, _ = check_fit_inputs(dataset, target_policy, expert_policy, who=self.name)
        d = logged_steps(dataset)
        counts = np.zeros(target.shape)
        np.add.at(counts, (d["t"], d["s"], d["a"]), 1.0)
        visited = counts.sum(axis=-1) > 0
        table = np.where(visited[..., None], greedy_table(np.argmax(counts, axis=-1), target.shape[2]), target)
        clone = TabularPolicy(table, name="expert-clone")
        T, S = target.shape[:2]
        never = np.zeros((T, S))
        return {
            point: self._policy(point, never, never.astype(bool), acting_policy=clone, arrays={"counts": counts})
            for point in self._grid(grid)
        }

    def _params(self) -> dict[str, Any]:
        return {}
