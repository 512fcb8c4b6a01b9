"""HIV roles as the paper describes them (issue 12, item 5): target, expert, population, logging.

Oracles: the clinical logging policy (:class:`SwitchOnFailure`, history-dependent) is checked
against plain loops that keep the memory of failure explicitly, on both paths of
:func:`agents.collect`; the premise test (expert − target on paired episodes) against its
definition. The 1000-episode premise test is slow; a 200-episode one runs by default.
"""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import sltd_envs  # noqa: F401
from agents import collect
from agents.experiments.hiv import case2_diagnostics, premise
from sltd_envs.core import TabularPolicy
from sltd_envs.core.sampling import categorical, categorical_one
from sltd_envs.hiv import CASES, GridDiscretizer
from sltd_envs.hiv.cases import LEGACY_CASES, SUBTYPE_B, SUBTYPE_C, SUBTYPE_M, get_case
from sltd_envs.hiv.policies import (
    FIRST_LINE_C,
    FIRST_LINE_M,
    FIRST_LINE_NNRTI,
    POLICY_EPSILON,
    SECOND_LINE_PI,
    DiscretizedPolicy,
    SwitchOnFailure,
    tabular_policies,
)

IDS = {"I": "sltd/HIV-CaseI-v0", "II": "sltd/HIV-CaseII-v0"}
FAILING = GridDiscretizer().failing()
TOP = 1.0 - POLICY_EPSILON + POLICY_EPSILON / 25  # probability of an ε-soft policy's greedy action


def _greedy_everywhere(policy: TabularPolicy, action: int) -> bool:
    """Whether the ε-soft table puts TOP on ``action`` in every (t, cell) and ε/A elsewhere."""
    want = np.full(policy.table.shape, POLICY_EPSILON / 25)
    want[..., action] = TOP
    return bool(np.allclose(policy.table, want, rtol=0, atol=1e-15))


def test_paper_roles():
    """Case I expert = second line at every visit; Case II target = C first line, expert = M first line."""
    tar1, exp1 = tabular_policies("I")
    assert _greedy_everywhere(exp1, SECOND_LINE_PI) and exp1.name == "hiv-I-expert-second-line"
    assert not _greedy_everywhere(tar1, SECOND_LINE_PI)  # the Q-learned target is another policy
    tar2, exp2 = tabular_policies("II")
    assert FIRST_LINE_C == SECOND_LINE_PI == 2 and FIRST_LINE_M == 3
    assert _greedy_everywhere(tar2, FIRST_LINE_C) and _greedy_everywhere(exp2, FIRST_LINE_M)
    # The Box envs discretize the same tables.
    for case in ("I", "II"):
        u = gym.make(IDS[case]).unwrapped
        tar, exp = tabular_policies(case)
        assert isinstance(u.expert_policy, DiscretizedPolicy)
        np.testing.assert_array_equal(u.target_policy.tabular.table, tar.table)
        np.testing.assert_array_equal(u.expert_policy.tabular.table, exp.table)


def test_old_roles_stay_available():
    """roles="0.1.0": the memoryless switch in Case I, the swapped first lines and the 60/40 mix in Case II."""
    _, exp1 = tabular_policies("I", roles="0.1.0")
    d = GridDiscretizer()
    suppressed, failing = d(np.array([1.7, 500.0])), d(np.array([4.5, 300.0]))
    for t in (0, 3, 27):
        assert exp1.greedy(suppressed, t) == FIRST_LINE_NNRTI and exp1.greedy(failing, t) == SECOND_LINE_PI
    tar2, exp2 = tabular_policies("II", roles="0.1.0")
    assert _greedy_everywhere(tar2, FIRST_LINE_M) and _greedy_everywhere(exp2, FIRST_LINE_C)
    assert [p for _, p in LEGACY_CASES["II"].subtypes] == [0.6, pytest.approx(0.4)]
    u = gym.make(IDS["II"], observation="grid", roles="0.1.0").unwrapped
    assert u.case is LEGACY_CASES["II"] and u.logging == "expert" and u.logging_policy is u.expert_policy
    assert u.target_policy.name == "hiv-II-target-subtypeB"


