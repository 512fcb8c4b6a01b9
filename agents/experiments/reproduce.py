"""``sltd reproduce``: sweep, tables and figures for one env or for all of them."""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from agents.data import collect
from agents.deferral import DeferralPolicy
from agents.experiments import plots
from agents.experiments.backends import run_sweep
from agents.experiments.claims import (
    check_claims,
    format_claims,
    format_paired,
    paired_difference,
    reported_returns,
)
from agents.experiments.paper import SCALE_DIFFERS
from agents.experiments.registry import DEFAULT_METHODS, ENVS, available_envs, check_requirements, make_env
from agents.experiments.report import format_table, summarize
from agents.experiments.study import deferral_maps
from agents.experiments.tasks import TaskConfig, logging_policy, make_tasks
from agents.experiments.trajectories import rollouts
from agents.sltd import SLTD
from agents.uncertainty import exact_decomposition

#: Seeds per profile: "fast" is the README's main command (minutes on 2 cores), "full" the paper's protocol.
PROFILES = {"fast": 2, "full": 5}
#: The budget of both profiles: the paper's K, bootstraps and evaluation episodes; a
#: 100-episode screen per grid point where there is no exact value.
STUDY = TaskConfig(n_samples=200, n_bootstraps=5, n_eval=1000, n_screen=100)


def reproduce(
    envs: list[str],
    *,
    out: str | os.PathLike = "sltd-results",
    # Called with each table as soon as the sweep is done, then with a line per figure
    # before it is drawn and after it is written (None: silent).
    echo: Callable[[str], None] | None = None,
    profile: str = "fast",
    seeds: int | None = None,
    methods: list[str] | None = None,
    backend: str = "local",
    workers: int | None = None,
    address: str | None = None,
    figures: bool = True,
    progress: bool = True,
    config: TaskConfig | None = None,
    rerun: bool = False,
) -> dict[str, Any]:
    """Run the study for ``envs`` and write ``results.jsonl``, ``table.md`` and figures to ``out``.

    ``rerun`` recomputes the tasks that ``results.jsonl`` holds under another configuration
    (:func:`~agents.experiments.backends.run_sweep`); without it they are refused.

    Returns:
        ``{"summary": ..., "tables": {env: str}, "figures": [paths]}``.

    Raises:
        ValueError: for an unknown profile or env.
        ImportError: before the first task runs, for an env whose optional package is
            missing, with the command that installs it.
    """
    if profile not in PROFILES:
        raise ValueError(f"profile must be one of {list(PROFILES)}, got {profile!r}")
    envs = available_envs() if envs == ["all"] else envs
    for env in envs:
        if env not in ENVS or env not in available_envs():  # the figures need a short name's settings
            raise ValueError(f"unknown or unavailable env {env!r}; choose from {available_envs() + ['all']}")
    check_requirements(envs, backend=backend)
    say = echo or (lambda _: None)
    cfg = config or STUDY
    out = Path(out)
    tasks = make_tasks(envs, range(seeds or PROFILES[profile]), methods or list(DEFAULT_METHODS), cfg)
    sweep = {"backend": backend, "workers": workers, "address": address, "progress": progress, "rerun": rerun}
    rows = run_sweep(tasks, out / "results.jsonl", **sweep)
    summary = summarize(rows)
    at_paper = summarize(rows, stage="paper")
    methods_in_order = [m for m in (methods or list(DEFAULT_METHODS))]
    tables = {
        env: _tables(env, summary, at_paper) + "\n\n" + format_paired(rows, env, methods_in_order) for env in envs
    }
    tables["claims"] = format_claims(check_claims(rows, envs))
    (out / "table.md").write_text("\n\n".join(f"```\n{t}\n```" for t in tables.values()) + "\n")
    for table in tables.values():
        say(f"{table}\n")
    say(f"wrote {out / 'table.md'}")
    paths: list[Path] = []
    if figures:
        for env in envs:
            say(f"drawing figures for {env} in {out / 'figures'} (each refits on the batch data)")
            paths += _figures(env, rows, summary, out / "figures", cfg, say)
    return {"summary": summary, "tables": tables, "figures": paths, "rows": rows}


#: The sensitivity grid, declared in the CHANGELOG before any run: one factor at a time
#: around the declared setting, at one seed. ``batch`` multiplies the env's declared batch
#: size; ``epsilon`` mixes the logging policy with the uniform one.
SENSITIVITY_BATCH = (0.25, 1.0, 4.0)
SENSITIVITY_EPSILON = (0.0, 0.1, 0.3)
SENSITIVITY_METHODS = ("SLTD", "SLTD-one_step", "DisagreementDefer", "expert", "target")
SENSITIVITY_SEED = 0


def sensitivity_settings(env: str) -> list[tuple[str, int, float]]:
    """``(label, batch episodes, logging epsilon)`` of the declared sensitivity grid for ``env``."""
    base = ENVS[env][1]
    out = [(f"batch x{m:g}", max(1, int(m * base + 0.5)), 0.0) for m in SENSITIVITY_BATCH]
    out += [(f"epsilon {e:g}", base, e) for e in SENSITIVITY_EPSILON if e > 0]
    return out


