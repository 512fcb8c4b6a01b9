"""The ``sltd`` command line: collect, fit, evaluate, sweep, report, reproduce.

Examples::

    sltd collect --env synthetic --episodes 1000 --seed 0 --out data.npz
    sltd fit --data data.npz --env synthetic --method SLTD --cost 0.2 --threshold 0.4 --out g.npz
    sltd evaluate --env synthetic --policy g.npz --episodes 1000
    sltd sweep --env synthetic --seeds 5 --backend process --results results.jsonl
    sltd report --results results.jsonl --figures figures/
    sltd reproduce --env synthetic
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from collections.abc import Sequence

import gymnasium as gym


def _env_arg(name: str) -> str:
    from agents.experiments.registry import resolve_env

    try:
        return resolve_env(name)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from err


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


def _policies(env_id: str):
    u = gym.make(env_id).unwrapped
    return u.target_policy, u.expert_policy


def cmd_collect(args: argparse.Namespace) -> int:
    from agents import collect

    env = gym.make(args.env)
    policy = getattr(env.unwrapped, f"{args.policy}_policy")
    data = collect(env, policy, n_episodes=args.episodes, seed=args.seed)
    path = data.save(args.out)
    print(f"wrote {data} to {path}")
    return 0


def cmd_fit(args: argparse.Namespace) -> int:
    from agents import EpisodeDataset
    from agents.experiments.registry import fit_method_grid, make_agent

    data = EpisodeDataset.load(args.data)
    tar, exp = _policies(args.env)
    try:
        agent = make_agent(args.method, n_samples=args.samples, n_bootstraps=args.bootstraps, seed=args.seed)
    except ValueError as err:
        raise SystemExit(f"sltd fit: {err}") from err
    grid = {"costs": [args.cost], "thresholds": [args.threshold], "alphas": [args.alpha]}
    [(params, policy)] = fit_method_grid(agent, data, tar, exp, **grid)
    path = policy.save(args.out)
    print(f"wrote {policy} ({params}) to {path}")
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    from agents import DeferralPolicy, evaluate, exact_value

    tar, exp = _policies(args.env)
    policy = DeferralPolicy.load(args.policy)
    env = gym.make(args.env)
    res = evaluate(env, tar, exp, policy, n_episodes=args.episodes, seed=args.seed)
    print(
        f"Monte-Carlo ({args.episodes} episodes): value {res.value_mean:.3f} ± {res.value_se2:.3f} (2 s.e.), "
        f"deferral frequency {res.defer_frequency:.3f}"
    )
    if hasattr(env.unwrapped, "transition_model"):
        ex = exact_value(*env.unwrapped.transition_model(), tar, exp, policy)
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


def cmd_sweep(args: argparse.Namespace) -> int:
    from agents.experiments.backends import run_sweep
    from agents.experiments.registry import METHODS, available_envs
    from agents.experiments.report import format_table, summarize
    from agents.experiments.reproduce import PROFILES
    from agents.experiments.tasks import make_tasks

    envs = available_envs() if args.env == ["all"] else args.env
    seeds = range(args.seeds or PROFILES[args.profile])
    try:
        tasks = make_tasks(envs, seeds, args.methods or list(METHODS), _sweep_config(args))
        rows = run_sweep(
            tasks,
            args.results,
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
        print(format_table(summary.get(env, {}), env))
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    from agents.experiments import plots
    from agents.experiments.report import format_table, summarize
    from agents.experiments.results import load_results

    try:
        rows = load_results(args.results)
    except ValueError as err:
        raise SystemExit(f"sltd report: {err}") from err
    if not rows:
        raise SystemExit(f"sltd report: no complete results in {args.results}")
    summary = summarize(rows)
    for env in sorted(summary):
        print(format_table(summary[env], env))
        if args.figures:
            print(f"wrote {plots.plot_tradeoff(rows, env, f'{args.figures}/{env}_tradeoff.png')}")
    return 0


def cmd_reproduce(args: argparse.Namespace) -> int:
    from agents.experiments.reproduce import reproduce

    try:
        res = reproduce(
            [args.env],
            out=args.out,
            profile="full" if args.full else "fast",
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
    for table in res["tables"].values():
        print(table)
        print()
    for p in res["figures"]:
        print(f"wrote {p}")
    return 0


def _add_sweep_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seeds", type=_positive(int), help="number of seeds (0..n-1)")
    p.add_argument("--backend", choices=["local", "process", "ray"], default="local")
    p.add_argument("--workers", type=_positive(int), help="process-pool size or CPUs of a local Ray cluster")
    p.add_argument("--address", help="Ray cluster address ('auto' joins a running cluster)")
    p.add_argument("--episodes", type=_positive(int), help="batch episodes (default: per env)")
    p.add_argument("--samples", type=_positive(int), help="K posterior samples (default 200)")
    p.add_argument("--bootstraps", type=_positive(int), help="bootstraps (default 5)")
    p.add_argument("--eval-episodes", type=_positive(int), help="Monte-Carlo episodes for the best point (1000)")
    p.add_argument("--screen-episodes", type=_positive(int), help="MC episodes per grid point without exact values")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--rerun", action="store_true", help="recompute tasks the results hold under another configuration")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the ``sltd`` command."""
    parser = argparse.ArgumentParser(
        prog="sltd", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("collect", help="collect batch data with an env's expert or target policy")
    p.add_argument("--env", type=_env_arg, required=True, help="short name (synthetic, diabetes, ...) or env id")
    p.add_argument("--policy", choices=["expert", "target"], default="expert")
    p.add_argument("--episodes", type=_positive(int), default=1000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, help="output .npz (JSON metadata inside)")
    p.set_defaults(func=cmd_collect)

    p = sub.add_parser("fit", help="fit one method at one parameter setting and save the DeferralPolicy")
    p.add_argument("--data", required=True, help="an EpisodeDataset .npz")
    p.add_argument("--env", type=_env_arg, required=True, help="env whose target and expert policies to use")
    p.add_argument("--method", default="SLTD", help="SLTD, SLTD-stationary, SLTD-one_step, SLTD (K=1), ...")
    p.add_argument("--cost", type=float, default=0.0)
    p.add_argument("--threshold", type=float, default=0.5)
    p.add_argument("--alpha", type=float, default=1.0, help="Mozannar's alpha")
    p.add_argument("--samples", type=_positive(int), default=200)
    p.add_argument("--bootstraps", type=_positive(int), default=5)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True)
    p.set_defaults(func=cmd_fit)

    p = sub.add_parser("evaluate", help="evaluate a saved DeferralPolicy (Monte-Carlo, and exact when possible)")
    p.add_argument("--env", type=_env_arg, required=True)
    p.add_argument("--policy", required=True, help="a DeferralPolicy .npz")
    p.add_argument("--episodes", type=_positive(int), default=1000)
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser("sweep", help="sweep the paper's grids: one task per (env, seed, method), resumable")
    p.add_argument("--env", nargs="+", default=["synthetic"], help="short names, or 'all'")
    p.add_argument("--methods", nargs="+", help="default: every available method")
    p.add_argument("--results", default="results.jsonl", help="append-only JSON-lines results file")
    p.add_argument("--profile", choices=["fast", "full"], default="full")
    _add_sweep_options(p)
    p.set_defaults(func=cmd_sweep)

    p = sub.add_parser("report", help="tables (and trade-off figures) from a results file")
    p.add_argument("--results", default="results.jsonl")
    p.add_argument("--figures", help="folder for PNG figures")
    p.set_defaults(func=cmd_report)

    p = sub.add_parser("reproduce", help="run the study and print the paper's tables, write figures")
    p.add_argument("--env", default="synthetic", help="synthetic, diabetes, hiv1, hiv2 or all")
    p.add_argument("--out", default="sltd-results", help="folder for results.jsonl, table.md, figures/")
    p.add_argument("--full", action="store_true", help="the paper's protocol (5 seeds) instead of the fast default")
    p.add_argument("--no-figures", action="store_true")
    _add_sweep_options(p)
    p.set_defaults(func=cmd_reproduce)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``sltd`` console script."""
    args = build_parser().parse_args(argv)
    if args.command == "reproduce" and args.env != "all":
        from agents.experiments.registry import ENVS, available_envs

        if args.env not in ENVS or args.env not in available_envs():
            raise SystemExit(
                f"sltd reproduce: unknown or unavailable env {args.env!r}; choose from {available_envs() + ['all']}"
            )
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