def test_case2_population_is_subtype_m():
    """Every Case II patient is subtype M (= our B); C stays listed with probability 0."""
    assert SUBTYPE_M is SUBTYPE_B
    assert [(s.name, p) for s, p in CASES["II"].subtypes] == [("B", 1.0), ("C", 0.0)]
    assert get_case("II").subtypes[1][0] is SUBTYPE_C
    envs = gym.make_vec(IDS["II"], num_envs=40, vectorization_mode="vector_entry_point", observation="grid")
    _, info = envs.reset(seed=3)
    assert (info["subtype"] == 0).all()
    # The old mix draws C for some of the same patients (the draws are shared).
    old = gym.make_vec(IDS["II"], num_envs=40, vectorization_mode="vector_entry_point", roles="0.1.0")
    _, info_old = old.reset(seed=3)
    assert 0 < (info_old["subtype"] == 1).sum() < 40


@pytest.mark.parametrize("case", ["I", "II"])
@pytest.mark.parametrize("observation", ["grid", "box"])
def test_envs_declare_reward_inputs_and_logging_policy(case, observation):
    env = gym.make(IDS[case], observation=observation)
    u = env.unwrapped
    assert u.reward_inputs == "state_action" and u.roles == "paper" and u.logging == "clinical"
    pi_b = u.logging_policy
    assert isinstance(pi_b, SwitchOnFailure) and pi_b.name == f"hiv-{case}-clinical-switch-on-failure"
    assert pi_b.env_id == IDS[case]  # stamped by gym.make, like the target and expert
    tar, exp = tabular_policies(case)
    np.testing.assert_array_equal(pi_b.first.table, tar.table)
    np.testing.assert_array_equal(pi_b.second.table, exp.table)
    envs = gym.make_vec(IDS[case], num_envs=2, vectorization_mode="vector_entry_point", observation=observation)
    assert envs.unwrapped.reward_inputs == "state_action"
    assert isinstance(envs.unwrapped.logging_policy, SwitchOnFailure)
    mix = gym.make(IDS[case], observation="grid", logging="mixture").unwrapped.logging_policy
    np.testing.assert_allclose(mix.table, 0.5 * (tar.table + exp.table))


def _memory_probs(case: str, cells: np.ndarray, t: int, failed: np.ndarray, memory: bool) -> np.ndarray:
    """The oracle: the clinicians' rule written out, with (memory) or without the memory of failure."""
    tar, exp = tabular_policies(case)
    now = FAILING[cells] & (t >= 1)
    use_second = (failed | now) if memory else now
    return np.where(use_second[:, None], exp.table[t, cells], tar.table[t, cells])


def _loop_oracle(case: str, n: int, seed: int, memory: bool = True) -> np.ndarray:
    """Actions (n, 28) of collect's plain loop, re-implemented with an explicit memory."""
    env = gym.make(IDS[case], observation="grid")
    env_seq, act_seq = np.random.SeedSequence(seed).spawn(2)
    rng = np.random.default_rng(act_seq)
    out = np.zeros((n, 28), dtype=np.int64)
    for ep in range(n):
        obs, _ = env.reset(seed=int(env_seq.generate_state(1)[0]) if ep == 0 else None)
        failed = np.zeros(1, dtype=bool)
        for t in range(28):
            p = _memory_probs(case, np.array([obs]), t, failed, memory)[0]
            failed |= FAILING[obs] & (t >= 1)
            out[ep, t] = categorical_one(p, rng.random())
            obs, *_ = env.step(int(out[ep, t]))
    return out


def _vector_oracle(case: str, n: int, seed: int, memory: bool = True) -> np.ndarray:
    """Actions (n, 28) of collect's vector path (one batch), re-implemented with an explicit memory."""
    envs = gym.make_vec(IDS[case], num_envs=n, vectorization_mode="vector_entry_point", observation="grid")
    env_seq, act_seq = np.random.SeedSequence(seed).spawn(2)
    rng = np.random.default_rng(act_seq)
    obs, _ = envs.reset(seed=int(env_seq.generate_state(1)[0]))
    failed = np.zeros(n, dtype=bool)
    out = np.zeros((n, 28), dtype=np.int64)
    for t in range(28):
        p = _memory_probs(case, obs, t, failed, memory)
        failed |= FAILING[obs] & (t >= 1)
        out[:, t] = categorical(p, rng.random(n))
        obs, *_ = envs.step(out[:, t])
    return out


