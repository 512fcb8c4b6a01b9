"""Issue 12, item 2: the paper's Augmented-MDP (``expert_model="none"``) against independent oracles."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from agents import AugmentedMDP, evaluate, exact_value
from agents.baselines import plan_augmented
from agents.experiments.registry import METHODS, make_agent
from agents.sltd import TabularPosterior


def _random_model(rng, T=3, S=3, A=2):
    P = rng.dirichlet(np.ones(S), size=(T, S, A))
    R = rng.normal(size=(T, S, A))
    tar = rng.dirichlet(np.ones(A), size=(T, S))
    exp = rng.dirichlet(np.ones(A), size=(T, S))
    return P, R, tar, exp


def _stopping_value(P, R, tar, g, cost, s0=0):
    """Forward pass: the target acts until the first deferral, which pays -c and then nothing."""
    T, S, _ = R.shape
    m = np.eye(S)[s0]
    total = 0.0
    for t in range(T):
        stay = m * (1 - g[t])
        total += stay @ np.einsum("sa,sa->s", tar[t], R[t]) - cost * (m * g[t]).sum()
        m = np.einsum("s,sa,sax->x", stay, tar[t], P[t])
    return total


def _handover_value(P, R, tar, exp, g, s0=0):
    """Forward pass of the evaluated rule: the target until the first deferral, the expert for good after."""
    T, S, _ = R.shape
    m0, m1 = np.eye(S)[s0], np.zeros(S)
    total = 0.0
    for t in range(T):
        handed = m1 + m0 * g[t]
        kept = m0 * (1 - g[t])
        total += kept @ np.einsum("sa,sa->s", tar[t], R[t]) + handed @ np.einsum("sa,sa->s", exp[t], R[t])
        m0, m1 = np.einsum("s,sa,sax->x", kept, tar[t], P[t]), np.einsum("s,sa,sax->x", handed, exp[t], P[t])
    return total


@pytest.mark.parametrize("cost", [0.0, 0.3, 2.0])
def test_no_expert_model_is_the_best_stopping_rule(cost):
    rng = np.random.default_rng(7)
    P, R, tar, _ = _random_model(rng)
    R = R - 0.5  # some negative continuations, so stopping is worth something
    res = plan_augmented(P, R, tar, None, [cost])
    best = max(
        _stopping_value(P, R, tar, np.array(bits, dtype=float).reshape(3, 3), cost)
        for bits in itertools.product((0, 1), repeat=9)
    )
    rule = res["decisions"][0].astype(float)
    assert res["value"][0, 0, 0] == pytest.approx(best, abs=1e-10)
    assert _stopping_value(P, R, tar, rule, cost) == pytest.approx(best, abs=1e-10)
    np.testing.assert_array_equal(res["defer_value"], 0.0)


def test_no_expert_model_depends_on_the_rewards_zero():
    """With positive per-step rewards it never defers; shifting the same rewards down makes it defer."""
    rng = np.random.default_rng(3)
    P, R, tar, exp = _random_model(rng, T=5, S=4)
    positive = np.abs(R) + 0.01
    costs = [0.0, 0.01, 1.0]
    assert not plan_augmented(P, positive, tar, None, costs)["decisions"].any()
    # The same model, every reward shifted by a constant: no policy's ranking changes, the rule does.
    assert plan_augmented(P, positive - 10.0, tar, None, costs)["decisions"].any()
    # The expert-aware planner is invariant to the shift of a horizon-long episode (without a terminal state).
    for c in costs:
        a = plan_augmented(P, positive, tar, exp, [c])["decisions"]
        b = plan_augmented(P, positive - 10.0, tar, exp, [c])["decisions"]
        np.testing.assert_array_equal(a, b)


def test_augmented_mdp_defaults_to_no_expert_model(synthetic_batch):
    env, tar, exp, data = synthetic_batch
    agent = AugmentedMDP(cost=0.0)
    assert agent.expert_model == "none" and agent.name == "Augmented-MDP"
    g = agent.fit(data, tar, exp)
    assert g.permanent and g.method == "Augmented-MDP" and g.params["expert_model"] == "none"
    assert g.params["reward_inputs"] == "state"  # the dataset's declaration, as SLTD's
    # The model is SLTD's posterior mean with the same priors.
    post = TabularPosterior.from_dataset(data, reward_inputs="state")
    P = np.stack([post.mean_transitions(t) for t in range(15)])
    R = np.stack([post.mean_rewards(t) for t in range(15)])
    res = plan_augmented(P, R, tar.table, None, [0.0])
    np.testing.assert_array_equal(g.decisions, res["decisions"][0])
    np.testing.assert_array_equal(g.arrays["defer_value"], 0.0)
    # On Synthetic-v0 only the trap (-5 per step) has a continuation below 0: among the logged
    # cells it hands over there only (an unlogged cell's reward prior is centred on -2, the
    # mean of the values, so some late, never visited cells of states 0 and 1 hand over too).
    tr = data.transitions()
    logged = np.zeros((15, 8), dtype=bool)
    logged[tr["t"], tr["obs"]] = True
    assert g.decisions[:, 6].any()
    assert not (g.decisions & logged)[:, [0, 1, 2, 3, 4, 5, 7]].any()


def test_evaluation_hands_over_to_the_expert(synthetic_batch):
    env, tar, exp, data = synthetic_batch
    g = AugmentedMDP(cost=0.0).fit(data, tar, exp)
    P, R = env.unwrapped.transition_model()
    want = _handover_value(P, R, tar.table, exp.table, g.decisions.astype(float))
    assert exact_value(P, R, tar, exp, g).value_mean == pytest.approx(want, abs=1e-10)
    mc = evaluate(env, tar, exp, g, n_episodes=2000, seed=4)
    assert abs(mc.value_mean - want) < 4 * mc.value_se2 / 2 + 1e-9  # value_se2 is 2 s.e.
    # The planner valued hand-over at -c; the evaluated rule earns the expert's value after it.
    stop = _stopping_value(P, R, tar.table, g.decisions.astype(float), 0.0)
    assert abs(want - stop) > 0.1


def test_known_and_its_old_name(synthetic_batch):
    _, tar, exp, data = synthetic_batch
    known = AugmentedMDP(cost=0.05, expert_model="known")
    alias = AugmentedMDP(cost=0.05, expert_model="policy")
    assert alias.expert_model == "known" and known.name == "Augmented-MDP (expert known)"
    a, b = known.fit(data, tar, exp), alias.fit(data, tar, exp)
    assert a == b
    none = AugmentedMDP(cost=0.05).fit(data, tar, exp)
    assert not np.array_equal(a.decisions, none.decisions)
    assert AugmentedMDP(expert_model="behavior").name == "Augmented-MDP (behaviour)"


def test_registry_rows():
    assert make_agent("Augmented-MDP").expert_model == "none"
    known = make_agent("Augmented-MDP (expert known)")
    assert known.expert_model == "known" and known.name in METHODS


@pytest.mark.parametrize(
    ("kwargs", "err", "match"),
    [
        ({"expert_model": "oracle"}, ValueError, r"expert_model must be one of \('none', 'known', 'behavior'"),
        ({"expert_model": None}, ValueError, "expert_model must be one of"),
        ({"reward_inputs": "action"}, ValueError, "reward_inputs must be one of"),
        ({"reward_prior": "flat"}, ValueError, "reward_prior must be None, one of"),
        ({"reward_prior": -1.0}, ValueError, "reward_prior must be > 0"),
    ],
)
def test_bad_arguments(kwargs, err, match):
    with pytest.raises(err, match=match):
        AugmentedMDP(**kwargs)
