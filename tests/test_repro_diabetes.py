"""Reproduction of the paper's Diabetes column (agents.experiments.diabetes).

The env is the registered ``sltd/DiabetesDrift-v0`` with ``reward="normalized_risk"`` (a
day scores 2·(26.5 − mean risk), the paper's scale; the target and expert are the pair
learned under it): the original patient (adolescent#001), on which the target was learned
without drift, drifts into another adolescent every day; the expert is the
epsilon-greedy (0.05) policy learned on drifting days. The fast tests use a reduced grid
and budget; the full protocol is ``slow``. Every claim compares policies on the same
evaluation days (one evaluation seed), so it is a paired difference that must exceed two
of its s.e.; claims that did not hold when measured are strict xfails whose reason gives
the measured figure.
"""

from __future__ import annotations

import functools

import pytest

from agents.experiments.diabetes import reproduce_diabetes
from agents.experiments.hiv import paired_difference
from agents.experiments.paper import PAPER
from tests.tables import assert_paper_columns, assert_row, params_text, parse_table


@pytest.fixture(scope="module")
def small():
    return reproduce_diabetes(
        n_samples=10,
        n_bootstraps=2,
        n_screen=50,
        n_finalists=1,
        n_eval=200,
        costs=(0.0, 0.1),
        thresholds=(0.0, 0.4),
        variants=("full",),
        ablations=False,
        baselines=False,
        seed=0,
    )


def _paired(res, a: str, b: str) -> tuple[float, float]:
    """(mean of a - b over the common evaluation days, two s.e. of it)."""
    return paired_difference(res[a].mc, res[b].mc)


def test_small_reproduction_prints_its_results(small):
    assert small.dataset.n_episodes == 10  # the paper's batch size
    rows = parse_table(small.table())
    assert set(rows) == set(small.results) == {"SLTD", "target", "expert"}
    assert_paper_columns(rows, "diabetes")
    for name, res in small.results.items():
        defer = None if name in ("target", "expert") else res.mc.defer_frequency
        assert_row(rows[name], res.mc.value_mean, res.mc.value_se2, defer, res.score.value_mean)
        assert rows[name].params == params_text(res.params)
        assert res.mc.n_episodes == 200
    # The screen column is the chosen point's screen, the best of the method's grid.
    screens = [p.score.value_mean for p in small.rows if p.method == "SLTD"]
    assert len(screens) == 4 and rows["SLTD"].score == round(max(screens), 3)


def test_sltd_beats_the_target_and_is_not_clearly_worse_than_the_expert(small):
    """SLTD can fall back on deferring everywhere; measured SLTD - target +2.874 +- 0.788, - expert 0 +- 0.

    (The chosen point, c = 0 and tau = 0, defers at every step, so it is the expert on the
    same days: a difference of exactly 0, which is not clearly worse.)
    """
    diff, se2 = _paired(small.results, "SLTD", "target")
    assert diff > se2, (diff, se2)
    diff, se2 = _paired(small.results, "SLTD", "expert")
    assert diff >= -se2, (diff, se2)  # not clearly worse on the same days


@pytest.mark.xfail(
    strict=True,
    reason="measured (reduced budget, seed 0, normalized_risk): SLTD - expert 0 +- 0 (paired, 200 days): "
    "SLTD (c=0, tau=0) defers at every step, so it is the expert",
)
def test_sltd_clearly_beats_the_expert_small(small):
    diff, se2 = _paired(small.results, "SLTD", "expert")
    assert diff > se2


def test_drift_hurts_the_target_more_than_the_expert(small):
    """The paper's premise: on drifting days the expert is clearly better than the target.

    Both are evaluated on the same days (one evaluation seed: same patients, meals and
    sensor noise), so the comparison is paired: the day-by-day difference must exceed
    two of its standard errors, which is far tighter than comparing two unpaired
    intervals (day-to-day variation is shared by both policies). Measured +2.874 +- 0.788
    (200 days; the declared 1000-day premise test is in tests/test_glucose_reward.py).
    """
    diff, se2 = _paired(small.results, "expert", "target")
    assert diff > se2, (diff, se2)


@functools.cache
def full():
    """The full protocol (the paper's grids, K=200, 5 bootstraps, 1000 days), once."""
    return reproduce_diabetes(seed=0)


@pytest.mark.slow
def test_full_protocol():
    # Measured (seed 0, normalized_risk, paired over 1000 days): expert - target +2.648 +- 0.378;
    # against the target every SLTD variant +1.248 (SLTD-one_step K=1) to +2.972 (SLTD), each > 2 s.e.
    rep = full()
    assert set(PAPER["diabetes"]) <= set(rep.results)
    diff, se2 = _paired(rep.results, "expert", "target")
    assert diff > se2, (diff, se2)
    for name in rep.results:
        if name.startswith("SLTD"):
            diff, se2 = _paired(rep.results, name, "target")
            assert diff > se2, (name, diff, se2)


@pytest.mark.slow
def test_full_protocol_sltd_clearly_beats_the_expert():
    """Measured (full protocol, seed 0, normalized_risk, paired over 1000 days): SLTD - expert +0.323 +- 0.185.

    SLTD (c = 10, tau = 0) defers at 63% of the steps. Under risk_diff (0.1.0's table) this
    claim did not hold (-0.226 +- 0.726). The data-free DisagreementDefer rule is not in
    this table; the claim against it is the study's (issue 12, item 7).
    """
    diff, se2 = _paired(full().results, "SLTD", "expert")
    assert diff > se2, (diff, se2)
