"""EpisodeDataset and collect: layout, determinism, files and every bad input."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces

from agents import DATASET_FORMAT_VERSION, DeferralPolicy, EpisodeDataset, collect, exact_value
from sltd_envs.core.io import METADATA_KEY
from tests.conftest import ENV_IDS


class ContinuousToy(gym.Env):
    """A 2-d continuous-observation env with early termination, for layout tests."""

    def __init__(self):
        self.observation_space = spaces.Box(-10.0, 10.0, shape=(2,), dtype=np.float64)
        self.action_space = spaces.Discrete(3)
        self.horizon = 6

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._t = 0
        self._x = self.np_random.normal(size=2)
        return self._x.copy(), {"t": 0}

    def step(self, action):
        self._x = np.clip(self._x + (action - 1) + self.np_random.normal(size=2), -10, 10)
        self._t += 1
        terminated = bool(self._x[0] > 2.0)
        return self._x.copy(), float(-abs(self._x[0])), terminated, False, {"t": self._t}


class Uniform:
    name = "uniform"

    def __init__(self, n):
        self.n_actions = n

    def action_probs(self, obs, t):
        return np.full(self.n_actions, 1.0 / self.n_actions)


@pytest.fixture
def synthetic_data():
    env = gym.make("sltd/Synthetic-v0")
    return collect(env, env.unwrapped.expert_policy, n_episodes=20, seed=0)


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_collect_layout(env_id):
    env = gym.make(env_id)
    data = collect(env, env.unwrapped.expert_policy, n_episodes=4, seed=1)
    assert data.n_episodes == 4
    assert data.observations.shape[0] == data.n_transitions + 4  # T + 1 rows per episode
    for ep in data:
        assert len(ep.observations) == len(ep) + 1
        np.testing.assert_array_equal(ep.timesteps, np.arange(len(ep)))
        assert ep.terminations[-1] or ep.truncations[-1]
    assert data.metadata["env_id"] == env_id and data.metadata["seed"] == 1


def test_collect_is_deterministic_and_seed_sensitive():
    env = gym.make("sltd/Synthetic-v0")
    pol = env.unwrapped.expert_policy
    a = collect(env, pol, 10, seed=5)
    b = collect(gym.make("sltd/Synthetic-v0"), pol, 10, seed=5)
    c = collect(env, pol, 10, seed=6)
    assert a == b
    assert a != c


def test_collect_continuous_and_ragged_episodes():
    data = collect(ContinuousToy(), Uniform(3), n_episodes=30, seed=0)
    assert data.observations.dtype == np.float64 and data.observations.shape[1:] == (2,)
    assert len(set(data.episode_lengths.tolist())) > 1, "early termination gives ragged lengths"
    assert np.all(data.episode_lengths <= 6)
    tr = data.transitions()
    assert tr["obs"].shape == (data.n_transitions, 2)
    # next_obs of one step is obs of the next step within an episode.
    ep0 = data.episode(0)
    np.testing.assert_array_equal(tr["next_obs"][: len(ep0)], ep0.observations[1:])


def test_transitions_match_episodes(synthetic_data):
    tr = synthetic_data.transitions()
    rows = [
        (t, s, a, s2)
        for ep in synthetic_data
        for t, s, a, s2 in zip(ep.timesteps, ep.observations[:-1], ep.actions, ep.observations[1:], strict=True)
    ]
    flat = list(zip(tr["t"], tr["obs"], tr["action"], tr["next_obs"], strict=True))
    assert rows == flat


def test_select_and_bootstrap(synthetic_data):
    sub = synthetic_data.select(np.array([3, 3, 0]))
    assert sub.n_episodes == 3
    np.testing.assert_array_equal(sub.episode(0).observations, synthetic_data.episode(3).observations)
    np.testing.assert_array_equal(sub.episode(2).actions, synthetic_data.episode(0).actions)
    boot = synthetic_data.bootstrap(np.random.default_rng(0))
    assert boot.n_episodes == synthetic_data.n_episodes
    assert boot == synthetic_data.bootstrap(np.random.default_rng(0))


def test_episode_views_are_read_only(synthetic_data):
    ep = synthetic_data.episode(0)
    with pytest.raises(ValueError, match="read-only"):
        ep.actions[0] = 1


@pytest.mark.parametrize("make", ["synthetic", "continuous"])
def test_save_load_round_trip(tmp_path, make, synthetic_data):
    data = synthetic_data if make == "synthetic" else collect(ContinuousToy(), Uniform(3), 5, seed=2)
    path = data.save(tmp_path / "d")
    assert path.suffix == ".npz"
    loaded = EpisodeDataset.load(path)
    assert loaded == data
    assert loaded.metadata == data.metadata
    assert EpisodeDataset.load(tmp_path / "d") == data  # the suffix may be omitted
    with np.load(path, allow_pickle=False) as npz:  # every member reads without pickle, none is an object array
        assert all(npz[name].dtype != object for name in npz.files)
    with np.load(path, allow_pickle=False) as npz:
        meta = json.loads(str(npz[METADATA_KEY]))
    assert meta["format_version"] == DATASET_FORMAT_VERSION


def _rewrite(path, **changes):
    with np.load(path, allow_pickle=False) as npz:
        arrays = {k: npz[k] for k in npz.files}
    meta = json.loads(str(arrays[METADATA_KEY]))
    for key, value in changes.items():
        if key == "meta":
            meta.update(value)
        elif value is None:
            arrays.pop(key)
        else:
            arrays[key] = value
    arrays[METADATA_KEY] = np.array(json.dumps(meta))
    np.savez(path, **arrays)


def test_load_rejects_corrupt_files(tmp_path, synthetic_data):
    path = synthetic_data.save(tmp_path / "d.npz")
    raw = path.read_bytes()
    path.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(ValueError, match="corrupt"):
        EpisodeDataset.load(path)
    path.write_bytes(b"not a zip at all")
    with pytest.raises(ValueError, match="corrupt"):
        EpisodeDataset.load(path)
    with pytest.raises(FileNotFoundError):
        EpisodeDataset.load(tmp_path / "missing.npz")


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"meta": {"format_version": 999}}, "format version"),
        ({"meta": {"kind": "something else"}}, "not a sltd.EpisodeDataset"),
        ({"actions": None}, "missing arrays"),
        ({"rewards": "nan"}, "NaN"),
        ({"observations": "out"}, "states out of range"),
        ({"actions": "out"}, "actions out of range"),
        ({"timesteps": "out"}, "timesteps out of range"),
        ({"observations": "ragged"}, "ragged"),
        ({"rewards": "ragged"}, "ragged"),
    ],
)
def test_load_rejects_bad_content(tmp_path, synthetic_data, change, match):
    path = synthetic_data.save(tmp_path / "d.npz")
    key, value = next(iter(change.items()))
    if isinstance(value, str):
        arr = getattr(synthetic_data, key).copy()
        if value == "nan":
            arr[3] = np.nan
        elif value == "out":
            arr[2] = 99
        elif value == "ragged":
            arr = arr[:-1]
        value = arr
    _rewrite(path, **{key: value})
    with pytest.raises(ValueError, match=match):
        EpisodeDataset.load(path)


def test_constructor_rejects_bad_input(synthetic_data):
    fields = {
        n: getattr(synthetic_data, n)
        for n in ("observations", "actions", "rewards", "timesteps", "terminations", "truncations", "episode_lengths")
    }
    common = {"observation_space": spaces.Discrete(8), "action_space": spaces.Discrete(2), "horizon": 15}
    obs = fields["observations"].astype(float)
    obs[0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        EpisodeDataset(**{**fields, "observations": obs}, **common)
    with pytest.raises(ValueError, match="episode_lengths"):
        EpisodeDataset(**{**fields, "episode_lengths": np.array([0, 300])}, **common)
    with pytest.raises(TypeError, match="Discrete"):
        EpisodeDataset(**fields, **{**common, "action_space": spaces.Box(0, 1, shape=(1,))})
    with pytest.raises(ValueError, match="horizon"):
        EpisodeDataset(**fields, **{**common, "horizon": 0})


def test_collect_rejects_bad_input():
    env = gym.make("sltd/Synthetic-v0")
    with pytest.raises(ValueError, match="n_episodes"):
        collect(env, env.unwrapped.expert_policy, 0, seed=0)
    with pytest.raises(TypeError, match="action_probs"):
        collect(env, object(), 1, seed=0)
    with pytest.raises(ValueError, match="shape"):
        collect(env, Uniform(3), 1, seed=0)
    with pytest.raises(TypeError, match="Discrete action space"):
        collect(gym.make("Pendulum-v1"), Uniform(1), 1, seed=0)


def test_collect_accepts_env_id():
    env = gym.make("sltd/Synthetic-v0")
    data = collect("sltd/Synthetic-v0", env.unwrapped.target_policy, 3, seed=0)
    assert data.metadata["policy"] == "target"


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_vector_and_loop_collect_agree(env_id):
    """Both collect paths give valid datasets from the same behaviour distribution."""
    env = gym.make(env_id)
    if env.spec.vector_entry_point is None:
        pytest.skip("no vector env")
    pol = env.unwrapped.expert_policy
    vec = collect(env, pol, n_episodes=6, seed=3)
    loop = collect(env, pol, n_episodes=6, seed=3, vectorized=False)
    assert vec.metadata.get("vectorized") and not loop.metadata.get("vectorized")
    assert vec.n_episodes == loop.n_episodes == 6
    assert vec == collect(env, pol, n_episodes=6, seed=3)
    for data in (vec, loop):
        for ep in data:
            np.testing.assert_array_equal(ep.timesteps, np.arange(len(ep)))
            assert ep.terminations[-1] or ep.truncations[-1]


def _returns(d):
    return np.add.reduceat(d.rewards, np.concatenate([[0], np.cumsum(d.episode_lengths)[:-1]]))


def test_vector_collect_matches_behaviour_returns():
    """Each collect path's mean return is the expert's exact value (5.495) within 3 s.e."""
    env = gym.make("sltd/Synthetic-v0")
    u = env.unwrapped
    P, R = u.transition_model()
    exact = exact_value(P, R, u.target_policy, u.expert_policy, DeferralPolicy.always(15, 8)).value_mean
    assert exact == pytest.approx(5.495, abs=5e-4)
    for vectorized, seed in ((None, 0), (False, 1)):
        r = _returns(collect(env, u.expert_policy, n_episodes=3000, seed=seed, vectorized=vectorized))
        assert abs(r.mean() - exact) < 3 * r.std(ddof=1) / np.sqrt(r.size)
        # Power: the target's exact value (-1.793) is far outside that band.
        assert abs(r.mean() + 1.793) > 3 * r.std(ddof=1) / np.sqrt(r.size)
    with pytest.raises(ValueError, match="vector_entry_point"):
        collect(ContinuousToy(), Uniform(3), 2, seed=0, vectorized=True)


@pytest.mark.parametrize(
    ("env_id", "kwargs", "n"),
    [
        ("sltd/HIV-CaseI-v0", {"observation": "grid"}, 40),
        pytest.param("sltd/DiabetesDrift-v0", {}, 100, marks=pytest.mark.slow),
    ],
)
def test_vector_and_loop_returns_have_one_distribution(env_id, kwargs, n):
    """Two-sample Kolmogorov-Smirnov test of the two paths' returns, with a power check."""
    from scipy import stats

    env = gym.make(env_id, **kwargs)
    u = env.unwrapped
    vec = _returns(collect(env, u.expert_policy, n, seed=0))
    loop = _returns(collect(env, u.expert_policy, n, seed=1, vectorized=False))
    other = _returns(collect(env, u.target_policy, n, seed=2))
    assert stats.ks_2samp(vec, loop).pvalue > 0.01
    assert stats.ks_2samp(loop, other).pvalue < 0.05  # the test tells two policies apart


