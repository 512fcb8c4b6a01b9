"""Sweeps (backends, resume after a kill), reports, figures and the sltd command line."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from agents.cli import main
from agents.experiments.backends import run_sweep
from agents.experiments.report import format_table, summarize
from agents.experiments.results import load_results
from agents.experiments.tasks import TaskConfig, make_tasks

BUDGET = {"n_episodes": 60, "n_samples": 6, "n_bootstraps": 2, "n_eval": 50, "n_screen": 20}
TINY = TaskConfig(**BUDGET, costs=(0.0, 0.5), thresholds=(0.2, 0.6), alphas=(1.0,))
METHODS = ["SLTD", "SLTD (K=1)", "target", "expert"]
#: The TINY budget as command-line flags.
TINY_FLAGS = "--episodes 60 --samples 6 --bootstraps 2 --eval-episodes 50 --screen-episodes 20 --quiet".split()


def canonical(rows):
    return sorted(json.dumps(r, sort_keys=True) for r in rows)


@pytest.fixture(scope="module")
def local_rows(tmp_path_factory):
    path = tmp_path_factory.mktemp("sweep") / "results.jsonl"
    tasks = make_tasks(["synthetic"], [0, 1], METHODS, TINY)
    return run_sweep(tasks, path, progress=False)


def test_local_sweep_rows(local_rows):
    tasks = {r["task"] for r in local_rows}
    assert len(tasks) == 8
    finals = [r for r in local_rows if r["stage"] == "final"]
    assert len(finals) == 8
    sltd = [r for r in local_rows if r["method"] == "SLTD" and r["stage"] == "screen"]
    assert len(sltd) == 2 * 4  # 2 seeds x (2 costs x 2 thresholds)
    summary = summarize(local_rows)
    table = format_table(summary["synthetic"], "synthetic")
    for name in METHODS:
        assert name in table
    assert summary["synthetic"]["target"].exact.value_mean == pytest.approx(-1.793, abs=1e-3)


def test_process_backend_matches_local(local_rows, tmp_path):
    tasks = make_tasks(["synthetic"], [0, 1], METHODS, TINY)
    rows = run_sweep(tasks, tmp_path / "r.jsonl", backend="process", workers=2, progress=False)
    assert canonical(rows) == canonical(local_rows)


def test_ray_backend_matches_local(local_rows, tmp_path, monkeypatch):
    ray = pytest.importorskip("ray")
    import shutil
    import tempfile

    short = tempfile.mkdtemp(prefix="ray", dir="/tmp")  # Ray's socket paths must stay under 108 bytes
    monkeypatch.setenv("RAY_TMPDIR", short)
    monkeypatch.setenv("HOME", str(tmp_path))  # ~/.ray state (an auth token) goes to a temp dir
    tasks = make_tasks(["synthetic"], [1], ["SLTD", "target"], TINY)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, _temp_dir=short)
    try:
        rows = run_sweep(tasks, tmp_path / "r.jsonl", backend="ray", progress=False)
    finally:
        ray.shutdown()
        shutil.rmtree(short, ignore_errors=True)
    expected = [r for r in local_rows if r["task"] in {t.key for t in tasks}]
    assert canonical(rows) == canonical(expected)


def test_killed_sweep_resumes_without_loss_or_duplicates(local_rows, tmp_path):
    path = tmp_path / "results.jsonl"
    cmd = [sys.executable, "-m", "agents.cli", "sweep", *"--env synthetic --seeds 4 --methods".split(), *METHODS]
    cmd += ["--results", str(path), *TINY_FLAGS]
    # The CLI sweeps the paper's full grid; resume with the same grid in-process below.
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.time() + 240
    while time.time() < deadline and proc.poll() is None:
        if path.exists() and len({r["task"] for r in load_results(path)}) >= 2:
            break
        time.sleep(0.02)
    assert proc.poll() is None, f"the sweep ended before it could be killed: {proc.stderr.read().decode()[-2000:]}"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    done_before = {r["task"] for r in load_results(path)}
    # 16 tasks: enough left undone when the kill lands, even on a quiet machine.
    assert 2 <= len(done_before) < 16
    with open(path, "a") as fh:  # a torn write, as a kill in mid-append leaves it
        fh.write('{"task": "synthetic|1|SLTD", "stage": "scr')
    tasks = make_tasks(["synthetic"], [0, 1, 2, 3], METHODS, TaskConfig(**BUDGET))
    rows = run_sweep(tasks, path, progress=False)
    reference = run_sweep(tasks, tmp_path / "reference.jsonl", progress=False)
    assert canonical(rows) == canonical(reference)
    lines = path.read_text().splitlines()
    assert len(lines) == len(reference)  # nothing duplicated, the torn line is gone


def test_load_results_errors(local_rows, tmp_path):
    path = tmp_path / "bad.jsonl"
    path.write_text(json.dumps(local_rows[0]) + "\nnot json\n" + json.dumps(local_rows[1]) + "\n")
    with pytest.raises(ValueError, match=r"bad.jsonl:2 is not valid JSON"):
        load_results(path)
    path.write_text('{"format_version": 99, "task": "a", "n_rows": 1}\n')
    with pytest.raises(ValueError, match=r"bad.jsonl:1 has format version 99; this sltd reads version 3 only"):
        load_results(path)
    path.write_text('{"format_version": 1, "task": "a", "n_rows": 1}\n')  # written by sltd 0.1
    with pytest.raises(ValueError, match=r"format version 1 \(rows without a configuration hash"):
        load_results(path)
    assert load_results(tmp_path / "missing.jsonl") == []
    with pytest.raises(ValueError, match="unknown method"):
        make_tasks(["synthetic"], [0], ["nope"], TINY)
    with pytest.raises(ValueError, match="unknown or unavailable env"):
        make_tasks(["mars"], [0], ["SLTD"], TINY)


def test_cli_help_and_errors(capsys):
    for sub in ([], ["collect"], ["fit"], ["evaluate"], ["sweep"], ["report"], ["reproduce"]):
        with pytest.raises(SystemExit) as exc:
            main([*sub, "--help"])
        assert exc.value.code == 0
    with pytest.raises(SystemExit) as exc:
        main(["collect", "--env", "mars", "--out", "x"])
    assert exc.value.code == 2
    assert "unknown or unavailable env" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main(["collect", "--env", "synthetic", "--episodes", "-3", "--out", "x"])
    assert exc.value.code == 2
    assert "positive" in capsys.readouterr().err
    with pytest.raises(SystemExit, match="unknown or unavailable env"):
        main(["reproduce", "--env", "mars"])


def test_cli_pipeline(tmp_path, capsys):
    data, policy = tmp_path / "d.npz", tmp_path / "g.npz"
    assert main(["collect", "--env", "synthetic", "--episodes", "80", "--seed", "1", "--out", str(data)]) == 0
    fit = "--env synthetic --method SLTD --cost 0.2 --threshold 0.4 --samples 10 --bootstraps 2".split()
    assert main(["fit", "--data", str(data), *fit, "--out", str(policy)]) == 0
    assert main(["evaluate", "--env", "synthetic", "--policy", str(policy), "--episodes", "200"]) == 0
    out = capsys.readouterr().out
    assert "Monte-Carlo (200 episodes)" in out and "exact: value" in out
    with pytest.raises(SystemExit, match="unknown method"):
        main(["fit", "--data", str(data), "--env", "synthetic", "--method", "nope", "--out", str(policy)])


def test_cli_reproduce_and_report(tmp_path, capsys):
    out = tmp_path / "repro"
    assert main(["reproduce", "--env", "synthetic", "--out", str(out), "--seeds", "1", *TINY_FLAGS]) == 0
    text = capsys.readouterr().out
    assert "== synthetic" in text and "paper" in text and "8.029" in text
    for name in ("tradeoff", "deferral_maps", "trajectories"):
        png = out / "figures" / f"synthetic_{name}.png"
        assert png.exists() and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (out / "table.md").exists()
    assert main(["report", "--results", str(out / "results.jsonl"), "--figures", str(tmp_path / "f")]) == 0
    assert Path(tmp_path / "f" / "synthetic_tradeoff.png").exists()
    with pytest.raises(SystemExit, match="no complete results"):
        main(["report", "--results", str(tmp_path / "none.jsonl")])


@pytest.mark.parametrize("vector", [True, False])
def test_rollouts_match_exact_value(vector):
    import gymnasium as gym
    import numpy as np

    from agents import DeferralPolicy, exact_value
    from agents.experiments.trajectories import rollouts
    from sltd_envs.synthetic import SyntheticEnv

    env = gym.make("sltd/Synthetic-v0") if vector else SyntheticEnv()
    u = env.unwrapped
    g = np.zeros((15, 8))
    g[:, 2:5] = 1
    policy = DeferralPolicy(g)
    if not vector:  # a bare env has no spec, so the plain loop runs
        assert env.spec is None
    run = rollouts(env, u.target_policy, u.expert_policy, policy, n_episodes=1500, seed=4)
    returns = run["rewards"].sum(axis=1)
    exact = exact_value(*u.transition_model(), u.target_policy, u.expert_policy, policy)
    assert abs(returns.mean() - exact.value_mean) < 3.5 * returns.std() / np.sqrt(len(returns))
    assert abs(run["deferred"].sum() / run["alive"].sum() - exact.defer_frequency) < 0.03
    assert run["alive"].all()  # the synthetic env never terminates early


def test_mle_screening_on_hiv_grid():
    """Envs without a true model are screened on a fitted MLE model, then evaluated by MC."""
    from agents.experiments.tasks import Task, run_task

    cfg = TaskConfig(n_episodes=8, n_samples=4, n_bootstraps=1, n_eval=8, n_model=12, costs=(0.5,), thresholds=(0.4,))
    rows = run_task(Task("hiv1", 0, "SLTD", cfg))
    # (0.5, 0.4) is also the paper's best point for SLTD on HIV Case I: a "paper" row.
    assert [r["stage"] for r in rows] == ["screen", "paper", "final"]
    assert rows[0]["screen"] == "mle" and rows[0]["exact"] is None
    assert rows[-1]["n_episodes"] == 8 and len(rows[-1]["returns"]) == 8
    assert rows[1]["params"] == {"c": 0.5, "tau": 0.4} and rows[1]["returns"] == rows[-1]["returns"]
    assert "returns" not in rows[0]


def test_selection_and_reporting_seeds_are_disjoint():
    from agents.experiments.tasks import check_seeds, make_tasks, task_seeds

    seeds = range(5)
    screen = {task_seeds(s)["screen"] for s in seeds} | set(seeds)
    assert screen.isdisjoint({task_seeds(s)["report"] for s in seeds})
    with pytest.raises(ValueError, match=r"sweep seeds must lie in \[0, 10000\), got \[10000\]"):
        check_seeds([0, 10_000])
    with pytest.raises(ValueError, match="sweep seeds must lie"):
        make_tasks(["synthetic"], [-1], ["target"], TaskConfig())


def test_mc_ranking_refuses_one_seed_for_selection_and_report():
    import gymnasium as gym

    from agents.experiments.ranking import Ranking, select

    env = gym.make("sltd/Synthetic-v0")
    u = env.unwrapped
    from agents import DeferralPolicy

    rule = DeferralPolicy.never(15, 8)
    with pytest.raises(ValueError, match="distinct seeds, both are 3"):
        select(env, u.target_policy, u.expert_policy, [rule], Ranking("mc", None, 10, 3, 1, 10, 3))


def test_pick_best_breaks_ties_by_value_then_deferral_then_grid_order():
    from agents import EvalResult
    from agents.experiments.ranking import pick_best

    scores = [EvalResult(1.0, 0, 0.5), EvalResult(2.0, 0, 0.6), EvalResult(2.0, 0, 0.2), EvalResult(2.0, 0, 0.2)]
    assert pick_best(scores, lambda i: scores[i]) == (2, scores[2])
    # Finalists: the best three by score (2, 3, 1) are re-evaluated and the best final evaluation
    # wins; equal finals go to the better-scored point.
    finals = {1: EvalResult(3.0, 0, 0.6), 2: EvalResult(1.0, 0, 0.2), 3: EvalResult(3.0, 0, 0.6)}
    assert pick_best(scores, finals.__getitem__, n_finalists=3) == (3, finals[3])


def test_registry_fits_every_method_on_its_grid():
    import gymnasium as gym

    from agents import collect
    from agents.experiments.ranking import score
    from agents.experiments.registry import fit_method_grid, make_agent

    env = gym.make("sltd/Synthetic-v0")
    u = env.unwrapped
    data = collect(env, u.expert_policy, 60, seed=0)
    grid = {"costs": (0.0, 0.5), "thresholds": (0.2,), "alphas": (0.0, 1.0)}
    keys = {}
    for method in ("SLTD (K=1)", "Mozannar", "Madras", "expert"):
        fitted = fit_method_grid(
            make_agent(method, n_bootstraps=1, seed=0), data, u.target_policy, u.expert_policy, **grid
        )
        keys[method] = [tuple(params) for params, _ in fitted]
        assert len(score(env, u.target_policy, u.expert_policy, [g for _, g in fitted], "exact")) == len(fitted)
    assert keys == {
        "SLTD (K=1)": [("c", "tau")] * 2,
        "Mozannar": [("c", "alpha")] * 4,
        "Madras": [("c",)] * 2,
        "expert": [()],
    }
    with pytest.raises(ValueError, match="how must be one of"):
        score(env, u.target_policy, u.expert_policy, [], "best")
    with pytest.raises(ValueError, match="needs model"):
        score(env, u.target_policy, u.expert_policy, [], "mle")


# -- Issue 14, item 1: results never go stale -------------------------------------------------------------------

#: A quick sweep (no fitting) at the TINY budget, as command-line arguments.
QUICK = [*"sweep --env synthetic --seeds 1 --methods target expert".split(), *TINY_FLAGS]


@pytest.fixture(scope="module")
def quick_file(tmp_path_factory):
    """The results of QUICK: two complete tasks."""
    path = tmp_path_factory.mktemp("quick") / "results.jsonl"
    assert main([*QUICK, "--results", str(path)]) == 0
    return path


def _copy(src: Path, dst: Path) -> Path:
    dst.write_text(src.read_text())
    return dst


@pytest.mark.parametrize(
    ("flag", "value", "field", "old"),
    [
        ("--samples", "7", "n_samples", 6),
        ("--bootstraps", "3", "n_bootstraps", 2),
        ("--episodes", "61", "n_episodes", 60),
        ("--eval-episodes", "51", "n_eval", 50),
        ("--screen-episodes", "21", "n_screen", 20),
    ],
)
def test_sweep_refuses_results_of_another_configuration(quick_file, tmp_path, capsys, flag, value, field, old):
    path = _copy(quick_file, tmp_path / "r.jsonl")
    before = path.read_text()
    argv = [*QUICK, flag, value, "--results", str(path)]  # the later flag wins
    with pytest.raises(SystemExit, match=rf"holds task synthetic\|0\|\w+ and 1 more tasks .*: {field} is {old} there"):
        main(argv)
    assert path.read_text() == before  # refused before anything ran or was rewritten
    # --rerun recomputes both tasks under the new configuration, replacing their rows.
    assert main([*argv, "--rerun"]) == 0
    rows = load_results(path)
    assert len(rows) == len(before.splitlines())
    finals = [r for r in rows if r["stage"] == "final"]
    assert sorted(r["method"] for r in finals) == ["expert", "target"]
    assert {r["config"][field] for r in finals} == {int(value)}
    assert "resuming" not in capsys.readouterr().err  # nothing was reused


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"costs": (0.0, 0.4)}, "costs"),
        ({"n_finalists": 2}, "n_finalists"),
        ({"n_model": 10}, "n_model"),
        ("version", "version"),
    ],
    ids=["grid", "finalists", "model rollouts", "library version"],
)
def test_run_sweep_refuses_another_grid_budget_or_version(local_rows, tmp_path, monkeypatch, change, field):
    import dataclasses

    import sltd_envs

    path = tmp_path / "r.jsonl"
    path.write_text("".join(json.dumps(r) + "\n" for r in local_rows))
    cfg = TINY
    if change == "version":
        monkeypatch.setattr(sltd_envs, "__version__", "99.0")
    else:
        cfg = dataclasses.replace(TINY, **change)
    tasks = make_tasks(["synthetic"], [0], ["target"], cfg)
    with pytest.raises(ValueError, match=rf"holds task synthetic\|0\|target from a run .*: {field} is"):
        run_sweep(tasks, path, progress=False)
    rows = run_sweep(tasks, path, progress=False, rerun=True)
    assert {r["config_hash"] for r in rows} == {tasks[0].config_hash}
    assert len({r["task"] for r in load_results(path)}) == 8  # the other tasks are kept


def test_resuming_message(quick_file, tmp_path, capsys):
    path = _copy(quick_file, tmp_path / "r.jsonl")
    capsys.readouterr()
    assert main([*QUICK, "--results", str(path)]) == 0
    assert "resuming: 2 of 2 tasks already done" in capsys.readouterr().err
    assert main([*QUICK, "--seeds", "2", "--results", str(path)]) == 0
    assert "resuming: 2 of 4 tasks already done" in capsys.readouterr().err
    assert main([*QUICK, "--results", str(tmp_path / "new.jsonl")]) == 0
    assert "resuming" not in capsys.readouterr().err


def _lines(rows):
    return [json.dumps(r) + "\n" for r in rows]


@pytest.mark.parametrize("how", ["file twice", "task twice", "torn copy then whole", "whole then torn copy"])
def test_a_complete_task_twice_counts_once(local_rows, tmp_path, how):
    path = tmp_path / "r.jsonl"
    one = [r for r in local_rows if r["task"] == "synthetic|1|SLTD"]
    lines = {
        "file twice": _lines(local_rows) * 2,  # two results files concatenated
        "task twice": _lines(local_rows) + _lines(one),  # two sweeps appended one task to one file
        "torn copy then whole": _lines(one[:3]) + _lines(local_rows),
        "whole then torn copy": _lines(local_rows) + _lines(one[:3]),
    }[how]
    path.write_text("".join(lines))
    assert canonical(load_results(path)) == canonical(local_rows)
    summary = summarize(load_results(path))
    assert {m.n_seeds for m in summary["synthetic"].values()} == {2}  # no seed lost, none counted twice
    tasks = make_tasks(["synthetic"], [0, 1], METHODS, TINY)
    assert canonical(run_sweep(tasks, path, progress=False)) == canonical(local_rows)
    assert len(path.read_text().splitlines()) == len(local_rows)  # the repair keeps one copy


# -- Issue 14, item 2: a killed process-pool sweep leaves no orphans ------------------------------------------------


def _proc_stat(pid: int) -> tuple[str, int, str] | None:
    """(state, parent pid, start time) of a live process, from /proc; None once it is gone."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = text[text.rindex(")") + 2 :].split()  # after "pid (comm) "
    return fields[0], int(fields[1]), fields[19]


