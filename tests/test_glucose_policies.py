"""Shipped policies of sltd/DiabetesDrift-v0 and the deterministic script that learns them."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from sltd_envs.core.io import load_npz
from sltd_envs.core.policies import epsilon_soft
from sltd_envs.glucose import learn, policies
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


@pytest.mark.parametrize("reward", ["risk_diff", "normalized_risk"])
@pytest.mark.parametrize("name", ["target_policy", "expert_policy"])
def test_shipped_files_load_and_are_used(name, reward):
    path = DATA / policies.policy_file(name, reward)
    arrays, meta = load_npz(path, kind=policies.POLICY_KIND, version=policies.POLICY_FORMAT_VERSION)
    table = arrays["table"]
    assert table.shape == (HORIZON, N_BINS, N_ACTIONS)
    np.testing.assert_allclose(table.sum(axis=2), 1.0)
    loaded = getattr(policies, name)(reward)
    np.testing.assert_array_equal(loaded.table, table)
    assert meta["drift"] is (name == "expert_policy")
    assert meta["original_patient"] == "adolescent#001"  # the registered env's original patient
    assert meta["reward"] == reward


@pytest.mark.slow
@pytest.mark.parametrize("reward", ["risk_diff", "normalized_risk"])
def test_script_reproduces_the_shipped_files(script, tmp_path, reward):
    """The shipped files are exactly the script's output with its defaults (about 10 s per reward)."""
    script.main(["--eval-episodes", "0", "--reward", reward, "--out", str(tmp_path)])
    for name in ("target_policy", "expert_policy"):
        file = policies.policy_file(name, reward)
        new, _ = load_npz(tmp_path / file, kind=policies.POLICY_KIND, version=1)
        shipped, _ = load_npz(DATA / file, kind=policies.POLICY_KIND, version=1)
        np.testing.assert_array_equal(new["table"], shipped["table"])


def test_a_file_learned_under_another_reward_is_refused(tmp_path, monkeypatch):
    table = epsilon_soft(policies.baseline_greedy(), 0.0, N_ACTIONS)
    (tmp_path / "data").mkdir()
    policies.save_policy(tmp_path / "data" / "target_policy_normalized_risk.npz", table, {"reward": "risk_diff"})
    monkeypatch.setattr(policies.resources, "files", lambda package: tmp_path)
    with pytest.raises(ValueError, match="learned under reward 'risk_diff', expected 'normalized_risk'"):
        policies.target_policy("normalized_risk")


@pytest.mark.parametrize("reward", ["risk_diff", "normalized_risk"])
def test_expert_is_epsilon_greedy_and_target_greedy(reward):
    tar, exp = policies.target_policy(reward).table, policies.expert_policy(reward).table
    assert np.all(tar.max(axis=2) == 1.0)
    eps = policies.EXPERT_EPSILON
    np.testing.assert_allclose(exp.max(axis=2), 1 - eps + eps / N_ACTIONS)
    np.testing.assert_allclose(exp.min(axis=2), eps / N_ACTIONS)


def test_baseline_gives_no_insulin_when_low():
    g = policies.baseline_greedy()
    assert np.all(g[:, : policies.LOW_BINS] == 0)
    assert np.all(g[:, policies.LOW_BINS :] == policies.BASELINE_ACTION)


def test_epsilon_soft_rejects_bad_epsilon():
    with pytest.raises(ValueError, match=r"epsilon must lie in \[0, 1\], got 1.5"):
        epsilon_soft(policies.baseline_greedy(), 1.5, N_ACTIONS)


def test_script_is_deterministic(script, tmp_path):
    argv = ["--episodes", "40", "--eval-episodes", "0", "--seed", "3"]
    first = script.main([*argv, "--out", str(tmp_path / "a")])
    second = script.main([*argv, "--out", str(tmp_path / "b")])
    for name in ("target_policy", "expert_policy"):
        np.testing.assert_array_equal(first[name], second[name])
        a, _ = load_npz(tmp_path / "a" / f"{name}.npz", kind=policies.POLICY_KIND, version=1)
        b, _ = load_npz(tmp_path / "b" / f"{name}.npz", kind=policies.POLICY_KIND, version=1)
        np.testing.assert_array_equal(a["table"], b["table"])


