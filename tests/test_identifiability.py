"""agents.identifiability and agents.identifiable_share against plain loops that state their definitions."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest
from gymnasium import spaces

from agents import (
    DeferralPolicy,
    DisagreementDefer,
    EpisodeDataset,
    exact_value,
    identifiability,
    identifiable_share,
)
from agents.identifiability import visit_occupancy
from sltd_envs.core.policies import TabularPolicy, epsilon_soft


def oracle_identifiability(dataset, table, min_count, mass, pool_steps):
    """The definition, step by step: count the logged actions, then sum the target's mass on the observed ones."""
    counts = Counter()
    s0, a0 = dataset.observation_space.start, dataset.action_space.start
    for episode in dataset:
        for j in range(len(episode)):
            t = None if pool_steps else int(episode.timesteps[j])
            counts[t, int(episode.observations[j]) - s0, int(episode.actions[j]) - a0] += 1
    T, S, A = table.shape
    out = np.zeros((T, S), dtype=bool)
    for t in range(T):
        for s in range(S):
            observed = [a for a in range(A) if counts[None if pool_steps else t, s, a] >= min_count]
            if mass == 1.0:  # every action in the target's support
                out[t, s] = all(a in observed for a in range(A) if table[t, s, a] > 0)
            else:
                out[t, s] = sum(table[t, s, a] for a in observed) >= mass
    return out


def random_dataset(rng, T, S, A, n_episodes, behaviour):
    """Episodes of a random tabular MDP under the (T, S, A) ``behaviour`` table, some ending early."""
    P = rng.dirichlet(np.ones(S), size=(T, S, A))
    episodes = []
    for _ in range(n_episodes):
        length = int(rng.integers(1, T + 1))
        s = int(rng.integers(S))
        obs, acts = [s], []
        for t in range(length):
            a = int(rng.choice(A, p=behaviour[t, s]))
            s = int(rng.choice(S, p=P[t, s, a]))
            acts.append(a)
            obs.append(s)
        done = np.zeros(length, dtype=bool)
        done[-1] = True
        episodes.append(
            {
                "observations": obs,
                "actions": acts,
                "rewards": np.zeros(length),
                "timesteps": np.arange(length),
                "terminations": done if length < T else np.zeros(length, dtype=bool),
                "truncations": np.zeros(length, dtype=bool) if length < T else done,
            }
        )
    data = EpisodeDataset.from_episodes(
        episodes, observation_space=spaces.Discrete(S), action_space=spaces.Discrete(A), horizon=T
    )
    return data, P


def random_target(rng, T, S, A):
    """A random table with some zero entries, so that the support matters."""
    table = rng.dirichlet(np.ones(A), size=(T, S)) * (rng.random((T, S, A)) < 0.7)
    table[..., 0] += table.sum(axis=-1) == 0  # rows left empty put all on action 0
    return table / table.sum(axis=-1, keepdims=True)


GRID = [(m, q, p) for m in (1, 2, 5) for q in (0.5, 0.95, 1.0) for p in (False, True)]


@pytest.mark.parametrize(("min_count", "mass", "pool_steps"), GRID)
def test_identifiability_equals_the_definition_on_synthetic(synthetic_batch, min_count, mass, pool_steps):
    _, tar, _, data = synthetic_batch
    got = identifiability(data, tar, min_count=min_count, mass=mass, pool_steps=pool_steps)
    assert got.shape == (data.horizon, data.n_states) and got.dtype == bool
    np.testing.assert_array_equal(got, oracle_identifiability(data, tar.table, min_count, mass, pool_steps))


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize(("min_count", "mass", "pool_steps"), GRID)
def test_identifiability_equals_the_definition_on_random_data(seed, min_count, mass, pool_steps):
    rng = np.random.default_rng(seed)
    T, S, A = 4, 3, 3
    data, _ = random_dataset(rng, T, S, A, n_episodes=int(rng.integers(2, 12)), behaviour=random_target(rng, T, S, A))
    table = random_target(rng, T, S, A)
    got = identifiability(data, table, min_count=min_count, mass=mass, pool_steps=pool_steps)
    np.testing.assert_array_equal(got, oracle_identifiability(data, table, min_count, mass, pool_steps))


def test_a_cell_without_data_is_never_identifiable_and_min_count_and_pooling_are_monotone(synthetic_batch):
    _, tar, _, data = synthetic_batch
    base = identifiability(data, tar)
    assert not base[0, 1:].any()  # every episode starts in state 0
    assert not (identifiability(data, tar, min_count=10) & ~base).any()
    assert not (base & ~identifiability(data, tar, pool_steps=True)).any()
    assert not (identifiability(data, tar, mass=1.0) & ~base).any()


