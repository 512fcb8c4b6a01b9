"""Experiments: parameter sweeps and the paper's tables."""

from agents.experiments.sweep import COSTS, THRESHOLDS, SweepRow, best_rows, sweep_sltd
from agents.experiments.synthetic import PAPER_SYNTHETIC, reproduce_synthetic

__all__ = ["COSTS", "PAPER_SYNTHETIC", "THRESHOLDS", "SweepRow", "best_rows", "reproduce_synthetic", "sweep_sltd"]
