"""agents.select: choosing a fitted deferral policy by off-policy evaluation, from logged data alone."""

from __future__ import annotations

import numpy as np
import pytest

from agents import SLTD, DeferralPolicy, collect, exact_value, select
from agents.ope import estimate_many
from agents.selection import Selection, format_selection
from tests.test_ope import frozenlake_problem, rule_set

# --- declared beforehand (see declare_G.md) ---------------------------------------------------
#: The SLTD grid a user can fit from data alone: two variants x two priors, fit_grid over (c, tau).
SLTD_VARIANTS, SLTD_PRIORS = ("full", "stationary"), (1.0, 0.01)
SLTD_COSTS, SLTD_THRESHOLDS = (0.0, 0.01), (0.5,)
SLTD_SAMPLES, SLTD_BOOTSTRAPS, SLTD_SEED = 20, 2, 0
#: Logged episodes (expert, collect seed), and the bootstrap of the selection.
FL_EPISODES, DATA_SEED, SELECT_SEED = 2000, 11, 0


def sltd_grid(data, tar, exp, variants, priors, costs, thresholds):
    """The merged fit_grid dicts, keyed (variant, prior, cost, threshold)."""
    grid = {}
    for variant in variants:
        for prior in priors:
            agent = SLTD(variant=variant, prior=prior, n_samples=SLTD_SAMPLES, n_bootstraps=SLTD_BOOTSTRAPS,
                         seed=SLTD_SEED)  # fmt: skip
            fits = agent.fit_grid(data, tar, exp, cost=list(costs), threshold=list(thresholds))
            grid.update({(variant, prior, *key): g for key, g in fits.items()})
    return grid


def check_selection_beats_baselines(problem, data, grid, n_boot):
    """The OPE-picked policy's exact value >= max(never, always) - 2 bootstrap s.e. of its estimate."""
    env, P, R, p0, tar, exp = problem
    T, S = tar.table.shape[:2]
    sel = select(grid, data, tar, exp, seed=SELECT_SEED, n_boot=n_boot)
    exact = {k: exact_value(P, R, tar, exp, g, p0).value_mean for k, g in grid.items()}
    never = exact_value(P, R, tar, exp, DeferralPolicy.never(T, S), p0).value_mean
    always = exact_value(P, R, tar, exp, DeferralPolicy.always(T, S), p0).value_mean
    picked = exact[sel.best_key]
    assert picked >= max(never, always) - 2 * sel.best.se, (picked, never, always, sel.best.se, format_selection(sel))
    return sel, exact, never, always


def test_select_on_frozenlake_picks_an_sltd_worth_the_better_baseline():
    problem = frozenlake_problem()
    env, P, R, p0, tar, exp = problem
    data = collect(env, exp, FL_EPISODES, seed=DATA_SEED)
    grid = sltd_grid(data, tar, exp, SLTD_VARIANTS, SLTD_PRIORS, SLTD_COSTS, SLTD_THRESHOLDS)
    sel, exact, never, always = check_selection_beats_baselines(problem, data, grid, n_boot=200)
    # The default settings alone (full, prior 1) lose to always-defer here (issue 13): selection matters.
    defaults = [v for k, v in exact.items() if k[:2] == ("full", 1.0)]
    assert max(defaults) < always
    # The ranking is by the lower bound, best first, and names every key once.
    lows = [r.low for _, r in sel.ranking]
    assert lows == sorted(lows, reverse=True) and sorted(map(str, sel.results)) == sorted(map(str, grid))
    assert sel.policy is grid[sel.best_key] and sel.best is sel.results[sel.best_key]


@pytest.mark.slow
def test_select_on_taxi_picks_an_sltd_worth_the_better_baseline():
    problem = frozenlake_problem("Taxi-v4", n_corrupt=60, is_rainy=True, max_episode_steps=50)
    env, P, R, p0, tar, exp = problem
    data = collect(env, exp, 3000, seed=DATA_SEED)
    grid = sltd_grid(data, tar, exp, ("stationary",), (1.0,), (0.0,), (0.01, 0.05, 0.2, 0.5))
    check_selection_beats_baselines(problem, data, grid, n_boot=500)


def _small():
    env, P, R, p0, tar, exp = frozenlake_problem()
    return collect(env, exp, 200, seed=4), tar, exp


def test_select_ranks_by_the_lower_bound_or_the_point_estimate_and_deduplicates():
    data, tar, exp = _small()
    rules = rule_set(tar, exp)
    grid = dict(rules)
    grid["never again"] = DeferralPolicy.never(*tar.table.shape[:2])  # identical to "never"
    results = dict(zip(rules, estimate_many(data, tar, exp, list(rules.values()), seed=3, n_boot=100), strict=True))
    for criterion, score in (("low", lambda r: r.low), ("value", lambda r: r.value)):
        sel = select(grid, data, tar, exp, criterion=criterion, seed=3, n_boot=100)
        assert isinstance(sel, Selection) and sel.criterion == criterion and sel.by == "dr"
        best = max(rules, key=lambda k: (score(results[k]), results[k].value))
        assert sel.best_key == best and sel.policy is grid[best]
        for key, res in results.items():  # the same resamples as estimate_many: paired intervals
            np.testing.assert_array_equal(sel.results[key].replicates, res.replicates)
        assert sel.results["never again"].value == sel.results["never"].value
    table = format_selection(sel)
    assert table.splitlines()[0].startswith("selected by dr on the point estimate (100 resamples, 200 episodes)")
    assert len(table.splitlines()) == 2 + len(grid) and table.splitlines()[2].startswith("*  1")
    assert str(sel) == table and len(format_selection(sel, top=3).splitlines()) == 5
    pdwis = select(rules, data, tar, exp, by="pdwis", seed=3, n_boot=100)
    assert pdwis.by == "pdwis" and pdwis.best.method == "pdwis"


def test_select_bad_input():
    data, tar, exp = _small()
    rules = rule_set(tar, exp)
    with pytest.raises(ValueError, match="grid_policies is empty"):
        select({}, data, tar, exp)
    with pytest.raises(TypeError, match="grid_policies must be a dict"):
        select(list(rules.values()), data, tar, exp)
    with pytest.raises(ValueError, match="by must be one of"):
        select(rules, data, tar, exp, by="best")
    with pytest.raises(ValueError, match="criterion must be one of"):
        select(rules, data, tar, exp, criterion="high")
    with pytest.raises(ValueError, match="the dataset's horizon is 100 but the deferral_policy's is 5"):
        select({"short": DeferralPolicy.never(5, 16)}, data, tar, exp, n_boot=40)
