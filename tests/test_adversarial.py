"""Bad inputs and faults at the public entry points: each gets a typed error that names it.

A module of its own so the count of adversarial cases can be re-run (issue "Reliability").
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.error import ResetNeeded

import sltd_envs  # noqa: F401
from agents import DeferralPolicy, collect, evaluate
from sltd_wrappers import DeferralWrapper


class _Probs:
    """A policy that returns fixed (possibly broken) probabilities."""

    def __init__(self, row):
        self.row = np.asarray(row, dtype=np.float64)
        self.n_actions = len(self.row)

    def action_probs(self, obs, t):
        return self.row


BAD_ROWS = {"nan": [np.nan, 1.0], "negative": [-0.5, 1.5], "unnormalised": [0.7, 0.7]}


@pytest.mark.parametrize("row", BAD_ROWS.values(), ids=BAD_ROWS.keys())
def test_deferral_wrapper_refuses_a_bad_expert_row(row):
    env = DeferralWrapper(gym.make("sltd/Synthetic-v0"), expert_policy=_Probs(row))
    env.reset(seed=0)
    with pytest.raises(ValueError, match="expert action_probs must be finite, >= 0 and sum to 1"):
        env.step(2)


def test_deferral_wrapper_step_before_reset_raises_reset_needed():
    env = DeferralWrapper(gym.make("sltd/Synthetic-v0"))
    with pytest.raises(ResetNeeded, match="call reset"):
        env.step(0)


@pytest.mark.parametrize("vectorized", [None, False], ids=["vector", "loop"])
@pytest.mark.parametrize("row", BAD_ROWS.values(), ids=BAD_ROWS.keys())
def test_collect_refuses_a_bad_behaviour_row(row, vectorized):
    with pytest.raises(ValueError, match="must be finite, >= 0 and sum to 1"):
        collect("sltd/Synthetic-v0", _Probs(row), 3, seed=0, vectorized=vectorized)


@pytest.mark.parametrize("vectorized", [None, False], ids=["vector", "loop"])
def test_evaluate_refuses_a_bad_target_row(vectorized):
    never = DeferralPolicy.never(15, 8)
    with pytest.raises(ValueError, match="must be finite, >= 0 and sum to 1"):
        evaluate("sltd/Synthetic-v0", _Probs([np.nan, 1.0]), _Probs([0.5, 0.5]), never, 4, vectorized=vectorized)


def test_wrapped_envs_take_the_single_env_path():
    """A spec with additional wrappers has no usable vector entry point: fall back, do not crash."""
    env = DeferralWrapper(gym.make("sltd/Synthetic-v0"))
    assert env.spec.additional_wrappers
    u = env.unwrapped
    uniform = _Probs(np.full(3, 1 / 3))
    data = collect(env, uniform, 5, seed=0)
    assert data.n_episodes == 5 and data.n_actions == 3
    result = evaluate(env, _Probs([0.5, 0.5]), u.expert_policy, DeferralPolicy.never(15, 8), 4, seed=0)
    assert result.n_episodes == 4 and result.defer_frequency == 0.0


@pytest.mark.parametrize("vectorized", [None, False], ids=["vector", "loop"])
@pytest.mark.parametrize(
    ("shape", "message"),
    [
        ((28, 100), "deferral_policy.decisions has horizon 28 but the env's horizon is 15"),
        ((5, 8), "deferral_policy.decisions has horizon 5 but the env's horizon is 15"),
        ((15, 4), "deferral_policy.decisions covers 4 states but the env has 8"),
        ((15, 100), "deferral_policy.decisions covers 100 states but the env has 8"),
    ],
)
def test_evaluate_refuses_a_rule_of_another_shape(shape, message, vectorized):
    u = gym.make("sltd/Synthetic-v0").unwrapped
    rule = DeferralPolicy(np.zeros(shape))
    with pytest.raises(ValueError, match=message):
        evaluate("sltd/Synthetic-v0", u.target_policy, u.expert_policy, rule, 4, vectorized=vectorized)


def test_evaluate_many_refuses_a_rule_of_another_shape():
    from agents import evaluate_many

    u = gym.make("sltd/DiabetesDrift-v0").unwrapped
    rules = [DeferralPolicy.never(96, 13), DeferralPolicy.never(15, 8)]
    with pytest.raises(ValueError, match="deferral_policy.decisions has horizon 15 but the env's horizon is 96"):
        evaluate_many("sltd/DiabetesDrift-v0", u.target_policy, u.expert_policy, rules, 4)


@pytest.mark.parametrize("vectorized", [None, False], ids=["vector", "loop"])
def test_evaluate_refuses_policy_tables_of_another_env(vectorized):
    from sltd_envs.core import TabularPolicy

    u = gym.make("sltd/Synthetic-v0").unwrapped
    wrong = TabularPolicy(np.full((15, 13, 2), 0.5))
    with pytest.raises(ValueError, match="target_policy.table covers 13 states but the env has 8"):
        evaluate("sltd/Synthetic-v0", wrong, u.expert_policy, DeferralPolicy.never(15, 8), 4, vectorized=vectorized)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"stall": -0.1}, "SyntheticParams.stall must be a probability in"),
        ({"corridor_fall": float("nan")}, "SyntheticParams.corridor_fall must be a probability in"),
        ({"trap_escape": (0.5, 1.5)}, "SyntheticParams.trap_escape must be a probability in"),
        ({"trap_escape": (0.5,)}, "SyntheticParams.trap_escape must be a pair of probabilities"),
        ({"window": (12, 5)}, r"SyntheticParams.window must be integer steps \(first, last\)"),
        ({"window": (5, 15)}, r"SyntheticParams.window must be integer steps"),
        ({"window": (5.0, 12)}, r"SyntheticParams.window must be integer steps"),
        ({"stall": 0.8, "corridor_fall": 0.3}, r"SyntheticParams.stall \+ corridor_fall must be <= 1"),
    ],
)
def test_synthetic_params_are_validated(kwargs, message):
    from sltd_envs.synthetic.model import SyntheticParams

    with pytest.raises(ValueError, match=message):
        SyntheticParams(**kwargs)


@pytest.mark.parametrize("flag", ["False", "no", 0, 1.0, None])
@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda v: gym.make("sltd/DiabetesDrift-v0", drift=v), "drift must be a bool"),
        (lambda v: gym.make("sltd/HIV-CaseI-v0", mutation=v), "mutation must be a bool"),
        (lambda v: gym.make("sltd/DiabetesDrift-v0").reset(seed=0, options={"drift": v}), r"options\['drift'\] must"),
        (
            lambda v: gym.make_vec("sltd/DiabetesDrift-v0", 2, vectorization_mode="vector_entry_point").reset(
                seed=0, options={"drift": v}
            ),
            r"options\['drift'\] must be a bool",
        ),
    ],
    ids=["drift", "mutation", "reset-drift", "vector-reset-drift"],
)
def test_boolean_flags_refuse_strings_and_numbers(make, message, flag):
    with pytest.raises(TypeError, match=message):
        make(flag)


def test_diabetes_concentrations_stay_non_negative_under_maximum_insulin_and_termination_is_final():
    env = gym.make("sltd/DiabetesDrift-v0").unwrapped
    env.reset(seed=0)
    top = env.action_space.n - 1
    for _ in range(env.horizon):
        _, _, terminated, _, _ = env.step(top)
        assert env._sim.x.min() >= 0.0
        if terminated:
            break
    assert terminated, "maximum insulin should end the day in severe hypoglycaemia"
    with pytest.raises(RuntimeError, match=r"the episode terminated \(severe glucose\); call reset\(\)"):
        env.step(0)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"max_steps": 0}, "max_steps must be a positive integer, got 0"),
        ({"max_steps": -3}, "max_steps must be a positive integer, got -3"),
        ({"batch_size": 0}, "batch_size must be a positive integer, got 0"),
    ],
)
def test_collect_refuses_bad_step_caps_and_batch_sizes(kwargs, message):
    u = gym.make("sltd/Synthetic-v0").unwrapped
    with pytest.raises(ValueError, match=message):
        collect("sltd/Synthetic-v0", u.expert_policy, 3, seed=0, **kwargs)


def test_evaluate_refuses_a_zero_batch_size():
    u = gym.make("sltd/Synthetic-v0").unwrapped
    with pytest.raises(ValueError, match="batch_size must be a positive integer, got 0"):
        evaluate("sltd/Synthetic-v0", u.target_policy, u.expert_policy, DeferralPolicy.never(15, 8), 4, batch_size=0)


# --- items 6 (dataset files), 8 (dataset layout) and 11 (Minari) ------------------------------


def _dataset_fields(**changes):
    """The arguments of a valid 3-episode synthetic EpisodeDataset (lengths 2, 3, 1), with changes."""
    from gymnasium import spaces

    fields = {
        "observations": np.array([0, 1, 2, 0, 1, 2, 3, 4, 5]),
        "actions": np.array([0, 1, 0, 1, 0, 1]),
        "rewards": np.zeros(6),
        "timesteps": np.array([0, 1, 0, 1, 2, 0]),
        "terminations": np.array([False, True, False, False, False, False]),
        "truncations": np.array([False, False, False, False, True, True]),
        "episode_lengths": np.array([2, 3, 1]),
        "observation_space": spaces.Discrete(8),
        "action_space": spaces.Discrete(2),
        "horizon": 15,
    }
    return {**fields, **changes}


def test_the_dataset_fixture_is_valid():
    from agents import EpisodeDataset

    assert EpisodeDataset(**_dataset_fields()).n_episodes == 3


EMPTY = {
    "observations": np.zeros(0, int),
    **{k: np.zeros(0) for k in ("actions", "rewards", "timesteps", "terminations", "truncations", "episode_lengths")},
}


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        (EMPTY, "an EpisodeDataset needs at least one episode; this one is empty"),
        ({"horizon": 15.5}, "horizon must be a positive integer, got 15.5"),
        ({"horizon": 15.0}, "horizon must be a positive integer, got 15.0"),
        ({"horizon": "15"}, "horizon must be a positive integer, got '15'"),
        ({"horizon": True}, "horizon must be a positive integer, got True"),
        ({"horizon": 0}, "horizon must be a positive integer, got 0"),
        (
            {"terminations": np.array([True, False, False, False, False, False])},
            "terminations end episode 0 at step 0, before its last step 1",
        ),
        (
            {"terminations": np.array([False, False, False, True, False, False])},
            "terminations end episode 1 at step 1, before its last step 2",
        ),
        (
            {"truncations": np.array([False, False, True, False, True, True])},
            "truncations end episode 1 at step 0, before its last step 2",
        ),
        (
            {"timesteps": np.array([1, 2, 0, 1, 2, 0])},
            r"timesteps must count 0, 1, ... within each episode: episode 0 has t=1 at step 0",
        ),
        (
            {"timesteps": np.array([0, 1, 0, 0, 1, 0])},
            r"timesteps must count 0, 1, ... within each episode: episode 1 has t=0 at step 1",
        ),
        (
            {"timesteps": np.array([0, 1, 2, 3, 4, 5])},  # one count running across episodes
            r"timesteps must count 0, 1, ... within each episode: episode 1 has t=2 at step 0",
        ),
        (
            {"timesteps": np.array([0, 1, 0, 1, 2, 4])},
            r"timesteps must count 0, 1, ... within each episode: episode 2 has t=4 at step 0",
        ),
    ],
    ids=[
        "empty",
        "horizon-15.5",
        "horizon-float",
        "horizon-str",
        "horizon-bool",
        "horizon-0",
        "terminated-first-step",
        "terminated-mid-episode",
        "truncated-mid-episode",
        "t-starts-at-1",
        "t-repeats",
        "t-runs-across-episodes",
        "t-skips",
    ],
)
def test_episode_dataset_refuses_data_that_breaks_its_layout(changes, message):
    from agents import EpisodeDataset

    with pytest.raises(ValueError, match=message):
        EpisodeDataset(**_dataset_fields(**changes))


def _rewrite_dataset(path, meta=None, **arrays):
    """Rewrite a saved dataset with some metadata keys or arrays replaced (``...`` deletes a key)."""
    import json

    from sltd_envs.core.io import METADATA_KEY

    with np.load(path, allow_pickle=False) as npz:
        members = {k: npz[k] for k in npz.files}
    header = json.loads(str(members[METADATA_KEY]))
    for key, value in (meta or {}).items():
        if value is ...:
            header.pop(key)
        else:
            header[key] = value
    members.update(arrays)
    members[METADATA_KEY] = np.array(json.dumps(header))
    np.savez(path, **members)


def _corrupt_file(path):
    """The start of every message about a corrupt dataset file: the file's name."""
    import re

    return rf"^{re.escape(str(path))} is corrupt: "


