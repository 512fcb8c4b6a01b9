"""Why importance weighting fails on FrozenLake at T = 100, and that the code is not the cause.

Three independent checks behind the strict xfail of
``tests/test_ope.py::test_pdwis_calibrated_and_dr_beats_wis_on_frozenlake``:

* a second oracle for the point estimators, on padded (N, T) arrays with the absorbing
  sink as an MDP state (ratio 1, reward 0, Q = V = 0 there), so that the padding of
  terminated episodes is the MDP's own, not a convention re-stated;
* exact moments of the trajectory weight ``E_mu[W^k]`` by a forward pass on the exact model
  (``sum_a pi^k / mu^(k - 1)`` per step), checked against Monte-Carlo means of the logged
  weights where they are finite and moderate (T = 10, a logger between expert and target);
* the measured regime of the declared study: ``E_mu[W^2]`` about 5e75 for the never rule at
  T = 100 (5e44 to 5e51 for the random rules), so N = 1000 episodes are about 1e72 times
  too few for any central-limit (or bootstrap) statement about IS, PDWIS or DR there.
"""

from __future__ import annotations

import numpy as np
import pytest

from agents import collect, exact_value, ope
from sltd_envs.core.policies import TabularPolicy
from tests.test_ope import frozenlake_problem, rule_set


# --- the independent padded-array oracle ------------------------------------------------
def padded(data, S):
    """(N, T) states, actions, rewards and next states; after termination the sink ``S`` (reward 0)."""
    N, T = data.n_episodes, data.horizon
    st, ac = np.full((N, T), S), np.zeros((N, T), dtype=int)
    rw, nx = np.zeros((N, T)), np.full((N, T), S)
    for i, ep in enumerate(data):
        L = len(ep)
        st[i, :L], ac[i, :L], rw[i, :L] = ep.observations[:L], ep.actions, ep.rewards
        nx[i, :L] = np.where(ep.terminations, S, ep.observations[1 : L + 1])
    return st, ac, rw, nx


def augmented(rule, tar, exp):
    """``pi[t, s, m]`` and the next flag ``nxt[t, s, m]`` of a rule on (t, s, handed-over flag m)."""
    T, S, A = tar.table.shape
    g = rule.decisions
    mix = g[..., None] * exp.table + (1 - g[..., None]) * tar.table
    pi, nxt = np.stack([mix, mix], axis=2), np.zeros((T, S, 2), dtype=int)
    if rule.permanent:
        pi[:, :, 1], nxt[:, :, 0], nxt[:, :, 1] = exp.table, g.astype(int), 1
    return pi, nxt


def padded_estimates(data, tar, exp, rule, mu, folds, models, full_model):
    """IS, WIS, PDIS, PDWIS (Precup 2000), cross-fitted DR (Jiang & Li 2016) and WDR on padded arrays."""
    T, S, A = tar.table.shape
    st, ac, rw, nx = padded(data, S)
    N = len(st)
    pi, nxt = augmented(rule, tar, exp)
    m, rho = np.zeros((N, T), dtype=int), np.ones((N, T))  # ratio 1 in the sink: every policy agrees there
    for i in range(N):
        h = 0
        for t in range(T):
            if st[i, t] == S:
                break
            m[i, t], rho[i, t] = h, pi[t, st[i, t], h, ac[i, t]] / mu[t, st[i, t], ac[i, t]]
            h = nxt[t, st[i, t], h]
    w = np.cumprod(rho, axis=1)
    wprev = np.concatenate([np.ones((N, 1)), w[:, :-1]], axis=1)
    G = rw.sum(axis=1)
    out = {
        "is": np.mean(w[:, -1] * G),
        "wis": np.sum(w[:, -1] * G) / np.sum(w[:, -1]),
        "pdis": np.sum(w * rw) / N,
        "pdwis": np.sum((w * rw).sum(axis=0) / w.sum(axis=0)),
    }
    dr, wdr = np.zeros(N), 0.0
    for f in range(2):
        Q, V = fitted_qv(models[f], pi, nxt)  # fold f corrected with the model of the other fold
        for i in np.flatnonzero(folds == f):
            run = 0.0
            for t in range(T - 1, -1, -1):  # V_DR = V(x) + rho (r + V_DR' - Q(x, a)); 0 in the sink
                x = (t, st[i, t], m[i, t])
                run = V[x] + rho[i, t] * (rw[i, t] + run - Q[x][ac[i, t]])
            dr[i] = run
            for t in range(T):
                x = (t, st[i, t], m[i, t])
                wdr += w[i, t] / w[:, t].sum() * (rw[i, t] - Q[x][ac[i, t]]) + wprev[i, t] / wprev[:, t].sum() * V[x]
    out["dr"], out["wdr"] = dr.mean(), wdr
    _, V = fitted_qv(full_model, pi, nxt)  # FQE: the value in the model fitted on every episode
    out["fqe"] = np.mean(V[0, st[:, 0], 0])
    return out