def sensitivity(
    envs: list[str],
    *,
    out: str | os.PathLike = "sltd-results",
    echo: Callable[[str], None] | None = None,
    config: TaskConfig | None = None,
    methods: tuple[str, ...] = SENSITIVITY_METHODS,
    **sweep: Any,
) -> dict[str, str]:
    """The declared sensitivity study: the main rows at each setting of the grid, one seed.

    Each setting is its own sweep (its own results file under ``out/sensitivity``, so it
    resumes and refuses foreign results like any sweep). The table shows each method's
    value and the paired difference SLTD − DisagreementDefer on the same reported episodes.

    Returns:
        ``{env: table}``.
    """
    say = echo or (lambda _: None)
    cfg = config or STUDY
    folder = Path(out) / "sensitivity"
    tables = {}
    for env in envs:
        lines = [f"== {env}: sensitivity (seed {SENSITIVITY_SEED}; declared grid)"]
        head = f"{'setting':<14}{'episodes':>9}" + "".join(f"{m:>20}" for m in methods) + f"{'SLTD − Disagr.':>22}"
        lines += [head, "-" * len(head)]
        for label, n, eps in sensitivity_settings(env):
            c = replace(cfg, n_episodes=n, logging_epsilon=eps)
            tasks = make_tasks([env], [SENSITIVITY_SEED], list(methods), c)
            name = label.replace(" ", "_").replace(".", "p")
            rows = run_sweep(tasks, folder / f"{env}_{name}.jsonl", **sweep)
            summary = summarize(rows).get(env, {})
            cells = "".join(
                f"{summary[m].mc.value_mean:>11.3f} ± {summary[m].mc.value_se2:<6.3f}" if m in summary else f"{'—':>20}"
                for m in methods
            )
            ret = reported_returns(rows)
            d = None
            if (env, "SLTD") in ret and (env, "DisagreementDefer") in ret:
                d = paired_difference(ret[(env, "SLTD")], ret[(env, "DisagreementDefer")])
            diff = f"{d.mean:>+13.3f} ± {2 * d.se_episode:<6.3f}" if d else f"{'—':>22}"
            lines.append(f"{label:<14}{n:>9}{cells}{diff}")
        tables[env] = "\n".join(lines)
        say(tables[env] + "\n")
    if tables:
        (folder / "table.md").write_text("\n\n".join(f"```\n{t}\n```" for t in tables.values()) + "\n")
    return tables


def _tables(env: str, summary: dict, at_paper: dict) -> str:
    """The env's table, and under it the same methods at the paper's best parameters."""
    main = format_table(summary.get(env, {}), env)
    if env not in at_paper:
        return main
    scale = f" (scale differs: {SCALE_DIFFERS[env]})" if env in SCALE_DIFFERS else ""
    title = f"== {env} at the paper's best parameters (Appendix tables; no selection){scale}"
    return f"{main}\n\n{format_table(at_paper[env], env, title=title)}"


def _figures(
    env: str, rows: list[dict[str, Any]], summary: dict, folder: Path, cfg: TaskConfig, say: Callable[[str], None]
) -> list[Path]:
    def wrote(path: Path) -> Path:
        say(f"  wrote {path}")
        return path

    e = make_env(env)
    u = e.unwrapped
    tar, exp = u.target_policy, u.expert_policy
    paths = [wrote(plots.plot_tradeoff(rows, env, folder / f"{env}_tradeoff.png"))]
    say("  deferral maps: fitting every SLTD variant at c = 0")
    data = collect(e, logging_policy(e), n_episodes=cfg.n_episodes or ENVS[env][1], seed=0)
    maps = deferral_maps(data, tar, exp, n_samples=cfg.n_samples, n_bootstraps=cfg.n_bootstraps, seed=0)
    paths.append(wrote(plots.plot_deferral_maps(maps, folder / f"{env}_deferral_maps.png", title=f"{env}, c = 0")))
    best = summary[env].get("SLTD")
    if best is None:
        return paths
    p = best.params
    say(f"  trajectories: SLTD at its best point (c = {p['c']:g}, tau = {p['tau']:g}), target and expert, 300 episodes")
    agent = SLTD(cost=p["c"], threshold=p["tau"], n_samples=cfg.n_samples, n_bootstraps=cfg.n_bootstraps, seed=0)
    g = agent.fit(data, tar, exp)
    T, S = g.probabilities.shape
    rules = {"target": DeferralPolicy.never(T, S), "expert": DeferralPolicy.always(T, S), "SLTD": g}
    runs = {name: rollouts(e, tar, exp, rule, n_episodes=300, seed=1) for name, rule in rules.items()}
    paths.append(wrote(plots.plot_trajectories(runs, folder / f"{env}_trajectories.png", title=env)))
    say("  uncertainty: decomposing SLTD's first deferrals on all the data and on 1/20 of it")
    # As the paper's Table "interpret_decomp": the batch data of the sweep, and a low-data
    # regime in which modeling (epistemic) uncertainty is visible.
    decomps = {}
    for label, d in (("all data", data), ("1/20 of the data", data.select(np.arange(max(2, data.n_episodes // 20))))):
        try:
            fit = agent.fit(d, tar, exp)
            # Exact first- and second-moment DPs on each sampled MDP (no Monte-Carlo noise).
            decomps[f"{env}, {label}\n({d.n_episodes} episodes)"] = exact_decomposition(
                d, tar, exp, fit, env=e, agent=agent, n_models=200, seed=0
            )
        except ValueError:  # that fit never defers: nothing to decompose
            continue
    if decomps:
        paths.append(wrote(plots.plot_uncertainty(decomps, folder / f"{env}_uncertainty.png")))
    return paths
