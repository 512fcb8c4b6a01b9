"""The ``sltd`` command line: collect, fit, evaluate, sweep, report, reproduce.

Examples::

    sltd collect --env synthetic --episodes 1000 --seed 0 --out data.npz
    sltd fit --data data.npz --env synthetic --method SLTD --cost 0.2 --threshold 0.4 --out g.npz
    sltd evaluate --env synthetic --policy g.npz --episodes 1000
    sltd collect --env hiv1 --observation box --episodes 100 --out hiv.npz   # ContinuousSLTD data
    sltd fit --data hiv.npz --env hiv1 --method SLTD --cost 0.1 --out hiv_g.npz
    sltd fit --data data.npz --env synthetic --method OnlineDeferral --timesteps 20000 --out online.npz
    sltd sweep --env synthetic --seeds 5 --backend process --results results.jsonl
    sltd sweep --env FrozenLake-v1 --target t.npz --expert e.npz --episodes 1000   # any Discrete env
    sltd sweep --data records.npz --target t.npz --expert e.npz   # no simulator: ranked by OPE
    sltd report --results results.jsonl --figures figures/
    sltd reproduce --env synthetic

Errors past the argument checks (a missing or corrupt file, a bad value, a missing optional
package) print one line, ``sltd: error: ...``, and exit with status 1; ``--debug`` shows the
traceback instead.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from gymnasium import spaces

#: The method ``fit`` adds to the registry's: online training with stable-baselines3.
ONLINE = "OnlineDeferral"


class CommandError(SystemExit):
    """A failed command: ``sltd: error: <message>`` is printed, the exit status is ``code``.

    A :class:`SystemExit` so that the console script exits without a traceback. ``str()``
    is ``"sltd <command>: <message>"``, the text of 0.1.0's ``SystemExit`` messages, so
    callers (and tests) read what went wrong, and where.
    """

    def __init__(self, message: str, code: int = 1, command: str | None = None) -> None:
        super().__init__(code)
        self.message = message
        self.command = command

    def __str__(self) -> str:
        return f"sltd {self.command}: {self.message}" if self.command else self.message


def _one_line(err: BaseException) -> str:
    """The message of an error on one line (library messages may wrap an install command)."""
    if isinstance(err, OSError) and err.strerror and err.filename:
        text = f"{err.strerror}: {err.filename}"
    else:
        text = str(err) or type(err).__name__
    text = " ".join(text.split())
    # The library's typed errors name the problem; anything else is a bug worth a traceback.
    if not isinstance(err, (ValueError, TypeError, OSError, ImportError)):
        text = f"{type(err).__name__}: {text} (rerun with --debug for the traceback)"
    return text


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """Shows each option's default; options without one (None, flags) say theirs in words."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        if action.default is None or isinstance(action.default, bool):
            return action.help
        return super()._get_help_string(action)


def _env_arg(name: str) -> str:
    """A short name, an sltd id, or any registered Gymnasium id (with Discrete spaces)."""
    from gymnasium.envs.registration import registry

    from agents.experiments.registry import resolve_env

    try:
        resolve_env(name)
    except ValueError as err:
        if name not in registry:
            raise argparse.ArgumentTypeError(f"{err}, or any registered Gymnasium id") from err
    return name  # kept as given: a short name gets the sweep's env arguments


def _is_sltd(name: str) -> bool:
    from agents.experiments.registry import resolve_env

    try:
        resolve_env(name)
    except ValueError:
        return False
    return True


def _make_env(name: str, observation: str | None = None) -> Any:
    """The sweep's env for sltd names; any other Gymnasium id as ``gym.make`` builds it."""
    import gymnasium as gym

    from agents.experiments.registry import make_env

    if _is_sltd(name):
        return make_env(name, observation)
    if observation is not None:
        raise ValueError(f"--observation applies to the sltd envs only, not to {name}")
    env = gym.make(name)
    for what in ("observation_space", "action_space"):
        if not isinstance(getattr(env, what), spaces.Discrete):
            raise ValueError(f"{name} has a {type(getattr(env, what)).__name__} {what[:-6]} space; sltd needs Discrete")
    return env


