"""The ``sltd`` command line: round trips on every env and observation kind, one-line errors, requirements."""

from __future__ import annotations

import re
import subprocess
import sys

import numpy as np
import pytest
from gymnasium import spaces

from agents import DeferralPolicy, EpisodeDataset, evaluate
from agents.cli import CommandError, build_parser, main
from agents.experiments.registry import check_requirements, env_kwargs, make_env
from agents.sltd import ContinuousSLTD, DiscretizedDeferralPolicy
from sltd_envs.glucose import params

#: Tiny budgets: HIV episodes take about 0.2 s each.
EPISODES, K, B = "3", "2", "1"
SIMGLUCOSE_FIX = "pip install --no-deps simglucose==0.2.11"


def _value(out: str) -> float:
    """The Monte-Carlo value that ``sltd evaluate`` printed."""
    return float(re.search(r"value (-?\d+\.\d+) ±", out).group(1))


@pytest.mark.parametrize(
    ("env", "observation", "space"),
    [
        ("synthetic", None, spaces.Discrete),
        ("diabetes", None, spaces.Discrete),
        ("hiv1", None, spaces.Discrete),  # the sweep's default: the 100-state grid
        ("hiv1", "box", spaces.Box),
        ("hiv2", None, spaces.Discrete),
        ("hiv2", "box", spaces.Box),
    ],
)
def test_collect_fit_evaluate_round_trip(env, observation, space, tmp_path, capsys):
    data_path, policy_path = tmp_path / "d.npz", tmp_path / "g.npz"
    obs = ["--observation", observation] if observation else []
    assert main(["collect", "--env", env, *obs, "--episodes", EPISODES, "--seed", "1", "--out", str(data_path)]) == 0
    data = EpisodeDataset.load(data_path)
    assert isinstance(data.observation_space, space)
    fit = ["--env", env, "--cost", "0.1", "--threshold", "0.4", "--samples", K, "--bootstraps", B, "--seed", "2"]
    assert main(["fit", "--data", str(data_path), *fit, "--out", str(policy_path)]) == 0  # the data's kind
    capsys.readouterr()
    assert main(["evaluate", "--env", env, "--policy", str(policy_path), "--episodes", EPISODES, "--seed", "3"]) == 0
    out = capsys.readouterr().out
    assert f"Monte-Carlo ({EPISODES} episodes)" in out
    assert ("exact: value" in out) == (env == "synthetic")  # the only env with a true tabular model here

    e = make_env(env, observation)
    u = e.unwrapped
    if space is spaces.Box:
        # ContinuousSLTD on the env's discretizer, planning over the grid's cells.
        policy = DiscretizedDeferralPolicy.load(policy_path)
        agent = ContinuousSLTD(
            discretizer=u.discretizer, cost=0.1, threshold=0.4, n_samples=int(K), n_bootstraps=int(B), seed=2
        )
        assert policy == agent.fit(data, u.target_policy.tabular, u.expert_policy.tabular)
    else:
        policy = DeferralPolicy.load(policy_path)
        assert policy.n_states == e.observation_space.n
    # The printed value is the library's for the same env, policy and seed.
    again = evaluate(e, u.target_policy, u.expert_policy, policy, n_episodes=int(EPISODES), seed=3)
    assert _value(out) == pytest.approx(again.value_mean, abs=5e-4)


@pytest.fixture(scope="module")
def hiv_box_data(tmp_path_factory):
    path = tmp_path_factory.mktemp("box") / "d.npz"
    assert main(["collect", "--env", "hiv1", "--observation", "box", "--episodes", "2", "--out", str(path)]) == 0
    return path


def test_fixed_rules_on_box_data_read_box_observations(hiv_box_data, tmp_path, capsys):
    g = tmp_path / "expert.npz"
    assert main(["fit", "--data", str(hiv_box_data), "--env", "hiv1", "--method", "expert", "--out", str(g)]) == 0
    assert DiscretizedDeferralPolicy.load(g).decisions.all()
    capsys.readouterr()
    assert main(["evaluate", "--env", "hiv1", "--policy", str(g), "--episodes", "2"]) == 0
    assert "deferral frequency 1.000" in capsys.readouterr().out


