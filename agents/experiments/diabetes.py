"""Reproduce the Diabetes column of the paper's Table "value_results".

Protocol (paper, Section "Real-world simulator: Diabetes Data" and the Appendix):

1. Batch data: ``n_episodes`` (10 in the paper) drifting-patient days collected with the
   shipped epsilon-greedy expert of ``sltd/DiabetesDrift-v0``.
2. Every SLTD variant (full, stationary, one_step), with K = ``n_samples`` and K = 1, is
   fitted on the whole (c, tau) grid from one set of posterior draws
   (:func:`agents.experiments.sweep.sweep_sltd`).
3. Ranking: the env has no tabular true model (``transition_model()``), so grid points are
   ranked by Monte-Carlo value instead of exact value. Every grid point is screened with
   ``n_screen`` episodes through the native vector env, on common random numbers (one
   evaluation seed for all, so meals, sensor noise and patient pairs are shared and the
   comparison has little noise); the ``n_finalists`` best per method are re-evaluated
   with ``n_eval`` episodes on a fresh seed, and the best of those is reported. Grid
   points with identical decisions are evaluated once.
4. Report value ± 2 s.e. over ``n_eval`` episodes (1000 in the paper) and the deferral
   frequency, beside the paper's numbers. Target and expert are the never- and
   always-deferring rules. Our reward scale differs from the paper's, so compare
   orderings, not values.

The env is the registered one: every day starts as the original patient
(adolescent#001), on which the target was learned without drift, and drifts into
another adolescent; the expert is the epsilon-greedy (0.05) policy learned on drifting
days (:mod:`sltd_envs.glucose.policies`).

Baselines (``agents.AugmentedMDP``, ``agents.MozannarDefer``, ``agents.MadrasDefer``) join
the table when importable; :data:`BASELINE_GRIDS` holds their sweep grids.
"""

from __future__ import annotations

import importlib
import inspect
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

from agents.data import EpisodeDataset, collect
from agents.deferral import DeferralPolicy
from agents.evaluation import EvalResult, evaluate, evaluate_many
from agents.experiments.sweep import COSTS, THRESHOLDS, SweepRow, sweep_sltd
from agents.sltd import VARIANTS

ENV_ID = "sltd/DiabetesDrift-v0"

#: The paper's Table "value_results", Diabetes column: (value, 2 s.e., deferral frequency).
PAPER_DIABETES = {
    "SLTD": (36.931, 0.166, 0.396),
    "SLTD-stationary": (34.326, 0.172, 1.000),
    "SLTD-one_step": (36.819, 0.230, 0.412),
    "SLTD (K=1)": (36.678, 0.289, 0.297),
    "SLTD-stationary (K=1)": (34.320, 0.175, 1.000),
    "SLTD-one_step (K=1)": (36.482, 0.284, 0.328),
    "Augmented-MDP": (13.273, 0.126, 0.000),
    "Mozannar": (-15.155, 0.675, 0.010),
    "Madras": (35.388, 0.475, 0.332),
    "target": (13.202, 0.162, None),
    "expert": (34.241, 0.151, None),
}

#: Baselines that join the table once they exist: display name -> (agents attribute, grid).
#: Each grid is a list of constructor keyword dicts (Mozannar: the paper's c x alpha).
BASELINE_GRIDS: dict[str, tuple[str, list[dict[str, Any]]]] = {
    "Augmented-MDP": ("AugmentedMDP", [{"cost": c} for c in COSTS]),
    "Mozannar": ("MozannarDefer", [{"cost": c, "alpha": a} for c in COSTS for a in (0.0, 0.5, 1.0, 2.0)]),
    "Madras": ("MadrasDefer", [{"cost": c} for c in COSTS]),
}


@dataclass
class DiabetesResult:
    """The chosen grid point of one method, evaluated with ``n_eval`` episodes."""

    method: str
    params: dict[str, float]
    policy: DeferralPolicy
    screen: EvalResult | None
    mc: EvalResult


