"""The paper's synthetic claims for the baselines: SLTD beats every one, and the myopic ones are not pre-emptive."""

from __future__ import annotations

import numpy as np
import pytest

from agents import exact_value
from agents.experiments.synthetic import PAPER_SYNTHETIC, reproduce_synthetic
from sltd_envs.synthetic import model

RISKY = list(model.RISKY_STATES)
BASELINES = ("Augmented-MDP", "Mozannar", "Madras")
MYOPIC = ("Mozannar", "Madras")


@pytest.fixture(scope="module")
def rep(synthetic_repro):
    # The paper's protocol (K=200, 5 bootstraps, full c / tau / alpha grids), shared with test_repro_synthetic.
    return synthetic_repro


def _check_sltd_beats_baselines(rep):
    # Ranked by exact values, as the sweep selects them (no Monte-Carlo noise).
    r = rep.results
    for name in BASELINES:
        assert r["SLTD"].exact.value_mean > r[name].exact.value_mean, name


def test_sltd_best_beats_every_baseline_best(rep):
    _check_sltd_beats_baselines(rep)
    # The runner-up baseline is also beaten in the Monte-Carlo evaluation, beyond the noise.
    r = rep.results
    runner_up = max(BASELINES, key=lambda n: r[n].exact.value_mean)
    gap = r["SLTD"].mc.value_mean - r[runner_up].mc.value_mean
    assert gap > np.hypot(r["SLTD"].mc.value_se2, r[runner_up].mc.value_se2)


def test_every_baseline_grid_point_was_swept(rep):
    counts = {name: sum(row.method == name for row in rep.rows) for name in BASELINES}
    assert counts == {"Augmented-MDP": 11, "Mozannar": 11 * 7, "Madras": 11}
    for row in rep.rows:
        if row.method in BASELINES:
            assert row.policy.params["cost"] == row.params["c"]
            if row.method == "Mozannar":
                assert row.policy.params["alpha"] == row.params["alpha"]


def test_myopic_baselines_do_not_defer_pre_emptively(rep):
    for row in rep.rows:
        if row.method in MYOPIC:
            # States 2, 3, 4 pay +1 now; the harm of the target's action shows up later.
            assert not row.policy.decisions[:5, RISKY].any(), (row.method, row.params)


def test_augmented_mdp_hands_over_for_good(rep):
    # The expert-aware row (issue 12: the default "Augmented-MDP" no longer knows the expert and
    # hands over only in the trap, where a per-step rule would hand back into it).
    best = rep.results["Aug-MDP (expert known)"]
    assert best.policy.permanent
    # Never handing back makes it pay for the expert's carelessness after the risky states,
    # which a per-step rule avoids: the same cells as a per-step rule are worth more.
    P, R = model.transition_model()
    per_step = exact_value(P, R, model.target_table(), model.expert_table(), best.policy, permanent=False)
    assert per_step.value_mean > best.exact.value_mean
    assert best.mc.defer_frequency == pytest.approx(best.exact.defer_frequency, abs=0.03)


def test_table_lists_every_baseline_beside_the_paper(rep):
    table = rep.table()
    for name in BASELINES:
        assert name in rep.results and name in table
        assert f"{PAPER_SYNTHETIC[name][0]:.3f}" in table
    assert "alpha=" in table


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, 2, 3, 4])
def test_sltd_beats_every_baseline_on_other_seeds(seed):
    # The paper averages 5 seeds; each seed's data set, fits and evaluations differ.
    rep = reproduce_synthetic(seed=seed)
    _check_sltd_beats_baselines(rep)
    for row in rep.rows:
        if row.method in MYOPIC:
            assert not row.policy.decisions[:5, RISKY].any()