def test_a_grid_policy_evaluates_on_box_observations(tmp_path, capsys):
    """The grid's states are the discretizer's cells, so a grid policy reads Box observations too."""
    data, g = tmp_path / "d.npz", tmp_path / "g.npz"
    assert main(["collect", "--env", "hiv1", "--episodes", "2", "--out", str(data)]) == 0
    assert main(["fit", "--data", str(data), "--env", "hiv1", "--samples", K, "--bootstraps", B, "--out", str(g)]) == 0
    capsys.readouterr()
    assert main(["evaluate", "--env", "hiv1", "--policy", str(g), "--observation", "box", "--episodes", "2"]) == 0
    e = make_env("hiv1", "box")
    u = e.unwrapped
    rule = DiscretizedDeferralPolicy(u.discretizer, DeferralPolicy.load(g).probabilities, threshold=0.5)
    again = evaluate(e, u.target_policy, u.expert_policy, rule, n_episodes=2, seed=0)
    assert _value(capsys.readouterr().out) == pytest.approx(again.value_mean, abs=5e-4)


def _corrupt(tmp_path):
    path = tmp_path / "corrupt.npz"
    path.write_bytes(b"PK\x03\x04 not a zip archive")
    return path


def _synthetic_data(tmp_path):
    path = tmp_path / "syn.npz"
    assert main(["collect", "--env", "synthetic", "--episodes", "5", "--out", str(path)]) == 0
    return path


def _hiv_grid_data(tmp_path):
    path = tmp_path / "hiv.npz"
    assert main(["collect", "--env", "hiv1", "--episodes", "1", "--out", str(path)]) == 0
    return path


FIT = ["--samples", K, "--bootstraps", B]
#: (case, argv from tmp_path, the one-line message).
ERRORS = [
    ("missing policy", lambda p: ["evaluate", "--env", "synthetic", "--policy", str(p / "none.npz")], "no such file"),
    (
        "missing data",
        lambda p: ["fit", "--data", str(p / "none.npz"), "--env", "synthetic", "--out", str(p / "g")],
        "no such file",
    ),
    (
        "corrupt policy",
        lambda p: ["evaluate", "--env", "synthetic", "--policy", str(_corrupt(p))],
        "corrupt.npz is corrupt or not an npz archive",
    ),
    (
        "corrupt data",
        lambda p: ["fit", "--data", str(_corrupt(p)), "--env", "synthetic", "--out", str(p / "g")],
        "corrupt.npz is corrupt or not an npz archive",
    ),
    (
        "a dataset as a policy",
        lambda p: ["evaluate", "--env", "synthetic", "--policy", str(_synthetic_data(p))],
        "holds 'sltd.EpisodeDataset', not a sltd.DeferralPolicy",
    ),
    (
        "negative cost",
        lambda p: ["fit", "--data", str(_synthetic_data(p)), "--env", "synthetic", "--cost", "-1", *FIT, "--out", "g"],
        r"costs must be >= 0",
    ),
    (
        "NaN cost",
        lambda p: ["fit", "--data", str(_synthetic_data(p)), "--env", "synthetic", "--cost", "nan", *FIT, "--out", "g"],
        "cost must be finite, got nan",
    ),
    (
        "unknown method",
        lambda p: ["fit", "--data", str(_synthetic_data(p)), "--env", "synthetic", "--method", "nope", "--out", "g"],
        "unknown method 'nope'",
    ),
    (
        "data of another env",
        lambda p: ["fit", "--data", str(_synthetic_data(p)), "--env", "hiv1", "--out", str(p / "g")],
        "syn.npz was collected on sltd/Synthetic-v0, not on sltd/HIV-CaseI-v0",
    ),
    (
        "box on a grid-only env",
        lambda p: ["collect", "--env", "synthetic", "--observation", "box", "--out", str(p / "d")],
        r"env 'synthetic' has no 'box' observations; it has \['grid'\]",
    ),
    (
        "box flag on grid data",
        lambda p: ["fit", "--data", str(_hiv_grid_data(p)), "--env", "hiv1", "--observation", "box", "--out", "g"],
        "hiv.npz holds grid observations, not box",
    ),
    (
        "policy of another env",
        lambda p: ["evaluate", "--env", "synthetic", "--policy", str(_hiv_policy(p))],
        "deferral_policy.decisions has horizon 28 but the env's horizon is 15",
    ),
    ("missing results", lambda p: ["report", "--results", str(p / "none.jsonl")], "none.jsonl: no such file"),
    ("unknown reproduce env", lambda p: ["reproduce", "--env", "mars"], "unknown or unavailable env 'mars'"),
    ("unknown sweep env", lambda p: ["sweep", "--env", "mars"], "unknown or unavailable env 'mars'"),
]


