"""SLTD(prior="eb"): the Dirichlet-multinomial evidence against a brute-force sequential product."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agents import SLTD
from agents.sltd import TabularPosterior
from agents.sltd.sparse import EB_GRID, Support, empirical_bayes_prior, log_evidence
from tests.test_sltd import random_problem


def brute_force_evidence(data, prior, stationary, terminal, support=None):
    """log p(next states | prior), one transition at a time: the predictive Polya-urn product."""
    S = data.n_states
    n_next = S + 1 if terminal else S
    counts = {}
    total = 0.0
    for ep in data:
        for i in range(len(ep.actions)):
            s, a, t = int(ep.observations[i]), int(ep.actions[i]), int(ep.timesteps[i])
            s2 = S if (terminal and ep.terminations[i]) else int(ep.observations[i + 1])
            row = (0 if stationary else t, s, a)
            J = n_next if support is None else int(support.indptr[s + 1] - support.indptr[s])
            c = counts.setdefault(row, {})
            n_row = sum(c.values())
            total += math.log((prior + c.get(s2, 0)) / (J * prior + n_row))
            c[s2] = c.get(s2, 0) + 1
    return total


@pytest.mark.parametrize("stationary", [False, True])
@pytest.mark.parametrize("terminate", [False, True])
@pytest.mark.parametrize("observed", [False, True])
def test_log_evidence_equals_the_sequential_predictive_product(stationary, terminate, observed):
    data, _, _ = random_problem(20, S=6, n_episodes=25, terminate=terminate)
    terminal = bool(data.terminations.any())
    sup = Support.observed(data, terminal) if observed else None
    for x in (0.003, 0.1, 1.0, 7.0):
        got = log_evidence(data, x, stationary=stationary, terminal=terminal, support=sup)
        assert got == pytest.approx(brute_force_evidence(data, x, stationary, terminal, sup), rel=1e-10)


def test_eb_picks_the_grid_argmax_and_sees_how_concentrated_the_rows_are():
    # near-deterministic dynamics want a small pseudo-count, diffuse ones a large one
    rng = np.random.default_rng(0)
    data, _, _ = random_problem(21, S=6, n_episodes=40)
    chosen, ev = empirical_bayes_prior(data, stationary=True, terminal=False)
    brute = {x: brute_force_evidence(data, x, True, False) for x in EB_GRID}
    assert chosen == max(brute, key=brute.get)
    assert set(ev) == set(EB_GRID)
    # deterministic next states (s' = s + 1 mod S under every action): the smallest pseudo-count wins
    det = random_problem(22, S=6, n_episodes=40)[0]
    obs = det.observations.copy()
    starts = np.concatenate([[0], np.cumsum(det.episode_lengths + 1)[:-1]])
    for st, L in zip(starts, det.episode_lengths, strict=True):
        obs[st : st + L + 1] = (obs[st] + np.arange(L + 1)) % 6
    from dataclasses import replace

    det = replace(det, observations=obs)
    assert empirical_bayes_prior(det, stationary=True, terminal=False)[0] == min(EB_GRID)
    # uniformly random next states: a large pseudo-count wins
    uni = replace(det, observations=rng.integers(0, 6, size=len(obs)))
    assert empirical_bayes_prior(uni, stationary=True, terminal=False)[0] == max(EB_GRID)


def test_sltd_eb_fits_with_the_chosen_pseudo_count():
    data, tar, exp = random_problem(23, S=5, n_episodes=30)
    kw = dict(n_samples=5, n_bootstraps=2, seed=0, sampler="numpy", variant="stationary")
    agent = SLTD(prior="eb", **kw)
    pol = agent.fit(data, tar, exp)
    chosen = empirical_bayes_prior(data, stationary=True, terminal=False)[0]
    assert agent.prior_ == chosen and pol.params["prior_eb"] == chosen and pol.params["prior"] == "eb"
    same = SLTD(prior=chosen, **kw).fit(data, tar, exp)
    np.testing.assert_array_equal(pol.probabilities, same.probabilities)


@pytest.mark.parametrize("bad", ["EB", "auto"])
def test_bad_prior_names_are_errors(bad):
    with pytest.raises((TypeError, ValueError), match="prior"):
        SLTD(prior=bad)


def test_the_posterior_rejects_the_eb_name_with_a_pointer():
    data, _, _ = random_problem(24, S=4)
    with pytest.raises(TypeError, match="prior_"):
        TabularPosterior.from_dataset(data, prior="eb")