BOX = {"type": "Box", "shape": [2], "low": [0.0, 0.0], "high": [1.0, 1.0], "dtype": "float64"}


@pytest.mark.parametrize(
    ("meta", "message"),
    [
        ({"horizon": "abc"}, "bad metadata 'horizon': horizon must be a positive integer, got 'abc'"),
        ({"horizon": 15.5}, "bad metadata 'horizon': horizon must be a positive integer, got 15.5"),
        ({"horizon": None}, "bad metadata 'horizon': horizon must be a positive integer, got None"),
        ({"horizon": -1}, "bad metadata 'horizon': horizon must be a positive integer, got -1"),
        ({"horizon": ...}, "its metadata has no 'horizon'"),
        ({"metadata": [1, 2]}, "bad metadata 'metadata': must be a JSON object, got list"),
        ({"metadata": "env"}, "bad metadata 'metadata': must be a JSON object, got str"),
        ({"observation_space": ...}, "its metadata has no 'observation_space'"),
        ({"observation_space": [8]}, "bad metadata 'observation_space': a space description must be a JSON object"),
        ({"observation_space": "Discrete(8)"}, "bad metadata 'observation_space': a space description must be a JSON"),
        ({"observation_space": {"type": "Discrete"}}, "bad metadata 'observation_space': malformed space description"),
        ({"observation_space": {"type": "Discrete", "n": "8"}}, "Discrete n must be a positive integer, got '8'"),
        ({"observation_space": {"type": "Discrete", "n": 8.5}}, "Discrete n must be a positive integer, got 8.5"),
        ({"observation_space": {"type": "Discrete", "n": 0}}, "Discrete n must be a positive integer, got 0"),
        ({"observation_space": {"type": "Discrete", "n": 8, "start": 0.5}}, "Discrete start must be an integer"),
        ({"observation_space": {"type": "Graph"}}, "bad metadata 'observation_space': unknown space type 'Graph'"),
        ({"observation_space": {**BOX, "shape": "2"}}, "Box shape must be a list of sizes, got '2'"),
        ({"observation_space": {**BOX, "shape": [-2]}}, "Box shape entry must be a non-negative integer, got -2"),
        ({"observation_space": {**BOX, "low": [0.0]}}, "bad metadata 'observation_space': malformed space"),
        ({"observation_space": {**BOX, "low": [2.0, 2.0]}}, "low values must be less than or equal to high"),
        ({"observation_space": {**BOX, "dtype": "U3"}}, "Invalid Box dtype"),
        ({"observation_space": {**BOX, "dtype": "nope"}}, "bad metadata 'observation_space': malformed space"),
        ({"action_space": BOX}, "bad metadata 'action_space': actions must come from a Discrete space, got Box"),
        ({"action_space": {"type": "Discrete", "n": True}}, "Discrete n must be a positive integer, got True"),
    ],
)
def test_dataset_load_refuses_bad_metadata_naming_file_and_key(tmp_path, meta, message):
    from agents import EpisodeDataset

    path = EpisodeDataset(**_dataset_fields()).save(tmp_path / "d.npz")
    _rewrite_dataset(path, meta)
    with pytest.raises(ValueError, match=_corrupt_file(tmp_path / "d.npz")) as info:
        EpisodeDataset.load(path)
    assert info.match(message)


