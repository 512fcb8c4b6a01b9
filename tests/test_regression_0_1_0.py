"""Seeded outputs of sltd 0.1.0, kept as a regression check for refactors.

``tests/data/golden_0_1_0.npz`` was written by :func:`snapshot` on the 0.1.0 tree (commit
e6344e6), before the code was reorganised (one sampler, one rollout core, one file format
module, ...). The reorganisation promised the same bits for the same seed: integer and
boolean outputs (observations, actions, decisions) must match exactly, float outputs to
1e-12 relative (exact on the machine that wrote the file; the slack only absorbs a
different CPU's summation order).
"""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import sltd_envs  # noqa: F401
from agents import SLTD, AugmentedMDP, DeferralPolicy, MadrasDefer, MozannarDefer, collect, evaluate, evaluate_many

GOLDEN = Path(__file__).parent / "data" / "golden_0_1_0.npz"
#: 0.2.0 changed three defaults on purpose (issue 12): SLTD's and the Augmented-MDP's reward
#: model follows the dataset's ``reward_inputs`` (Synthetic declares ``"state"``) and its
#: categorical prior is centred on the state's pooled rewards, and the Augmented-MDP no longer
#: knows the expert (``expert_model="none"``). The golden values pin 0.1.0's behaviour, which
#: these explicit options still reproduce bit for bit.
OLD_REWARD_MODEL = {"reward_inputs": "state_action", "reward_prior": "perks"}


def snapshot() -> dict[str, np.ndarray]:
    """Cheap seeded outputs: collect (both paths), evaluate, evaluate_many, SLTD and baseline fits."""
    out: dict[str, np.ndarray] = {}
    rng = np.random.default_rng(123)
    for key, env_id, n in (("syn", "sltd/Synthetic-v0", 60), ("dia", "sltd/DiabetesDrift-v0", 12)):
        env = gym.make(env_id)
        u = env.unwrapped
        tar, exp = u.target_policy, u.expert_policy
        for vec in (None, False):
            d = collect(env, exp, n, seed=3, vectorized=vec, batch_size=25)
            for name in ("observations", "actions", "rewards", "terminations", "truncations"):
                out[f"{key}.collect.{vec}.{name}"] = np.asarray(getattr(d, name))
        T, S = tar.table.shape[:2]
        for perm in (False, True):
            g = DeferralPolicy(rng.random((T, S)), threshold=0.6, permanent=perm)
            for vec in (None, False):
                r = evaluate(env, tar, exp, g, n_episodes=n, seed=5, vectorized=vec, batch_size=25)
                out[f"{key}.eval.{perm}.{vec}"] = np.r_[r.returns, r.defer_frequency]
        rules = [
            DeferralPolicy(rng.random((T, S)), threshold=x, permanent=i == 1) for i, x in enumerate((0.3, 0.5, 0.7))
        ]
        for i, r in enumerate(evaluate_many(env, tar, exp, rules, n_episodes=10, seed=7)):
            out[f"{key}.many.{i}"] = np.r_[r.returns, r.defer_frequency]
    env = gym.make("sltd/Synthetic-v0")
    u = env.unwrapped
    data = collect(env, u.expert_policy, 200, seed=0)
    for variant in ("full", "one_step"):
        agent = SLTD(n_samples=10, n_bootstraps=2, variant=variant, sampler="numpy", seed=1, **OLD_REWARD_MODEL)
        for (c, x), g in agent.fit_grid(data, u.target_policy, u.expert_policy, [0.0, 0.5], [0.2, 0.6]).items():
            out[f"syn.sltd.{variant}.{c}.{x}.p"] = g.probabilities
            out[f"syn.sltd.{variant}.{c}.{x}.d"] = g.decisions
    for name, agent in (
        ("aug", AugmentedMDP(cost=0.1, expert_model="known", **OLD_REWARD_MODEL)),
        # 0.1.0's defaults, named: the defaults became the expert-action label and the recommender.
        ("moz", MozannarDefer(cost=0.1, label="immediate_reward", act="target", unidentified="pooled")),
        ("mad", MadrasDefer(cost=0.1, label="immediate_reward", unidentified="pooled")),
    ):
        g = agent.fit(data, u.target_policy, u.expert_policy)
        out[f"syn.{name}.p"] = g.probabilities
        out[f"syn.{name}.d"] = g.decisions
    return out


@pytest.fixture(scope="module")
def now() -> dict[str, np.ndarray]:
    return snapshot()


def test_every_output_of_0_1_0_is_reproduced(now):
    with np.load(GOLDEN, allow_pickle=False) as npz:
        golden = {k: npz[k] for k in npz.files}
    assert sorted(now) == sorted(golden)
    for key, want in golden.items():
        got = now[key]
        assert got.shape == want.shape and got.dtype == want.dtype, key
        if want.dtype.kind in "biu":
            np.testing.assert_array_equal(got, want, err_msg=key)
        else:
            np.testing.assert_allclose(got, want, rtol=1e-12, atol=0, err_msg=key)
