"""Offline deferral agents, batch data and evaluation for sequential learning-to-defer."""

from agents.base import DeferralAgent
from agents.baselines import AugmentedMDP, DisagreementDefer, ExpertClone, MadrasDefer, MozannarDefer, OnlineDeferral
from agents.data import DATASET_FORMAT_VERSION, Episode, EpisodeDataset, collect
from agents.deferral import POLICY_FORMAT_VERSION, DeferralPolicy, acting_table
from agents.evaluation import EvalResult, evaluate, evaluate_many, exact_value, exact_values
from agents.identifiability import identifiability, identifiable_share
from agents.ope import OPEResult
from agents.selection import Selection, select
from agents.sltd import SLTD
from agents.uncertainty import ExactDecomposition, UncertaintyDecomposition, decompose_uncertainty, exact_decomposition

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
    "ExactDecomposition",
    "ExpertClone",
    "MadrasDefer",
    "MozannarDefer",
    "OPEResult",
    "OnlineDeferral",
    "Selection",
    "UncertaintyDecomposition",
    "acting_table",
    "collect",
    "decompose_uncertainty",
    "evaluate",
    "evaluate_many",
    "exact_decomposition",
    "exact_value",
    "exact_values",
    "identifiability",
    "identifiable_share",
    "select",
]