@pytest.mark.parametrize("n_episodes", [3, 10])
def test_an_epsilon_soft_target_needs_mass_below_one(n_episodes):
    """The expert logs only its greedy action: an ε-soft target then has unlogged support everywhere.

    With mass=1 no cell is identifiable; with mass=0.95 (ε = 0.03 over 3 actions leaves 0.98 on the
    greedy action) every cell the data visit is.
    """
    rng = np.random.default_rng(n_episodes)
    T, S, A = 5, 4, 3
    greedy = rng.integers(A, size=(T, S))
    data, _ = random_dataset(rng, T, S, A, n_episodes, behaviour=epsilon_soft(greedy, 0.0, A))
    target = epsilon_soft(greedy, 0.03, A)
    assert not identifiability(data, target, mass=1.0).any()
    visited = oracle_identifiability(data, epsilon_soft(greedy, 0.0, A), 1, 1.0, False)
    assert visited.any()
    np.testing.assert_array_equal(identifiability(data, target, mass=0.95), visited)


def test_a_deterministic_target_is_identifiable_at_mass_one_where_its_action_was_logged():
    rng = np.random.default_rng(1)
    T, S, A = 5, 4, 3
    greedy = rng.integers(A, size=(T, S))
    data, _ = random_dataset(rng, T, S, A, 10, behaviour=epsilon_soft(greedy, 0.0, A))
    target = epsilon_soft(greedy, 0.0, A)
    np.testing.assert_array_equal(identifiability(data, target, mass=1.0), identifiability(data, target, mass=0.01))


# --- identifiable_share ----------------------------------------------------------------------


def oracle_visits(P, tar, exp, g, d0, permanent):
    """Visits of (t, s) by enumerating (state, handed-over) pairs step by step."""
    T, S, _ = tar.shape
    visits = np.zeros((T, S))
    dist = {(s, False): d0[s] for s in range(S) if d0[s] > 0}
    for t in range(T):
        nxt = Counter()
        for (s, handed), p in dist.items():
            visits[t, s] += p
            for mode, w in ((True, g[t, s] if not handed else 1.0), (False, 0.0 if handed else 1 - g[t, s])):
                pi = exp if mode else tar
                for a in range(tar.shape[2]):
                    for x in range(S):
                        q = p * w * pi[t, s, a] * P[t, s, a, x]
                        if q > 0:
                            nxt[x, mode and permanent] += q
        dist = nxt
    return visits


@pytest.mark.parametrize("permanent", [False, True])
@pytest.mark.parametrize("seed", range(3))
def test_visit_occupancy_and_share_equal_an_enumeration(seed, permanent):
    rng = np.random.default_rng(seed)
    T, S, A = 4, 3, 2
    tar, exp = random_target(rng, T, S, A), random_target(rng, T, S, A)
    data, P = random_dataset(rng, T, S, A, 6, behaviour=exp)
    g = rng.random((T, S)) < 0.4
    d0 = rng.dirichlet(np.ones(S))
    rule = DeferralPolicy(g.astype(float), g, permanent=permanent)
    visits = visit_occupancy(P, tar, exp, rule, d0)
    np.testing.assert_allclose(visits, oracle_visits(P, tar, exp, g, d0, permanent), atol=1e-12)
    np.testing.assert_allclose(visits.sum(axis=1), 1.0)
    mask = identifiability(data, tar)
    share = identifiable_share(P, tar, exp, rule, mask, d0)
    assert share == pytest.approx((visits * mask).sum() / T)
    # The expected number of expert steps, from the same visits, matches exact_value's frequency.
    R = np.zeros((T, S, A))
    if not permanent:
        assert exact_value(P, R, tar, exp, rule, d0).defer_frequency == pytest.approx((visits * g).sum() / T)


def test_identifiable_share_on_synthetic(synthetic_batch):
    env, tar, exp, data = synthetic_batch
    P, _ = env.unwrapped.transition_model()
    mask = identifiability(data, tar)
    rule = DisagreementDefer().fit(data, tar, exp)
    share = identifiable_share(P, tar, exp, rule, mask)
    assert 0.99 < share <= 1.0  # only the corridor's rare stalls at early steps are unobserved
    assert identifiable_share(P, tar, exp, rule, np.ones_like(mask)) == pytest.approx(1.0)
    assert identifiable_share(P, tar, exp, rule, np.zeros_like(mask)) == 0.0


