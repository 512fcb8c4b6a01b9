"""Shipped policies of sltd/DiabetesDrift-v0 and the deterministic script that learns them."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from agents._io import load_npz
from sltd_envs.glucose import policies
from sltd_envs.glucose.task import HORIZON, N_ACTIONS, N_BINS

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "sltd_envs" / "glucose" / "data"


@pytest.fixture(scope="module")
def script():
    sys.path.insert(0, str(ROOT / "examples"))
    try:
        import glucose_policies
    finally:
        sys.path.pop(0)
    return glucose_policies


@pytest.mark.parametrize("name", ["target_policy", "expert_policy"])
def test_shipped_files_load_and_are_used(name):
    arrays, meta = load_npz(DATA / f"{name}.npz", kind=policies.POLICY_KIND, version=policies.POLICY_FORMAT_VERSION)
    table = arrays["table"]
    assert table.shape == (HORIZON, N_BINS, N_ACTIONS)
    np.testing.assert_allclose(table.sum(axis=2), 1.0)
    loaded = getattr(policies, name)()
    np.testing.assert_array_equal(loaded.table, table)
    assert meta["drift"] is (name == "expert_policy")
    assert meta["original_patient"] == "adolescent#001"  # the registered env's original patient


def test_expert_is_epsilon_greedy_and_target_greedy():
    tar, exp = policies.target_policy().table, policies.expert_policy().table
    assert np.all(tar.max(axis=2) == 1.0)
    eps = policies.EXPERT_EPSILON
    np.testing.assert_allclose(exp.max(axis=2), 1 - eps + eps / N_ACTIONS)
    np.testing.assert_allclose(exp.min(axis=2), eps / N_ACTIONS)


def test_baseline_gives_no_insulin_when_low():
    g = policies.baseline_greedy()
    assert np.all(g[:, : policies.LOW_BINS] == 0)
    assert np.all(g[:, policies.LOW_BINS :] == policies.BASELINE_ACTION)


def test_epsilon_greedy_rejects_bad_epsilon():
    with pytest.raises(ValueError, match="epsilon"):
        policies.epsilon_greedy(policies.baseline_greedy(), 1.5)


def test_script_is_deterministic(script, tmp_path):
    argv = ["--episodes", "40", "--eval-episodes", "0", "--seed", "3"]
    first = script.main([*argv, "--out", str(tmp_path / "a")])
    second = script.main([*argv, "--out", str(tmp_path / "b")])
    for name in ("target_policy", "expert_policy"):
        np.testing.assert_array_equal(first[name], second[name])
        a, _ = load_npz(tmp_path / "a" / f"{name}.npz", kind=policies.POLICY_KIND, version=1)
        b, _ = load_npz(tmp_path / "b" / f"{name}.npz", kind=policies.POLICY_KIND, version=1)
        np.testing.assert_array_equal(a["table"], b["table"])


def test_monte_carlo_q_matches_a_plain_loop():
    """The vectorized return-to-go averages against a loop over episodes (window 0)."""
    rng = np.random.default_rng(5)
    T, n = HORIZON, 6
    lengths = np.array([96, 96, 50, 96, 10, 96])
    data = policies.Rollouts(
        states=rng.integers(0, N_BINS, (T + 1, n)),
        actions=rng.integers(0, N_ACTIONS, (T, n)),
        rewards=rng.normal(size=(T, n)) * (np.arange(T)[:, None] < lengths),
        terminated=np.zeros((T, n), dtype=bool),
        lengths=lengths,
    )
    q, counts = policies.monte_carlo_q(data, window=0, min_count=1, penalty=0.0, absorb=False)
    sums, ns = {}, {}
    for i in range(n):
        for t in range(lengths[i]):
            key = (t, data.states[t, i], data.actions[t, i])
            sums[key] = sums.get(key, 0.0) + data.rewards[t : lengths[i], i].sum()
            ns[key] = ns.get(key, 0) + 1
    for key, total in sums.items():
        assert counts[key] == ns[key]
        assert q[key] == pytest.approx(total / ns[key])
    assert np.isneginf(q[counts == 0]).all()
