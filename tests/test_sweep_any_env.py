"""``sltd sweep`` on a Gymnasium env outside sltd (FrozenLake-v1) and on a dataset alone.

Oracles: the exact-ranked best point's exact value against :func:`agents.exact_value` on
the same rule, refitted here on the same data (and against the best of every grid point's
exact value, and the Monte-Carlo figure of the same row); the identifiable share against a
plain-loop count of visits; the data-only sweep's rows against :func:`agents.ope.estimate`
called directly. Budgets are tiny (K = 5, B = 1, 100 episodes, one seed).
"""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest

from agents import EpisodeDataset, collect, exact_value
from agents.cli import main
from agents.experiments.backends import run_sweep
from agents.experiments.ope_sweep import read_ope_sweep
from agents.experiments.registry import DEFAULT_METHODS, fit_method_grid, make_agent
from agents.experiments.results import load_results
from agents.experiments.tasks import (
    TaskConfig,
    make_task_env,
    make_tasks,
    run_task,
    sink_identifiable_share,
)
from agents.identifiability import identifiability
from agents.ope import estimate
from sltd_envs.core import tabular_model
from sltd_envs.core.policies import TabularPolicy, epsilon_soft

T, S, A = 100, 16, 4  #: FrozenLake-v1: max_episode_steps, states, actions
BUDGET = ["--samples", "5", "--bootstraps", "1", "--eval-episodes", "50", "--screen-episodes", "20", "--seeds", "1"]
CONFIG = TaskConfig(n_samples=5, n_bootstraps=1, n_eval=50, n_screen=20)
METHODS = ["SLTD-stationary", "target", "expert"]


@pytest.fixture(scope="module")
def tables() -> tuple[np.ndarray, np.ndarray]:
    """(S, A) target and expert of FrozenLake: ε-soft value iteration, and a copy wrong in 6 states."""
    P, R, _ = tabular_model(gym.make("FrozenLake-v1"), T)
    P1, R1 = np.asarray(P[0]), np.asarray(R[0])
    V = np.zeros(P1.shape[0])
    for _ in range(500):
        V = (R1 + 0.99 * P1 @ V).max(axis=1)
    greedy = (R1 + 0.99 * P1 @ V).argmax(axis=1)[:S]
    wrong = greedy.copy()
    cells = np.random.default_rng(1).choice(S, 6, replace=False)
    wrong[cells] = (wrong[cells] + 1) % A
    return epsilon_soft(wrong, 0.2, A), epsilon_soft(greedy, 0.2, A)


@pytest.fixture
def files(tmp_path, tables) -> dict[str, str]:
    target, expert = tables
    paths = {"target": str(tmp_path / "target.npz"), "expert": str(tmp_path / "expert.npz")}
    np.savez(paths["target"], table=target)
    np.savez(paths["expert"], expert)  # a single unnamed array, as sltd collect reads it
    return paths


def _pol(files: dict[str, str]) -> list[str]:
    return ["--target", files["target"], "--expert", files["expert"]]


def _sweep(files, results, *extra: str) -> int:
    argv = ["sweep", "--env", "FrozenLake-v1", *_pol(files), "--methods", *METHODS, *BUDGET]
    return main([*argv, "--results", str(results), "--quiet", *extra])


