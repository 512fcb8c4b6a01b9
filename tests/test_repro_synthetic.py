"""The paper's synthetic claims for SLTD, at the paper's protocol (K=200, 5 bootstraps, full grids)."""

from __future__ import annotations

import numpy as np
import pytest

from agents.experiments.synthetic import PAPER_SYNTHETIC
from sltd_envs.synthetic import model

RISKY = list(model.RISKY_STATES)


@pytest.fixture(scope="module")
def rep(synthetic_repro):
    return synthetic_repro


def test_sltd_defers_pre_emptively(rep):
    g = rep.maps["SLTD"]
    # Before the target can reach the trap (earliest at t = 3: 0 -> 1 -> 2 -> 6), SLTD
    # already defers in the risky states, where the reward is still +1.
    assert g[2:5, RISKY].min() >= 0.95
    best = rep.results["SLTD"]
    assert best.policy.decisions[2:5, RISKY].all()
    assert best.exact.first_deferral < 3.0


def test_deferral_probability_rises_over_the_window(rep):
    g = rep.maps["SLTD"][:, RISKY].mean(axis=1)
    assert g[9:13].mean() > g[5:9].mean()
    assert g[5] < g[12]


def test_one_step_defers_around_state_6_and_is_not_pre_emptive(rep):
    one = rep.maps["SLTD-one_step"]
    full = rep.maps["SLTD"]
    early_risky = one[2:5, RISKY].mean()
    assert one[1:, model.TRAP_STATE].mean() > early_risky  # its deferral signal sits on the trap
    assert early_risky < 0.7  # coin-flip noise, not a pre-emptive decision
    assert full[2:5, RISKY].mean() - early_risky > 0.25


def test_value_ordering(rep):
    r = rep.results
    assert r["SLTD"].exact.value_mean > r["expert"].exact.value_mean > r["target"].exact.value_mean
    # And in the Monte-Carlo evaluation, beyond the two standard errors of both.
    gap = r["SLTD"].mc.value_mean - r["expert"].mc.value_mean
    assert gap > np.hypot(r["SLTD"].mc.value_se2, r["expert"].mc.value_se2)
    assert r["expert"].mc.value_mean - r["target"].mc.value_mean > np.hypot(
        r["expert"].mc.value_se2, r["target"].mc.value_se2
    )


def test_sltd_beats_its_variants(rep):
    r = rep.results
    for variant in ("SLTD-stationary", "SLTD-one_step"):
        assert r["SLTD"].exact.value_mean > r[variant].exact.value_mean, variant


def test_table_lists_every_method_beside_the_paper(rep):
    table = rep.table()
    for name in (
        "SLTD",
        "SLTD (K=1)",
        "SLTD-stationary",
        "SLTD-stationary (K=1)",
        "SLTD-one_step",
        "SLTD-one_step (K=1)",
        "target",
        "expert",
    ):
        assert name in rep.results and name in table
        assert f"{PAPER_SYNTHETIC[name][0]:.3f}" in table
