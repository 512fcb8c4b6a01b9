"""The supervised baselines' labels: step labels, per-cell optima, unidentified cells, signal on each env.

The oracles are plain loops over the logged episodes that state each definition of
agents.baselines.madras / mozannar once more, cell by cell: the closed-form per-cell
optimum of the one-hot models (Madras: defer iff the mean loss gap exceeds c; Mozannar:
defer iff the summed ⊥ weight beats every action's, recommend the best-weighted action).
"""

from __future__ import annotations

import dataclasses
import math
from collections import defaultdict

import gymnasium as gym
import numpy as np
import pytest

import sltd_envs  # noqa: F401
from agents import ExpertClone, MadrasDefer, MozannarDefer, collect
from agents.baselines._common import LOG_LOSS_DELTA, MYOPIC_LABELS, step_labels
from agents.baselines.mozannar import expert_action_weights
from agents.experiments.registry import ALPHAS, COSTS

GRID = (0.0, 0.1, 0.5, 1.0, 2.0, 5.0)


def _steps(data):
    """(episode, j, t, s, a, r) of every logged step, in the dataset's order."""
    out = []
    for e, ep in enumerate(data):
        for j in range(len(ep)):
            out.append((e, j, int(ep.timesteps[j]), int(ep.observations[j]), int(ep.actions[j]), float(ep.rewards[j])))
    return out


def oracle_labels(data, label, reward_inputs):
    """Each step's label by the docstring's words, episode by episode."""
    out = []
    for ep in data:
        r = [float(x) for x in ep.rewards]
        for j in range(len(r)):
            if label == "immediate_reward" or (label == "next_reward" and reward_inputs != "state"):
                out.append(r[j])
            elif label == "next_reward":
                out.append(r[j + 1] if j + 1 < len(r) else 0.0)
            else:
                out.append(sum(r[j:]))
    return np.array(out)


def with_bonus(data, bonus, reward_inputs=None):
    """A copy of ``data`` whose rewards get ``bonus[(t, s, a)]``, declaring ``reward_inputs`` (None: no declaration)."""
    tr = data.transitions()
    r = data.rewards.copy()
    for (t, s, a), b in bonus.items():
        r[(tr["t"] == t) & (tr["obs"] == s) & (tr["action"] == a)] += b
    meta = {k: v for k, v in data.metadata.items() if k != "reward_inputs"}  # collect records the env's
    if reward_inputs is not None:
        meta["reward_inputs"] = reward_inputs
    return dataclasses.replace(data, rewards=r, metadata=meta)


@pytest.fixture(scope="module")
def synth(synthetic_batch):
    env, tar, exp, data = synthetic_batch
    # An action effect on top of r(s): the second action pays +2 in state 5 and 0 in state 1.
    bonus = {(t, 5, 1): 2.0 for t in range(15)} | {(t, 1, 0): -1.5 for t in range(15)}
    return tar.table, exp.table, data, with_bonus(data, bonus, reward_inputs="state")


@pytest.mark.parametrize("label", ["immediate_reward", "next_reward", "return_to_go"])
@pytest.mark.parametrize("reward_inputs", [None, "state", "state_action"])
def test_step_labels_match_the_definition(synth, label, reward_inputs):
    _, _, data, _ = synth
    d = with_bonus(data, {}, reward_inputs)
    np.testing.assert_allclose(step_labels(d, label), oracle_labels(d, label, reward_inputs), rtol=1e-12, atol=1e-12)


def test_step_labels_refuse_bad_input(synth):
    _, _, data, _ = synth
    with pytest.raises(ValueError, match="label must be one of"):
        step_labels(data, "expert_action")
    with pytest.raises(ValueError, match=r"metadata\['reward_inputs'\] must be"):
        step_labels(with_bonus(data, {}, "action"), "next_reward")
    assert "return_to_go" not in MYOPIC_LABELS


