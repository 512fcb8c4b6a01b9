"""What every tabular baseline shares: input checks, myopic costs and (state, step) features.

The checks mirror :class:`agents.SLTD`'s (same messages, same exception types), so a
user gets the same error from every agent for the same mistake.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces

from agents.data import EpisodeDataset
from agents.sltd.agent import _real, policy_table

#: Feature maps of (state, step) for the supervised baselines.
FEATURES = ("onehot", "additive")


def check_cost(cost: Any, name: str = "cost") -> float:
    """A finite, non-negative deferral cost."""
    value = _real(cost, name)
    if value < 0:
        raise ValueError(f"{name} must be >= 0, got {cost}")
    return value


def check_l2(l2: Any) -> float:
    """A finite, positive L2 penalty (it keeps cells without data at logit 0)."""
    value = _real(l2, "l2")
    if value <= 0:
        raise ValueError(f"l2 must be > 0, got {l2}")
    return value


def prepare(dataset: Any, target_policy: Any, expert_policy: Any, who: str) -> tuple[np.ndarray, np.ndarray]:
    """Validate the ``fit`` arguments and return the (T, S, A) target and expert tables.

    Raises:
        TypeError: if ``dataset`` is not an :class:`~agents.EpisodeDataset` or a policy
            has no table.
        ValueError: for continuous observations, or sizes that disagree between the
            dataset and the policies.
    """
    if not isinstance(dataset, EpisodeDataset):
        raise TypeError(f"dataset must be an EpisodeDataset, got {type(dataset).__name__}")
    if not isinstance(dataset.observation_space, spaces.Discrete):
        raise ValueError(f"{who} needs Discrete observations; discretize continuous states first")
    target = policy_table(target_policy, "target_policy")
    expert = policy_table(expert_policy, "expert_policy")
    if target.shape != expert.shape:
        raise ValueError(f"target {target.shape} and expert {expert.shape} policy tables differ in shape")
    expected = (dataset.horizon, dataset.n_states, dataset.n_actions)
    for what, got, want in zip(("horizon", "state count", "action count"), target.shape, expected, strict=True):
        if got != want:
            raise ValueError(f"the dataset's {what} is {want} but the policies' is {got}")
    return target, expert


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
