"""Madras, Pitassi & Zemel (2018) baseline: a rejector beside a fixed predictor, per step.

"Predict Responsibly" learns to defer with a rejector ``r(x) in [0, 1]`` separate from
the classifier, minimizing ``(1 - r)·ℓ(y, ŷ) + r·ℓ(y, ŷ_D)`` (plus a price for
deferring). As in the paper ("We modify it to use π_tar"), the predictor is the fixed
target policy and the decision maker is the expert, so only the rejector is learned.

**Sequential adaptation (our definition).** The rejector is ``r(s, t) = sigmoid(theta ·
phi(s, t))`` over features of (state, step). Every logged step ``i = (t, s, y_i)`` of the
batch data (logged by the expert) contributes

    (1 - r(s, t)) · ℓ_tar,i + r(s, t) · (ℓ_exp,i + c),

and the sum is minimized with a small L2 penalty by L-BFGS; the rejector defers where
``r(s, t) > 1/2``. The losses depend on ``label``:

* ``"expert_action"`` (the default; the paper's "classifiers are trained on the samples
  of an expert's decisions"): the label is the logged action ``y_i``, and both losses
  are log-losses, ``ℓ_tar,i = -log max(pi_tar(y_i | s, t), δ)`` and ``ℓ_exp,i = -log
  max(pi_0(y_i | s, t), δ)`` with δ = :data:`~agents.baselines._common.LOG_LOSS_DELTA`
  = 10^-3. (With 0-1 losses a rejector could never defer at c >= 1, five of the paper's
  eleven costs, and would merely equal :class:`~agents.DisagreementDefer` below.)
* a reward label (``"next_reward"``, ``"return_to_go"``, ``"immediate_reward"``; see
  :func:`~agents.baselines._common.step_labels`): ``ℓ_exp,i = -y_i``, the expert's logged
  outcome, and ``ℓ_tar,i = -ŷ_tar(t, s)``, the target's expected label in the cell. Its
  outcome is counterfactual, so it is estimated from the logged steps of the target's own
  actions: ``ŷ_tar = sum_a pi_tar(a) ŷ(t, s, a) / sum_a pi_tar(a)`` over the actions
  logged in the cell (ŷ the mean logged label), i.e. the target restricted to what the
  data show. A cell where the target's greedy action was never logged carries no
  training weight, and its decision follows ``unidentified``; ``unidentified="pooled"``
  is 0.1.0's literal choice instead (:func:`~agents.baselines._common.myopic_rewards`:
  the cell's mean over the expert's actions stands in for every unlogged action, and
  every visited cell is trained on).

**Per-cell optimum.** With one-hot features the objective separates by cell: cell (t, s)
contributes ``G · sigmoid(z) + l2 · z^2`` (up to a constant and 1/N), with the cell's
*gain* ``G = sum_i (ℓ_exp,i + c - ℓ_tar,i)`` over its logged steps. Its minimizer
``z*`` solves ``G·sigmoid'(z) = -2 l2 z``, so ``sign(z*) = -sign(G)``: the rejector
defers exactly where ``G < 0``, i.e. where the deferral *signal*

    D(t, s) = mean_i (ℓ_tar,i - ℓ_exp,i)

exceeds the cost c. For ``"expert_action"``, ``D = mean_i [log max(pi_0(y_i), δ) - log
max(pi_tar(y_i), δ)]``: the expert's log-likelihood advantage on its own logged actions
(about the KL divergence from pi_0 to the clipped target where the data are many). For a
reward label it is the expert's mean logged label minus the target's estimated one.
:meth:`MadrasDefer.fit` stores ``D`` (``arrays["signal"]``, 0 where unidentified) and the
identified cells (``arrays["identified"]``). On envs where both policies are fixed
regimens (HIV Case II: one drug combination each at every visit, ε-soft), the expected
``D`` is the same in every cell, so the rejector defers everywhere or nowhere up to
sampling noise; on Synthetic-v0 and Diabetes, where the policies agree in some cells and
disagree in others, it varies (tested).

**Unidentified cells** (never visited for ``"expert_action"``; the target's greedy action
never logged for a reward label): ``unidentified="prior"`` (default) keeps the fitted
model's value, which with one-hot features is the L2 prior's ``z = 0``, ``r = 1/2``, and
does not defer (a tie goes to the target); with ``"additive"`` features it is the
model's extrapolation from the state and step effects learned in other cells.
``"defer"`` and ``"target"`` force the decision (``probabilities`` 1 or 0 there). The
expert's cell mean is never copied in silently (only ``"pooled"`` does, by name).
``counterfactual="additive"`` shrinks the unidentified set for reward labels instead: an
unlogged (t, s, a) takes the (state, action) + step least-squares estimate of
:func:`~agents.baselines._common.label_estimates` where (s, a) was logged at some step.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from agents.base import DeferralAgent
from agents.baselines._common import (
    LABELS,
    LOG_LOSS_DELTA,
    UNIDENTIFIED,
    check_choice,
    check_counterfactual,
    feature_matrix,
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
    features: np.ndarray,
    cell_gain: np.ndarray,
    cell_base: float,
    l2: float,
    n_samples: int,
    *,
    method: str = "auto",
) -> np.ndarray:
    """Minimize :func:`rejector_objective`; returns the (C,) logits.

    Args:
        features, cell_gain, cell_base, l2, n_samples: As for :func:`rejector_objective`.
        method: ``"lbfgs"`` (L-BFGS from theta = 0 on the joint problem, 0.1.0's solver),
            ``"per_cell"`` (one-hot features only: :func:`fit_rejector_per_cell`, exact to
            machine precision and about a hundred times faster on Diabetes' 1248 cells) or
            ``"auto"`` (per cell when the features are one-hot, else L-BFGS).
    """
    if method not in ("auto", "lbfgs", "per_cell"):
        raise ValueError(f"method must be 'auto', 'lbfgs' or 'per_cell', got {method!r}")
    onehot = features.shape[0] == features.shape[1] and np.array_equal(features, np.eye(features.shape[0]))
    if method == "per_cell" and not onehot:
        raise ValueError("method='per_cell' needs one-hot features")
    if method == "per_cell" or (method == "auto" and onehot):
        return fit_rejector_per_cell(cell_gain, l2)
    theta = lbfgs(rejector_objective, features.shape[1], features, cell_gain, cell_base, l2, max(n_samples, 1))
    return features @ theta


def fit_rejector_per_cell(cell_gain: np.ndarray, l2: float, *, n_iter: int = 200) -> np.ndarray:
    """Per-cell minimizers of ``G · sigmoid(z) + l2 · z^2`` (the one-hot rejector), by bisection.

    With one-hot features :func:`rejector_objective` is, up to 1/N and a constant, a sum of
    these scalar problems, one per cell. The minimizer lies on the side ``z · G <= 0``
    (``z = 0`` for ``G = 0``), where the objective is strictly convex (its second
    derivative ``G sigmoid'(z)(1 - 2 sigmoid(z)) + 2 l2`` is positive there), so it is the
    unique root of the derivative ``G sigmoid'(z) + 2 l2 z`` in the bracket between 0 and
    ``-G / (8 l2)`` (beyond which ``2 l2 |z|`` exceeds ``|G| / 4 >= |G sigmoid'|``).
    Bisection halves that bracket ``n_iter`` times, all cells at once.
    """
    G = np.asarray(cell_gain, dtype=np.float64)
    lo = np.where(G > 0, -G / (8 * l2) - 1.0, 0.0)
    hi = np.where(G > 0, 0.0, -G / (8 * l2) + 1.0)
    for _ in range(n_iter):
        mid = 0.5 * (lo + hi)
        r = sigmoid(mid)
        up = G * r * (1 - r) + 2 * l2 * mid > 0  # the derivative is increasing in the bracket
        hi, lo = np.where(up, mid, hi), np.where(up, lo, mid)
    z = 0.5 * (lo + hi)
    return np.where(G == 0, 0.0, z)


def step_losses(
    dataset: EpisodeDataset,
    target: np.ndarray,
    expert: np.ndarray,
    label: str,
    unidentified: str,
    counterfactual: str | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-step losses ``(ℓ_tar, ℓ_exp)`` (N,) of the logged steps and the (T, S) identified cells.

    See the module docstring for the losses of each label. Steps in unidentified cells
    get both losses 0 (no training weight) unless ``unidentified == "pooled"``, which
    reproduces 0.1.0's immediate-reward losses for every visited cell. With
    ``counterfactual="additive"`` the target's unlogged outcomes come from
    :func:`~agents.baselines._common.label_estimates`, and a visited cell is identified where
    the target's greedy action has an estimate.
    """
    d = logged_steps(dataset)
    T, S, A = target.shape
    counts = np.zeros((T, S, A))
    np.add.at(counts, (d["t"], d["s"], d["a"]), 1.0)
    if label == "expert_action":
        floor = LOG_LOSS_DELTA
        loss_tar = -np.log(np.maximum(target[d["t"], d["s"], d["a"]], floor))
        loss_exp = -np.log(np.maximum(expert[d["t"], d["s"], d["a"]], floor))
        return loss_tar, loss_exp, label_identified(label, counts, target)
    y = step_labels(dataset, label)
    if unidentified == "pooled":
        # 0.1.0's literal losses: the expert's cell mean stands in for unlogged actions.
        r_hat = myopic_rewards(dataset) if label == "immediate_reward" else pooled_means(dataset, y)
        loss_tar = -np.einsum("tsa,tsa->ts", target, r_hat)[d["t"], d["s"]]
        return loss_tar, -y, counts.sum(axis=-1) > 0
    mean, known = label_estimates(dataset, y, counterfactual)
    visited = counts.sum(axis=-1) > 0
    identified = label_identified(label, known.astype(np.float64), target) & visited
    on_logged = np.where(known, target, 0.0)
    mass = on_logged.sum(axis=-1)
    y_tar = np.divide((on_logged * mean).sum(axis=-1), mass, out=np.zeros((T, S)), where=mass > 0)
    keep = identified[d["t"], d["s"]]
    loss_tar = np.where(keep, -y_tar[d["t"], d["s"]], 0.0)
    loss_exp = np.where(keep, -y, 0.0)
    return loss_tar, loss_exp, identified


class MadrasDefer(DeferralAgent):
    """Learning to defer with a separate rejector (Madras et al. 2018), per step.

    See :mod:`agents.baselines.madras` for the exact losses, each label's per-cell optimum
    and the unidentified cells. The predictor is the fixed target policy; the rejector
    ``r(s, t)`` is logistic in features of (state, step) and trained on the batch data
    (numpy/scipy, no torch).

    Args:
        cost: Deferral cost c >= 0 added to the expert's loss.
        label: What the losses compare (:data:`~agents.baselines._common.LABELS`):
            ``"expert_action"`` (default: log-losses of both policies on the logged
            action), ``"next_reward"``, ``"return_to_go"`` (not myopic) or
            ``"immediate_reward"`` (0.1.0's label; with ``unidentified="pooled"`` it is
            0.1.0's Madras bit for bit).
        unidentified: The decision in cells the label leaves unidentified:
            ``"prior"`` (default), ``"defer"``, ``"target"`` or ``"pooled"`` (reward
            labels only: 0.1.0's fallback); see the module docstring.
        counterfactual: ``None`` (default: an unlogged (t, s, a) has no outcome) or
            ``"additive"`` (reward labels only: estimate it from (state, action) + step
            features, :func:`~agents.baselines._common.label_estimates`, so that fewer cells
            are unidentified). Left out of ``params`` when ``None``.
        features: ``"onehot"`` (one indicator per (state, step), the default) or
            ``"additive"`` (state and step indicators plus a bias).
        l2: L2 penalty, on the scale of the summed per-sample loss; it keeps the logits
            finite (the loss is linear in ``r``) and cells without data at ``r = 1/2``,
            which does not defer.

    The fit has no random draws: it is a deterministic function of the data. The policies'
    ``probabilities`` are ``r(s, t)`` (1 or 0 where ``unidentified`` forces the decision);
    the target acts where they do not defer (no ``acting_policy``). :meth:`fit_grid`
    computes the losses once.

    Raises:
        ValueError: for an unknown label or ``unidentified`` value, or ``"pooled"`` with
            the ``"expert_action"`` label (its cells have no unlogged outcome to fill).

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

    def __init__(
        self,
        cost: float = 0.0,
        *,
        label: str = "expert_action",
        unidentified: str = "prior",
        counterfactual: str | None = None,
        features: str = "onehot",
        l2: float = 1e-3,
    ) -> None:
        self.cost = check_cost(cost)
        self.label = check_choice(label, "label", LABELS)
        self.counterfactual = check_counterfactual(counterfactual, label, unidentified)
        self.unidentified = check_choice(unidentified, "unidentified", UNIDENTIFIED)
        if label == "expert_action" and unidentified == "pooled":
            raise ValueError("unidentified='pooled' fills unlogged rewards; the 'expert_action' label has none")
        feature_matrix(1, 1, features)  # validates the name
        self.features = features
        self.l2 = check_real(l2, "l2", minimum=0, strict=True)  # keeps cells without data at logit 0

    def _fit_grid(self, dataset: EpisodeDataset, target_policy: Any, expert_policy: Any, grid: dict) -> dict:
        """Train the rejector for every cost of a grid (the losses once)."""
        target, expert = check_fit_inputs(dataset, target_policy, expert_policy, who=self.name)
        points = self._grid(grid)
        T, S = dataset.horizon, dataset.n_states
        loss_tar, loss_exp, identified = step_losses(
            dataset, target, expert, self.label, self.unidentified, self.counterfactual
        )
        d = logged_steps(dataset)
        cell = d["t"] * S + d["s"]
        weighted = identified.ravel()[cell] | (self.unidentified == "pooled")
        counts = np.bincount(cell, weights=weighted.astype(np.float64), minlength=T * S)
        gain0 = np.bincount(cell, weights=loss_exp - loss_tar, minlength=T * S)
        signal = np.divide(-gain0, counts, out=np.zeros(T * S), where=counts > 0).reshape(T, S)
        phi = feature_matrix(T, S, self.features)
        forced = None if self.unidentified in ("prior", "pooled") else ~identified
        # 0.1.0's literal variant keeps 0.1.0's solver, so that it reproduces 0.1.0 bit for bit.
        legacy = self.label == "immediate_reward" and self.unidentified == "pooled"
        solver = "lbfgs" if legacy else "auto"
        out = {}
        for (c,) in points:
            z = fit_rejector(phi, gain0 + c * counts, float(loss_tar.sum()), self.l2, len(cell), method=solver).reshape(
                T, S
            )
            prob, dec = sigmoid(z), z > LOGIT_TOL
            if forced is not None:
                value = self.unidentified == "defer"
                prob, dec = np.where(forced, float(value), prob), np.where(forced, value, dec)
            arrays = {"logit": z}
            if not legacy:
                arrays.update(signal=signal, identified=identified.astype(np.float64))
            out[(c,)] = self._policy((c,), prob, dec, arrays=arrays)
        return out

    def _params(self) -> dict[str, Any]:
        return {
            "cost": self.cost,
            "label": self.label,
            "unidentified": self.unidentified,
            **({} if self.counterfactual is None else {"counterfactual": self.counterfactual}),
            "features": self.features,
            "l2": self.l2,
        }
