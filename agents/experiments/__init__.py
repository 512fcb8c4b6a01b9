"""Experiments: the paper's grids and methods, one ranking, sweeps and the paper's tables.

* :mod:`~agents.experiments.registry`: envs, grids (``COSTS``, ``THRESHOLDS``,
  ``ALPHAS``) and methods (``METHODS``, :func:`fit_method_grid`);
* :mod:`~agents.experiments.ranking`: scoring and picking grid points, the MLE model;
* :mod:`~agents.experiments.study`: the pipeline of the reproductions
  (:func:`reproduce_synthetic`, ``diabetes.reproduce_diabetes``, ``hiv.reproduce_hiv``);
* :mod:`~agents.experiments.report`: :class:`MethodResult` and the one table;
* :mod:`~agents.experiments.ope_sweep`: a sweep ranked by OPE on logged records alone;
* :mod:`~agents.experiments.tasks`, :mod:`~agents.experiments.results`,
  :mod:`~agents.experiments.backends`: resumable sweeps (``sltd sweep``, ``sltd reproduce``).
"""

from agents.baselines import ALPHAS
from agents.experiments.paper import PAPER
from agents.experiments.registry import BASELINES, COSTS, METHODS, THRESHOLDS, fit_method_grid
from agents.experiments.report import MethodResult, format_table
from agents.experiments.study import GridPoint, Reproduction
from agents.experiments.synthetic import PAPER_SYNTHETIC, reproduce_synthetic

__all__ = [
    "ALPHAS",
    "BASELINES",
    "COSTS",
    "METHODS",
    "PAPER",
    "PAPER_SYNTHETIC",
    "THRESHOLDS",
    "GridPoint",
    "MethodResult",
    "Reproduction",
    "fit_method_grid",
    "format_table",
    "reproduce_synthetic",
]
