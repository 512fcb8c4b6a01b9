"""Baseline agents: independent oracles, validation, determinism and recorded parameters."""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pytest
from gymnasium import spaces
from scipy.optimize import minimize, minimize_scalar

from agents import AugmentedMDP, EpisodeDataset, MadrasDefer, MozannarDefer, exact_value
from agents.baselines import plan_augmented
from agents.baselines._common import feature_matrix, myopic_rewards
from agents.baselines.augmented_mdp import behavior_policy
from agents.baselines.madras import fit_rejector, rejector_objective
from agents.baselines.mozannar import ce_alpha_objective, ce_alpha_weights, fit_softmax
from agents.deferral import DeferralPolicy
from agents.sltd import TabularPosterior
from sltd_envs.core.policies import TabularPolicy


@pytest.fixture(scope="module")
def synth(synthetic_batch):
    return synthetic_batch


def _random_model(rng, T=3, S=3, A=2):
    P = rng.dirichlet(np.ones(S), size=(T, S, A))
    R = rng.normal(size=(T, S, A))
    tar = rng.dirichlet(np.ones(A), size=(T, S))
    exp = rng.dirichlet(np.ones(A), size=(T, S))
    return P, R, tar, exp


def _enumerate_paths(P, R, tar, exp, g, cost, s0=0, permanent=True):
    """Deferral rule g, path by path: (value, cost-penalized value, expected expert steps).

    ``permanent``: the first deferral hands over for good (the cost is paid once); otherwise
    every step draws its own deferral from g (control returns to the target).
    """
    T, S, A = R.shape
    value = penalized = expert_steps = 0.0
    # A path is (s_0, a_0, s_1, a_1, ...); the mode is derived along it, never tabulated.
    stack = [(0, s0, False, 1.0, 0.0, 0.0, 0)]
    while stack:
        t, s, handed, prob, ret, paid, n_exp = stack.pop()
        if t == T:
            value += prob * ret
            penalized += prob * (ret - paid)
            expert_steps += prob * n_exp
            continue
        for hand_now, p_hand in ((True, g[t, s]), (False, 1 - g[t, s])) if not handed else ((True, 1.0),):
            if p_hand == 0:
                continue
            mode = handed or hand_now
            pi = exp[t, s] if mode else tar[t, s]
            extra = cost if (hand_now and not handed) else 0.0
            for a in range(A):
                for s2 in range(S):
                    p = prob * p_hand * pi[a] * P[t, s, a, s2]
                    if p > 0:
                        handed_next = mode and permanent
                        stack.append((t + 1, s2, handed_next, p, ret + R[t, s, a], paid + extra, n_exp + mode))
    return value, penalized, expert_steps / T


# --- permanent hand-over: exact_value against path enumeration ---------------------------
@pytest.mark.parametrize("stochastic", [False, True])
def test_exact_value_of_permanent_and_per_step_rules_matches_path_enumeration(stochastic):
    rng = np.random.default_rng(11)
    P, R, tar, exp = _random_model(rng)
    gaps = []
    for _ in range(5):
        g = rng.random((3, 3)) if stochastic else (rng.random((3, 3)) < 0.4).astype(float)
        for permanent in (True, False):
            value, _, freq = _enumerate_paths(P, R, tar, exp, g, 0.0, permanent=permanent)
            ex = exact_value(P, R, tar, exp, g, permanent=permanent)
            assert ex.value_mean == pytest.approx(value, abs=1e-10), permanent
            assert ex.defer_frequency == pytest.approx(freq, abs=1e-10), permanent
        # A bare array is a per-step rule by default; a DeferralPolicy's flag selects the mode.
        per_step = _enumerate_paths(P, R, tar, exp, g, 0.0, permanent=False)[0]
        assert exact_value(P, R, tar, exp, g).value_mean == pytest.approx(per_step, abs=1e-10)
        flagged = DeferralPolicy(g, g > 0.5, permanent=True) if not stochastic else None
        if flagged is not None:
            assert exact_value(P, R, tar, exp, flagged).value_mean == pytest.approx(
                _enumerate_paths(P, R, tar, exp, g, 0.0)[0], abs=1e-10
            )
        gaps.append(abs(_enumerate_paths(P, R, tar, exp, g, 0.0)[0] - per_step))
    assert max(gaps) > 0.05  # the two modes are different policies on these models


