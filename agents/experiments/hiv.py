"""Reproduce the HIV columns (Case I and II) of the paper's Table "value_results".

Two protocols, on the open simulator ``sltd/HIV-CaseI-v0`` / ``-CaseII-v0``:

* **continuous** (:func:`reproduce_hiv`, ``examples/hiv_sltd.py``): Box batch data and
  :class:`~agents.sltd.ContinuousSLTD`, grid points ranked by a Monte-Carlo screen
  (``screen="mc"``, the example's default) or on the MLE model (``screen="mle"``, this
  function's default), as below;
* **grid** (``sltd reproduce --env hiv1`` / ``hiv2``, :mod:`agents.experiments.tasks`):
  batch data on the env's 100-cell grid (``observation="grid"``) and tabular SLTD, every
  method fitted per seed, grid points ranked on the MLE model (:func:`mle_model`, 1000
  rollouts).

Both share the pipeline (:mod:`agents.experiments.study`) and the ranking
(:mod:`agents.experiments.ranking`). The continuous protocol (paper, Section "Real-world:
HIV Data" and Appendix "Value and Deferral Frequency Evaluation"):

1. **Batch data**: ``n_episodes`` patients (default :data:`DEFAULT_BATCH` = 100, declared
   in the CHANGELOG before any 0.2.0 run) with continuous (Box) observations, collected with
   the env's declared logging policy ``env.unwrapped.logging_policy`` (π_b; with the paper's
   roles the clinical records of :class:`sltd_envs.hiv.policies.SwitchOnFailure`: the
   target's regimen until virologic failure, the expert's after). 0.1.0 defaulted to 20
   patients, a size chosen after seeing in which regime the K = 1 ablation looked worse:
   a choice made on outcomes, so it is retired; pass ``n_episodes`` to study other sizes
   (the declared sensitivity grid of ``sltd reproduce --sensitivity`` does so for the grid
   protocol).
2. **Fits**: :class:`agents.sltd.ContinuousSLTD` (Normal-Gamma dynamics per cell, mapped
   onto the env's 100-cell grid; Appendix "Continuous State") for every variant, with
   K = ``n_samples`` and K = 1, on the paper's whole (c, tau) grid
   (:data:`~agents.experiments.registry.COSTS` × :data:`~agents.experiments.registry.THRESHOLDS`)
   from one set of posterior draws each.
3. **Screening** (``screen=``): ``"mc"`` ranks every grid point by a Monte-Carlo screen
   on the simulator (``n_screen`` episodes each, common random numbers,
   :func:`agents.evaluate_many`), or ``"mle"`` (the paper's protocol for real records)
   by its exact value under a tabular MLE model ``(P̂, R̂)`` over (visit, cell, action),
   counted from ``n_model`` separate rollouts through the native vector env under a
   behaviour policy that follows the target or the expert with probability 1/2 at every
   visit (:func:`agents.experiments.ranking.mle_model`; start distribution = the
   empirical visit-0 cells). Ties go to the lower deferral frequency.
4. **Report**: the chosen point of each method is evaluated by Monte-Carlo in the env
   (``n_eval`` = 1000 episodes, through the vector env, grid observations: the same MDP
   as the Box env seen through the discretizer): value ± 2 s.e. and deferral frequency,
   beside the paper's numbers (:data:`agents.experiments.paper.PAPER`), with the
   ranking's score ("MLE" or "screen"). Target and expert are the never- and
   always-deferring rules. Our reward scale differs from the paper's, so compare
   orderings, not values.

Roles (``roles=``, passed to the env): ``"paper"`` (default) — Case I expert = the
guideline second line at every visit, Case II target = the subtype-C first line, expert =
the subtype-M first line, every patient subtype M — or ``"0.1.0"``, the roles, population
and expert-logged data of sltd 0.1.0 (see :mod:`sltd_envs.hiv.policies`). Figures in
this module and its tests that predate the paper's roles were measured under ``"0.1.0"``
and say so. :func:`premise` is the paired expert − target test of the roles themselves.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import gymnasium as gym
import numpy as np

from agents._rollout import rollout_blocks
from agents.data import collect
from agents.deferral import DeferralPolicy
from agents.evaluation import EvalResult, evaluate_many
from agents.experiments.ranking import Ranking, mle_model
from agents.experiments.registry import COSTS, THRESHOLDS, sltd_method
from agents.experiments.study import Reproduction, fit_methods, run_study
from agents.sltd import VARIANTS

if TYPE_CHECKING:
    from sltd_envs.hiv.cases import GridDiscretizer

ENV_IDS = {"I": "sltd/HIV-CaseI-v0", "II": "sltd/HIV-CaseII-v0"}
PAPER_KEYS = {"I": "hiv1", "II": "hiv2"}
DEFAULT_BATCH = 100  #: patients of batch data (declared; see the module docstring)
DEFAULT_SAMPLES = 50  #: K; the paper's 200 costs ~4x the time for the same ranking (documented choice)
DEFAULT_BOOTSTRAPS = 3


def reproduce_hiv(
    case: str = "I",
    *,
    n_episodes: int = DEFAULT_BATCH,
    n_samples: int = DEFAULT_SAMPLES,
    n_bootstraps: int = DEFAULT_BOOTSTRAPS,
    n_model: int = 3000,
    n_eval: int = 1000,
    costs: Iterable[float] = COSTS,
    thresholds: Iterable[float] = THRESHOLDS,
    variants: Iterable[str] = VARIANTS,
    ablations: bool = True,
    screen: str = "mle",
    n_screen: int = 200,
    seed: int = 0,
    roles: str = "paper",
    logging: str | None = None,
) -> Reproduction:
    """The continuous protocol: Box batch data, ContinuousSLTD on the grid, ranked, evaluated.

    Args:
        case: ``"I"`` or ``"II"``.
        n_episodes: Batch-data patients, collected with the expert.
        n_samples: K of the full versions; the ablations use K = 1.
        n_bootstraps: Bootstraps per fit.
        n_model: Rollouts for the MLE model (``screen="mle"``).
        n_eval: Monte-Carlo episodes of the reported evaluation (paper: 1000).
        costs, thresholds: The (c, tau) grid (paper: COSTS x THRESHOLDS).
        variants: SLTD variants to run.
        ablations: Also run the K = 1 ablations.
        screen: How grid points are ranked (step 3 of the module docstring): ``"mle"``
            or ``"mc"``, on a seed apart from the reported evaluation's. The MLE model is
            Markov over cells, so it cannot see the hidden Case II subtype; ``"mc"`` ranks
            on the simulator itself.
        n_screen: Episodes per grid point of the ``"mc"`` screen.
        seed: Seeds data, model, fits and evaluation through distinct children.
        roles: The env's role set, ``"paper"`` or ``"0.1.0"`` (module docstring).
        logging: The env's logging policy (``"clinical"``, ``"expert"``, ``"mixture"``);
            ``None`` takes the role set's default (``"clinical"`` for the paper's roles).
    """
    if case not in ENV_IDS:
        raise ValueError(f"unknown case {case!r}; expected one of {sorted(ENV_IDS)}")
    if screen not in ("mle", "mc"):
        raise ValueError(f"screen must be 'mle' or 'mc', got {screen!r}")
    data_seed, model_seed, fit_seed, eval_seed = (int(s) for s in np.random.SeedSequence(seed).generate_state(4))
    screen_seed = int(np.random.SeedSequence([seed, 1]).generate_state(1)[0])  # apart from the four above
    env = gym.make(ENV_IDS[case], roles=roles, logging=logging)
    u = env.unwrapped
    tar, exp = u.target_policy.tabular, u.expert_policy.tabular
    data = collect(env, u.logging_policy, n_episodes=n_episodes, seed=data_seed)
    model = mle_model(ENV_IDS[case], n_model, model_seed, observation="grid", roles=roles) if screen == "mle" else None
    sltd = [sltd_method(v, k1) for v in variants for k1 in ((False, True) if ablations else (False,))]
    budget = {"n_samples": n_samples, "n_bootstraps": n_bootstraps, "seed": fit_seed % 2**31}
    budget["discretizer"] = u.discretizer  # Box data: ContinuousSLTD on the env's grid
    fitted = fit_methods([*sltd, "target", "expert"], data, tar, exp, budget=budget, costs=costs, thresholds=thresholds)
    # Scored and evaluated on the grid env: the same MDP seen through the discretizer.
    grid_env = gym.make(ENV_IDS[case], observation="grid", roles=roles)
    ranking = Ranking(screen, model, n_screen, screen_seed, 1, n_eval, eval_seed)
    title = f"== {PAPER_KEYS[case]}: HIV Case {case} ({data.n_episodes} batch patients, ranked by {screen})"
    return run_study(grid_env, data, tar, exp, fitted, ranking, paper_key=PAPER_KEYS[case], title=title, model=model)


def _mean_se2(x: np.ndarray) -> tuple[float, float]:
    return float(x.mean()), float(2.0 * x.std(ddof=1) / np.sqrt(len(x)))


@dataclass
class SubtypeDiagnostic:
    """Monte-Carlo returns of one deferral rule in Case II, split by the hidden subtype."""

    name: str
    returns: np.ndarray = field(repr=False)
    subtype: np.ndarray = field(repr=False)
    defer_frequency: float

    def value(self, subtype: int | None = None) -> tuple[float, float]:
        """(mean return, two standard errors) over one subtype's patients, or all of them.

        Raises:
            ValueError: if fewer than two patients have that subtype (no standard error).
        """
        x = self.returns if subtype is None else self.returns[self.subtype == subtype]
        if len(x) < 2:
            raise ValueError(f"{len(x)} patients of subtype {subtype} in {self.name!r}: need at least 2")
        return _mean_se2(x)


def case2_rules(horizon: int, discretizer: GridDiscretizer) -> dict[str, np.ndarray]:
    """Deferral tables (T, S) diagnosed in Case II: target, expert and two simple rules.

    "failing" defers in cells with viral load ≥ 1000 copies/mL at every visit; "failing
    after visit 0" leaves the untreated visit 0 (every patient is viremic there) to the target.
    """
    failing = np.tile(discretizer.failing(), (horizon, 1)).astype(float)
    after0 = failing.copy()
    after0[0] = 0.0
    return {
        "target": np.zeros_like(failing),
        "expert": np.ones_like(failing),
        "failing": failing,
        "failing after visit 0": after0,
    }


def case2_diagnostics(n_episodes: int = 1000, seed: int = 0, roles: str = "paper") -> dict[str, SubtypeDiagnostic]:
    """Per-subtype values of :func:`case2_rules` in ``sltd/HIV-CaseII-v0`` (grid observations).

    One batched rollout per rule through the native vector env, the same patients
    (``seed``) and action draws for every rule; the subtype is read from
    ``info["subtype"]``. Under ``roles="0.1.0"`` (the B/C mix) the 0.1.0 design of Case
    II was chosen from these numbers, before any SLTD fit; under the paper's roles every
    patient is subtype M (= B), so only the overall and subtype-0 values exist.
    """
    envs = gym.make_vec(
        ENV_IDS["II"], num_envs=n_episodes, vectorization_mode="vector_entry_point", observation="grid", roles=roles
    )
    u = envs.unwrapped
    out = {}
    for name, defer in case2_rules(u.target_policy.table.shape[0], u.discretizer).items():
        rng = np.random.default_rng(np.random.SeedSequence(seed).spawn(1)[0])
        rule = DeferralPolicy(defer, threshold=0.5)
        roll = rollout_blocks(envs, u.target_policy, u.expert_policy, [rule], n_episodes, n_episodes, seed, None, rng)
        subtype = roll.reset_info["subtype"].copy()
        out[name] = SubtypeDiagnostic(name, roll.returns, subtype, int(roll.deferred[0]) / int(roll.steps[0]))
    envs.close()
    return out


@dataclass
class Premise:
    """The paired premise test of a case: the expert alone against the target alone.

    Attributes:
        case: ``"I"`` or ``"II"``.
        target, expert: Monte-Carlo results of "never defer" and "always defer".
        difference: Mean of expert − target over the common episodes.
        se2: Two standard errors of that paired difference.
    """

    case: str
    target: EvalResult
    expert: EvalResult
    difference: float
    se2: float

    @property
    def holds(self) -> bool:
        """The premise: expert > target by more than two standard errors of the paired difference."""
        return self.difference > self.se2

    def __str__(self) -> str:
        verdict = "holds" if self.holds else "does NOT hold"
        return (
            f"HIV Case {self.case}, {self.target.n_episodes} paired episodes: target "
            f"{self.target.value_mean:.3f} ± {self.target.value_se2:.3f}, expert "
            f"{self.expert.value_mean:.3f} ± {self.expert.value_se2:.3f}; expert − target "
            f"{self.difference:+.3f} ± {self.se2:.3f} (paired 2 s.e.): the premise {verdict}"
        )


def premise(case: str, n_episodes: int = 1000, seed: int = 0, roles: str = "paper") -> Premise:
    """The premise of a case (the paper: expert 14.12 > target 5.84 in Case I, 5.63 > 3.29 in II).

    "Never defer" and "always defer" are rolled out on common random numbers
    (:func:`agents.evaluate_many`: the same patients, the same action uniforms) in the grid
    env, and the per-episode differences give the paired standard error.

    Args:
        case: ``"I"`` or ``"II"``.
        n_episodes: Paired episodes, in [2, 1000] (one batch of the vector env).
        seed: Seed of the patients and the action draws.
        roles: ``"paper"`` or ``"0.1.0"``.

    Raises:
        ValueError: for an unknown case, or ``n_episodes`` outside [2, 1000].
    """
    if case not in ENV_IDS:
        raise ValueError(f"unknown case {case!r}; expected one of {sorted(ENV_IDS)}")
    if isinstance(n_episodes, bool) or not isinstance(n_episodes, int | np.integer) or not 2 <= n_episodes <= 1000:
        raise ValueError(f"n_episodes must be an integer in [2, 1000] (one paired batch), got {n_episodes!r}")
    env = gym.make(ENV_IDS[case], observation="grid", roles=roles)
    u = env.unwrapped
    T, S = u.target_policy.table.shape[:2]
    rules = [DeferralPolicy.never(T, S), DeferralPolicy.always(T, S)]
    tar, exp = evaluate_many(env, u.target_policy, u.expert_policy, rules, n_episodes=int(n_episodes), seed=seed)
    diff, se2 = paired_difference(exp, tar)
    return Premise(case, tar, exp, diff, se2)


def paired_difference(a: EvalResult, b: EvalResult) -> tuple[float, float]:
    """(mean of a − b over common episodes, two s.e. of it) for two Monte-Carlo results.

    The report evaluates every method on the same patients (one evaluation seed), so the
    per-episode differences are paired; their standard error is the sharper one. The
    reproduction's claims use the unpaired :func:`numpy.hypot` of the two s.e. (conservative).
    """
    return _mean_se2(np.asarray(a.returns, dtype=np.float64) - np.asarray(b.returns, dtype=np.float64))


def ablation_gap(rep: Reproduction, variant: str = "full") -> tuple[float, float]:
    """(value of SLTD − value of its K=1 ablation, two s.e. of that difference), Monte-Carlo."""
    full, k1 = rep.results[sltd_method(variant)].mc, rep.results[sltd_method(variant, k1=True)].mc
    return full.value_mean - k1.value_mean, float(np.hypot(full.value_se2, k1.value_se2))


__all__ = [
    "ENV_IDS",
    "Premise",
    "SubtypeDiagnostic",
    "ablation_gap",
    "case2_diagnostics",
    "case2_rules",
    "mle_model",
    "paired_difference",
    "premise",
    "reproduce_hiv",
]
