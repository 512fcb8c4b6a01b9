"""reward="normalized_risk" of sltd/DiabetesDrift-v0, its declarations, its policies and the premise.

The oracle for every return is an independent computation from the logged CGM trace
(``info["cgm"]`` after each step): Kovatchev's risk written out again here, the day's 96
risks (the last one repeated after a severe termination) and the formula
``2 * (26.5 - mean risk)``, computed in a plain loop.
"""

from __future__ import annotations

import math
from importlib import resources

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

import sltd_envs  # noqa: F401
from agents._rollout import vector_spec
from agents.experiments.diabetes import PREMISE_SEED, premise_test
from sltd_envs.core.io import load_npz
from sltd_envs.glucose import policies, task
from sltd_envs.glucose.vector_env import DiabetesDriftVectorEnv

ENV_ID = "sltd/DiabetesDrift-v0"
A = "adolescent#001"
DAY = 96


def kovatchev(bg: float) -> float:
    """Kovatchev's risk index, written out independently of ``model.risk`` (CGM is >= 32 mg/dL)."""
    f = 1.509 * (math.log(bg) ** 1.084 - 5.381)
    return 10.0 * f * f


def day_score(cgm_after_each_step: list[float]) -> float:
    """``2 * (26.5 - mean risk)`` over the day's 96 steps, the last risk held after an early end."""
    risks = [kovatchev(c) for c in cgm_after_each_step]
    while len(risks) < DAY:  # a severe termination: the last risk stays for the rest of the day
        risks.append(risks[-1])
    assert len(risks) == DAY
    return 2.0 * (26.5 - sum(risks) / DAY)


def _run(env, action, seed, options=None):
    """Roll one episode; return the CGM after each step, the rewards, and how it ended."""
    obs, info = env.reset(seed=seed, options=options)
    cgm, rewards = [], []
    while True:
        a = action(obs, info["t"]) if callable(action) else action
        obs, r, term, trunc, info = env.step(a)
        cgm.append(info["cgm"])
        rewards.append(r)
        if term or trunc:
            return cgm, np.array(rewards), term, trunc


def _greedy(policy):
    table = policy.table
    return lambda obs, t: int(np.argmax(table[t, obs]))


def test_full_day_return_is_the_normalized_daily_score():
    env = gym.make(ENV_ID, reward="normalized_risk")
    tar = env.unwrapped.target_policy
    # The original patient without drift: the target was learned there and lives the whole day.
    for seed in (0, 5):
        cgm, rewards, term, trunc = _run(env, _greedy(tar), seed, options={"drift": False})
        assert trunc and not term and len(rewards) == DAY
        assert rewards.sum() == pytest.approx(day_score(cgm), abs=1e-9)
        # Step by step: 2 (26.5 - risk(CGM_{t+1})) / 96.
        np.testing.assert_allclose(rewards, [2 * (26.5 - kovatchev(c)) / DAY for c in cgm], rtol=0, atol=1e-12)
        # The scale of the paper (tens), not the telescoped risk_diff (a few units).
        assert 0 < rewards.sum() < 53


@pytest.mark.parametrize(("action", "low"), [(24, True), (0, False)])
def test_severe_termination_pays_the_held_risk_lump_sum(action, low):
    env = gym.make(ENV_ID, reward="normalized_risk")
    cgm, rewards, term, trunc = _run(env, action, seed=1, options={"patients": A, "drift": False})
    steps = len(rewards)
    assert term and not trunc and steps < DAY - 1  # an early end, so the lump sum matters
    t = steps - 1  # 0-based index of the terminating step
    last = kovatchev(cgm[-1])
    assert last > (7 if low else 30)
    assert rewards[-1] == pytest.approx(2 * (26.5 - last) * (DAY - t) / DAY, abs=1e-9)
    np.testing.assert_allclose(rewards[:-1], [2 * (26.5 - kovatchev(c)) / DAY for c in cgm[:-1]], atol=1e-12)
    assert rewards.sum() == pytest.approx(day_score(cgm), abs=1e-9)


def test_step_reward_lump_sum_off_by_one():
    prev, cgm = np.array([120.0, 120.0, 120.0]), np.array([50.0, 50.0, 50.0])
    per_step = 2 * (26.5 - kovatchev(50.0)) / DAY
    r = task.step_reward("normalized_risk", prev, cgm, np.array([0, 40, 95]), np.array([True, True, True]))
    # Step 0 ends a 1-step day: its risk counts for all 96 entries; step 95 is the day's last step anyway.
    np.testing.assert_allclose(r, [96 * per_step, 56 * per_step, per_step], rtol=1e-12)
    r = task.step_reward("normalized_risk", prev, cgm, np.array([0, 40, 95]), np.array([False, False, False]))
    np.testing.assert_allclose(r, per_step, rtol=1e-12)


@pytest.mark.parametrize("kind", ["risk_diff", "risk"])
def test_other_rewards_pay_no_lump_sum(kind):
    prev, cgm = np.array([120.0, 300.0]), np.array([50.0, 400.0])
    r = task.step_reward(kind, prev, cgm, np.array([3, 10]), np.array([True, False]))
    np.testing.assert_array_equal(r, task.reward(kind, prev, cgm))