def load_policy_table(path: str, role: str) -> Any:
    """A policy table from an ``.npz``: its ``table`` array ((S, A) or (T, S, A)), or its only array.

    Raises:
        ValueError: for a file without a ``table`` and with several or no arrays.
    """
    import numpy as np

    with np.load(path, allow_pickle=False) as f:
        names = list(f.files)
        if "table" in names:
            return np.array(f["table"])
        if len(names) == 1:
            return np.array(f[names[0]])
    raise ValueError(f"--{role} {path}: expected an array named 'table' (or a single array), found {names}")


def _policies(args: argparse.Namespace, env: Any) -> tuple[Any, Any]:
    """The target and expert: ``--target``/``--expert`` files, else the env's own."""
    from sltd_envs.core.policies import as_policy, env_horizon

    out = []
    for role in ("target", "expert"):
        path = getattr(args, role, None)
        if path:
            pol = as_policy(load_policy_table(path, role), horizon=env_horizon(env), name=f"{role}_policy")
        else:
            pol = getattr(env.unwrapped, f"{role}_policy", None)
            if pol is None:
                raise ValueError(f"{args.env} ships no {role} policy: pass --{role} table.npz ((S, A) or (T, S, A))")
        out.append(pol)
    return out[0], out[1]


def _positive(kind: type):
    def parse(text: str):
        try:
            value = kind(text)
        except ValueError as err:
            raise argparse.ArgumentTypeError(f"expected a {kind.__name__}, got {text!r}") from err
        if value <= 0:
            raise argparse.ArgumentTypeError(f"expected a positive {kind.__name__}, got {text!r}")
        return value

    return parse


def _kind(space: spaces.Space) -> str:
    return "box" if isinstance(space, spaces.Box) else "grid"


def _on_cells(policy: Any, discretizer: Any) -> Any:
    """A rule over grid cells as a :class:`DiscretizedDeferralPolicy`, which reads Box observations."""
    from agents.sltd import DiscretizedDeferralPolicy

    if isinstance(policy, DiscretizedDeferralPolicy):
        return policy
    return DiscretizedDeferralPolicy(
        discretizer,
        policy.probabilities,
        policy.decisions,
        threshold=policy.threshold,
        method=policy.method,
        params=policy.params,
        arrays=policy.arrays,
        permanent=policy.permanent,
    )


def cmd_collect(args: argparse.Namespace) -> int:
    from agents import collect
    from agents.experiments.registry import check_requirements

    if _is_sltd(args.env):
        check_requirements([args.env])
    env = _make_env(args.env, args.observation)
    tar, exp = _policies(args, env)
    policy = {"target": tar, "expert": exp}[args.policy]
    data = collect(env, policy, n_episodes=args.episodes, seed=args.seed)
    path = data.save(args.out)
    print(f"wrote {data} ({_kind(env.observation_space)} observations) to {path}")
    return 0


def _fit_agent(args: argparse.Namespace, env: Any, box: bool) -> Any:
    """The agent of ``--method``: a registered method (ContinuousSLTD on Box data) or the online one."""
    from agents.experiments.registry import FixedRule, make_agent
    from agents.sltd import ContinuousSLTD

    if args.method == ONLINE:
        from agents import OnlineDeferral

        if box:
            raise ValueError(f"{ONLINE} trains on grid observations: collect the data with --observation grid")
        return OnlineDeferral(env, cost=args.cost, algo=args.algo, total_timesteps=args.timesteps, seed=args.seed)
    discretizer = env.unwrapped.discretizer if box else None
    agent = make_agent(
        args.method, n_samples=args.samples, n_bootstraps=args.bootstraps, seed=args.seed, discretizer=discretizer
    )
    if box and not isinstance(agent, (ContinuousSLTD, FixedRule)):
        raise ValueError(
            f"{args.method} needs grid observations, and these data are Box: collect them with "
            "--observation grid (on Box data the SLTD methods run as ContinuousSLTD)"
        )
    return agent


