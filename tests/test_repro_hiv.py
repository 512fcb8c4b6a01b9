"""Reproduction of the paper's HIV columns (issue 6, item 6): agents.experiments.hiv.

The fast version runs Case I in a low-data test budget (TEST_BATCH = 20 batch
patients) with a reduced budget (K=10, one bootstrap, a 3 x 2 (c, tau) grid, a
150-rollout MLE model that ranks the grid) and checks the claims on a held-out
Monte-Carlo evaluation (1000 episodes on one evaluation seed, apart from the data and the
model): paired differences over the same patients, more than two of their s.e. It also
checks the K=1 ablation in Case II at a reduced budget and the Case II design on
per-subtype Monte-Carlo diagnostics (300 episodes). The full protocol (both cases, the
paper's grid, 1000 episodes) is marked slow. Claims that did not hold when measured are
strict xfails with the measured numbers, not tuned away.

Roles: the paper's (the default, issue 12 item 5: Case I expert = the second line at every
visit, Case II target = the subtype-C first line, expert = the subtype-M first line, every
patient subtype M; batch data from the clinical logging policy). Numbers marked "0.1.0"
were measured under ``roles="0.1.0"``, and the tests that check them pass that role set.
"""

from __future__ import annotations

import functools

import gymnasium as gym
import numpy as np
import pytest

from agents import exact_value
from agents.experiments.hiv import (
    DEFAULT_BATCH,
    ENV_IDS,
    ablation_gap,
    case2_diagnostics,
    mle_model,
    paired_difference,
    reproduce_hiv,
)
from agents.experiments.paper import PAPER
from agents.experiments.ranking import model_from_counts
from tests.tables import assert_paper_columns, assert_row, params_text, parse_table


def _small(n_episodes: int, case: str = "I", n_eval: int = 1000):
    return reproduce_hiv(
        case,
        n_episodes=n_episodes,
        n_samples=10,
        n_bootstraps=1,
        n_model=150,
        n_eval=n_eval,
        costs=(0.0, 0.2, 1.0),
        thresholds=(0.4, 1.0),
        variants=("full",),
        seed=0,
    )


TEST_BATCH = 20  #: batch patients of the fast tests (a budget, not a protocol choice)


@pytest.fixture(scope="module")
def small():
    """Reduced budget with 50 batch patients (the earlier default; its claims were measured there)."""
    return _small(50)


@pytest.fixture(scope="module")
def small_default():
    """Reduced budget with 20 batch patients (a test budget; the declared default is DEFAULT_BATCH = 100)."""
    return _small(TEST_BATCH)


def test_small_reproduction_prints_the_table(small_default):
    """The printed figures are the results', the MLE column is recomputed on the model, beside the paper's."""
    rep = small_default
    assert rep.dataset.n_episodes == TEST_BATCH
    rows = parse_table(rep.table())
    assert set(rows) == set(rep.results) == {"SLTD", "SLTD (K=1)", "target", "expert"}
    assert_paper_columns(rows, "hiv1")
    assert rows["SLTD"].paper[0] == PAPER["hiv1"]["SLTD"][0]
    P, R, d0 = rep.model
    tar, exp = (getattr(gym.make(ENV_IDS["I"]).unwrapped, k).tabular for k in ("target_policy", "expert_policy"))
    for name, res in rep.results.items():
        mle = exact_value(P, R, tar, exp, res.policy.decisions, d0)  # recomputed on the ranking's model
        defer = None if name in ("target", "expert") else res.mc.defer_frequency
        assert_row(rows[name], res.mc.value_mean, res.mc.value_se2, defer, mle.value_mean)
        assert rows[name].params == params_text(res.params)
        assert res.mc.n_episodes == 1000
    assert sum(row.method == "SLTD" for row in rep.rows) == 6  # every grid point was screened


def test_mle_model_is_a_distribution():
    P, R, d0 = mle_model(ENV_IDS["II"], 20, seed=3, observation="grid")
    assert P.shape == (28, 100, 25, 100) and R.shape == (28, 100, 25)
    np.testing.assert_allclose(P.sum(axis=-1), 1.0)
    assert np.all(np.isfinite(R)) and d0.sum() == pytest.approx(1.0)


