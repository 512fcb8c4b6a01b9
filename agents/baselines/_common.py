"""What the tabular baselines share: myopic costs, (state, step) features and the solver.

The input checks live in :mod:`sltd_envs.core.checks` and
:func:`sltd_envs.core.policies.check_fit_inputs`, shared with :class:`agents.SLTD`, so a
user gets the same error from every agent for the same mistake.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from scipy.optimize import minimize

from agents.data import EpisodeDataset

#: Feature maps of (state, step) for the supervised baselines.
FEATURES = ("onehot", "additive")


def logged_steps(dataset: EpisodeDataset) -> dict[str, np.ndarray]:
    """Zero-based ``t``, ``s``, ``a`` and ``r`` of every logged step."""
    tr = dataset.transitions()
    return {
        "t": tr["t"].astype(np.int64),
        "s": (tr["obs"] - dataset.observation_space.start).astype(np.int64),
        "a": (tr["action"] - dataset.action_space.start).astype(np.int64),
        "r": tr["reward"].astype(np.float64),
    }


def myopic_rewards(dataset: EpisodeDataset) -> np.ndarray:
    """Empirical immediate reward ``r^(t, s, a)``, shape (T, S, A), from the logged steps.

    The mean logged reward of each (t, s, a). An action the expert never took in (t, s)
    gets the mean over the actions it did take there (no evidence of an action effect,
    so none is invented); a (t, s) never visited gets the mean of all logged rewards
    (such cells carry no training weight anyway). The empirical mean, not the SLTD
    posterior mean, is used on purpose: the posterior's reward prior pulls rarely tried
    actions towards the average reward, which would hand a myopic learner an action
    effect that is only prior noise.
    """
    T, S, A = dataset.horizon, dataset.n_states, dataset.n_actions
    d = logged_steps(dataset)
    tot = np.zeros((T, S, A))
    n = np.zeros((T, S, A))
    np.add.at(tot, (d["t"], d["s"], d["a"]), d["r"])
    np.add.at(n, (d["t"], d["s"], d["a"]), 1.0)
    overall = float(d["r"].mean()) if d["r"].size else 0.0
    cell_n = n.sum(axis=-1, keepdims=True)
    cell_mean = np.divide(tot.sum(axis=-1, keepdims=True), cell_n, out=np.full((T, S, 1), overall), where=cell_n > 0)
    return np.divide(tot, n, out=np.broadcast_to(cell_mean, (T, S, A)).copy(), where=n > 0)


def feature_matrix(horizon: int, n_states: int, kind: str) -> np.ndarray:
    """Features of every (t, s) cell, one row per cell in the order ``t * S + s``.

    ``"onehot"``: one indicator per (state, step) pair, a tabular model (T·S features).
    ``"additive"``: one indicator per state plus one per step plus a bias (S + T + 1
    features), a model that shares strength across steps but cannot express
    state-step interactions.
    """
    if kind not in FEATURES:
        raise ValueError(f"features must be one of {FEATURES}, got {kind!r}")
    T, S = horizon, n_states
    if kind == "onehot":
        return np.eye(T * S)
    t, s = np.divmod(np.arange(T * S), S)
    return np.hstack([np.eye(S)[s], np.eye(T)[t], np.ones((T * S, 1))])


def sigmoid(z: np.ndarray) -> np.ndarray:
    """The logistic function, without overflow."""
    return 0.5 * (1 + np.tanh(z / 2))


def lbfgs(objective: Callable[..., tuple[float, np.ndarray]], n_params: int, *args: Any) -> np.ndarray:
    """The minimizer of a smooth ``objective(x, *args) -> (value, gradient)``: L-BFGS from 0, tight tolerances."""
    options = {"maxiter": 10_000, "gtol": 1e-12, "ftol": 1e-15}
    return minimize(objective, np.zeros(n_params), args=args, jac=True, method="L-BFGS-B", options=options).x
