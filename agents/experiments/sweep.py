"""Sweep SLTD and its variants over the paper's (c, tau) grids and pick the best.

Appendix "Hyperparameters and Settings": c in {0, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1, 2,
5, 10} and tau in {0, 0.2, 0.4, 0.6, 0.8, 1}, with K = 200 (K = 1 for the ablations) and
5 bootstraps. As in the paper, the best parameters are those with the highest value
under the true dynamics; for tabular envs with a true model we rank grid points by their
*exact* value (no Monte-Carlo noise in the selection), then report the chosen policy's
Monte-Carlo value over 1000 episodes, the paper's protocol.

The baselines (:func:`sweep_baselines`) use the same cost grid; Mozannar et al. also
sweeps alpha in {0, 0.2, 0.5, 1, 2, 5, 10}.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import gymnasium as gym

from agents.baselines import ALPHAS, AugmentedMDP, MadrasDefer, MozannarDefer
from agents.data import EpisodeDataset
from agents.deferral import DeferralPolicy
from agents.evaluation import EvalResult, exact_value
from agents.sltd import SLTD

COSTS = (0.0, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0, 10.0)
THRESHOLDS = (0.0, 0.2, 0.4, 0.6, 0.8, 1.0)
#: The batch-data baselines :func:`sweep_baselines` runs by default.
BASELINES = ("Augmented-MDP", "Mozannar", "Madras")


@dataclass
class SweepRow:
    """One grid point of one method."""

    method: str
    params: dict[str, float]
    policy: DeferralPolicy
    exact: EvalResult | None = None


def sweep_sltd(
    env: gym.Env,
    dataset: EpisodeDataset,
    target_policy: Any,
    expert_policy: Any,
    *,
    variant: str = "full",
    n_samples: int = 200,
    n_bootstraps: int = 5,
    costs: Iterable[float] = COSTS,
    thresholds: Iterable[float] = THRESHOLDS,
    seed: int = 0,
) -> list[SweepRow]:
    """Fit one SLTD variant on the whole (c, tau) grid from one set of posterior draws."""
    agent = SLTD(n_samples=n_samples, n_bootstraps=n_bootstraps, variant=variant, seed=seed)
    grid = agent.fit_grid(dataset, target_policy, expert_policy, list(costs), list(thresholds))
    u = env.unwrapped
    model = u.transition_model() if hasattr(u, "transition_model") else None
    rows = []
    for (c, tau), policy in grid.items():
        exact = exact_value(*model, target_policy, expert_policy, policy) if model is not None else None
        rows.append(SweepRow(agent.name, {"c": c, "tau": tau}, policy, exact))
    return rows


def sweep_baselines(
    env: gym.Env,
    dataset: EpisodeDataset,
    target_policy: Any,
    expert_policy: Any,
    *,
    methods: Iterable[str] = BASELINES,
    costs: Iterable[float] = COSTS,
    alphas: Iterable[float] = ALPHAS,
) -> list[SweepRow]:
    """Fit the batch-data baselines on the paper's grids (c for all, alpha for Mozannar).

    Each method's fits share their precomputation (model, myopic costs) across the grid.
    Rows carry exact values when the env has a true model, so :func:`best_rows` ranks
    them as it ranks SLTD's.

    Args:
        env: The env the data came from (for its true model, when it has one).
        dataset: Batch data.
        target_policy, expert_policy: Tabular policies.
        methods: Any of :data:`BASELINES`.
        costs: The cost grid.
        alphas: Mozannar's alpha grid.

    Returns:
        One :class:`SweepRow` per (method, grid point).
    """
    methods = list(methods)
    unknown = sorted(set(methods) - set(BASELINES))
    if unknown:
        raise ValueError(f"unknown baselines {unknown}; choose from {BASELINES}")
    costs = list(costs)
    u = env.unwrapped
    model = u.transition_model() if hasattr(u, "transition_model") else None
    grids: list[tuple[str, dict[Any, DeferralPolicy], Any]] = []
    if "Augmented-MDP" in methods:
        grids.append(
            ("Augmented-MDP", AugmentedMDP().fit_grid(dataset, target_policy, expert_policy, costs), lambda c: {"c": c})
        )
    if "Mozannar" in methods:
        grid = MozannarDefer().fit_grid(dataset, target_policy, expert_policy, costs, list(alphas))
        grids.append(("Mozannar", grid, lambda key: {"c": key[0], "alpha": key[1]}))
    if "Madras" in methods:
        grids.append(
            ("Madras", MadrasDefer().fit_grid(dataset, target_policy, expert_policy, costs), lambda c: {"c": c})
        )
    rows = []
    for method, grid, params in grids:
        for key, policy in grid.items():
            exact = exact_value(*model, target_policy, expert_policy, policy) if model is not None else None
            rows.append(SweepRow(method, params(key), policy, exact))
    return rows


def best_rows(rows: list[SweepRow]) -> dict[str, SweepRow]:
    """The best grid point per method, by exact value (ties: lower deferral frequency)."""
    best: dict[str, SweepRow] = {}
    for row in rows:
        cur = best.get(row.method)
        key = (row.exact.value_mean, -row.exact.defer_frequency)
        if cur is None or key > (cur.exact.value_mean, -cur.exact.defer_frequency):
            best[row.method] = row
    return best