def _descendants(root: int) -> dict[int, str]:
    """Live descendants of ``root``: pid -> start time (so a reused pid is not taken for the same process)."""
    stats = {int(d.name): _proc_stat(int(d.name)) for d in Path("/proc").iterdir() if d.name.isdigit()}
    found, frontier = {}, {root}
    while frontier:
        frontier = {p for p, st in stats.items() if st and st[1] in frontier and st[0] != "Z" and p not in found}
        found.update({p: stats[p][2] for p in frontier})
    return found


def _alive(pid: int, start: str) -> bool:
    st = _proc_stat(pid)
    return st is not None and st[2] == start and st[0] != "Z"


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads the process table from /proc")
def test_killed_process_sweep_leaves_no_workers_or_resource_tracker(tmp_path):
    path = tmp_path / "results.jsonl"
    cmd = [sys.executable, "-m", "agents.cli", "sweep", *"--env synthetic --seeds 40 --methods SLTD".split()]
    cmd += [*"--backend process --workers 2 --results".split(), str(path), *TINY_FLAGS]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    children: dict[int, str] = {}
    try:
        deadline = time.time() + 240
        # Kill mid-sweep: once a task is done, so the workers are up and in the middle of others.
        while time.time() < deadline and proc.poll() is None:
            if path.exists() and load_results(path):
                children = _descendants(proc.pid)
                if len(children) >= 2:
                    break
            time.sleep(0.05)
        assert proc.poll() is None, f"the sweep ended before it could be killed: {proc.stderr.read().decode()[-2000:]}"
        assert len(children) >= 2, f"expected the two pool workers (and the resource tracker), found {children}"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        deadline = time.time() + 5
        while time.time() < deadline and any(_alive(p, s) for p, s in children.items()):
            time.sleep(0.05)
        survivors = [p for p, s in children.items() if _alive(p, s)]
        assert not survivors, f"the pool's processes {survivors} outlived the killed sweep"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        for p, s in children.items():  # the test's own processes only, each by pid
            if _alive(p, s):
                os.kill(p, signal.SIGKILL)