@dataclass
class DiabetesReproduction:
    """Everything the Diabetes reproduction measured."""

    dataset: EpisodeDataset
    results: dict[str, DiabetesResult]
    rows: list[SweepRow] = field(repr=False)
    missing_baselines: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)  #: method -> error, for fits that raised

    def table(self) -> str:
        """The results table, with the paper's numbers beside ours."""
        lines = [
            f"{'method':<24}{'value ± 2 s.e.':>20}{'defer':>8}   {'paper':>18}{'defer':>7}   best params",
            "-" * 100,
        ]
        for name, r in self.results.items():
            pv = PAPER_DIABETES.get(name)
            paper = f"{pv[0]:.3f} ± {pv[1]:.3f}" if pv else "—"
            pdef = f"{pv[2]:.3f}" if pv and pv[2] is not None else "N/A"
            ours_def = f"{r.mc.defer_frequency:.3f}" if name not in ("target", "expert") else "N/A"
            params = ", ".join(f"{k}={v:g}" for k, v in r.params.items()) or "—"
            ours = f"{r.mc.value_mean:>11.3f} ± {r.mc.value_se2:<6.3f}"
            lines.append(f"{name:<24}{ours}{ours_def:>8}   {paper:>18}{pdef:>7}   {params}")
        for name, err in self.failed.items():
            lines.append(f"{name:<24}{'(fit failed)':>20}   {err}")
        for name in self.missing_baselines:
            pv = PAPER_DIABETES[name]
            lines.append(f"{name:<24}{'(not run)':>20}{'':>8}   {pv[0]:>9.3f} ± {pv[1]:.3f}{pv[2]:>7.3f}")
        return "\n".join(lines)


def rank_by_evaluation(
    env: gym.Env | str,
    rows: list[SweepRow],
    target_policy: Any,
    expert_policy: Any,
    *,
    n_screen: int = 200,
    n_finalists: int = 3,
    n_eval: int = 1000,
    seed: int = 0,
) -> dict[str, tuple[SweepRow, EvalResult, EvalResult]]:
    """Pick each method's best grid point by Monte-Carlo value (no true model needed).

    Every row is screened with ``n_screen`` episodes on one shared evaluation seed
    (common random numbers); the ``n_finalists`` best per method (ties: lower deferral
    frequency) are evaluated with ``n_eval`` episodes on another seed, and the best of
    those wins.

    Returns:
        ``{method: (row, screening result, final result)}``.
    """
    screen_seed, final_seed = (int(s) for s in np.random.SeedSequence(seed).generate_state(2))
    cache: dict[bytes, EvalResult] = {}

    def run(policy: DeferralPolicy, n: int, s: int) -> EvalResult:
        key = policy.decisions.tobytes() + f"|{n}|{s}".encode()
        if key not in cache:
            cache[key] = evaluate(env, target_policy, expert_policy, policy, n_episodes=n, seed=s)
        return cache[key]

    # The whole screen in few batched rollouts, every grid point on the same days.
    screens = evaluate_many(env, target_policy, expert_policy, [r.policy for r in rows], n_screen, screen_seed)
    by_method: dict[str, list[tuple[SweepRow, EvalResult]]] = {}
    for row, scr in zip(rows, screens, strict=True):
        by_method.setdefault(row.method, []).append((row, scr))
    best = {}
    for method, scored in by_method.items():
        scored.sort(key=lambda rs: (rs[1].value_mean, -rs[1].defer_frequency), reverse=True)
        finals = [(row, scr, run(row.policy, n_eval, final_seed)) for row, scr in scored[:n_finalists]]
        best[method] = max(finals, key=lambda f: (f[2].value_mean, -f[2].defer_frequency))
    return best


