"""The categorical sampler shared by every policy, env and rollout."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from sltd_envs.core.sampling import categorical, categorical_one

EDGE = np.nextafter(1.0, 0.0)  # the largest uniform below 1


@pytest.mark.parametrize(
    ("p", "u", "want"),
    [
        ([0.2, 0.3, 0.5], 0.0, 0),
        ([0.0, 0.0, 1.0], 0.0, 2),  # u = 0 skips leading zero-probability actions
        ([0.2, 0.3, 0.5], 0.2, 1),  # a cdf entry equal to u counts as passed
        ([0.2, 0.3, 0.5], EDGE, 2),
        ([0.5, 0.5, 0.0, 0.0], EDGE, 1),  # trailing zeros are never drawn
        ([0.5, 0.5, 0.0, 0.0], 1.0, 1),  # even at u = 1 (the float edge)
        ([0.3, 0.0, 0.7], 0.3, 2),  # a zero in the middle is skipped
        ([0.5, 0.5 - 1e-16], EDGE, 1),  # a row summing to 1 - 1e-16
        ([0.5, 0.5 - 1e-16, 0.0], 1.0, 1),
    ],
)
def test_edges(p, u, want):
    assert categorical_one(np.array(p), u) == want
    assert categorical(np.array([p]), np.array([u]))[0] == want


def test_batch_agrees_with_scalar():
    rng = np.random.default_rng(0)
    p = rng.dirichlet(np.ones(5), size=2000)
    p[::3, 3:] = 0.0  # trailing zero-probability actions
    p /= p.sum(axis=1, keepdims=True)
    u = np.concatenate([rng.random(1990), [0.0, EDGE, 1.0, 0.5, 0.25, 0.75, EDGE, 0.0, 1.0, EDGE]])
    batch = categorical(p, u)
    assert batch.dtype.kind == "i"
    np.testing.assert_array_equal(batch, [categorical_one(row, x) for row, x in zip(p, u, strict=True)])
    assert np.all(p[np.arange(len(p)), batch] > 0)


def test_leading_dims():
    rng = np.random.default_rng(1)
    p = rng.dirichlet(np.ones(4), size=(3, 5))
    u = rng.random((3, 5))
    np.testing.assert_array_equal(categorical(p, u).ravel(), categorical(p.reshape(-1, 4), u.ravel()))


def test_distribution_matches_p():
    p = np.array([0.1, 0.0, 0.25, 0.4, 0.25])
    n = 200_000
    draws = categorical(np.broadcast_to(p, (n, 5)), np.random.default_rng(2).random(n))
    counts = np.bincount(draws, minlength=5)
    assert counts[1] == 0
    keep = p > 0
    assert stats.chisquare(counts[keep], n * p[keep]).pvalue > 1e-3


@pytest.mark.parametrize(
    "row",
    [[np.nan, 1.0], [-0.1, 1.1], [0.5, 0.6], [0.2, 0.2], [np.inf, 0.0]],
    ids=["nan", "negative", "sums-above-one", "sums-below-one", "inf"],
)
def test_rows_that_are_not_distributions_are_refused(row):
    with pytest.raises(ValueError, match=r"expert must be finite, >= 0 and sum to 1 \(within 1e-06\)"):
        categorical_one(np.array(row), 0.5, what="expert")
    with pytest.raises(ValueError, match=r"target must be finite, >= 0 and sum to 1"):
        categorical(np.array([[0.5, 0.5], row]), np.array([0.1, 0.2]), what="target")