def test_sensitivity_runs_the_declared_grid(tmp_path):
    from agents.experiments.reproduce import sensitivity, sensitivity_settings

    assert sensitivity_settings("diabetes") == [
        ("batch x0.25", 3, 0.0),
        ("batch x1", 10, 0.0),
        ("batch x4", 40, 0.0),
        ("epsilon 0.1", 10, 0.1),
        ("epsilon 0.3", 10, 0.3),
    ]
    cfg = TaskConfig(n_samples=3, n_bootstraps=1, n_eval=30, costs=(0.0, 1.0), thresholds=(0.0,))
    methods = ("SLTD", "DisagreementDefer", "expert")
    tables = sensitivity(["synthetic"], out=tmp_path, config=cfg, methods=methods, progress=False)
    lines = tables["synthetic"].splitlines()
    assert [line.split()[0] + " " + line.split()[1] for line in lines[3:]] == [
        "batch x0.25",
        "batch x1",
        "batch x4",
        "epsilon 0.1",
        "epsilon 0.3",
    ]
    assert [int(line.split()[2]) for line in lines[3:]] == [250, 1000, 4000, 1000, 1000]
    assert len(list((tmp_path / "sensitivity").glob("synthetic_*.jsonl"))) == 5
    # The epsilon settings log with a mixed policy, recorded in the task's identity.
    from agents.experiments.results import load_results

    rows = load_results(tmp_path / "sensitivity" / "synthetic_epsilon_0p3.jsonl")
    final = next(r for r in rows if r["stage"] == "final")
    assert final["config"]["logging_epsilon"] == 0.3


def test_sensitivity_mixes_a_history_dependent_logging_policy():
    """HIV's clinicians switch on failure; the ε-mix asks them once per step and keeps their memory."""
    import gymnasium as gym

    from agents import collect
    from agents.experiments.tasks import UniformMix, logging_policy

    env = gym.make("sltd/HIV-CaseI-v0", observation="grid")
    mixed = logging_policy(env, 0.3)
    assert isinstance(mixed, UniformMix) and mixed.name.endswith("+uniform(0.3)")
    data = collect(env, mixed, n_episodes=6, seed=0, vectorized=False)
    plain = collect(env, logging_policy(env), n_episodes=6, seed=0, vectorized=False)
    assert data.n_transitions == 6 * 28 and not np.array_equal(data.actions, plain.actions)
    with pytest.raises(ValueError, match=r"logging_epsilon must lie in \[0, 1\], got 1.5"):
        logging_policy(env, 1.5)