# --- Augmented-MDP: the DP against brute force over every permanent rule -------------------
@pytest.mark.parametrize("cost", [0.0, 0.3, 2.0])
def test_augmented_dp_is_the_best_permanent_rule(cost):
    rng = np.random.default_rng(5)
    P, R, tar, exp = _random_model(rng, T=3, S=3)
    res = plan_augmented(P, R, tar, exp, [cost])
    best = max(
        _enumerate_paths(P, R, tar, exp, np.array(bits, dtype=float).reshape(3, 3), cost)[1]
        for bits in itertools.product((0, 1), repeat=9)
    )
    dp_rule = res["decisions"][0].astype(float)
    assert _enumerate_paths(P, R, tar, exp, dp_rule, cost)[1] == pytest.approx(best, abs=1e-10)
    assert res["value"][0, 0, 0] == pytest.approx(best, abs=1e-10)


def test_augmented_terminal_state_counts_as_zero():
    """A padded next-state column (the posterior's terminal state) is an absorbing zero-value state."""
    rng = np.random.default_rng(2)
    P, R, tar, exp = _random_model(rng, T=4, S=3)
    P = 0.8 * P
    P_pad = np.concatenate([P, np.full((*P.shape[:3], 1), 0.2)], axis=-1)
    # The same model with the terminal state made explicit: 0 reward, absorbing.
    S1 = 4
    P_full = np.zeros((4, S1, 2, S1))
    P_full[:, :3] = P_pad
    P_full[:, 3, :, 3] = 1.0
    R_full = np.concatenate([R, np.zeros((4, 1, 2))], axis=1)
    pad_pol = np.full((4, 1, 2), 0.5)
    a = plan_augmented(P_pad, R, tar, exp, [0.1])
    b = plan_augmented(P_full, R_full, np.concatenate([tar, pad_pol], 1), np.concatenate([exp, pad_pol], 1), [0.1])
    np.testing.assert_allclose(a["value"][0], b["value"][0][:, :3], atol=1e-12)
    np.testing.assert_array_equal(a["decisions"][0], b["decisions"][0][:, :3])


def test_augmented_mdp_plans_on_the_posterior_mean(synth):
    _, tar, exp, data = synth
    agent = AugmentedMDP(cost=0.05, expert_model="known")
    g = agent.fit(data, tar, exp)
    post = TabularPosterior.from_dataset(data, reward_inputs="state")  # Synthetic's declaration
    P = np.stack([post.mean_transitions(t) for t in range(15)])
    R = np.stack([post.mean_rewards(t) for t in range(15)])
    res = plan_augmented(P, R, tar.table, exp.table, [0.05])
    np.testing.assert_array_equal(g.decisions, res["decisions"][0])
    assert g.permanent and g.method == "Augmented-MDP (expert known)"
    assert g.params["cost"] == 0.05
    np.testing.assert_allclose(g.arrays["defer_value"], res["defer_value"] - 0.05)
    # Optimal stopping: the hand-over region shrinks as the cost grows (V_{t+1} falls by
    # at most the cost increase, so "V^0 - c > C" at a larger c implies it at a smaller c).
    grid = agent.fit_grid(data, tar, exp, [0.0, 1.0, 100.0])
    assert grid[100.0].decisions.sum() == 0
    assert not (grid[1.0].decisions & ~grid[0.0].decisions).any()
    assert grid[1.0].decisions.any()