def cmd_fit(args: argparse.Namespace) -> int:
    from agents import EpisodeDataset
    from agents.experiments.registry import check_requirements, fit_method_grid, resolve_env

    sltd = _is_sltd(args.env)
    check_requirements([args.env] if sltd else [], [args.method])
    data = EpisodeDataset.load(args.data)
    kind = _kind(data.observation_space)
    if args.observation not in (None, kind):
        raise ValueError(f"{args.data} holds {kind} observations, not {args.observation}")
    collected_on = data.metadata.get("env_id")
    env_id = resolve_env(args.env) if sltd else args.env
    if collected_on is not None and collected_on != env_id:
        raise ValueError(f"{args.data} was collected on {collected_on}, not on {env_id}")
    env = _make_env(args.env, kind if sltd else None)
    u = env.unwrapped
    box = kind == "box"
    tar, exp = _policies(args, env)
    if box:  # ContinuousSLTD plans over the grid's cells: the env's policies as tables over them.
        tar, exp = tar.tabular, exp.tabular
    agent = _fit_agent(args, env, box)
    grid = {"costs": [args.cost], "thresholds": [args.threshold], "alphas": [args.alpha]}
    [(params, policy)] = fit_method_grid(agent, data, tar, exp, **grid)
    if box:  # a fixed rule over the cells, too, must read Box observations
        policy = _on_cells(policy, u.discretizer)
    path = policy.save(args.out)
    print(f"wrote {policy} ({params}) to {path}")
    return 0


def _load_policy(path: str) -> Any:
    """A saved policy, as the class that wrote it: over cells (with a grid) or over states."""
    from agents import DeferralPolicy
    from agents.deferral import POLICY_KIND, READABLE_POLICY_VERSIONS
    from agents.sltd import DiscretizedDeferralPolicy
    from sltd_envs.core.io import load_npz

    _, meta = load_npz(path, kind=POLICY_KIND, versions=READABLE_POLICY_VERSIONS)
    return (DiscretizedDeferralPolicy if "discretizer" in meta else DeferralPolicy).load(path)


def _data_env(args: argparse.Namespace, data: Any) -> Any:
    """The env of ``--env``, else the one the dataset was collected on (None when neither is known)."""
    name = args.env or data.metadata.get("env_id")
    if name is None:
        return None
    args.env = name
    return _make_env(name, _kind(data.observation_space) if _is_sltd(name) else None)


def _data_policies(args: argparse.Namespace, data: Any) -> tuple[Any, Any]:
    """Target and expert for logged data: ``--target``/``--expert`` files, else the env's own."""
    env = _data_env(args, data)
    if env is None:
        if not (args.target and args.expert):
            raise ValueError("a dataset without an env needs --target and --expert .npz tables")
        return load_policy_table(args.target, "target"), load_policy_table(args.expert, "expert")
    return _policies(args, env)


def _behavior(args: argparse.Namespace) -> Any:
    if args.behavior in (None, "expert"):
        return None
    if args.behavior == "estimate":
        return "estimate"
    return load_policy_table(args.behavior, "behavior")


def cmd_ope(args: argparse.Namespace) -> int:
    """``sltd evaluate --data D --ope METHOD``: an off-policy estimate from logged data alone."""
    from agents import EpisodeDataset
    from agents.ope import estimate, format_ope

    data = EpisodeDataset.load(args.data)
    policy = _load_policy(args.policy)
    tar, exp = _data_policies(args, data)
    res = estimate(data, tar, exp, policy, method=args.ope, behavior_policy=_behavior(args), seed=args.seed)
    print(f"off-policy estimate from {data.n_episodes} logged episodes: {format_ope(res)}")
    return 0