def _hiv_policy(tmp_path):
    path = tmp_path / "never.npz"
    DeferralPolicy.never(28, 100).save(path)
    return path


@pytest.mark.parametrize(("argv", "message"), [c[1:] for c in ERRORS], ids=[c[0] for c in ERRORS])
def test_errors_past_argparse_are_one_line(argv, message, tmp_path, capsys):
    args = argv(tmp_path)
    capsys.readouterr()
    with pytest.raises(CommandError, match=message) as exc:
        main(args)
    assert exc.value.code == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("sltd: error: ") and re.search(message, err)
    assert "Traceback" not in err


def test_the_console_script_prints_one_line_and_exits_1(tmp_path):
    """The real process: no traceback on stderr, status 1; --debug shows the traceback."""
    argv = [sys.executable, "-m", "agents.cli", "evaluate", "--env", "synthetic", "--policy", str(_corrupt(tmp_path))]
    run = subprocess.run(argv, capture_output=True, text=True, timeout=120)
    assert run.returncode == 1
    assert run.stderr.startswith("sltd: error: ") and run.stderr.count("\n") == 1 and "Traceback" not in run.stderr
    debug = subprocess.run([*argv, "--debug"], capture_output=True, text=True, timeout=120)
    assert debug.returncode == 1
    assert "Traceback" in debug.stderr and "ValueError: " in debug.stderr


@pytest.mark.parametrize("where", ["before", "after"])
def test_debug_raises_the_error_itself(where, tmp_path):
    cmd = ["evaluate", "--env", "synthetic", "--policy", str(tmp_path / "none.npz")]
    with pytest.raises(FileNotFoundError, match="no such file"):
        main(["--debug", *cmd] if where == "before" else [*cmd, "--debug"])


def test_debug_raises_the_cause_of_a_command_exit():
    with pytest.raises(ValueError, match="unknown or unavailable env 'mars'"):
        main(["reproduce", "--env", "mars", "--debug"])


def test_argparse_errors_keep_status_2(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["collect", "--env", "hiv1", "--observation", "pixels", "--out", "d"])
    assert exc.value.code == 2
    assert "invalid choice: 'pixels'" in capsys.readouterr().err


# --- requirements: checked before anything is scheduled --------------------------------
def _hide(monkeypatch, module):
    real = params.importlib.util.find_spec
    monkeypatch.setattr(params.importlib.util, "find_spec", lambda name, *a: None if name == module else real(name, *a))


@pytest.mark.parametrize(
    "argv",
    [
        ["sweep", "--env", "synthetic", "diabetes"],  # the README's command: diabetes is not first
        ["sweep", "--env", "all"],
        ["reproduce", "--env", "all"],
        ["reproduce", "--env", "diabetes"],
        ["collect", "--env", "diabetes", "--out", "d.npz"],
        ["evaluate", "--env", "diabetes", "--policy", "g.npz"],
    ],
    ids=lambda a: " ".join(a[:3]),
)
def test_missing_simglucose_fails_at_once_with_the_install_command(argv, monkeypatch, tmp_path, capsys):
    _hide(monkeypatch, "simglucose")
    monkeypatch.chdir(tmp_path)

    def no_sweep(*args, **kwargs):
        raise AssertionError("a task was scheduled")

    monkeypatch.setattr("agents.experiments.backends.run_sweep", no_sweep)
    monkeypatch.setattr("agents.experiments.reproduce.run_sweep", no_sweep)
    with pytest.raises(CommandError, match=re.escape(SIMGLUCOSE_FIX)) as exc:
        main(argv)
    assert exc.value.code == 1
    err = capsys.readouterr().err
    assert err == f"sltd: error: {exc.value.message}\n" and "env 'diabetes' needs" in err
    assert list(tmp_path.iterdir()) == []  # nothing written


