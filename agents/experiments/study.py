"""The pipeline behind every reproduction: fit each method's grid, rank it, evaluate the best.

:func:`fit_methods` fits registered methods on their whole grids
(:mod:`agents.experiments.registry`), :func:`run_study` ranks every grid and evaluates
each method's best point (:mod:`agents.experiments.ranking`) into one
:class:`Reproduction`, whose :meth:`~Reproduction.table` is the paper's table
(:func:`agents.experiments.report.format_table`). ``reproduce_synthetic``,
``reproduce_diabetes`` and ``reproduce_hiv`` only configure the env, the methods and the
ranking; the sweep's tasks (:mod:`agents.experiments.tasks`) run the same steps per method.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

from agents.data import EpisodeDataset
from agents.deferral import DeferralPolicy
from agents.evaluation import EvalResult
from agents.experiments.ranking import Ranking, evaluator, select
from agents.experiments.registry import Fitted, fit_method_grid, make_agent
from agents.experiments.report import MethodResult, format_table
from agents.sltd import SLTD, VARIANTS


@dataclass
class GridPoint:
    """One grid point of one method, with its ranking score."""

    method: str
    params: dict[str, float]
    policy: DeferralPolicy
    score: EvalResult


@dataclass
class Reproduction:
    """Everything a reproduction measured.

    Attributes:
        dataset: The batch data.
        results: Each method's chosen grid point, evaluated.
        rows: Every grid point of every method, scored.
        paper_key: The env's key in :data:`agents.experiments.paper.PAPER`.
        title: The table's first line.
        how: The ranking (``"exact"``, ``"mle"`` or ``"mc"``).
        maps: g~ at c = 0, tau = 0 per SLTD variant (Figure "def_policy_plot"), where fitted.
        model: The ``(P, R, d0)`` of an ``"mle"`` ranking.
    """

    dataset: EpisodeDataset
    results: dict[str, MethodResult]
    rows: list[GridPoint] = field(repr=False)
    paper_key: str = ""
    title: str | None = None
    how: str = "exact"
    maps: dict[str, np.ndarray] = field(default_factory=dict, repr=False)
    model: tuple[np.ndarray, np.ndarray, np.ndarray] | None = field(default=None, repr=False)

    def table(self) -> str:
        """The results table, with the paper's numbers beside ours."""
        return format_table(self.results, self.paper_key, title=self.title, how=self.how)


def fit_methods(
    methods: Iterable[str],
    dataset: EpisodeDataset,
    target_policy: Any,
    expert_policy: Any,
    *,
    budget: dict[str, Any],
    **grid: Iterable[float],
) -> dict[str, Fitted]:
    """Every method fitted on its whole grid (``costs=``, ``thresholds=``, ``alphas=``).

    ``budget`` holds the keywords of :func:`~agents.experiments.registry.make_agent`; with a
    ``discretizer`` the SLTD methods are :class:`~agents.sltd.ContinuousSLTD` (Box data).
    """
    grid = {name: list(values) for name, values in grid.items()}
    return {m: fit_method_grid(make_agent(m, **budget), dataset, target_policy, expert_policy, **grid) for m in methods}


def run_study(
    env: gym.Env,
    dataset: EpisodeDataset,
    target_policy: Any,
    expert_policy: Any,
    fitted: dict[str, Fitted],
    ranking: Ranking,
    **report: Any,
) -> Reproduction:
    """Rank each method's grid on ``env``, evaluate its best point and collect the table.

    Args:
        env: The env the grids are scored and evaluated on.
        dataset: The batch data the methods were fitted on.
        target_policy, expert_policy: Tabular policies of ``env``.
        fitted: Method name -> its grid (:func:`fit_methods`).
        ranking: How grids are ranked and the best points evaluated.
        **report: ``paper_key``, ``title``, ``maps``, ``model`` of the :class:`Reproduction`.
    """
    # One evaluation seed for every method (common random numbers across the table), each
    # distinct deferral rule evaluated once.
    final = evaluator(env, target_policy, expert_policy, ranking.n_eval, ranking.eval_seed)
    results: dict[str, MethodResult] = {}
    rows: list[GridPoint] = []
    for name, points in fitted.items():
        scores, best, mc = select(env, target_policy, expert_policy, [g for _, g in points], ranking, final)
        rows += [GridPoint(name, p, g, s) for (p, g), s in zip(points, scores, strict=True)]
        params, policy = points[best]
        results[name] = MethodResult(name, params, mc, scores[best], ranking.how, policy)
    return Reproduction(dataset, results, rows, how=ranking.how, **report)


def deferral_maps(
    dataset: EpisodeDataset, target_policy: Any, expert_policy: Any, *, n_samples: int, n_bootstraps: int, seed: int = 0
) -> dict[str, np.ndarray]:
    """g~(t, s) at c = 0, tau = 0 for every SLTD variant (the paper's Figure "def_policy_plot")."""
    maps = {}
    for variant in VARIANTS:
        agent = SLTD(0.0, 0.0, n_samples=n_samples, n_bootstraps=n_bootstraps, variant=variant, seed=seed)
        maps[agent.name] = agent.fit(dataset, target_policy, expert_policy).probabilities
    return maps
