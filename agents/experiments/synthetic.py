"""Reproduce the synthetic column of the paper's Table "value_results" (SLTD, variants, baselines).

Protocol: ``n_episodes`` of expert batch data; every method fitted on the paper's grids
(:mod:`agents.experiments.registry`); grid points ranked by their *exact* value under the
true dynamics (no Monte-Carlo noise in the selection); the chosen points evaluated with
``n_eval`` Monte-Carlo episodes. ``sltd reproduce --env synthetic`` runs the same
protocol per seed.
"""

from __future__ import annotations

import gymnasium as gym

from agents.baselines import ALPHAS, OnlineDeferral
from agents.data import collect
from agents.experiments.paper import PAPER
from agents.experiments.ranking import Ranking
from agents.experiments.registry import BASELINES, COSTS, DEFAULT_METHODS, THRESHOLDS
from agents.experiments.study import Reproduction, deferral_maps, fit_methods, run_study

ENV_ID = "sltd/Synthetic-v0"
#: The paper's Table "value_results", Synthetic column: (value, 2 s.e., deferral frequency).
PAPER_SYNTHETIC = PAPER["synthetic"]


def reproduce_synthetic(
    *,
    n_episodes: int = 1000,
    n_samples: int = 200,
    n_bootstraps: int = 5,
    n_eval: int = 1000,
    costs: tuple[float, ...] = COSTS,
    thresholds: tuple[float, ...] = THRESHOLDS,
    alphas: tuple[float, ...] = ALPHAS,
    baselines: tuple[str, ...] = BASELINES,
    online_timesteps: int = 0,
    online_costs: tuple[float, ...] | None = None,
    seed: int = 0,
) -> Reproduction:
    """Collect expert batch data, sweep every SLTD variant, its K=1 ablation and the baselines, evaluate.

    Args:
        n_episodes: Episodes of batch data from the expert (the paper does not say; 1000).
        n_samples: K for the full versions (the ablations use K = 1).
        n_bootstraps: Bootstraps per fit.
        n_eval: Monte-Carlo evaluation episodes per reported policy.
        costs, thresholds: The sweep grid.
        alphas: Mozannar's alpha grid.
        baselines: Batch-data baselines to sweep (any of ``registry.BASELINES``).
        online_timesteps: Training steps of the online DQN baseline per cost; 0 (the
            default) leaves it out (it needs stable-baselines3 and takes a while).
        online_costs: Its cost grid (default: ``costs``).
        seed: Seed for the data, the fits and the evaluations.
    """
    env = gym.make(ENV_ID)
    u = env.unwrapped
    tar, exp = u.target_policy, u.expert_policy
    data = collect(env, exp, n_episodes=n_episodes, seed=seed)
    methods = [m for m in DEFAULT_METHODS if m not in BASELINES] + list(baselines)
    budget = {"n_samples": n_samples, "n_bootstraps": n_bootstraps, "seed": seed}
    fitted = fit_methods(methods, data, tar, exp, budget=budget, costs=costs, thresholds=thresholds, alphas=alphas)
    if online_timesteps:
        online = [OnlineDeferral(ENV_ID, c, total_timesteps=online_timesteps, seed=seed) for c in online_costs or costs]
        fitted[online[0].name] = [({"c": a.cost}, a.fit(data, tar, exp)) for a in online]
    maps = deferral_maps(data, tar, exp, n_samples=n_samples, n_bootstraps=n_bootstraps, seed=seed)
    ranking = Ranking("exact", n_eval=n_eval, eval_seed=seed + 1)
    return run_study(env, data, tar, exp, fitted, ranking, paper_key="synthetic", maps=maps)