def test_missing_simglucose_parameter_files_are_a_missing_requirement(monkeypatch, tmp_path):
    monkeypatch.setattr(params, "simglucose_dir", lambda: tmp_path)  # a package without its params/
    with pytest.raises(ImportError, match=re.escape(SIMGLUCOSE_FIX)):
        check_requirements(["diabetes"])
    check_requirements(["synthetic", "hiv1", "hiv2"])  # nothing to install for these


@pytest.mark.parametrize(
    ("module", "argv", "fix"),
    [
        ("stable_baselines3", ["fit", "--data", "d.npz", "--env", "synthetic", "--method", "OnlineDeferral"], "sb3"),
        ("ray", ["sweep", "--env", "synthetic", "--backend", "ray"], "ray"),
    ],
)
def test_missing_optional_packages_fail_at_once(module, argv, fix, monkeypatch, tmp_path):
    _hide(monkeypatch, module)
    monkeypatch.chdir(tmp_path)
    argv = [*argv, "--out", "g.npz"] if argv[0] == "fit" else argv
    with pytest.raises(CommandError, match=re.escape(f"pip install 'sltd[{fix}]'")):
        main(argv)
    assert list(tmp_path.iterdir()) == []


def test_env_kwargs_defaults_are_the_sweeps():
    assert env_kwargs("hiv1") == {"observation": "grid"} and env_kwargs("sltd/HIV-CaseI-v0") == {}
    assert env_kwargs("hiv2", "box") == {"observation": "box"} and env_kwargs("synthetic", "grid") == {}


# --- OnlineDeferral ---------------------------------------------------------------------
def test_online_deferral_is_reachable_from_fit(tmp_path):
    pytest.importorskip("stable_baselines3")
    data, g = _synthetic_data(tmp_path), tmp_path / "online.npz"
    argv = ["fit", "--data", str(data), "--env", "synthetic", "--method", "OnlineDeferral", "--timesteps", "300"]
    assert main([*argv, "--cost", "0.1", "--out", str(g)]) == 0
    policy = DeferralPolicy.load(g)
    assert policy.method == "Online-DQN" and policy.params["total_timesteps"] == 300
    assert policy.decisions.shape == (15, 8)


def test_online_deferral_refuses_box_data(hiv_box_data, tmp_path):
    pytest.importorskip("stable_baselines3")
    argv = ["fit", "--data", str(hiv_box_data), "--env", "hiv1", "--method", "OnlineDeferral", "--out", "g"]
    with pytest.raises(CommandError, match="OnlineDeferral trains on grid observations"):
        main(argv)


def test_baselines_refuse_box_data(hiv_box_data):
    argv = ["fit", "--data", str(hiv_box_data), "--env", "hiv1", "--method", "Mozannar", "--out", "g"]
    with pytest.raises(CommandError, match="Mozannar needs grid observations, and these data are Box"):
        main(argv)


# --- help, profiles, reproduce's output -------------------------------------------------
@pytest.mark.parametrize("sub", ["collect", "fit", "evaluate", "sweep", "report", "reproduce"])
def test_help_shows_defaults(sub, capsys):
    with pytest.raises(SystemExit) as exc:
        main([sub, "--help"])
    assert exc.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "default:" in text
    assert "(default: None)" not in text and "(default: False)" not in text  # said in words instead
    expected = {
        "collect": "(default: 1000)",
        "fit": "(default: 200)",
        "evaluate": "(default: 1000)",
        "sweep": "(default: fast)",
        "report": "(default: results.jsonl)",
        "reproduce": "(default: fast)",
    }
    assert expected[sub] in text


def test_sweep_and_reproduce_share_the_fast_profile():
    parser = build_parser()
    assert parser.parse_args(["sweep"]).profile == parser.parse_args(["reproduce"]).profile == "fast"
    assert parser.parse_args(["reproduce", "--profile", "full"]).profile == "full"


