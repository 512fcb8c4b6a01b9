"""Mozannar & Sontag (2020) baseline: the consistent surrogate L_CE^α, applied step by step.

"Consistent Estimators for Learning to Defer to an Expert" trains one softmax over the
K labels plus a deferral output ⊥. With ``p = softmax(z)``, label ``y`` and the expert's
prediction ``m``::

    L_CE^α = -(α·1[m = y] + 1[m ≠ y]) log p_y - 1[m = y] log p_⊥,

and the model defers when the ⊥ logit is the largest (α = 1 is the consistent case).
For a general cost vector ``c(i)`` over the K + 1 options the cost-sensitive form is
``L = -sum_i (max_j c(j) - c(i)) log p_i``, which reduces to the above for 0-1 costs.

**Sequential, myopic adaptation (our definition).** Options are the A actions plus ⊥;
features are the (state, step) of a logged step. Every logged step ``i = (t, s, a_i)``
of the batch data (logged by the expert, so ``a_i`` is the expert's prediction ``m``)
gets the myopic *immediate-reward* cost vector

* ``c_i(a) = -r^(t, s, a)`` for each action ``a`` (``r^`` is the empirical mean logged
  reward, :func:`agents.baselines._common.myopic_rewards`; counterfactual rewards are
  never logged, so this estimate stands in for the label),
* ``c_i(⊥) = -r^(t, s, a_i) + c``: deferring executes the expert's own action and pays
  the deferral cost.

The expert is *right* on step ``i`` (``m = y``) when ``a_i`` is a myopically best action,
``c_i(a_i) = min_a c_i(a)``; on those steps the action terms are weighted by α, as
L_CE^α weights ``log p_y``. The loss is the cost-sensitive form with these weights,
``w_i(k) = max_j c_i(j) - c_i(k)`` (times α for actions on expert-right steps). With 0-1
costs and ``c = 0`` this is exactly L_CE^α above (tested). The target policy is not an
input of the loss: as in the paper, the model learns its own recommender jointly with
⊥, and only its ⊥ decision is used (the target acts when it does not defer).

It decides on immediate rewards only, so it is myopic: it cannot see that an action
with a good immediate reward leads somewhere bad later.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from agents.base import DeferralAgent
from agents.baselines._common import feature_matrix, lbfgs, logged_steps, myopic_rewards, sigmoid
from agents.data import EpisodeDataset
from sltd_envs.core.checks import check_cost, check_real
from sltd_envs.core.policies import check_fit_inputs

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
    """L_CE^α learning-to-defer (Mozannar & Sontag 2020), myopic and per step.

    See :mod:`agents.baselines.mozannar` for the exact labels and costs. The model is a
    softmax over the actions plus ⊥, linear in features of (state, step), trained on
    the batch data by L-BFGS on the convex loss with a small L2 penalty. It defers at
    (s, t) when the ⊥ logit is the largest (by more than :data:`MARGIN_TOL`; cells the
    data never visit keep all logits at 0 and do not defer).

    Args:
        cost: Deferral cost c >= 0 added to the expert's myopic cost.
        alpha: α >= 0 of L_CE^α (the paper sweeps :data:`ALPHAS`).
        features: ``"onehot"`` (one indicator per (state, step): a tabular model, the
            default) or ``"additive"`` (state and step indicators plus a bias).
        l2: L2 penalty, on the scale of the summed per-sample loss.

    The fit has no random draws: it is a deterministic function of the data. The policies'
    ``probabilities`` are ``sigmoid(z_⊥ - max_a z_a)`` (above 0.5 exactly where ⊥ is the
    largest logit); ``arrays["p_defer"]`` is the softmax probability of ⊥.

    Example:
        >>> import gymnasium as gym, sltd_envs
        >>> from agents import MozannarDefer, collect
        >>> env = gym.make("sltd/Synthetic-v0")
        >>> tar, exp = env.unwrapped.target_policy, env.unwrapped.expert_policy
        >>> data = collect(env, exp, n_episodes=50, seed=0)
        >>> g = MozannarDefer(cost=0.1, alpha=0.0).fit(data, tar, exp)
        >>> g.params["cost"], g.params["alpha"]
        (0.1, 0.0)
    """

    name = "Mozannar"
    grid_params = ("cost", "alpha")

    def __init__(self, cost: float = 0.0, alpha: float = 1.0, *, features: str = "onehot", l2: float = 1e-3) -> None:
        self.cost = check_cost(cost)
        self.alpha = check_real(alpha, "alpha", minimum=0)
        feature_matrix(1, 1, features)  # validates the name
        self.features = features
        self.l2 = check_real(l2, "l2", minimum=0, strict=True)  # keeps cells without data at logit 0

    def _fit_grid(self, dataset: EpisodeDataset, target_policy: Any, expert_policy: Any, grid: dict) -> dict:
        """Train for every (c, α) of a grid (the myopic costs once); the target only fixes the sizes."""
        check_fit_inputs(dataset, target_policy, expert_policy, who=self.name)
        pairs = self._grid(grid)
        T, S, A = dataset.horizon, dataset.n_states, dataset.n_actions
        r_hat = myopic_rewards(dataset)
        d = logged_steps(dataset)
        costs_i = -r_hat[d["t"], d["s"]]  # (N, A)
        cell = d["t"] * S + d["s"]
        phi = feature_matrix(T, S, self.features)
        out = {}
        for pair in pairs:
            w = ce_alpha_weights(costs_i, d["a"], *pair)
            cell_w = np.zeros((T * S, A + 1))
            np.add.at(cell_w, cell, w)
            z = fit_softmax(phi, cell_w, self.l2, len(cell)).reshape(T, S, A + 1)
            margin = z[..., -1] - z[..., :-1].max(axis=-1)
            p = np.exp(z - z.max(axis=-1, keepdims=True))
            p /= p.sum(axis=-1, keepdims=True)
            out[pair] = self._policy(
                pair,
                sigmoid(margin),
                margin > MARGIN_TOL,
                arrays={"p_defer": p[..., -1], "margin": margin},
            )
        return out

    def _params(self) -> dict[str, Any]:
        return {"cost": self.cost, "alpha": self.alpha, "features": self.features, "l2": self.l2}
