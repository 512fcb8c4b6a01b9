"""Shared tabular helpers and policies against plain-loop oracles."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from sltd_envs.core import tabular_model
from sltd_envs.core.policies import Policy, TabularPolicy
from sltd_envs.core.tabular import (
    mixture_table,
    policy_q_values,
    state_occupancy,
    validate_model,
    validate_policy_table,
)


def random_model(rng, T=4, S=5, A=3):
    P = rng.dirichlet(np.ones(S), size=(T, S, A))
    R = rng.normal(size=(T, S, A))
    pi = rng.dirichlet(np.ones(A), size=(T, S))
    return P, R, pi


def loop_value(P, R, pi):
    """V_t(s) written exactly as the Bellman equations read, with explicit loops."""
    T, S, A, _ = P.shape
    V = np.zeros((T + 1, S))
    for t in reversed(range(T)):
        for s in range(S):
            for a in range(A):
                q = R[t, s, a] + sum(P[t, s, a, x] * V[t + 1, x] for x in range(S))
                V[t, s] += pi[t, s, a] * q
    return V


def test_policy_values_match_loop_and_occupancy():
    rng = np.random.default_rng(0)
    P, R, pi = random_model(rng)
    Q, V = policy_q_values(P, R, pi)
    np.testing.assert_allclose(V, loop_value(P, R, pi), atol=1e-12)
    # Value = sum over t of the expected reward under the forward occupancy.
    d = state_occupancy(P, pi, np.eye(5)[2])
    assert V[0, 2] == pytest.approx(np.einsum("ts,tsa,tsa->", d[:-1], pi, R))
    np.testing.assert_allclose(d.sum(axis=1), 1.0)


def test_mixture_table():
    rng = np.random.default_rng(1)
    _, _, a = random_model(rng)
    _, _, b = random_model(rng)
    g = rng.random((4, 5)) > 0.5
    mix = mixture_table(a, b, g)
    np.testing.assert_array_equal(mix[g], b[g])
    np.testing.assert_array_equal(mix[~g], a[~g])
    with pytest.raises(ValueError, match="defer must have shape"):
        mixture_table(a, b, g[:, :2])
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        mixture_table(a, b, np.full((4, 5), 2.0))


def test_validation_errors():
    rng = np.random.default_rng(2)
    P, R, pi = random_model(rng)
    validate_model(P, R)
    with pytest.raises(ValueError, match=r"P must have shape \(T, S, A, S\), got \(4, 5, 3, 2\)"):
        validate_model(P[..., :2], R)
    bad = P.copy()
    bad[0, 0, 0, 0] += 0.5
    with pytest.raises(ValueError, match="sum to 1"):
        validate_model(bad, R)
    bad = P.copy()
    bad[0, 0, 0, 0] = np.nan
    with pytest.raises(ValueError, match=r"P and R must be finite \(found NaN or inf\)"):
        validate_model(bad, R)
    with pytest.raises(ValueError, match="sum to 1"):
        validate_policy_table(pi * 2)
    with pytest.raises(ValueError, match=r"policy table must have shape \(T, S, A\), got \(5, 3\)"):
        validate_policy_table(pi[0])


def test_tabular_policy():
    rng = np.random.default_rng(3)
    table = rng.dirichlet(np.ones(3), size=(4, 5))
    pol = TabularPolicy(table, name="p")
    assert isinstance(pol, Policy)
    assert (pol.horizon, pol.n_states, pol.n_actions) == (4, 5, 3)
    np.testing.assert_array_equal(pol.action_probs(2, 1), table[1, 2])
    with pytest.raises(ValueError, match="read-only"):
        pol.table[0, 0, 0] = 1.0
    with pytest.raises(ValueError, match="outside the policy horizon"):
        pol.action_probs(0, 4)
    with pytest.raises(ValueError, match="state 5"):
        pol.action_probs(5, 0)
    draws = np.array([pol.sample(1, 0, rng) for _ in range(6000)])
    np.testing.assert_allclose(np.bincount(draws, minlength=3) / 6000, table[0, 1], atol=0.03)


def test_predict_protocol_tracks_step():
    table = np.zeros((3, 2, 2))
    table[0, :, 0] = table[1, :, 1] = table[2, :, 0] = 1.0
    pol = TabularPolicy(table)
    acts, state = pol.predict(np.array([0, 1]), deterministic=True)
    assert acts.tolist() == [0, 0] and state.tolist() == [1, 1]
    acts, state = pol.predict(np.array([0, 1]), state=state, episode_start=np.array([False, True]), deterministic=True)
    assert acts.tolist() == [1, 0] and state.tolist() == [2, 1]
    with pytest.raises(ValueError, match="stochastic predict needs a seeded rng"):
        pol.predict(np.array([0]))
    acts, _ = pol.predict(np.array([0]), rng=np.random.default_rng(0))
    assert acts.tolist() == [0]


# --- issue 13 item 1: TabularPolicy.stationary ------------------------------------------------


def test_stationary_policy_is_the_tiled_table():
    table = np.random.default_rng(4).dirichlet(np.ones(3), size=5)
    pol = TabularPolicy.stationary(table, horizon=4, name="pi", env_id="sltd/Synthetic-v0")
    tiled = TabularPolicy(np.tile(table, (4, 1, 1)), name="pi")
    np.testing.assert_array_equal(pol.table, tiled.table)
    assert (pol.horizon, pol.n_states, pol.n_actions) == (4, 5, 3)
    assert pol.name == "pi" and pol.env_id == "sltd/Synthetic-v0"
    for t in range(4):
        np.testing.assert_array_equal(pol.action_probs(2, t), table[2])
    with pytest.raises(ValueError, match="read-only"):
        pol.table[0, 0, 0] = 1.0
    table[0] = [1.0, 0.0, 0.0]  # the policy holds its own copy
    np.testing.assert_array_equal(pol.table[:, 0], tiled.table[:, 0])
    assert TabularPolicy.stationary(table.tolist(), 1).table.shape == (1, 5, 3)  # lists too


@pytest.mark.parametrize(
    ("table", "horizon", "match"),
    [
        (np.full((2, 3, 2), 0.5), 4, r"a stationary policy table must have shape \(S, A\), got \(2, 3, 2\)"),
        (np.full(3, 1 / 3), 4, r"a stationary policy table must have shape \(S, A\), got \(3,\)"),
        (np.full((3, 2), 0.4), 4, "rows must sum to 1 over actions"),
        (np.array([[1.5, -0.5]]), 4, "finite non-negative probabilities"),
        (np.array([[np.nan, 1.0]]), 4, "finite non-negative probabilities"),
        (np.full((3, 2), 0.5), 0, "horizon must be a positive integer, got 0"),
        (np.full((3, 2), 0.5), 2.5, "horizon must be a positive integer, got 2.5"),
        (np.full((3, 2), 0.5), True, "horizon must be a positive integer, got True"),
    ],
)
def test_stationary_policy_rejects_bad_input(table, horizon, match):
    with pytest.raises(ValueError, match=match):
        TabularPolicy.stationary(table, horizon)


# --- issue 13, item 2: exact models of toy-text envs (tabular_model) --------------------------


class _ToyEnv(gym.Env):
    """A 3-state toy-text-style env with a custom P, for the empirical start and the error cases."""

    def __init__(self, P=None, observation_space=None, action_space=None):
        self.observation_space = observation_space or gym.spaces.Discrete(3)
        self.action_space = action_space or gym.spaces.Discrete(2)
        default = {s: {a: [(0.5, (s + 1) % 3, 1.0, False), (0.5, 2, 0.0, s == 1)] for a in range(2)} for s in range(3)}
        self.P = default if P is None else P

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.s = int(self.np_random.integers(2))  # starts in 0 or 1, uniformly: no initial_state_distrib
        return self.s, {}

    def step(self, a):
        raise NotImplementedError


def test_tabular_model_frozen_lake():
    env = gym.make("FrozenLake-v1", is_slippery=True)
    P, R, p0 = tabular_model(env, 100)
    S = 16
    assert P.shape == (100, S + 1, 4, S + 1) and R.shape == (100, S + 1, 4) and p0.shape == (S + 1,)
    validate_model(P, R)  # row-stochastic, finite
    np.testing.assert_array_equal(p0, np.eye(S + 1)[0])  # FrozenLake starts in state 0
    # Every listed route, added up: terminated ones into the sink, each reward weighted by its probability.
    want_P, want_R = np.zeros((S + 1, 4, S + 1)), np.zeros((S + 1, 4))
    for s in range(S):
        for a in range(4):
            for prob, nxt, rew, done in env.unwrapped.P[s][a]:
                want_P[s, a, S if done else nxt] += prob
                want_R[s, a] += prob * rew
    want_P[S, :, S] = 1.0
    np.testing.assert_allclose(P, np.broadcast_to(want_P, P.shape), rtol=0, atol=1e-15)
    np.testing.assert_allclose(R, np.broadcast_to(want_R, R.shape), rtol=0, atol=1e-15)
    # The goal (state 15) is reached only through the sink: reward 1/3 per slippery route into it.
    np.testing.assert_allclose(R[0, 14, 2], 1 / 3)
    np.testing.assert_allclose(P[:, S, :, S], 1.0)  # the sink is absorbing ...
    assert not R[:, S].any()  # ... with zero reward
    assert not P[:, :, :, 15].any()  # terminal cells are left through the sink, never entered
    assert not P.flags.writeable and not R.flags.writeable  # read-only stationary views


def test_tabular_model_taxi():
    env = gym.make("Taxi-v4", is_rainy=True)
    P, R, p0 = tabular_model(env, 10)
    assert P.shape == (10, 501, 6, 501)
    validate_model(P, R)
    # Taxi starts uniformly over the 300 states with the passenger waiting elsewhere than the destination.
    np.testing.assert_allclose(p0[:500], env.unwrapped.initial_state_distrib)
    assert p0[500] == 0 and np.count_nonzero(p0) == 300
    assert R.min() == -10 and R.max() == 20  # an illegal pick-up/drop-off, and the delivery
    np.testing.assert_allclose(P[0, :500, :, 500][R[0, :500] == 20], 1.0)  # delivering terminates


def test_tabular_model_empirical_start_and_an_id():
    env = _ToyEnv()
    P, R, p0 = tabular_model(env, 3, n_resets=2000, seed=0)
    assert p0[2] == 0 and p0[3] == 0 and abs(p0[0] - 0.5) < 0.05 and np.isclose(p0.sum(), 1.0)
    np.testing.assert_array_equal(p0, tabular_model(env, 3, n_resets=2000, seed=0)[2])  # seeded
    np.testing.assert_allclose(P[0, 1, 0], [0, 0, 0.5, 0.5])  # state 1's second route terminates
    np.testing.assert_allclose(R[0, :3, 0], 0.5)
    P2, _, p02 = tabular_model("CliffWalking-v1", 5)
    assert P2.shape == (5, 49, 4, 49) and p02[36] == 1.0


@pytest.mark.parametrize(
    ("env", "kwargs", "error", "match"),
    [
        ("CartPole-v1", {}, TypeError, r"has no transition table env\.unwrapped\.P"),
        (_ToyEnv(observation_space=gym.spaces.Box(0, 1)), {}, TypeError, "needs a Discrete observation_space, got Box"),
        (_ToyEnv(action_space=gym.spaces.MultiBinary(2)), {}, TypeError, "Discrete action_space, got MultiBinary"),
        (_ToyEnv(observation_space=gym.spaces.Discrete(3, start=1)), {}, ValueError, "starting at 0, got start=1"),
        ("FrozenLake-v1", {"horizon": 0}, ValueError, "horizon must be >= 1, got 0"),
        ("FrozenLake-v1", {"horizon": 10.0}, TypeError, "horizon must be an integer, got float"),
        ("FrozenLake-v1", {"horizon": True}, TypeError, "horizon must be an integer, got bool"),
        ("FrozenLake-v1", {"horizon": 101}, ValueError, "horizon 101 exceeds the env's max_episode_steps 100"),
        ("FrozenLake-v1", {"n_resets": 0}, ValueError, "n_resets must be >= 1"),
        (gym.make("Taxi-v4", fickle_passenger=True), {}, ValueError, "does not describe a fickle passenger"),
        (_ToyEnv(P={s: {a: [(0.5, 0, 0.0, False)] for a in range(2)} for s in range(3)}), {}, ValueError, "sum to 0.5"),
        (_ToyEnv(P={s: {a: [(1.0, 7, 0.0, False)] for a in range(2)} for s in range(3)}), {}, ValueError, "outside"),
        (_ToyEnv(P={s: {a: [(1.0, 0)] for a in range(2)} for s in range(3)}), {}, ValueError, r"P\[0\]\[0\] must be"),
        (_ToyEnv(P={0: {}}), {}, ValueError, r"P\[0\]\[0\] must be a list"),
    ],
)
def test_tabular_model_bad_input(env, kwargs, error, match):
    kwargs = {"horizon": 5, **kwargs}
    with pytest.raises(error, match=match):
        tabular_model(env, kwargs.pop("horizon"), **kwargs)
