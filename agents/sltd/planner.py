"""The deferral DP of SLTD (the "planner" layer): Algorithm 1's backward pass.

Given sampled MDPs, for ``t = T-1, ..., 0`` and every sample ``k``:

    Q_k(t, s, a)   = R_k(t, s, a) + sum_s' P_k(t, s' | s, a) V_mix,k(t+1, s')
    V_tar,k(t, s)  = sum_a pi_tar(a | s, t) Q_k(t, s, a)      (target now, mixture later)
    V_0,k(t, s)    = sum_a pi_0(a | s, t)   Q_k(t, s, a)      (expert now, mixture later)
    g~(s, t)       = (1 / N) sum_k 1[V_tar,k(t, s) < V_0,k(t, s) - c]
    g(s, t)        = 1[g~(s, t) > tau]
    V_mix,k(t, s)  = V_0,k(t, s) - c  if g(s, t) else V_tar,k(t, s)

so the mixture used at ``t`` is the one induced by the decisions already made for
``t+1..T`` (``V_mix(T) = 0``). ``forced`` (T, S) pins the decision of some cells
(``1``: defer, ``0``: never, ``-1``: free), e.g. ``SLTD(unidentified="defer")`` in the
cells the data do not identify; ``g~`` is still reported there, and the pinned decision
is the one the continuation of earlier steps uses. :func:`plan` is vectorized over samples, states, actions
and a whole grid of (c, tau) pairs; :func:`plan_loop` is the plain reference written as
Algorithm 1 reads, kept as the correctness oracle and the speed baseline.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from agents.sltd.posterior import policy_expected_next

VARIANTS = ("full", "stationary", "one_step")
#: Relative tolerance under which V_tar and V_0 - c count as tied (no deferral).
TIE_TOL = 1e-9


@dataclass
class PlanResult:
    """Output of the backward pass for a grid of G (cost, threshold) pairs."""

    probabilities: np.ndarray  #: (G, T, S) g~
    decisions: np.ndarray  #: (G, T, S) bool g
    value_mean: np.ndarray  #: (G, T + 1, S) posterior-mean V_mix (cost-penalized if charged)
    value_std: np.ndarray  #: (G, T + 1, S) posterior sd of V_mix
    n_samples: int  #: N = total pooled samples


def _check_grid(costs: np.ndarray, thresholds: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    costs = np.atleast_1d(np.asarray(costs, dtype=np.float64))
    thresholds = np.atleast_1d(np.asarray(thresholds, dtype=np.float64))
    if costs.shape != thresholds.shape or costs.ndim != 1:
        raise ValueError("costs and thresholds must be 1-d arrays of equal length")
    return costs, thresholds


def _check_forced(forced: np.ndarray | None, T: int, S: int) -> np.ndarray | None:
    """``forced`` as a (T, S) int array with entries in {-1, 0, 1}, or None.

    Raises:
        ValueError: for another shape or other entries.
    """
    if forced is None:
        return None
    f = np.asarray(forced)
    if f.shape != (T, S) or not np.all(np.isin(f, (-1, 0, 1))):
        raise ValueError(f"forced must be a (T, S) = {(T, S)} array of -1 (free), 0 (never) or 1 (defer)")
    return f.astype(np.int8)


def plan(
    samplers: list,
    target: np.ndarray,
    expert: np.ndarray,
    costs: np.ndarray,
    thresholds: np.ndarray,
    *,
    variant: str = "full",
    charge_future_costs: bool = True,
    forced: np.ndarray | None = None,
    on_step: Any = None,
) -> PlanResult:
    """Vectorized backward pass, pooling the samples of every bootstrap.

    Args:
        samplers: One sampler per bootstrap (see :mod:`agents.sltd.posterior`); each
            supplies ``rewards(t) -> (K, S, A)`` (or the policy-averaged
            ``policy_rewards(t, pi) -> (P, K, S)``) and ``expected_next(t, V) -> (G, K, S, A)``
            (or the policy-averaged ``policy_expected_next(t, V, pi) -> (P, G, K, S)``,
            which is much cheaper on a whole grid).
        target, expert: Policy tables (T, S, A).
        costs, thresholds: The (c, tau) grid, each of shape (G,).
        variant: ``"full"``/``"stationary"`` compare long-term values (the stationarity is
            in the samplers' posterior); ``"one_step"`` compares immediate rewards only.
        charge_future_costs: Subtract ``c`` inside the continuation for every future
            deferral (see :class:`agents.SLTD`).
        forced: Optional (T, S) integer array of pinned decisions (see the module
            docstring); ``None`` pins none.
        on_step: Optional callable, called with no argument after each step ``t`` of the
            backward pass (a progress bar); it sees nothing and changes nothing.

    Returns:
        A :class:`PlanResult`.
    """
    costs, thresholds = _check_grid(costs, thresholds)
    T, S, A = target.shape
    forced = _check_forced(forced, T, S)
    G = len(costs)
    n_next = samplers[0].posterior.n_next
    n_total = sum(sp.n_samples for sp in samplers)
    charge = costs if charge_future_costs else np.zeros_like(costs)
    v_next = [np.zeros((G, sp.n_samples, n_next)) for sp in samplers]  # terminal column stays 0
    probs = np.zeros((G, T, S))
    decisions = np.zeros((G, T, S), dtype=bool)
    v_mean = np.zeros((G, T + 1, S))
    v_std = np.zeros((G, T + 1, S))
    stacked = np.empty((G, n_total, S))  # every bootstrap's V_mix of the step, pooled
    for t in range(T - 1, -1, -1):
        q_exp, defer_counts = [], np.zeros((G, S))
        for b, sp in enumerate(samplers):
            # Sum over actions before contracting with the G value vectors:
            # V_pi = sum_a pi(a|s) (R + P V) = R_pi + P_pi V, so no (G, K, S, A) array.
            pols = np.stack([target[t], expert[t]])  # (2, S, A)
            fast_r = getattr(sp, "policy_rewards", None)  # the sparse sampler skips unused cells
            r_pi = (
                fast_r(t, pols) if fast_r is not None else np.einsum("ksa,psa->pks", sp.rewards(t), pols)
            )  # (2, K, S)
            # A sampler may fuse the rest of this step into one kernel (the sparse numba sampler,
            # bitwise this code's result): it overwrites v_next[b][:, :, :S] with V_tar itself.
            fused_step = getattr(sp, "fused_plan_step", None)
            fused = (
                None
                if fused_step is None
                else fused_step(t, v_next[b], pols, r_pi, costs, TIE_TOL, variant == "one_step")
            )
            if fused is not None:
                v0, below = fused
                defer_counts += np.sum(below, axis=1)
                q_exp.append(v0)
                del v0, below, fused
                continue
            ev = policy_expected_next(sp, t, v_next[b], pols)  # (2, G, K, S)
            vt = r_pi[0][None] + ev[0]
            v0 = r_pi[1][None] + ev[1]
            if variant == "one_step":  # decide on the immediate outcome only
                dt, d0 = r_pi[0][None], r_pi[1][None]
            else:
                dt, d0 = vt, v0
            del ev
            rhs = d0 - costs[:, None, None]
            # rhs - TIE_TOL * (1 + |rhs|), in place (the same operations, so the same bits)
            tol = np.abs(rhs)
            tol += 1.0
            tol *= TIE_TOL
            np.subtract(rhs, tol, out=tol)
            defer_counts += np.sum(dt < tol, axis=1)
            del rhs, tol
            # v_next[b] has been consumed; it holds V_tar until the decisions of step t are known
            v_next[b][:, :, :S] = vt
            q_exp.append(v0)
            del vt, v0, dt, d0
        probs[:, t] = defer_counts / n_total
        decisions[:, t] = probs[:, t] > thresholds[:, None]
        if forced is not None:
            decisions[:, t] = np.where(forced[t] >= 0, forced[t] == 1, decisions[:, t])
        off = 0
        for b, sp in enumerate(samplers):
            # written straight into the pooled (G, N, S) buffer: one copy of the values, not two
            v = stacked[:, off : off + sp.n_samples]
            np.copyto(v, np.where(decisions[:, t, None, :], q_exp[b] - charge[:, None, None], v_next[b][:, :, :S]))
            v_next[b][:, :, :S] = v
            off += sp.n_samples
        q_exp = None  # free them before the reductions
        v_mean[:, t] = stacked.mean(axis=1)
        v_std[:, t] = stacked.std(axis=1)
        if on_step is not None:
            on_step()
    return PlanResult(probs, decisions, v_mean, v_std, n_total)


def plan_loop(
    transitions: list[list[np.ndarray]],
    rewards: list[list[np.ndarray]],
    target: np.ndarray,
    expert: np.ndarray,
    cost: float,
    threshold: float,
    *,
    variant: str = "full",
    charge_future_costs: bool = True,
    forced: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Reference implementation: Algorithm 1 with explicit loops over b, t, s, k and a.

    Args:
        transitions: ``transitions[b][t]`` of shape (K, S, A, S_next), the drawn models.
        rewards: ``rewards[b][t]`` of shape (K, S, A).
        target, expert: Policy tables (T, S, A).
        cost, threshold: c and tau.
        variant: As in :func:`plan`.
        charge_future_costs: As in :func:`plan`.
        forced: As in :func:`plan`.

    Returns:
        ``(g_tilde, decisions)``, each (T, S).
    """
    T, S, A = target.shape
    forced = _check_forced(forced, T, S)
    n_boot = len(transitions)
    n_next = transitions[0][0].shape[-1]
    n_total = sum(transitions[b][0].shape[0] for b in range(n_boot))
    g_tilde = np.zeros((T, S))
    decisions = np.zeros((T, S), dtype=bool)
    V = [[np.zeros(n_next) for _ in range(transitions[b][0].shape[0])] for b in range(n_boot)]
    for t in reversed(range(T)):
        v_tar = [[np.zeros(S) for _ in V[b]] for b in range(n_boot)]
        v_exp = [[np.zeros(S) for _ in V[b]] for b in range(n_boot)]
        for s in range(S):
            count = 0
            for b in range(n_boot):
                for k in range(len(V[b])):
                    d_tar = d_exp = 0.0
                    for a in range(A):
                        r = rewards[b][t][k, s, a]
                        q = r + sum(transitions[b][t][k, s, a, j] * V[b][k][j] for j in range(n_next))
                        v_tar[b][k][s] += target[t, s, a] * q
                        v_exp[b][k][s] += expert[t, s, a] * q
                        immediate = r if variant == "one_step" else q
                        d_tar += target[t, s, a] * immediate
                        d_exp += expert[t, s, a] * immediate
                    rhs = d_exp - cost
                    if d_tar < rhs - TIE_TOL * (1.0 + abs(rhs)):
                        count += 1
            g_tilde[t, s] = count / n_total
            decisions[t, s] = g_tilde[t, s] > threshold
            if forced is not None and forced[t, s] >= 0:
                decisions[t, s] = forced[t, s] == 1
        for b in range(n_boot):
            for k in range(len(V[b])):
                new = np.zeros(n_next)
                for s in range(S):
                    if decisions[t, s]:
                        new[s] = v_exp[b][k][s] - (cost if charge_future_costs else 0.0)
                    else:
                        new[s] = v_tar[b][k][s]
                V[b][k] = new
    return g_tilde, decisions