def fitted_model(st, ac, rw, nx, T, S, A, stationary=False):
    """Dense ML model (T, S, A, S + 1) and rewards (T, S, A), with the documented fallback.

    (t, s, a) where logged, else (s, a) pooled over steps, else s pooled over steps and
    actions; a state never logged ends the episode with reward 0. ``stationary`` skips the
    (t, s, a) level (``model="stationary"``).
    """
    c1, r1 = np.zeros((T, S, A, S + 1)), np.zeros((T, S, A))
    live = st < S
    t_idx = np.nonzero(live)[1]
    np.add.at(c1, (t_idx, st[live], ac[live], nx[live]), 1.0)
    np.add.at(r1, (t_idx, st[live], ac[live]), rw[live])
    c2, r2 = c1.sum(axis=0), r1.sum(axis=0)
    c3, r3 = c2.sum(axis=1), r2.sum(axis=1)
    Ph, Rh = np.zeros((T, S, A, S + 1)), np.zeros((T, S, A))
    for t in range(T):
        for s in range(S):
            for a in range(A):
                levels = ((c1[t, s, a], r1[t, s, a]), (c2[s, a], r2[s, a]), (c3[s], r3[s]))
                for cnt, rew in levels[1:] if stationary else levels:
                    if cnt.sum() > 0:
                        Ph[t, s, a], Rh[t, s, a] = cnt / cnt.sum(), rew / cnt.sum()
                        break
                else:
                    Ph[t, s, a, S] = 1.0
    return Ph, Rh


def fitted_qv(model, pi, nxt):
    """Q (T, S + 1, 2, A) and V (T + 1, S + 1, 2) of a rule in a fitted model, backwards; 0 in the sink."""
    Ph, Rh = model
    T, S, A = Rh.shape
    Q, V = np.zeros((T, S + 1, 2, A)), np.zeros((T + 1, S + 1, 2))
    for t in range(T - 1, -1, -1):
        for h in (0, 1):
            for s in range(S):
                Q[t, s, h] = Rh[t, s] + Ph[t, s] @ V[t + 1, :, nxt[t, s, h]]
                V[t, s, h] = pi[t, s, h] @ Q[t, s, h]
    return Q, V


@pytest.mark.parametrize("model", ope.MODELS)
def test_padded_oracle_matches_every_estimator_at_the_declared_horizon(model):
    """FrozenLake T = 100 (episodes end early in holes and at the goal), all seven declared rules, both models."""
    env, _, _, _, tar, exp = frozenlake_problem()
    data = collect(env, exp, 120, seed=1000)
    assert np.any(np.asarray(data.episode_lengths) < data.horizon)  # the padding is exercised
    rules = list(rule_set(tar, exp).values())
    folds = ope.crossfit_folds(data.n_episodes, 2, seed=0)
    got = {
        m: [r.value for r in ope.estimate_many(data, tar, exp, rules, method=m, n_boot=40, seed=0, model=model)]
        for m in ("is", "wis", "pdis", "pdwis", "dr", "wdr", "fqe")
    }
    T, S, A = tar.table.shape
    st, ac, rw, nx = padded(data, S)
    stationary = model == "stationary"
    models = [
        fitted_model(st[folds != f], ac[folds != f], rw[folds != f], nx[folds != f], T, S, A, stationary)
        for f in (0, 1)
    ]
    full = fitted_model(st, ac, rw, nx, T, S, A, stationary)
    for j, rule in enumerate(rules):
        want = padded_estimates(data, tar, exp, rule, exp.table, folds, models, full)
        for m, value in want.items():
            assert got[m][j] == pytest.approx(value, rel=1e-9, abs=1e-12), (m, j)


