"""Reproduce the Diabetes column of the paper's Table "value_results".

Protocol (paper, Section "Real-world simulator: Diabetes Data" and the Appendix):

1. Batch data: ``n_episodes`` (10 in the paper) drifting-patient days collected with the
   shipped epsilon-greedy expert of ``sltd/DiabetesDrift-v0``.
2. Every SLTD variant (full, stationary, one_step), with K = ``n_samples`` and K = 1, is
   fitted on the whole (c, tau) grid from one set of posterior draws, and the baselines on
   theirs (:mod:`agents.experiments.registry`).
3. Ranking: the env has no tabular true model (``transition_model()``), so grid points are
   ranked by Monte-Carlo value instead of exact value. Every grid point is screened with
   ``n_screen`` episodes through the native vector env, on common random numbers (one
   evaluation seed for all, so meals, sensor noise and patient pairs are shared and the
   comparison has little noise); the best per method is evaluated with ``n_eval``
   episodes on a fresh seed (:mod:`agents.experiments.ranking`). Grid points with identical
   decisions are evaluated once. The default is one finalist: with ``n_finalists > 1`` the
   best of several finalists is chosen on the very episodes that report it, which flatters
   every method (the reported figure would not be measured apart from the selection).
4. Report value ± 2 s.e. over ``n_eval`` episodes (1000 in the paper) and the deferral
   frequency, beside the paper's numbers. Target and expert are the never- and
   always-deferring rules.

Reward: ``reward="normalized_risk"`` by default, ``2 * (26.5 - risk(CGM_{t+1})) / 96``
per step, so a day scores ``2 * (26.5 - mean risk)``: the daily score of Chandak et
al.'s simulator, which the paper's is modified from, and the scale the paper's numbers
fit (36.9, 34.2, 13.2 are mean risks of 8.05, 9.4 and 19.9). The env's own default,
``"risk_diff"`` (0.1.0's table), telescopes to the start risk minus the end-of-day risk;
``reward="risk_diff"`` reproduces that table. The env picks the target and expert
learned under the reward it pays (:mod:`sltd_envs.glucose.policies`).

The env is the registered one: every day starts as the original patient
(adolescent#001), on which the target was learned without drift, and drifts into
another adolescent; the expert is the epsilon-greedy (0.05) policy learned on drifting
days (:mod:`sltd_envs.glucose.policies`).

``sltd reproduce --env diabetes`` runs the same protocol, with the same budgets, per seed.
"""

from __future__ import annotations

from collections.abc import Iterable

import gymnasium as gym
import numpy as np

from agents.baselines import ALPHAS
from agents.data import collect
from agents.deferral import DeferralPolicy
from agents.evaluation import EvalResult, evaluate_many
from agents.experiments.ranking import Ranking
from agents.experiments.registry import BASELINES, COSTS, THRESHOLDS, sltd_method
from agents.experiments.study import Reproduction, fit_methods, run_study
from agents.sltd import VARIANTS

ENV_ID = "sltd/DiabetesDrift-v0"
REWARD = "normalized_risk"  #: the reward of the paper table (see the module docstring)
PREMISE_SEED = 1000  #: evaluation seed of the declared premise test (fixed before it was run)


def reproduce_diabetes(
    *,
    n_episodes: int = 10,
    n_samples: int = 200,
    n_bootstraps: int = 5,
    costs: Iterable[float] = COSTS,
    thresholds: Iterable[float] = THRESHOLDS,
    alphas: Iterable[float] = ALPHAS,
    variants: Iterable[str] = VARIANTS,
    ablations: bool = True,
    baselines: bool = True,
    n_screen: int = 100,
    n_finalists: int = 1,
    n_eval: int = 1000,
    seed: int = 0,
    reward: str = REWARD,
) -> Reproduction:
    """Collect expert batch data, sweep SLTD (and baselines), rank by evaluation, report.

    Args:
        n_episodes: Drifting-patient days of batch data from the expert (paper: 10).
        n_samples: K for the full versions; the ablations use K = 1.
        n_bootstraps: Bootstraps per SLTD fit.
        costs, thresholds: The (c, tau) grid (paper: :data:`COSTS` x :data:`THRESHOLDS`).
        alphas: Mozannar's alpha grid.
        variants: SLTD variants to run.
        ablations: Also run the K = 1 ablations.
        baselines: Also fit the baselines.
        n_screen: Episodes per grid point in the screening evaluation.
        n_finalists: Grid points per method re-evaluated with ``n_eval`` episodes.
        n_eval: Episodes of the reported evaluation (paper: 1000).
        seed: Seeds the data, the fits and the evaluations (through distinct children).
        reward: The env's reward kind (default ``"normalized_risk"``, the paper's scale;
            ``"risk_diff"`` gives 0.1.0's table).
    """
    data_seed, fit_seed, eval_seed = (int(s) for s in np.random.SeedSequence(seed).generate_state(3))
    screen_seed, final_seed = (int(s) for s in np.random.SeedSequence(eval_seed).generate_state(2))
    env = gym.make(ENV_ID, reward=reward)
    u = env.unwrapped
    tar, exp = u.target_policy, u.expert_policy
    data = collect(env, exp, n_episodes=n_episodes, seed=data_seed)
    sltd = [sltd_method(v, k1) for v in variants for k1 in ((False, True) if ablations else (False,))]
    methods = [*sltd, *(BASELINES if baselines else ()), "target", "expert"]
    budget = {"n_samples": n_samples, "n_bootstraps": n_bootstraps, "seed": fit_seed % 2**31}
    fitted = fit_methods(methods, data, tar, exp, budget=budget, costs=costs, thresholds=thresholds, alphas=alphas)
    ranking = Ranking("mc", None, n_screen, screen_seed, n_finalists, n_eval, final_seed)
    title = f"== diabetes ({ENV_ID}, reward={reward})"
    return run_study(env, data, tar, exp, fitted, ranking, paper_key="diabetes", title=title)


def premise_test(
    n_episodes: int = 1000, seed: int = PREMISE_SEED, reward: str = REWARD
) -> tuple[float, float, EvalResult, EvalResult]:
    """The paper's premise on the registered env: on drifting days the expert beats the target.

    Both policies (the env's own, learned under ``reward``) live the same days: one
    :func:`~agents.evaluation.evaluate_many` call with the never- and always-deferring
    rules, so patients, meals, sensor noise and action draws are common random numbers
    and the comparison is the paired day-by-day difference. The premise holds when
    ``diff > se2``.

    Args:
        n_episodes: Paired days (at most 1000, one batch).
        seed: Evaluation seed (:data:`PREMISE_SEED` is the declared test's).
        reward: The env's reward kind.

    Returns:
        ``(diff, se2, target, expert)``: the mean of expert − target over the paired days,
        two standard errors of that mean, and the two evaluations.
    """
    env = gym.make(ENV_ID, reward=reward)
    u = env.unwrapped
    rules = [
        DeferralPolicy.never(u.horizon, u.observation_space.n),
        DeferralPolicy.always(u.horizon, u.observation_space.n),
    ]
    tar, exp = evaluate_many(env, u.target_policy, u.expert_policy, rules, n_episodes, seed)
    d = np.asarray(exp.returns, dtype=np.float64) - np.asarray(tar.returns, dtype=np.float64)
    return float(d.mean()), float(2.0 * d.std(ddof=1) / np.sqrt(d.size)), tar, exp