def test_from_episodes_and_concatenate_round_trip(synthetic_data):
    d = synthetic_data
    kw = {"observation_space": d.observation_space, "action_space": d.action_space, "horizon": d.horizon}
    assert EpisodeDataset.from_episodes(list(d), **kw) == d  # Episode objects
    as_dicts = [{k: getattr(ep, k).tolist() for k in ep.__dataclass_fields__} for ep in d]  # mappings of lists
    back = EpisodeDataset.from_episodes(as_dicts, **kw, metadata={"source": "test"})
    assert back == d and back.metadata == {"source": "test"}
    parts = [d.select(np.arange(0, 7)), d.select(np.arange(7, 8)), d.select(np.arange(8, d.n_episodes))]
    assert EpisodeDataset.concatenate(parts) == d
    assert EpisodeDataset.concatenate([d]) == d
    ragged = collect(ContinuousToy(), Uniform(3), n_episodes=9, seed=2)
    assert EpisodeDataset.concatenate([ragged.select(np.arange(4)), ragged.select(np.arange(4, 9))]) == ragged
    spaces_of = {"observation_space": ragged.observation_space, "action_space": ragged.action_space}
    assert EpisodeDataset.from_episodes(ragged, **spaces_of, horizon=ragged.horizon) == ragged
    with pytest.raises(ValueError, match="at least one episode"):
        EpisodeDataset.from_episodes([], **kw)
    with pytest.raises(ValueError, match="at least one dataset"):
        EpisodeDataset.concatenate([])
    with pytest.raises(ValueError, match="share their spaces and horizon"):
        EpisodeDataset.concatenate([d, ragged])


