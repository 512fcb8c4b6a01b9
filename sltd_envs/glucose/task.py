"""The decision problem on top of the simulator: bins, dose levels, reward, episode end.

Shared by the single env and the native vector env so that both define the same MDP.
"""

from __future__ import annotations

import numpy as np

from sltd_envs.glucose.model import risk

STEP_MINUTES = 15  #: [min] simulated minutes per decision step
HORIZON = 96  #: decision steps per episode (24 h / 15 min)

#: Upper edges [mg/dL] of glucose bins 0..11; bin 12 is everything above 365.4 mg/dL.
#: The paper's Table "diabetes_bg" as printed, except that its gap (321.6, 350.8] joins
#: bin 11, which becomes (321.6, 365.4]: the bins are then a complete partition of (0, inf).
BG_BIN_EDGES = np.array([29.2, 58.5, 87.8, 116.9, 146.2, 175.4, 204.6, 233.9, 263.1, 292.3, 321.6, 365.4])
N_BINS = len(BG_BIN_EDGES) + 1  #: 13 observation states

#: Bolus levels [U/min], each held for the 15-min step: 0, 0.3, 0.75, 1.5 and 3 U per step.
#: Adolescent carb ratios are 4-23 g/U (simglucose's Quest.csv), so a 70 g lunch needs
#: 3-17 U, i.e. one to a few steps of the top levels; bolusing on while BG is normal
#: drives it into severe hypoglycemia within hours.
BOLUS_LEVELS = np.array([0.0, 0.02, 0.05, 0.1, 0.2])
#: Basal levels [U/min]: none, about half, about the steady-state basal of an adolescent
#: (``u2ss * BW / 6000`` is 0.009-0.015 U/min), about twice, and about three to four times it.
BASAL_LEVELS = np.array([0.0, 0.005, 0.01, 0.02, 0.04])
N_ACTIONS = len(BOLUS_LEVELS) * len(BASAL_LEVELS)  #: 25 actions, ``5 * bolus_index + basal_index``

#: simglucose's severe-glucose bounds [mg/dL]: the episode ends when the step-mean true
#: BG leaves [BG_MIN, BG_MAX] (``T1DSimEnv.step``: ``done = BG < 10 or BG > 600``).
BG_MIN, BG_MAX = 10.0, 600.0

REWARDS = ("risk_diff", "risk", "normalized_risk")

#: Offset and scale of ``reward="normalized_risk"``: a day scores ``2 * (26.5 - mean risk)``,
#: the daily return of Chandak et al. (2020)'s non-stationary simglucose env, which the
#: paper's simulator is "modified from": ``NS_T1DSimEnv.step`` in
#: ``Environments/SimGlucose/simglucose/envs/simglucose_gym_env.py``, line 197, of
#: github.com/yashchandak/OptFuture_NSMDP (commit 2c30d94):
#: ``reward = (total_r/ctr + 26.5) * 2  # makes the return roughly normalized to [-10, 10]``,
#: where ``total_r / ctr`` is the day's mean of ``neg_risk`` (minus the risk index).
NORMALIZED_RISK_OFFSET = 26.5
NORMALIZED_RISK_SCALE = 2.0

#: What each reward kind is a function of, as the agents read ``env.unwrapped.reward_inputs``:
#:
#: * ``"normalized_risk"`` and ``"risk"``: ``"next_state"``. The reward is a function of
#:   CGM_{t+1}, the reading behind the next observation s_{t+1}; the action acts only
#:   through it. (Two caveats: it is the raw CGM, not its bin, so within a bin it still
#:   varies; and a severe termination pays ``normalized_risk``'s lump sum, which also
#:   depends on t.)
#: * ``"risk_diff"``: ``"state_action"``. ``risk(CGM_t) - risk(CGM_{t+1})`` depends on
#:   both the current and the next reading, so it is a function of neither s_t alone nor
#:   s_{t+1} alone; its expectation given (t, s_t, a_t) is the most a per-step reward model
#:   can use, so it declares the general, unpooled ``"state_action"``.
REWARD_INPUTS = {"risk_diff": "state_action", "risk": "next_state", "normalized_risk": "next_state"}


