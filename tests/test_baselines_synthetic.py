"""The paper's synthetic claims for the baselines, and where the faithful Mozannar reverses one.

SLTD beats the Augmented-MDP, Madras (as the paper ran it, on the expert's actions) and
0.1.0's literal immediate-reward variants. The faithful Mozannar (expert behaviour cloning
+ deferral) does *not* lose to SLTD on Synthetic-v0: its recommender is the greedy clone
of the expert, and on this env the expert's harm is its randomness (an ε-soft a0 whose
stray a1 leads into the trap), which a greedy clone removes. That is measured and pinned
below rather than hidden. The old check that the myopic baselines never defer in the
risky states before t = 5 passed trivially (0.1.0's immediate-reward labels have no
signal on r(s) rewards) and is gone; item 4's Synthetic-v1 tests replace it.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from agents import collect, exact_value
from agents.experiments.registry import fit_method_grid, make_agent
from agents.experiments.synthetic import PAPER_SYNTHETIC, reproduce_synthetic
from sltd_envs.synthetic import model

BASELINES = ("Augmented-MDP", "Mozannar", "Madras")
#: The baselines SLTD beats on Synthetic-v0 (the faithful Mozannar is the exception, see above).
BEATEN = ("Augmented-MDP", "Madras")
#: Registered, opt-in rows checked beside the reproduction.
OPT_IN_ROWS = ("expert clone (greedy)", "Mozannar (immediate reward)", "Madras (immediate reward)")


@pytest.fixture(scope="module")
def rep(synthetic_repro):
    # The paper's protocol (K=200, 5 bootstraps, full c / tau / alpha grids), shared with test_repro_synthetic.
    return synthetic_repro


@pytest.fixture(scope="module")
def extra():
    """The opt-in rows on the reproduction's data (1000 expert episodes, seed 0): best exact value and policy."""
    env = gym.make("sltd/Synthetic-v0")
    u = env.unwrapped
    tar, exp = u.target_policy, u.expert_policy
    data = collect(env, exp, n_episodes=1000, seed=0)  # the reproduction's batch
    P, R = model.transition_model()
    out = {}
    for name in OPT_IN_ROWS:
        fits = fit_method_grid(make_agent(name), data, tar, exp)
        scored = [(exact_value(P, R, tar, exp, g), g) for _, g in fits]
        out[name] = max(scored, key=lambda x: (x[0].value_mean, -x[0].defer_frequency))
    return out


def _check_sltd_beats_baselines(rep):
    # Ranked by exact values, as the sweep selects them (no Monte-Carlo noise).
    r = rep.results
    for name in BEATEN:
        assert r["SLTD"].exact.value_mean > r[name].exact.value_mean, name


def test_sltd_best_beats_every_baseline_best_but_the_expert_clone(rep):
    _check_sltd_beats_baselines(rep)
    # The runner-up baseline is also beaten in the Monte-Carlo evaluation, beyond the noise.
    r = rep.results
    runner_up = max(BEATEN, key=lambda n: r[n].exact.value_mean)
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


def test_the_faithful_mozannar_is_the_greedy_expert_clone_and_beats_sltd(rep, extra):
    r = rep.results
    moz, (clone, _) = r["Mozannar"], extra["expert clone (greedy)"]
    # Its best grid point recommends like the clone and (almost) never defers ...
    assert moz.exact.defer_frequency < 0.01
    assert moz.exact.value_mean == pytest.approx(clone.value_mean, abs=0.05)
    # ... and that beats SLTD, the expert and the target on this env, by far more than the noise.
    for name in ("SLTD", "expert", "target"):
        assert moz.exact.value_mean > r[name].exact.value_mean + 2.0, name
    gap = moz.mc.value_mean - r["SLTD"].mc.value_mean
    assert gap > 2 * np.hypot(moz.mc.value_se2, r["SLTD"].mc.value_se2)
    # Monte-Carlo honours the recommender: it agrees with the exact value.
    assert abs(moz.mc.value_mean - moz.exact.value_mean) < 2 * moz.mc.value_se2


def test_the_literal_myopic_variants_have_no_signal_on_state_rewards(rep, extra, synthetic_batch):
    # 0.1.0's immediate-reward labels on r(s) rewards: every action has the same cost, so no
    # grid point with c > 0 defers, and the best is the target's value; SLTD beats them.
    _, tar, exp, data = synthetic_batch
    target = rep.results["target"].exact.value_mean
    for name in ("Mozannar (immediate reward)", "Madras (immediate reward)"):
        best, _ = extra[name]
        assert best.value_mean == pytest.approx(target, abs=1e-12) and best.defer_frequency == 0.0
        assert rep.results["SLTD"].exact.value_mean > best.value_mean + 5.0
        for params, g in fit_method_grid(make_agent(name), data, tar, exp):
            assert params["c"] == 0 or not g.decisions.any(), (name, params)


def test_augmented_mdp_hands_over_for_good(rep):
    # The expert-aware row (issue 12: the default "Augmented-MDP" no longer knows the expert and
    # hands over only in the trap, where a per-step rule would hand back into it).
    best = rep.results["Augmented-MDP (expert known)"]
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
