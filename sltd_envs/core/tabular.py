"""Finite-horizon tabular MDP helpers: validation and exact policy evaluation.

A *time-indexed* tabular MDP is a pair ``(P, R)`` with ``P[t, s, a, s']`` the probability
of moving from ``s`` to ``s'`` under action ``a`` at step ``t`` and ``R[t, s, a]`` the
expected reward collected at that step. A time-indexed policy is a table
``pi[t, s, a]``. Everything here is pure numpy and vectorized over states and actions;
the only Python loop runs over the horizon, which the backward recursion needs.
"""

from __future__ import annotations

import numpy as np

#: Absolute tolerance on probability rows summing to one.
ROW_SUM_ATOL = 1e-8


def validate_model(P: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Check a time-indexed tabular model and return it as float64 arrays.

    Args:
        P: Transition tensor of shape (T, S, A, S).
        R: Expected reward tensor of shape (T, S, A).

    Returns:
        ``(P, R)`` as float64 arrays.

    Raises:
        ValueError: if a shape is wrong, a value is not finite, a probability is
            negative or a row does not sum to one.
    """
    P = np.asarray(P, dtype=np.float64)
    R = np.asarray(R, dtype=np.float64)
    if P.ndim != 4 or P.shape[1] != P.shape[3]:
        raise ValueError(f"P must have shape (T, S, A, S), got {P.shape}")
    if R.shape != P.shape[:3]:
        raise ValueError(f"R must have shape (T, S, A) = {P.shape[:3]}, got {R.shape}")
    if not (np.all(np.isfinite(P)) and np.all(np.isfinite(R))):
        raise ValueError("P and R must be finite (found NaN or inf)")
    if np.any(P < 0):
        raise ValueError("P has negative transition probabilities")
    if not np.allclose(P.sum(axis=-1), 1.0, atol=ROW_SUM_ATOL):
        raise ValueError("every row P[t, s, a, :] must sum to 1")
    return P, R


def validate_policy_table(table: np.ndarray, name: str = "policy") -> np.ndarray:
    """Check a time-indexed policy table ``pi[t, s, a]`` and return it as float64.

    Raises:
        ValueError: if it is not 3-d, has non-finite or negative entries, or a row
            does not sum to one.
    """
    table = np.asarray(table, dtype=np.float64)
    if table.ndim != 3:
        raise ValueError(f"{name} table must have shape (T, S, A), got {table.shape}")
    if not np.all(np.isfinite(table)) or np.any(table < 0):
        raise ValueError(f"{name} table must hold finite non-negative probabilities")
    if not np.allclose(table.sum(axis=-1), 1.0, atol=ROW_SUM_ATOL):
        raise ValueError(f"{name} table rows must sum to 1 over actions")
    return table


def policy_q_values(P: np.ndarray, R: np.ndarray, policy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Backward-evaluate a time-indexed policy exactly.

    Implements ``Q_t(s, a) = R_t(s, a) + sum_s' P_t(s' | s, a) V_{t+1}(s')`` and
    ``V_t(s) = sum_a pi_t(a | s) Q_t(s, a)`` with ``V_T = 0``.

    Args:
        P: Transitions (T, S, A, S).
        R: Expected rewards (T, S, A).
        policy: Action probabilities (T, S, A).

    Returns:
        ``(Q, V)`` with shapes (T, S, A) and (T + 1, S).
    """
    T, S, A, _ = P.shape
    if policy.shape != (T, S, A):
        raise ValueError(f"policy must have shape {(T, S, A)}, got {policy.shape}")
    Q = np.empty((T, S, A))
    V = np.zeros((T + 1, S))
    for t in range(T - 1, -1, -1):
        Q[t] = R[t] + P[t] @ V[t + 1]
        V[t] = np.einsum("sa,sa->s", policy[t], Q[t])
    return Q, V


def state_occupancy(P: np.ndarray, policy: np.ndarray, initial: np.ndarray) -> np.ndarray:
    """Forward state distribution ``d_t(s)`` for ``t = 0..T`` under a policy.

    Args:
        P: Transitions (T, S, A, S).
        policy: Action probabilities (T, S, A).
        initial: Initial state distribution (S,).

    Returns:
        Array of shape (T + 1, S); row ``t`` is the distribution of ``s_t``.
    """
    T, S, _, _ = P.shape
    d = np.zeros((T + 1, S))
    d[0] = initial
    for t in range(T):
        d[t + 1] = np.einsum("s,sa,sax->x", d[t], policy[t], P[t])
    return d


def mixture_table(target: np.ndarray, expert: np.ndarray, defer: np.ndarray) -> np.ndarray:
    """The composed policy: the expert acts where ``defer[t, s]``, the target elsewhere.

    Args:
        target: Target policy table (T, S, A).
        expert: Expert policy table (T, S, A).
        defer: Deferral decisions (T, S), boolean, or probabilities in [0, 1] for a
            stochastic deferral rule.

    Returns:
        The mixture table ``(1 - g) * pi_tar + g * pi_0`` of shape (T, S, A).
    """
    if target.shape != expert.shape:
        raise ValueError(f"target {target.shape} and expert {expert.shape} tables differ in shape")
    g = np.asarray(defer, dtype=np.float64)
    if g.shape != target.shape[:2]:
        raise ValueError(f"defer must have shape (T, S) = {target.shape[:2]}, got {g.shape}")
    if not np.all((g >= 0) & (g <= 1)):
        raise ValueError("defer must lie in [0, 1]")
    return (1 - g)[..., None] * target + g[..., None] * expert
