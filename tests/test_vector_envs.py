"""Every env with a native vector_entry_point: shapes, seeding, autoreset, and its model."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from tests.conftest import ENV_IDS

VECTOR_IDS = [i for i in ENV_IDS if gym.spec(i).vector_entry_point is not None]


def make(env_id, n=4, **kw):
    return gym.make_vec(env_id, num_envs=n, vectorization_mode="vector_entry_point", **kw)


def run(env_id, seed, n_steps=30):
    envs = make(env_id)
    obs, info = envs.reset(seed=seed)
    rng = np.random.default_rng(seed + 500)
    out = [obs.tolist()]
    for _ in range(n_steps):
        a = rng.integers(0, envs.single_action_space.n, size=envs.num_envs) + envs.single_action_space.start
        obs, r, term, trunc, info = envs.step(a)
        out.append((np.asarray(obs).tolist(), r.tolist(), term.tolist(), trunc.tolist(), info["t"].tolist()))
    envs.close()
    return out


@pytest.mark.parametrize("env_id", VECTOR_IDS)
def test_vector_env_basics(env_id):
    envs = make(env_id, n=3)
    single = gym.make(env_id)
    assert envs.single_observation_space == single.observation_space
    assert envs.single_action_space == single.action_space
    obs, info = envs.reset(seed=0)
    assert len(obs) == 3 and info["t"].tolist() == [0, 0, 0]
    obs, r, term, trunc, info = envs.step(np.full(3, envs.single_action_space.start))
    assert r.shape == (3,) and term.dtype == bool and trunc.dtype == bool
    assert np.all(np.isfinite(r))
    with pytest.raises(ValueError, match="num_envs"):
        make(env_id, n=0)
    envs.close()


@pytest.mark.parametrize("env_id", VECTOR_IDS)
def test_vector_env_seeding(env_id):
    assert run(env_id, 3) == run(env_id, 3)
    assert run(env_id, 3) != run(env_id, 4)


def test_synthetic_vector_env_matches_true_model():
    env = gym.make("sltd/Synthetic-v0").unwrapped
    P, _ = env.transition_model()
    envs = make("sltd/Synthetic-v0", n=2000)
    obs, info = envs.reset(seed=1)
    rng = np.random.default_rng(1001)
    counts = np.zeros_like(P)
    for _ in range(15):
        t = info["t"]
        a = rng.integers(0, 2, size=envs.num_envs)
        nxt, _, _, trunc, info = envs.step(a)
        np.add.at(counts, (t, obs, a, nxt), 1)
        obs = nxt
    assert trunc.all()
    # Pooled chi-square over well-visited cells.
    stat = dof = 0
    for t, s, a in zip(*np.nonzero(counts.sum(-1) >= 30), strict=True):
        n = counts[t, s, a]
        sup = P[t, s, a] > 0
        assert np.all(n[~sup] == 0)
        if sup.sum() > 1:
            e = n.sum() * P[t, s, a, sup]
            stat += ((n[sup] - e) ** 2 / e).sum()
            dof += sup.sum() - 1
    from scipy import stats

    assert dof > 50 and stats.chi2.sf(stat, dof) > 1e-3
    # NEXT_STEP autoreset: the call after truncation resets to state 0 at t = 0 with zero reward.
    obs, r, term, trunc, info = envs.step(np.zeros(envs.num_envs, dtype=int))
    assert np.all(obs == 0) and np.all(info["t"] == 0) and np.all(r == 0) and not trunc.any()