@pytest.mark.parametrize(
    ("arrays", "message"),
    [
        ({"terminations": np.array([True, False, False, False, False, False])}, "terminations end episode 0"),
        ({"timesteps": np.array([0, 1, 2, 3, 4, 5])}, r"timesteps must count 0, 1, \.\.\. within each episode"),
        ({"episode_lengths": np.array([2, 3, 2])}, "ragged episodes: actions has shape"),
        ({"episode_lengths": np.array([2.5, 2.5, 1])}, "episode_lengths must hold integers"),
        ({"observations": np.array(["a"] * 9)}, "observations must be numeric"),
    ],
    ids=["early-termination", "t-across-episodes", "ragged", "float-lengths", "text-observations"],
)
def test_dataset_load_names_the_file_for_bad_arrays(tmp_path, arrays, message):
    from agents import EpisodeDataset

    path = EpisodeDataset(**_dataset_fields()).save(tmp_path / "d.npz")
    _rewrite_dataset(path, **arrays)
    with pytest.raises(ValueError, match=_corrupt_file(tmp_path / "d.npz")) as info:
        EpisodeDataset.load(path)
    assert info.match(message)


def test_an_empty_dataset_file_says_it_is_empty(tmp_path):
    from agents import EpisodeDataset

    path = EpisodeDataset(**_dataset_fields()).save(tmp_path / "d.npz")
    _rewrite_dataset(path, **{**EMPTY, "observations": np.zeros(0, int)})
    with pytest.raises(ValueError, match="is corrupt: an EpisodeDataset needs at least one episode; this one is empty"):
        EpisodeDataset.load(path)


