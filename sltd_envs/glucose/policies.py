"""Target and expert policies of ``sltd/DiabetesDrift-v0``: the shipped tables and their fallback.

The shipped policies live in ``sltd_envs/glucose/data/target_policy.npz`` and
``expert_policy.npz`` (npz + JSON, :func:`sltd_envs.core.io.save_npz`), written by
``examples/glucose_policies.py`` with :func:`sltd_envs.glucose.learn.learn_q` (batch
n-step Q-learning, n = 48) on the registered env, whose original patient a is
``adolescent#001`` (see ``DiabetesDriftEnv``, Non-stationarity):

* **target** ``pi_tar(a | s, t)``: the greedy policy Q-learned on the *original patient
  without drift* (``reset(options={"drift": False})``: adolescent#001 all day), the
  paper's "target policy which is learned on the dynamics of the original patient";
* **expert** ``pi_0``: the epsilon-greedy (:data:`EXPERT_EPSILON`) version of the greedy
  policy Q-learned the same way on *drifting* days (adolescent#001 drifting into one of
  the nine other adolescents, drawn per day), i.e. under the non-stationary dynamics
  (the paper's clinician). The paper Q-learns this policy under dynamics estimated from
  data; here it is Q-learned model-free from drifting rollouts of the simulator itself,
  with the time step ``t`` in the table standing in for the drift. Why not a tabular
  model estimated from those rollouts: planning on the maximum-likelihood (t, s, a) -> s'
  model of the 13 bins is what batch one-step Q-learning converges to (certainty
  equivalence), i.e. the ``n = 1`` row of the table in :mod:`sltd_envs.glucose.learn`,
  whose drift expert is worse than the target; the n-step learner uses the same data
  without assuming the bins are Markov.

How they are learned, and why n = 48, is in :mod:`sltd_envs.glucose.learn` (build-time
code: nothing here imports it).

One pair per reward: the policies are learned under the reward they are evaluated on.
``target_policy.npz`` and ``expert_policy.npz`` were learned under ``"risk_diff"`` (and
serve ``"risk"`` too, as in 0.1.0: no policies were learned under it);
``target_policy_normalized_risk.npz`` and ``expert_policy_normalized_risk.npz`` under
``"normalized_risk"``, with the same recipe and seed (:data:`POLICY_FILES`). Each file
records its reward in its metadata, and loading checks it.

Fallback: when the files are absent, :func:`target_policy` and :func:`expert_policy`
return :func:`baseline_greedy` (``BASELINE_ACTION`` everywhere except no insulin at or
below 87.8 mg/dL), greedy and epsilon-greedy. It is also where learning starts, so the
fallback is the policies' unlearned version, and the env always exposes both policies.
"""

from __future__ import annotations

from importlib import resources
from typing import Any

import numpy as np

from sltd_envs.core.io import load_npz, save_npz
from sltd_envs.core.policies import TabularPolicy, epsilon_soft
from sltd_envs.glucose.task import HORIZON, N_ACTIONS, N_BINS

POLICY_FORMAT_VERSION = 1  #: on-disk version of the shipped policy files
POLICY_KIND = "sltd.glucose.TabularPolicy"
#: Probability that the expert takes a uniformly random action. Fixed a priori, not
#: tuned on the results: a clinician who follows their plan but deviates at about one
#: decision in twenty (about 5 of the 96 daily decisions: a missed, doubled or
#: mistimed dose). 0.1 (about 10 arbitrary doses a day, some of them 3 U boluses)
#: ended about 14% of drifting days in severe glucose, more than any clinician.
EXPERT_EPSILON = 0.05
BASELINE_ACTION = 6  #: bolus 0.02 + basal 0.005 U/min (0.025 U/min, 36 U/day): the best constant dose
LOW_BINS = 3  #: bins 0-2 (<= 87.8 mg/dL): the baseline gives no insulin there
#: Reward kind -> (suffix of the shipped file names, the reward the files were learned under).
POLICY_FILES = {
    "risk_diff": ("", "risk_diff"),
    "risk": ("", "risk_diff"),
    "normalized_risk": ("_normalized_risk", "normalized_risk"),
}


# --- tables ------------------------------------------------------------------------
def baseline_greedy() -> np.ndarray:
    """(T, S) greedy actions of the unlearned baseline: a constant dose, none when low."""
    greedy = np.full((HORIZON, N_BINS), BASELINE_ACTION, dtype=np.int64)
    greedy[:, :LOW_BINS] = 0
    return greedy


# --- shipped files -----------------------------------------------------------------
def policy_file(name: str, reward: str = "risk_diff") -> str:
    """File name of the shipped ``name`` (``"target_policy"`` or ``"expert_policy"``) for a reward."""
    if reward not in POLICY_FILES:
        raise ValueError(f"reward must be one of {tuple(POLICY_FILES)}, got {reward!r}")
    return f"{name}{POLICY_FILES[reward][0]}.npz"


def _load_shipped(name: str, reward: str) -> TabularPolicy | None:
    """The learned policy shipped as package data for ``reward``, or None when it is not there."""
    path = resources.files("sltd_envs.glucose") / "data" / policy_file(name, reward)
    if not path.is_file():
        return None
    with resources.as_file(path) as real:
        arrays, meta = load_npz(real, kind=POLICY_KIND, version=POLICY_FORMAT_VERSION)
    table = arrays.get("table")
    if table is None or table.shape != (HORIZON, N_BINS, N_ACTIONS):
        raise ValueError(f"{path}: expected a 'table' of shape {(HORIZON, N_BINS, N_ACTIONS)}")
    learned_on = POLICY_FILES[reward][1]
    if meta.get("reward", "risk_diff") != learned_on:
        raise ValueError(f"{path}: learned under reward {meta.get('reward')!r}, expected {learned_on!r}")
    return TabularPolicy(table, name=meta.get("name", name))


def save_policy(path: Any, table: np.ndarray, metadata: dict[str, Any]) -> Any:
    """Write a (T, S, A) policy table in the format :func:`target_policy` reads."""
    return save_npz(
        path, {"table": np.asarray(table, dtype=np.float64)}, metadata, kind=POLICY_KIND, version=POLICY_FORMAT_VERSION
    )


def target_policy(reward: str = "risk_diff") -> TabularPolicy:
    """The shipped target policy learned under ``reward`` (:data:`POLICY_FILES`), or the greedy baseline."""
    shipped = _load_shipped("target_policy", reward)
    return shipped or TabularPolicy(epsilon_soft(baseline_greedy(), 0.0, N_ACTIONS), name="target")


def expert_policy(reward: str = "risk_diff") -> TabularPolicy:
    """The shipped epsilon-greedy expert learned under ``reward``, or the epsilon-greedy baseline."""
    shipped = _load_shipped("expert_policy", reward)
    return shipped or TabularPolicy(epsilon_soft(baseline_greedy(), EXPERT_EPSILON, N_ACTIONS), name="expert")