@pytest.mark.parametrize("case", ["I", "II"])
def test_clinical_logging_matches_explicit_memory_on_both_collect_paths(case):
    env = gym.make(IDS[case], observation="grid")
    pi_b = env.unwrapped.logging_policy
    loop = collect(env, pi_b, 2, seed=11, vectorized=False)
    np.testing.assert_array_equal(loop.actions.reshape(2, 28), _loop_oracle(case, 2, 11))
    n = 8
    vec = collect(env, pi_b, n, seed=12, batch_size=n)
    want = _vector_oracle(case, n, 12)
    np.testing.assert_array_equal(vec.actions.reshape(n, 28), want)
    # Power: the memoryless reading of the rule logs other actions on the same draws.
    assert not np.array_equal(want, _vector_oracle(case, n, 12, memory=False))
    # episode_probs (stateless, for importance weights) gives the probabilities the draws used.
    obs = vec.observations.reshape(n, 29)
    for ep in range(n):
        failed = np.zeros(1, dtype=bool)
        probs = pi_b.episode_probs(obs[ep, :28])
        for t in range(28):
            np.testing.assert_array_equal(probs[t], _memory_probs(case, obs[ep, t : t + 1], t, failed, True)[0])
            failed |= FAILING[obs[ep, t]] & (t >= 1)


def test_clinical_logs_hold_both_regimens():
    """The target's actions appear (every visit before failure, visit 0 included) and so do the expert's."""
    for case in ("I", "II"):
        env = gym.make(IDS[case], observation="grid")
        u = env.unwrapped
        data = collect(env, u.logging_policy, 20, seed=5)
        obs, acts = data.observations.reshape(20, 29)[:, :28], data.actions.reshape(20, 28)
        t = np.broadcast_to(np.arange(28), obs.shape)
        tar_greedy = u.target_policy.table.argmax(axis=2)[t, obs]
        exp_greedy = u.expert_policy.table.argmax(axis=2)[t, obs]
        # ε = 0.1 over 25 regimens: the greedy action has probability 0.904 (0.7 leaves 4+ s.e.).
        assert (acts[:, 0] == tar_greedy[:, 0]).mean() > 0.7  # visit 0: every patient on the target
        failed = np.logical_or.accumulate(FAILING[obs] & (t >= 1), axis=1)
        assert failed.sum() >= 20 and (~failed).sum() >= 20  # both phases are in the records
        assert (acts[~failed] == tar_greedy[~failed]).mean() > 0.7  # before failure the target acts
        assert (acts[failed] == exp_greedy[failed]).mean() > 0.7  # from the failing visit on, the expert


def test_switch_on_failure_refuses_out_of_order_calls():
    pi_b = gym.make(IDS["II"], observation="grid").unwrapped.logging_policy
    cell = int(GridDiscretizer()(np.array([4.5, 300.0])))
    pi_b.action_probs(cell, 0)
    pi_b.action_probs(cell, 1)
    with pytest.raises(RuntimeError, match="history-dependent and must see every visit"):
        pi_b.action_probs(cell, 3)  # visit 2 skipped
    pi_b.reset()
    with pytest.raises(RuntimeError, match="must see every visit of its episodes in order"):
        pi_b.action_probs(cell, 1)  # no visit 0 since reset
    pi_b.reset()
    np.testing.assert_array_equal(pi_b.action_probs(cell, 0), pi_b.first.table[0, cell])
    np.testing.assert_array_equal(pi_b.action_probs(cell, 1), pi_b.second.table[1, cell])  # failed at visit 1
    with pytest.raises(ValueError, match="outside"):
        pi_b.episode_probs(np.array([0, 100]))
    with pytest.raises(ValueError, match="integers"):
        pi_b.probs(np.array([1.5]), np.array([0]), np.array([False]))
    tar, exp = tabular_policies("I")
    with pytest.raises(ValueError, match="differ in shape"):
        SwitchOnFailure(tar, TabularPolicy(exp.table[:3]))


