"""The paper's qualitative claims, each checked with the paired figure behind it.

Every reported row of a sweep (``stage == "final"``) carries its per-episode returns on
the task's *reporting* episodes, and every method of one (env, seed) is evaluated on the
same reporting episodes (the same env seed; common random numbers). A claim "A beats B"
is therefore judged on the paired per-episode differences ``d_i = G_i(A) - G_i(B)``:

* **per-episode error**: for each seed, ``se_s = std(d) / sqrt(n)``; pooled over the seeds
  of the mean difference, ``se = sqrt(sum_s se_s^2) / n_seeds``. This is the error of the
  figure *for this batch of data*: it ignores the variation between batches.
* **across-seed error**: the standard error of the per-seed mean differences,
  ``std(mean_s) / sqrt(n_seeds)`` (two seeds or more). It includes the batch-to-batch
  variation (a new batch, a new fit), and is what the paper's "± 2 s.e." most likely is
  (see ``../shared/notes/fidelity.md`` §8).

A claim is **reproduced** when the mean difference exceeds two per-episode standard
errors in the claimed direction, **reversed** when it exceeds them in the other
direction, and **not significant** otherwise; both errors are printed side by side, so a
reader can apply the stricter one. The claims are those of the paper's results section,
for the envs where the paper makes them (:data:`CLAIMS`). "SLTD beats the expert" stands
only when SLTD also beats the data-free rule :class:`~agents.baselines.DisagreementDefer`
(defer iff the greedy actions differ) on the same episodes; otherwise it is marked so.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

#: The paper's envs (short names of :data:`agents.experiments.registry.ENVS`).
PAPER_ENVS = ("synthetic", "diabetes", "hiv1", "hiv2")
#: The data-free rule that a claim "SLTD beats the expert" must also beat.
DATA_FREE_RULE = "DisagreementDefer"


@dataclass(frozen=True)
class Claim:
    """One qualitative claim: ``better`` beats ``worse`` on ``envs``.

    Attributes:
        text: The claim as printed.
        better: The method claimed to score higher.
        worse: The method claimed to score lower.
        envs: The envs where the paper makes the claim.
        gate: A method that ``better`` must also beat for the claim to stand.
        note: Why the claim is scoped as it is.
    """

    text: str
    better: str
    worse: str
    envs: tuple[str, ...] = PAPER_ENVS
    gate: str | None = None
    note: str = ""


#: The paper's claims (results section and Table "value_results").
CLAIMS: tuple[Claim, ...] = (
    Claim("SLTD > expert", "SLTD", "expert", gate=DATA_FREE_RULE),
    Claim("expert > target", "expert", "target", note="the paper's premise"),
    Claim("SLTD > SLTD-stationary", "SLTD", "SLTD-stationary"),
    Claim(
        "SLTD > SLTD-one_step",
        "SLTD",
        "SLTD-one_step",
        envs=("synthetic", "synthetic_v1", "hiv1", "hiv2"),
        note="the paper calls one-step beneficial on Diabetes",
    ),
    Claim(
        "Madras is not pre-emptive (SLTD > Madras)",
        "SLTD",
        "Madras",
        envs=("synthetic", "synthetic_v1"),
        note="the paper defines the pre-emptive region on Synthetic only",
    ),
    Claim(
        "Mozannar is not pre-emptive (SLTD > Mozannar)",
        "SLTD",
        "Mozannar",
        envs=("synthetic", "synthetic_v1"),
        note="the paper defines the pre-emptive region on Synthetic only",
    ),
    Claim("Augmented-MDP < SLTD", "SLTD", "Augmented-MDP", envs=("synthetic", "synthetic_v1", "diabetes")),
    Claim(
        "SLTD (K=1) < SLTD (K=200)",
        "SLTD",
        "SLTD (K=1)",
        envs=("hiv1", "hiv2"),
        note="no significant difference elsewhere, in the paper",
    ),
)


@dataclass(frozen=True)
class PairedDifference:
    """The paired difference ``better - worse`` on common reporting episodes.

    Attributes:
        mean: Mean over seeds of the per-seed mean differences.
        se_episode: Per-episode standard error of ``mean`` (pooled over seeds).
        se_seed: Across-seed standard error (NaN with one seed).
        n_seeds: Seeds with both methods.
        n_episodes: Episodes per seed (the smallest, if they differ).
    """

    mean: float
    se_episode: float
    se_seed: float
    n_seeds: int
    n_episodes: int

    @property
    def verdict(self) -> str:
        """``"reproduced"``, ``"reversed"`` or ``"not significant"`` (2 per-episode s.e.)."""
        if self.mean > 2 * self.se_episode:
            return "reproduced"
        if self.mean < -2 * self.se_episode:
            return "reversed"
        return "not significant"


def reported_returns(
    rows: Iterable[dict[str, Any]], stage: str = "final"
) -> dict[tuple[str, str], dict[int, np.ndarray]]:
    """``{(env, method): {seed: per-episode returns}}`` of a sweep's reported rows."""
    out: dict[tuple[str, str], dict[int, np.ndarray]] = defaultdict(dict)
    for r in rows:
        if r.get("stage") == stage and "returns" in r:
            out[(r["env"], r["method"])][int(r["seed"])] = np.asarray(r["returns"], dtype=float)
    return dict(out)