def test_augmented_mdp_behavior_expert_model(synth):
    _, tar, exp, data = synth
    g_beh = AugmentedMDP(cost=0.0, expert_model="behavior").fit(data, tar, exp)
    assert g_beh.params["expert_model"] == "behavior"
    # The data were logged by the expert: its action frequencies at (t=0, s=0) estimate its
    # table within 4 binomial s.e. of the visits there (every episode starts in state 0).
    tr = data.transitions()
    n = int(np.sum((tr["t"] == 0) & (tr["obs"] == 0)))
    p = exp.table[0, 0]
    assert n == data.n_episodes
    np.testing.assert_array_less(np.abs(behavior_policy(data)[0, 0] - p), 4 * np.sqrt(p * (1 - p) / n))

    # And the two estimates of V^0 at the start agree within 3 bootstrap s.e. of their
    # difference (the behaviour estimate's error at every visited cell feeds into it).
    def gap(d):
        beh = AugmentedMDP(cost=0.0, expert_model="behavior").fit(d, tar, exp).arrays["defer_value"][0, 0]
        return beh - AugmentedMDP(cost=0.0, expert_model="known").fit(d, tar, exp).arrays["defer_value"][0, 0]

    rng = np.random.default_rng(0)
    se = np.std([gap(data.bootstrap(rng)) for _ in range(20)], ddof=1)
    assert 0 < se < 0.5  # the bound is informative: V^0 is about 2.5 here
    assert abs(gap(data)) < 3 * se


# --- Mozannar et al.: L_CE^alpha -------------------------------------------------------------
def test_ce_alpha_weights_reduce_to_mozannar_for_zero_one_costs():
    rng = np.random.default_rng(3)
    K, n = 4, 200
    y = rng.integers(K, size=n)
    m = np.where(rng.random(n) < 0.5, y, rng.integers(K, size=n))
    costs = np.ones((n, K))
    costs[np.arange(n), y] = 0.0
    for alpha in (0.0, 0.5, 1.0, 3.0):
        w = ce_alpha_weights(costs, m, 0.0, alpha)
        right = m == y
        expected = np.zeros((n, K + 1))
        expected[np.arange(n), y] = np.where(right, alpha, 1.0)  # alpha·1[m=y] + 1[m≠y]
        expected[:, K] = right  # 1[m=y]
        np.testing.assert_allclose(w, expected)


def _plain_ce_alpha(W, phi, cells, costs, m, cost, alpha, l2):
    """L_CE^alpha summed sample by sample, as the paper states it (the loop oracle)."""
    total = 0.0
    for i, cell in enumerate(cells):
        z = phi[cell] @ W
        log_p = z - np.log(np.sum(np.exp(z)))
        c_full = np.append(costs[i], costs[i, m[i]] + cost)
        right = costs[i, m[i]] <= costs[i].min()
        for k in range(len(c_full)):
            weight = c_full.max() - c_full[k]
            if k < len(costs[i]) and right:
                weight *= alpha
            total -= weight * log_p[k]
    return (total + l2 * np.sum(W * W)) / len(cells)


@pytest.fixture
def tiny_problem():
    rng = np.random.default_rng(7)
    T, S, A, n = 2, 3, 2, 60
    phi = feature_matrix(T, S, "additive")
    cells = rng.integers(T * S, size=n)
    costs = rng.normal(size=(n, A)).round(1)
    m = rng.integers(A, size=n)
    return rng, T, S, A, phi, cells, costs, m


def test_ce_alpha_objective_matches_the_plain_loop_and_finite_differences(tiny_problem):
    rng, T, S, A, phi, cells, costs, m = tiny_problem
    cost, alpha, l2 = 0.2, 0.5, 0.1
    w = ce_alpha_weights(costs, m, cost, alpha)
    cell_w = np.zeros((T * S, A + 1))
    np.add.at(cell_w, cells, w)
    x = rng.normal(size=phi.shape[1] * (A + 1))
    value, grad = ce_alpha_objective(x, phi, cell_w, l2, len(cells))
    assert value == pytest.approx(_plain_ce_alpha(x.reshape(-1, A + 1), phi, cells, costs, m, cost, alpha, l2))
    eps = 1e-6
    fd = np.array(
        [
            (
                ce_alpha_objective(x + eps * e, phi, cell_w, l2, len(cells))[0]
                - ce_alpha_objective(x - eps * e, phi, cell_w, l2, len(cells))[0]
            )
            / (2 * eps)
            for e in np.eye(len(x))
        ]
    )
    np.testing.assert_allclose(grad, fd, rtol=1e-6, atol=1e-8)


