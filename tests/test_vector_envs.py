"""Every env with a native vector_entry_point: shapes, seeding, autoreset, and its model."""

from __future__ import annotations

import inspect

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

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
    with pytest.raises(ValueError, match="num_envs must be a positive integer, got 0"):
        make(env_id, n=0)
    envs.close()


@pytest.mark.parametrize("env_id", VECTOR_IDS)
def test_vector_env_seeding(env_id):
    assert run(env_id, 3) == run(env_id, 3)
    assert run(env_id, 3) != run(env_id, 4)


def _pooled_chi2(counts: np.ndarray, P: np.ndarray) -> tuple[float, int]:
    """(p-value, dof) of the pooled chi-square of next-state counts against P, over cells seen >= 30 times.

    A count where P says "impossible" rejects outright (p-value 0).
    """
    from scipy import stats

    stat = dof = 0
    for t, s, a in zip(*np.nonzero(counts.sum(-1) >= 30), strict=True):
        n = counts[t, s, a]
        sup = P[t, s, a] > 0
        if np.any(n[~sup] > 0):
            return 0.0, dof
        if sup.sum() > 1:
            e = n.sum() * P[t, s, a, sup]
            stat += ((n[sup] - e) ** 2 / e).sum()
            dof += sup.sum() - 1
    return float(stats.chi2.sf(stat, dof)), int(dof)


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
    p_value, dof = _pooled_chi2(counts, P)
    assert dof > 50 and p_value > 1e-3
    # Power: the same counts reject a slightly wrong model, the drift window one step late
    # (P[t - 1] at step t) or early (P[t + 1]), and the model without drift (P[0] throughout).
    late = np.concatenate([P[:1], P[:-1]])
    early = np.concatenate([P[1:], P[-1:]])
    for name, wrong in (("late", late), ("early", early), ("no drift", np.broadcast_to(P[:1], P.shape))):
        assert _pooled_chi2(counts, wrong)[0] < 1e-6, name
    # NEXT_STEP autoreset: the call after truncation resets to state 0 at t = 0 with zero reward.
    obs, r, term, trunc, info = envs.step(np.zeros(envs.num_envs, dtype=int))
    assert np.all(obs == 0) and np.all(info["t"] == 0) and np.all(r == 0) and not trunc.any()


# --- the shared checks of BatchVectorEnv ------------------------------------------------
REPLICA_IDS = [i for i in VECTOR_IDS if "replicas" in make(i, n=1).unwrapped.reset_options]


def test_every_native_vector_env_is_a_batch_vector_env():
    from sltd_envs.core.vector import BatchVectorEnv

    assert all(isinstance(make(i, n=1).unwrapped, BatchVectorEnv) for i in VECTOR_IDS)
    assert "sltd/Synthetic-v0" not in REPLICA_IDS  # its steps draw per sub-env: no common days


@pytest.mark.parametrize("env_id", VECTOR_IDS)
def test_vector_env_bad_constructor_arguments(env_id):
    horizon = gym.spec(env_id).max_episode_steps
    for bad in (0, -2, 1.5, True, "3"):
        with pytest.raises(ValueError, match="num_envs must be a positive integer"):
            make(env_id, n=bad)
    for bad in (0, horizon + 1, 2.5):
        with pytest.raises(ValueError, match=rf"max_episode_steps must be an integer in \[1, {horizon}\]"):
            make(env_id, max_episode_steps=bad)
    with pytest.raises(ValueError, match="render_mode must be None for the vector env"):
        make(env_id, render_mode="ansi")
    if "autoreset_mode" in inspect.signature(type(make(env_id, n=1).unwrapped)).parameters:
        with pytest.raises(ValueError, match="autoreset_mode must be NEXT_STEP or SAME_STEP"):
            make(env_id, autoreset_mode=AutoresetMode.DISABLED)
    assert make(env_id, n=2, max_episode_steps=3).unwrapped.max_episode_steps == 3


@pytest.mark.parametrize("env_id", VECTOR_IDS)
def test_vector_env_refuses_bad_actions_alike(env_id):
    envs = make(env_id, n=3)
    envs.reset(seed=0)
    start, n_actions = int(envs.single_action_space.start), int(envs.single_action_space.n)
    for bad in (np.full(2, start), np.full(3, start + n_actions), np.full(3, start - 1), np.full((3, 1), start)):
        with pytest.raises(ValueError, match="are not in"):
            envs.step(bad)
    # Floats are refused even when whole (a float array is a caller's bug, not an action).
    for bad in (np.full(3, float(start)), np.full(3, start + 0.5), np.zeros(3, dtype=bool)):
        with pytest.raises(ValueError, match=r"actions must be integers, got dtype .* \(not in"):
            envs.step(bad)
    envs.step([start] * 3)  # any integer sequence is fine
    envs.step(np.full(3, start, dtype=np.int32))


@pytest.mark.parametrize("env_id", REPLICA_IDS)
def test_vector_env_reset_options_and_replicas(env_id):
    envs = make(env_id, n=4)
    with pytest.raises(ValueError, match=r"unknown reset options \['nope'\]; expected some of \[.*'replicas'\]"):
        envs.reset(options={"nope": 1})
    for bad in (3, 0, -2, 1.5, True, "2"):
        with pytest.raises(ValueError, match=r"options\['replicas'\] must be a positive integer dividing num_envs=4"):
            envs.reset(options={"replicas": bad})
    lone, _ = make(env_id, n=2).reset(seed=5)
    for r in (2, np.int64(2)):
        obs, _ = envs.reset(seed=5, options={"replicas": r})
        np.testing.assert_array_equal(obs[:2], lone)
        np.testing.assert_array_equal(obs[2:], lone)
    obs, _ = envs.reset(seed=5, options={"replicas": 4})
    assert all(np.array_equal(o, obs[0]) for o in obs)
