"""Reproduction of the paper's Diabetes column (agents.experiments.diabetes).

The env is the registered ``sltd/DiabetesDrift-v0``: the original patient
(adolescent#001), on which the target was learned without drift, drifts into another
adolescent every day; the expert is the epsilon-greedy (0.05) policy learned on drifting
days. The fast test uses a reduced grid and budget; the full protocol is ``slow``.
"""

from __future__ import annotations

import numpy as np
import pytest

from agents.experiments.diabetes import reproduce_diabetes
from agents.experiments.paper import PAPER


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


def test_small_reproduction_runs_and_prints(small):
    assert small.dataset.n_episodes == 10  # the paper's batch size
    table = small.table()
    for name in ("SLTD", "target", "expert"):
        assert name in small.results
        assert name in table
    assert "36.931" in table  # the paper's SLTD value sits beside ours


def test_sltd_is_at_least_as_good_as_the_expert(small):
    """SLTD can always fall back on deferring everywhere, so its best grid point is not worse."""
    sltd, exp = small.results["SLTD"].mc, small.results["expert"].mc
    assert sltd.value_mean >= exp.value_mean - exp.value_se2


def test_drift_hurts_the_target_more_than_the_expert(small):
    """The paper's premise: on drifting days the expert is clearly better than the target.

    Both are evaluated on the same days (one evaluation seed: same patients, meals and
    sensor noise), so the comparison is paired: the day-by-day difference must exceed
    two of its standard errors, which is far tighter than comparing two unpaired
    intervals (day-to-day variation is shared by both policies).
    """
    tar, exp = small.results["target"].mc, small.results["expert"].mc
    diff = exp.returns - tar.returns
    assert diff.mean() - 2.0 * diff.std(ddof=1) / np.sqrt(len(diff)) > 0.0


@pytest.mark.slow
def test_full_protocol():
    rep = reproduce_diabetes(seed=0)
    assert set(PAPER["diabetes"]) <= set(rep.results)
    tar, exp = rep.results["target"].mc, rep.results["expert"].mc
    best = max(r.mc.value_mean for n, r in rep.results.items() if n.startswith("SLTD"))
    assert exp.value_mean > tar.value_mean
    assert best >= exp.value_mean
