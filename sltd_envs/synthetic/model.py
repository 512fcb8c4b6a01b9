"""Pure model of the synthetic non-stationary MDP (no Gymnasium here).

The paper ("Synthetic Data" and Appendix "Discrete Toy Data") gives the structure but
not the numbers; this module fixes them. The layout of the chain is::

    0 ──► 1 ──► {2, 3, 4} ──► 3 ──► 4 ──► 5 ──► 7 (absorbing sink)
                  │  │  │
                  └──┴──┴──► 6 (reward -5) ──► back to 2

* States 0, 1 and 5 are *corridor* states: action a0 is the safe one, a1 risks a fall
  into 6.
* States 2, 3 and 4 are the *risky* states: each step there either advances
  (2 -> 3 -> 4 -> 5) or falls into 6. Outside the window ``5 <= t <= 12`` action a0 is the
  safe one; inside it the roles flip (a1 is safe) and both actions get noisier as ``t``
  grows, so the chance of landing in 6 keeps rising over the window.
* State 6 is the trap (reward -5). a0 climbs out to 2 more often than a1.
* State 7 is absorbing.

Rewards depend on the current state only: ``r(s) = +1`` for ``s != 6`` and ``-5`` for
``s = 6``, so ``R[t, s, a] = r(s)``.

The *target* policy is good in the corridor and in 6 but bad in 2, 3, 4 (a1 outside the
window, mostly a0 inside it); the *expert* is good in 2, 3, 4 but careless elsewhere.
Neither dominates, and deferring in 2, 3, 4 only beats both. The constants below were
calibrated so that the exact values under the true dynamics sit near the paper's Table
"value_results" (target -1.80, expert 5.485); see :func:`exact_values`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sltd_envs.core.tabular import policy_q_values

N_STATES = 8
N_ACTIONS = 2
HORIZON = 15  #: decision steps per episode
START_STATE = 0
TRAP_STATE = 6
SINK_STATE = 7
RISKY_STATES = (2, 3, 4)
A0, A1 = 0, 1


@dataclass(frozen=True)
class SyntheticParams:
    """Numbers of the synthetic MDP and of its two policies.

    Attributes:
        window: First and last step (inclusive) of the regime where the safe action in
            the risky states flips from a0 to a1.
        risky_safe_fall: P(land in 6) from a risky state under the safe action, outside
            the window.
        risky_unsafe_fall: P(land in 6) from a risky state under the unsafe action,
            outside the window.
        window_safe_fall: (first, last) P(land in 6) under the safe action across the
            window; it grows linearly in ``t``.
        window_unsafe_fall: (first, last) P(land in 6) under the unsafe action across
            the window; it grows linearly in ``t``.
        corridor_fall: P(land in 6) from a corridor state (0, 1, 5) under a1.
        stall: P(staying put) in a corridor state, for either action.
        trap_escape: P(leaving 6 for state 2) under (a0, a1).
        target_window_a0: probability that the target takes a0 in 2, 3, 4 inside the
            window ("mostly a0").
        target_sensible: probability that the target takes the good action elsewhere.
        expert_risky_safe: probability that the expert takes the safe action in 2, 3, 4.
        expert_careless: probability that the expert takes the bad action elsewhere.
    """

    window: tuple[int, int] = (5, 12)
    risky_safe_fall: float = 0.05
    risky_unsafe_fall: float = 0.517
    window_safe_fall: tuple[float, float] = (0.05, 0.15)
    window_unsafe_fall: tuple[float, float] = (0.08, 0.60)
    corridor_fall: float = 0.30
    stall: float = 0.10
    trap_escape: tuple[float, float] = (0.50, 0.20)
    target_window_a0: float = 0.85
    target_sensible: float = 1.0
    expert_risky_safe: float = 0.684
    expert_careless: float = 0.189

    def __post_init__(self) -> None:
        # A bad number here would build a "model" with negative or NaN transition
        # probabilities without a word, so every field is checked where it is made.
        for name in (
            "risky_safe_fall",
            "risky_unsafe_fall",
            "corridor_fall",
            "stall",
            "target_window_a0",
            "target_sensible",
            "expert_risky_safe",
            "expert_careless",
        ):
            check_probability(getattr(self, name), name)
        for name in ("window_safe_fall", "window_unsafe_fall", "trap_escape"):
            pair = getattr(self, name)
            if not isinstance(pair, tuple) or len(pair) != 2:
                raise ValueError(f"SyntheticParams.{name} must be a pair of probabilities, got {pair!r}")
            for value in pair:
                check_probability(value, name)
        if self.stall + self.corridor_fall > 1:
            raise ValueError(
                f"SyntheticParams.stall + corridor_fall must be <= 1, got {self.stall} + {self.corridor_fall}"
            )
        check_window(self.window, "SyntheticParams")

    def in_window(self, t: np.ndarray | int) -> np.ndarray:
        """Boolean mask of the steps inside the flipped regime."""
        lo, hi = self.window
        t = np.asarray(t)
        return (t >= lo) & (t <= hi)


def check_probability(value: object, name: str, owner: str = "SyntheticParams") -> None:
    """Refuse a parameter that is not a probability in [0, 1], naming ``owner`` (the parameter class)."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise TypeError(f"{owner}.{name} must be a real number, got {type(value).__name__}")
    if not 0.0 <= value <= 1.0:  # NaN fails this too
        raise ValueError(f"{owner}.{name} must be a probability in [0, 1], got {value}")