def test_frozenlake_sweep_resumes_and_refuses_a_changed_policy_file(files, tmp_path, capsys):
    results = tmp_path / "r.jsonl"
    assert _sweep(files, results) == 0
    out = capsys.readouterr().out
    assert "== FrozenLake-v1" in out and "grid ranked exact" in out
    header = next(line for line in out.splitlines() if line.startswith("method"))
    assert "paper" not in header  # no paper to compare with off sltd
    rows = load_results(results)
    assert {r["method"] for r in rows} == set(METHODS)
    assert {r["stage"] for r in rows} == {"screen", "final"}  # no "paper" rows off sltd
    assert {r["screen"] for r in rows if r["stage"] == "screen"} == {"exact"}
    final = [r for r in rows if r["stage"] == "final"]
    assert all(r["exact"] is not None and r["n_episodes"] == 50 for r in final)
    pinned = final[0]["config"]["policies"]
    assert pinned["target"]["path"] == files["target"]
    assert len(pinned["expert"]["sha256"]) == 64
    assert final[0]["config"]["logging_policy"] == "expert" and final[0]["config"]["env_id"] == "FrozenLake-v1"

    # The same configuration: every task is reused, nothing is appended.
    before = results.read_text()
    assert _sweep(files, results) == 0
    assert "resuming: 3 of 3 tasks already done" in capsys.readouterr().err
    assert results.read_text() == before

    # Another target in the same file: its content hash differs, the old results are refused.
    target = np.load(files["target"])["table"]
    np.savez(files["target"], table=np.roll(target, 1, axis=1))
    with pytest.raises(SystemExit, match=r"another configuration: policies\.target\.sha256 is '[0-9a-f]{64}' there"):
        _sweep(files, results)
    assert results.read_text() == before
    assert _sweep(files, results, "--rerun") == 0  # recomputed under the new hash
    new = {r["config_hash"] for r in load_results(results)}
    assert new.isdisjoint({r["config_hash"] for r in rows})
    capsys.readouterr()
    assert main(["report", "--results", str(results)]) == 0
    table = capsys.readouterr().out
    assert "== FrozenLake-v1" in table and "exact" in table.splitlines()[1]


def test_exact_ranked_best_point_against_exact_value_and_monte_carlo(files, tables, tmp_path):
    results = tmp_path / "r.jsonl"
    assert _sweep(files, results) == 0
    rows = load_results(results)
    env = gym.make("FrozenLake-v1")
    P, R, p0 = tabular_model(env, T)
    tar, exp = (TabularPolicy.stationary(t, T) for t in tables)
    # The batch data and the fit, redone here as the task does them (data seed 0, expert logging).
    data = collect(env, exp, n_episodes=100, seed=0)
    for method in METHODS:
        final = next(r for r in rows if r["method"] == method and r["stage"] == "final")
        screen = [r for r in rows if r["method"] == method and r["stage"] == "screen"]
        fitted = fit_method_grid(
            make_agent(method, n_samples=5, n_bootstraps=1, seed=0), data, tar, exp,
            costs=CONFIG.costs, thresholds=CONFIG.thresholds, alphas=CONFIG.alphas,
        )  # fmt: skip
        truth = [exact_value(P, R, tar, exp, g, p0).value_mean for _, g in fitted]
        # Every screened point's exact value, and the chosen one's, are exact_value's.
        np.testing.assert_allclose([r["exact"]["value"] for r in screen], truth, rtol=0, atol=1e-12)
        chosen = next(g for p, g in fitted if p == final["params"])
        assert final["exact"]["value"] == pytest.approx(exact_value(P, R, tar, exp, chosen, p0).value_mean, abs=1e-12)
        assert final["exact"]["value"] == pytest.approx(max(truth), abs=1e-12)  # the best of the grid
        np.testing.assert_allclose(final["probabilities"], chosen.probabilities.round(4))
        # The reported Monte-Carlo figure (50 episodes) agrees with the exact value.
        assert abs(final["value_mean"] - final["exact"]["value"]) <= 2 * final["value_se2"] + 0.05
    # Never-defer needs no fit: its exact value is the target's.
    target_row = next(r for r in rows if r["method"] == "target" and r["stage"] == "final")
    never = exact_value(P, R, tar, exp, np.zeros((T, S)), p0)
    assert target_row["exact"]["value"] == pytest.approx(never.value_mean, abs=1e-12)


def test_identifiable_share_against_a_plain_loop_count(files, tables):
    """The exact (sink-aware) share of visits in identified cells, against counted visits."""
    [task] = make_tasks(["FrozenLake-v1"], [0], ["target"], CONFIG, **files)
    final = run_task(task)[-1]
    env = make_task_env(task)
    tar, exp = (TabularPolicy.stationary(t, T) for t in tables)
    mask = identifiability(collect(env, exp, n_episodes=100, seed=0), tar)
    never = make_agent("target").policy(tar)
    share = sink_identifiable_share(tabular_model(env, T), tar, exp, never, mask)
    assert final["identifiable"] == pytest.approx(share, abs=1e-12)
    rng = np.random.default_rng(5)
    hits = steps = 0
    for ep in range(2000):
        s, _ = env.reset(seed=100 + ep)
        for t in range(T):
            hits, steps = hits + bool(mask[t, s]), steps + 1
            s, _, terminated, truncated, _ = env.step(int(rng.choice(A, p=tar.table[t, s])))
            if terminated or truncated:
                break
    assert abs(hits / steps - share) < 0.03