def _write_pickle(path):
    import pickle

    path.write_bytes(pickle.dumps({"a": 1}))


@pytest.mark.parametrize(
    ("write", "message"),
    [
        (_write_pickle, "is corrupt or not an npz archive: it is not a zip archive"),
        (lambda p: p.write_bytes(b"\x00" * 64), "is corrupt or not an npz archive: it is not a zip archive"),
        (
            lambda p: np.savez(p, a=np.array([{}, 1], dtype=object)),
            "is corrupt or not an npz archive: member 'a' holds object data, which this format never writes",
        ),
    ],
    ids=["pickle", "zeros", "object-member"],
)
def test_corrupt_files_give_no_allow_pickle_advice(tmp_path, write, message):
    from agents import EpisodeDataset

    path = tmp_path / "d.npz"
    write(path)
    with pytest.raises(ValueError, match=message) as info:
        EpisodeDataset.load(path)
    assert "allow_pickle" not in str(info.value) and "pickle.load" not in str(info.value)


@pytest.mark.parametrize(
    ("kwargs", "error", "message"),
    [
        ({}, ValueError, r"a Minari dataset 'sltd/twice-v0' already exists at .*; pass overwrite=True to replace it"),
        ({"overwrite": False}, ValueError, "pass overwrite=True to replace it"),
        ({"overwrite": "yes"}, TypeError, r"overwrite must be a bool \(True or False\), got 'yes'"),
        ({"overwrite": 1}, TypeError, r"overwrite must be a bool \(True or False\), got 1"),
    ],
    ids=["default", "false", "string", "int"],
)
def test_to_minari_refuses_to_replace_unless_asked(tmp_path, monkeypatch, kwargs, error, message):
    pytest.importorskip("minari")
    from agents import EpisodeDataset
    from agents.interop.minari import to_minari

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    data = EpisodeDataset(**_dataset_fields())
    to_minari(data, "sltd/twice-v0")
    with pytest.raises(error, match=message):
        to_minari(data, "sltd/twice-v0", **kwargs)


# -- Issue 14, item 1: results files (JSON lines that are no rows, copies of a task that disagree) -----------------

TINY_TASK = {"n_episodes": 20, "n_eval": 10, "n_screen": 5, "costs": (0.0,), "thresholds": (0.5,), "alphas": (1.0,)}


@pytest.fixture(scope="module")
def target_rows():
    """The two rows (screen, final) of one quick task."""
    from agents.experiments.tasks import Task, TaskConfig, run_task

    return run_task(Task("synthetic", 0, "target", TaskConfig(**TINY_TASK)))


def _write(path, rows):
    import json

    path.write_text("".join(r if isinstance(r, str) else json.dumps(r) + "\n" for r in rows))
    return path


