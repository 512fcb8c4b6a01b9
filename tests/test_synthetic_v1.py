"""sltd/Synthetic-v1 (delayed harm): its design, its true-model criteria, its env shells."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from sltd_envs.core.tabular import mixture_table, policy_q_values
from sltd_envs.synthetic.v1 import SyntheticV1Params, calibrate
from sltd_envs.synthetic.v1 import model as m

RISKY = list(m.RISKY_STATES)


@pytest.fixture(scope="module")
def true_model():
    P, R = m.transition_model()
    return P, R, m.target_table(), m.expert_table()


# --- the design ------------------------------------------------------------------------------
def test_structure(true_model):
    P, R, _, _ = true_model
    assert P.shape == (15, 9, 2, 9) and R.shape == (15, 9, 2)
    np.testing.assert_allclose(P.sum(-1), 1.0, atol=1e-12)
    assert np.all(P >= 0)
    expected = np.where(np.arange(9) == m.TRAP_STATE, -5.0, 1.0)
    np.testing.assert_array_equal(R, np.broadcast_to(expected[None, :, None], R.shape))
    np.testing.assert_array_equal(P[:, m.SINK_STATE, :, m.SINK_STATE], 1.0)
    # The deteriorating state pays like a healthy one and its fate does not depend on the action.
    assert R[0, m.DETERIORATING_STATE, 0] == 1.0
    np.testing.assert_array_equal(P[:, 8, 0], P[:, 8, 1])
    assert np.all(P[:, 8, :, m.TRAP_STATE] == 1.0)


def test_harm_is_delayed_and_invisible_one_step_ahead(true_model):
    P, R, tar, exp = true_model
    safe = m.safe_action()
    for t in range(15):
        for s in RISKY:
            good, bad = P[t, s, safe[t]], P[t, s, 1 - safe[t]]
            assert bad[m.TRAP_STATE] < good[m.TRAP_STATE]  # the unsafe action falls *less* at once ...
            assert bad[m.DETERIORATING_STATE] > 0 and good[m.DETERIORATING_STATE] == 0  # ... and harms later
    # Two steps ahead, the unsafe action is far worse: P(in the trap at t + 2).
    two = np.einsum("tsax,txby,tb->tsay", P[:-1], P[1:], np.full((14, 2), 0.5))[..., m.TRAP_STATE]
    for t in range(14):
        for s in RISKY:
            assert two[t, s, 1 - safe[t]] > two[t, s, safe[t]] + 0.2
    # The one-step look-ahead strictly prefers the target in 2, 3, 4 before the last step.
    v_tar, v_exp = m.one_step_values(P, R, tar, exp)
    assert np.all(v_tar[:-1, RISKY] > v_exp[:-1, RISKY])
    np.testing.assert_array_equal(v_tar[-1], 0.0)


def test_one_step_values_match_a_plain_loop(true_model):
    P, R, tar, exp = true_model
    v_tar, v_exp = m.one_step_values(P, R, tar, exp)
    for t in range(15):
        for s in range(9):
            for pi, v in ((tar, v_tar), (exp, v_exp)):
                want = 0.0
                if t < 14:
                    want = sum(pi[t, s, a] * P[t, s, a, x] * R[t + 1, x, 0] for a in range(2) for x in range(9))
                assert v[t, s] == pytest.approx(want, abs=1e-12)
    with pytest.raises(ValueError, match="needs rewards of the state alone"):
        m.one_step_values(P, R + np.arange(2), tar, exp)


def test_policies():
    tar, exp = m.target_table(), m.expert_table()
    window = SyntheticV1Params().in_window(np.arange(15))
    for s in RISKY:
        assert np.all(tar[~window, s, 1] == 1) and np.all(tar[window, s, 0] > 0.5)
        assert np.all(exp[np.arange(15), s, m.safe_action()] > 0.5)
    # The expert lapses in 5 (greedy a1) where the target is sensible (a0).
    assert np.all(exp[:, m.LAPSE_STATE, 1] > 0.5) and np.all(tar[:, m.LAPSE_STATE, 0] == 1)


def test_the_expert_is_worse_where_it_lapses(true_model):
    """Under any common continuation (the optimal mixture's), the target's choice in 5 is the better one."""
    P, R, tar, exp = true_model
    g = m.full_rule(P, R, tar, exp)
    _, V = policy_q_values(P, R, mixture_table(tar, exp, g))
    q = R + np.einsum("tsax,tx->tsa", P, V[1:])
    gain = np.einsum("tsa,tsa->ts", exp - tar, q)
    assert np.all(gain[:-1, m.LAPSE_STATE] < -0.5)
    assert not g[:, m.LAPSE_STATE].any()


# --- the rules on the true model, against independent oracles ------------------------------------
def test_full_rule_matches_sltd_planner_on_the_true_model(true_model):
    """One sample of the true model through Algorithm 1's plain loop gives the same decisions."""
    from agents.sltd.planner import plan_loop

    P, R, tar, exp = true_model
    for cost in (0.0, 0.5, 2.0):
        _, dec = plan_loop([[P[t][None] for t in range(15)]], [[R[t][None] for t in range(15)]], tar, exp, cost, 0.5)
        np.testing.assert_array_equal(m.full_rule(P, R, tar, exp, cost), dec)


def test_full_rule_is_optimal_by_brute_force_on_a_short_horizon():
    """On the last 3 steps, none of 300 random deterministic rules does better from any state."""
    P, R = m.transition_model()
    tar, exp = m.target_table(), m.expert_table()
    Ps, Rs, ts, es = P[-3:], R[-3:], tar[-3:], exp[-3:]
    g = m.full_rule(Ps, Rs, ts, es)
    best = policy_q_values(Ps, Rs, mixture_table(ts, es, g))[1][0]
    rng = np.random.default_rng(0)
    for _ in range(300):
        other = rng.random(g.shape) < 0.5
        v = policy_q_values(Ps, Rs, mixture_table(ts, es, other))[1][0]
        assert np.all(v <= best + 1e-9)


def test_disagreement_rule_matches_the_agent(true_model):
    from agents import DisagreementDefer, collect

    P, R, tar, exp = true_model
    env = gym.make("sltd/Synthetic-v1")
    u = env.unwrapped
    data = collect(env, u.expert_policy, n_episodes=3, seed=0)
    g = DisagreementDefer().fit(data, u.target_policy, u.expert_policy)
    np.testing.assert_array_equal(g.decisions, m.disagreement_rule(tar, exp))


def test_exact_values_match_docstring_and_agents_exact_value(true_model):
    from agents import exact_value

    P, R, tar, exp = true_model
    v = m.exact_values()
    documented = {"target": -3.506, "expert": 1.224, "full": 8.276, "one_step": -3.506, "disagreement": 3.902}
    for key, value in documented.items():
        assert v[key] == pytest.approx(value, abs=5e-4), key
    for name, g in m.rules().items():
        key = {"never": "target", "always": "expert"}.get(name, name)
        ev = exact_value(P, R, tar, exp, g.astype(float))
        assert ev.value_mean == pytest.approx(v[key], abs=1e-10)
        assert ev.defer_frequency == pytest.approx(v[key + "_defer"], abs=1e-10)


def test_env_and_module_docstrings_print_the_exact_values():
    """The tables users read are the numbers :func:`exact_values` computes (3 decimals)."""
    import re

    from sltd_envs.synthetic.v1.env import SyntheticV1Env

    v = m.exact_values()
    rows = {
        "target": ("target", "target (never defer)"),
        "expert": ("expert", "expert (always defer)"),
        "full": ("true-model full rule (optimal deferral)", "true-model full rule (optimal, c = 0)"),
        "one_step": ("true-model one-step rule", "true-model one-step rule"),
        "disagreement": ("`DisagreementDefer`", "``DisagreementDefer`` (greedy actions differ)"),
    }
    for key, (env_label, module_label) in rows.items():
        want = (round(v[key], 3), round(v[key + "_defer"], 3))
        env_row = re.search(rf"\| {re.escape(env_label)} \| (\S+) \| (\S+) \|", SyntheticV1Env.__doc__)
        assert env_row and tuple(map(float, env_row.groups())) == want, (key, env_row and env_row.groups())
        module_row = re.search(rf"{re.escape(module_label)}\s+(\S+)\s+(\S+)\n", m.__doc__)
        assert module_row and tuple(map(float, module_row.groups())) == want, (key, module_row and module_row.groups())


def test_true_model_criteria():
    """Issue 12 item 4: the full rule beats the one-step rule and DisagreementDefer by >= 0.5; expert > target."""
    v = m.exact_values()
    assert v["full"] - v["one_step"] >= 0.5
    assert v["full"] - v["disagreement"] >= 0.5
    assert v["expert"] > v["target"]
    assert v["full"] > v["expert"]
    # The one-step rule never defers where the harm starts.
    assert not m.rules()["one_step"][:, RISKY].any()


def test_defaults_are_the_declared_calibration():
    chosen, rows = calibrate.search()
    assert chosen == SyntheticV1Params()
    assert len(rows) == int(np.prod([len(v) for v in calibrate.GRID.values()]))
    c = calibrate.criteria(chosen)
    assert c["ok"] and c["margin"] == max(r["margin"] for _, r in rows if r["ok"])


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"doom": 1.5}, "SyntheticV1Params.doom must be a probability in"),
        ({"lure": float("nan")}, "SyntheticV1Params.lure must be a probability in"),
        ({"window_harm": (0.3,)}, "SyntheticV1Params.window_harm must be a pair of probabilities"),
        ({"harm": 0.99, "risky_fall": 0.5}, "lure \\* risky fall \\+ harm must be <= 1"),
        ({"stall": 0.8, "corridor_fall": 0.3}, r"stall \+ corridor_fall must be <= 1"),
        ({"window": (12, 5)}, r"SyntheticV1Params.window must be integer steps"),
    ],
)
def test_bad_params(kwargs, match):
    with pytest.raises(ValueError, match=match):
        SyntheticV1Params(**kwargs)


