"""Offline deferral agents, batch data and evaluation for sequential learning-to-defer."""

from agents.base import DeferralAgent
from agents.baselines import AugmentedMDP, DisagreementDefer, MadrasDefer, MozannarDefer, OnlineDeferral
from agents.data import DATASET_FORMAT_VERSION, Episode, EpisodeDataset, collect
from agents.deferral import POLICY_FORMAT_VERSION, DeferralPolicy
from agents.evaluation import EvalResult, evaluate, evaluate_many, exact_value
from agents.identifiability import identifiability, identifiable_share
from agents.ope import OPEResult
from agents.selection import Selection, select
from agents.sltd import SLTD
from agents.uncertainty import UncertaintyDecomposition, decompose_uncertainty

__all__ = [
    "DATASET_FORMAT_VERSION",
    "POLICY_FORMAT_VERSION",
    "SLTD",
    "AugmentedMDP",
    "DeferralAgent",
    "DeferralPolicy",
    "DisagreementDefer",
    "Episode",
    "EpisodeDataset",
    "EvalResult",
    "MadrasDefer",
    "MozannarDefer",
    "OPEResult",
    "OnlineDeferral",
    "Selection",
    "UncertaintyDecomposition",
    "collect",
    "decompose_uncertainty",
    "evaluate",
    "evaluate_many",
    "exact_value",
    "identifiability",
    "identifiable_share",
    "select",
]
