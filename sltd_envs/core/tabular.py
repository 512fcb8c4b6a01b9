"""Finite-horizon tabular MDP helpers: validation and exact policy evaluation.

A *time-indexed* tabular MDP is a pair ``(P, R)`` with ``P[t, s, a, s']`` the probability
of moving from ``s`` to ``s'`` under action ``a`` at step ``t`` and ``R[t, s, a]`` the
expected reward collected at that step. A time-indexed policy is a table
``pi[t, s, a]``. Everything here is pure numpy and vectorized over states and actions;
the only Python loop runs over the horizon, which the backward recursion needs.

:func:`tabular_model` builds such a model from a Gymnasium toy-text env (FrozenLake,
Taxi, CliffWalking), with an extra absorbing sink for terminated episodes.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from sltd_envs.core.checks import check_int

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


def tabular_model(
    env: gym.Env | str, horizon: int, *, n_resets: int = 1000, seed: int = 0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The exact finite-horizon model ``(P, R, p0)`` of a toy-text-style env.

    Reads ``env.unwrapped.P``, the table Gymnasium's FrozenLake, Taxi and CliffWalking
    expose: ``P[s][a] = [(prob, next_state, reward, terminated), ...]``.

    Terminal states are absorbing: a transition flagged ``terminated`` collects its
    reward and goes to an extra *sink* state with index ``S`` (so the model has
    ``S' = S + 1`` states), which loops to itself with zero reward under every action.
    The env's own terminal cells (FrozenLake's holes and goal) keep their rows but are
    only reached through the sink. Steps spent in the sink are not steps the env takes:
    :func:`agents.exact_value` accepts policies and rules over the env's ``S`` states,
    pads the sink (uniform actions, never defers) and leaves its steps out of the
    deferral frequency, so exact and Monte-Carlo figures measure the same thing.

    Args:
        env: An env, or a registered id to ``gym.make``.
        horizon: Decision steps T: at most the env's ``max_episode_steps`` (FrozenLake
            allows 100, Taxi 200), for the model must not describe steps that the time
            limit cuts off; ``gym.make(id, max_episode_steps=T)`` sets another limit.
        n_resets: Seeded resets for the empirical start distribution (see ``p0``).
        seed: First reset seed (resets use ``seed, seed + 1, ...``).

    Returns:
        ``P`` (T, S', A, S') and ``R`` (T, S', A) expected rewards, both read-only
        views of one stationary step repeated T times (``np.array(P)`` copies them:
        Taxi at T = 200 would otherwise take 2.4 GB), and ``p0`` (S',), the start
        distribution: ``env.unwrapped.initial_state_distrib`` where the env has it
        (FrozenLake starts in state 0, Taxi uniformly over its 300 valid starts), else
        the empirical distribution of ``n_resets`` seeded ``env.reset`` calls (which
        reset the env passed in). ``p0`` puts no mass on the sink.

    Raises:
        TypeError: if the env has no ``unwrapped.P``, its spaces are not ``Discrete``
            or ``horizon`` is not an integer.
        ValueError: if ``horizon < 1`` or exceeds the time limit, a row of ``P`` is
            malformed, or ``P`` does not describe the dynamics (Taxi's fickle passenger).
    """
    horizon = check_int(horizon, "horizon")
    n_resets = check_int(n_resets, "n_resets")
    made = isinstance(env, str)
    if made:
        env = gym.make(env)
    try:
        return _tabular_model(env, horizon, n_resets, check_int(seed, "seed", minimum=0))
    finally:
        if made:
            env.close()


def _tabular_model(env: Any, horizon: int, n_resets: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    base = getattr(env, "unwrapped", env)
    table = getattr(base, "P", None)
    if table is None:
        raise TypeError(
            f"{type(base).__name__} has no transition table env.unwrapped.P "
            "(P[s][a] = [(prob, next_state, reward, terminated), ...]); tabular_model needs a toy-text-style env"
        )
    for name in ("observation_space", "action_space"):
        space = getattr(env, name, None)
        if not isinstance(space, gym.spaces.Discrete):
            raise TypeError(f"tabular_model needs a Discrete {name}, got {type(space).__name__}")
        if int(space.start) != 0:
            raise ValueError(f"tabular_model needs a Discrete {name} starting at 0, got start={space.start}")
    if getattr(base, "fickle_passenger", False):
        # Taxi redraws the destination inside step(), outside P: the table would be wrong.
        raise ValueError(
            "env.unwrapped.P does not describe a fickle passenger; make the env with fickle_passenger=False"
        )
    limit = getattr(getattr(env, "spec", None), "max_episode_steps", None)
    if limit is not None and horizon > limit:
        raise ValueError(
            f"horizon {horizon} exceeds the env's max_episode_steps {limit}; "
            f"use horizon <= {limit} or gym.make(..., max_episode_steps={horizon})"
        )
    S, A = int(env.observation_space.n), int(env.action_space.n)
    P1 = np.zeros((S + 1, S + 1, A))  # (s, s', a) while filling, to add whole rows at once
    R1 = np.zeros((S + 1, A))
    for s in range(S):
        for a in range(A):
            try:
                rows = np.asarray(
                    [(float(p), int(ns), float(r), bool(done)) for p, ns, r, done in table[s][a]], dtype=np.float64
                ).reshape(-1, 4)
            except (KeyError, IndexError, TypeError, ValueError) as err:
                raise ValueError(
                    f"env.unwrapped.P[{s}][{a}] must be a list of (prob, next_state, reward, terminated): {err}"
                ) from None
            prob, nxt, rew, done = rows.T
            if not (np.all(np.isfinite(rows)) and np.all(prob >= 0)) or np.any((nxt < 0) | (nxt >= S)):
                raise ValueError(f"env.unwrapped.P[{s}][{a}] holds a negative probability or a state outside [0, {S})")
            if not np.isclose(prob.sum(), 1.0, rtol=0, atol=ROW_SUM_ATOL):
                raise ValueError(f"env.unwrapped.P[{s}][{a}] probabilities sum to {prob.sum()}, not 1")
            np.add.at(P1[s, :, a], np.where(done > 0, S, nxt).astype(np.int64), prob)
            R1[s, a] = prob @ rew
    P1[S, S, :] = 1.0  # the sink: absorbing, zero reward
    P1 = np.ascontiguousarray(P1.transpose(0, 2, 1))
    p0 = np.zeros(S + 1)
    start = getattr(base, "initial_state_distrib", None)
    if start is not None:
        start = np.asarray(start, dtype=np.float64)
        if start.shape != (S,) or np.any(start < 0) or not np.isclose(start.sum(), 1.0):
            raise ValueError(f"env.unwrapped.initial_state_distrib must be a distribution of shape ({S},)")
        p0[:S] = start
    else:
        starts = np.array([int(env.reset(seed=seed + i)[0]) for i in range(n_resets)])
        if np.any((starts < 0) | (starts >= S)):
            raise ValueError(f"env.reset returned a start state outside [0, {S})")
        p0[:S] = np.bincount(starts, minlength=S) / n_resets
    P = np.broadcast_to(P1, (horizon, *P1.shape))
    R = np.broadcast_to(R1, (horizon, *R1.shape))
    return P, R, p0