def _random_rollouts(seed: int, lengths: list[int], n_states: int = N_BINS, n_actions: int = N_ACTIONS):
    """Rollouts with random states, actions and rewards; days shorter than T end in termination."""
    rng = np.random.default_rng(seed)
    T, n = HORIZON, len(lengths)
    lengths = np.asarray(lengths)
    alive = np.arange(T)[:, None] < lengths
    terminated = np.zeros((T, n), dtype=bool)
    short = np.flatnonzero(lengths < T)
    terminated[lengths[short] - 1, short] = True
    return learn.Rollouts(
        states=rng.integers(0, n_states, (T + 1, n)),
        actions=rng.integers(0, n_actions, (T, n)) * alive,
        rewards=rng.normal(size=(T, n)) * alive,
        terminated=terminated,
        lengths=lengths,
    )


def test_monte_carlo_q_matches_a_plain_loop():
    """The vectorized return-to-go averages against a loop over episodes (window 0)."""
    data = _random_rollouts(5, [96, 96, 50, 96, 10, 96])
    n, lengths = data.lengths.size, data.lengths
    q, counts = learn.monte_carlo_q(data, window=0, min_count=1, penalty=0.0, absorb=False)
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


def _plain_n_step_q(data, n_step: int, sweeps: int = 2) -> dict:
    """Oracle: per-sample tabular Q-learning on the batch, written as a plain loop.

    Watkins' update ``Q <- Q + alpha (G - Q)`` with the sample-average step size
    ``alpha = 1 / visits`` and the n-step target ``G`` (the plain return when the episode
    ends first). Sweeping the steps backward in time makes every bootstrapped ``Q(t + n)``
    final before it is used, so one sweep converges; the further sweeps must change nothing.
    """
    q, visits = {}, {}

    def v(t, s):
        values = [value for (t2, s2, _), value in q.items() if (t2, s2) == (t, s)]
        return max(values) if values else None

    for _ in range(sweeps):
        for t in reversed(range(HORIZON)):
            for i, length in enumerate(data.lengths):
                if t >= length:
                    continue
                end = min(t + n_step, length)
                target = float(sum(data.rewards[t:end, i]))
                if t + n_step < length:
                    target += v(t + n_step, data.states[t + n_step, i])
                key = (t, data.states[t, i], data.actions[t, i])
                visits[key] = visits.get(key, 0) + 1
                q[key] = q.get(key, 0.0) + (target - q.get(key, 0.0)) / visits[key]
    return q


@pytest.mark.parametrize("n_step", [1, 3])
def test_n_step_q_matches_plain_q_learning(n_step):
    """n = 1 is Watkins' Q-learning on the batch; n = 3 its n-step form (window 0, no penalty)."""
    # Few states and actions, so that cells are revisited and max runs over several actions.
    data = _random_rollouts(7, [96, 96, 50, 96, 10, 96, 3, 96], n_states=3, n_actions=2)
    q, counts = learn.n_step_q(data, n_step=n_step, window=0, min_count=1, penalty=0.0, absorb=False)
    oracle = _plain_n_step_q(data, n_step)
    assert len(oracle) == np.count_nonzero(counts)
    for key, value in oracle.items():
        assert q[key] == pytest.approx(value, abs=1e-9)
    assert np.isneginf(q[counts == 0]).all()


@pytest.mark.parametrize("n_step", [HORIZON, HORIZON + 5])
@pytest.mark.parametrize("absorb", [False, True])
def test_n_step_q_at_the_horizon_is_monte_carlo(n_step, absorb):
    """n >= T never bootstraps: exactly monte_carlo_q, pooling, pessimism and absorption included."""
    data = _random_rollouts(11, [96, 40, 96, 96, 7, 96] * 10, n_states=4, n_actions=3)
    kwargs = {"window": 2, "min_count": 3, "penalty": 1.0, "absorb": absorb}
    q, counts = learn.n_step_q(data, n_step=n_step, **kwargs)
    q_mc, counts_mc = learn.monte_carlo_q(data, **kwargs)
    np.testing.assert_array_equal(counts, counts_mc)
    np.testing.assert_allclose(q, q_mc, rtol=1e-12, atol=1e-12)


