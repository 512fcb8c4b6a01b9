"""Running a sweep's tasks: in-process, on a process pool or on Ray, longest tasks first."""

from __future__ import annotations

import functools
import os
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

from agents.experiments.results import append_results, load_results
from agents.experiments.tasks import Task, run_task

#: Relative cost of a task, by env and by method, measured on this machine (HIV SLTD fits
#: with K = 200 dominate); used only to order the work.
_ENV_COST = {"synthetic": 0.05, "diabetes": 1.0, "hiv1": 2.0, "hiv2": 2.0}
_METHOD_COST = {"SLTD": 4.0, "SLTD-stationary": 4.0, "SLTD-one_step": 4.0, "Mozannar": 1.0}


def task_cost(task: Task) -> float:
    """A rough relative cost of ``task`` (for scheduling the longest first)."""
    k1 = task.method.endswith("(K=1)")
    return _ENV_COST.get(task.env, 1.0) * (1.0 if k1 else _METHOD_COST.get(task.method, 0.5))


def run_sweep(
    tasks: list[Task],
    results: str | os.PathLike,
    *,
    backend: str = "local",
    workers: int | None = None,
    address: str | None = None,
    progress: bool = True,
) -> list[dict[str, Any]]:
    """Run the tasks not yet in ``results`` and return all complete rows.

    Args:
        tasks: From :func:`~agents.experiments.tasks.make_tasks`.
        results: JSON-lines file, created if missing, appended to, resumed from
            (:mod:`agents.experiments.results`).
        backend: ``"local"`` (in-process), ``"process"`` (a process pool) or ``"ray"``.
        workers: Pool size (process) or CPUs for a local Ray cluster.
        address: Ray cluster address (``"auto"`` joins a running cluster).
        progress: Show a tqdm progress bar when tqdm is installed.
    """
    path = Path(results)
    path.parent.mkdir(parents=True, exist_ok=True)
    done = {r["task"] for r in load_results(path, repair=True)}
    # Longest tasks first (LPT scheduling) so no worker idles through a long tail; every
    # task is seeded by its own key, so the order never changes a result.
    pending = sorted((t for t in tasks if t.key not in done), key=task_cost, reverse=True)
    bar = _progress(len(tasks), len(tasks) - len(pending), progress)
    try:
        for fut in _submit(pending, backend, workers, address):
            task, rows = fut.result()
            append_results(path, rows)
            if bar is not None:
                bar.set_postfix_str(task.key, refresh=False)
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    keys = {t.key for t in tasks}
    return [r for r in load_results(path) if r["task"] in keys]


def _submit(tasks: list[Task], backend: str, workers: int | None, address: str | None) -> Iterator[Future]:
    if backend == "local":
        for t in tasks:
            yield _pair(t, functools.partial(run_task, t))
        return
    if backend == "process":
        import multiprocessing as mp

        n = workers or os.cpu_count() or 1
        threads = max(1, (os.cpu_count() or 1) // n)
        with ProcessPoolExecutor(max_workers=n, mp_context=mp.get_context("spawn")) as pool:
            futs = {pool.submit(run_task, t, threads): t for t in tasks}
            for f in as_completed(futs):
                yield _pair(futs[f], f.result)
        return
    if backend == "ray":
        try:
            import ray
        except ImportError as err:
            raise ImportError("the Ray backend needs the ray extra: pip install 'sltd[ray]'") from err
        started = False
        if not ray.is_initialized():
            kwargs: dict[str, Any] = {"address": address} if address else {"num_cpus": workers}
            ray.init(include_dashboard=False, log_to_driver=False, **kwargs)
            started = True
        try:
            remote = ray.remote(num_cpus=1)(run_task)
            futs = {remote.remote(t, 1).future(): t for t in tasks}
            for f in as_completed(futs):
                yield _pair(futs[f], f.result)
        finally:
            if started:
                ray.shutdown()
        return
    raise ValueError(f"backend must be 'local', 'process' or 'ray', got {backend!r}")


def _pair(task: Task, result: Callable[[], list[dict[str, Any]]]) -> Future:
    out: Future = Future()
    try:
        out.set_result((task, result()))
    except BaseException as err:  # surfaced by the caller's .result()
        out.set_exception(err)
    return out


def _progress(total: int, initial: int, enabled: bool):
    if not enabled:
        return None
    try:
        from tqdm import tqdm
    except ImportError:
        return None
    return tqdm(total=total, initial=initial, desc="sweep", unit="task")
