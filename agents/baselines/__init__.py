"""Baseline deferral agents, each a :class:`~agents.DeferralAgent` (``fit`` and ``fit_grid``) like SLTD.

* :class:`AugmentedMDP`: value iteration with a permanent hand-over action (``augmented_mdp``);
* :class:`DisagreementDefer`: the data-free rule "defer iff the greedy actions differ" (``disagreement``);
* :class:`MozannarDefer`: the L_CE^α surrogate of Mozannar & Sontag 2020, with its own recommender (``mozannar``);
* :class:`ExpertClone`: the greedy expert clone that never defers (``mozannar``);
* :class:`MadrasDefer`: a rejector beside the fixed target, Madras et al. 2018 (``madras``);
* :class:`OnlineDeferral`: a stable-baselines3 model trained online on ``DeferralWrapper`` (``online``).
"""

from agents.baselines.augmented_mdp import AugmentedMDP, plan_augmented
from agents.baselines.disagreement import DisagreementDefer
from agents.baselines.madras import MadrasDefer
from agents.baselines.mozannar import ALPHAS, ExpertClone, MozannarDefer
from agents.baselines.online import OnlineDeferral, TargetOrDeferWrapper

__all__ = [
    "ALPHAS",
    "AugmentedMDP",
    "DisagreementDefer",
    "ExpertClone",
    "MadrasDefer",
    "MozannarDefer",
    "OnlineDeferral",
    "TargetOrDeferWrapper",
    "plan_augmented",
]