def test_bad_param_types():
    with pytest.raises(TypeError, match="SyntheticV1Params.doom must be a real number, got str"):
        SyntheticV1Params(doom="1")
    from sltd_envs.synthetic import SyntheticParams

    with pytest.raises(TypeError, match="params must be a SyntheticV1Params, got SyntheticParams"):
        m.transition_model(SyntheticParams())


# --- the env shells ----------------------------------------------------------------------------
ENV_ID = "sltd/Synthetic-v1"


def make_vec(n, **kw):
    return gym.make_vec(ENV_ID, num_envs=n, vectorization_mode="vector_entry_point", **kw)


def test_registered_with_v0s_horizon_and_declarations():
    import sltd_envs

    assert ENV_ID in sltd_envs.ENV_IDS
    assert gym.spec(ENV_ID).max_episode_steps == gym.spec("sltd/Synthetic-v0").max_episode_steps == m.HORIZON
    env = gym.make(ENV_ID)
    u = env.unwrapped
    assert u.reward_inputs == "state" and u.logging_policy is u.expert_policy
    assert u.target_policy.env_id == u.expert_policy.env_id == ENV_ID
    P, R = u.transition_model()
    P0, R0 = m.transition_model()
    np.testing.assert_array_equal(P, P0)
    np.testing.assert_array_equal(R, R0)
    np.testing.assert_array_equal(u.target_policy.table, m.target_table())
    np.testing.assert_array_equal(u.expert_policy.table, m.expert_table())
    vu = make_vec(2).unwrapped
    assert vu.reward_inputs == "state" and vu.logging_policy is vu.expert_policy
    np.testing.assert_array_equal(vu.expert_policy.table, m.expert_table())
    other = SyntheticV1Params(doom=0.5)
    np.testing.assert_array_equal(
        gym.make(ENV_ID, params=other).unwrapped.transition_model()[0], m.transition_model(other)[0]
    )
    with pytest.raises(TypeError, match="params must be a SyntheticV1Params, got dict"):
        gym.make(ENV_ID, params={"doom": 0.5})
    with pytest.raises(TypeError, match="params must be a SyntheticV1Params, got dict"):
        make_vec(2, params={"doom": 0.5})


