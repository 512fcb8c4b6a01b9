"""Pure model of ``sltd/Synthetic-v1``, the synthetic MDP with *delayed* harm (no Gymnasium here).

Why a v1: in Synthetic-v0 the target's harm in the risky states 2, 3, 4 comes in one
step (a direct fall into the trap 6), and disagreeing with the expert coincides with that
harm, so any non-degenerate myopic rejector, and the data-free rule "defer iff the greedy
actions differ", recover the optimal deferral rule (see ``shared/notes/fidelity.md``
section 2). The paper's own wording, "we expect to defer in states 2,3,4 even though
rewards are favorable" (``tex:455``), describes harm that is *not* visible one step ahead.
v1 builds exactly that, and adds an expert who is careless where the target is better::

    0 ──► 1 ──► {2, 3, 4} ──► 3 ──► 4 ──► 5 ──► 7 (absorbing sink)
                  │  │  │                 ▲
                  │  │  └─ unsafe ─► 8 ───┘  (8: "deteriorating", reward +1)
                  │  │               │
                  └──┴──────────────►6 (trap, reward -5) ──► back to 2

* States 0, 1 and 5 are *corridor* states, as in v0: a0 is safe, a1 risks a fall into 6.
* States 2, 3, 4 are the *risky* states. Both actions fall into 6 straight away with a
  small probability, the *unsafe* one even slightly less often (``lure``): the
  expected next reward favours it. But the unsafe action sends the patient to the
  *deteriorating* state 8 with probability ``harm``; 8 pays +1 like every healthy state,
  and from it the patient falls into 6 one step later with probability ``doom``,
  whatever the action (no rescue: a deferral must come before). So the harm reaches the
  reward two steps after the action, through a rewarded state, and **no one-step
  comparison, even on the true model, can see it**. Outside the window
  ``5 <= t <= 12`` a0 is the safe action, inside it a1 (the flip of v0), and inside the
  window the risk grows linearly in ``t``.
* State 6 is the trap (-5): a0 climbs out to 2 more often than a1, as in v0.
* State 7 is absorbing; state 8 sends the survivors of ``doom`` on to 5 (at the
  calibrated ``doom = 1`` there are none: deterioration always ends in the trap).

Rewards depend on the current state only (``reward_inputs = "state"``):
``r(s) = +1`` for ``s != 6`` and ``-5`` for ``s = 6``, so ``R[t, s, a] = r(s)`` and the
first reward an action at step ``t`` affects is ``r(s_{t+1})``.

The *target* is v0's: unsafe in 2, 3, 4 (a1 outside the window, mostly a0 inside) and
sensible (a0) elsewhere. The *expert* is safe in 2, 3, 4 with probability
``expert_risky_safe``, careless elsewhere with probability ``expert_careless`` (as in
v0), and, new in v1, *lapses* in state 5, the last step before the sink, where it takes
the bad action a1 with probability ``expert_lapse > 1/2``. There its greedy action
differs from the target's while the target is better, so the rule "defer iff the greedy
actions differ" defers there and pays for it.

The numbers of :class:`SyntheticV1Params` were fixed from true-model criteria alone, by
:mod:`sltd_envs.synthetic.v1.calibrate`, before any learned method ran on this env. The
exact values from state 0 under the true dynamics (:func:`exact_values`) are:

=============================================  =======  ==========
rule                                           value    defer freq
=============================================  =======  ==========
target (never defer)                           -3.506   0
expert (always defer)                           1.224   1
true-model full rule (optimal, c = 0)           8.276   0.189
true-model one-step rule                       -3.506   0
``DisagreementDefer`` (greedy actions differ)   3.902   0.320
=============================================  =======  ==========

(the table is checked against :func:`exact_values` by the tests.)

The three deferral rules on the true model (each a (T, S) boolean table):

* :func:`full_rule`: SLTD's backward DP on the true model with one sample (K = 1, no
  posterior): at ``t = T-1, ..., 0`` compare "target now, mixture later" with "expert now,
  mixture later - c", the mixture being the rule's own decisions at ``t+1..T``. At
  ``c = 0`` this is exactly the Bellman recursion of the two-action (target / expert)
  control problem, so it is the *optimal* deferral rule; with ``c > 0`` it maximizes the
  cost-penalized value (future costs charged, as :class:`agents.SLTD` does by default).
* :func:`one_step_rule`: defer where the expert's look-ahead to the first reward its
  action affects, ``E[r(s_{t+1})]``, beats the target's by more than ``c``. At the last
  step no reward is affected (``r(s_T)`` is never collected): the two tie and it does
  not defer. It never looks past ``s_{t+1}``.
* :func:`disagreement_rule`: defer iff the target's greedy action is not among the
  expert's greedy actions (the data-free :class:`agents.DisagreementDefer`).

Ties (``V_tar`` equal to ``V_0 - c`` up to a relative ``1e-9``) never defer, in every rule.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from sltd_envs.core.tabular import mixture_table, policy_q_values, state_occupancy
from sltd_envs.synthetic.model import check_probability, check_window

N_STATES = 9
N_ACTIONS = 2
HORIZON = 15  #: decision steps per episode, as in v0
START_STATE = 0
TRAP_STATE = 6
SINK_STATE = 7
DETERIORATING_STATE = 8
RISKY_STATES = (2, 3, 4)
CORRIDOR_STATES = (0, 1, 5)
LAPSE_STATE = 5
A0, A1 = 0, 1
#: Relative tolerance under which two values count as tied (no deferral).
TIE_TOL = 1e-9
#: How rewards depend on the step: on the state the action is taken in only.
REWARD_INPUTS = "state"


@dataclass(frozen=True)
class SyntheticV1Params:
    """Numbers of the delayed-harm synthetic MDP and of its two policies.

    Attributes:
        window: First and last step (inclusive) of the regime where the safe action in
            the risky states flips from a0 to a1.
        risky_fall: P(land in 6 at once) from a risky state under the safe action,
            outside the window.
        window_risky_fall: (first, last) of that probability across the window; it grows
            linearly in ``t``.
        lure: The unsafe action's immediate fall probability is ``lure`` times the safe
            action's (``lure <= 1``: one step ahead the unsafe action looks no worse).
        harm: P(go to the deteriorating state 8) under the unsafe action, outside the window.
        window_harm: (first, last) of that probability across the window, linear in ``t``.
        doom: P(8 -> 6), the same for both actions; the survivors go on to 5.
        corridor_fall: P(land in 6) from a corridor state (0, 1, 5) under a1.
        stall: P(staying put) in a corridor state, for either action.
        trap_escape: P(leaving 6 for state 2) under (a0, a1).
        target_window_a0: P(target takes a0) in 2, 3, 4 inside the window ("mostly a0").
        target_sensible: P(target takes the good action a0) outside 2, 3, 4.
        expert_risky_safe: P(expert takes the safe action) in 2, 3, 4.
        expert_careless: P(expert takes a1) in the other states (0, 1, 6, 7, 8; in 7 and 8
            the action does nothing).
        expert_lapse: P(expert takes a1) in state 5; above 1/2 its greedy action there is
            the bad one.
    """

    window: tuple[int, int] = (5, 12)
    risky_fall: float = 0.05
    window_risky_fall: tuple[float, float] = (0.05, 0.15)
    lure: float = 0.5
    harm: float = 0.5
    window_harm: tuple[float, float] = (0.3, 0.6)
    doom: float = 1.0
    corridor_fall: float = 0.30
    stall: float = 0.10
    trap_escape: tuple[float, float] = (0.50, 0.20)
    target_window_a0: float = 0.85
    target_sensible: float = 1.0
    expert_risky_safe: float = 0.684
    expert_careless: float = 0.189
    expert_lapse: float = 0.8

    def __post_init__(self) -> None:
        # A bad number would build a "model" with negative or NaN probabilities without a word.
        pairs = ("window_risky_fall", "window_harm", "trap_escape")
        for f in fields(self):
            if f.name == "window":
                continue
            value = getattr(self, f.name)
            if f.name in pairs:
                if not isinstance(value, tuple) or len(value) != 2:
                    raise ValueError(f"SyntheticV1Params.{f.name} must be a pair of probabilities, got {value!r}")
                for v in value:
                    _check_probability(v, f.name)
            else:
                _check_probability(value, f.name)
        if self.stall + self.corridor_fall > 1:
            raise ValueError(
                f"SyntheticV1Params.stall + corridor_fall must be <= 1, got {self.stall} + {self.corridor_fall}"
            )
        # The unsafe action splits its mass between 6, 8 and the next risky state.
        worst_fall = max(self.risky_fall, *self.window_risky_fall)
        worst_harm = max(self.harm, *self.window_harm)
        if self.lure * worst_fall + worst_harm > 1:
            raise ValueError(
                "SyntheticV1Params: lure * risky fall + harm must be <= 1 at every step, got "
                f"{self.lure} * {worst_fall} + {worst_harm}"
            )
        check_window(self.window, "SyntheticV1Params")  # v1 keeps v0's horizon

    def in_window(self, t: np.ndarray | int) -> np.ndarray:
        """Boolean mask of the steps inside the flipped regime."""
        lo, hi = self.window
        t = np.asarray(t)
        return (t >= lo) & (t <= hi)


def _check_probability(value: object, name: str) -> None:
    check_probability(value, name, "SyntheticV1Params")


def _check_params(params: SyntheticV1Params | None) -> SyntheticV1Params:
    if params is None:
        return SyntheticV1Params()
    if not isinstance(params, SyntheticV1Params):
        raise TypeError(f"params must be a SyntheticV1Params, got {type(params).__name__}")
    return params


def _per_step(params: SyntheticV1Params, outside: float, window: tuple[float, float]) -> np.ndarray:
    """Per-step value: ``outside`` outside the window, a linear ramp over ``window`` inside it."""
    lo, hi = params.window
    t = np.arange(HORIZON)
    ramp = window[0] + np.clip((t - lo) / max(hi - lo, 1), 0.0, 1.0) * (window[1] - window[0])
    return np.where(params.in_window(t), ramp, outside)


def safe_action(params: SyntheticV1Params | None = None) -> np.ndarray:
    """The safe action in the risky states at each step, shape (T,)."""
    params = _check_params(params)
    return np.where(params.in_window(np.arange(HORIZON)), A1, A0)


def transition_model(params: SyntheticV1Params | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Build the true time-indexed model.

    Returns:
        ``(P, R)`` with ``P[t, s, a, s']`` of shape (T, S, A, S) whose rows sum to one and
        ``R[t, s, a] = r(s)`` of shape (T, S, A).
    """
    params = _check_params(params)
    T, S, A = HORIZON, N_STATES, N_ACTIONS
    eye = np.eye(S)
    P = np.zeros((T, S, A, S))

    # Corridor, as in v0: 0 -> 1 -> spread over the risky states, 5 -> sink; a1 risks the trap.
    corridor_next = {0: eye[1], 1: eye[list(RISKY_STATES)].mean(axis=0), 5: eye[SINK_STATE]}
    for s, nxt in corridor_next.items():
        P[:, s, A0] = params.stall * eye[s] + (1 - params.stall) * nxt
        move = 1 - params.stall - params.corridor_fall
        P[:, s, A1] = params.stall * eye[s] + move * nxt + params.corridor_fall * eye[TRAP_STATE]

    # Risky states: the immediate fall is (a little) *smaller* under the unsafe action,
    # whose harm goes through the rewarded state 8 instead.
    fall_safe = _per_step(params, params.risky_fall, params.window_risky_fall)
    fall_unsafe = params.lure * fall_safe
    harm = _per_step(params, params.harm, params.window_harm)
    safe = safe_action(params)
    steps = np.arange(T)
    for s in RISKY_STATES:
        P[steps, s, safe, TRAP_STATE] = fall_safe
        P[steps, s, safe, s + 1] = 1 - fall_safe
        P[steps, s, 1 - safe, TRAP_STATE] = fall_unsafe
        P[steps, s, 1 - safe, DETERIORATING_STATE] = harm
        P[steps, s, 1 - safe, s + 1] = 1 - fall_unsafe - harm

    # Deteriorating: the fall comes one step later whatever is done.
    P[:, DETERIORATING_STATE, :, TRAP_STATE] = params.doom
    P[:, DETERIORATING_STATE, :, LAPSE_STATE] = 1 - params.doom

    # Trap: climb back to 2 or stay.
    for a in range(A):
        P[:, TRAP_STATE, a, 2] = params.trap_escape[a]
        P[:, TRAP_STATE, a, TRAP_STATE] = 1 - params.trap_escape[a]

    P[:, SINK_STATE, :, SINK_STATE] = 1.0

    r = np.ones(S)
    r[TRAP_STATE] = -5.0
    R = np.broadcast_to(r[None, :, None], (T, S, A)).copy()
    return P, R