def oracle_madras_signal(data, tar, exp, label):
    """Per cell: (mean loss gap D, identified) from the module docstring's definitions, by loops."""
    T, S, A = tar.shape
    steps = _steps(data)
    y = (
        oracle_labels(data, label, data.metadata.get("reward_inputs", "state_action"))
        if label != "expert_action"
        else None
    )
    by_cell = defaultdict(list)
    for i, (_, _, t, s, a, _) in enumerate(steps):
        by_cell[t, s].append((a, None if y is None else y[i]))
    D = np.zeros((T, S))
    ident = np.zeros((T, S), dtype=bool)
    for (t, s), rows in by_cell.items():
        if label == "expert_action":
            gaps = [
                math.log(max(exp[t, s, a], LOG_LOSS_DELTA)) - math.log(max(tar[t, s, a], LOG_LOSS_DELTA))
                for a, _ in rows
            ]
            ident[t, s] = True
            D[t, s] = sum(gaps) / len(gaps)
            continue
        logged = {a for a, _ in rows}
        if int(np.argmax(tar[t, s])) not in logged:
            continue  # unidentified: no weight
        ident[t, s] = True
        mean = {a: np.mean([v for b, v in rows if b == a]) for a in logged}
        y_tar = sum(tar[t, s, a] * mean[a] for a in logged) / sum(tar[t, s, a] for a in logged)
        D[t, s] = np.mean([v for _, v in rows]) - y_tar
    return D, ident


@pytest.mark.parametrize("label", ["expert_action", "next_reward", "return_to_go", "immediate_reward"])
def test_madras_one_hot_fit_is_the_per_cell_optimum(synth, label):
    tar, exp, data, bonus = synth
    d = data if label in ("expert_action", "return_to_go") else bonus
    D, ident = oracle_madras_signal(d, tar, exp, label)
    fits = MadrasDefer(label=label).fit_grid(d, tar, exp, cost=GRID)
    some = False
    for (c,), g in fits.items():
        np.testing.assert_allclose(g.arrays["signal"], D, rtol=1e-10, atol=1e-10)
        np.testing.assert_array_equal(g.arrays["identified"] > 0, ident)
        clear = np.abs(D - c) > 1e-9  # exact ties (the rejector's G = 0) do not defer
        want = ident & (D > c)
        np.testing.assert_array_equal(g.decisions[clear], want[clear])
        assert not g.decisions[~ident].any()  # unidentified: the one-hot prior (z = 0) does not defer
        np.testing.assert_array_equal(g.arrays["logit"][~ident], 0.0)
        some |= bool(g.decisions.any())
    assert some, label  # the label carries a signal here


def oracle_mozannar(data, tar, exp, label, cost, alpha):
    """Per cell: summed weights W (A + 1) and whether the cell carried weight, from the definitions, by loops."""
    T, S, A = tar.shape
    steps = _steps(data)
    W = np.zeros((T, S, A + 1))
    trained = np.zeros((T, S), dtype=bool)
    if label == "expert_action":
        for _, _, t, s, y, _ in steps:
            pi = exp[t, s, y]
            c = [0.0 if a == y else 1.0 for a in range(A)] + [1.0 - pi + cost]
            top = max(c)
            for k in range(A + 1):
                W[t, s, k] += (top - c[k]) * ((alpha * pi + 1.0 - pi) if k < A else 1.0)
            trained[t, s] = True
        return W, trained
    y = oracle_labels(data, label, data.metadata.get("reward_inputs", "state_action"))
    cells = defaultdict(list)
    for i, (_, _, t, s, a, _) in enumerate(steps):
        cells[t, s].append((a, y[i]))
    for (t, s), rows in cells.items():
        logged = sorted({a for a, _ in rows})
        if int(np.argmax(tar[t, s])) not in logged:
            continue
        trained[t, s] = True
        cost_of = {a: -np.mean([v for b, v in rows if b == a]) for a in logged}
        for a_i, _ in rows:
            c = {a: cost_of[a] for a in logged}
            c["defer"] = cost_of[a_i] + cost
            top = max(c.values())
            right = cost_of[a_i] <= min(cost_of.values()) + 1e-12 * max(1.0, max(abs(v) for v in cost_of.values()))
            for a in logged:
                W[t, s, a] += (top - c[a]) * (alpha if right else 1.0)
            W[t, s, A] += top - c["defer"]
    return W, trained


