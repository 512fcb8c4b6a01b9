"""The synthetic 8-state non-stationary MDP (v0) and its delayed-harm version (v1, in :mod:`.v1`)."""

from sltd_envs.synthetic.env import SyntheticEnv
from sltd_envs.synthetic.model import SyntheticParams
from sltd_envs.synthetic.v1 import SyntheticV1Env, SyntheticV1Params

__all__ = ["SyntheticEnv", "SyntheticParams", "SyntheticV1Env", "SyntheticV1Params"]
