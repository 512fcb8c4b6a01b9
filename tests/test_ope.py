"""Off-policy evaluation (agents.ope): plain-loop oracles, the bootstrap, exact values, bad input.

The vectorized estimators are checked against plain per-episode loops written as the
estimators are stated (Precup et al. 2000; Jiang & Li 2016), against a dense model built
cell by cell, and their intervals against exact values on Synthetic-v0 and FrozenLake.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import sltd_envs  # noqa: F401  (registers the envs)
from agents import DeferralPolicy, EpisodeDataset, collect, exact_value, ope
from sltd_envs.core.policies import TabularPolicy, epsilon_soft
from sltd_envs.core.tabular import tabular_model
from sltd_envs.synthetic.model import transition_model

# --- declared beforehand: the problems, the rule set, the seeds (see declare_G.md) ---------
#: FrozenLake: slippery 4x4, T = 100 (its max_episode_steps); expert = γ-discounted value
#: iteration (γ = 0.99) on the exact model, ε-soft; target = the expert with the greedy
#: action rolled by one in 6 states drawn by default_rng(1), equally ε-soft.
FL_EPSILON, FL_CORRUPT, FL_GAMMA = 0.2, 6, 0.99
#: Seed of the three random rules (each (t, s) deferred with probability 1/2).
RULE_SEED = 2026


def value_iteration_greedy(P1: np.ndarray, R1: np.ndarray, gamma: float, n_iter: int = 2000) -> np.ndarray:
    """Greedy actions (S,) of discounted value iteration on a stationary model (S, A, S), (S, A)."""
    V = np.zeros(P1.shape[0])
    for _ in range(n_iter):
        V = (R1 + gamma * P1 @ V).max(axis=1)
    return (R1 + gamma * P1 @ V).argmax(axis=1)


def frozenlake_problem(env_id: str = "FrozenLake-v1", horizon: int | None = None, n_corrupt: int = FL_CORRUPT,
                       epsilon: float = FL_EPSILON, **kwargs):  # fmt: skip
    """``(env, P, R, p0, target, expert)`` of a toy-text env: an ε-soft VI expert and a corrupted target."""
    env = gym.make(env_id, **kwargs)
    T = env.spec.max_episode_steps if horizon is None else horizon
    P, R, p0 = tabular_model(env, T)
    S, A = P.shape[1] - 1, P.shape[2]
    greedy = value_iteration_greedy(np.asarray(P[0]), np.asarray(R[0]), FL_GAMMA)[:S]
    cells = np.random.default_rng(1).choice(S, n_corrupt, replace=False)
    wrong = greedy.copy()
    wrong[cells] = (wrong[cells] + 1) % A
    expert = TabularPolicy(epsilon_soft(np.tile(greedy, (T, 1)), epsilon, A), "expert")
    target = TabularPolicy(epsilon_soft(np.tile(wrong, (T, 1)), epsilon, A), "target")
    return env, P, R, p0, target, expert


def rule_set(target, expert) -> dict[str, DeferralPolicy]:
    """The rule set fixed beforehand: never, always, disagreement, three random rules, one permanent."""
    T, S, _ = target.table.shape
    disagree = (target.table.argmax(-1) != expert.table.argmax(-1)).astype(float)
    rng = np.random.default_rng(RULE_SEED)
    rules = {"never": DeferralPolicy.never(T, S), "always": DeferralPolicy.always(T, S),
             "disagree": DeferralPolicy(disagree)}  # fmt: skip
    for i in range(3):
        rules[f"random{i}"] = DeferralPolicy((rng.random((T, S)) < 0.5).astype(float))
    rules["disagree-permanent"] = DeferralPolicy(disagree, permanent=True)
    return rules


def synthetic_problem():
    env = gym.make("sltd/Synthetic-v0")
    u = env.unwrapped
    P, R = transition_model()
    return env, P, R, 0, u.target_policy, u.expert_policy


# --- plain-loop oracles ---------------------------------------------------------------------
def loop_pi(rule, target, expert, acting=None):
    """A function ``pi(t, s, handed) -> (probabilities, handed_after)`` of the evaluated policy, by hand."""
    g = np.asarray(getattr(rule, "decisions", rule), dtype=float)
    permanent = bool(getattr(rule, "permanent", False))
    act = (acting if acting is not None else target).table
    exp = expert.table

    def pi(t, s, handed):
        if permanent:
            deferred = handed or g[t, s] > 0
            return (exp[t, s] if deferred else act[t, s]), deferred
        return g[t, s] * exp[t, s] + (1 - g[t, s]) * act[t, s], False

    return pi


def loop_weights(data, pi, mu):
    """Per episode: lists of (t, s, a, r, s', terminated, rho) and the cumulative weights."""
    out = []
    for ep in data:
        handed, w, rows = False, 1.0, []
        for k in range(len(ep)):
            s, a = int(ep.observations[k]), int(ep.actions[k])
            t = int(ep.timesteps[k])
            p, handed_next = pi(t, s, handed)
            rho = p[a] / mu(t, s)[a]
            w *= rho
            rows.append((t, s, a, float(ep.rewards[k]), int(ep.observations[k + 1]), bool(ep.terminations[k]),
                         rho, w, handed))  # fmt: skip
            handed = handed_next
        out.append(rows)
    return out


def loop_is(data, pi, mu, method):
    eps = loop_weights(data, pi, mu)
    N, T = len(eps), data.horizon
    if method == "is":
        return sum(rows[-1][7] * sum(r[3] for r in rows) for rows in eps) / N
    if method == "wis":
        return sum(rows[-1][7] * sum(r[3] for r in rows) for rows in eps) / sum(rows[-1][7] for rows in eps)
    if method == "pdis":
        return sum(r[7] * r[3] for rows in eps for r in rows) / N
    total = 0.0  # pdwis: a terminated episode keeps its final weight at later steps
    for t in range(T):
        num = sum(rows[t][7] * rows[t][3] for rows in eps if len(rows) > t)
        den = sum(rows[min(t, len(rows) - 1)][7] for rows in eps)
        total += num / den if den > 0 else 0.0
    return total


def loop_model(data):
    """Dense fitted model (T, S, A, S + 1) and rewards, cell by cell, with the documented fallback."""
    T, S, A = data.horizon, data.n_states, data.n_actions
    n1, x1, r1 = {}, {}, {}
    for ep in data:
        for k in range(len(ep)):
            t, s, a = int(ep.timesteps[k]), int(ep.observations[k]), int(ep.actions[k])
            s2 = S if ep.terminations[k] else int(ep.observations[k + 1])
            for key in ((t, s, a), ("p", s, a), ("q", s)):
                n1[key] = n1.get(key, 0) + 1
                r1[key] = r1.get(key, 0.0) + float(ep.rewards[k])
                x1.setdefault(key, {})
                x1[key][s2] = x1[key].get(s2, 0) + 1
    Ph, Rh = np.zeros((T, S, A, S + 1)), np.zeros((T, S, A))
    for t in range(T):
        for s in range(S):
            for a in range(A):
                for key in ((t, s, a), ("p", s, a), ("q", s)):
                    if key in n1:
                        for s2, c in x1[key].items():
                            Ph[t, s, a, s2] = c / n1[key]
                        Rh[t, s, a] = r1[key] / n1[key]
                        break
                else:
                    Ph[t, s, a, S] = 1.0  # never logged: the episode ends, reward 0
    return Ph, Rh


def loop_q(Ph, Rh, pi):
    """Q[t][(s, handed)] (A,) and V by backward recursion on the augmented state."""
    T, S, A, _ = Ph.shape
    V = {(T, s, h): 0.0 for s in range(S + 1) for h in (False, True)}
    Q = {}
    for t in range(T - 1, -1, -1):
        for h in (False, True):
            V[(t, S, h)] = 0.0
            for s in range(S):
                p, h2 = pi(t, s, h)
                q = np.array([Rh[t, s, a] + sum(Ph[t, s, a, x] * V[(t + 1, x, h2)] for x in range(S + 1))
                              for a in range(A)])  # fmt: skip
                Q[(t, s, h)] = q
                V[(t, s, h)] = float(p @ q)
    return Q, V


def loop_dr(data, pi, mu, model_data=None):
    """Jiang & Li's per-decision DR, the model fitted on ``model_data`` (default: the same episodes)."""
    Q, V = loop_q(*loop_model(data if model_data is None else model_data), pi)
    total = 0.0
    for rows in loop_weights(data, pi, mu):
        run = 0.0  # Jiang & Li's recursion V_DR = V(x) + rho (r + V_DR' - Q(x, a)), backwards
        for t, s, a, r, _, _, rho, _, h in reversed(rows):
            run = V[(t, s, h)] + rho * (r + run - Q[(t, s, h)][a])
        total += run
    return total / len(data)


def loop_wdr(data, pi, mu):
    """Weighted per-decision DR (Thomas & Brunskill 2016): w_t over sum_i w_it, terminated episodes padded."""
    Q, V = loop_q(*loop_model(data), pi)
    eps = loop_weights(data, pi, mu)
    N = len(eps)

    def den(t):  # sum_i w_it, a terminated episode keeping its final weight; N before the first step
        return N if t < 0 else sum(rows[min(t, len(rows) - 1)][7] for rows in eps)

    total = 0.0
    for rows in eps:
        for k, (t, s, a, r, _, _, _, w, h) in enumerate(rows):
            w_before = rows[k - 1][7] if k > 0 else 1.0
            total += w / den(t) * (r - Q[(t, s, h)][a]) + w_before / den(t - 1) * V[(t, s, h)]
    return total


def loop_fqe(data, pi):
    """Fitted Q evaluation as a regression loop: each cell's Q is the mean of r + V_{t+1}(s') over its level."""
    T, S, A = data.horizon, data.n_states, data.n_actions
    groups = {}  # (t, s, a), then (s, a) over all steps, then (s,): the logged (reward, next state) pairs
    for ep in data:
        for k in range(len(ep)):
            t, s, a = int(ep.timesteps[k]), int(ep.observations[k]), int(ep.actions[k])
            pair = (float(ep.rewards[k]), S if ep.terminations[k] else int(ep.observations[k + 1]))
            for key in ((t, s, a), (s, a), (s,)):
                groups.setdefault(key, []).append(pair)
    V = {(s, h): 0.0 for s in range(S + 1) for h in (False, True)}
    for t in range(T - 1, -1, -1):
        newV = {(S, h): 0.0 for h in (False, True)}
        for s in range(S):
            for h in (False, True):
                p, h2 = pi(t, s, h)
                q = np.zeros(A)
                for a in range(A):
                    pairs = groups.get((t, s, a)) or groups.get((s, a)) or groups.get((s,))
                    if pairs:  # the regression target r + V_{t+1}(s'), averaged over the cell
                        q[a] = np.mean([r + V[(x, h2)] for r, x in pairs])
                newV[(s, h)] = float(p @ q)
        V = newV
    return float(np.mean([V[(int(ep.observations[0]), False)] for ep in data]))


def most_logged(data) -> TabularPolicy:
    """The deterministic policy taking the most logged action of each (t, s) (action 0 where none is)."""
    counts = np.zeros((data.horizon, data.n_states, data.n_actions))
    tr = data.transitions()
    np.add.at(counts, (tr["t"], tr["obs"], tr["action"]), 1.0)
    return TabularPolicy(epsilon_soft(counts.argmax(-1), 0.0, data.n_actions), "most logged")


def small_frozenlake(n_episodes=40, seed=3):
    env, P, R, p0, tar, exp = frozenlake_problem()
    return collect(env, exp, n_episodes, seed=seed), tar, exp


@pytest.fixture(scope="module")
def fl_small():
    return small_frozenlake()


@pytest.fixture(scope="module")
def syn_small():
    env, _, _, _, tar, exp = synthetic_problem()
    return collect(env, exp, 60, seed=5), tar, exp


def _rules_for_oracle(tar, exp):
    rules = rule_set(tar, exp)
    T, S = tar.table.shape[:2]
    stochastic = np.random.default_rng(4).random((T, S))  # a stochastic per-step rule: g in [0, 1]
    return [rules["never"], rules["disagree"], rules["random0"], rules["disagree-permanent"], stochastic]


@pytest.mark.parametrize("method", ope.IS_METHODS)
@pytest.mark.parametrize("problem", ["fl_small", "syn_small"])
def test_is_family_matches_plain_loops(method, problem, request):
    data, tar, exp = request.getfixturevalue(problem)
    for rule in _rules_for_oracle(tar, exp):
        mu = lambda t, s: exp.table[t, s]  # noqa: E731
        final = [rows[-1][7] for rows in loop_weights(data, loop_pi(rule, tar, exp), mu)]
        if method in ("wis", "pdwis") and max(final) == 0:
            # Every trajectory weight is 0: the self-normalised estimates are 0/0 (at the last steps), and say so.
            with pytest.raises(ValueError, match="every logged episode has importance weight 0"):
                ope.estimate(data, tar, exp, rule, method=method, n_boot=40)
            continue
        want = loop_is(data, loop_pi(rule, tar, exp), mu, method)
        got = ope.estimate(data, tar, exp, rule, method=method, n_boot=40).value
        assert got == pytest.approx(want, rel=1e-9, abs=1e-12)


@pytest.mark.parametrize("problem", ["fl_small", "syn_small"])
def test_dr_and_fqe_match_plain_loops(problem, request):
    data, tar, exp = request.getfixturevalue(problem)
    for rule in _rules_for_oracle(tar, exp)[1:]:
        pi = loop_pi(rule, tar, exp)
        mu = lambda t, s: exp.table[t, s]  # noqa: E731
        dr = ope.estimate(data, tar, exp, rule, method="dr", n_boot=40, folds=1)
        assert dr.value == pytest.approx(loop_dr(data, pi, mu), rel=1e-9, abs=1e-12)
        wdr = ope.estimate(data, tar, exp, rule, method="wdr", n_boot=40, folds=1)
        assert wdr.value == pytest.approx(loop_wdr(data, pi, mu), rel=1e-9, abs=1e-12)
        # Cross-fitted DR: each fold corrected with the model of the other folds.
        for n_folds in (2, 3):
            fold = ope.crossfit_folds(data.n_episodes, n_folds, seed=5)
            want = sum(
                loop_dr(data.select(np.flatnonzero(fold == f)), pi, mu, data.select(np.flatnonzero(fold != f)))
                * np.sum(fold == f) for f in range(n_folds)
            ) / data.n_episodes  # fmt: skip
            got = ope.estimate(data, tar, exp, rule, method="dr", n_boot=40, folds=n_folds, seed=5).value
            assert got == pytest.approx(want, rel=1e-9, abs=1e-12)
        fqe = ope.estimate(data, tar, exp, rule, method="fqe", n_boot=40)
        assert fqe.value == pytest.approx(loop_fqe(data, pi), rel=1e-9, abs=1e-12)


def test_estimated_behavior_and_acting_policy_match_loops(fl_small):
    data, tar, exp = fl_small
    T, S, A = tar.table.shape
    counts = np.zeros((T, S, A))
    tr = data.transitions()
    np.add.at(counts, (tr["t"], tr["obs"], tr["action"]), 1.0)
    mu_hat = lambda t, s: counts[t, s] / counts[t, s].sum()  # noqa: E731
    # The evaluated policy: the most logged action of each (t, s), which mu_hat covers by construction.
    logged_best = most_logged(data)
    rule = DeferralPolicy.never(T, S)
    for method in ope.IS_METHODS + ("dr",):
        got = ope.estimate(data, logged_best, exp, rule, method=method, behavior_policy="estimate", n_boot=40, folds=1)
        got = got.value
        pi = loop_pi(rule, logged_best, exp)
        want = loop_dr(data, pi, mu_hat) if method == "dr" else loop_is(data, pi, mu_hat, method)
        assert got == pytest.approx(want, rel=1e-9)
    # DR needs no support: the expert's mass on unlogged actions goes through the model alone.
    got = ope.estimate(
        data, tar, exp, DeferralPolicy.always(T, S), method="dr", behavior_policy="estimate", n_boot=40, folds=1
    )
    assert got.value == pytest.approx(loop_dr(data, loop_pi(DeferralPolicy.always(T, S), tar, exp), mu_hat), rel=1e-9)
    # A rule with its own acting policy (another target) is evaluated with it, not with the target.
    other = TabularPolicy(np.roll(tar.table, 1, axis=-1) * 0.5 + 0.5 * exp.table, "other")
    rule = DeferralPolicy(rule_set(tar, exp)["random1"].probabilities)
    rule.acting_policy = other
    want = loop_dr(data, loop_pi(rule, tar, exp, acting=other), lambda t, s: exp.table[t, s])
    assert ope.estimate(data, tar, exp, rule, method="dr", n_boot=40, folds=1).value == pytest.approx(want, rel=1e-9)
    # A given behaviour policy equal to the expert is the default.
    a = ope.estimate(data, tar, exp, rule, method="pdis", behavior_policy=exp, n_boot=40)
    b = ope.estimate(data, tar, exp, rule, method="pdis", n_boot=40)
    assert a.value == b.value and a.behavior == "given" and b.behavior == "expert"


def test_fixed_and_refitted_weights_agree_on_the_full_data(fl_small):
    """The known-behaviour path (sparse sums) and the refitted one (dense per resample) share no code."""
    data, tar, exp = fl_small
    T, S, A = tar.table.shape
    counts = np.zeros((T, S, A))
    tr = data.transitions()
    np.add.at(counts, (tr["t"], tr["obs"], tr["action"]), 1.0)
    mu_hat = np.where(counts.sum(-1, keepdims=True) > 0, counts / np.maximum(counts.sum(-1, keepdims=True), 1), 1 / A)
    covered, never = most_logged(data), DeferralPolicy.never(T, S)
    for method in ("is", "pdis", "dr"):
        a = ope.estimate(data, covered, exp, never, method=method, behavior_policy=mu_hat, n_boot=40)
        b = ope.estimate(data, covered, exp, never, method=method, behavior_policy="estimate", n_boot=40)
        assert a.value == pytest.approx(b.value, rel=1e-9, abs=1e-12) and a.ess == pytest.approx(b.ess)
    rule = rule_set(tar, exp)["random0"]
    for method in ("dr", "wdr"):
        a = ope.estimate(data, tar, exp, rule, method=method, behavior_policy=mu_hat, n_boot=40)
        b = ope.estimate(data, tar, exp, rule, method=method, behavior_policy="estimate", n_boot=40)
        assert a.value == pytest.approx(b.value, rel=1e-9, abs=1e-12)
        assert not np.allclose(a.replicates, b.replicates)  # resamples refit mu_hat: other intervals


def test_weights_one_when_evaluating_the_behaviour_policy(syn_small):
    data, tar, exp = syn_small
    T, S = tar.table.shape[:2]
    mean_return = float(np.mean([ep.rewards.sum() for ep in data]))
    for method in ope.IS_METHODS:
        res = ope.estimate(data, tar, exp, DeferralPolicy.always(T, S), method=method, n_boot=40)
        assert res.value == pytest.approx(mean_return, rel=1e-12)
        assert res.ess == pytest.approx(data.n_episodes)


def test_bootstrap_replicates_refit_on_each_resample(fl_small, monkeypatch):
    data, tar, exp = fl_small
    rule = rule_set(tar, exp)["disagree-permanent"]
    covered = most_logged(data)  # mu_hat covers it on every resample
    never = DeferralPolicy.never(*tar.table.shape[:2])
    for method, behavior in (("dr", None), ("fqe", None), ("pdis", "estimate"), ("dr", "estimate")):
        tar_, rule_ = (covered, never) if behavior else (tar, rule)
        res = ope.estimate(data, tar_, exp, rule_, method=method, behavior_policy=behavior, seed=7, n_boot=40, folds=1)
        idx = ope.resample_indices(7, 40, data.n_episodes)
        # A resample may leave out the only logged visit of a covered action: the replicate then
        # reads the formula as it stands (the public call would refuse the resample's support).
        monkeypatch.setattr(ope, "_check_support", lambda *args: None)
        for b in (0, 13, 39):
            sub = ope.estimate(
                data.select(idx[b]), tar_, exp, rule_, method=method, behavior_policy=behavior, n_boot=40, folds=1
            )
            assert res.replicates[b] == pytest.approx(sub.value, rel=1e-9, abs=1e-12)
        assert res.low == pytest.approx(np.quantile(res.replicates, 0.025))
        assert res.high == pytest.approx(np.quantile(res.replicates, 0.975))
    # The same seed gives the same replicates bitwise; another seed other ones.
    again = ope.estimate(data, tar, exp, rule, method="fqe", seed=7, n_boot=40)
    other = ope.estimate(data, tar, exp, rule, method="fqe", seed=8, n_boot=40)
    assert np.array_equal(
        again.replicates, ope.estimate(data, tar, exp, rule, method="fqe", seed=7, n_boot=40).replicates
    )
    assert not np.array_equal(again.replicates, other.replicates)


def test_estimate_many_equals_estimate_and_chunking_does_not_matter(fl_small, monkeypatch):
    data, tar, exp = fl_small
    rules = list(rule_set(tar, exp).values())
    for method in ("pdwis", "dr"):
        many = ope.estimate_many(data, tar, exp, rules, method=method, n_boot=50, seed=2)
        for rule, res in zip(rules, many, strict=True):
            one = ope.estimate(data, tar, exp, rule, method=method, n_boot=50, seed=2)
            assert res.value == pytest.approx(one.value, rel=1e-9, abs=1e-12)
            np.testing.assert_allclose(res.replicates, one.replicates, rtol=1e-9, atol=1e-12)
    monkeypatch.setattr(ope, "CHUNK_ENTRIES", 1)  # one resample per chunk
    tiny = ope.estimate_many(data, tar, exp, rules, method="dr", n_boot=50, seed=2)  # as the last `many`
    for a, b in zip(tiny, many, strict=True):
        np.testing.assert_allclose(a.replicates, b.replicates, rtol=1e-9, atol=1e-12)


def test_policy_forms_are_equivalent(syn_small):
    data, tar, exp = syn_small
    T, S, A = tar.table.shape
    rule = rule_set(tar, exp)["random2"]
    base = ope.estimate(data, tar, exp, rule, method="dr", n_boot=40).value
    forms = [
        (tar.table, exp.table),
        (tar.action_probs, exp),
        (lambda obs, t: tar.table[t, obs], exp.table),
    ]
    for t_form, e_form in forms:
        assert ope.estimate(data, t_form, e_form, rule.decisions, method="dr", n_boot=40).value == base
    stationary = TabularPolicy.stationary(exp.table[0], T)
    a = ope.estimate(data, tar, exp.table[0], rule, method="pdwis", behavior_policy=exp.table[0], n_boot=40)
    b = ope.estimate(data, tar, stationary, rule, method="pdwis", behavior_policy=stationary, n_boot=40)
    assert a.value == b.value


def test_support_violations_name_the_cells_and_dr_reports_coverage():
    env, P, R, p0, tar, exp = frozenlake_problem()
    T, S, A = tar.table.shape
    greedy_expert = TabularPolicy(epsilon_soft(exp.table.argmax(-1), 0.0, A), "greedy expert")
    data = collect(env, greedy_expert, 50, seed=0)  # logs the greedy actions only
    rule = DeferralPolicy.never(T, S)
    with pytest.raises(ValueError, match=r"method 'wis': the evaluated policy puts mass on actions .* \(t=0, s=0, a="):
        ope.estimate(data, tar, greedy_expert, rule, method="wis", n_boot=40)
    with pytest.raises(ValueError, match="never takes"):
        ope.estimate(data, tar, greedy_expert, rule, method="is", behavior_policy="estimate", n_boot=40)
    res = ope.estimate(data, tar, greedy_expert, rule, method="dr", n_boot=40)
    assert 0 < res.coverage < 1 and res.coverage <= res.coverage_pooled <= 1
    # The greedy expert's own rule is fully covered by its own logs.
    full = ope.estimate(data, tar, greedy_expert, DeferralPolicy.always(T, S), method="fqe", n_boot=40)
    assert full.coverage == pytest.approx(1.0)


def test_coverage_is_the_covered_share_under_the_fitted_model(fl_small):
    """The covered share by hand: forward occupancy of the evaluated policy in the dense fitted model."""
    data, tar, exp = fl_small
    rule = rule_set(tar, exp)["disagree-permanent"]
    Ph, _ = loop_model(data)
    T, S, A, _ = Ph.shape
    counts = np.zeros((T, S, A))
    tr = data.transitions()
    np.add.at(counts, (tr["t"], tr["obs"], tr["action"]), 1.0)
    pi = loop_pi(rule, tar, exp)
    d = {}
    for ep in data:
        key = (int(ep.observations[0]), False)
        d[key] = d.get(key, 0.0) + 1 / len(data)
    covered = steps = 0.0
    for t in range(T):
        nd = {}
        for (s, h), mass in d.items():
            if s == S:
                continue
            p, h2 = pi(t, s, h)
            steps += mass
            covered += mass * float(p @ (counts[t, s] > 0))
            for a in range(A):
                for x in np.flatnonzero(Ph[t, s, a]):
                    nd[(x, h2)] = nd.get((x, h2), 0.0) + mass * p[a] * Ph[t, s, a, x]
        d = nd
    res = ope.estimate(data, tar, exp, rule, method="dr", n_boot=40)
    assert res.coverage == pytest.approx(covered / steps, rel=1e-9)


def test_bad_input(syn_small, fl_small):
    data, tar, exp = syn_small
    T, S, A = tar.table.shape
    rule = DeferralPolicy.never(T, S)
    with pytest.raises(ValueError, match="method must be one of"):
        ope.estimate(data, tar, exp, rule, method="magic")
    with pytest.raises(ValueError, match="the dataset's horizon is 15 but the target_policy's is 14"):
        ope.estimate(data, tar.table[:14], exp, rule)
    with pytest.raises(ValueError, match="the dataset's horizon is 15 but the deferral_policy's is 10"):
        ope.estimate(data, tar, exp, DeferralPolicy.never(10, S))
    with pytest.raises(ValueError, match="state count is 8 but the expert_policy's is 7"):
        ope.estimate(data, tar, exp.table[:, :7], rule)
    with pytest.raises(TypeError, match="target_policy must be a TabularPolicy"):
        ope.estimate(data, "target", exp, rule)
    with pytest.raises(TypeError, match="dataset must be an EpisodeDataset"):
        ope.estimate({"a": 1}, tar, exp, rule)
    with pytest.raises(ValueError, match="behavior_policy must be None, 'estimate' or a policy"):
        ope.estimate(data, tar, exp, rule, behavior_policy="guess")
    # Behaviour probabilities of 0 on logged actions: the data cannot come from it.
    mu = epsilon_soft(np.zeros((T, S), dtype=int), 0.0, A)
    with pytest.raises(ValueError, match=r"behavior policy probabilities are 0 on \d+ logged actions, e.g. episode"):
        ope.estimate(data, tar, exp, rule, behavior_policy=mu)
    with pytest.raises(ValueError, match="n_boot must be >= 40 for a 95% interval"):
        ope.estimate(data, tar, exp, rule, n_boot=39)
    with pytest.raises(ValueError, match="n_boot must be a positive integer"):
        ope.estimate(data, tar, exp, rule, n_boot=2.5)
    with pytest.raises(ValueError, match=r"level must lie in \(0, 1\)"):
        ope.estimate(data, tar, exp, rule, level=1.0)
    with pytest.raises(ValueError, match="seed must be a non-negative integer"):
        ope.estimate(data, tar, exp, rule, seed=-1)
    bad = DeferralPolicy(np.full((T, S), 0.3), np.zeros((T, S), dtype=bool), permanent=True)
    bad.decisions = np.full((T, S), 0.3)
    with pytest.raises(ValueError, match="permanent deferral rule must have 0/1 decisions"):
        ope.estimate(data, tar, exp, bad)
    with pytest.raises(ValueError, match=r"deferral decisions must lie in \[0, 1\]"):
        ope.estimate(data, tar, exp, np.full((T, S), np.nan))
    with pytest.raises(ValueError, match="deferral_policies must hold at least one rule"):
        ope.estimate_many(data, tar, exp, [])
    # A censored episode (ends early without terminating) is refused, naming it.
    fl, ftar, fexp = fl_small
    ep = next(e for e in fl if len(e) >= 4)
    cut = {k: getattr(ep, k)[:3] for k in ("actions", "rewards", "timesteps", "terminations")}
    cut["truncations"] = np.array([False, False, True])
    cut["observations"] = ep.observations[:4]
    short = EpisodeDataset.from_episodes([cut], observation_space=fl.observation_space,
                                         action_space=fl.action_space, horizon=fl.horizon)  # fmt: skip
    with pytest.raises(ValueError, match="episode 0 ends at step 3 < horizon 100 without terminating"):
        ope.estimate(short, ftar, fexp, DeferralPolicy.never(100, 16))
    # Continuous observations are refused.
    box = gym.spaces.Box(-1.0, 1.0, shape=(1,))
    cont = EpisodeDataset.from_episodes(
        [{"observations": np.zeros((2, 1)), "actions": [0], "rewards": [0.0], "timesteps": [0],
          "terminations": [True], "truncations": [False]}],
        observation_space=box, action_space=gym.spaces.Discrete(2), horizon=1,
    )  # fmt: skip
    with pytest.raises(ValueError, match="needs Discrete observations"):
        ope.estimate(cont, np.full((1, 1, 2), 0.5), np.full((1, 1, 2), 0.5), np.zeros((1, 1)))


def test_format_ope(syn_small):
    data, tar, exp = syn_small
    res = ope.estimate(data, tar, exp, DeferralPolicy.always(15, 8), method="dr", n_boot=40)
    line = ope.format_ope(res)
    assert (
        line.startswith("dr ") and "95%" in line and "40 resamples" in line and f"coverage {res.coverage:.3f}" in line
    )
    assert str(res) == line and "\n" not in line
    assert np.isfinite([res.value, res.low, res.high, res.se, res.ess]).all() and res.low <= res.high


# --- calibration against exact values -------------------------------------------------------
def coverage_study(problem, n_seeds, n_episodes, n_boot, methods=ope.METHODS, first_seed=0):
    """Per method: (hits, errors) of the intervals and estimates over the rule set x seeds.

    Dataset ``k`` is ``collect(env, expert, n_episodes, seed=1000 + k)``; its bootstrap seed is ``k``.
    """
    env, P, R, p0, tar, exp = problem
    rules = rule_set(tar, exp)
    exact = np.array([exact_value(P, R, tar, exp, rule, p0).value_mean for rule in rules.values()])
    out = {m: {"hits": [], "errors": []} for m in methods}
    for k in range(first_seed, first_seed + n_seeds):
        data = collect(env, exp, n_episodes, seed=1000 + k)
        for m in methods:
            try:
                res = ope.estimate_many(data, tar, exp, list(rules.values()), method=m, seed=k, n_boot=n_boot)
            except ValueError:  # all weights 0 (self-normalised IS undefined): a miss, recorded as such
                res = None
            if res is None:
                out[m]["hits"].append(np.zeros(len(rules), dtype=bool))
                out[m]["errors"].append(np.full(len(rules), np.nan))
                continue
            out[m]["hits"].append(np.array([r.low <= v <= r.high for r, v in zip(res, exact, strict=True)]))
            out[m]["errors"].append(np.array([r.value for r in res]) - exact)
    return {m: {k: np.array(v) for k, v in d.items()} for m, d in out.items()}, list(rules), exact


def summarize(study):
    """Per method: coverage over all intervals, RMSE over all estimates (NaN-free) and per rule."""
    res, names, _ = study
    rows = {}
    for m, d in res.items():
        rows[m] = {
            "coverage": float(d["hits"].mean()),
            "rmse": float(np.sqrt(np.nanmean(d["errors"] ** 2))),
            "n": int(d["hits"].size),
            "coverage_by_rule": dict(zip(names, d["hits"].mean(axis=0).round(3).tolist(), strict=True)),
            "rmse_by_rule": dict(
                zip(names, np.sqrt(np.nanmean(d["errors"] ** 2, axis=0)).round(4).tolist(), strict=True)
            ),
        }
    return rows


def _band(n):
    """The calibration band [0.90, 0.99], widened by two binomial s.e. at 0.95 for n intervals."""
    half = 2 * np.sqrt(0.95 * 0.05 / n)
    return 0.90 - half, 0.99 + half


def test_intervals_cover_exact_values_on_synthetic_small():
    """The default-run version: 6 datasets x 7 rules, 500 episodes, 200 resamples (band widened for n = 42)."""
    rows = summarize(coverage_study(synthetic_problem(), 6, 500, 200, methods=("wis", "pdwis", "dr")))
    lo, hi = _band(rows["dr"]["n"])
    for m in ("dr", "pdwis"):
        assert lo <= rows[m]["coverage"] <= hi, (m, rows[m])


@pytest.fixture(scope="module")
def declared_study():
    """The declared study (declare_G.md): 1000 expert episodes, 400 resamples, 7 rules x n_seeds datasets."""
    cache = {}

    def run(name):
        if name not in cache:
            problem, n_seeds = (synthetic_problem(), 60) if name == "synthetic" else (frozenlake_problem(), 20)
            methods = ("is", "wis", "pdwis", "dr", "wdr")
            cache[name] = summarize(coverage_study(problem, n_seeds, 1000, 400, methods=methods))
        return cache[name]

    return run


@pytest.mark.slow
@pytest.mark.parametrize("name", ["synthetic", "frozenlake"])
def test_dr_and_wdr_intervals_are_calibrated(declared_study, name):
    rows = declared_study(name)
    for m in ("dr", "wdr"):
        assert 0.90 <= rows[m]["coverage"] <= 0.99, (m, rows[m])
    assert rows["wdr"]["rmse"] <= rows["wis"]["rmse"], rows  # IS and WIS coverage are reported, not asserted


@pytest.mark.slow
def test_pdwis_calibrated_and_dr_beats_wis_on_synthetic(declared_study):
    rows = declared_study("synthetic")
    assert 0.90 <= rows["pdwis"]["coverage"] <= 0.99, rows["pdwis"]
    assert rows["dr"]["rmse"] <= rows["wis"]["rmse"], rows


@pytest.mark.slow
@pytest.mark.xfail(
    strict=True,
    reason="measured, not a defect (tests/test_ope_heavy_tails.py): at T = 100 the expert-logged weights have "
    "E_mu[W^2] = 4.9e75 (never), 5e44-5e51 (random rules), so the episodes carrying 96% of the never rule's value "
    "are rarer than 1 in 1000; PDWIS covers 0.586 (never 0.05, random 0.20-0.45, every miss below the value; "
    "normal / basic / bias-corrected intervals from the same replicates 0.564 / 0.486 / 0.579) and unbiased DR's "
    "errors are heavy-tailed: RMSE 0.276 > WIS 0.086 (one dataset's never error 3.05). The point estimators match "
    "a padded-array oracle and are unbiased where bias can be tested (T = 10); WDR passes",
)
def test_pdwis_calibrated_and_dr_beats_wis_on_frozenlake(declared_study):
    rows = declared_study("frozenlake")
    assert 0.90 <= rows["pdwis"]["coverage"] <= 0.99, rows["pdwis"]
    assert rows["dr"]["rmse"] <= rows["wis"]["rmse"], rows
