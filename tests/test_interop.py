"""Minari export/import round trips."""

from __future__ import annotations

import json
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
        warnings.simplefilter("error")  # every field Minari asks for is passed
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


def _no_warnings(call, *args, **kwargs):
    """``call(*args, **kwargs)``, failing on any warning it raises."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        out = call(*args, **kwargs)
    assert [str(w.message) for w in caught] == []
    return out


@pytest.mark.parametrize("env_id", ["sltd/Synthetic-v0", None], ids=["registered", "no-env-id"])
def test_a_plain_export_raises_no_warnings(env_id):
    from agents.interop.minari import from_minari, to_minari

    env = gym.make("sltd/Synthetic-v0")
    data = collect(env, env.unwrapped.expert_policy, n_episodes=3, seed=0)
    data.metadata["env_id"] = env_id  # None: a dataset of an env without a registered spec
    ds = _no_warnings(to_minari, data, "sltd/plain-v0")
    meta = ds.storage.metadata
    assert meta["author"] == {"unknown"} and meta["author_email"] == {"unknown"}
    assert meta["code_permalink"].startswith("sltd ") and meta["algorithm_name"] == "expert"
    assert meta["description"].startswith("3 episodes (45 steps, horizon 15) of ")
    if env_id is not None:
        assert json.loads(meta["eval_env_spec"])["id"] == env_id
    assert from_minari(ds) == data


def test_overwrite_replaces_a_dataset_and_the_readme_snippet_runs_twice():
    from agents.interop.minari import from_minari, to_minari

    env = gym.make("sltd/Synthetic-v0")
    first = collect(env, env.unwrapped.expert_policy, n_episodes=4, seed=0)
    second = collect(env, env.unwrapped.target_policy, n_episodes=5, seed=1)
    for data in (first, first, second):  # the same call twice, then new data under the same id
        ds = _no_warnings(to_minari, data, "sltd/synthetic-expert-v0", author="me", overwrite=True)
        assert from_minari("sltd/synthetic-expert-v0", horizon=15) == data
    assert ds.total_episodes == 5
    assert sorted(minari.list_local_datasets()) == ["sltd/synthetic-expert-v0"]  # no backup left behind


def test_a_failed_overwrite_keeps_the_old_dataset():
    from agents.interop.minari import from_minari, to_minari

    env = gym.make("sltd/Synthetic-v0")
    data = collect(env, env.unwrapped.expert_policy, n_episodes=4, seed=0)
    to_minari(data, "sltd/kept-v0")

    def fail_midway(dataset_id, *args, **kwargs):
        minari.storage.get_dataset_path(dataset_id).joinpath("data").mkdir(parents=True)  # a half-written dataset
        raise OSError("disk full")

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(minari, "create_dataset_from_buffers", fail_midway)
        with pytest.raises(OSError, match="disk full"):
            to_minari(data.select([0, 1]), "sltd/kept-v0", overwrite=True)
        with pytest.raises(OSError, match="disk full"):
            to_minari(data, "sltd/new-v0")
    assert from_minari("sltd/kept-v0", horizon=15) == data
    assert sorted(minari.list_local_datasets()) == ["sltd/kept-v0"]  # no half-written new-v0