def test_vector_env_with_one_sub_env_replays_the_scalar_env():
    """Same seed, same actions: the one-env vector env draws the same uniforms, so the same first episode."""
    for seed in (0, 1, 2):
        scalar = gym.make(ENV_ID)
        vec = make_vec(1)
        obs, info = scalar.reset(seed=seed)
        vobs, vinfo = vec.reset(seed=seed)
        rng = np.random.default_rng(seed + 77)
        for _ in range(m.HORIZON):
            a = int(rng.integers(2))
            obs, r, term, trunc, info = scalar.step(a)
            vobs, vr, vterm, vtrunc, vinfo = vec.step(np.array([a]))
            assert (obs, r, term, trunc, info["t"]) == (vobs[0], vr[0], vterm[0], vtrunc[0], vinfo["t"][0])
        assert trunc


def _counts(obs_t_a_next, shape):
    counts = np.zeros(shape)
    for t, s, a, x in obs_t_a_next:
        np.add.at(counts, (t, s, a, x), 1)
    return counts


def test_sampled_transitions_match_the_true_model():
    """Scalar and vector envs both sample the model they declare (pooled chi-square, with a power check)."""
    from tests.test_vector_envs import _pooled_chi2

    P, _ = m.transition_model()
    rng = np.random.default_rng(1001)
    envs = make_vec(2000)
    obs, info = envs.reset(seed=1)
    rows = []
    for _ in range(m.HORIZON):
        a = rng.integers(0, 2, size=envs.num_envs)
        nxt, _, _, _, new_info = envs.step(a)
        rows.append((info["t"], obs, a, nxt))
        obs, info = nxt, new_info
    vec_counts = _counts(rows, P.shape)
    env = gym.make(ENV_ID)
    env.reset(seed=2)
    rows = []
    for _ in range(600):
        obs, info = env.reset()
        for _ in range(m.HORIZON):
            a = int(rng.integers(2))
            nxt, _, _, _, new_info = env.step(a)
            rows.append((info["t"], obs, a, nxt))
            obs, info = nxt, new_info
    scalar_counts = _counts(rows, P.shape)
    for counts in (vec_counts, scalar_counts):
        p_value, dof = _pooled_chi2(counts, P)
        assert dof > 30 and p_value > 1e-3
    # Power: the same counts reject no lure, and the calibration grid's softer harm level.
    for wrong in (SyntheticV1Params(lure=1.0), SyntheticV1Params(harm=0.3, window_harm=(0.2, 0.4))):
        assert _pooled_chi2(vec_counts + scalar_counts, m.transition_model(wrong)[0])[0] < 1e-6


