"""Target and expert policies of ``sltd/DiabetesDrift-v0``.

When ``sltd_envs/glucose/data/target_policy.npz`` and ``expert_policy.npz`` exist (written
by ``examples/glucose_policies.py``: Q-learning, as the paper describes), they are the
env's policies. Otherwise the env falls back to the documented rule-based tables below,
so that the env always exposes ``target_policy`` and ``expert_policy``.

Rule-based fallback (actions are ``5 * bolus_index + basal_index``, see
:mod:`sltd_envs.glucose.task`):

| CGM bin | mg/dL | target | expert (greedy part) |
|---|---|---|---|
| 0-2 | <= 87.8 | no insulin | no insulin |
| 3 | 87.8-116.9 | basal 0.01 | basal 0.005 |
| 4 | 116.9-146.2 | basal 0.01 | basal 0.01 |
| 5 | 146.2-175.4 | bolus 0.02 + basal 0.01 | basal 0.02 |
| 6-8 | 175.4-263.1 | bolus 0.05 + basal 0.01 | bolus 0.02 + basal 0.02 |
| 9-12 | > 263.1 | bolus 0.1 + basal 0.02 | bolus 0.05 + basal 0.02 |

The expert is epsilon-greedy (``EXPERT_EPSILON``) around its rule.
"""

from __future__ import annotations

from importlib import resources

import numpy as np

from sltd_envs.core.policies import TabularPolicy
from sltd_envs.glucose.task import HORIZON, N_ACTIONS, N_BINS

POLICY_FORMAT_VERSION = 1  #: on-disk version of the shipped policy files
POLICY_KIND = "sltd.glucose.TabularPolicy"
EXPERT_EPSILON = 0.1  #: exploration of the rule-based expert


def _a(bolus: int, basal: int) -> int:
    return 5 * bolus + basal


_TARGET_RULE = [_a(0, 0)] * 3 + [_a(0, 2), _a(0, 2), _a(1, 2)] + [_a(2, 2)] * 3 + [_a(3, 3)] * 4
_EXPERT_RULE = [_a(0, 0)] * 3 + [_a(0, 1), _a(0, 2), _a(0, 3)] + [_a(1, 3)] * 3 + [_a(2, 3)] * 4


def rule_table(rule: list[int], epsilon: float = 0.0) -> np.ndarray:
    """(T, S, A) table taking ``rule[s]`` with probability ``1 - eps + eps / A``."""
    table = np.full((HORIZON, N_BINS, N_ACTIONS), epsilon / N_ACTIONS)
    table[:, np.arange(N_BINS), rule] += 1.0 - epsilon
    return table


def _load_shipped(name: str) -> TabularPolicy | None:
    """The Q-learning policy shipped as package data, or None when it is not there."""
    try:
        from agents._io import load_npz  # the one npz+JSON format of the project
    except ImportError:  # sltd_envs installed without agents
        return None
    path = resources.files("sltd_envs.glucose") / "data" / f"{name}.npz"
    if not path.is_file():
        return None
    with resources.as_file(path) as real:
        arrays, meta = load_npz(real, kind=POLICY_KIND, version=POLICY_FORMAT_VERSION)
    table = arrays.get("table")
    if table is None or table.shape != (HORIZON, N_BINS, N_ACTIONS):
        raise ValueError(f"{path}: expected a 'table' of shape {(HORIZON, N_BINS, N_ACTIONS)}")
    return TabularPolicy(table, name=meta.get("name", name))


def target_policy() -> TabularPolicy:
    """The shipped Q-learning target policy, or the rule-based fallback."""
    return _load_shipped("target_policy") or TabularPolicy(rule_table(_TARGET_RULE), name="target")


def expert_policy() -> TabularPolicy:
    """The shipped epsilon-greedy Q-learning expert, or the rule-based fallback."""
    return _load_shipped("expert_policy") or TabularPolicy(rule_table(_EXPERT_RULE, EXPERT_EPSILON), name="expert")
