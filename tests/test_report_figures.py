"""The figures the command line prints are the ones recomputed here through the public API.

``sltd sweep`` and ``sltd report`` print a table per env; a test that only finds a method's
name or a paper constant in it passes whatever the figures are. Here the printed table is
parsed (:mod:`tests.tables`) and each figure compared with one recomputed from scratch:
the batch data, the fits of the whole grid, the ranking by exact value, the Monte-Carlo
evaluation of the chosen point, and the mean and pooled s.e. over seeds.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

import sltd_envs  # noqa: F401
from agents import SLTD, DeferralPolicy, collect, evaluate, exact_value
from agents.cli import main
from agents.experiments.registry import COSTS, THRESHOLDS
from tests.tables import assert_paper_columns, assert_row, params_text, parse_table

N_EPISODES, K, B, N_EVAL = 60, 6, 2, 50
FLAGS = f"--episodes {N_EPISODES} --samples {K} --bootstraps {B} --eval-episodes {N_EVAL} --screen-episodes 20"
SEEDS = (0, 1)
METHODS = ("SLTD", "target", "expert")


def _recomputed() -> dict[str, dict]:
    """Per method: the mean over seeds of each seed's chosen point (value, pooled 2 s.e., deferral, exact)."""
    env = gym.make("sltd/Synthetic-v0")
    u = env.unwrapped
    P, R = u.transition_model()
    tar, exp = u.target_policy, u.expert_policy
    runs: dict[str, list] = {m: [] for m in METHODS}
    for seed in SEEDS:
        data = collect(env, exp, n_episodes=N_EPISODES, seed=seed)
        grid = SLTD(n_samples=K, n_bootstraps=B, seed=seed).fit_grid(data, tar, exp, COSTS, THRESHOLDS)
        # The best grid point by exact value; ties: lower deferral frequency, then grid order.
        exact = {key: exact_value(P, R, tar, exp, g) for key, g in grid.items()}
        best = max(exact, key=lambda key: (exact[key].value_mean, -exact[key].defer_frequency))
        rules = {
            "SLTD": (grid[best], {"c": best[0], "tau": best[1]}),
            "target": (DeferralPolicy.never(15, 8), {}),
            "expert": (DeferralPolicy.always(15, 8), {}),
        }
        for name, (g, params) in rules.items():
            # A task reports its chosen point on seed + 20_000 (agents.experiments.tasks.task_seeds).
            mc = evaluate(env, tar, exp, g, n_episodes=N_EVAL, seed=seed + 20_000)
            runs[name].append((mc, exact_value(P, R, tar, exp, g).value_mean, params))
    out = {}
    for name, rs in runs.items():
        se2 = np.array([mc.value_se2 for mc, _, _ in rs])
        out[name] = {
            "value": float(np.mean([mc.value_mean for mc, _, _ in rs])),
            "se2": float(np.sqrt(np.sum(se2**2)) / len(rs)),
            "defer": float(np.mean([mc.defer_frequency for mc, _, _ in rs])),
            "exact": float(np.mean([ex for _, ex, _ in rs])),
            "params": [p for _, _, p in rs],
        }
    return out


def test_sweep_and_report_print_the_recomputed_figures(tmp_path, capsys):
    results = tmp_path / "results.jsonl"
    argv = ["sweep", "--env", "synthetic", "--seeds", str(len(SEEDS)), "--methods", *METHODS]
    assert main([*argv, "--results", str(results), *FLAGS.split(), "--quiet"]) == 0
    printed = parse_table(capsys.readouterr().out)
    assert set(printed) == set(METHODS)
    assert_paper_columns(printed, "synthetic")
    expected = _recomputed()
    for name, exp in expected.items():
        row = printed[name]
        assert_row(row, exp["value"], exp["se2"], None if name in ("target", "expert") else exp["defer"], exp["exact"])
        assert row.seeds == len(SEEDS)
        assert row.params in {params_text(p) for p in exp["params"]}, name  # the most frequent best point
    assert printed["target"].score == -1.793 and printed["expert"].score == 5.495  # the true model's values
    # The SLTD figures are not the base policies' (a broken fit would print one of those).
    assert 0 < printed["SLTD"].defer < 1 and printed["SLTD"].score > printed["expert"].score
    # `sltd report` reads the same rows back and prints the same table.
    assert main(["report", "--results", str(results)]) == 0
    assert parse_table(capsys.readouterr().out) == printed