def test_ce_alpha_minimizer_matches_direct_solves(tiny_problem):
    _, T, S, A, phi, cells, costs, m = tiny_problem
    w = ce_alpha_weights(costs, m, 0.1, 0.5)
    cell_w = np.zeros((T * S, A + 1))
    np.add.at(cell_w, cells, w)
    # One-hot features, vanishing L2: the weighted cross-entropy's minimizer is p = w / sum(w).
    z = fit_softmax(np.eye(T * S), cell_w, 1e-9, len(cells))
    p = np.exp(z - z.max(axis=1, keepdims=True))
    p /= p.sum(axis=1, keepdims=True)
    has = cell_w.sum(axis=1) > 0
    np.testing.assert_allclose(p[has], (cell_w / cell_w.sum(axis=1, keepdims=True))[has], atol=1e-4)
    # Shared (additive) features: L-BFGS against BFGS on the loop objective with numerical gradients.
    l2 = 0.5
    z = fit_softmax(phi, cell_w, l2, len(cells))
    direct = minimize(
        lambda x: _plain_ce_alpha(x.reshape(-1, A + 1), phi, cells, costs, m, 0.1, 0.5, l2),
        np.zeros(phi.shape[1] * (A + 1)),
        method="BFGS",
        options={"gtol": 1e-9},
    )
    np.testing.assert_allclose(z, phi @ direct.x.reshape(-1, A + 1), atol=1e-3)


@pytest.mark.parametrize("l2", [1e-3, 0.5])
def test_per_cell_newton_matches_lbfgs_on_onehot_features(tiny_problem, l2):
    # The one-hot objective separates per cell; the vectorized Newton solver must land
    # on the joint L-BFGS minimizer (and be at a stationary point of the joint objective).
    rng, T, S, A, _, cells, costs, m = tiny_problem
    phi = np.eye(T * S)
    w = ce_alpha_weights(costs * 40.0, m, 0.1, 2.0)  # large weights: the rounding-limited regime
    cell_w = np.zeros((T * S, A + 1))
    np.add.at(cell_w, cells, w)
    cell_w[0] = 0.0  # a cell without data stays at 0
    newton = fit_softmax(phi, cell_w, l2, len(cells), method="newton")
    lbfgs = fit_softmax(phi, cell_w, l2, len(cells), method="lbfgs")
    np.testing.assert_allclose(newton, lbfgs, atol=1e-5)
    assert np.all(newton[0] == 0.0)
    _, grad = ce_alpha_objective(newton.ravel(), phi, cell_w, l2, len(cells))
    assert np.abs(grad).max() < 1e-9
    np.testing.assert_array_equal(fit_softmax(phi, cell_w, l2, len(cells)), newton)  # "auto" picks Newton
    with pytest.raises(ValueError, match="method must be"):
        fit_softmax(phi, cell_w, l2, len(cells), method="sgd")
    with pytest.raises(ValueError, match="one-hot features"):
        fit_softmax(feature_matrix(T, S, "additive"), cell_w, l2, len(cells), method="newton")


def _with_action_rewards(data: EpisodeDataset, bonus: dict[tuple[int, int, int], float]) -> EpisodeDataset:
    """A copy of ``data`` whose logged rewards get ``bonus[(t, s, a)]`` (an action effect)."""
    tr = data.transitions()
    r = data.rewards.copy()
    for (t, s, a), b in bonus.items():
        r[(tr["t"] == t) & (tr["obs"] == s) & (tr["action"] == a)] += b
    return dataclasses.replace(data, rewards=r)


