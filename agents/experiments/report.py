"""Summaries of sweep results: the paper's Table "value_results", per env."""

from __future__ import annotations

from collections import Counter, defaultdict
from typing import Any

import numpy as np

from agents.experiments.paper import PAPER
from agents.experiments.runner import METHODS


def summarize(rows: list[dict[str, Any]]) -> dict[str, dict[str, dict[str, Any]]]:
    """Per env and method: the mean over seeds of each seed's best grid point.

    Returns:
        ``{env: {method: {"value", "se2", "defer", "exact", "params", "n_seeds"}}}``; the
        two standard errors pool the seeds' (``sqrt(sum se2_i^2) / n``), and ``params`` is
        the most frequent best grid point.
    """
    finals: dict[tuple[str, str], list[dict[str, Any]]] = defaultdict(list)
    for r in rows:
        if r["stage"] == "final":
            finals[(r["env"], r["method"])].append(r)
    out: dict[str, dict[str, dict[str, Any]]] = defaultdict(dict)
    for (env, method), rs in finals.items():
        se2 = np.array([r["value_se2"] for r in rs])
        exact = [r["exact"]["value"] for r in rs if r.get("exact")]
        params = Counter(tuple(sorted(r["params"].items())) for r in rs).most_common(1)[0][0]
        out[env][method] = {
            "value": float(np.mean([r["value_mean"] for r in rs])),
            "se2": float(np.sqrt(np.sum(se2**2)) / len(rs)),
            "defer": float(np.mean([r["defer_frequency"] for r in rs])),
            "exact": float(np.mean(exact)) if exact else None,
            "params": dict(params),
            "n_seeds": len(rs),
        }
    return dict(out)


def format_table(summary: dict[str, dict[str, Any]], env: str) -> str:
    """One env's table, methods in the paper's order, with the paper's numbers beside ours."""
    paper = PAPER.get(env, {})
    rows = summary.get(env, {})
    head = (
        f"{'method':<24}{'value ± 2 s.e.':>19}{'exact':>9}{'defer':>8}   {'paper':>16}{'defer':>7}  seeds  best params"
    )
    lines = [f"== {env}", head, "-" * len(head)]
    for name in METHODS:
        if name not in rows:
            continue
        r = rows[name]
        pv = paper.get(name)
        paper_s = f"{pv[0]:.3f} ± {pv[1]:.3f}" if pv else "—"
        pdef = f"{pv[2]:.3f}" if pv and pv[2] is not None else "N/A"
        fixed = name in ("target", "expert")
        ours_def = "N/A" if fixed else f"{r['defer']:.3f}"
        exact = f"{r['exact']:.3f}" if r["exact"] is not None else "—"
        params = ", ".join(f"{k}={v:g}" for k, v in r["params"].items()) or "—"
        lines.append(
            f"{name:<24}{r['value']:>9.3f} ± {r['se2']:<7.3f}{exact:>9}{ours_def:>8}   {paper_s:>16}{pdef:>7}"
            f"  {r['n_seeds']:>5}  {params}"
        )
    return "\n".join(lines)
