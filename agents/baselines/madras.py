"""Madras, Pitassi & Zemel (2018) baseline: a rejector beside a fixed predictor, per step.

"Predict Responsibly" learns to defer with a rejector ``r(x) in [0, 1]`` separate from
the classifier, minimizing ``(1 - r)·ℓ(y, ŷ) + r·ℓ(y, ŷ_D)`` (plus a price for
deferring). As in the paper, the predictor is the fixed target policy and the decision
maker is the expert, so only the rejector is learned.

**Sequential, myopic adaptation (our definition).** The rejector is
``r(s, t) = sigmoid(theta · phi(s, t))`` over features of (state, step). Every logged step
``i = (t, s, a_i, r_i)`` of the batch data (logged by the expert) contributes

    (1 - r(s, t)) · ℓ_tar,i + r(s, t) · (ℓ_exp,i + c),

with immediate-reward losses ``ℓ_exp,i = -r_i`` (the expert's logged outcome) and
``ℓ_tar,i = -sum_a pi_tar(a | s, t) r^(t, s, a)`` (the target's expected immediate
reward; its outcome is counterfactual, so the empirical mean reward ``r^`` of
:func:`agents.baselines._common.myopic_rewards` stands in). The sum is minimized with a
small L2 penalty by L-BFGS; the rejector defers where ``r(s, t) > 1/2``. With one-hot
features each cell's optimum has ``r > 1/2`` exactly when the expert's mean immediate
loss plus ``c`` is below the target's there.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from agents.base import DeferralAgent
from agents.baselines._common import feature_matrix, lbfgs, logged_steps, myopic_rewards, sigmoid
from agents.data import EpisodeDataset
from sltd_envs.core.checks import check_cost, check_real
from sltd_envs.core.policies import check_fit_inputs

#: The rejector's logit must exceed this to defer (a tie, logit 0, does not).
LOGIT_TOL = 1e-6


def rejector_objective(
    params: np.ndarray, features: np.ndarray, cell_gain: np.ndarray, cell_base: float, l2: float, n_samples: int
) -> tuple[float, np.ndarray]:
    """Mean expected immediate loss of the rejector plus ``l2 / N * ||theta||^2``, and its gradient.

    Args:
        params: theta, shape (F,).
        features: (C, F) features of the C cells.
        cell_gain: (C,) per-cell sums of ``ℓ_exp,i + c - ℓ_tar,i`` (what deferring adds).
        cell_base: Sum of ``ℓ_tar,i`` over all samples (the loss of never deferring).
        l2: L2 penalty on the scale of the summed loss.
        n_samples: N, the number of logged steps.
    """
    z = features @ params
    r = sigmoid(z)
    value = (cell_base + r @ cell_gain) / n_samples + l2 / n_samples * params @ params
    grad = features.T @ (r * (1 - r) * cell_gain) / n_samples + 2 * l2 / n_samples * params
    return float(value), grad


def fit_rejector(
    features: np.ndarray, cell_gain: np.ndarray, cell_base: float, l2: float, n_samples: int
) -> np.ndarray:
    """Minimize :func:`rejector_objective` with L-BFGS from theta = 0; returns the (C,) logits."""
    theta = lbfgs(rejector_objective, features.shape[1], features, cell_gain, cell_base, l2, max(n_samples, 1))
    return features @ theta


class MadrasDefer(DeferralAgent):
    """Learning to defer with a separate rejector (Madras et al. 2018), myopic and per step.

    See :mod:`agents.baselines.madras` for the exact losses. The predictor is the fixed
    target policy; the rejector ``r(s, t)`` is logistic in features of (state, step) and
    trained on the batch data (numpy/scipy, no torch).

    Args:
        cost: Deferral cost c >= 0 added to the expert's immediate loss.
        features: ``"onehot"`` (one indicator per (state, step), the default) or
            ``"additive"`` (state and step indicators plus a bias).
        l2: L2 penalty, on the scale of the summed per-sample loss; it keeps the logits
            finite (the loss is linear in ``r``) and cells without data at ``r = 1/2``,
            which does not defer.

    The fit has no random draws: it is a deterministic function of the data. The policies'
    ``probabilities`` are ``r(s, t)``; :meth:`fit_grid` computes the immediate losses once.

    Example:
        >>> import gymnasium as gym, sltd_envs
        >>> from agents import MadrasDefer, collect
        >>> env = gym.make("sltd/Synthetic-v0")
        >>> tar, exp = env.unwrapped.target_policy, env.unwrapped.expert_policy
        >>> data = collect(env, exp, n_episodes=50, seed=0)
        >>> MadrasDefer(cost=1.0).fit(data, tar, exp).params["cost"]
        1.0
    """

    name = "Madras"

    def __init__(self, cost: float = 0.0, *, features: str = "onehot", l2: float = 1e-3) -> None:
        self.cost = check_cost(cost)
        feature_matrix(1, 1, features)  # validates the name
        self.features = features
        self.l2 = check_real(l2, "l2", minimum=0, strict=True)  # keeps cells without data at logit 0

    def _fit_grid(self, dataset: EpisodeDataset, target_policy: Any, expert_policy: Any, grid: dict) -> dict:
        """Train the rejector for every cost of a grid (the immediate losses once)."""
        target, _ = check_fit_inputs(dataset, target_policy, expert_policy, who=self.name)
        points = self._grid(grid)
        T, S = dataset.horizon, dataset.n_states
        r_hat = myopic_rewards(dataset)
        d = logged_steps(dataset)
        loss_tar = -np.einsum("tsa,tsa->ts", target, r_hat)[d["t"], d["s"]]
        loss_exp = -d["r"]
        cell = d["t"] * S + d["s"]
        counts = np.bincount(cell, minlength=T * S).astype(np.float64)
        gain0 = np.bincount(cell, weights=loss_exp - loss_tar, minlength=T * S)
        phi = feature_matrix(T, S, self.features)
        out = {}
        for (c,) in points:
            z = fit_rejector(phi, gain0 + c * counts, float(loss_tar.sum()), self.l2, len(cell)).reshape(T, S)
            out[(c,)] = self._policy((c,), sigmoid(z), z > LOGIT_TOL, arrays={"logit": z})
        return out

    def _params(self) -> dict[str, Any]:
        return {"cost": self.cost, "features": self.features, "l2": self.l2}
