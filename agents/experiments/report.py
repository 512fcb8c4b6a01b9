"""One result type and one table: the paper's Table "value_results", per env."""

from __future__ import annotations

from collections import Counter, defaultdict
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

from agents.deferral import DeferralPolicy
from agents.evaluation import EvalResult
from agents.experiments.paper import PAPER
from agents.experiments.registry import ENVS, METHODS

#: Column heading of a ranking's score in the table.
SCORE_LABELS = {"exact": "exact", "mle": "MLE", "mc": "screen"}


@dataclass
class MethodResult:
    """One method's chosen grid point: its ranking score and its Monte-Carlo evaluation.

    Attributes:
        method: Display name (``"SLTD (K=1)"``, ``"Mozannar"``, ``"target"``, ...).
        params: The chosen grid point, spelled ``c``, ``tau``, ``alpha``.
        mc: The reported Monte-Carlo evaluation (pooled over seeds in a sweep summary).
        score: The value the ranking chose it by (``how``: exact, MLE model or screen).
        how: The ranking (:data:`agents.experiments.ranking.HOW`).
        policy: The chosen policy (``None`` in a sweep summary).
        n_seeds: Seeds behind the numbers.
        identifiable: Share of the composed policy's visits in cells where the batch data
            identify the target's behaviour (mean over seeds; ``None`` where not measured).
    """

    method: str
    params: dict[str, float]
    mc: EvalResult
    score: EvalResult | None = None
    how: str = "exact"
    policy: DeferralPolicy | None = None
    n_seeds: int = 1
    identifiable: float | None = None

    @property
    def exact(self) -> EvalResult | None:
        """The exact value under the true model, where the ranking used it."""
        return self.score if self.how == "exact" else None


def summarize(rows: list[dict[str, Any]], stage: str = "final") -> dict[str, dict[str, MethodResult]]:
    """Per env and method: the mean over seeds of each seed's best grid point.

    With ``stage="paper"``, the same for the rows at the paper's own best parameters.

    Returns:
        ``{env: {method: MethodResult}}``; the two standard errors pool the seeds'
        (``sqrt(sum se2_i^2) / n``), ``score`` is the mean exact value (where there is
        one), and ``params`` the most frequent best grid point.
    """
    finals: dict[tuple[str, str], list[dict[str, Any]]] = defaultdict(list)
    for r in rows:
        if r["stage"] == stage:
            finals[(r["env"], r["method"])].append(r)
    out: dict[str, dict[str, MethodResult]] = defaultdict(dict)
    for (env, method), rs in finals.items():
        se2 = np.array([r["value_se2"] for r in rs])
        exact = [r["exact"]["value"] for r in rs if r.get("exact")]
        params = Counter(tuple(sorted(r["params"].items())) for r in rs).most_common(1)[0][0]
        mc = EvalResult(
            float(np.mean([r["value_mean"] for r in rs])),
            float(np.sqrt(np.sum(se2**2)) / len(rs)),
            float(np.mean([r["defer_frequency"] for r in rs])),
        )
        score = EvalResult(float(np.mean(exact)), 0.0, float("nan")) if exact else None
        shares = [r["identifiable"] for r in rs if r.get("identifiable") is not None]
        share = float(np.mean(shares)) if shares else None
        out[env][method] = MethodResult(method, dict(params), mc, score, n_seeds=len(rs), identifiable=share)
    return dict(out)


def screening_of(rows: list[dict[str, Any]], env: str) -> str:
    """How the grids of ``env``'s rows were ranked (their configurations' ``screen``).

    Raises:
        ValueError: if the rows of ``env`` were ranked in several ways, or there are none.
    """
    hows = {r["config"]["screen"] for r in rows if r["env"] == env and r["stage"] == "final"}
    if len(hows) != 1:
        raise ValueError(f"the results of {env} were ranked {sorted(hows) or 'in no way (no rows)'}, not one way")
    return hows.pop()


def format_table(
    results: dict[str, MethodResult] | Iterable[MethodResult],
    paper_key: str,
    *,
    title: str | None = None,
    how: str = "exact",
) -> str:
    """One env's table, methods in the paper's order, with the paper's numbers beside ours.

    Args:
        results: One :class:`MethodResult` per method.
        paper_key: The env's key in :data:`agents.experiments.paper.PAPER`.
        title: First line (default ``"== paper_key"``).
        how: The ranking, which names the score column.

    An env outside sltd (a Gymnasium id, not a short name of ``ENVS``) has no paper to
    compare with, so its table has no paper columns.
    """
    rows = results if isinstance(results, dict) else {r.method: r for r in results}
    paper = PAPER.get(paper_key, {})
    with_paper = paper_key in ENVS or paper_key in PAPER
    paper_head = f"   {'paper':>16}{'defer':>7}" if with_paper else ""
    head = (
        f"{'method':<30}{'value ± 2 s.e.':>19}{SCORE_LABELS[how]:>9}{'defer':>8}{'ident.':>8}{paper_head}"
        "  seeds  best params"
    )
    lines = [title or f"== {paper_key}", head, "-" * len(head)]
    for name in [m for m in METHODS if m in rows] + [m for m in rows if m not in METHODS]:
        r = rows[name]
        pv = paper.get(name)
        paper_s = f"{pv[0]:.3f} ± {pv[1]:.3f}" if pv else "—"
        pdef = f"{pv[2]:.3f}" if pv and pv[2] is not None else "N/A"
        ours_def = "N/A" if name in ("target", "expert") else f"{r.mc.defer_frequency:.3f}"
        score = f"{r.score.value_mean:.3f}" if r.score is not None else "—"
        params = ", ".join(f"{k}={v:g}" for k, v in r.params.items()) or "—"
        ident = "—" if r.identifiable is None else f"{r.identifiable:.2f}"
        paper_cells = f"   {paper_s:>16}{pdef:>7}" if with_paper else ""
        lines.append(
            f"{name:<30}{r.mc.value_mean:>9.3f} ± {r.mc.value_se2:<7.3f}{score:>9}{ours_def:>8}{ident:>8}"
            f"{paper_cells}  {r.n_seeds:>5}  {params}"
        )
    lines.append(
        "ident.: share of the composed policy's visits in cells where the batch data identify the target "
        "(95% of its probability logged). Mozannar = expert behaviour cloning + deferral (labels: the "
        "logged expert actions; its recommender acts); Madras: the expert-action log-loss; '(immediate reward)': "
        "0.1.0's literal variants"
    )
    return "\n".join(lines)