def test_the_worker_refuses_a_policy_file_changed_after_planning(files):
    [task] = make_tasks(["FrozenLake-v1"], [0], ["expert"], CONFIG, **files)
    np.savez(files["expert"], np.full((S, A), 1.0 / A))
    with pytest.raises(ValueError, match=r"the expert policy file .*expert\.npz changed since the sweep was planned"):
        run_task(task)


def test_process_backend_loads_the_policies_in_the_worker(files, tmp_path):
    tasks = make_tasks(["FrozenLake-v1"], [0], ["expert"], CONFIG, **files)
    local = run_sweep(tasks, tmp_path / "local.jsonl", progress=False)
    pooled = run_sweep(tasks, tmp_path / "pool.jsonl", backend="process", workers=1, progress=False)
    assert json.dumps(local, sort_keys=True) == json.dumps(pooled, sort_keys=True)


def test_task_identity_of_an_outside_env(files):
    """Env keywords and policy hashes are part of the identity; the sltd envs' identities have neither."""
    [plain] = make_tasks(["FrozenLake-v1"], [0], ["target"], CONFIG, **files)
    [dry] = make_tasks(["FrozenLake-v1"], [0], ["target"], CONFIG, **files, env_kwargs={"is_slippery": False})
    assert dry.identity["env_kwargs"] == {"is_slippery": False} and plain.identity["env_kwargs"] == {}
    assert dry.config_hash != plain.config_hash
    assert make_task_env(dry).spec.kwargs["is_slippery"] is False
    [sltd] = make_tasks(["synthetic"], [0], ["target"], CONFIG)
    assert sltd.outside is None and "policies" not in sltd.identity
    # The default method list excludes nothing on an env outside sltd.
    tasks = make_tasks(["FrozenLake-v1"], [0], list(DEFAULT_METHODS), CONFIG, **files)
    assert [t.method for t in tasks] == list(DEFAULT_METHODS)


def _table(tmp_path, name, shape):
    path = tmp_path / name
    np.savez(path, table=np.full(shape, 1.0 / shape[-1]))
    return str(path)


