"""Experiments: parameter sweeps and the paper's tables."""

from agents.experiments.sweep import BASELINES, COSTS, THRESHOLDS, SweepRow, best_rows, sweep_baselines, sweep_sltd
from agents.experiments.synthetic import PAPER_SYNTHETIC, reproduce_synthetic

__all__ = [
    "BASELINES",
    "COSTS",
    "PAPER_SYNTHETIC",
    "THRESHOLDS",
    "SweepRow",
    "best_rows",
    "reproduce_synthetic",
    "sweep_baselines",
    "sweep_sltd",
]
