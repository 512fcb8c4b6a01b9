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