def cmd_select(args: argparse.Namespace) -> int:
    """``sltd select``: fit a method's grid on logged data and choose its point by OPE."""
    from agents import EpisodeDataset
    from agents.experiments.registry import COSTS, THRESHOLDS, fit_method_grid, make_agent
    from agents.selection import format_selection, select

    data = EpisodeDataset.load(args.data)
    tar, exp = _data_policies(args, data)
    agent = make_agent(args.method, n_samples=args.samples, n_bootstraps=args.bootstraps, seed=args.seed)
    grid = {"costs": args.costs or list(COSTS), "thresholds": args.thresholds or list(THRESHOLDS), "alphas": [1.0]}
    fitted = fit_method_grid(agent, data, tar, exp, **grid)
    policies = {tuple(sorted(p.items())): g for p, g in fitted}
    sel = select(policies, data, tar, exp, by=args.by, criterion=args.criterion, behavior_policy=_behavior(args))
    print(format_selection(sel, top=args.top))
    path = sel.policy.save(args.out)
    print(f"wrote the chosen {sel.policy} ({dict(sel.best_key)}) to {path}")
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    if args.ope:
        return cmd_ope(args)
    if not args.env:
        raise ValueError("sltd evaluate needs --env (Monte-Carlo) or --data with --ope (off-policy)")
    from agents import evaluate, exact_value
    from agents.experiments.registry import check_requirements
    from agents.sltd import DiscretizedDeferralPolicy

    sltd = _is_sltd(args.env)
    if sltd:
        check_requirements([args.env])
    policy = _load_policy(args.policy)
    # By default a policy fitted on Box data is evaluated on Box observations, others on the sweep's.
    observation = args.observation or ("box" if isinstance(policy, DiscretizedDeferralPolicy) and sltd else None)
    env = _make_env(args.env, observation)
    u = env.unwrapped
    tar, exp = _policies(args, env)
    if isinstance(env.observation_space, spaces.Box):
        if not hasattr(u, "discretizer"):
            raise ValueError(f"{args.env} has Box observations and no discretizer for a policy over states")
        policy = _on_cells(policy, u.discretizer)
    res = evaluate(env, tar, exp, policy, n_episodes=args.episodes, seed=args.seed)
    print(
        f"Monte-Carlo ({args.episodes} episodes): value {res.value_mean:.3f} ± {res.value_se2:.3f} (2 s.e.), "
        f"deferral frequency {res.defer_frequency:.3f}"
    )
    if hasattr(u, "transition_model"):
        ex = exact_value(*u.transition_model(), tar, exp, policy)
        print(f"exact: value {ex.value_mean:.3f}, deferral frequency {ex.defer_frequency:.3f}")
    elif hasattr(u, "P") and isinstance(env.observation_space, spaces.Discrete):
        # A toy-text env (FrozenLake, Taxi, CliffWalking): its exact model, with the sink.
        from sltd_envs.core import tabular_model
        from sltd_envs.core.policies import env_horizon

        P, R, p0 = tabular_model(env, env_horizon(env))
        ex = exact_value(P, R, tar, exp, policy, p0)
        print(f"exact: value {ex.value_mean:.3f}, deferral frequency {ex.defer_frequency:.3f}")
    return 0


def _sweep_config(args: argparse.Namespace):
    from agents.experiments.reproduce import STUDY

    flags = {
        "n_episodes": args.episodes,
        "n_samples": args.samples,
        "n_bootstraps": args.bootstraps,
        "n_eval": args.eval_episodes,
        "n_screen": args.screen_episodes,
    }
    return dataclasses.replace(STUDY, **{k: v for k, v in flags.items() if v})


#: Options of ``sltd sweep --data`` only (OPE ranking), with their defaults.
DATA_OPTIONS = {"by": "dr", "criterion": "low", "resamples": 2000}


def _env_kwargs_arg(text: str) -> dict[str, Any]:
    """``--env-kwargs``: a JSON object of ``gym.make`` keywords."""
    import json

    try:
        value = json.loads(text)
    except json.JSONDecodeError as err:
        raise argparse.ArgumentTypeError(f"expected a JSON object, got {text!r} ({err})") from err
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError(f"expected a JSON object such as '{{\"is_slippery\": false}}', got {text!r}")
    return value