def test_vector_env_returns_are_the_daily_score():
    """Four sub-envs, two of which die early, against the plain-loop oracle on each final trace."""
    actions = np.array([24, 7, 0, 7])
    envs = DiabetesDriftVectorEnv(num_envs=4, reward="normalized_risk", autoreset_mode=AutoresetMode.SAME_STEP)
    envs.reset(seed=2, options={"patients": A, "drift": False})
    cgm = [[] for _ in range(4)]
    total, done = np.zeros(4), np.zeros(4, dtype=bool)
    for _ in range(DAY):
        _, r, term, trunc, info = envs.step(actions)
        ended = term | trunc
        last_cgm = np.where(ended, info["final_info"]["cgm"], info["cgm"]) if ended.any() else info["cgm"]
        for i in np.flatnonzero(~done):
            cgm[i].append(float(last_cgm[i]))
            total[i] += r[i]
        done |= ended
        if done.all():
            break
    assert done.all()
    lengths = [len(c) for c in cgm]
    assert lengths[0] < DAY and lengths[1] == DAY and lengths[2] < DAY
    for i in range(4):
        assert total[i] == pytest.approx(day_score(cgm[i]), abs=1e-9)


@pytest.mark.parametrize(
    ("reward", "inputs"), [("normalized_risk", "next_state"), ("risk", "next_state"), ("risk_diff", "state_action")]
)
def test_reward_inputs_and_logging_policy_are_declared(reward, inputs):
    for env in (
        gym.make(ENV_ID, reward=reward).unwrapped,
        gym.make_vec(ENV_ID, num_envs=2, vectorization_mode="vector_entry_point", reward=reward).unwrapped,
    ):
        assert env.reward_inputs == inputs
        assert env.logging_policy is env.expert_policy
        eps = policies.EXPERT_EPSILON
        np.testing.assert_allclose(env.logging_policy.table.min(axis=2), eps / task.N_ACTIONS)


def test_env_picks_the_policies_learned_under_its_reward():
    new = gym.make(ENV_ID, reward="normalized_risk").unwrapped
    old = gym.make(ENV_ID).unwrapped
    assert not np.array_equal(new.target_policy.table, old.target_policy.table)
    assert not np.array_equal(new.expert_policy.table, old.expert_policy.table)
    risk = gym.make(ENV_ID, reward="risk").unwrapped  # no policies learned under "risk": risk_diff's
    np.testing.assert_array_equal(risk.target_policy.table, old.target_policy.table)
    root = resources.files("sltd_envs.glucose") / "data"
    for reward, env in (("normalized_risk", new), ("risk_diff", old)):
        for name in ("target_policy", "expert_policy"):
            with resources.as_file(root / policies.policy_file(name, reward)) as path:
                arrays, meta = load_npz(path, kind=policies.POLICY_KIND, version=policies.POLICY_FORMAT_VERSION)
            assert meta["reward"] == reward
            assert meta["n_step"] == 48 and meta["n_episodes"] == 4000 and meta["script_seed"] == 0
            np.testing.assert_array_equal(arrays["table"], getattr(env, name).table)


def test_gym_make_kwargs_reach_the_vector_path():
    spec = vector_spec(gym.make(ENV_ID, reward="normalized_risk"))
    assert spec.kwargs["reward"] == "normalized_risk"


def test_bad_reward_raises():
    with pytest.raises(ValueError, match=r"reward must be one of \('risk_diff', 'risk', 'normalized_risk'\)"):
        gym.make(ENV_ID, reward="mean_risk")
    with pytest.raises(ValueError, match="reward must be one of"):
        task.step_reward("mean_risk", 100.0, 100.0, 0, False)
    with pytest.raises(ValueError, match="reward must be one of"):
        policies.policy_file("target_policy", "mean_risk")


def test_premise_expert_beats_target_on_paired_days():
    """The declared premise test (1000 paired drifting days, seed 1000); measured +2.492 ± 0.351."""
    diff, se2, tar, exp = premise_test()
    assert tar.n_episodes == exp.n_episodes == 1000 and PREMISE_SEED == 1000
    # The oracle for the paired statistic: a plain loop over the two per-episode return lists.
    d = [e - t for e, t in zip(exp.returns, tar.returns, strict=True)]
    mean = sum(d) / len(d)
    sd = math.sqrt(sum((x - mean) ** 2 for x in d) / (len(d) - 1))
    assert diff == pytest.approx(mean, abs=1e-9) and se2 == pytest.approx(2 * sd / math.sqrt(len(d)), rel=1e-9)
    assert diff > se2, (diff, se2)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1001, 1002, 1003, 1004])
def test_premise_holds_on_further_seeds(seed):
    """Declared with the default test; measured +2.537 ± 0.351, +2.877 ± 0.370, +2.699 ± 0.370, +2.884 ± 0.352."""
    diff, se2, _, _ = premise_test(seed=seed)
    assert diff > se2, (seed, diff, se2)