def test_box_dataset_round_trip_raises_no_warning(tmp_path):
    import warnings

    env = gym.make("sltd/HIV-CaseI-v0")
    data = collect(env, env.unwrapped.expert_policy, 2, seed=0)
    path = data.save(tmp_path / "box")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # e.g. "Box low's precision lowered by casting to float32"
        assert EpisodeDataset.load(path) == data


# --- issue 13 item 7: EpisodeDataset.from_records / to_records -----------------------------


def _rows(**changes):
    """Two episodes of logged rows, the second listed first: episode 1 (rows 0-1), episode 0 (rows 2-4)."""
    rows = {
        "episode": [1, 1, 0, 0, 0],
        "step": [0, 1, 0, 1, 2],
        "state": [2, 0, 0, 1, 2],
        "action": [1, 0, 0, 1, 0],
        "reward": [0.5, 1.0, 0.0, -1.0, 2.0],
        "next_state": [0, 1, 1, 2, 3],
        "terminated": [False, False, False, False, True],
        "truncated": [False, True, False, False, False],
    }
    for key, value in changes.items():
        if value is None:
            del rows[key]
        else:
            rows[key] = value
    return rows


def _kw(data):
    return {"observation_space": data.observation_space, "action_space": data.action_space, "horizon": data.horizon}