def baseline_rows(
    dataset: EpisodeDataset, target_policy: Any, expert_policy: Any, seed: int
) -> tuple[list[SweepRow], list[str]]:
    """Fit every available baseline on its grid; name the ones ``agents`` lacks (the hook)."""
    agents = importlib.import_module("agents")
    rows, missing = [], []
    for name, (attr, grid) in BASELINE_GRIDS.items():
        cls: Callable[..., Any] | None = getattr(agents, attr, None)
        if cls is None:
            missing.append(name)
            continue
        for kwargs in grid:
            # Seed the baselines that draw random numbers; the deterministic ones take none.
            extra = {"seed": seed} if "seed" in inspect.signature(cls).parameters else {}
            policy = cls(**kwargs, **extra).fit(dataset, target_policy, expert_policy)
            rows.append(SweepRow(name, {k: float(v) for k, v in kwargs.items()}, policy))
    return rows, missing


def reproduce_diabetes(
    *,
    n_episodes: int = 10,
    n_samples: int = 200,
    n_bootstraps: int = 5,
    n_screen: int = 200,
    n_finalists: int = 3,
    n_eval: int = 1000,
    costs: Iterable[float] = COSTS,
    thresholds: Iterable[float] = THRESHOLDS,
    variants: Iterable[str] = VARIANTS,
    ablations: bool = True,
    baselines: bool = True,
    seed: int = 0,
) -> DiabetesReproduction:
    """Collect expert batch data, sweep SLTD (and baselines), rank by evaluation, report.

    Args:
        n_episodes: Drifting-patient days of batch data from the expert (paper: 10).
        n_samples: K for the full versions; the ablations use K = 1.
        n_bootstraps: Bootstraps per SLTD fit.
        n_screen: Episodes per grid point in the screening evaluation.
        n_finalists: Grid points per method re-evaluated with ``n_eval`` episodes.
        n_eval: Episodes of the reported evaluation (paper: 1000).
        costs, thresholds: The (c, tau) grid (paper: :data:`COSTS` x :data:`THRESHOLDS`).
        variants: SLTD variants to run.
        ablations: Also run the K = 1 ablations.
        baselines: Also fit the baselines that ``agents`` provides.
        seed: Seeds the data, the fits and the evaluations (through distinct children).
    """
    data_seed, fit_seed, eval_seed = (int(s) for s in np.random.SeedSequence(seed).generate_state(3))
    env = gym.make(ENV_ID)
    u = env.unwrapped
    tar, exp = u.target_policy, u.expert_policy
    data = collect(env, exp, n_episodes=n_episodes, seed=data_seed)
    costs, thresholds = list(costs), list(thresholds)
    rows: list[SweepRow] = []
    failed: dict[str, str] = {}
    for variant in variants:
        for k in (n_samples, 1) if ablations else (n_samples,):
            try:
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
                    seed=fit_seed % 2**31,
                )
            except ValueError as err:
                # A fit that raises is reported in the table instead of ending the run
                # (the K = 1 path once rejected data with terminations).
                name = {"full": "SLTD", "stationary": "SLTD-stationary", "one_step": "SLTD-one_step"}[variant]
                failed[name + (" (K=1)" if k == 1 else "")] = f"{type(err).__name__}: {err}"[:80]
    missing: list[str] = []
    if baselines:
        extra, missing = baseline_rows(data, tar, exp, fit_seed % 2**31)
        rows += extra
    else:
        missing = list(BASELINE_GRIDS)
    best = rank_by_evaluation(
        env, rows, tar, exp, n_screen=n_screen, n_finalists=n_finalists, n_eval=n_eval, seed=eval_seed
    )
    results = {name: DiabetesResult(name, row.params, row.policy, scr, mc) for name, (row, scr, mc) in best.items()}
    _, final_seed = (int(s) for s in np.random.SeedSequence(eval_seed).generate_state(2))
    T, S = data.horizon, data.n_states
    for name, policy in (("target", DeferralPolicy.never(T, S)), ("expert", DeferralPolicy.always(T, S))):
        mc = evaluate(env, tar, exp, policy, n_episodes=n_eval, seed=final_seed)
        results[name] = DiabetesResult(name, {}, policy, None, mc)
    return DiabetesReproduction(dataset=data, results=results, rows=rows, missing_baselines=missing, failed=failed)
