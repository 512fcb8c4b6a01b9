"""Minari export/import round trips."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest

from agents import collect

minari = pytest.importorskip("minari")


@pytest.fixture(autouse=True)
def minari_home(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))


def test_round_trip_synthetic():
    from agents.interop.minari import from_minari, to_minari

    env = gym.make("sltd/Synthetic-v0")
    data = collect(env, env.unwrapped.expert_policy, n_episodes=6, seed=2)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # Minari's advice on author/permalink fields
        ds = to_minari(data, "sltd/synthetic-expert-v0", author="tests", description="round trip")
    assert ds.total_episodes == 6 and ds.total_steps == data.n_transitions
    back = from_minari("sltd/synthetic-expert-v0", horizon=15)
    assert back == data
    assert back.metadata["env_id"] == "sltd/Synthetic-v0"
    # Loading from a MinariDataset object works too, and the horizon defaults from infos["t"].
    assert from_minari(ds).horizon == 15


def test_load_foreign_dataset_without_step_info():
    from minari.data_collector import EpisodeBuffer

    from agents.interop.minari import from_minari

    rng = np.random.default_rng(0)
    buffers = [
        EpisodeBuffer(
            id=i,
            observations=rng.integers(0, 8, size=5),
            actions=rng.integers(0, 2, size=4),
            rewards=[1.0] * 4,
            terminations=[False] * 4,
            truncations=[False, False, False, True],
        )
        for i in range(3)
    ]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        minari.create_dataset_from_buffers(
            "test/foreign-v0",
            buffers,
            observation_space=gym.spaces.Discrete(8),
            action_space=gym.spaces.Discrete(2),
            author="tests",
            description="foreign",
        )
    data = from_minari("test/foreign-v0")
    assert data.n_episodes == 3 and data.horizon == 4
    np.testing.assert_array_equal(data.timesteps, np.tile(np.arange(4), 3))