DROP = object()  #: a field removed from the row
#: A line (a JSON text, or edits to a real final row) and the message after "r.jsonl:2 ".
NOT_ROWS = {
    "list": ("[]", "is not a result row: a JSON list, not an object"),
    "number": ("1", "is not a result row: a JSON int, not an object"),
    "null": ("null", "is not a result row: a JSON NoneType, not an object"),
    "string": ('"row"', "is not a result row: a JSON str, not an object"),
    "task only": ('{"task": 1}', "is not a result row: it has no 'format_version'"),
    "empty object": ("{}", "is not a result row: it has no 'format_version'"),
    "version only": ('{"format_version": 3}', "is not a result row: it has no 'task'"),
    "format_version true": ({"format_version": True}, "has format version True; this sltd reads version 3 only"),
    "no value_mean": ({"value_mean": DROP}, "is not a result row: it has no 'value_mean'"),
    "task a number": ({"task": 1}, "is not a result row: 'task' is 1"),
    "bool seed": ({"seed": True}, "is not a result row: 'seed' is True"),
    "string value": ({"value_mean": "1.0"}, "is not a result row: 'value_mean' is '1.0'"),
    "exact a list": ({"exact": [1.0]}, "is not a result row: 'exact' is [1.0], not null or a value and a frequency"),
    "exact without value": ({"exact": {"defer_frequency": 0.0}}, "is not a result row: 'exact' is {'defer_frequency'"),
    "unknown stage": ({"stage": "done"}, "is not a result row: 'stage' is 'done', not 'screen', 'paper' or 'final'"),
    "negative index": ({"index": -1}, "is not a result row: 'index' -1 is outside 0..n_rows-1"),
    "final row first": ({"index": 0}, "is not a result row: stage 'final' at index 0"),
    "edited config": ({"config_hash": "0"}, "is not a result row: its 'config' does not match its 'config_hash'"),
}


@pytest.mark.parametrize(("line", "message"), NOT_ROWS.values(), ids=NOT_ROWS.keys())
def test_load_results_refuses_a_json_line_that_is_no_row(target_rows, tmp_path, line, message):
    import json
    import re

    from agents.cli import main
    from agents.experiments.results import load_results

    screen, final = target_rows
    if isinstance(line, dict):
        line = json.dumps({k: v for k, v in {**final, **line}.items() if v is not DROP})
    path = _write(tmp_path / "r.jsonl", [screen, line + "\n", final])
    with pytest.raises(ValueError, match=rf"r.jsonl:2 {re.escape(message)}"):
        load_results(path)
    with pytest.raises(SystemExit, match=rf"sltd report: .*r.jsonl:2 {re.escape(message)}"):
        main(["report", "--results", str(path)])


DISAGREEING = {
    "same row, other values": (
        lambda one: [*one, {**one[0], "value_mean": 123.0}],
        r"r.jsonl:3 repeats row 0 of task synthetic\|0\|target \(first at line 1\) with other values",
    ),
    "other row count": (
        lambda one: [{**one[0], "n_rows": 99}, one[1]],
        r"r.jsonl:2: the rows of task synthetic\|0\|target disagree on its row count \[2, 99\]",
    ),
}


@pytest.mark.parametrize(("rows", "message"), DISAGREEING.values(), ids=DISAGREEING.keys())
def test_load_results_refuses_copies_of_a_task_that_disagree(target_rows, tmp_path, rows, message):
    from agents.experiments.results import load_results

    with pytest.raises(ValueError, match=message):
        load_results(_write(tmp_path / "r.jsonl", rows(list(target_rows))))


def test_load_results_refuses_a_task_under_two_configurations(target_rows, tmp_path):
    from agents.experiments.results import load_results
    from agents.experiments.tasks import Task, TaskConfig, run_task

    other = run_task(Task("synthetic", 0, "target", TaskConfig(**{**TINY_TASK, "n_eval": 11})))
    path = _write(tmp_path / "r.jsonl", [*target_rows, *other])
    with pytest.raises(
        ValueError, match=r"holds task synthetic\|0\|target twice .* 2 and 4: n_eval is 10 there, 11 now"
    ):
        load_results(path)


# --- items 2 (tiny priors), 3 (deferral indices, env ids) and 6 (policy files, params) ---------------
import dataclasses  # noqa: E402
import json  # noqa: E402
import re  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402

from agents import SLTD, AugmentedMDP, MadrasDefer, MozannarDefer, decompose_uncertainty  # noqa: E402
from agents.sltd import ContinuousSLTD  # noqa: E402
from agents.sltd._kernels import HAVE_NUMBA  # noqa: E402
from sltd_envs.core.io import save_npz  # noqa: E402


@pytest.mark.parametrize(
    ("prior", "error", "message"),
    [
        (0.0, ValueError, "prior and reward_prior must be > 0"),
        (-1e-300, ValueError, "prior and reward_prior must be > 0"),
        (np.nan, ValueError, "prior must be finite, got nan"),
        (np.inf, ValueError, "prior must be finite, got inf"),
    ],
)
def test_sltd_refuses_priors_no_dirichlet_has(prior, error, message):
    with pytest.raises(error, match=message):
        SLTD(prior=prior)