# --- exact moments of the trajectory weight -----------------------------------------------
def evaluated_table(rule, tar, exp):
    """(T, S, A): the evaluated policy of a per-step rule; a permanent rule whose pre-hand-over policy is the expert."""
    if rule.permanent:
        # Only for rules that defer wherever the target differs from the expert (the declared one).
        assert np.allclose(np.where(rule.decisions[..., None] > 0, exp.table, tar.table), exp.table)
        return exp.table
    g = rule.decisions[..., None]
    return g * exp.table + (1 - g) * tar.table


def weight_moment(P, R, p0, pi, mu, k):
    """``E_mu[W^k]`` and ``V^pi`` by a forward pass on the exact model (the sink, last row of P: ratio 1).

    The k-th moment measure obeys ``d_{t+1}(s') = sum_{s, a} d_t(s) pi^k / mu^(k - 1) P_t(s' | s, a)``;
    with k = 1 it is the state distribution under pi, which also gives the value (a check).
    """
    T, S, A = pi.shape
    d, dv, value = np.asarray(p0, dtype=float).copy(), np.asarray(p0, dtype=float).copy(), 0.0
    for t in range(T):
        f, piv = np.full((S + 1, A), 1.0 / A), np.full((S + 1, A), 1.0 / A)  # the sink: pi = mu (uniform), reward 0
        f[:S], piv[:S] = pi[t] ** k / mu[t] ** (k - 1), pi[t]
        value += float(np.sum(dv[:, None] * piv * R[t]))
        d = np.einsum("s,sa,sax->x", d, f, P[t])
        dv = np.einsum("s,sa,sax->x", dv, piv, P[t])
    return float(d.sum()), value


@pytest.fixture(scope="module")
def tame():
    """FrozenLake T = 10, logged by mu = (target + expert) / 2: every declared rule's E_mu[W^4] is small."""
    env, P, R, p0, tar, exp = frozenlake_problem(max_episode_steps=10)
    mu = TabularPolicy(0.5 * tar.table + 0.5 * exp.table, "mix")
    return env, P, R, p0, tar, exp, mu


def test_weight_moments_match_the_exact_value_and_monte_carlo(tame):
    """The moment pass gives exact_value's value (k = 1), E[W] = 1, and the logged mean of W^2 (k = 2)."""
    env, P, R, p0, tar, exp, mu = tame
    N = 4000
    data = collect(env, mu, N, seed=7)
    S = tar.table.shape[1]
    st, ac, _, _ = padded(data, S)
    for rule in rule_set(tar, exp).values():
        pi = evaluated_table(rule, tar, exp)
        m1, value = weight_moment(P, R, p0, pi, mu.table, 1)
        m2, _ = weight_moment(P, R, p0, pi, mu.table, 2)
        m4, _ = weight_moment(P, R, p0, pi, mu.table, 4)
        assert value == pytest.approx(exact_value(P, R, tar, exp, rule, p0).value_mean, rel=1e-9)
        assert m1 == pytest.approx(1.0, rel=1e-9)
        live = st < S
        ratio = np.ones(st.shape)
        t_idx = np.nonzero(live)[1]
        ratio[live] = pi[t_idx, st[live], ac[live]] / mu.table[t_idx, st[live], ac[live]]
        W = ratio.prod(axis=1)
        # Four standard errors of the mean of W^2, from its exact variance E[W^4] - E[W^2]^2.
        assert abs(np.mean(W**2) - m2) <= 4 * np.sqrt((m4 - m2**2) / N), (np.mean(W**2), m2, m4)
        assert abs(np.mean(W) - 1.0) <= 4 * np.sqrt((m2 - 1) / N) + 1e-12


