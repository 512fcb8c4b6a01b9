"""The paper's figures with matplotlib (the ``plot`` extra), saved as PNG.

* :func:`plot_tradeoff`: value against deferral frequency over every method's grid
  (Figure "lineplot_all").
* :func:`plot_deferral_maps`: g~(s, t) per SLTD variant (Figure "def_policy_plot").
* :func:`plot_trajectories`: cumulative return and deferral rate along the episode with
  bands of one standard deviation (Figure "trajectories").
* :func:`plot_uncertainty`: epistemic and aleatoric variance at the first deferral (Table
  "interpret_decomp").
"""

from __future__ import annotations

import os
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np


def _plt():
    try:
        import matplotlib

        matplotlib.use("Agg")  # files only: no display needed
        import matplotlib.pyplot as plt
    except ImportError as err:  # pragma: no cover - depends on the extra
        raise ImportError("figures need matplotlib: pip install 'sltd[plot]'") from err
    return plt


def _save(fig: Any, path: str | os.PathLike) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    _plt().close(fig)
    return path


def plot_tradeoff(rows: list[dict[str, Any]], env: str, path: str | os.PathLike) -> Path:
    """Value (exact when known, else Monte-Carlo) against deferral frequency, per method."""
    plt = _plt()
    pts: dict[str, dict[tuple, list[tuple[float, float]]]] = defaultdict(lambda: defaultdict(list))
    for r in rows:
        if r["env"] != env or r["stage"] != "screen":
            continue
        ex = r.get("exact")
        value, freq = (ex["value"], ex["defer_frequency"]) if ex else (r["value_mean"], r["defer_frequency"])
        pts[r["method"]][tuple(sorted(r["params"].items()))].append((freq, value))
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for method, grid in pts.items():
        xy = np.array([np.mean(v, axis=0) for v in grid.values()])  # mean over seeds per grid point
        order = np.argsort(xy[:, 0])
        marker = "*" if method in ("target", "expert") else "o"
        ax.plot(
            xy[order, 0], xy[order, 1], marker=marker, ms=5 if marker == "o" else 12, lw=0.8, alpha=0.8, label=method
        )
    ax.set_xlabel("deferral frequency")
    ax.set_ylabel("value (not cost-penalized)")
    ax.set_title(f"{env}: value against deferral frequency over each method's grid")
    ax.legend(fontsize=7, ncol=2)
    ax.grid(alpha=0.3)
    return _save(fig, path)


def plot_deferral_maps(maps: dict[str, np.ndarray], path: str | os.PathLike, *, title: str = "") -> Path:
    """Heat maps of g~(s, t) (states on the y axis, steps on the x axis), one row per variant."""
    plt = _plt()
    fig, axes = plt.subplots(len(maps), 1, figsize=(8, 2.4 * len(maps)), squeeze=False)
    fig.subplots_adjust(hspace=0.5)
    for ax, (name, g) in zip(axes[:, 0], maps.items(), strict=True):
        im = ax.imshow(np.asarray(g).T, origin="lower", aspect="auto", vmin=0, vmax=1, cmap="viridis")
        ax.set_ylabel("state")
        ax.set_title(name, fontsize=9)
    axes[-1, 0].set_xlabel("step t")
    fig.colorbar(im, ax=axes[:, 0].tolist(), label="g~(s, t)")
    if title:
        fig.suptitle(title)
    return _save(fig, path)


def plot_trajectories(runs: dict[str, dict[str, np.ndarray]], path: str | os.PathLike, *, title: str = "") -> Path:
    """Cumulative return (mean ± 1 sd over rollouts) and the deferral rate per step."""
    plt = _plt()
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(7, 5.5), sharex=True)
    for name, run in runs.items():
        cum = np.cumsum(run["rewards"], axis=1)
        mean, sd = cum.mean(axis=0), cum.std(axis=0)
        t = np.arange(1, cum.shape[1] + 1)
        ax1.plot(t, mean, label=name)
        ax1.fill_between(t, mean - sd, mean + sd, alpha=0.2)
        alive = np.maximum(run["alive"].sum(axis=0), 1)
        ax2.plot(np.arange(cum.shape[1]), run["deferred"].sum(axis=0) / alive, label=name)
    ax1.set_ylabel("cumulative return")
    ax1.legend(fontsize=8)
    ax1.grid(alpha=0.3)
    ax2.set_ylabel("deferral rate")
    ax2.set_xlabel("step t")
    ax2.grid(alpha=0.3)
    if title:
        fig.suptitle(title)
    return _save(fig, path)


def plot_uncertainty(decomps: dict[str, Any], path: str | os.PathLike) -> Path:
    """Stacked bars of aleatoric and epistemic variance at the first deferral, one bar per entry."""
    plt = _plt()
    names = list(decomps)
    epi = np.array([decomps[n].epistemic for n in names])
    ale = np.array([decomps[n].aleatoric for n in names])
    fig, ax = plt.subplots(figsize=(2.5 + 2.0 * len(names), 4.2))
    x = np.arange(len(names))
    ax.bar(x, ale, label="aleatoric", color="tab:blue")
    ax.bar(x, epi, bottom=ale, label="epistemic (modeling)", color="tab:orange")
    for i, n in enumerate(names):
        d = decomps[n]
        ax.text(
            i,
            0.5 * (ale[i] + epi[i]),
            f"t={d.t}, s={d.state}\n{d.epistemic_fraction:.1%}\nepistemic",
            ha="center",
            va="center",
            fontsize=8,
            color="white",
        )
    ax.set_xticks(x, names, fontsize=8)
    ax.set_ylabel("variance of the outcome")
    ax.set_title("uncertainty at SLTD's first deferral", pad=12)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    return _save(fig, path)