def cmd_sweep(args: argparse.Namespace) -> int:
    """``sltd sweep``: on sltd envs, on one Gymnasium env with policy files, or on a dataset alone."""
    if args.data is not None:
        if args.env is not None:
            raise ValueError(
                "--data ranks every grid point by off-policy evaluation on the logged data alone, --env on a "
                "simulator: pass one of them (for data collected on an env, sweep --env with --episodes)"
            )
        # What only a simulator (or the task machinery) uses is refused, not silently ignored.
        sim = {"env_kwargs": "--env-kwargs", "episodes": "--episodes", "eval_episodes": "--eval-episodes",
               "screen_episodes": "--screen-episodes"}  # fmt: skip
        given = [flag for k, flag in sim.items() if getattr(args, k) is not None]
        if args.backend != "local" or args.workers or args.address or args.rerun:
            given.append("--backend/--workers/--address/--rerun")
        if given:
            raise ValueError(
                f"{', '.join(given)} apply to sweeps on an env; a --data sweep makes no env, runs in-process and "
                "rewrites its results file"
            )
        return cmd_sweep_data(args)
    given = [f"--{k}" for k in DATA_OPTIONS if getattr(args, k) is not None]
    if given:
        raise ValueError(f"{', '.join(given)} rank by off-policy evaluation: they apply to --data sweeps only")
    from agents.experiments.backends import run_sweep
    from agents.experiments.registry import DEFAULT_METHODS, available_envs, check_requirements, is_sltd_env
    from agents.experiments.report import format_table, screening_of, summarize
    from agents.experiments.reproduce import PROFILES
    from agents.experiments.tasks import make_tasks

    envs = args.env or ["synthetic"]
    envs = available_envs() if envs == ["all"] else envs
    seeds = range(args.seeds or PROFILES[args.profile])
    # Every env and the backend are checked before the first task is scheduled.
    check_requirements([e for e in envs if is_sltd_env(e)], backend=args.backend)
    files = {"target": args.target, "expert": args.expert, "env_kwargs": args.env_kwargs}
    try:
        tasks = make_tasks(envs, seeds, args.methods or list(DEFAULT_METHODS), _sweep_config(args), **files)
        rows = run_sweep(
            tasks,
            args.results or "results.jsonl",
            backend=args.backend,
            workers=args.workers,
            address=args.address,
            progress=not args.quiet,
            rerun=args.rerun,
        )
    except ValueError as err:
        raise SystemExit(f"sltd sweep: {err}") from err
    summary = summarize(rows)
    for env in envs:
        if is_sltd_env(env):
            print(format_table(summary.get(env, {}), env))
        else:  # no paper numbers; the score column says how the grid was ranked
            how = screening_of(rows, env)
            title = f"== {env} (policies: --target {args.target}, --expert {args.expert}; grid ranked {how})"
            print(format_table(summary.get(env, {}), env, title=title, how=how))
    return 0


def cmd_sweep_data(args: argparse.Namespace) -> int:
    """``sltd sweep --data``: every method's grid fitted on a dataset and ranked by OPE."""
    from agents import EpisodeDataset
    from agents.experiments.ope_sweep import format_ope_sweep, ope_sweep, write_ope_sweep
    from agents.experiments.registry import DEFAULT_METHODS

    if not (args.target and args.expert):
        missing = " and ".join(f"--{r}" for r in ("target", "expert") if not getattr(args, r))
        raise ValueError(f"a --data sweep has no env to take policies from: pass {missing} (.npz tables)")
    data = EpisodeDataset.load(args.data)
    opts = {k: DATA_OPTIONS[k] if getattr(args, k) is None else getattr(args, k) for k in DATA_OPTIONS}
    res = ope_sweep(
        data,
        args.target,
        args.expert,
        args.methods or list(DEFAULT_METHODS),
        range(args.seeds or 1),
        _sweep_config(args),
        by=opts["by"],
        criterion=opts["criterion"],
        n_boot=opts["resamples"],
        data_path=args.data,
    )
    print(format_ope_sweep(res))
    path = write_ope_sweep(res, args.results or "ope_results.json")
    print(f"wrote {len(res['rows'])} rows to {path}")
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    from agents.experiments import plots
    from agents.experiments.registry import is_sltd_env
    from agents.experiments.report import format_table, screening_of, summarize
    from agents.experiments.results import load_results

    if not Path(args.results).exists():
        raise FileNotFoundError(f"no complete results in {args.results}: no such file")
    rows = load_results(args.results)
    if not rows:
        raise ValueError(f"no complete results in {args.results}")
    summary = summarize(rows)
    for env in sorted(summary):
        if is_sltd_env(env):
            print(format_table(summary[env], env))
        else:  # an env outside sltd: no paper numbers, the score column as it was ranked
            print(format_table(summary[env], env, how=screening_of(rows, env)))
        if args.figures:
            print(f"wrote {plots.plot_tradeoff(rows, env, f'{args.figures}/{env}_tradeoff.png')}")
    return 0


