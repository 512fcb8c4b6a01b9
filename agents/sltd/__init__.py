"""SLTD: posterior (``posterior``) ▸ planner (``planner``) ▸ agent (``agent``)."""

from agents.sltd._kernels import set_threads
from agents.sltd.agent import SLTD, UNIDENTIFIED
from agents.sltd.continuous import BoxGrid, ContinuousSampler, ContinuousSLTD, DiscretizedDeferralPolicy
from agents.sltd.planner import VARIANTS, plan, plan_loop
from agents.sltd.posterior import (
    REWARD_INPUTS,
    REWARD_PRIORS,
    MeanSampler,
    NumbaSampler,
    NumpySampler,
    TabularPosterior,
)
from agents.sltd.sparse import SUPPORTS, SparseNumbaSampler, SparseNumpySampler, SparsePosterior, Support

__all__ = [
    "SLTD",
    "BoxGrid",
    "ContinuousSLTD",
    "ContinuousSampler",
    "DiscretizedDeferralPolicy",
    "VARIANTS",
    "REWARD_INPUTS",
    "REWARD_PRIORS",
    "UNIDENTIFIED",
    "MeanSampler",
    "NumbaSampler",
    "NumpySampler",
    "TabularPosterior",
    "plan",
    "plan_loop",
    "set_threads",
    "SUPPORTS",
    "SparseNumbaSampler",
    "SparseNumpySampler",
    "SparsePosterior",
    "Support",
]