@pytest.mark.parametrize("label", ["expert_action", "next_reward", "return_to_go"])
def test_mozannar_one_hot_fit_is_the_per_cell_optimum(synth, label):
    tar, exp, data, bonus = synth
    d = data if label in ("expert_action", "return_to_go") else bonus
    alphas = (0.0, 0.5, 1.0)
    fits = MozannarDefer(label=label).fit_grid(d, tar, exp, cost=(0.0, 0.1, 0.5), alpha=alphas)
    deferred_somewhere = False
    for (c, alpha), g in fits.items():
        W, trained = oracle_mozannar(d, tar, exp, label, c, alpha)
        act_w = W[..., :-1]
        best = act_w.max(axis=-1)
        scale = np.maximum(1.0, W.max(axis=-1))
        clear = np.abs(W[..., -1] - best) > 1e-7 * scale
        want = trained & (W[..., -1] > best)
        np.testing.assert_array_equal(g.decisions[clear], want[clear], err_msg=str((c, alpha)))
        assert not g.decisions[~trained].any()
        # The recommender: the best-weighted action where the cell was trained (a unique
        # best), the target's own row elsewhere.
        second = np.sort(act_w, axis=-1)[..., -2]
        unique = trained & (best - second > 1e-7 * scale)
        rec = g.acting_policy.table
        np.testing.assert_array_equal(rec.argmax(-1)[unique], act_w.argmax(-1)[unique])
        np.testing.assert_array_equal(rec[~trained], tar[~trained])
        deferred_somewhere |= bool(g.decisions.any())
    assert deferred_somewhere


@pytest.mark.parametrize("alpha", [0.0, 0.3, 1.0, 4.0])
def test_expert_action_weights_at_zero_cost_are_the_expected_l_ce_alpha(alpha):
    # L_CE^alpha of Mozannar & Sontag with the expert's prediction m a fresh draw from pi_0:
    # -(alpha 1[m = y] + 1[m != y]) log p_y - 1[m = y] log p_⊥, averaged over m exactly.
    rng = np.random.default_rng(1)
    A, n = 4, 50
    pi0 = rng.dirichlet(np.ones(A), size=n)
    y = rng.integers(A, size=n)
    want = np.zeros((n, A + 1))
    for i in range(n):
        for m in range(A):
            right = m == y[i]
            want[i, y[i]] += pi0[i, m] * (alpha if right else 1.0)
            want[i, A] += pi0[i, m] * right
    got = expert_action_weights(y, pi0[np.arange(n), y], A, 0.0, alpha)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-15)


def test_unidentified_cells_follow_the_choice_and_never_copy_the_expert(synth):
    tar, exp, data, bonus = synth
    fits = {
        u: MadrasDefer(cost=0.1, label="return_to_go", unidentified=u).fit(data, tar, exp)
        for u in ("prior", "defer", "target")
    }
    ident = fits["prior"].arrays["identified"] > 0
    assert (~ident).any() and ident.any()
    assert fits["defer"].decisions[~ident].all() and not fits["target"].decisions[~ident].any()
    np.testing.assert_array_equal(fits["defer"].probabilities[~ident], 1.0)
    for u in ("defer", "target"):
        np.testing.assert_array_equal(fits[u].decisions[ident], fits["prior"].decisions[ident])
    moz = {
        u: MozannarDefer(cost=0.1, alpha=0.0, label="return_to_go", unidentified=u).fit(data, tar, exp)
        for u in ("prior", "defer")
    }
    assert moz["defer"].decisions[~ident].all() and not moz["prior"].decisions[~ident].any()
    np.testing.assert_array_equal(moz["prior"].arrays["identified"] > 0, ident)
    # 0.1.0's "pooled" fallback trains on those cells as if the target had the expert's mean there.
    pooled = MadrasDefer(cost=0.1, label="return_to_go", unidentified="pooled").fit(data, tar, exp)
    assert np.any(pooled.arrays["logit"][~ident & (pooled.arrays["identified"] > 0)] != 0.0)


def test_bad_labels_and_choices():
    with pytest.raises(ValueError, match="label must be one of"):
        MadrasDefer(label="reward")
    with pytest.raises(TypeError, match="label must be a string"):
        MozannarDefer(label=1)
    with pytest.raises(ValueError, match="act must be one of"):
        MozannarDefer(act="expert")
    with pytest.raises(ValueError, match="unidentified must be one of"):
        MadrasDefer(unidentified="zero")
    with pytest.raises(ValueError, match="'expert_action' label has none"):
        MozannarDefer(unidentified="pooled")