def _say(text: str) -> None:
    print(text, flush=True)  # seen at once, also when stdout is a file or a pipe


def cmd_reproduce(args: argparse.Namespace) -> int:
    from agents.experiments.registry import available_envs, check_requirements
    from agents.experiments.reproduce import reproduce, sensitivity

    if args.sensitivity:
        envs = available_envs() if args.env == "all" else [args.env]
        try:
            check_requirements(envs, backend=args.backend)
            sweep = {"backend": args.backend, "workers": args.workers, "address": args.address}
            sensitivity(envs, out=args.out, echo=_say, config=_sweep_config(args), progress=not args.quiet, **sweep)
        except ValueError as err:
            raise SystemExit(f"sltd reproduce: {err}") from err
        return 0
    try:
        res = reproduce(
            [args.env],
            out=args.out,
            echo=_say,  # the tables as soon as the sweep is done, then what the figures do
            profile="full" if args.full else args.profile,
            seeds=args.seeds,
            backend=args.backend,
            workers=args.workers,
            address=args.address,
            figures=not args.no_figures,
            progress=not args.quiet,
            config=_sweep_config(args),
            rerun=args.rerun,
        )
    except ValueError as err:
        raise SystemExit(f"sltd reproduce: {err}") from err
    if res["figures"]:
        print(f"done: {len(res['figures'])} figures in {Path(args.out) / 'figures'}")
    return 0


