"""Helpers shared by every env and agent: tabular models, policies, argument checks and file I/O."""

from sltd_envs.core.policies import Policy, TabularPolicy, check_fit_inputs, policy_table
from sltd_envs.core.tabular import (
    policy_q_values,
    state_occupancy,
    tabular_model,
    validate_model,
    validate_policy_table,
)

__all__ = [
    "Policy",
    "TabularPolicy",
    "check_fit_inputs",
    "policy_table",
    "policy_q_values",
    "state_occupancy",
    "tabular_model",
    "validate_model",
    "validate_policy_table",
]
