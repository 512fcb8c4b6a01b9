"""Reproduce the synthetic column of the paper's Table "value_results" (SLTD, variants, baselines)."""

from __future__ import annotations

from dataclasses import dataclass, field

import gymnasium as gym
import numpy as np

from agents.baselines import ALPHAS, OnlineDeferral
from agents.data import EpisodeDataset, collect
from agents.deferral import DeferralPolicy
from agents.evaluation import EvalResult, evaluate, exact_value
from agents.experiments.paper import PAPER
from agents.experiments.sweep import BASELINES, COSTS, THRESHOLDS, SweepRow, best_rows, sweep_baselines, sweep_sltd
from agents.sltd import SLTD, VARIANTS

#: The paper's Table "value_results", Synthetic column: (value, 2 s.e., deferral frequency).
PAPER_SYNTHETIC = PAPER["synthetic"]


@dataclass
class MethodResult:
    """The best grid point of one method, evaluated."""

    method: str
    params: dict[str, float]
    policy: DeferralPolicy
    exact: EvalResult
    mc: EvalResult


@dataclass
class SyntheticReproduction:
    """Everything the synthetic reproduction measured."""

    dataset: EpisodeDataset
    results: dict[str, MethodResult]
    rows: list[SweepRow] = field(repr=False)
    maps: dict[str, np.ndarray] = field(repr=False)  #: g~ at c = 0, tau = 0 per variant (Figure def_policy_plot)

    def table(self) -> str:
        """The results table, with the paper's numbers beside ours."""
        lines = [
            f"{'method':<24}{'value ± 2 s.e.':>18}{'exact':>9}{'defer':>8}   {'paper':>16}{'defer':>7}   best params",
            "-" * 110,
        ]
        for name, r in self.results.items():
            pv = PAPER_SYNTHETIC.get(name)
            paper = f"{pv[0]:.3f} ± {pv[1]:.3f}" if pv else "—"
            pdef = f"{pv[2]:.3f}" if pv and pv[2] is not None else "N/A"
            params = ", ".join(f"{k}={v:g}" for k, v in r.params.items()) or "—"
            ours_def = f"{r.mc.defer_frequency:.3f}" if r.method not in ("target", "expert") else "N/A"
            lines.append(
                f"{name:<24}{r.mc.value_mean:>9.3f} ± {r.mc.value_se2:<6.3f}{r.exact.value_mean:>9.3f}{ours_def:>8}"
                f"   {paper:>16}{pdef:>7}   {params}"
            )
        return "\n".join(lines)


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
) -> SyntheticReproduction:
    """Collect expert batch data, sweep every SLTD variant, its K=1 ablation and the baselines, evaluate.

    Args:
        n_episodes: Episodes of batch data from the expert (the paper does not say; 1000).
        n_samples: K for the full versions (the ablations use K = 1).
        n_bootstraps: Bootstraps per fit.
        n_eval: Monte-Carlo evaluation episodes per reported policy.
        costs, thresholds: The sweep grid.
        alphas: Mozannar's alpha grid.
        baselines: Batch-data baselines to sweep (any of ``agents.experiments.BASELINES``).
        online_timesteps: Training steps of the online DQN baseline per cost; 0 (the
            default) leaves it out (it needs stable-baselines3 and takes a while).
        online_costs: Its cost grid (default: ``costs``).
        seed: Seed for the data, the fits and the evaluations.
    """
    env = gym.make("sltd/Synthetic-v0")
    u = env.unwrapped
    tar, exp = u.target_policy, u.expert_policy
    P, R = u.transition_model()
    data = collect(env, exp, n_episodes=n_episodes, seed=seed)
    rows: list[SweepRow] = []
    maps = {}
    for variant in VARIANTS:
        for k in (n_samples, 1):
            rows += sweep_sltd(
                env,
                data,
                tar,
                exp,
                variant=variant,
                n_samples=k,
                n_bootstraps=n_bootstraps,
                costs=costs,
                thresholds=thresholds,
                seed=seed,
            )
        agent = SLTD(
            cost=0.0, threshold=0.0, n_samples=n_samples, n_bootstraps=n_bootstraps, variant=variant, seed=seed
        )
        maps[agent.name] = agent.fit(data, tar, exp).probabilities
    rows += sweep_baselines(env, data, tar, exp, methods=baselines, costs=costs, alphas=alphas)
    if online_timesteps:
        for c in costs if online_costs is None else online_costs:
            online = OnlineDeferral("sltd/Synthetic-v0", cost=c, total_timesteps=online_timesteps, seed=seed)
            policy = online.fit(data, tar, exp)
            rows.append(SweepRow(online.name, {"c": c}, policy, exact_value(P, R, tar, exp, policy)))
    results = {}
    for name, row in best_rows(rows).items():
        mc = evaluate(env, tar, exp, row.policy, n_episodes=n_eval, seed=seed + 1)
        results[name] = MethodResult(name, row.params, row.policy, row.exact, mc)
    for name, policy in (("target", DeferralPolicy.never(15, 8)), ("expert", DeferralPolicy.always(15, 8))):
        mc = evaluate(env, tar, exp, policy, n_episodes=n_eval, seed=seed + 1)
        results[name] = MethodResult(name, {}, policy, exact_value(P, R, tar, exp, policy), mc)
    return SyntheticReproduction(dataset=data, results=results, rows=rows, maps=maps)