@pytest.mark.parametrize("vectorized", [False, True])
def test_monte_carlo_agrees_with_exact_values(vectorized):
    from agents import DeferralPolicy, evaluate

    env = gym.make(ENV_ID)
    u = env.unwrapped
    v = m.exact_values()
    for name, key in (("full", "full"), ("disagreement", "disagreement")):
        g = m.rules()[name]
        rule = DeferralPolicy(g.astype(float), g, method=name)
        res = evaluate(ENV_ID, u.target_policy, u.expert_policy, rule, n_episodes=1000, seed=5, vectorized=vectorized)
        assert abs(res.value_mean - v[key]) < 1.5 * res.value_se2, (name, res)  # 3 s.e.
        assert res.defer_frequency == pytest.approx(v[key + "_defer"], abs=0.03)


# --- learned methods, after the parameters were committed ---------------------------------------
#: Expert episodes of batch data (issue 12, item 4) and the seeds of the over-seeds check.
N_EPISODES = 1000
SEEDS = (0, 1, 2)
#: The methods that look no further than the first reward an action affects, as they exist
#: today (their reward labels are the immediate reward; see the report for the labels to add).
from agents.baselines._common import MYOPIC_LABELS  # noqa: E402

#: Every myopic method: the one-step variant, both supervised baselines under every myopic label, the data-free rule.
MYOPIC = (
    "SLTD-one_step",
    *(f"{b} ({lab})" for b in ("Madras", "Mozannar") for lab in MYOPIC_LABELS),
    "DisagreementDefer",
)
_LEARNED: dict[int, dict[str, float]] = {}


def learned_best(seed: int) -> dict[str, float]:
    """Best exact value over the declared grids (registry's COSTS x THRESHOLDS, ALPHAS) per method, K=200, B=5."""
    if seed in _LEARNED:
        return _LEARNED[seed]
    from agents import SLTD, DisagreementDefer, MadrasDefer, MozannarDefer, collect, exact_value
    from agents.experiments.registry import fit_method_grid

    env = gym.make(ENV_ID)
    u = env.unwrapped
    P, R = u.transition_model()
    tar, exp = u.target_policy, u.expert_policy
    data = collect(env, u.logging_policy, n_episodes=N_EPISODES, seed=seed)
    agents = {
        "SLTD": SLTD(n_samples=200, n_bootstraps=5, seed=seed),
        "SLTD-one_step": SLTD(n_samples=200, n_bootstraps=5, variant="one_step", seed=seed),
        # Every myopic label of the supervised baselines (return_to_go is not myopic).
        **{f"Madras ({lab})": MadrasDefer(label=lab) for lab in MYOPIC_LABELS},
        # As deferral rules beside the fixed target (act="target"): with act="recommender"
        # Mozannar replaces the target by its own recommender, a different policy class that
        # the optimal *deferral* rule does not bound (it reaches 11.9 here; see the README).
        **{f"Mozannar ({lab})": MozannarDefer(label=lab, act="target") for lab in MYOPIC_LABELS},
        "DisagreementDefer": DisagreementDefer(),
    }
    best = {}
    for name, agent in agents.items():
        fitted = fit_method_grid(agent, data, tar, exp)
        best[name] = max(exact_value(P, R, tar, exp, g).value_mean for _, g in fitted)
    _LEARNED[seed] = best
    return best


def test_learned_sltd_beats_every_myopic_method_one_seed():
    best = learned_best(SEEDS[0])
    v = m.exact_values()
    assert best["SLTD"] <= v["full"] + 1e-9  # nothing beats the optimal rule
    assert best["SLTD"] > v["expert"] and best["SLTD"] > v["target"]
    for name in MYOPIC:
        assert best["SLTD"] - best[name] >= 0.5, (name, best)


@pytest.mark.slow
def test_learned_sltd_beats_every_myopic_method_over_seeds():
    """By >= 0.5 on every seed, and by more than the spread of any method's best over the seeds."""
    per_seed = [learned_best(s) for s in SEEDS]
    spread = max(max(b[k] for b in per_seed) - min(b[k] for b in per_seed) for k in per_seed[0])
    gaps = [b["SLTD"] - max(b[k] for k in MYOPIC) for b in per_seed]
    assert min(gaps) >= 0.5, gaps
    assert min(gaps) > spread, (gaps, spread)