#: 0.1.0's literal immediate-reward variants (the defaults now learn from the expert's actions).
MOZ_0_1_0 = {"label": "immediate_reward", "act": "target", "unidentified": "pooled"}
MAD_0_1_0 = {"label": "immediate_reward", "unidentified": "pooled"}


def test_mozannar_defers_where_the_expert_is_myopically_right(synth):
    _, tar, exp, data = synth
    # Action 1 pays +3 in state 5 at every step: the expert (mostly a0 there) is wrong,
    # while in state 0 action 0 pays +3: the expert (mostly a0) is right.
    bonus = {(t, 5, 1): 3.0 for t in range(15)} | {(t, 0, 0): 3.0 for t in range(15)}
    toy = _with_action_rewards(data, bonus)
    g = MozannarDefer(cost=0.0, alpha=0.0, **MOZ_0_1_0).fit(toy, tar, exp)
    assert g.decisions[0, 0]  # expert right: alpha = 0 leaves only the deferral term
    assert not g.decisions[:, 5].any()  # expert wrong: the recommender wins
    # A cost above the action effect removes the deferral.
    assert not MozannarDefer(cost=5.0, alpha=0.0, **MOZ_0_1_0).fit(toy, tar, exp).decisions.any()
    # alpha = 1 is the consistent case. On one-hot features the softmax's argmax per cell is
    # that of the cell's summed L_CE^1 weights, computed here from the loss itself: with
    # myopic costs c(a) = -r_hat(t, s, a) and c = 0, the weight of ⊥ is max c - c(m) per
    # logged step (m the expert's action), that of action a is max c - c(a). At c = 0 ⊥
    # cannot win strictly where every logged action is the cell's best one, and loses
    # wherever the expert sometimes took a worse one.
    g1 = MozannarDefer(cost=0.0, alpha=1.0, **MOZ_0_1_0).fit(toy, tar, exp)
    r_hat = myopic_rewards(toy)
    tr = toy.transitions()
    c_i = -r_hat[tr["t"], tr["obs"]]  # (N, A)
    c_full = np.column_stack([c_i, c_i[np.arange(len(c_i)), tr["action"]]])
    w = np.zeros((15, 8, 3))
    np.add.at(w, (tr["t"], tr["obs"]), c_full.max(axis=1, keepdims=True) - c_full)
    strict = w[..., 2] > w[..., :2].max(axis=-1) + 1e-9
    assert not strict.any()
    np.testing.assert_array_equal(g1.decisions, strict)
    worse = w[..., 2] < w[..., :2].max(axis=-1) - 1e-9  # cells where the expert sometimes erred
    assert worse[:3, 0].all()  # state 0 early: the expert sometimes took a1, so ⊥ loses there


# --- Madras et al.: the rejector -----------------------------------------------------------
def test_rejector_objective_matches_the_loop_and_finite_differences(tiny_problem):
    rng, T, S, A, phi, cells, costs, m = tiny_problem
    loss_tar = rng.normal(size=len(cells))
    loss_exp = rng.normal(size=len(cells))
    cost, l2 = 0.3, 0.2
    gain = np.bincount(cells, weights=loss_exp + cost - loss_tar, minlength=T * S)
    x = rng.normal(size=phi.shape[1])
    value, grad = rejector_objective(x, phi, gain, float(loss_tar.sum()), l2, len(cells))
    r = 1 / (1 + np.exp(-(phi @ x)))
    plain = sum((1 - r[c]) * lt + r[c] * (le + cost) for c, lt, le in zip(cells, loss_tar, loss_exp, strict=True))
    assert value == pytest.approx((plain + l2 * x @ x) / len(cells))
    eps = 1e-6
    fd = np.array(
        [
            (
                rejector_objective(x + eps * e, phi, gain, 0.0, l2, len(cells))[0]
                - rejector_objective(x - eps * e, phi, gain, 0.0, l2, len(cells))[0]
            )
            / (2 * eps)
            for e in np.eye(len(x))
        ]
    )
    np.testing.assert_allclose(grad, fd, rtol=1e-6, atol=1e-8)


