"""The data-size study of the uncertainty decomposition at SLTD's first deferral (Table "interpret_decomp").

The paper reads its Table "interpret_decomp" as "modeling uncertainty is a small share of
the total, so more data would not help much". That reading is only meaningful if the
epistemic share responds to the amount of data. This study checks it on one cell:

1. collect ``max(batch_sizes)`` expert episodes on the env with ``seed``; each smaller
   batch is the *first* ``n`` of them (nested batches, so the sizes differ in data only);
2. fit SLTD at the declared ``(cost, threshold)`` on the largest batch and roll its
   composed policy out to the first deferral (:func:`agents.uncertainty.first_deferral`,
   with ``seed``): that ``(t, s)`` is fixed for every batch size;
3. for every batch size, decompose the return from ``(t, s)`` exactly
   (:func:`agents.uncertainty.exact_decomposition`): K MDPs drawn from that batch's
   posterior, exact moments on each. The continuation policy is the largest batch's rule
   (``rule="largest"``, the default), so that only the posterior changes with the data;
   ``rule="own"`` fits SLTD on each batch and follows that batch's own rule instead.

Declared before any run (``../declare_F.md``): batch sizes :data:`BATCH_SIZES`, K =
:data:`N_MODELS` draws per decomposition, SLTD fitted with K = 200, B = 5 at the paper's
best Synthetic point (c = 0.01, tau = 0.2, Appendix "Hyperparameters and Settings"),
seed 0, and the decomposition's posterior that of the data itself (no bootstrap).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

import sltd_envs  # noqa: F401  (registers the envs)
from agents.data import collect
from agents.sltd import SLTD
from agents.uncertainty import (
    ExactDecomposition,
    continuation_policy,
    exact_decomposition,
    first_deferral,
    return_moments,
)
from sltd_envs.core.checks import check_int, check_seed

ENV_ID = "sltd/Synthetic-v0"
#: Expert episodes per batch, declared up front.
BATCH_SIZES = (30, 100, 300, 1000)
#: K, the MDPs drawn per decomposition.
N_MODELS = 200
#: The paper's best SLTD point on Synthetic (Appendix "Hyperparameters and Settings").
COST, THRESHOLD = 0.01, 0.2
RULES = ("largest", "own")


@dataclass(frozen=True)
class DataSizeStudy:
    """One decomposition per batch size, all at the same ``(t, s)``.

    Attributes:
        env_id: The env.
        t, state: The largest batch's first deferral.
        rows: ``{n_episodes: ExactDecomposition}``, in increasing size.
        params: The declared settings (for the table's header and the record).
        truth: ``(mean, variance)`` of the same return under the env's true model and the
            largest batch's rule, where the env has ``transition_model()`` (its rewards
            are expectations, so reward noise is left out: Synthetic's rewards have none);
            else ``None``. A reference for the aleatoric part, not part of the study.
    """

    env_id: str
    t: int
    state: int
    rows: dict[int, ExactDecomposition] = field(repr=False)
    params: dict[str, Any] = field(default_factory=dict)
    truth: tuple[float, float] | None = None

    def table(self) -> str:
        """The study as printed (:func:`format_decomposition_table`)."""
        return format_decomposition_table(self)

    def records(self) -> list[dict[str, float]]:
        """One plain dict per batch size: the parts, the share and their s.e. (JSON-ready)."""
        out = []
        for n, d in self.rows.items():
            se = d.standard_errors()
            out.append(
                {
                    "n_episodes": n,
                    "mean": d.mean,
                    "epistemic": d.epistemic,
                    "aleatoric": d.aleatoric,
                    "total": d.total,
                    "epistemic_fraction": d.epistemic_fraction,
                    **{f"{k}_se": v for k, v in se.items()},
                }
            )
        return out


def data_size_study(
    env_id: str = ENV_ID,
    batch_sizes: tuple[int, ...] = BATCH_SIZES,
    *,
    cost: float = COST,
    threshold: float = THRESHOLD,
    n_models: int = N_MODELS,
    n_samples: int = 200,
    n_bootstraps: int = 5,
    decomposition_bootstraps: int = 1,
    rule: str = "largest",
    condition: str = "mdp",
    seed: int = 0,
) -> DataSizeStudy:
    """Epistemic, aleatoric and total variance at one fixed deferral, for several batch sizes.

    Args:
        env_id: A tabular env with ``target_policy`` and ``expert_policy``.
        batch_sizes: Expert episodes per batch (distinct, each >= 2).
        cost, threshold: SLTD's (c, tau).
        n_models: K, the MDPs drawn per decomposition (>= 3).
        n_samples, n_bootstraps: SLTD's K and B for the fits that define the rule.
        decomposition_bootstraps: Bootstrap resamples the decomposition pools (1: the
            posterior of the batch itself; see :func:`agents.uncertainty.exact_decomposition`).
        rule: ``"largest"`` (every batch follows the largest batch's rule after ``t``) or
            ``"own"`` (each batch its own SLTD fit).
        condition: What the epistemic part conditions on: ``"mdp"`` (the whole sampled
            MDP) or ``"step"`` (the paper's deferral-step model only).
        seed: Seed of the data, the fits, the rollout and the draws.

    Returns:
        A :class:`DataSizeStudy`.

    Raises:
        ValueError: for an empty, repeated or too small batch size, an unknown ``rule``, or
            a largest-batch rule that never defers.
    """
    sizes = tuple(check_int(n, "batch size", minimum=2) for n in batch_sizes)
    if not sizes or len(set(sizes)) != len(sizes):
        raise ValueError(f"batch_sizes must be distinct and non-empty, got {batch_sizes}")
    if rule not in RULES:
        raise ValueError(f"rule must be one of {RULES}, got {rule!r}")
    seed = check_seed(seed)
    sizes = tuple(sorted(sizes))
    env = gym.make(env_id)
    tar, exp = env.unwrapped.target_policy, env.unwrapped.expert_policy
    data = collect(env, exp, n_episodes=sizes[-1], seed=seed)
    agent = SLTD(cost=cost, threshold=threshold, n_samples=n_samples, n_bootstraps=n_bootstraps, seed=seed)
    largest = agent.fit(data, tar, exp)
    t, s = first_deferral(env, tar, exp, largest, seed=seed)
    rows = {}
    for n in sizes:
        batch = data if n == sizes[-1] else data.select(np.arange(n))
        g = largest if rule == "largest" or n == sizes[-1] else agent.fit(batch, tar, exp)
        rows[n] = exact_decomposition(
            batch,
            tar,
            exp,
            g,
            start=(t, s),
            agent=agent,
            n_models=n_models,
            n_bootstraps=decomposition_bootstraps,
            condition=condition,
            seed=seed,
        )
    truth = None
    if hasattr(env.unwrapped, "transition_model"):
        P, R = env.unwrapped.transition_model()
        T, S, A = tar.table.shape
        P = np.broadcast_to(P, (T, *P.shape[-3:]))
        R = np.broadcast_to(R, (T, S, A))
        pol = continuation_policy(tar.table, exp.table, largest, t)
        m, v, _ = return_moments(P[None], R[None], np.zeros((1, T, S, A)), pol, t, s)
        truth = (float(m[0]), float(v[0]))
    params = {
        "cost": cost,
        "threshold": threshold,
        "n_models": n_models,
        "n_samples": n_samples,
        "n_bootstraps": n_bootstraps,
        "decomposition_bootstraps": decomposition_bootstraps,
        "rule": rule,
        "condition": condition,
        "seed": seed,
    }
    return DataSizeStudy(env_id=env_id, t=t, state=s, rows=rows, params=params, truth=truth)


def format_decomposition_table(study: DataSizeStudy) -> str:
    """The study as a table, one row per batch size: value (s.e. over the K draws).

    Every number is rounded to 3 decimals; ``epistemic + aleatoric = total`` holds exactly
    before rounding, so the printed parts add up to the printed total within 0.0015.
    """
    p = study.params
    largest = max(study.rows)
    title = (
        f"== uncertainty at SLTD's first deferral: {study.env_id}, t = {study.t}, s = {study.state}"
        f" (the {largest}-episode fit's; c = {p.get('cost', 'unknown')}, tau = {p.get('threshold', 'unknown')})"
    )
    first = next(iter(study.rows.values()))
    pooled = f", {first.n_bootstraps} bootstrap resamples pooled" if first.n_bootstraps > 1 else ""
    note = (
        f"   K = {first.n_models} sampled MDPs per row{pooled}, exact moments on each; (s.e.) over the K draws;"
        f" rule after t: {p.get('rule', '?')}; conditioned on: {first.condition}"
    )
    head = f"{'episodes':>8}{'mean return':>18}{'epistemic':>18}{'aleatoric':>20}{'total':>20}{'epistemic share':>20}"
    lines = [title, note, head, "-" * len(head)]
    for n, d in study.rows.items():
        se = d.standard_errors()
        cells = [
            f"{d.mean:.3f} ({se['mean']:.3f})",
            f"{d.epistemic:.3f} ({se['epistemic']:.3f})",
            f"{d.aleatoric:.3f} ({se['aleatoric']:.3f})",
            f"{d.total:.3f} ({se['total']:.3f})",
            f"{100 * d.epistemic_fraction:.2f}% ({100 * se['epistemic_fraction']:.2f})",
        ]
        lines.append(f"{n:>8}{cells[0]:>18}{cells[1]:>18}{cells[2]:>20}{cells[3]:>20}{cells[4]:>20}")
    if study.truth is not None:
        m, v = study.truth
        lines.append(f"   the true MDP (reference, not a row of the study): mean return {m:.3f}, variance {v:.3f}")
    return "\n".join(lines)