def test_mle_model_fallbacks():
    """Unseen (t, s, a) take the counts of (s, a) pooled over t; a never-seen (s, a) is a zero-reward self-loop."""
    counts, rewards = np.zeros((3, 2, 2, 2)), np.zeros((3, 2, 2))
    counts[0, 0, 0] = [1, 3]  # (s=0, a=0) seen at t = 0 and 2 only
    counts[2, 0, 0] = [1, 0]
    rewards[0, 0, 0], rewards[2, 0, 0] = 4.0, 1.0
    counts[:, 1, :] = [[0, 2], [1, 1]]  # s = 1 seen with both actions at every t
    rewards[:, 1, :] = 1.0
    P, R = model_from_counts(counts, rewards)
    np.testing.assert_array_equal(P[0, 0, 0], [0.25, 0.75])
    np.testing.assert_array_equal(P[1, 0, 0], [0.4, 0.6])  # pooled over t: (1 + 1, 3 + 0) / 5
    assert R[1, 0, 0] == 1.0 and R[0, 0, 0] == 1.0  # (4 + 1) / 5 and 4 / 4
    np.testing.assert_array_equal(P[:, 0, 1], [[1, 0]] * 3)  # (0, 1) never seen: stay, no reward
    assert (R[:, 0, 1] == 0).all()
    np.testing.assert_array_equal(P[:, 1, 0], [[0, 1]] * 3)


def _clearly_better(res, a: str, b: str) -> tuple[float, float]:
    """Paired (a - b, 2 s.e.) over the held-out evaluation's common patients; asserts a clear gap."""
    diff, se2 = paired_difference(res[a].mc, res[b].mc)
    assert diff > se2, f"{a} - {b}: {diff:+.3f} +- {se2:.3f}"
    return diff, se2


@pytest.mark.parametrize("which", ["small", "small_default"])
def test_sltd_beats_target_and_the_expert_beats_the_target_held_out(which, request):
    # Ranked on the MLE model, judged on 1000 held-out episodes (paired). Measured (seed 0,
    # the paper's roles, c=0, tau=0.4 at both sizes): 20 patients SLTD - target +4.531 +- 0.174,
    # 50 patients +4.296 +- 0.176; expert - target +4.491 +- 0.180 (the premise). A pick of
    # tau = 1 (never defers) would be the target itself: a zero difference.
    res = request.getfixturevalue(which).results
    assert 0.1 < res["SLTD"].mc.defer_frequency < 0.9
    _clearly_better(res, "SLTD", "target")
    _clearly_better(res, "expert", "target")


@pytest.mark.xfail(
    strict=True,
    reason="measured (seed 0, paper's roles, K=10, small grid): SLTD - expert +0.040 +- 0.073 with 20 "
    "patients, -0.195 +- 0.114 with 50 (0.1.0 roles: +2.800 +- 0.188 and +3.430 +- 0.168): with the "
    "second line as the expert, SLTD at best ties it",
)
@pytest.mark.parametrize("which", ["small", "small_default"])
def test_sltd_beats_the_expert_held_out(which, request):
    _clearly_better(request.getfixturevalue(which).results, "SLTD", "expert")


@pytest.mark.parametrize(
    "which",
    [
        pytest.param(
            "small",
            marks=pytest.mark.xfail(
                strict=True,
                reason="measured (50 patients, K=10, seed 0, paper's roles): SLTD - SLTD (K=1) +0.056 +- 0.096",
            ),
        ),
        "small_default",
    ],
)
def test_k1_ablation_worse_held_out(which, request):
    # Measured (K=10, seed 0, paper's roles): 20 patients SLTD - SLTD (K=1) +0.656 +- 0.131 on the
    # held-out episodes; 50 patients +0.056 +- 0.096 (not clear: the xfail). Under the 0.1.0 roles
    # +0.232 +- 0.178 and +0.251 +- 0.160.
    _clearly_better(request.getfixturevalue(which).results, "SLTD", "SLTD (K=1)")


def test_k1_ablation_clearly_worse_in_case2_small_budget():
    # Measured (20 patients, K=10, 300 held-out episodes, seed 0, paper's roles): SLTD - SLTD (K=1)
    # +0.906 +- 0.235 (0.1.0 roles, hidden subtype: +3.127 +- 0.587). SLTD - expert there: -0.467 +- 0.072.
    rep = _small(TEST_BATCH, "II", n_eval=300)
    _clearly_better(rep.results, "SLTD", "SLTD (K=1)")


def test_case2_is_a_deferral_problem():
    """The 0.1.0 Case II design: each first line suits its subtype, and deferring where the target fails beats both."""
    diag = case2_diagnostics(n_episodes=300, seed=0, roles="0.1.0")
    tar, exp, rule = diag["target"], diag["expert"], diag["failing after visit 0"]
    b, c = 0, 1  # subtype indices of CASES["II"]
    assert tar.value(b)[0] - exp.value(b)[0] > 5.0  # the B first line is the better policy for B ...
    assert exp.value(c)[0] - tar.value(c)[0] > 5.0  # ... the C first line for C
    for other in (tar, exp):
        gain, se2 = paired_difference(rule, other)  # common patients and draws
        assert gain > se2, other.name
    assert 0.1 < rule.defer_frequency < 0.4