def test_rejector_minimizer_matches_per_cell_solves(tiny_problem):
    rng, T, S, _, _, cells, _, _ = tiny_problem
    gain = np.bincount(cells, weights=rng.normal(size=len(cells)), minlength=T * S)
    l2, n = 0.5, len(cells)
    z = fit_rejector(np.eye(T * S), gain, 0.0, l2, n)
    for c in range(T * S):
        # One-hot features separate the problem: minimize sigmoid(theta) * gain + l2 theta^2 per cell.
        direct = minimize_scalar(
            lambda th, g=gain[c]: g / (1 + np.exp(-th)) + l2 * th * th,
            bounds=(-50, 50),
            method="bounded",
            options={"xatol": 1e-10},
        )
        assert z[c] == pytest.approx(direct.x, abs=1e-4)
        assert (z[c] > 0) == (gain[c] < 0)


def test_madras_defers_where_the_expert_is_myopically_better(synth):
    _, tar, exp, data = synth
    # In state 5 the target takes a0 (its table says so); a0 there now costs 2 in reward.
    toy = _with_action_rewards(data, {(t, 5, 0): -2.0 for t in range(15)})
    r_hat = myopic_rewards(toy)
    g = MadrasDefer(cost=0.01, **MAD_0_1_0).fit(toy, tar, exp)
    visited = np.bincount(toy.transitions()["t"] * 8 + toy.transitions()["obs"], minlength=120).reshape(15, 8) > 0
    loss_tar = -np.einsum("tsa,tsa->ts", tar.table, r_hat)
    loss_exp = -np.einsum("tsa,tsa->ts", np.where(visited[..., None], behavior_policy(toy), 0), r_hat)
    expected = visited & (loss_exp + 0.01 < loss_tar - 1e-9)
    np.testing.assert_array_equal(g.decisions, expected)
    assert g.decisions[:, 5].any()
    assert not MadrasDefer(cost=10.0, **MAD_0_1_0).fit(toy, tar, exp).decisions.any()


def test_myopic_rewards_ignore_prior_pulls(synth):
    _, _, _, data = synth
    r_hat = myopic_rewards(data)
    # Synthetic rewards depend on the state only: every visited cell is exactly r(s).
    visited = np.zeros((15, 8), bool)
    tr = data.transitions()
    visited[tr["t"], tr["obs"]] = True
    r_s = np.where(np.arange(8) == 6, -5.0, 1.0)
    np.testing.assert_array_equal(r_hat[visited], np.broadcast_to(r_s[None, :, None], (15, 8, 2))[visited])


# --- common contract ---------------------------------------------------------------------
AGENTS = {
    "Augmented-MDP": lambda: AugmentedMDP(cost=0.1),
    "Mozannar": lambda: MozannarDefer(cost=0.1, alpha=0.5),
    "Madras": lambda: MadrasDefer(cost=0.1),
}


@pytest.mark.parametrize("name", list(AGENTS))
def test_deterministic_and_records_its_parameters(synth, name, tmp_path):
    _, tar, exp, data = synth
    a, b = AGENTS[name]().fit(data, tar, exp), AGENTS[name]().fit(data, tar, exp)
    assert a == b
    for k in a.arrays:
        np.testing.assert_array_equal(a.arrays[k], b.arrays[k])
    assert a.method == name == AGENTS[name]().name
    assert a.params["cost"] == 0.1
    if name == "Mozannar":
        assert a.params["alpha"] == 0.5
    assert a.probabilities.shape == (15, 8) and a.decisions.dtype == bool
    loaded = DeferralPolicy.load(a.save(tmp_path / "g"))
    assert loaded == a and loaded.permanent == (name == "Augmented-MDP")


