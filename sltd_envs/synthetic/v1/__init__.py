"""``sltd/Synthetic-v1``: the synthetic MDP with delayed harm (see :mod:`sltd_envs.synthetic.v1.model`)."""

from sltd_envs.synthetic.v1.env import SyntheticV1Env
from sltd_envs.synthetic.v1.model import SyntheticV1Params

__all__ = ["SyntheticV1Env", "SyntheticV1Params"]