def test_from_records_sorts_rows_and_infers_spaces():
    data = EpisodeDataset.from_records(_rows(), metadata={"source": "log"})
    assert data.episode_lengths.tolist() == [3, 2]  # episodes by sorted id, steps in order
    assert data.observations.tolist() == [0, 1, 2, 3, 2, 0, 1]
    assert data.actions.tolist() == [0, 1, 0, 1, 0]
    assert data.rewards.tolist() == [0.0, -1.0, 2.0, 0.5, 1.0]
    assert data.terminations.tolist() == [False, False, True, False, False]
    assert data.truncations.tolist() == [False, False, False, False, True]
    assert data.observation_space == spaces.Discrete(4) and data.action_space == spaces.Discrete(2)
    assert data.horizon == 3 and data.metadata == {"source": "log"}
    # Explicit spaces and horizon win; 0/1 flags, integral float steps and string ids are accepted.
    wide = EpisodeDataset.from_records(
        _rows(
            episode=["b", "b", "a", "a", "a"],
            step=[0.0, 1.0, 0.0, 1.0, 2.0],
            terminated=[0, 0, 0, 0, 1],
        ),
        observation_space=spaces.Discrete(6),
        action_space=spaces.Discrete(3),
        horizon=10,
    )
    assert wide.observations.tolist() == data.observations.tolist()
    assert (wide.n_states, wide.n_actions, wide.horizon) == (6, 3, 10)


def test_to_records_round_trips_and_is_a_copy(synthetic_data):
    d = synthetic_data
    rec = d.to_records()
    assert list(rec) == ["episode", "step", "state", "action", "reward", "next_state", "terminated", "truncated"]
    assert all(len(v) == d.n_transitions for v in rec.values())
    assert EpisodeDataset.from_records(rec, **_kw(d)) == d
    rec["action"][:] = 0
    rec["state"][:] = 0
    assert EpisodeDataset.from_records(d.to_records(), **_kw(d)) == d  # the dataset was not touched
    renamed = d.to_records(columns={"state": "obs", "next_state": "obs2", "episode": "id"})
    assert {"obs", "obs2", "id"} <= set(renamed) and "state" not in renamed
    back = EpisodeDataset.from_records(
        renamed, columns={"state": "obs", "next_state": "obs2", "episode": "id"}, **_kw(d)
    )
    assert back == d


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_from_records_round_trips_any_row_order(synthetic_data, seed):
    d = synthetic_data
    rec = d.to_records()
    perm = np.random.default_rng(seed).permutation(d.n_transitions)
    assert EpisodeDataset.from_records({k: v[perm] for k, v in rec.items()}, **_kw(d)) == d
    # Lists instead of arrays, episode ids relabelled to other (still increasing) numbers.
    lists = {k: v[perm].tolist() for k, v in rec.items()}
    lists["episode"] = [10 * e + 7 for e in lists["episode"]]
    assert EpisodeDataset.from_records(lists, **_kw(d)) == d