def check_window(window: object, owner: str) -> None:
    """Refuse a flip window that is not integer steps ``(first, last)`` inside the horizon.

    Raises:
        ValueError: naming ``owner`` (the parameter class) and the window.
    """
    if (
        not isinstance(window, tuple)
        or len(window) != 2
        or not all(isinstance(w, (int, np.integer)) and not isinstance(w, bool) for w in window)
        or not 0 <= window[0] <= window[1] < HORIZON
    ):
        raise ValueError(
            f"{owner}.window must be integer steps (first, last) with 0 <= first <= last < {HORIZON}, got {window!r}"
        )


def _window_ramp(params: SyntheticParams, bounds: tuple[float, float]) -> np.ndarray:
    """Per-step value that ramps linearly from ``bounds[0]`` to ``bounds[1]`` in the window."""
    lo, hi = params.window
    frac = (np.arange(HORIZON) - lo) / max(hi - lo, 1)
    return bounds[0] + np.clip(frac, 0.0, 1.0) * (bounds[1] - bounds[0])


def safe_action(params: SyntheticParams) -> np.ndarray:
    """The safe action in the risky states at each step, shape (T,)."""
    return np.where(params.in_window(np.arange(HORIZON)), A1, A0)


def transition_model(params: SyntheticParams | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Build the true time-indexed model.

    Returns:
        ``(P, R)`` with ``P[t, s, a, s']`` of shape (T, S, A, S) whose rows sum to one and
        ``R[t, s, a] = r(s)`` of shape (T, S, A).
    """
    params = params or SyntheticParams()
    T, S, A = HORIZON, N_STATES, N_ACTIONS
    P = np.zeros((T, S, A, S))
    window = params.in_window(np.arange(T))

    # Corridor: 0 -> 1 -> spread over the risky states, 5 -> sink. a1 risks the trap.
    corridor_next = {0: np.eye(S)[1], 1: np.eye(S)[[2, 3, 4]].mean(axis=0), 5: np.eye(S)[7]}
    for s, nxt in corridor_next.items():
        stay = np.eye(S)[s]
        P[:, s, A0] = params.stall * stay + (1 - params.stall) * nxt
        move = 1 - params.stall - params.corridor_fall
        P[:, s, A1] = params.stall * stay + move * nxt + params.corridor_fall * np.eye(S)[6]

    # Risky states: advance one state or fall into the trap.
    safe_fall = np.where(window, _window_ramp(params, params.window_safe_fall), params.risky_safe_fall)
    unsafe_fall = np.where(window, _window_ramp(params, params.window_unsafe_fall), params.risky_unsafe_fall)
    safe = safe_action(params)
    fall = np.empty((T, A))
    fall[np.arange(T), safe] = safe_fall
    fall[np.arange(T), 1 - safe] = unsafe_fall
    for s in RISKY_STATES:
        P[:, s, :, s + 1] = 1 - fall
        P[:, s, :, TRAP_STATE] = fall

    # Trap: climb back to 2 or stay.
    for a in range(A):
        P[:, TRAP_STATE, a, 2] = params.trap_escape[a]
        P[:, TRAP_STATE, a, TRAP_STATE] = 1 - params.trap_escape[a]

    P[:, SINK_STATE, :, SINK_STATE] = 1.0

    r = np.ones(S)
    r[TRAP_STATE] = -5.0
    R = np.broadcast_to(r[None, :, None], (T, S, A)).copy()
    return P, R


def target_table(params: SyntheticParams | None = None) -> np.ndarray:
    """Target (ML) policy table ``pi_tar[t, s, a]``, shape (T, S, A).

    Unsafe in 2, 3, 4 (a1 outside the window, a0 with probability ``target_window_a0``
    inside it); good action a0 with probability ``target_sensible`` elsewhere.
    """
    params = params or SyntheticParams()
    T, S, A = HORIZON, N_STATES, N_ACTIONS
    table = np.zeros((T, S, A))
    table[:, :, A0] = params.target_sensible
    table[:, :, A1] = 1 - params.target_sensible
    window = params.in_window(np.arange(T))
    p_a0 = np.where(window, params.target_window_a0, 0.0)
    for s in RISKY_STATES:
        table[:, s, A0] = p_a0
        table[:, s, A1] = 1 - p_a0
    return table


def expert_table(params: SyntheticParams | None = None) -> np.ndarray:
    """Expert (clinician) policy table ``pi_0[t, s, a]``, shape (T, S, A).

    Takes the time-appropriate safe action in 2, 3, 4 with probability
    ``expert_risky_safe``; elsewhere it takes the bad action a1 with probability
    ``expert_careless``.
    """
    params = params or SyntheticParams()
    T, S, A = HORIZON, N_STATES, N_ACTIONS
    table = np.zeros((T, S, A))
    table[:, :, A1] = params.expert_careless
    table[:, :, A0] = 1 - params.expert_careless
    safe = safe_action(params)
    for s in RISKY_STATES:
        table[np.arange(T), s, safe] = params.expert_risky_safe
        table[np.arange(T), s, 1 - safe] = 1 - params.expert_risky_safe
    return table


def exact_values(params: SyntheticParams | None = None) -> dict[str, float]:
    """Exact values from state 0 of the target, the expert and the oracle rule.

    The oracle rule defers to the expert in the risky states 2, 3, 4 at every step and
    follows the target elsewhere; it is the simple fixed deferral rule the quickstart
    prints.
    """
    params = params or SyntheticParams()
    P, R = transition_model(params)
    tar, exp = target_table(params), expert_table(params)
    rule = tar.copy()
    rule[:, list(RISKY_STATES)] = exp[:, list(RISKY_STATES)]
    out = {}
    for name, pi in (("target", tar), ("expert", exp), ("defer_in_risky", rule)):
        out[name] = float(policy_q_values(P, R, pi)[1][0, START_STATE])
    return out
