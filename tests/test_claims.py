"""The claims table: paired differences on common reporting episodes, verdicts, the data-free gate."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agents.experiments.claims import CLAIMS, Claim, check_claims, format_claims, paired_difference


def _rows(env: str, returns: dict[str, list[np.ndarray]]) -> list[dict]:
    return [
        {"env": env, "method": m, "seed": s, "stage": "final", "returns": r.tolist()}
        for m, per_seed in returns.items()
        for s, r in enumerate(per_seed)
    ]


def test_paired_difference_matches_a_plain_loop():
    rng = np.random.default_rng(0)
    a = {s: rng.normal(1.0, 2.0, 50) for s in range(3)}
    b = {s: a[s] - rng.normal(0.3, 1.0, 50) for s in range(3)}
    d = paired_difference(a, b)
    means, var = [], 0.0
    for s in range(3):
        diffs = [x - y for x, y in zip(a[s], b[s], strict=True)]
        m = sum(diffs) / len(diffs)
        means.append(m)
        var += sum((x - m) ** 2 for x in diffs) / (len(diffs) - 1) / len(diffs)
    assert d.mean == pytest.approx(sum(means) / 3)
    assert d.se_episode == pytest.approx(math.sqrt(var) / 3)
    mm = sum(means) / 3
    assert d.se_seed == pytest.approx(math.sqrt(sum((m - mm) ** 2 for m in means) / 2 / 3))
    assert (d.n_seeds, d.n_episodes) == (3, 50)


def test_verdicts_and_the_data_free_gate():
    rng = np.random.default_rng(1)
    base = rng.normal(0, 1, 400)
    returns = {
        "SLTD": [base + 1.0],
        "expert": [base + rng.normal(0, 0.1, 400)],
        "target": [base + 2.0],  # the premise is reversed
        "DisagreementDefer": [base + 1.0 + rng.normal(0, 0.1, 400)],  # as good as SLTD
        "SLTD-stationary": [base + 1.0 + rng.normal(0, 0.1, 400)],
    }
    results = {r.claim.text: r for r in check_claims(_rows("synthetic", returns), ["synthetic"])}
    assert results["SLTD > expert"].diff.verdict == "reproduced"
    assert results["SLTD > expert"].verdict == "does not stand: SLTD does not beat DisagreementDefer"
    assert results["expert > target"].verdict == "reversed"
    assert results["SLTD > SLTD-stationary"].verdict == "not significant"
    assert results["Augmented-MDP < SLTD"].verdict == "not run"
    # Claims are checked only where the paper makes them.
    assert "SLTD (K=1) < SLTD (K=200)" not in results
    text = format_claims(results.values())
    assert "does not stand" in text and "reversed" in text and "not run" in text


def test_claim_without_gate_row_is_unchecked_and_unpaired_returns_raise():
    returns = {"SLTD": [np.arange(10.0) + 5], "expert": [np.arange(10.0)]}
    (r,) = check_claims(_rows("hiv1", returns), ["hiv1"], [CLAIMS[0]])
    assert r.verdict == "unchecked: no DisagreementDefer row"
    with pytest.raises(ValueError, match="seed 0: 10 and 9 returns are not paired episodes"):
        paired_difference({0: np.zeros(10)}, {0: np.zeros(9)})
    assert check_claims([], ["synthetic"], [Claim("x", "a", "b")])[0].verdict == "not run"


def test_paired_table_against_expert_and_target():
    from agents.experiments.claims import format_paired

    base = np.arange(20.0)
    returns = {"SLTD": [base + 2.0, base + 4.0], "expert": [base + 1.0, base + 1.0], "target": [base, base]}
    text = format_paired(_rows("hiv1", returns), "hiv1", ["SLTD", "expert", "target", "Madras"])
    lines = text.splitlines()
    sltd = next(line for line in lines if line.startswith("SLTD"))
    # SLTD − expert: seed means 1 and 3 -> +2.000, per-episode s.e. 0, across seeds 2·1 = 2.000.
    assert sltd.split()[1:4] == ["+2.000", "0.000", "2.000"] and sltd.split()[4] == "+3.000"
    assert not any(line.startswith("Madras") for line in lines)  # not run: no row
    assert not any(line.startswith(("expert ", "target ")) for line in lines[3:])