def test_reproduce_prints_its_table_before_drawing_figures(tmp_path, capsys):
    out = tmp_path / "repro"
    budget = "--episodes 40 --samples 4 --bootstraps 1 --eval-episodes 20 --screen-episodes 10 --quiet".split()
    assert main(["reproduce", "--env", "synthetic", "--out", str(out), "--seeds", "1", *budget]) == 0
    text = capsys.readouterr().out
    blocks = (out / "table.md").read_text().split("```")[1::2]  # the fenced blocks: each env's tables, the claims
    table, claims = blocks[0].strip(), blocks[-1].strip()
    assert table.startswith("== synthetic") and table in text  # the table file's, recomputed from the results
    assert "at the paper's best parameters" in table
    assert claims.startswith("== claims") and claims in text and "SLTD > expert" in claims
    drawing = text.index("drawing figures for synthetic")
    assert text.index(table) < drawing
    written = [m.start() for m in re.finditer(r"wrote .*\.png", text)]
    assert len(written) == 4 and min(written) > drawing
    for step in ("deferral maps: fitting", "trajectories: SLTD at its best point", "uncertainty: decomposing"):
        assert drawing < text.index(step)
    assert sorted(p.name for p in (out / "figures").iterdir()) == [
        f"synthetic_{n}.png" for n in ("deferral_maps", "tradeoff", "trajectories", "uncertainty")
    ]


def test_cli_on_a_gymnasium_env_with_policy_files(tmp_path, capsys):
    """collect, fit and evaluate on FrozenLake-v1, with the policies given as .npz tables."""
    rng = np.random.default_rng(0)
    expert = rng.dirichlet(np.ones(4), size=16)
    np.savez(tmp_path / "expert.npz", table=expert)
    np.savez(tmp_path / "target.npz", np.roll(expert, 1, axis=1))  # a single unnamed array
    pol = ["--target", str(tmp_path / "target.npz"), "--expert", str(tmp_path / "expert.npz")]
    data, rule = str(tmp_path / "d.npz"), str(tmp_path / "g.npz")
    assert main(["collect", "--env", "FrozenLake-v1", "--episodes", "50", "--out", data, *pol]) == 0
    fit = ["fit", "--data", data, "--env", "FrozenLake-v1", "--method", "SLTD-stationary", "--samples", "3"]
    assert main([*fit, "--bootstraps", "1", "--out", rule, *pol]) == 0
    capsys.readouterr()
    assert main(["evaluate", "--env", "FrozenLake-v1", "--policy", rule, "--episodes", "30", *pol]) == 0
    out = capsys.readouterr().out
    assert "Monte-Carlo (30 episodes)" in out and "exact: value" in out
    with pytest.raises(SystemExit, match="FrozenLake-v1 ships no target policy: pass --target"):
        main(["collect", "--env", "FrozenLake-v1", "--episodes", "5", "--out", data])
    np.savez(tmp_path / "two.npz", a=expert, b=expert)
    with pytest.raises(SystemExit, match=r"expected an array named 'table' \(or a single array\), found \['a', 'b'\]"):
        main(["collect", "--env", "FrozenLake-v1", "--out", data, "--target", str(tmp_path / "two.npz")])
    with pytest.raises(SystemExit, match="CartPole-v1 has a Box observation space; sltd needs Discrete"):
        main(["collect", "--env", "CartPole-v1", "--out", data])


def test_cli_off_policy_evaluation_and_selection_from_logged_data(tmp_path, capsys):
    """sltd evaluate --data D --ope dr and sltd select, on a dataset alone (policies from files)."""
    rng = np.random.default_rng(1)
    expert = 0.8 * rng.dirichlet(np.ones(4), size=16) + 0.05
    np.savez(tmp_path / "expert.npz", table=expert)
    np.savez(tmp_path / "target.npz", table=np.roll(expert, 1, axis=1))
    pol = ["--target", str(tmp_path / "target.npz"), "--expert", str(tmp_path / "expert.npz")]
    data, rule = str(tmp_path / "d.npz"), str(tmp_path / "g.npz")
    assert main(["collect", "--env", "FrozenLake-v1", "--episodes", "200", "--out", data, *pol]) == 0
    sel = ["select", "--data", data, "--method", "SLTD-stationary", "--costs", "0", "0.1", "--thresholds", "0.5"]
    assert main([*sel, "--samples", "3", "--bootstraps", "1", "--by", "wdr", "--out", rule, *pol]) == 0
    out = capsys.readouterr().out
    assert "wrote the chosen" in out and out.count("*") >= 1
    assert main(["evaluate", "--data", data, "--policy", rule, "--ope", "dr", *pol]) == 0
    line = capsys.readouterr().out
    assert line.startswith("off-policy estimate from 200 logged episodes: dr ") and "95%" in line
    with pytest.raises(SystemExit, match="needs --env .* or --data with --ope"):
        main(["evaluate", "--policy", rule])
