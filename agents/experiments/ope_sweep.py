"""``sltd sweep --data``: every method's grid fitted on logged records, ranked by OPE.

No simulator: each method's (c, tau) grid is fitted on the dataset and ranked by
:func:`agents.select` (by default DR on the lower end of the 95% interval), and the result
is a JSON file of kind :data:`OPE_SWEEP_KIND` and format :data:`OPE_SWEEP_FORMAT_VERSION`
holding the dataset's and the policy files' hashes and every grid point's estimate
(``screen: "ope"``). No true value is claimed: the interval of a chosen point was measured
on the very records that chose it. The command line (``agents.cli``) parses the options and
prints :func:`format_ope_sweep`.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from gymnasium import spaces

#: ``sltd sweep --data`` results: a JSON file of this kind and format version.
OPE_SWEEP_KIND = "sltd-ope-sweep"
OPE_SWEEP_FORMAT_VERSION = 1


def _file_sha256(path: str) -> str:
    import hashlib

    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def ope_sweep(
    data: Any,
    target: str,
    expert: str,
    methods: Sequence[str],
    seeds: Sequence[int],
    config: Any,
    *,
    by: str = "dr",
    criterion: str = "low",
    n_boot: int = 2000,
    data_path: str | None = None,
) -> dict[str, Any]:
    """Every method's grid fitted on logged data and ranked by off-policy evaluation.

    The data-only sweep: no simulator, so no true or Monte-Carlo value. For each (seed,
    method) the method is fitted on its whole grid (the sweep's ``costs``, ``thresholds``,
    ``alphas``, K and B of ``config``, the method seeded by ``seed``) and the grid ranked by
    :func:`agents.select` (``by`` on the ``criterion``, the OPE resamples seeded by
    ``seed``); its best point is the method's ``"final"`` row. The logging policy is taken
    to be the expert (``behavior_policy=None``), as on the sltd envs (pi_b = pi_0).

    Args:
        data: An :class:`agents.EpisodeDataset` with Discrete observations.
        target, expert: ``.npz`` policy tables ((S, A), tiled over the data's horizon, or
            (T, S, A)), pinned by their SHA-256 hash in the result.
        methods: Registered methods (:data:`agents.experiments.registry.METHODS`).
        seeds: Seeds of the methods and of the OPE resamples.
        config: A :class:`~agents.experiments.tasks.TaskConfig` (its K, B and grids).
        by, criterion, n_boot: As for :func:`agents.select`.
        data_path: The dataset's file, recorded with its hash.

    Returns:
        JSON-ready ``{"kind", "format_version", "version", "data", "policies", "config",
        "rows"}``; every row has ``screen: "ope"``, ``stage`` ``"screen"`` (every grid
        point) or ``"final"`` (the method's chosen one), its OPE ``value``, ``low``,
        ``high``, ``se``, ``ess`` and ``coverage``.

    Raises:
        ValueError: for data without Discrete observations, a bad seed, an unknown method,
            policies whose horizon, states or actions are not the data's, and what
            :func:`agents.select` refuses.
    """
    import numpy as np

    import sltd_envs
    from agents.experiments.registry import METHODS, fit_method_grid, make_agent
    from agents.experiments.tasks import PolicyFile, check_seeds
    from agents.selection import select
    from sltd_envs.core.policies import as_policy, check_policy_horizon

    if not isinstance(data.observation_space, spaces.Discrete):
        raise ValueError(
            f"a --data sweep needs Discrete observations; these are {type(data.observation_space).__name__} "
            "(discretize the states first)"
        )
    seeds, methods = [int(s) for s in seeds], list(methods)
    check_seeds(seeds)
    for m in methods:
        if m not in METHODS:
            raise ValueError(f"unknown method {m!r}; choose from {list(METHODS)}")
    T, S, A = int(data.horizon), int(data.observation_space.n), int(data.n_actions)
    files = {"target": PolicyFile.of(target, "target"), "expert": PolicyFile.of(expert, "expert")}
    pols = {}
    for role, pf in files.items():
        pol = as_policy(pf.read(), horizon=T, name=role)
        where = f"the {role} policy ({pf.path})"
        check_policy_horizon(pol, T, f"{role} policy ({pf.path})")  # it says "the ..."
        if pol.horizon != T or pol.table.shape[1:] != (S, A):
            raise ValueError(
                f"{where} is a {pol.table.shape} table, but the data have horizon {T}, {S} states and {A} actions: "
                f"pass an ({S}, {A}) or a ({T}, {S}, {A}) table"
            )
        pols[role] = pol
    tar, exp = pols["target"], pols["expert"]
    grid = {"costs": config.costs, "thresholds": config.thresholds, "alphas": config.alphas}
    rows: list[dict[str, Any]] = []
    for seed in seeds:
        for m in methods:
            agent = make_agent(m, n_samples=config.n_samples, n_bootstraps=config.n_bootstraps, seed=seed)
            fitted = fit_method_grid(agent, data, tar, exp, **grid)
            sel = select(
                {i: g for i, (_, g) in enumerate(fitted)}, data, tar, exp, by=by, criterion=criterion,
                seed=seed, n_boot=n_boot,
            )  # fmt: skip
            for i, (params, _) in enumerate(fitted):
                rows.append(_ope_row(m, seed, "screen", params, sel.results[i]))
            rows.append(_ope_row(m, seed, "final", fitted[sel.best_key][0], sel.best))
    return {
        "kind": OPE_SWEEP_KIND,
        "format_version": OPE_SWEEP_FORMAT_VERSION,
        "version": sltd_envs.__version__,
        "data": {
            "path": None if data_path is None else str(Path(data_path).resolve()),
            "sha256": None if data_path is None else _file_sha256(data_path),
            "n_episodes": int(data.n_episodes),
            "env_id": data.metadata.get("env_id"),
        },
        "policies": {role: pf.identity for role, pf in files.items()},
        "config": {
            "methods": methods,
            "seeds": seeds,
            "by": by,
            "criterion": criterion,
            "n_boot": int(n_boot),
            "behavior": "expert",
            "n_samples": config.n_samples,
            "n_bootstraps": config.n_bootstraps,
            **{k: [float(v) for v in vals] for k, vals in grid.items()},
        },
        "rows": [{k: (float(v) if isinstance(v, np.floating) else v) for k, v in r.items()} for r in rows],
    }


def _ope_row(method: str, seed: int, stage: str, params: dict, res: Any) -> dict[str, Any]:
    return {
        "method": method,
        "seed": seed,
        "stage": stage,
        "screen": "ope",  # ranked by off-policy evaluation: no true value is claimed
        "params": {k: float(v) for k, v in params.items()},
        "value": float(res.value),
        "low": float(res.low),
        "high": float(res.high),
        "se": float(res.se),
        "ess": float(res.ess),
        "coverage": float(res.coverage),
        "level": float(res.level),
        "n_episodes": int(res.n_episodes),
    }


def _ope_order(row: dict[str, Any], criterion: str) -> tuple[float, float]:
    return (row["low"] if criterion == "low" else row["value"], row["value"])


def format_ope_sweep(result: dict[str, Any]) -> str:
    """The methods' chosen points, ranked best first (starred) by the sweep's criterion, with intervals."""
    cfg = result["config"]
    finals = [r for r in result["rows"] if r["stage"] == "final"]
    # Stable: equals keep the sweep's (seed, method) order.
    finals.sort(key=lambda r: _ope_order(r, cfg["criterion"]), reverse=True)
    level = 100 * finals[0]["level"] if finals else 95.0
    what = f"the lower {level:g}% bound" if cfg["criterion"] == "low" else "the point estimate"
    head = f"{'':5}{'method':<30}{'seed':>5}{'value':>10}{'low':>10}{'high':>10}{'ESS':>9}{'cover':>7}  best params"
    lines = [
        f"== {result['data']['path'] or 'logged data'}: {result['data']['n_episodes']} episodes, ranked by "
        f"{cfg['by']} on {what} ({cfg['n_boot']} resamples)",
        head,
        "-" * len(head),
    ]
    for rank, r in enumerate(finals, start=1):
        params = ", ".join(f"{k}={v:g}" for k, v in r["params"].items()) or "—"
        mark = "*" if rank == 1 else " "
        lines.append(
            f"{mark}{rank:>3} {r['method']:<30}{r['seed']:>5}{r['value']:>10.4g}{r['low']:>10.4g}{r['high']:>10.4g}"
            f"{r['ess']:>9.1f}{r['coverage']:>7.3f}  {params}"
        )
    lines.append(
        "Off-policy estimates on the logged episodes (logging policy: the expert); no true value is claimed. "
        "Each method's point was chosen on these same episodes, so its interval is optimistic."
    )
    return "\n".join(lines)


def write_ope_sweep(result: dict[str, Any], path: str) -> Path:
    """Write a ``sltd sweep --data`` result as JSON, atomically (a kill leaves the old file or the new one)."""
    import json
    import os

    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text(json.dumps(result, indent=1) + "\n")
    os.replace(tmp, out)
    return out


def read_ope_sweep(path: str) -> dict[str, Any]:
    """Read a ``sltd sweep --data`` result.

    Raises:
        ValueError: for a file that is not one, or of another format version.
    """
    import json

    try:
        result = json.loads(Path(path).read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{path} is not valid JSON ({err})") from err
    if not isinstance(result, dict) or result.get("kind") != OPE_SWEEP_KIND:
        raise ValueError(f"{path} is not an sltd sweep --data result (kind {OPE_SWEEP_KIND!r})")
    if result.get("format_version") != OPE_SWEEP_FORMAT_VERSION:
        raise ValueError(
            f"{path} has format version {result.get('format_version')!r}; this sltd reads version "
            f"{OPE_SWEEP_FORMAT_VERSION} only"
        )
    return result