def test_expert_clone_is_the_argmax_of_the_logged_counts_and_mozannar_at_alpha_one(synth):
    tar, exp, data, _ = synth
    g = ExpertClone().fit(data, tar, exp)
    counts = np.zeros(tar.shape)
    for _, _, t, s, a, _ in _steps(data):
        counts[t, s, a] += 1
    visited = counts.sum(-1) > 0
    want = np.where(visited, counts.argmax(-1), tar.argmax(-1))
    np.testing.assert_array_equal(g.acting_policy.table.argmax(-1), want)
    np.testing.assert_array_equal(g.acting_policy.table[~visited], tar[~visited])
    assert not g.decisions.any()
    # At alpha = 1, c = 0 Mozannar's recommender is this clone (weights = counts), and it defers nowhere.
    moz = MozannarDefer(cost=0.0, alpha=1.0).fit(data, tar, exp)
    top2 = np.sort(counts, axis=-1)
    unique = visited & (top2[..., -1] > top2[..., -2])
    np.testing.assert_array_equal(moz.acting_policy.table.argmax(-1)[unique], want[unique])
    assert not moz.decisions.any()


# --- the training signal on the shipped envs --------------------------------------------
def _varies_and_defers(tar, exp, data):
    mad = MadrasDefer(label="expert_action").fit_grid(data, tar, exp, cost=COSTS)
    sig = next(iter(mad.values())).arrays["signal"]
    ident = next(iter(mad.values())).arrays["identified"] > 0
    spread = float(np.ptp(sig[ident]))
    mad_mixed = [c for (c,), g in mad.items() if g.decisions[ident].any() and not g.decisions[ident].all()]
    moz = MozannarDefer().fit_grid(data, tar, exp, cost=COSTS[:7], alpha=(0.0, 0.5))
    moz_mixed = [k for k, g in moz.items() if g.decisions[ident].any() and not g.decisions[ident].all()]
    return spread, mad_mixed, moz_mixed


def test_the_signal_varies_and_some_cost_defers_on_synthetic(synth):
    tar, exp, data, _ = synth
    spread, mad_mixed, moz_mixed = _varies_and_defers(tar, exp, data)
    # About 0.8 where the greedy actions agree and 4.1 where they differ (log δ = -6.9).
    assert spread > 2.0
    assert mad_mixed and moz_mixed  # some grid point defers in some visited cells and not in others


def test_the_signal_varies_and_some_cost_defers_on_diabetes():
    env = gym.make("sltd/DiabetesDrift-v0")
    u = env.unwrapped
    data = collect(env, u.expert_policy, n_episodes=3, seed=0)  # three expert days: a small batch
    spread, mad_mixed, moz_mixed = _varies_and_defers(u.target_policy.table, u.expert_policy.table, data)
    assert spread > 2.0
    assert mad_mixed and moz_mixed


def test_the_expected_signal_is_constant_on_hiv_fixed_regimens():
    # HIV Case II: each policy gives one drug combination at every visit (ε-soft), so the
    # expected per-step signal, under the expert's own action distribution, is the same
    # in every cell: Madras defers everywhere or nowhere up to sampling noise. On
    # Synthetic-v0 the same quantity differs between the cells where the policies agree
    # and those where they do not.
    def expected(tar, exp):
        lt = np.log(np.maximum(tar, LOG_LOSS_DELTA))
        le = np.log(np.maximum(exp, LOG_LOSS_DELTA))
        madras = (exp * (le - lt)).sum(-1)
        T, S, A = exp.shape
        moz = np.zeros((T, S, A + 1))
        for y in range(A):  # E over y ~ pi_0 of the expert-action weights at c = 0.1, alpha = 0
            w = expert_action_weights(np.full(T * S, y), exp[..., y].ravel(), A, 0.1, 0.0).reshape(T, S, A + 1)
            moz += exp[..., y, None] * w
        return madras, moz

    u = gym.make("sltd/HIV-CaseII-v0", observation="grid").unwrapped
    madras, moz = expected(u.target_policy.table, u.expert_policy.table)
    assert np.ptp(madras) < 1e-12 and np.ptp(moz, axis=(0, 1)).max() < 1e-12
    assert madras.min() > 1.0  # a strong but uniform signal
    s = gym.make("sltd/Synthetic-v0").unwrapped
    madras_s, _ = expected(s.target_policy.table, s.expert_policy.table)
    assert np.ptp(madras_s) > 2.0


