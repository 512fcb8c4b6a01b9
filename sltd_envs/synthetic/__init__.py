"""The synthetic 8-state non-stationary MDP."""

from sltd_envs.synthetic.env import SyntheticEnv
from sltd_envs.synthetic.model import SyntheticParams

__all__ = ["SyntheticEnv", "SyntheticParams"]
