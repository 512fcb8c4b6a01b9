"""Checks every registered sltd env must pass (Gymnasium's tests/envs/test_envs.py style)."""

from __future__ import annotations

import copy
import pickle

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import sltd_envs
from tests.conftest import ENV_IDS


def rollout(env: gym.Env, seed: int | None, n_steps: int = 40, action_seed: int = 0) -> list:
    """Observations and rewards of a uniform-random rollout, restarting on episode end."""
    rng = np.random.default_rng(action_seed)
    obs, info = env.reset(seed=seed)
    out = [("reset", np.asarray(obs).tolist(), info.get("t"))]
    for _ in range(n_steps):
        a = int(rng.integers(env.action_space.n)) + int(env.action_space.start)
        obs, r, term, trunc, info = env.step(a)
        out.append((np.asarray(obs).tolist(), float(r), term, trunc, info.get("t")))
        if term or trunc:
            obs, info = env.reset()
            out.append(("reset", np.asarray(obs).tolist(), info.get("t")))
    return out


def test_registry_is_populated():
    assert "sltd/Synthetic-v0" in ENV_IDS
    assert all(i in gym.registry for i in ENV_IDS)
    env = gym.make("sltd_envs:sltd/Synthetic-v0")  # the module-qualified form works too
    assert env.spec.id == "sltd/Synthetic-v0"


def test_check_env(env_id):
    check_env(gym.make(env_id).unwrapped, skip_render_check=True)
    check_env(gym.make(env_id), skip_render_check=True)


def test_sb3_check_env(env_id):
    sb3_checker = pytest.importorskip("stable_baselines3.common.env_checker")
    sb3_checker.check_env(gym.make(env_id), warn=True)


def test_same_seed_same_trajectory(env_id):
    assert rollout(gym.make(env_id), seed=123) == rollout(gym.make(env_id), seed=123)


def test_different_seeds_differ(env_id):
    runs = {str(rollout(gym.make(env_id), seed=s, n_steps=60)) for s in range(4)}
    assert len(runs) > 1, "the env ignores reset(seed=...)"


@pytest.mark.parametrize("copier", [copy.deepcopy, lambda e: pickle.loads(pickle.dumps(e))])
def test_copy_round_trip_continues_identically(env_id, copier):
    env = gym.make(env_id)
    env.reset(seed=7)
    env.step(env.action_space.start)
    twin = copier(env)
    for _ in range(5):
        a = env.action_space.start
        out_a, out_b = env.step(a), twin.step(a)
        assert np.array_equal(out_a[0], out_b[0])
        assert out_a[1:4] == out_b[1:4]
        assert out_a[4]["t"] == out_b[4]["t"]


def test_public_attributes(env_id):
    env = gym.make(env_id)
    u = env.unwrapped
    obs, info = env.reset(seed=0)
    assert info["t"] == 0
    assert isinstance(u.horizon, int) and u.horizon >= 1
    assert env.spec.max_episode_steps == u.horizon
    n_actions = env.action_space.n
    for pol in (u.target_policy, u.expert_policy):
        p = pol.action_probs(obs, 0)
        assert p.shape == (n_actions,)
        assert np.isclose(p.sum(), 1.0) and np.all(p >= 0)
        if hasattr(pol, "table"):
            assert pol.table.shape == (u.horizon, env.observation_space.n, n_actions)
    obs, _, _, _, info = env.step(env.action_space.start)
    assert info["t"] == 1


#: Envs whose docstring says "Termination: never": every episode must run the full horizon.
NEVER_TERMINATE = {"sltd/Synthetic-v0", "sltd/Synthetic-v1", "sltd/HIV-CaseI-v0", "sltd/HIV-CaseII-v0"}


def test_full_episode_truncates_at_horizon(env_id):
    env = gym.make(env_id)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    steps = 0
    while True:
        _, _, term, trunc, info = env.step(env.action_space.start + int(rng.integers(env.action_space.n)))
        steps += 1
        if term or trunc:
            break
    assert steps <= env.unwrapped.horizon
    assert info["t"] == steps
    if env_id in NEVER_TERMINATE:
        assert steps == env.unwrapped.horizon and trunc and not term
    elif trunc:
        assert steps == env.unwrapped.horizon and not term


#: What each render mode returns: an RGB frame (H, W, 3) of uint8, or a line of text.
FRAME_TYPES = {"rgb_array": np.ndarray, "ansi": str}


def test_render_modes(env_id):
    modes = gym.make(env_id).unwrapped.metadata.get("render_modes", [])
    assert modes, "every env renders in at least one mode"
    for mode in modes:
        env = gym.make(env_id, render_mode=mode)
        env.reset(seed=0)
        env.step(env.action_space.start)
        frame = env.render()
        assert isinstance(frame, FRAME_TYPES[mode])
        if mode == "rgb_array":
            assert frame.ndim == 3 and frame.shape[2] == 3 and frame.dtype == np.uint8
            assert frame.shape[0] > 50 and frame.shape[1] > 50 and frame.std() > 0  # a picture, not a blank
        else:
            assert frame.strip()
        plain = gym.make(env_id)
        plain.reset(seed=0)
        assert plain.render() is None  # no render mode: nothing drawn
    with pytest.raises(ValueError, match="render_mode must be one of"), pytest.warns(UserWarning, match="render_mode"):
        gym.make(env_id, render_mode="no-such-mode")


def test_invalid_action_raises(env_id):
    env = gym.make(env_id).unwrapped
    env.reset(seed=0)
    with pytest.raises(ValueError, match="not in"):
        env.step(env.action_space.start + env.action_space.n)


def test_tabular_models(env_id):
    u = gym.make(env_id).unwrapped
    if not hasattr(u, "transition_model"):
        pytest.skip("no true tabular model")
    P, R = u.transition_model()
    T, S, A = u.horizon, u.observation_space.n, u.action_space.n
    assert P.shape == (T, S, A, S) and R.shape == (T, S, A)
    assert np.all(P >= 0)
    np.testing.assert_allclose(P.sum(axis=-1), 1.0, atol=1e-12)
    P[...] = 0  # a copy: mutating it must not touch the env
    assert np.allclose(u.transition_model()[0].sum(axis=-1), 1.0)


def test_version_is_the_installed_distributions():
    from importlib.metadata import version

    assert sltd_envs.__version__ == version("sltd")