def target_table(params: SyntheticV1Params | None = None) -> np.ndarray:
    """Target (ML) policy table ``pi_tar[t, s, a]``, shape (T, S, A): v0's target.

    Unsafe in 2, 3, 4 (a1 outside the window, a0 with probability ``target_window_a0``
    inside it); the good action a0 with probability ``target_sensible`` elsewhere.
    """
    params = _check_params(params)
    table = np.zeros((HORIZON, N_STATES, N_ACTIONS))
    table[:, :, A0] = params.target_sensible
    table[:, :, A1] = 1 - params.target_sensible
    p_a0 = np.where(params.in_window(np.arange(HORIZON)), params.target_window_a0, 0.0)
    for s in RISKY_STATES:
        table[:, s, A0] = p_a0
        table[:, s, A1] = 1 - p_a0
    return table


def expert_table(params: SyntheticV1Params | None = None) -> np.ndarray:
    """Expert (clinician) policy table ``pi_0[t, s, a]``, shape (T, S, A).

    The time-appropriate safe action in 2, 3, 4 with probability ``expert_risky_safe``;
    the bad action a1 with probability ``expert_lapse`` in state 5 and
    ``expert_careless`` everywhere else.
    """
    params = _check_params(params)
    T = HORIZON
    table = np.zeros((T, N_STATES, N_ACTIONS))
    table[:, :, A1] = params.expert_careless
    table[:, :, A0] = 1 - params.expert_careless
    table[:, LAPSE_STATE, A1] = params.expert_lapse
    table[:, LAPSE_STATE, A0] = 1 - params.expert_lapse
    safe = safe_action(params)
    for s in RISKY_STATES:
        table[np.arange(T), s, safe] = params.expert_risky_safe
        table[np.arange(T), s, 1 - safe] = 1 - params.expert_risky_safe
    return table