def test_sltd_fits_with_tiny_priors_finish_for_both_samplers():
    # 0.1.0 looped forever at prior=1e-4 (numpy sampler) and at 1e-300 (numba): run in a child
    # process so that a hang fails the test instead of stalling the suite.
    code = (
        "import gymnasium as gym, numpy as np, sltd_envs\n"
        "from agents import SLTD, collect\n"
        "from agents.sltd import _kernels\n"
        "env = gym.make('sltd/Synthetic-v0'); u = env.unwrapped\n"
        "data = collect(env, u.expert_policy, 100, seed=0)\n"
        "for prior in (1e-4, 1e-300):\n"
        "    for sampler in ['numpy'] + (['numba'] if _kernels.HAVE_NUMBA else []):\n"
        "        g = SLTD(n_samples=10, n_bootstraps=2, prior=prior, sampler=sampler, seed=0)"
        ".fit(data, u.target_policy, u.expert_policy)\n"
        "        assert np.all(np.isfinite(g.probabilities))\n"
        "print('ok')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr[-2000:]


RULE = DeferralPolicy(np.tile(np.linspace(0, 1, 8), (15, 1)), threshold=0.5)
BAD_LOOKUPS = {
    "float state": ((3.7, 0), "a discrete state must be an integer, got 3.7"),
    "integral float state": (
        (np.float64(2.0), 0),
        re.escape("a discrete state must be an integer, got np.float64(2.0)"),
    ),
    "bool state": ((True, 0), "a discrete state must be an integer, got True"),
    "float step": ((3, 0.5), "the step t must be an integer, got 0.5"),
    "negative state": ((-1, 0), re.escape("state -1 is outside [0, 8)")),
    "state too large": ((8, 0), re.escape("state 8 is outside [0, 8)")),
    "negative step": ((0, -1), re.escape("step t=-1 is outside the policy horizon [0, 15)")),
    "step too large": ((0, 15), re.escape("step t=15 is outside the policy horizon [0, 15)")),
}


@pytest.mark.parametrize(("args", "message"), BAD_LOOKUPS.values(), ids=BAD_LOOKUPS.keys())
@pytest.mark.parametrize("who", ["DeferralPolicy.defer", "TabularPolicy.action_probs"])
def test_tabular_lookups_refuse_bad_indices(who, args, message):
    lookup = (
        RULE.defer
        if who == "DeferralPolicy.defer"
        else gym.make("sltd/Synthetic-v0").unwrapped.target_policy.action_probs
    )
    with pytest.raises(ValueError, match=message):
        lookup(*args)


BAD_BATCHES = {
    "negative state": (([0, -1], [0, 0]), re.escape("state -1 is outside [0, 8)")),
    "state too large": (([0, 9], [0, 0]), re.escape("state 9 is outside [0, 8)")),
    "float states": (([0.0, 3.7], [0, 0]), "discrete states must be integers, got dtype float64"),
    "negative step": (([0, 1], [-1, 0]), re.escape("step t=-1 is outside the policy horizon [0, 15)")),
    "step too large": (([0, 1], [0, 15]), re.escape("step t=15 is outside the policy horizon [0, 15)")),
    "float steps": (([0, 1], [0.5, 1.0]), "steps t must be integers, got dtype float64"),
    "shapes": (([0, 1], [0, 1, 2]), re.escape("states of shape (2,) and steps of shape (3,) do not broadcast")),
}


@pytest.mark.parametrize(("args", "message"), BAD_BATCHES.values(), ids=BAD_BATCHES.keys())
def test_defer_batch_refuses_what_numpy_would_wrap_or_truncate(args, message):
    with pytest.raises(ValueError, match=message):
        RULE.defer_batch(*(np.asarray(a) for a in args))


def test_defer_batch_agrees_with_defer_on_good_indices():
    obs, t = np.arange(8).repeat(15), np.tile(np.arange(15), 8)
    assert RULE.defer_batch(obs, t).tolist() == [RULE.defer(o, k) for o, k in zip(obs, t, strict=True)]


@pytest.fixture(scope="module")
def hiv_cases():
    """Case I grid data, and the grid envs of both cases (same sizes: only the env ids tell them apart)."""
    one = gym.make("sltd/HIV-CaseI-v0", observation="grid")
    two = gym.make("sltd/HIV-CaseII-v0", observation="grid")
    return collect(one, one.unwrapped.expert_policy, 4, seed=0), one.unwrapped, two.unwrapped


FIT_AGENTS = {
    "SLTD-numpy": lambda: SLTD(n_samples=4, n_bootstraps=1, sampler="numpy", seed=0),
    "SLTD-numba": lambda: SLTD(n_samples=4, n_bootstraps=1, sampler="numba", seed=0),
    "AugmentedMDP": lambda: AugmentedMDP(cost=0.1),
    "MozannarDefer": lambda: MozannarDefer(cost=0.1),
    "MadrasDefer": lambda: MadrasDefer(cost=0.1),
}


@pytest.mark.parametrize("call", ["fit", "fit_grid"])
@pytest.mark.parametrize("name", list(FIT_AGENTS))
def test_fits_refuse_policies_of_another_env(hiv_cases, name, call):
    if name == "SLTD-numba" and not HAVE_NUMBA:
        pytest.skip("numba is not installed")
    data, _, two = hiv_cases
    agent = FIT_AGENTS[name]()
    message = (
        "the dataset was collected on env 'sltd/HIV-CaseI-v0' but the target_policy belongs to 'sltd/HIV-CaseII-v0'"
    )
    with pytest.raises(ValueError, match=re.escape(message)):
        getattr(agent, call)(data, two.target_policy, two.expert_policy)


def test_fits_refuse_a_target_and_an_expert_of_two_envs(hiv_cases):
    data, one, two = hiv_cases
    message = "the target_policy belongs to env 'sltd/HIV-CaseI-v0' but the expert_policy to 'sltd/HIV-CaseII-v0'"
    with pytest.raises(ValueError, match=re.escape(message)):
        SLTD(n_samples=4, n_bootstraps=1).fit(data, one.target_policy, two.expert_policy)


def test_continuous_sltd_refuses_policies_of_another_env():
    one, two = gym.make("sltd/HIV-CaseI-v0").unwrapped, gym.make("sltd/HIV-CaseII-v0").unwrapped
    data = collect(gym.make("sltd/HIV-CaseI-v0"), one.expert_policy, 3, seed=0)
    agent = ContinuousSLTD(discretizer=one.discretizer, n_samples=2, n_bootstraps=1)
    with pytest.raises(ValueError, match="but the target_policy belongs to 'sltd/HIV-CaseII-v0'"):
        agent.fit(data, two.target_policy.tabular, two.expert_policy.tabular)


def test_policies_of_the_same_env_and_unknown_ids_still_fit(hiv_cases):
    data, one, two = hiv_cases
    SLTD(n_samples=2, n_bootstraps=1, seed=0).fit(data, one.target_policy, one.expert_policy)
    # Tables carry no env id: nothing to compare (sizes are still checked).
    SLTD(n_samples=2, n_bootstraps=1, seed=0).fit(data, two.target_policy.table, two.expert_policy.table)


@pytest.fixture(scope="module")
def synthetic_setup():
    env = gym.make("sltd/Synthetic-v0")
    u = env.unwrapped
    return env, collect(env, u.expert_policy, 30, seed=0), u.target_policy, u.expert_policy


@pytest.mark.parametrize(
    "case",
    ["hiv data", "hiv data, bare tables", "hiv env", "hiv env, bare data and tables", "rule of another shape"],
)
def test_decompose_uncertainty_refuses_another_envs_arguments_up_front(synthetic_setup, hiv_cases, case):
    env, data, tar, exp = synthetic_setup
    hiv_data, hiv, _ = hiv_cases
    rule = DeferralPolicy.always(15, 8)
    hiv_env = gym.make("sltd/HIV-CaseI-v0", observation="grid")
    args, message = {
        "hiv data": (
            (env, hiv_data, tar, exp, rule),
            "the dataset was collected on env 'sltd/HIV-CaseI-v0' but the target_policy belongs to 'sltd/Synthetic-v0'",
        ),
        "hiv data, bare tables": (
            (env, hiv_data, tar.table, exp.table, rule),
            "the dataset's horizon is 28 but the policies' is 15",
        ),
        "hiv env": (
            (hiv_env, data, tar, exp, rule),
            "the dataset was collected on env 'sltd/Synthetic-v0' but env is 'sltd/HIV-CaseI-v0'",
        ),
        "hiv env, bare data and tables": (
            (hiv_env, dataclasses.replace(data, metadata={}), tar.table, exp.table, rule),
            "env has 100 states but the policies have 8",
        ),
        "rule of another shape": (
            (env, data, tar, exp, DeferralPolicy.always(28, 100)),
            "deferral_policy.decisions has shape (28, 100) but the policies' (T, S) is (15, 8)",
        ),
    }[case]
    with pytest.raises(ValueError, match=re.escape(message)):
        decompose_uncertainty(*args, n_models=2, n_trajectories=2)


GOOD_META = {"threshold": 0.5, "method": "m", "params": {}, "permanent": False}
BAD_POLICY_FILES = {
    "threshold null": ({"threshold": None}, {}, "threshold must be a finite number, got None"),
    "threshold string": ({"threshold": "abc"}, {}, "threshold must be a finite number, got 'abc'"),
    "threshold NaN": ({"threshold": float("nan")}, {}, "threshold must be a finite number, got nan"),
    "threshold bool": ({"threshold": True}, {}, "threshold must be a finite number, got True"),
    "params list": ({"params": [1, 2]}, {}, re.escape("params must be a JSON object, got [1, 2]")),
    "params string": ({"params": "c=1"}, {}, "params must be a JSON object, got 'c=1'"),
    "method number": ({"method": 3}, {}, "method must be a string, got 3"),
    "string extra": ({}, {"extra_value_mean": np.array(["a", "b"])}, "extra_value_mean must be a numeric array"),
    "string probabilities": ({}, {"probabilities": np.full((2, 3), "x")}, "probabilities must be a numeric array"),
    "probabilities > 1": (
        {},
        {"probabilities": np.full((2, 3), 2.0)},
        re.escape("probabilities must be finite and lie in [0, 1]"),
    ),
}


@pytest.mark.parametrize(("meta", "arrays", "message"), BAD_POLICY_FILES.values(), ids=BAD_POLICY_FILES.keys())
def test_policy_files_with_bad_metadata_values_name_the_file_and_the_key(tmp_path, meta, arrays, message):
    path = tmp_path / "bad.npz"
    base = {"probabilities": np.zeros((2, 3)), "decisions": np.zeros((2, 3), dtype=bool)}
    save_npz(path, {**base, **arrays}, {**GOOD_META, **meta}, kind="sltd.DeferralPolicy", version=2)
    with pytest.raises(ValueError, match=re.escape(str(path)) + " is corrupt: " + message):
        DeferralPolicy.load(path)


BAD_POLICIES = {
    "NaN threshold": ({"threshold": np.nan}, ValueError, "threshold must be finite, got nan"),
    "inf threshold": ({"threshold": np.inf}, ValueError, "threshold must be finite, got inf"),
    "None threshold": ({"threshold": None}, TypeError, "threshold must be a real number, got NoneType"),
    "string threshold": ({"threshold": "0.5"}, TypeError, "threshold must be a real number, got str"),
    "params not JSON": ({"params": {"f": object()}}, ValueError, r"params\['f'\] must be JSON-ready"),
    "params key": ({"params": {1: 0.5}}, ValueError, "params keys must be strings, got 1"),
    "params list": ({"params": [("c", 1)]}, TypeError, "params must be a dict, got list"),
    "string arrays": ({"arrays": {"v": np.array(["a"])}}, ValueError, r"arrays\['v'\] must be a numeric array"),
    "method": ({"method": 3}, TypeError, "method must be a string, got int"),
}


@pytest.mark.parametrize(("kwargs", "error", "message"), BAD_POLICIES.values(), ids=BAD_POLICIES.keys())
def test_deferral_policy_refuses_bad_construction_arguments(kwargs, error, message):
    with pytest.raises(error, match=message):
        DeferralPolicy(np.zeros((2, 3)), **kwargs)


#: Every agent, built from numpy scalars where it takes numbers.
NUMPY_ARG_AGENTS = {
    "SLTD": lambda: SLTD(
        cost=np.float32(0.05),
        threshold=np.float64(0.3),
        n_samples=np.int64(4),
        n_bootstraps=np.int32(2),
        prior=np.float32(1.0),
        reward_prior=np.float64(0.5),
        sampler="numpy",
        seed=np.int64(0),
    ),
    "SLTD-K1": lambda: SLTD(n_samples=np.int64(1), n_bootstraps=np.int64(1), seed=np.uint8(3)),
    "AugmentedMDP": lambda: AugmentedMDP(cost=np.float32(0.1), prior=np.float32(1.0)),
    "MozannarDefer": lambda: MozannarDefer(cost=np.float32(0.1), alpha=np.float64(0.5), l2=np.float32(1e-3)),
    "MadrasDefer": lambda: MadrasDefer(cost=np.int64(0), l2=np.float32(1.0)),
}


@pytest.mark.parametrize("name", list(NUMPY_ARG_AGENTS))
def test_every_agents_policy_saves_with_numpy_scalar_arguments(synthetic_setup, tmp_path, name):
    _, data, tar, exp = synthetic_setup
    g = NUMPY_ARG_AGENTS[name]().fit(data, tar, exp)
    assert json.loads(json.dumps(g.params, allow_nan=False)) == g.params  # plain JSON, nothing numpy
    assert DeferralPolicy.load(g.save(tmp_path / "g.npz")) == g


def test_deferral_policy_stores_numpy_params_as_json(tmp_path):
    params = {
        "seed": np.int64(0),
        "c": np.float32(0.5),
        "grid": (np.int8(1), 2),
        "edges": np.arange(3.0),
        "ok": np.bool_(True),
    }
    g = DeferralPolicy(np.zeros((2, 3)), params=params)
    assert g.params == {"seed": 0, "c": 0.5, "grid": [1, 2], "edges": [0.0, 1.0, 2.0], "ok": True}
    assert type(g.params["seed"]) is int and type(g.params["ok"]) is bool
    assert DeferralPolicy.load(g.save(tmp_path / "g.npz")) == g


# --- issue 14, items 9 and 10: the study's registry (env arguments, requirements) -------
@pytest.mark.parametrize(
    ("name", "observation", "error", "message"),
    [
        ("synthetic", "box", ValueError, r"env 'synthetic' has no 'box' observations; it has \['grid'\]"),
        ("diabetes", "box", ValueError, r"env 'diabetes' has no 'box' observations; it has \['grid'\]"),
        ("sltd/Synthetic-v0", "box", ValueError, r"env 'sltd/Synthetic-v0' has no 'box' observations"),
        ("hiv1", "pixels", ValueError, "observation must be 'grid' or 'box', got 'pixels'"),
        ("hiv1", 1, ValueError, "observation must be 'grid' or 'box', got 1"),
        ("mars", "grid", ValueError, "unknown or unavailable env 'mars'"),
    ],
)
def test_make_env_refuses_observations_an_env_lacks(name, observation, error, message):
    from agents.experiments.registry import make_env

    with pytest.raises(error, match=message):
        make_env(name, observation)


def _hide_module(monkeypatch, module):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == module else real(name, *a))