def test_from_records_round_trips_ragged_and_box_episodes():
    ragged = collect(ContinuousToy(), Uniform(3), n_episodes=12, seed=4)
    assert len(set(ragged.episode_lengths.tolist())) > 1
    rec = ragged.to_records()
    assert rec["state"].shape == (ragged.n_transitions, 2)
    perm = np.random.default_rng(0).permutation(ragged.n_transitions)
    assert EpisodeDataset.from_records({k: v[perm] for k, v in rec.items()}, **_kw(ragged)) == ragged
    with pytest.raises(
        ValueError, match=rf"'state' must hold one value per row, got shape \({ragged.n_transitions}, 2\); vector"
    ):
        EpisodeDataset.from_records(rec)  # Box states need their space


def test_from_records_reads_a_pandas_dataframe(synthetic_data):
    pd = pytest.importorskip("pandas")
    d = synthetic_data
    frame = pd.DataFrame(d.to_records()).sample(frac=1.0, random_state=0)  # shuffled, index labels kept
    assert EpisodeDataset.from_records(frame, **_kw(d)) == d
    assert EpisodeDataset.from_records(frame.reset_index(drop=True), **_kw(d)) == d
    named = frame.rename(columns={"state": "s", "action": "a"})
    assert EpisodeDataset.from_records(named, columns={"state": "s", "action": "a"}, **_kw(d)) == d
    # String episode ids (an object column) sort like the numbers they spell when zero-padded.
    padded = frame.assign(episode=frame["episode"].map(lambda e: f"ep{e:03d}"))
    assert EpisodeDataset.from_records(padded, **_kw(d)) == d
    # Messages name the row by position and, where it differs, by the frame's index label.
    bad = frame.copy()
    bad.iloc[0, bad.columns.get_loc("reward")] = np.nan
    label, episode = frame.index[0], frame["episode"].iloc[0]
    with pytest.raises(ValueError, match=rf"'reward' must be finite .*: episode {episode}, row 0 \(index {label}\)"):
        EpisodeDataset.from_records(bad, **_kw(d))
    # A Box dataset as a frame with a column of arrays.
    box = collect(ContinuousToy(), Uniform(3), n_episodes=4, seed=1)
    rec = box.to_records()
    frame = pd.DataFrame({k: list(v) if v.ndim > 1 else v for k, v in rec.items()})
    assert EpisodeDataset.from_records(frame, **_kw(box)) == box


