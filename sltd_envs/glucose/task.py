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

REWARDS = ("risk_diff", "risk")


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
    ``-risk(now)``.
    """
    if kind == "risk_diff":
        return risk(prev_cgm) - risk(cgm)
    if kind == "risk":
        return -risk(cgm)
    raise ValueError(f"reward must be one of {REWARDS}, got {kind!r}")


def severe(bg: np.ndarray) -> np.ndarray:
    """Whether a step-mean true BG [mg/dL] ends the episode."""
    bg = np.asarray(bg)
    return (bg < BG_MIN) | (bg > BG_MAX)
