"""SLTD: posterior (``posterior``) ▸ planner (``planner``) ▸ agent (``agent``)."""

from agents.sltd.agent import SLTD
from agents.sltd.planner import VARIANTS, plan, plan_loop
from agents.sltd.posterior import MeanSampler, NumbaSampler, NumpySampler, TabularPosterior

__all__ = ["SLTD", "VARIANTS", "MeanSampler", "NumbaSampler", "NumpySampler", "TabularPosterior", "plan", "plan_loop"]
