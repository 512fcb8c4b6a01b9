"""Choose a fitted deferral policy from logged data alone, by off-policy evaluation.

:func:`select` ranks the policies of a fitted grid (what :meth:`agents.DeferralAgent.fit_grid`
returns, or several such dicts merged, e.g. over SLTD variants and priors) by an
:func:`agents.ope.estimate`, by default on the *lower* bound of its 95% interval. Ranking
on the point estimate invites the winner's curse: among many noisy estimates the largest
is biased upwards, most of all for the policies the data say least about (far from the
behaviour policy, low effective sample size). The lower bound charges each policy for its
uncertainty, so a policy is chosen only where the logged data vouch for it.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from agents.ope import METHODS, OPEResult, estimate_many

#: What :func:`select` can rank on: the interval's lower bound or the point estimate.
CRITERIA = ("low", "value")


@dataclass(frozen=True)
class Selection:
    """The ranked grid and the chosen policy.

    Attributes:
        ranking: ``(key, OPEResult)`` pairs, best first.
        best_key: The chosen grid key.
        policy: The chosen deferral policy.
        best: Its :class:`~agents.ope.OPEResult`.
        by: The OPE method.
        criterion: ``"low"`` (the interval's lower bound) or ``"value"`` (the point estimate).
        results: Every key's result, in the grid's order.
    """

    ranking: list[tuple[Any, OPEResult]]
    best_key: Any
    policy: Any
    best: OPEResult
    by: str
    criterion: str
    results: dict[Any, OPEResult] = field(repr=False)

    def __str__(self) -> str:
        return format_selection(self)


def select(
    grid_policies: Mapping[Any, Any],
    dataset: Any,
    target: Any,
    expert: Any,
    by: str = "dr",
    criterion: str = "low",
    *,
    behavior_policy: Any = None,
    seed: int = 0,
    n_boot: int = 2000,
    level: float = 0.95,
    folds: int = 2,
) -> Selection:
    """Rank a grid of deferral policies by off-policy evaluation on logged data.

    Every policy is evaluated on the same bootstrap resamples (one vectorized pass), so
    their intervals are paired; identical rules are evaluated once. Ties on the criterion
    go to the higher point estimate, then to the earlier key.

    Args:
        grid_policies: Grid key (e.g. the ``(cost, threshold)`` tuple of ``fit_grid``) to
            deferral policy.
        dataset: The logged :class:`agents.EpisodeDataset` (the data the grid was fitted
            on is the usual choice: OPE corrects for the behaviour policy, not for
            selection on the fitting data, which the lower bound only tempers).
        target, expert: The target and expert policies, in any form
            :func:`agents.ope.estimate` accepts.
        by: The OPE method (:data:`agents.ope.METHODS`).
        criterion: ``"low"`` (the default: the lower bound of the interval) or ``"value"``.
        behavior_policy, seed, n_boot, level, folds: As for :func:`agents.ope.estimate`.

    Returns:
        A :class:`Selection`.

    Raises:
        TypeError: if ``grid_policies`` is not a mapping.
        ValueError: for an empty grid, an unknown method or criterion, or what
            :func:`agents.ope.estimate` refuses.
    """
    if not isinstance(grid_policies, Mapping):
        raise TypeError(
            f"grid_policies must be a dict of grid key -> deferral policy, got {type(grid_policies).__name__}"
        )
    if not grid_policies:
        raise ValueError("grid_policies is empty: there is nothing to select from")
    if by not in METHODS:
        raise ValueError(f"by must be one of {METHODS}, got {by!r}")
    if criterion not in CRITERIA:
        raise ValueError(f"criterion must be one of {CRITERIA}, got {criterion!r}")
    keys = list(grid_policies)
    distinct: list[Any] = []
    index: dict[Any, int] = {}
    where: list[int] = []
    for key in keys:
        rule = grid_policies[key]
        ident = _identity(rule)
        if ident not in index:
            index[ident] = len(distinct)
            distinct.append(rule)
        where.append(index[ident])
    res = estimate_many(
        dataset, target, expert, distinct, method=by, behavior_policy=behavior_policy, seed=seed, n_boot=n_boot,
        level=level, folds=folds,
    )  # fmt: skip
    results = {key: res[j] for key, j in zip(keys, where, strict=True)}
    score = {key: (r.low if criterion == "low" else r.value) for key, r in results.items()}
    order = sorted(range(len(keys)), key=lambda i: (-score[keys[i]], -results[keys[i]].value, i))
    ranking = [(keys[i], results[keys[i]]) for i in order]
    best_key = ranking[0][0]
    return Selection(ranking, best_key, grid_policies[best_key], results[best_key], by, criterion, results)


def _identity(rule: Any) -> Any:
    """A key under which two rules evaluate identically (same decisions, mode and acting policy)."""
    dec = getattr(rule, "decisions", rule)
    if isinstance(dec, np.ndarray):
        acting = getattr(rule, "acting_policy", None)
        return (np.asarray(dec, dtype=np.float64).tobytes(), dec.shape, bool(getattr(rule, "permanent", False)),
                None if acting is None else id(acting))  # fmt: skip
    return ("object", id(rule))


def format_selection(sel: Selection, top: int | None = None) -> str:
    """A table of the ranking, best first; the chosen row is starred.

    Args:
        sel: What :func:`select` returned.
        top: Show only the first ``top`` rows (all when ``None``).
    """
    best = sel.best
    what = f"lower {100 * best.level:g}% bound" if sel.criterion == "low" else "point estimate"
    head = f"selected by {sel.by} on the {what} ({best.n_boot} resamples, {best.n_episodes} episodes)"
    rows = sel.ranking if top is None else sel.ranking[:top]
    names = [str(k) for k, _ in rows]
    width = max(len("policy"), *(len(n) for n in names))
    lines = [head, f"     {'policy':<{width}}  {'value':>9} {'low':>9} {'high':>9} {'ESS':>8} {'coverage':>8}"]
    for rank, ((key, r), name) in enumerate(zip(rows, names, strict=True), start=1):
        mark = "*" if key == sel.best_key and rank == 1 else " "
        lines.append(
            f"{mark}{rank:>3} {name:<{width}}  {r.value:>9.4g} {r.low:>9.4g} {r.high:>9.4g} {r.ess:>8.1f} "
            f"{r.coverage:>8.3f}"
        )
    return "\n".join(lines)
