"""The paper's synthetic claims for SLTD, at the paper's protocol (K=200, 5 bootstraps, full grids)."""

from __future__ import annotations

import gymnasium as gym
import pytest

from agents import evaluate, exact_value
from agents.experiments.hiv import paired_difference
from agents.experiments.synthetic import PAPER_SYNTHETIC
from sltd_envs.synthetic import model
from tests.tables import assert_paper_columns, assert_row, params_text, parse_table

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
    # Synthetic-v0 declares reward_inputs="state": each sampled MDP gives both actions the same
    # immediate reward, so the one-step comparison never favours the expert (issue 12, item 3;
    # 0.1.0's signal on the trap came from the per-action reward prior).
    assert one.max() == 0.0
    assert full[2:5, RISKY].mean() - early_risky > 0.25


def test_value_ordering(rep):
    r = rep.results
    assert r["SLTD"].exact.value_mean > r["expert"].exact.value_mean > r["target"].exact.value_mean
    # And in the Monte-Carlo evaluation (every method on the same evaluation seed), each paired
    # difference beyond two of its s.e.
    for a, b in (("SLTD", "expert"), ("expert", "target")):
        diff, se2 = paired_difference(r[a].mc, r[b].mc)
        assert diff > se2, (a, b, diff, se2)


def test_sltd_beats_its_variants(rep):
    r = rep.results
    for variant in ("SLTD-stationary", "SLTD-one_step"):
        assert r["SLTD"].exact.value_mean > r[variant].exact.value_mean, variant


def test_table_prints_the_recomputed_figures_beside_the_paper(rep):
    """Every printed figure is the one recomputed here from the chosen policies, the grid and the paper."""
    env = gym.make("sltd/Synthetic-v0")
    u = env.unwrapped
    P, R = u.transition_model()
    tar, exp = u.target_policy, u.expert_policy
    rows = parse_table(rep.table())
    assert set(rows) == set(rep.results) >= set(PAPER_SYNTHETIC) - {"Augmented-MDP", "Mozannar", "Madras"}
    assert_paper_columns(rows, "synthetic")
    for name, res in rep.results.items():
        exact = exact_value(P, R, tar, exp, res.policy)
        # The report's evaluation: 1000 episodes on the reproduction's evaluation seed (seed + 1).
        mc = evaluate(env, tar, exp, res.policy, n_episodes=1000, seed=1)
        defer = None if name in ("target", "expert") else mc.defer_frequency
        assert_row(rows[name], mc.value_mean, mc.value_se2, defer, exact.value_mean)
        assert rows[name].seeds == 1
        # The best params: the grid point of highest exact value (ties: lower deferral frequency).
        grid = [(p.params, exact_value(P, R, tar, exp, p.policy)) for p in rep.rows if p.method == name]
        best = max(grid, key=lambda pe: (pe[1].value_mean, -pe[1].defer_frequency))
        assert exact.value_mean == pytest.approx(best[1].value_mean, abs=1e-12), name
        assert rows[name].params == params_text(res.params), name
        assert len(grid) > 1 or name in ("target", "expert", "expert clone (greedy)", "DisagreementDefer"), name
    assert rows["target"].score == -1.793 and rows["expert"].score == 5.495