def glucose_bin(cgm: np.ndarray | float) -> np.ndarray:
    """Observation bin (0..12) of a glucose value [mg/dL]: bin k is ``(edge[k-1], edge[k]]``."""
    return np.searchsorted(BG_BIN_EDGES, np.asarray(cgm, dtype=np.float64), side="left").astype(np.int64)


def action_doses(action: np.ndarray | int) -> tuple[np.ndarray, np.ndarray]:
    """Bolus and basal rates [U/min] of action indices (``action = 5 * bolus + basal``)."""
    a = np.asarray(action, dtype=np.int64)
    return BOLUS_LEVELS[a // len(BASAL_LEVELS)], BASAL_LEVELS[a % len(BASAL_LEVELS)]


def reward(kind: str, prev_cgm: np.ndarray, cgm: np.ndarray) -> np.ndarray:
    """Reward of a decision step from the step-mean CGM before and after it [mg/dL].

    ``"risk_diff"`` is simglucose's ``risk_diff``, ``risk(prev) - risk(now)`` (it
    telescopes: an episode's return is the first risk minus the last); ``"risk"`` is
    ``-risk(now)``; ``"normalized_risk"`` is ``2 * (26.5 - risk(now)) / 96``, so that a
    full day sums to ``2 * (26.5 - mean risk)``. This is the reward of a step that does
    not end the episode; :func:`step_reward` adds the severe-termination lump sum.
    """
    if kind == "risk_diff":
        return risk(prev_cgm) - risk(cgm)
    if kind == "risk":
        return -risk(cgm)
    if kind == "normalized_risk":
        return NORMALIZED_RISK_SCALE * (NORMALIZED_RISK_OFFSET - risk(cgm)) / HORIZON
    raise ValueError(f"reward must be one of {REWARDS}, got {kind!r}")


def step_reward(
    kind: str, prev_cgm: np.ndarray, cgm: np.ndarray, t: np.ndarray | int, terminated: np.ndarray | bool
) -> np.ndarray:
    """Reward the envs pay for step ``t``, the severe-termination lump sum included.

    Args:
        kind: One of :data:`REWARDS`.
        prev_cgm, cgm: Step-mean CGM before and after the step [mg/dL].
        t: 0-based index of the step (the ``info["t"]`` of the observation it was taken
            from), so that ``t + 1`` steps have been taken when it ends.
        terminated: Whether the step ends the episode in severe glucose.

    Returns:
        :func:`reward`, except that with ``"normalized_risk"`` a terminating step ``t``
        pays ``2 * (26.5 - risk_last) * (96 - t) / 96``, with ``risk_last`` the risk of
        its CGM. That is the per-step reward with the last risk *held* for the step itself
        and the ``96 - t - 1`` steps the day had left, so the day's return is still
        ``2 * (26.5 - mean risk)`` over 96 risks, the last one repeated: dying early
        must not look like escaping risk. (Chandak et al.'s env has no severe
        termination: its day always runs to 24 h.) ``"risk_diff"`` and ``"risk"`` pay no
        lump sum, as before.
    """
    r = reward(kind, prev_cgm, cgm)
    if kind != "normalized_risk":
        return r
    # Holding the last risk for the 96 - t entries from the terminating step on.
    hold = np.where(np.asarray(terminated, dtype=bool), HORIZON - np.asarray(t, dtype=np.float64), 1.0)
    return r * hold


def severe(bg: np.ndarray) -> np.ndarray:
    """Whether a step-mean true BG [mg/dL] ends the episode."""
    bg = np.asarray(bg)
    return (bg < BG_MIN) | (bg > BG_MAX)