@pytest.mark.parametrize(
    ("make", "err", "match"),
    [
        (lambda: AugmentedMDP(cost=-1.0), ValueError, "cost must be >= 0"),
        (lambda: AugmentedMDP(cost="0.1"), TypeError, "cost must be a real number"),
        (lambda: AugmentedMDP(cost=float("nan")), ValueError, "cost must be finite"),
        (lambda: AugmentedMDP(prior=0.0), ValueError, "prior must be > 0"),
        (
            lambda: AugmentedMDP(expert_model="oracle"),
            ValueError,
            r"expert_model must be one of \('none', 'known', 'behavior', 'policy'\), got 'oracle'",
        ),
        (lambda: MozannarDefer(alpha=-0.5), ValueError, "alpha must be >= 0"),
        (lambda: MozannarDefer(alpha=True), TypeError, "alpha must be a real number"),
        (lambda: MozannarDefer(features="poly"), ValueError, "features must be one of"),
        (lambda: MozannarDefer(l2=0.0), ValueError, "l2 must be > 0"),
        (lambda: MadrasDefer(cost=-0.1), ValueError, "cost must be >= 0"),
        (lambda: MadrasDefer(features="poly"), ValueError, "features must be one of"),
        (lambda: MadrasDefer(l2=-1.0), ValueError, "l2 must be > 0"),
    ],
)
def test_bad_constructor_arguments(make, err, match):
    with pytest.raises(err, match=match):
        make()


@pytest.mark.parametrize("name", list(AGENTS))
def test_bad_fit_arguments(synth, name):
    _, tar, exp, data = synth
    agent = AGENTS[name]()
    with pytest.raises(TypeError, match="dataset must be an EpisodeDataset"):
        agent.fit({"obs": []}, tar, exp)
    with pytest.raises(TypeError, match="target_policy must be a tabular policy"):
        agent.fit(data, object(), exp)
    short = TabularPolicy(np.full((3, 8, 2), 0.5))
    with pytest.raises(ValueError, match="differ in shape"):
        agent.fit(data, short, exp)
    with pytest.raises(ValueError, match="horizon is 15 but the policies' is 3"):
        agent.fit(data, short, short)
    box = dataclasses.replace(
        data, observations=data.observations.astype(float)[:, None], observation_space=spaces.Box(0, 7, (1,))
    )
    with pytest.raises(ValueError, match="needs Discrete observations"):
        agent.fit(box, tar, exp)
    grid_args = ([0.1], [0.5]) if name == "Mozannar" else ([0.1],)
    with pytest.raises(ValueError, match="costs must be >= 0"):
        agent.fit_grid(data, tar, exp, [-1.0], *grid_args[1:])
    assert len(agent.fit_grid(data, tar, exp, *grid_args)) == 1


def test_permanent_policy_file_versions(tmp_path):
    from sltd_envs.core.io import save_npz

    g = DeferralPolicy(np.eye(3)[:2], permanent=True)
    assert DeferralPolicy.load(g.save(tmp_path / "p")).permanent
    # A version-1 file (before the flag existed) loads as a per-step rule.
    v1 = save_npz(
        tmp_path / "v1",
        {"probabilities": g.probabilities, "decisions": g.decisions},
        {"threshold": 0.5, "method": "custom", "params": {}},
        kind="sltd.DeferralPolicy",
        version=1,
    )
    old = DeferralPolicy.load(v1)
    assert not old.permanent
    np.testing.assert_array_equal(old.decisions, g.decisions)
    v9 = save_npz(
        tmp_path / "v9",
        {"probabilities": g.probabilities, "decisions": g.decisions},
        {},
        kind="sltd.DeferralPolicy",
        version=9,
    )
    with pytest.raises(ValueError, match="format version 9"):
        DeferralPolicy.load(v9)
    bad = save_npz(
        tmp_path / "bad",
        {"probabilities": g.probabilities, "decisions": g.decisions},
        {"permanent": "yes"},
        kind="sltd.DeferralPolicy",
        version=2,
    )
    with pytest.raises(ValueError, match="permanent must be true or false"):
        DeferralPolicy.load(bad)
    with pytest.raises(TypeError, match="permanent must be a bool"):
        DeferralPolicy(np.zeros((2, 2)), permanent=1)
    assert "permanent" in repr(g) and DeferralPolicy(np.eye(3)[:2]) != g