# --- bad input -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        ({"min_count": 0}, ValueError, "min_count must be >= 1"),
        ({"min_count": 1.5}, TypeError, "min_count must be an integer"),
        ({"min_count": True}, TypeError, "min_count must be an integer"),
        ({"mass": 0.0}, ValueError, "mass must be > 0"),
        ({"mass": 1.01}, ValueError, "mass must be <= 1"),
        ({"mass": float("nan")}, ValueError, "mass must be finite"),
        ({"mass": "0.9"}, TypeError, "mass must be a real number"),
        ({"pool_steps": "yes"}, TypeError, "pool_steps must be a bool"),
    ],
)
def test_identifiability_refuses_bad_arguments(synthetic_batch, kwargs, error, match):
    _, tar, _, data = synthetic_batch
    with pytest.raises(error, match=match):
        identifiability(data, tar, **kwargs)


def test_identifiability_refuses_mismatched_inputs(synthetic_batch):
    _, tar, _, data = synthetic_batch
    with pytest.raises(ValueError, match="horizon is 15 but the policies' is 14"):
        identifiability(data, tar.table[:-1])
    with pytest.raises(ValueError, match="action count is 2 but the policies' is 3"):
        identifiability(data, np.full((15, 8, 3), 1 / 3))
    with pytest.raises(TypeError, match="target_policy must be a tabular policy"):
        identifiability(data, [[0.5, 0.5]])
    with pytest.raises(TypeError, match="dataset must be an EpisodeDataset"):
        identifiability(tar, tar)
    with pytest.raises(ValueError, match="belongs to 'sltd/Other-v0'"):
        identifiability(data, TabularPolicy(tar.table, env_id="sltd/Other-v0"))


def test_identifiable_share_refuses_bad_arguments(synthetic_batch):
    env, tar, exp, data = synthetic_batch
    P, _ = env.unwrapped.transition_model()
    mask = identifiability(data, tar)
    never = DeferralPolicy.never(15, 8)
    with pytest.raises(TypeError, match="identifiable must be a boolean"):
        identifiable_share(P, tar, exp, never, mask.astype(int))
    with pytest.raises(ValueError, match=r"identifiable must have shape \(15, 8\)"):
        identifiable_share(P, tar, exp, never, mask[:-1])
    with pytest.raises(ValueError, match="deferral decisions must have shape"):
        identifiable_share(P, tar, exp, np.zeros((15, 7)), mask)
    with pytest.raises(ValueError, match="P must have shape"):
        identifiable_share(P[0], tar, exp, never, mask)
    with pytest.raises(ValueError, match="initial_state 8 is outside"):
        identifiable_share(P, tar, exp, never, mask, 8)

    class Acting:  # a rule whose acting policy covers another env's states
        decisions = np.zeros((15, 8), dtype=bool)
        acting_policy = TabularPolicy(np.full((15, 7, 2), 0.5))

    with pytest.raises(ValueError, match="acting_policy has shape"):
        identifiable_share(P, tar, exp, Acting(), mask)


def test_the_acting_policy_replaces_the_target_where_the_rule_does_not_defer(synthetic_batch):
    env, tar, exp, data = synthetic_batch
    P, _ = env.unwrapped.transition_model()
    rng = np.random.default_rng(4)
    T, S, A = tar.table.shape
    other = TabularPolicy(rng.dirichlet(np.ones(A), size=(T, S)), name="recommender")
    g = rng.random((T, S)) > 0.7
    rule = DeferralPolicy(g.astype(float), g, acting_policy=other)
    # Oracle: the same rule without an acting policy, composed with `other` as the target.
    want = visit_occupancy(P, other, exp, DeferralPolicy(g.astype(float), g))
    np.testing.assert_array_equal(visit_occupancy(P, tar, exp, rule), want)
    assert not np.allclose(want, visit_occupancy(P, tar, exp, DeferralPolicy(g.astype(float), g)))
    mask = identifiability(data, other)
    np.testing.assert_array_equal(identifiability(data, tar, deferral_policy=rule), mask)
    plain = DeferralPolicy(g * 1.0)
    np.testing.assert_array_equal(identifiability(data, tar, deferral_policy=plain), identifiability(data, tar))
    assert identifiable_share(P, tar, exp, rule, mask) == identifiable_share(P, other, exp, g * 1.0, mask)