@pytest.mark.parametrize(
    ("argv", "match"),
    [
        (lambda f, p: ["--env", "CartPole-v1", *_pol(f)], "CartPole-v1 has a Box observation space; the sweep's"),
        (
            lambda f, p: ["--env", "FrozenLake-v1"],
            "FrozenLake-v1 is not an sltd env and ships no policies: pass the target and the expert policy",
        ),  # fmt: skip
        (lambda f, p: ["--env", "FrozenLake-v1", "--target", f["target"]], "pass the expert policy as an .npz"),
        (lambda f, p: ["--env", "Nope-v0", *_pol(f)], "unknown or unavailable env 'Nope-v0'"),
        (
            lambda f, p: ["--env", "FrozenLake-v1", "FrozenLake8x8-v1", *_pol(f)],
            "a sweep runs one env outside sltd, on its own",
        ),  # fmt: skip
        (lambda f, p: ["--env", "synthetic", "FrozenLake-v1", *_pol(f)], "a sweep runs one env outside sltd"),
        (lambda f, p: ["--env", "synthetic", *_pol(f)], r"target and expert are for an env outside sltd; the sltd"),
        (lambda f, p: ["--env", "synthetic", "--env-kwargs", "{}"], "env_kwargs are for an env outside sltd"),
        (
            lambda f, p: ["--env", "FrozenLake-v1", *_pol(f), "--methods", "ContinuousSLTD"],
            "ContinuousSLTD plans over the grid cells of an env with Box observations",
        ),  # fmt: skip
        (
            lambda f, p: ["--env", "FrozenLake-v1", *_pol(f), "--methods", "OnlineDeferral"],
            "no batch method of a sweep",
        ),  # fmt: skip
        (lambda f, p: ["--env", "FrozenLake-v1", *_pol(f), "--methods", "SLTD-fancy"], "unknown method 'SLTD-fancy'"),
        (
            lambda f, p: [
                "--env",
                "FrozenLake-v1",
                "--target",
                _table(p, "t50.npz", (50, S, A)),
                "--expert",
                f["expert"],
            ],
            "the target policy .* covers 50 steps but the env runs up to 100",
        ),  # fmt: skip
        (
            lambda f, p: [
                "--env",
                "FrozenLake-v1",
                "--target",
                f["target"],
                "--expert",
                _table(p, "e.npz", (150, S, A)),
            ],
            "the expert policy .* covers 150 steps but FrozenLake-v1 runs 100",
        ),  # fmt: skip
        (
            lambda f, p: ["--env", "FrozenLake-v1", "--target", _table(p, "t10.npz", (10, A)), "--expert", f["expert"]],
            "is a table over 10 states and 4 actions, but FrozenLake-v1 has 16 states",
        ),  # fmt: skip
        (
            lambda f, p: ["--env", "FrozenLake-v1", "--data", "d.npz", *_pol(f)],
            "--data ranks every grid point by "
            "off-policy evaluation on the logged data alone, --env on a simulator: pass one of them",
        ),  # fmt: skip
        (
            lambda f, p: ["--data", "d.npz", "--target", f["target"]],
            "a --data sweep has no env to take policies from: pass --expert",
        ),  # fmt: skip
        (
            lambda f, p: ["--data", "d.npz", *_pol(f), "--backend", "process", "--episodes", "5"],
            "--episodes, --backend/--workers/--address/--rerun apply to sweeps on an env; a --data sweep makes no env",
        ),
        (
            lambda f, p: ["--env", "FrozenLake-v1", *_pol(f), "--by", "wdr"],
            "--by rank by off-policy evaluation: they apply to --data sweeps only",
        ),  # fmt: skip
    ],
)
def test_sweep_errors(argv, match, files, tmp_path):
    args = argv(files, tmp_path)
    args += ["--results", str(tmp_path / "r.jsonl"), "--quiet", *([] if "--data" in args else BUDGET)]
    with pytest.raises(SystemExit, match=match):
        main(["sweep", *args])
    assert not (tmp_path / "r.jsonl").exists()  # refused before anything ran


def test_library_errors(files, tmp_path):
    with pytest.raises(ValueError, match="FrozenLake-v1 is not an sltd env and ships no policies"):
        make_tasks(["FrozenLake-v1"], [0], ["target"], CONFIG)
    with pytest.raises(ValueError, match="the env keywords must be a JSON object"):
        make_tasks(["FrozenLake-v1"], [0], ["target"], CONFIG, **files, env_kwargs=["is_slippery"])
    np.savez(tmp_path / "two.npz", a=np.eye(4), b=np.eye(4))
    with pytest.raises(ValueError, match=r"expected an array named 'table' \(or a single array\), found \['a', 'b'\]"):
        make_tasks(["FrozenLake-v1"], [0], ["target"], CONFIG, target=str(tmp_path / "two.npz"), expert=files["expert"])
    with pytest.raises(FileNotFoundError):
        make_tasks(["FrozenLake-v1"], [0], ["target"], CONFIG, target="missing.npz", expert=files["expert"])
    with pytest.raises(SystemExit) as err:  # argparse: not a JSON object
        main(["sweep", "--env", "FrozenLake-v1", "--env-kwargs", "[1]"])
    assert err.value.code == 2