@pytest.mark.parametrize(
    ("rows", "kwargs", "match"),
    [
        (
            _rows(step=[0, 1, 0, 2, 3]),
            {},
            r"episode 0 jumps from step 0 \(row 2\) to 2 \(row 3\): steps 1..1 are missing",
        ),
        (_rows(step=[0, 1, 0, 1, 1]), {}, r"episode 0 has step 1 twice: row 3 and row 4"),
        (_rows(step=[1, 2, 0, 1, 2]), {}, r"episode 1, row 0: the episode starts at step 1, not 0"),
        (_rows(step=[0, 1, -1, 0, 1]), {}, r"episode 0, row 2: the episode starts at step -1, not 0"),
        (_rows(), {"horizon": 2}, r"episode 0, row 4: step 2 is beyond the horizon 2"),
        (_rows(), {"horizon": 0}, r"horizon must be a positive integer"),
        (
            _rows(next_state=[0, 1, 1, 0, 3]),
            {},
            r"episode 0, row 3: 'next_state' 0 at step 1 disagrees with the 'state' 2 of the next step \(row 4\)",
        ),
        (
            _rows(terminated=[False, False, True, False, True]),
            {},
            r"episode 0, row 2: 'terminated' at step 0, before the episode's last step 2 \(row 4\)",
        ),
        (
            _rows(truncated=[True, True, False, False, False]),
            {},
            r"episode 1, row 0: 'truncated' at step 0, before the episode's last step 1 \(row 1\)",
        ),
        (
            _rows(),
            {"observation_space": spaces.Discrete(3)},
            r"'next_state' 3 is outside the space Discrete\(3\).*episode 0, row 4",
        ),
        (_rows(state=[2, 0, -1, 1, 2]), {}, r"'state' -1 is outside the space Discrete\(4\).*episode 0, row 2"),
        (
            _rows(),
            {"action_space": spaces.Discrete(1)},
            r"'action' 1 is outside the space Discrete\(1\).*episode 1, row 0",
        ),
        (_rows(action=[1, 0, 0, 1, -2]), {}, r"'action' -2 is outside the space .*episode 0, row 4"),
        (_rows(state=[2, 0, 0, 1.5, 2]), {}, r"column 'state' must hold integers: episode 0, row 3 has 1.5"),
        (_rows(step=[0, 1, 0, np.nan, 2]), {}, r"column 'step' must hold integers: episode 0, row 3 has nan"),
        (
            _rows(reward=[0.5, 1.0, np.nan, -1.0, 2.0]),
            {},
            r"'reward' must be finite \(no NaN or inf\): episode 0, row 2",
        ),
        (
            _rows(reward=[0.5, np.inf, 0.0, -1.0, 2.0]),
            {},
            r"'reward' must be finite \(no NaN or inf\): episode 1, row 1",
        ),
        (_rows(reward=["a", "b", "c", "d", "e"]), {}, r"column 'reward' must be numeric"),
        (
            _rows(terminated=[0, 0, 0, 0, 2]),
            {},
            r"column 'terminated' must hold booleans \(or 0/1\): episode 0, row 4 has 2",
        ),
        (
            _rows(truncated=[0, 1, 0, 0, np.nan]),
            {},
            r"column 'truncated' must hold booleans \(or 0/1\): episode 0, row 4",
        ),
        (_rows(truncated=None), {}, r"records lack the column\(s\) \['truncated'\]"),
        (_rows(state=None, next_state=None), {}, r"lack the column\(s\) \['state', 'next_state'\]"),
        (_rows(), {"columns": {"state": "obs"}}, r"lack the column\(s\) \['obs'\].*columns= maps other names"),
        (_rows(), {"columns": {"obs": "state"}}, r"columns= has unknown key\(s\) \['obs'\]"),
        (
            _rows(),
            {"columns": {"next_state": "state"}},
            r"columns= maps two fields to the same column\(s\) \['state'\]",
        ),
        (_rows(reward=[0.5, 1.0, 0.0, -1.0]), {}, r"record columns differ in length: .*'reward': 4"),
        (_rows(reward=1.0), {}, r"column 'reward' must hold one value per row, got a scalar"),
        ({k: [] for k in _rows()}, {}, r"records hold no rows"),
        (_rows(episode=[1, 1, 0, 0, np.nan]), {}, r"episode ids \(column 'episode'\) must be finite: row 4 has nan"),
        (_rows(episode=[1, 1, "a", "a", "a"]), {}, r"must be all numbers or all strings"),
        (_rows(episode=np.array([1, 1, None, 0, 0], dtype=object)), {}, r"must be all numbers or all strings"),
    ],
)
def test_from_records_rejects_bad_rows(rows, kwargs, match):
    with pytest.raises(ValueError, match=match):
        EpisodeDataset.from_records(rows, **kwargs)


def test_from_records_rejects_wrong_types():
    with pytest.raises(TypeError, match="records must be a pandas DataFrame or a mapping of columns, got list"):
        EpisodeDataset.from_records([_rows()])
    with pytest.raises(TypeError, match="actions must come from a Discrete space"):
        EpisodeDataset.from_records(_rows(), action_space=spaces.Box(0, 1, shape=(1,)))
    with pytest.raises(TypeError, match="columns must map default column names to yours"):
        EpisodeDataset.from_records(_rows(), columns=["state"])
    box = spaces.Box(-1.0, 1.0, shape=(2,))
    with pytest.raises(ValueError, match=r"column 'state' must hold rows of shape \(2,\), got \(\)"):
        EpisodeDataset.from_records(_rows(), observation_space=box)