def test_registry_rows():
    from agents.experiments.registry import DEFAULT_METHODS, OPT_IN_METHODS, make_agent

    faithful = make_agent("Mozannar")
    assert faithful.label == "expert_action" and faithful.act == "recommender"
    # Every table shows the literal and the faithful variants side by side, the clone and the data-free rule.
    for name in (
        "expert clone (greedy)",
        "Mozannar (immediate reward)",
        "Madras (immediate reward)",
        "DisagreementDefer",
    ):
        assert name in DEFAULT_METHODS and name not in OPT_IN_METHODS
    assert make_agent("Mozannar (immediate reward)").params["act"] == "target"
    assert make_agent("Madras (immediate reward)").params["unidentified"] == "pooled"
    assert isinstance(make_agent("expert clone (greedy)"), ExpertClone)
    assert ALPHAS == (0.0, 0.2, 0.5, 1.0, 2.0, 5.0, 10.0)


def test_the_additive_counterfactual_recovers_additive_outcomes(synth):
    # Labels that are exactly beta(s, a) + gamma(t): the least-squares estimate must give
    # every unlogged (t, s, a) whose pair (s, a) was logged somewhere its true value, and the
    # fits must then be the per-cell optimum computed with the true outcomes.
    from agents.baselines._common import label_estimates

    tar, exp, data, _ = synth
    T, S, A = tar.shape
    rng = np.random.default_rng(5)
    beta, gamma = rng.normal(size=(S, A)), rng.normal(size=T)
    tr = data.transitions()
    s, a, t = tr["obs"], tr["action"], tr["t"]
    d = dataclasses.replace(data, rewards=beta[s, a] + gamma[t])
    mean, known = label_estimates(d, d.rewards, "additive")
    pair_logged = np.zeros((S, A), bool)
    pair_logged[s, a] = True
    truth = beta[None] + gamma[:, None, None]
    np.testing.assert_array_equal(known, np.broadcast_to(pair_logged, (T, S, A)))
    np.testing.assert_allclose(mean[known], truth[known], atol=1e-9)
    g = MadrasDefer(cost=0.05, label="immediate_reward", counterfactual="additive").fit(d, tar, exp)
    D = np.zeros((T, S))
    n = np.zeros((T, S))
    for i in range(len(t)):  # expert's logged label minus the target's true expected one
        D[t[i], s[i]] += d.rewards[i] - (tar[t[i], s[i]] * truth[t[i], s[i]]).sum()
        n[t[i], s[i]] += 1
    ident = (n > 0) & pair_logged[np.arange(S)[None, :], tar.argmax(-1)]
    D = np.divide(D, n, out=np.zeros_like(D), where=n > 0)
    np.testing.assert_array_equal(g.arrays["identified"] > 0, ident)
    np.testing.assert_allclose(g.arrays["signal"][ident], D[ident], atol=1e-8)
    clear = ident & (np.abs(D - 0.05) > 1e-6)
    np.testing.assert_array_equal(g.decisions[clear], (D > 0.05)[clear])
    plain = MadrasDefer(cost=0.05, label="immediate_reward").fit(d, tar, exp)
    assert (g.arrays["identified"] > plain.arrays["identified"]).any()  # more cells are identified
    moz = MozannarDefer(cost=0.05, alpha=0.5, label="immediate_reward", counterfactual="additive").fit(d, tar, exp)
    np.testing.assert_array_equal(moz.arrays["identified"] > 0, ident)
    assert g.params["counterfactual"] == "additive" and "counterfactual" not in plain.params
    with pytest.raises(ValueError, match="counterfactual must be one of"):
        MadrasDefer(label="return_to_go", counterfactual="linear")
    with pytest.raises(ValueError, match="'expert_action' label has none"):
        MozannarDefer(counterfactual="additive")
    with pytest.raises(ValueError, match="pick one"):
        MadrasDefer(label="return_to_go", unidentified="pooled", counterfactual="additive")