def test_bad_role_arguments_raise():
    with pytest.raises(ValueError, match="roles must be one of"):
        gym.make(IDS["I"], roles="paper2")
    with pytest.raises(ValueError, match="logging must be one of"):
        gym.make(IDS["II"], logging="doctor")
    with pytest.raises(ValueError, match="roles must be one of"):
        tabular_policies("I", roles="0.2.0")
    with pytest.raises(ValueError, match="roles must be one of"):
        gym.make(IDS["II"], roles=["paper"])
    with pytest.raises(ValueError, match="logging must be one of"):
        gym.make(IDS["II"], logging=1)
    with pytest.raises(ValueError, match=r"n_episodes must be an integer in \[2, 1000\]"):
        premise("I", n_episodes=1)
    with pytest.raises(ValueError, match="unknown case"):
        premise("III")


def test_case2_diagnostics_refuses_an_absent_subtype():
    diag = case2_diagnostics(n_episodes=4, seed=0)  # the paper's population: subtype M only
    assert (diag["target"].subtype == 0).all()
    diag["target"].value(0)
    with pytest.raises(ValueError, match="0 patients of subtype 1"):
        diag["target"].value(1)


def _check_premise(case: str, n: int) -> None:
    p = premise(case, n, seed=0)
    assert p.target.n_episodes == p.expert.n_episodes == n
    diff = p.expert.returns - p.target.returns  # paired: the same patients and draws
    assert p.difference == pytest.approx(diff.mean())
    assert p.se2 == pytest.approx(2 * diff.std(ddof=1) / np.sqrt(n))
    assert p.target.defer_frequency == 0 and p.expert.defer_frequency == 1
    assert p.holds, str(p)  # the paper's premise: expert > target by more than 2 s.e.


@pytest.mark.parametrize("case", ["I", "II"])
def test_premise_expert_beats_target_200_paired_episodes(case):
    # Measured once (seed 0, 1000 episodes; declared roles, not tuned): Case I expert − target
    # +4.358 ± 0.182, Case II +11.228 ± 0.191 (the slow test below).
    _check_premise(case, 200)


@pytest.mark.slow
@pytest.mark.parametrize("case", ["I", "II"])
def test_premise_expert_beats_target_1000_paired_episodes(case):
    _check_premise(case, 1000)


def test_box_and_grid_logging_give_the_same_records():
    """The Box env seen through the grid is the same MDP: the same seed logs the same actions and cells."""
    box, grid = (gym.make(IDS["I"], observation=o) for o in ("box", "grid"))
    a = collect(box, box.unwrapped.logging_policy, 4, seed=21, batch_size=4)
    b = collect(grid, grid.unwrapped.logging_policy, 4, seed=21, batch_size=4)
    np.testing.assert_array_equal(a.actions, b.actions)
    np.testing.assert_array_equal(GridDiscretizer().transform(a.observations), b.observations)
    np.testing.assert_array_equal(a.rewards, b.rewards)


GOLDEN_0_1_0 = Path(__file__).parent / "data" / "hiv_roles_0_1_0.npz"


def test_old_roles_reproduce_0_1_0_bitwise():
    """roles="0.1.0" is sltd 0.1.0's env: tables and expert-logged data (both collect paths) bit for bit.

    ``tests/data/hiv_roles_0_1_0.npz`` was written by the 0.1.0 code (the main tree before issue
    12, ``PYTHONPATH=/work/main``) with the loop below; nothing here is recomputed from the new code.
    """
    golden = np.load(GOLDEN_0_1_0)
    for case in ("I", "II"):
        for obs in ("grid", "box"):
            env = gym.make(IDS[case], observation=obs, roles="0.1.0")
            u = env.unwrapped
            for vec in (None, False) if obs == "grid" else (None,):  # (the golden also holds the box loop)
                d = collect(env, u.expert_policy, 3, seed=3, batch_size=3, vectorized=vec)
                for name in ("actions", "rewards", "observations"):
                    np.testing.assert_array_equal(np.asarray(getattr(d, name)), golden[f"{case}.{obs}.{vec}.{name}"])
        tar, exp = tabular_policies(case, roles="0.1.0")
        np.testing.assert_array_equal(tar.table, golden[f"{case}.target.table"])
        np.testing.assert_array_equal(exp.table, golden[f"{case}.expert.table"])
    # Power: the paper's roles are another env (Case I expert, Case II target, expert and population).
    assert not np.array_equal(tabular_policies("I")[1].table, golden["I.expert.table"])
    assert not np.array_equal(tabular_policies("II")[0].table, golden["II.target.table"])