def test_data_only_sweep_ranks_by_ope(files, tables, tmp_path, capsys):
    data_path = str(tmp_path / "d.npz")
    assert main(["collect", "--env", "FrozenLake-v1", "--episodes", "200", "--out", data_path, *_pol(files)]) == 0
    out_path = tmp_path / "ope.json"
    argv = ["sweep", "--data", data_path, *_pol(files), "--methods", *METHODS, "--samples", "5", "--bootstraps", "1"]
    capsys.readouterr()
    assert main([*argv, "--resamples", "100", "--results", str(out_path)]) == 0
    out = capsys.readouterr().out
    assert "200 episodes, ranked by dr on the lower 95% bound (100 resamples)" in out
    assert "no true value is claimed" in out
    res = read_ope_sweep(str(out_path))
    assert res["format_version"] == 1 and res["config"]["by"] == "dr" and res["config"]["criterion"] == "low"
    assert {r["screen"] for r in res["rows"]} == {"ope"}
    assert not any("exact" in r or "value_mean" in r for r in res["rows"])  # no true or Monte-Carlo value
    finals = {r["method"]: r for r in res["rows"] if r["stage"] == "final"}
    assert set(finals) == set(METHODS)
    data = EpisodeDataset.load(data_path)
    tar, exp = (TabularPolicy.stationary(t, T) for t in tables)
    # Never-defer, estimated directly: the sweep's row is agents.ope.estimate's.
    direct = estimate(data, tar, exp, np.zeros((T, S)), method="dr", seed=0, n_boot=100)
    assert (finals["target"]["value"], finals["target"]["low"], finals["target"]["high"]) == pytest.approx(
        (direct.value, direct.low, direct.high), abs=1e-12
    )
    for method, final in finals.items():  # each method's point is its grid's best lower bound
        lows = [r["low"] for r in res["rows"] if r["method"] == method and r["stage"] == "screen"]
        assert final["low"] == max(lows)
    best = max(finals.values(), key=lambda r: (r["low"], r["value"]))
    starred = next(line for line in out.splitlines() if line.startswith("*"))
    assert best["method"] in starred
    # A policy over another horizon than the data's is refused.
    with pytest.raises(SystemExit, match="the target policy .* covers 50 steps but the env runs up to 100"):
        main(["sweep", "--data", data_path, "--target", _table(tmp_path, "t50.npz", (50, S, A)), "--expert",
              files["expert"], "--results", str(tmp_path / "x.json")])  # fmt: skip
    (tmp_path / "bad.json").write_text("{}")
    with pytest.raises(ValueError, match="not an sltd sweep --data result"):
        read_ope_sweep(str(tmp_path / "bad.json"))


@pytest.mark.slow
def test_every_default_method_runs_on_frozenlake(files, tmp_path):
    """The whole default list on FrozenLake (about a minute): nothing is left out, every task completes."""
    argv = ["sweep", "--env", "FrozenLake-v1", *_pol(files), *BUDGET, "--results", str(tmp_path / "r.jsonl")]
    assert main([*argv, "--quiet"]) == 0
    finals = [r for r in load_results(tmp_path / "r.jsonl") if r["stage"] == "final"]
    assert sorted(r["method"] for r in finals) == sorted(DEFAULT_METHODS)


def test_an_env_whose_table_does_not_describe_it_is_screened_by_monte_carlo(tmp_path, capsys):
    """Taxi with a fickle passenger: env.unwrapped.P is not its dynamics, so the grid is screened by Monte-Carlo."""
    from agents.experiments.tasks import outside_screening

    taxi = "Taxi-v4" if "Taxi-v4" in gym.envs.registry else "Taxi-v3"  # gymnasium >= 1.4 names it v4
    assert outside_screening(taxi, '{"max_episode_steps": 20}') == "exact"
    uniform = np.full((500, 6), 1.0 / 6)
    np.savez(tmp_path / "t.npz", table=uniform)
    np.savez(tmp_path / "e.npz", table=uniform)
    argv = ["sweep", "--env", taxi, "--target", str(tmp_path / "t.npz"), "--expert", str(tmp_path / "e.npz")]
    kwargs = json.dumps({"fickle_passenger": True, "max_episode_steps": 20})
    extra = ["--env-kwargs", kwargs, "--methods", "target", "expert", "--episodes", "20", *BUDGET, "--quiet"]
    assert main([*argv, *extra, "--results", str(tmp_path / "r.jsonl")]) == 0
    assert "grid ranked mc" in capsys.readouterr().out
    rows = load_results(tmp_path / "r.jsonl")
    assert {r["screen"] for r in rows if r["stage"] == "screen"} == {"mc"}
    assert all(r["exact"] is None for r in rows) and {r["n_episodes"] for r in rows if r["stage"] == "screen"} == {20}
    assert all(r["identifiable"] is None for r in rows if r["stage"] == "final")  # no model to count visits on
    assert rows[-1]["config"]["env_kwargs"] == {"fickle_passenger": True, "max_episode_steps": 20}