def _add_sweep_options(p: argparse.ArgumentParser) -> None:
    # One default profile for sweep and reproduce: the fast one (the README's main command).
    p.add_argument("--profile", choices=["fast", "full"], default="fast", help="fast: 2 seeds; full: the paper's 5")
    p.add_argument("--seeds", type=_positive(int), help="number of seeds 0..n-1 (default: the profile's)")
    p.add_argument("--backend", choices=["local", "process", "ray"], default="local", help="where tasks run")
    p.add_argument("--workers", type=_positive(int), help="process-pool size or CPUs of a local Ray cluster")
    p.add_argument("--address", help="Ray cluster address ('auto' joins a running cluster)")
    p.add_argument(
        "--episodes", type=_positive(int), help="batch episodes (default: per env; 100 for an env outside sltd)"
    )
    p.add_argument("--samples", type=_positive(int), help="K posterior samples (default: 200)")
    p.add_argument("--bootstraps", type=_positive(int), help="bootstraps (default: 5)")
    p.add_argument(
        "--eval-episodes", type=_positive(int), help="Monte-Carlo episodes for the best point (default: 1000)"
    )
    p.add_argument(
        "--screen-episodes", type=_positive(int), help="MC episodes per grid point without exact values (default: 100)"
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--rerun", action="store_true", help="recompute tasks the results hold under another configuration")


#: The OPE methods of ``sltd evaluate --ope`` and ``sltd select --by`` (agents.ope.METHODS).
OPE_METHODS = ("is", "wis", "pdis", "pdwis", "dr", "wdr", "fqe")


def _behavior_option(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--behavior",
        help="the logging policy: 'expert' (default), 'estimate' (fitted from the data) or an .npz table",
    )


def _policy_options(p: argparse.ArgumentParser) -> None:
    for role in ("target", "expert"):
        p.add_argument(
            f"--{role}",
            help=f"the {role} policy as an .npz table, (S, A) or (T, S, A) (default: the env's own; "
            "needed for envs outside sltd)",
        )


def _observation_option(p: argparse.ArgumentParser, default_text: str) -> None:
    p.add_argument("--observation", choices=["grid", "box"], help=f"grid states or Box observations ({default_text})")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the ``sltd`` command."""
    parser = argparse.ArgumentParser(prog="sltd", description=__doc__, formatter_class=_HelpFormatter)
    parser.add_argument("--debug", action="store_true", help="show the traceback of an error")
    sub = parser.add_subparsers(dest="command", required=True)
    # --debug after the subcommand, too; SUPPRESS keeps a subcommand from resetting the top-level one.
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument(
        "--debug", action="store_true", default=argparse.SUPPRESS, help="show the traceback of an error"
    )

    def add(name: str, help_text: str) -> argparse.ArgumentParser:
        return sub.add_parser(
            name, help=help_text, description=help_text, parents=[common], formatter_class=_HelpFormatter
        )

    p = add("collect", "collect batch data with an env's expert or target policy")
    p.add_argument(
        "--env",
        type=_env_arg,
        required=True,
        help="short name (synthetic, diabetes, hiv1, hiv2), sltd id or Gymnasium id",
    )
    _observation_option(p, "default: the sweep's, grid for hiv1 and hiv2")
    p.add_argument("--policy", choices=["expert", "target"], default="expert", help="the behaviour policy")
    _policy_options(p)
    p.add_argument("--episodes", type=_positive(int), default=1000, help="episodes to collect")
    p.add_argument("--seed", type=int, default=0, help="seed of the episodes")
    p.add_argument("--out", required=True, help="output .npz (JSON metadata inside)")
    p.set_defaults(func=cmd_collect)

    p = add("fit", "fit one method at one parameter setting and save the DeferralPolicy")
    p.add_argument("--data", required=True, help="an EpisodeDataset .npz")
    p.add_argument("--env", type=_env_arg, required=True, help="env whose target and expert policies to use")
    _observation_option(p, "default: the data's; on box data SLTD runs as ContinuousSLTD")
    _policy_options(p)
    p.add_argument(
        "--method",
        default="SLTD",
        help="SLTD, SLTD-stationary, SLTD-one_step, their (K=1) ablations such as 'SLTD (K=1)', "
        f"Augmented-MDP, Mozannar, Madras, DisagreementDefer, target, expert, or {ONLINE} (needs stable-baselines3)",
    )
    p.add_argument("--cost", type=float, default=0.0, help="deferral cost c")
    p.add_argument("--threshold", type=float, default=0.5, help="SLTD's tau")
    p.add_argument("--alpha", type=float, default=1.0, help="Mozannar's alpha")
    p.add_argument("--samples", type=_positive(int), default=200, help="SLTD's K posterior samples")
    p.add_argument("--bootstraps", type=_positive(int), default=5, help="SLTD's bootstraps")
    p.add_argument("--timesteps", type=_positive(int), default=20_000, help=f"{ONLINE}: environment steps")
    p.add_argument("--algo", choices=["DQN", "PPO"], default="DQN", help=f"{ONLINE}: stable-baselines3 algorithm")
    p.add_argument("--seed", type=int, default=0, help="seed of the method")
    p.add_argument("--out", required=True, help="output .npz of the DeferralPolicy")
    p.set_defaults(func=cmd_fit)

    p = add(
        "evaluate",
        "evaluate a saved DeferralPolicy: Monte-Carlo on an env (and exact when possible), or off-policy "
        "from logged data (--data, --ope)",
    )
    p.add_argument("--env", type=_env_arg, help="short name or env id (with --data: default the data's env)")
    _observation_option(p, "default: box for a policy fitted on box data, else the sweep's")
    p.add_argument("--policy", required=True, help="a DeferralPolicy .npz")
    _policy_options(p)
    p.add_argument("--data", help="logged episodes (an EpisodeDataset .npz) for --ope")
    p.add_argument("--ope", choices=OPE_METHODS, help="off-policy estimate with a 95%% bootstrap interval")
    _behavior_option(p)
    p.add_argument("--episodes", type=_positive(int), default=1000, help="Monte-Carlo episodes")
    p.add_argument("--seed", type=int, default=0, help="seed of the episodes")
    p.set_defaults(func=cmd_evaluate)

    p = add("select", "fit a method's (c, tau) grid on logged data and choose the point by OPE")
    p.add_argument("--data", required=True, help="logged episodes (an EpisodeDataset .npz)")
    p.add_argument("--env", type=_env_arg, help="env whose policies to use (default: the data's)")
    _policy_options(p)
    p.add_argument("--method", default="SLTD", help="a registered method (see sltd fit)")
    p.add_argument("--costs", type=float, nargs="+", help="the grid of c (default: the paper's)")
    p.add_argument("--thresholds", type=float, nargs="+", help="the grid of tau (default: the paper's)")
    p.add_argument("--by", choices=OPE_METHODS, default="dr", help="the OPE method")
    p.add_argument(
        "--criterion", choices=["low", "value"], default="low", help="rank by the lower bound or the estimate"
    )
    _behavior_option(p)
    p.add_argument("--samples", type=_positive(int), default=200, help="SLTD's K posterior samples")
    p.add_argument("--bootstraps", type=_positive(int), default=5, help="SLTD's bootstraps")
    p.add_argument("--top", type=_positive(int), help="print only the best rows")
    p.add_argument("--seed", type=int, default=0, help="seed of the method and the OPE resamples")
    p.add_argument("--out", required=True, help="output .npz of the chosen DeferralPolicy")
    p.set_defaults(func=cmd_select)

    p = add(
        "sweep",
        "sweep the paper's grids: one task per (env, seed, method), resumable; on sltd envs, on one "
        "Gymnasium env with Discrete spaces (--target, --expert), or on a dataset alone (--data, ranked by OPE)",
    )
    p.add_argument(
        "--env",
        nargs="+",
        help="sltd short names or 'all' (default: synthetic), or one registered Gymnasium id with Discrete "
        "spaces (needs --target and --expert)",
    )
    p.add_argument("--env-kwargs", type=_env_kwargs_arg, help="gym.make keywords (JSON) of an env outside sltd")
    _policy_options(p)
    p.add_argument(
        "--data", help="logged episodes (an EpisodeDataset .npz): rank by OPE, no simulator (1 seed unless --seeds)"
    )
    p.add_argument("--methods", nargs="+", help="default: every registered method")
    p.add_argument(
        "--results",
        help="append-only JSON-lines results file (default: results.jsonl); with --data a JSON file "
        "(default: ope_results.json), rewritten",
    )
    p.add_argument("--by", choices=OPE_METHODS, help="--data: the OPE method (default: dr)")
    p.add_argument(
        "--criterion", choices=["low", "value"], help="--data: rank by the lower bound (default) or the estimate"
    )
    p.add_argument("--resamples", type=_positive(int), help="--data: OPE bootstrap resamples (default: 2000)")
    _add_sweep_options(p)
    p.set_defaults(func=cmd_sweep)

    p = add("report", "tables (and trade-off figures) from a results file")
    p.add_argument("--results", default="results.jsonl", help="a results file of sltd sweep or reproduce")
    p.add_argument("--figures", help="folder for PNG figures (default: none)")
    p.set_defaults(func=cmd_report)

    p = add("reproduce", "run the study and print the paper's tables, write figures")
    p.add_argument("--env", default="synthetic", help="synthetic, diabetes, hiv1, hiv2 or all")
    p.add_argument("--out", default="sltd-results", help="folder for results.jsonl, table.md, figures/")
    p.add_argument("--full", action="store_true", help="the paper's protocol: the same as --profile full")
    p.add_argument("--no-figures", action="store_true", help="tables only")
    p.add_argument(
        "--sensitivity", action="store_true", help="the declared sensitivity grid (batch size, logging ε), 1 seed"
    )
    _add_sweep_options(p)
    p.set_defaults(func=cmd_reproduce)
    return parser


def _command_message(err: SystemExit, command: str) -> str:
    """The message of a command's ``SystemExit("sltd <command>: ...")``, without that prefix."""
    text = " ".join(str(err.code).split())
    prefix = f"sltd {command}: "
    return text[len(prefix) :] if text.startswith(prefix) else text


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``sltd`` console script.

    Raises:
        SystemExit: status 2 for bad arguments (argparse), 1 (:class:`CommandError`) for
            every later error, printed as one line ``sltd: error: ...`` on stderr.
    """
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except CommandError:
        raise
    except SystemExit as err:  # a command's own "sltd <command>: ..." exit
        if not isinstance(err.code, str):
            raise
        if args.debug and err.__cause__ is not None:
            raise err.__cause__ from None
        message = _command_message(err, args.command)
    except KeyboardInterrupt:
        if args.debug:
            raise
        print("sltd: interrupted", file=sys.stderr)
        raise CommandError("interrupted", 130, args.command) from None
    except Exception as err:  # past argparse: one line, no traceback (unless --debug)
        if args.debug:
            raise
        message = _one_line(err)
    print(f"sltd: error: {message}", file=sys.stderr)
    raise CommandError(message, command=args.command) from None


if __name__ == "__main__":
    sys.exit(main())
