"""Helpers shared by every env: tabular models and policies."""

from sltd_envs.core.policies import Policy, TabularPolicy
from sltd_envs.core.tabular import policy_q_values, state_occupancy, validate_model, validate_policy_table

__all__ = [
    "Policy",
    "TabularPolicy",
    "policy_q_values",
    "state_occupancy",
    "validate_model",
    "validate_policy_table",
]