def test_n_step_q_bootstraps_from_its_own_table():
    """Deterministic chain: the bootstrapped value replaces the tail of a worse episode."""
    T = HORIZON
    # Episode 0 takes action 1 at step 2 (reward -5 there); episode 1 takes action 0 (reward 0).
    # Both pass state 0 at step 2; with n = 2 the step-0 target of episode 0 bootstraps on
    # max_a Q(2, 0, a) = 0 (episode 1's action), not on its own -5.
    actions = np.zeros((T, 2), dtype=np.int64)
    actions[2, 0] = 1
    rewards = np.zeros((T, 2))
    rewards[2, 0] = -5.0
    data = learn.Rollouts(
        states=np.zeros((T + 1, 2), dtype=np.int64),
        actions=actions,
        rewards=rewards,
        terminated=np.zeros((T, 2), dtype=bool),
        lengths=np.array([T, T]),
    )
    q, _ = learn.n_step_q(data, n_step=2, window=0, min_count=1, penalty=0.0, absorb=False)
    assert q[2, 0, 1] == -5.0 and q[2, 0, 0] == 0.0
    assert q[0, 0, 0] == 0.0  # both episodes' targets bootstrap on the better action
    q_mc, _ = learn.monte_carlo_q(data, window=0, min_count=1, penalty=0.0, absorb=False)
    assert q_mc[0, 0, 0] == -2.5


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"n_step": 0}, "n_step must be at least 1, got 0"),
        ({"n_step": -3}, "n_step must be at least 1, got -3"),
        ({"n_step": 2, "window": 2}, r"window must lie in \[0, n_step\), got window=2, n_step=2"),
        ({"n_step": 4, "window": -1}, r"window must lie in \[0, n_step\), got window=-1, n_step=4"),
    ],
)
def test_n_step_q_rejects_bad_input(kwargs, match):
    data = _random_rollouts(1, [96, 96])
    with pytest.raises(ValueError, match=match):
        learn.n_step_q(data, **kwargs)
    with pytest.raises(ValueError, match=match):
        learn.learn_q(drift=False, n_episodes=2, **kwargs)  # raises before any rollout


def test_shipped_policies_are_n_step_q_learning():
    for name in ("target_policy", "expert_policy"):
        _, meta = load_npz(DATA / f"{name}.npz", kind=policies.POLICY_KIND, version=policies.POLICY_FORMAT_VERSION)
        assert meta["method"].startswith("n-step Q-learning")
        assert 1 <= meta["n_step"] < HORIZON  # genuinely bootstrapped, not the Monte-Carlo limit


def test_n_step_q_falls_back_on_the_return_where_the_bootstrap_is_unsupported():
    """A bootstrapped state with no cell of min_count samples gives the plain return-to-go."""
    T = HORIZON
    states = np.zeros((T + 1, 3), dtype=np.int64)
    states[5, 2] = 1  # only episode 2 visits state 1 at step 5: one sample, below min_count
    rewards = np.zeros((T, 3))
    rewards[7, 2] = -4.0
    data = learn.Rollouts(
        states=states,
        actions=np.zeros((T, 3), dtype=np.int64),
        rewards=rewards,
        terminated=np.zeros((T, 3), dtype=bool),
        lengths=np.array([T, T, T]),
    )
    q, counts = learn.n_step_q(data, n_step=5, window=0, min_count=2, penalty=0.0, absorb=False)
    assert counts[5, 1, 0] == 1 and np.isneginf(q[5, 1, 0])
    # Step 0 of episode 2 bootstraps on the unsupported (5, 1): its target is its return, -4.
    assert q[0, 0, 0] == pytest.approx(-4.0 / 3)