@pytest.mark.parametrize(
    ("hidden", "kwargs", "error", "message"),
    [
        (None, {"envs": ["mars"]}, ValueError, "unknown or unavailable env 'mars'"),
        (
            "simglucose",
            {"envs": ["synthetic", "diabetes"]},
            ImportError,
            r"env 'diabetes' needs .* simglucose 0\.2\.11, which this install lacks: "
            r"run `pip install --no-deps simglucose==0\.2\.11`",
        ),
        (
            "simglucose",
            {"envs": ["sltd/DiabetesDrift-v0"]},
            ImportError,
            r"env 'sltd/DiabetesDrift-v0' needs .*`pip install --no-deps simglucose==0\.2\.11`",
        ),
        (
            "stable_baselines3",
            {"methods": ["OnlineDeferral"]},
            ImportError,
            r"method 'OnlineDeferral' needs stable-baselines3, which this install lacks: "
            r"run `pip install 'sltd\[sb3\]'`",
        ),
        (
            "ray",
            {"backend": "ray"},
            ImportError,
            r"the ray backend needs ray, which this install lacks: run `pip install 'sltd\[ray\]'`",
        ),
    ],
)
def test_check_requirements_names_the_one_command_that_fixes_it(hidden, kwargs, error, message, monkeypatch):
    from agents.experiments.registry import check_requirements

    if hidden:
        _hide_module(monkeypatch, hidden)
    with pytest.raises(error, match=message):
        check_requirements(**kwargs)