def _beats(challenger: np.ndarray, incumbent: np.ndarray) -> np.ndarray:
    """Where ``challenger`` exceeds ``incumbent`` by more than the tie tolerance."""
    return challenger > incumbent + TIE_TOL * (1.0 + np.abs(challenger))


def full_rule(P: np.ndarray, R: np.ndarray, target: np.ndarray, expert: np.ndarray, cost: float = 0.0) -> np.ndarray:
    """The true-model deferral rule of SLTD's backward DP (K = 1 on the true model).

    At ``t = T-1, ..., 0``: ``V_tar = sum_a pi_tar Q``, ``V_0 = sum_a pi_0 Q`` with
    ``Q = R_t + P_t V_mix(t+1)``; defer where ``V_0 - c > V_tar``; ``V_mix(t)`` is
    ``V_0 - c`` there and ``V_tar`` elsewhere (future costs charged). At ``c = 0`` this
    is the optimal deferral rule.

    Args:
        P, R: The model, (T, S, A, S) and (T, S, A).
        target, expert: Policy tables (T, S, A).
        cost: Deferral cost c >= 0.

    Returns:
        Decisions ``g[t, s]``, a (T, S) bool array.
    """
    T, S, _ = R.shape
    g = np.zeros((T, S), dtype=bool)
    v = np.zeros(S)
    for t in range(T - 1, -1, -1):
        q = R[t] + P[t] @ v
        v_tar = np.einsum("sa,sa->s", target[t], q)
        v_exp = np.einsum("sa,sa->s", expert[t], q) - cost
        g[t] = _beats(v_exp, v_tar)
        v = np.where(g[t], v_exp, v_tar)
    return g