@functools.cache
def full(case: str, screen: str = "mle", roles: str = "paper"):
    """The full protocol (the paper's grid, K=50, 3 bootstraps, 1000 episodes), once per case."""
    return reproduce_hiv(case, screen=screen, seed=0, roles=roles)


# Measured once (20 patients, seed 0, the paper's roles, MLE ranking; 769 s and 415 s on the shared
# 2 cores): Case I SLTD 7.274 +- 0.154 (defer 0.936, c=0.01, tau=0.4), target 2.561 +- 0.211, expert
# 7.052 +- 0.158; paired SLTD - target +4.713 +- 0.176, SLTD - expert +0.222 +- 0.027; SLTD-stationary
# 9.014 +- 0.187 beats SLTD. Case II SLTD defers at every visit (c=0, tau=0): it is the expert,
# 15.875 +- 0.221, against the target 4.674 +- 0.162; SLTD - expert exactly 0.
@pytest.mark.slow
@pytest.mark.parametrize(
    "case",
    [
        "I",
        pytest.param(
            "II",
            marks=pytest.mark.xfail(
                strict=True,
                reason="measured (20 patients, seed 0, paper's roles): Case II SLTD defers at every visit and "
                "equals the expert (15.875 +- 0.221; paired SLTD - expert 0.000): with every patient subtype M "
                "the subtype-M first line dominates. (0.1.0 roles: SLTD 5.413 +- 0.229 below the target 5.735)",
            ),
        ),
    ],
)
def test_full_protocol_sltd_beats_target_and_expert(case):
    res = full(case).results  # paired differences over the same held-out patients (issue 12, item 8)
    for other in ("target", "expert"):
        diff, se2 = paired_difference(res["SLTD"].mc, res[other].mc)
        assert diff > se2, f"SLTD - {other}: {diff:+.3f} +- {se2:.3f}"


@pytest.mark.slow
@pytest.mark.parametrize("case", ["I", "II"])
def test_full_protocol_k1_ablation_clearly_worse(case):
    # Measured at the default (20 patients, seed 0, paper's roles): Case I +1.034 +- 0.242, Case II
    # +1.083 +- 0.317 (unpaired). 0.1.0 roles: +0.465 +- 0.279 and +3.346 +- 0.561; Case I was
    # seed-dependent there (+0.585 +- 0.279 seed 1, +0.198 +- 0.288 seed 2).
    gap, se2 = ablation_gap(full(case))
    assert gap > se2  # K=1 clearly worse in the low-data regime


def test_reproduce_hiv_bad_screen_raises():
    with pytest.raises(ValueError, match="screen must be 'mle' or 'mc'"):
        reproduce_hiv("I", screen="exact")


@pytest.mark.slow
@pytest.mark.parametrize(
    "case",
    [
        "I",
        pytest.param(
            "II",
            marks=pytest.mark.xfail(
                strict=True,
                reason="measured (seed 0, paper's roles, MC screen): Case II SLTD picks c=0, tau=0, defers at "
                "every visit and equals the expert (15.875 +- 0.221; SLTD - expert 0.000)",
            ),
        ),
    ],
)
def test_full_protocol_monte_carlo_screen_both_claims(case):
    # Grid points ranked by a Monte-Carlo screen on the simulator (examples/hiv_sltd.py's
    # default). Measured once (seed 0, paper's roles; 451 s and 272 s on the loaded 2 cores):
    # Case I SLTD (c=0.01, tau=0.4, the MLE pick too) - target +4.713 (paired 2 s.e. 0.176),
    # SLTD - expert +0.222 (0.027), SLTD - K=1 +1.034 (0.161); Case II SLTD = the expert,
    # SLTD - target +11.201 (0.192), SLTD - K=1 +1.083 (0.108). Under the 0.1.0 roles: Case I
    # +0.782 (0.169), +3.162 (0.164), +0.631 +- 0.284; Case II +0.268 (0.077), +0.883 +- 0.812
    # (unpaired), +0.268.
    rep = full(case, "mc")
    res = rep.results
    k1 = res["SLTD (K=1)"].mc
    diff, se2 = paired_difference(res["SLTD"].mc, k1)
    assert diff > se2  # K=1 worse in the low-data regime
    for other in ("target", "expert"):
        diff, se2 = paired_difference(res["SLTD"].mc, res[other].mc)
        assert diff > se2, other


def test_both_hiv_protocols_use_the_declared_batch():
    """The continuous protocol's default batch is the sweep's (declared in the CHANGELOG), not a measured choice."""
    from agents.experiments.registry import ENVS

    assert DEFAULT_BATCH == ENVS["hiv1"][1] == ENVS["hiv2"][1] == 100