def test_declared_frozenlake_weights_have_an_astronomical_second_moment():
    """The measured reason of the xfail: E_mu[W^2] at T = 100 for the expert-logged declared study."""
    _, P, R, p0, tar, exp = frozenlake_problem()
    m2 = {name: weight_moment(P, R, p0, evaluated_table(r, tar, exp), exp.table, 2)[0]
          for name, r in rule_set(tar, exp).items()}  # fmt: skip
    for name in ("always", "disagree", "disagree-permanent"):  # the expert itself: W = 1
        assert m2[name] == pytest.approx(1.0, rel=1e-9)
    assert m2["never"] > 1e75  # measured 4.91e75
    assert all(1e44 < m2[f"random{i}"] < 1e52 for i in range(3)), m2  # measured 5.06e51, 5.45e44, 5.27e48


def unbiasedness_z(tame, n_datasets, n_episodes, methods=("is", "pdis", "dr")):
    """Per method: z = (mean of the estimates - exact) / (their s.d. / sqrt(K)) per declared rule, at T = 10."""
    env, P, R, p0, tar, exp, mu = tame
    rules = rule_set(tar, exp)
    exact = np.array([exact_value(P, R, tar, exp, r, p0).value_mean for r in rules.values()])
    vals = {m: [] for m in methods}
    for k in range(n_datasets):
        data = collect(env, mu, n_episodes, seed=70_000 + k)
        for m in methods:
            res = ope.estimate_many(
                data, tar, exp, list(rules.values()), method=m, behavior_policy=mu, seed=k, n_boot=40
            )
            vals[m].append([r.value for r in res])
    return {
        m: (np.mean(v, axis=0) - exact) / (np.std(v, axis=0, ddof=1) / np.sqrt(n_datasets)) for m, v in vals.items()
    }


def test_is_pdis_and_crossfitted_dr_are_unbiased_where_it_can_be_tested(tame):
    """IS, PDIS and cross-fitted DR are unbiased under a known mu: |z| <= 4 over 30 datasets of 300 episodes.

    (At T = 100 with the expert as logger no Monte-Carlo mean can test bias: E_mu[W^2] ~ 1e75.)
    """
    for m, z in unbiasedness_z(tame, 30, 300).items():
        assert np.all(np.abs(z) <= 4), (m, z.round(2))


@pytest.mark.slow
def test_unbiasedness_at_t10_over_100_datasets(tame):
    """The slow version: 100 datasets of 500 episodes, the self-normalised estimators too (consistent: |z| <= 4)."""
    for m, z in unbiasedness_z(tame, 100, 500, methods=("is", "pdis", "dr", "wis", "pdwis", "wdr")).items():
        assert np.all(np.abs(z) <= 4), (m, z.round(2))


def test_model_option_is_checked():
    env, _, _, _, tar, exp = frozenlake_problem()
    data = collect(env, exp, 5, seed=0)
    rule = rule_set(tar, exp)["never"]
    for bad in ("pooled", 1, None):
        with pytest.raises(ValueError, match="model must be one of"):
            ope.estimate(data, tar, exp, rule, n_boot=40, model=bad)
        with pytest.raises(ValueError, match="model must be one of"):
            ope.estimate_many(data, tar, exp, [rule], n_boot=40, model=bad)


@pytest.mark.slow
def test_declared_frozenlake_pdwis_misses_lie_beyond_every_replicate():
    """On the declared FrozenLake datasets the exact value often exceeds all 400 PDWIS replicates.

    Percentile, BC and BCa intervals take their endpoints among the replicates, so their
    coverage is at most the share of (dataset, rule) pairs where it does not (measured 0.664):
    below the 0.90 the issue asks for, whatever the construction.
    """
    env, P, R, p0, tar, exp = frozenlake_problem()
    rules = list(rule_set(tar, exp).values())
    exact = np.array([exact_value(P, R, tar, exp, r, p0).value_mean for r in rules])
    beyond = []
    for k in range(20):  # the declared study: dataset k, bootstrap seed k, 1000 episodes, 400 resamples
        data = collect(env, exp, 1000, seed=1000 + k)
        res = ope.estimate_many(data, tar, exp, rules, method="pdwis", seed=k, n_boot=400)
        beyond.append([e > r.replicates.max() for r, e in zip(res, exact, strict=True)])
    assert 1 - np.mean(beyond) < 0.90, np.mean(beyond, axis=0)  # measured: 1 - 0.336 = 0.664