def one_step_values(
    P: np.ndarray, R: np.ndarray, target: np.ndarray, expert: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Each policy's look-ahead to the first reward its action affects, ``E[r(s_{t+1})]``.

    For rewards of the state alone that reward is the next state's, ``R[t+1, s', .]`` (any
    action column gives it); at the last step it is never collected, so both are 0.

    Returns:
        ``(v_tar, v_exp)``, each (T, S).

    Raises:
        ValueError: if ``R`` depends on the action (the look-ahead would then be ``R[t]``).
    """
    T, S, _ = R.shape
    if not np.allclose(R, R[..., :1]):
        raise ValueError("the one-step look-ahead needs rewards of the state alone (R[t, s, a] = r_t(s))")
    r_next = np.zeros((T, S))
    r_next[:-1] = R[1:, :, 0]  # r_{t+1}(s'); the step after the horizon pays nothing
    look = np.einsum("tsax,tx->tsa", P, r_next)
    return np.einsum("tsa,tsa->ts", target, look), np.einsum("tsa,tsa->ts", expert, look)


def one_step_rule(
    P: np.ndarray, R: np.ndarray, target: np.ndarray, expert: np.ndarray, cost: float = 0.0
) -> np.ndarray:
    """The true-model one-step rule: defer where the expert's :func:`one_step_values` beats the target's by > c.

    It never looks past ``s_{t+1}``; at the last step the two tie and it does not defer.

    Returns:
        Decisions ``g[t, s]``, a (T, S) bool array.
    """
    v_tar, v_exp = one_step_values(P, R, target, expert)
    return _beats(v_exp - cost, v_tar)


def disagreement_rule(target: np.ndarray, expert: np.ndarray) -> np.ndarray:
    """Defer iff the target's greedy action (lowest index on ties) is not one of the expert's.

    Returns:
        Decisions ``g[t, s]``, a (T, S) bool array.
    """
    greedy = np.argmax(target, axis=-1)
    expert_best = expert >= expert.max(axis=-1, keepdims=True) - 1e-12
    return ~np.take_along_axis(expert_best, greedy[..., None], axis=-1)[..., 0]


def rule_value(
    P: np.ndarray, R: np.ndarray, target: np.ndarray, expert: np.ndarray, decisions: np.ndarray
) -> tuple[float, float]:
    """Exact value from state 0 and deferral frequency (deferred steps / T) of a per-step rule."""
    mix = mixture_table(target, expert, decisions)
    value = float(policy_q_values(P, R, mix)[1][0, START_STATE])
    occ = state_occupancy(P, mix, np.eye(P.shape[1])[START_STATE])[:-1]
    return value, float((occ * decisions).sum() / P.shape[0])


def rules(params: SyntheticV1Params | None = None, cost: float = 0.0) -> dict[str, np.ndarray]:
    """The (T, S) decisions of every true-model rule: never, always, full, one_step, disagreement."""
    params = _check_params(params)
    P, R = transition_model(params)
    tar, exp = target_table(params), expert_table(params)
    T, S = tar.shape[:2]
    return {
        "never": np.zeros((T, S), dtype=bool),
        "always": np.ones((T, S), dtype=bool),
        "full": full_rule(P, R, tar, exp, cost),
        "one_step": one_step_rule(P, R, tar, exp, cost),
        "disagreement": disagreement_rule(tar, exp),
    }


def exact_values(params: SyntheticV1Params | None = None) -> dict[str, float]:
    """Exact values from state 0 of the target, the expert and the true-model rules at c = 0.

    Returns:
        ``{"target", "expert", "full", "one_step", "disagreement"}`` -> value, and the same
        keys with ``"_defer"`` appended -> deferral frequency.
    """
    params = _check_params(params)
    P, R = transition_model(params)
    tar, exp = target_table(params), expert_table(params)
    out: dict[str, float] = {}
    names = {"never": "target", "always": "expert"}
    for name, g in rules(params).items():
        value, freq = rule_value(P, R, tar, exp, g)
        key = names.get(name, name)
        out[key] = value
        out[key + "_defer"] = freq
    return out