def paired_difference(better: dict[int, np.ndarray], worse: dict[int, np.ndarray]) -> PairedDifference | None:
    """The paired difference over the seeds both methods have (None if none).

    Raises:
        ValueError: if one seed's two return vectors differ in length (not paired).
    """
    seeds = sorted(set(better) & set(worse))
    if not seeds:
        return None
    means, ses, ns = [], [], []
    for s in seeds:
        a, b = better[s], worse[s]
        if a.shape != b.shape:
            raise ValueError(f"seed {s}: {a.size} and {b.size} returns are not paired episodes")
        d = a - b
        means.append(d.mean())
        ses.append(d.std(ddof=1) / np.sqrt(d.size) if d.size > 1 else np.nan)
        ns.append(d.size)
    k = len(seeds)
    se_seed = float(np.std(means, ddof=1) / np.sqrt(k)) if k > 1 else float("nan")
    return PairedDifference(float(np.mean(means)), float(np.sqrt(np.sum(np.square(ses))) / k), se_seed, k, min(ns))


@dataclass(frozen=True)
class ClaimResult:
    """One claim on one env."""

    claim: Claim
    env: str
    diff: PairedDifference | None
    gate: PairedDifference | None = None

    @property
    def verdict(self) -> str:
        """The verdict, or why the comparison is missing or does not stand."""
        if self.diff is None:
            return "not run"
        v = self.diff.verdict
        if v == "reproduced" and self.claim.gate is not None:
            if self.gate is None:
                return f"unchecked: no {self.claim.gate} row"
            if self.gate.verdict != "reproduced":
                return f"does not stand: SLTD does not beat {self.claim.gate}"
        return v


def check_claims(
    rows: Iterable[dict[str, Any]], envs: Iterable[str], claims: Iterable[Claim] = CLAIMS, *, stage: str = "final"
) -> list[ClaimResult]:
    """Every claim on every env of ``envs`` where the paper makes it."""
    returns = reported_returns(rows, stage)
    out = []
    for env in envs:
        for claim in claims:
            if env not in claim.envs:
                continue
            diff = _diff(returns, env, claim.better, claim.worse)
            gate = _diff(returns, env, claim.better, claim.gate) if claim.gate else None
            out.append(ClaimResult(claim, env, diff, gate))
    return out


def _diff(returns: dict, env: str, better: str, worse: str) -> PairedDifference | None:
    if (env, better) not in returns or (env, worse) not in returns:
        return None
    return paired_difference(returns[(env, better)], returns[(env, worse)])


def format_claims(results: Iterable[ClaimResult], title: str = "== claims") -> str:
    """The claims table: paired difference with 2 s.e. per episode and across seeds, and the verdict."""
    head = f"{'env':<14}{'claim':<44}{'difference':>11}{'2 s.e. ep.':>12}{'2 s.e. seeds':>14}{'seeds':>7}  verdict"
    lines = [title, head, "-" * (len(head) + 12)]
    for r in results:
        d = r.diff
        if d is None:
            lines.append(f"{r.env:<14}{r.claim.text:<44}{'—':>11}{'—':>12}{'—':>14}{'—':>7}  {r.verdict}")
            continue
        seeds = "—" if np.isnan(d.se_seed) else f"{2 * d.se_seed:.3f}"
        lines.append(
            f"{r.env:<14}{r.claim.text:<44}{d.mean:>+11.3f}{2 * d.se_episode:>12.3f}{seeds:>14}{d.n_seeds:>7}"
            f"  {r.verdict}"
        )
    return "\n".join(lines)


def format_paired(rows: Iterable[dict[str, Any]], env: str, methods: Iterable[str] | None = None) -> str:
    """Every method's paired difference against the expert and the target on ``env``.

    Per row: ``method - expert`` and ``method - target`` on the common reporting episodes,
    each with two per-episode standard errors and two across-seed standard errors.
    """
    returns = reported_returns(rows)
    names = [m for (e, m) in returns if e == env] if methods is None else list(methods)
    head = f"{'method':<30}{'− expert':>10}{'2 s.e.':>8}{'seeds':>8}{'− target':>11}{'2 s.e.':>8}{'seeds':>8}"
    lines = [f"== {env}: paired differences on the reporting episodes (2 s.e. per episode | across seeds)", head]
    lines.append("-" * len(head))
    for m in names:
        if (env, m) not in returns or m in ("expert", "target"):
            continue
        cells = []
        for ref in ("expert", "target"):
            d = _diff(returns, env, m, ref)
            if d is None:
                cells.append(f"{'—':>10}{'—':>8}{'—':>8}")
                continue
            seed = "—" if np.isnan(d.se_seed) else f"{2 * d.se_seed:.3f}"
            cells.append(f"{d.mean:>+10.3f}{2 * d.se_episode:>8.3f}{seed:>8}")
        lines.append(f"{m:<30}{cells[0]} {cells[1]}")
    return "\n".join(lines)
