"""How the numbers of :class:`~sltd_envs.synthetic.v1.model.SyntheticV1Params` were fixed.

From true-model criteria alone, before any learned method ran on ``sltd/Synthetic-v1``
(issue 12, item 4). Every parameter v1 shares with v0 keeps v0's value; the four numbers
new in v1 are scanned over :data:`GRID`, declared here before the scan:

* ``lure``: the unsafe action's immediate fall, as a fraction of the safe one's;
* ``harm`` (with ``window_harm``): P(unsafe action -> the deteriorating state 8), one of
  :data:`HARM_LEVELS` (outside the window, and the window's linear ramp);
* ``doom``: P(8 -> trap);
* ``expert_lapse``: P(expert takes a1 in state 5).

Criteria, all exact on the true model at c = 0 (:func:`criteria`):

1. full rule - one-step rule >= :data:`MIN_GAP` (0.5): delayed harm that one step of
   look-ahead cannot see;
2. full rule - ``DisagreementDefer`` >= :data:`MIN_GAP`: disagreeing with the expert is
   not the optimal rule;
3. expert - target >= :data:`MIN_PREMISE` (1.0): the paper's premise, with room for the
   Monte-Carlo premise tests;
4. in the risky states 2, 3, 4, at every step but the last, the one-step look-ahead
   ``E[r(s_{t+1})]`` *strictly* favours the target (the harm is invisible one step ahead
   by construction, and the myopic preference does not hinge on an exact tie). The first
   scan asked only that the one-step rule never defer there, which also admitted
   ``lure = 1``, an exact tie one step ahead; it was sharpened to a strict preference
   before any learned method ran, because any estimate breaks an exact tie at random, so
   a learned myopic method's deferrals there would be noise rather than myopia.

Selection: among the points meeting all four, the one whose smallest margin
``min(full - one_step, full - disagreement, expert - target)`` is largest (the first in
grid order on ties), so that the learned methods are judged on the clearest contrast the
design allows, without looking at how any of them does.

Run ``python -m sltd_envs.synthetic.v1.calibrate`` to print the scan and the choice.
"""

from __future__ import annotations

import itertools
from dataclasses import replace
from typing import Any

import numpy as np

from sltd_envs.synthetic.v1.model import (
    HORIZON,
    RISKY_STATES,
    SyntheticV1Params,
    exact_values,
    expert_table,
    one_step_values,
    target_table,
    transition_model,
)

MIN_GAP = 0.5
MIN_PREMISE = 1.0
#: (harm outside the window, (first, last) inside it).
HARM_LEVELS: tuple[tuple[float, tuple[float, float]], ...] = ((0.3, (0.2, 0.4)), (0.5, (0.3, 0.6)), (0.7, (0.4, 0.8)))
#: The declared scan.
GRID: dict[str, tuple[Any, ...]] = {
    "lure": (0.5, 1.0),
    "harm": HARM_LEVELS,
    "doom": (0.5, 0.8, 1.0),
    "expert_lapse": (0.6, 0.7, 0.8),
}


def grid_points() -> list[SyntheticV1Params]:
    """Every point of :data:`GRID`, in row-major order, v0's numbers elsewhere."""
    base = SyntheticV1Params()
    points = []
    for lure, (harm, window_harm), doom, lapse in itertools.product(*GRID.values()):
        points.append(replace(base, lure=lure, harm=harm, window_harm=window_harm, doom=doom, expert_lapse=lapse))
    return points


def criteria(params: SyntheticV1Params) -> dict[str, Any]:
    """The exact values of ``params`` and whether it meets the four criteria.

    Returns:
        :func:`~sltd_envs.synthetic.v1.model.exact_values` plus ``gap_one_step``,
        ``gap_disagreement``, ``premise``, ``one_step_blind`` (criterion 4), ``margin``
        (the smallest of the three differences) and ``ok``.
    """
    v: dict[str, Any] = dict(exact_values(params))
    v["gap_one_step"] = v["full"] - v["one_step"]
    v["gap_disagreement"] = v["full"] - v["disagreement"]
    v["premise"] = v["expert"] - v["target"]
    v_tar, v_exp = one_step_values(*transition_model(params), target_table(params), expert_table(params))
    risky = list(RISKY_STATES)
    v["one_step_blind"] = bool(np.all(v_tar[: HORIZON - 1, risky] > v_exp[: HORIZON - 1, risky]))
    v["margin"] = min(v["gap_one_step"], v["gap_disagreement"], v["premise"])
    v["ok"] = bool(
        v["gap_one_step"] >= MIN_GAP
        and v["gap_disagreement"] >= MIN_GAP
        and v["premise"] >= MIN_PREMISE
        and v["one_step_blind"]
    )
    return v


def search() -> tuple[SyntheticV1Params, list[tuple[SyntheticV1Params, dict[str, Any]]]]:
    """Scan :data:`GRID` and apply the selection rule.

    Returns:
        ``(chosen, rows)``: the selected params and ``(params, criteria)`` for every point.

    Raises:
        RuntimeError: if no point meets the criteria.
    """
    rows = [(p, criteria(p)) for p in grid_points()]
    passing = [(p, c) for p, c in rows if c["ok"]]
    if not passing:
        raise RuntimeError("no point of the declared grid meets the Synthetic-v1 criteria")
    best = int(np.argmax([c["margin"] for _, c in passing]))  # first maximum: grid order on ties
    return passing[best][0], rows


def report() -> str:
    """The scan, the chosen point and its exact values, as text."""
    chosen, rows = search()
    lines = ["lure harm doom lapse | target expert   full one_step disagree | margin ok"]
    for p, c in rows:
        lines.append(
            f"{p.lure:4.1f} {p.harm:4.1f} {p.doom:4.1f} {p.expert_lapse:5.1f} | {c['target']:6.3f} {c['expert']:6.3f} "
            f"{c['full']:6.3f} {c['one_step']:8.3f} {c['disagreement']:8.3f} | {c['margin']:6.3f} {c['ok']}"
        )
    c = criteria(chosen)
    lines.append(
        f"chosen: lure={chosen.lure}, harm={chosen.harm}, window_harm={chosen.window_harm}, "
        f"doom={chosen.doom}, expert_lapse={chosen.expert_lapse}"
    )
    lines += [f"  {key:13s} {c[key]:7.3f}  (defer {c[key + '_defer']:.3f})" for key in KEYS]
    lines.append(
        f"  full - one_step {c['gap_one_step']:.3f}, full - disagreement {c['gap_disagreement']:.3f}, "
        f"expert - target {c['premise']:.3f}"
    )
    lines.append(f"defaults are the chosen point: {chosen == SyntheticV1Params()}")
    return "\n".join(lines)


KEYS = ("target", "expert", "full", "one_step", "disagreement")

if __name__ == "__main__":
    print(report())  # noqa: T201  (the module's command line prints its report)
