"""DeferralPolicy.acting_policy: the policy that acts where a rule does not defer, wherever a rule is used.

The oracle throughout is the same rule *without* an acting policy, composed with the acting
policy passed as the target: the two must be the same composed policy.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import sltd_envs  # noqa: F401
from agents import (
    DeferralPolicy,
    DisagreementDefer,
    ExpertClone,
    MozannarDefer,
    acting_table,
    evaluate,
    evaluate_many,
    exact_value,
)
from agents.deferral import POLICY_FORMAT_VERSION, acting_policy_of, refuse_acting_policy
from agents.experiments.trajectories import rollouts
from sltd_envs.core.io import save_npz
from sltd_envs.core.policies import TabularPolicy
from sltd_envs.synthetic import model


def make_synthetic_vec(num_envs: int, **kwargs):
    """A vector-entry-point stand-in for Synthetic-v0, for the batched rollout path."""
    return gym.vector.SyncVectorEnv([lambda: gym.make("sltd/Synthetic-v0", **kwargs) for _ in range(num_envs)])


VEC_ID = "sltd-test/SyntheticVecActing-v0"
if VEC_ID not in gym.registry:
    gym.register(
        id=VEC_ID,
        entry_point="sltd_envs.synthetic.env:SyntheticEnv",
        vector_entry_point=f"{__name__}:make_synthetic_vec",
        max_episode_steps=15,
    )


@pytest.fixture(scope="module")
def toy(synthetic_batch):
    """Synthetic-v0 and a Mozannar rule whose recommender's argmax differs from the target's."""
    env, tar, exp, data = synthetic_batch
    P, R = env.unwrapped.transition_model()
    g = MozannarDefer(cost=0.2, alpha=0.5).fit(data, tar, exp)  # defers in 83% of the steps
    return env, tar, exp, data, P, R, g


def test_the_recommender_differs_from_the_target_and_is_what_acts(toy):
    env, tar, exp, data, P, R, g = toy
    rec = g.acting_policy
    assert isinstance(rec, TabularPolicy)
    differ = rec.table.argmax(-1) != tar.table.argmax(-1)
    assert differ[:, list(model.RISKY_STATES)].any()  # a0 (the expert's choice) where the target plays a1
    bare = DeferralPolicy(g.probabilities, g.decisions)
    want = exact_value(P, R, rec, exp, bare)  # the oracle: the recommender passed as the target
    got = exact_value(P, R, tar, exp, g)
    assert got.value_mean == pytest.approx(want.value_mean, rel=1e-12)
    assert got.defer_frequency == pytest.approx(want.defer_frequency, rel=1e-12)
    assert got.first_deferral == pytest.approx(want.first_deferral, rel=1e-12)
    assert abs(got.value_mean - exact_value(P, R, tar, exp, bare).value_mean) > 1.0  # the actor matters here


@pytest.mark.parametrize("path", ["loop", "vector"])
def test_monte_carlo_exact_and_save_load_agree(toy, tmp_path, path):
    env, tar, exp, data, P, R, g = toy
    exact = exact_value(P, R, tar, exp, g)
    where = env if path == "loop" else VEC_ID
    mc = evaluate(where, tar, exp, g, n_episodes=1000, seed=11, vectorized=path == "vector")
    assert abs(mc.value_mean - exact.value_mean) < 1.75 * mc.value_se2
    assert abs(mc.defer_frequency - exact.defer_frequency) < 0.03
    # The oracle rollout (recommender as the target, no acting policy) draws the same numbers.
    bare = DeferralPolicy(g.probabilities, g.decisions)
    oracle = evaluate(where, g.acting_policy, exp, bare, n_episodes=1000, seed=11, vectorized=path == "vector")
    np.testing.assert_array_equal(mc.returns, oracle.returns)
    back = DeferralPolicy.load(g.save(tmp_path / "g"))
    assert back == g and back.acting_policy.name == g.acting_policy.name
    np.testing.assert_array_equal(back.acting_policy.table, g.acting_policy.table)
    again = evaluate(where, tar, exp, back, n_episodes=1000, seed=11, vectorized=path == "vector")
    np.testing.assert_array_equal(again.returns, mc.returns)
    assert exact_value(P, R, tar, exp, back).value_mean == exact.value_mean


def test_a_never_deferring_rule_is_worth_its_acting_policy(toy):
    env, tar, exp, data, P, R, _ = toy
    clone = ExpertClone().fit(data, tar, exp)
    own = exact_value(P, R, clone.acting_policy, exp, np.zeros((15, 8)))
    assert exact_value(P, R, tar, exp, clone).value_mean == pytest.approx(own.value_mean, rel=1e-12)
    assert exact_value(P, R, tar, exp, clone).defer_frequency == 0.0


def test_permanent_rules_with_an_acting_policy(toy):
    env, tar, exp, data, P, R, g = toy
    d = np.zeros((15, 8))
    d[4:7, list(model.RISKY_STATES)] = 1
    perm = DeferralPolicy(d, permanent=True, acting_policy=g.acting_policy)
    want = exact_value(P, R, g.acting_policy, exp, DeferralPolicy(d, permanent=True))
    got = exact_value(P, R, tar, exp, perm)
    assert got.value_mean == pytest.approx(want.value_mean, rel=1e-12)
    assert got.defer_frequency == pytest.approx(want.defer_frequency, rel=1e-12)
    mc = evaluate(env, tar, exp, perm, n_episodes=1000, seed=5)
    assert abs(mc.value_mean - got.value_mean) < 1.75 * mc.value_se2


def test_evaluate_many_keeps_rules_with_equal_decisions_and_other_actors_apart(toy):
    env, tar, exp, data, P, R, g = toy
    bare = DeferralPolicy(g.probabilities, g.decisions)
    many = evaluate_many(env, tar, exp, [bare, g, bare], n_episodes=200, seed=3)
    assert many[0].value_mean == many[2].value_mean != many[1].value_mean
    for pol, res in zip([bare, g], many[:2], strict=True):
        np.testing.assert_array_equal(res.returns, evaluate(env, tar, exp, pol, n_episodes=200, seed=3).returns)


@pytest.mark.parametrize("path", ["loop", "vector"])
def test_trajectory_records_follow_the_acting_policy(toy, path):
    env, tar, exp, data, P, R, g = toy
    where = env if path == "loop" else VEC_ID
    rec = rollouts(where, tar, exp, g, n_episodes=50, seed=2)
    bare = DeferralPolicy(g.probabilities, g.decisions)
    oracle = rollouts(where, g.acting_policy, exp, bare, n_episodes=50, seed=2)
    for k in ("rewards", "deferred", "observations"):
        np.testing.assert_array_equal(rec[k], oracle[k])
    assert not np.array_equal(
        rec["observations"], rollouts(where, tar, exp, bare, n_episodes=50, seed=2)["observations"]
    )


def test_disagreement_defer_compares_the_acting_policys_greedy_action(toy):
    env, tar, exp, data, P, R, g = toy
    clone = ExpertClone().fit(data, tar, exp).acting_policy
    rule = DisagreementDefer(acting_policy=clone).fit(data, tar, exp)
    greedy = clone.table.argmax(-1)
    want = np.zeros((15, 8), dtype=bool)
    for t in range(15):
        for s in range(8):
            best = exp.table[t, s].max()
            want[t, s] = exp.table[t, s, greedy[t, s]] < best - 1e-12
    np.testing.assert_array_equal(rule.decisions, want)
    assert rule.acting_policy is clone and rule.params == {"acting_policy": "expert-clone"}
    assert DisagreementDefer().fit(data, tar, exp).acting_policy is None
    with pytest.raises(TypeError, match="acting_policy must be a TabularPolicy"):
        DisagreementDefer(acting_policy=clone.table)
    with pytest.raises(ValueError, match="acting_policy has shape"):
        DisagreementDefer(acting_policy=TabularPolicy(np.full((15, 7, 2), 0.5))).fit(data, tar, exp)


def test_helpers_return_the_target_without_an_acting_policy(toy):
    env, tar, exp, data, P, R, g = toy
    bare = DeferralPolicy(g.probabilities, g.decisions)
    assert acting_table(bare, tar.table) is tar.table
    assert acting_table(g.decisions, tar.table) is tar.table
    assert acting_policy_of(bare, tar) is tar and acting_policy_of(g, tar) is g.acting_policy
    np.testing.assert_array_equal(acting_table(g, tar.table), g.acting_policy.table)
    with pytest.raises(ValueError, match="acting_policy has shape"):
        acting_table(g, tar.table[:, :7])
    refuse_acting_policy(bare, "this code")
    with pytest.raises(ValueError, match="this code does not support a deferral policy with its own acting_policy"):
        refuse_acting_policy(g, "this code")


def test_constructor_equality_and_repr(toy):
    env, tar, exp, data, P, R, g = toy
    with pytest.raises(TypeError, match="acting_policy must be a TabularPolicy or None"):
        DeferralPolicy(g.probabilities, acting_policy=g.acting_policy.table)
    with pytest.raises(ValueError, match=r"acting_policy covers \(T, S\) = \(15, 8\) but the rule has \(15, 7\)"):
        DeferralPolicy(g.probabilities[:, :7], acting_policy=g.acting_policy)
    bare = DeferralPolicy(g.probabilities, g.decisions, method=g.method, params=g.params, arrays=g.arrays)
    assert bare != g and "acting_policy='Mozannar-recommender'" in repr(g) and "acting" not in repr(bare)
    other = TabularPolicy(np.roll(g.acting_policy.table, 1, axis=-1), name=g.acting_policy.name)
    same_but = DeferralPolicy(g.probabilities, g.decisions, method=g.method, params=g.params, acting_policy=other)
    assert same_but != g


def test_evaluation_refuses_an_acting_policy_of_the_wrong_shape(toy):
    env, tar, exp, data, P, R, g = toy

    class Rule:  # duck-typed rules may carry an acting policy too
        decisions = np.zeros((15, 8), dtype=bool)
        acting_policy = TabularPolicy(np.full((15, 7, 2), 0.5))

        def defer(self, obs, t):
            return False

    with pytest.raises(ValueError, match="deferral_policy.acting_policy.table covers 7 states but the env has 8"):
        evaluate(env, tar, exp, Rule(), n_episodes=2)
    with pytest.raises(ValueError, match="policy tables must have shape"):
        exact_value(P, R, tar, exp, DeferralPolicy(np.zeros((15, 7)), acting_policy=Rule.acting_policy))


def test_file_versions(toy, tmp_path):
    env, tar, exp, data, P, R, g = toy
    assert POLICY_FORMAT_VERSION == 3
    arrays = {"probabilities": g.probabilities, "decisions": g.decisions}
    v2 = save_npz(tmp_path / "v2", arrays, {"permanent": False}, kind="sltd.DeferralPolicy", version=2)
    assert DeferralPolicy.load(v2).acting_policy is None  # before version 3 the target acts
    lone = save_npz(tmp_path / "lone", arrays, {"acting_policy": "x"}, kind="sltd.DeferralPolicy", version=3)
    with pytest.raises(ValueError, match="acting_policy and acting_table must come together"):
        DeferralPolicy.load(lone)
    bad = {**arrays, "acting_table": np.full((15, 8, 2), 0.7)}
    path = save_npz(tmp_path / "bad", bad, {"acting_policy": "x"}, kind="sltd.DeferralPolicy", version=3)
    with pytest.raises(ValueError, match="is corrupt"):
        DeferralPolicy.load(path)
    name = save_npz(
        tmp_path / "name",
        {**arrays, "acting_table": g.acting_policy.table},
        {"acting_policy": 3},
        kind="sltd.DeferralPolicy",
        version=3,
    )
    with pytest.raises(ValueError, match="acting_policy must be a name"):
        DeferralPolicy.load(name)
