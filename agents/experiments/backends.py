"""Running a sweep's tasks: in-process, on a process pool or on Ray, longest tasks first."""

from __future__ import annotations

import ctypes
import functools
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

from agents.experiments.results import append_results, config_diff, load_results, write_results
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
    rerun: bool = False,
) -> list[dict[str, Any]]:
    """Run the tasks not yet in ``results`` and return the rows of ``tasks``.

    A task is reused only when the file holds it under the same configuration (the same
    :attr:`~agents.experiments.tasks.Task.config_hash`); "resuming: N of M tasks already
    done" goes to stderr when any is.

    Args:
        tasks: From :func:`~agents.experiments.tasks.make_tasks`.
        results: JSON-lines file, created if missing, appended to, resumed from
            (:mod:`agents.experiments.results`).
        backend: ``"local"`` (in-process), ``"process"`` (a process pool) or ``"ray"``.
        workers: Pool size (process) or CPUs for a local Ray cluster.
        address: Ray cluster address (``"auto"`` joins a running cluster).
        progress: Show a tqdm progress bar when tqdm is installed.
        rerun: Recompute the tasks that the file holds under another configuration,
            replacing their rows, instead of refusing.

    Raises:
        ValueError: for a corrupt results file
            (:func:`~agents.experiments.results.load_results`), or, without ``rerun``,
            a task the file holds under another configuration (naming the fields that differ).
    """
    path = Path(results)
    path.parent.mkdir(parents=True, exist_ok=True)
    done = _reusable(tasks, path, rerun)
    if done:  # said even when quiet: the table that follows is not all this run's work
        print(f"resuming: {len(done)} of {len(tasks)} tasks already done", file=sys.stderr)  # noqa: T201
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
    wanted = {(t.key, t.config_hash) for t in tasks}
    return [r for r in load_results(path) if (r["task"], r["config_hash"]) in wanted]


def _reusable(tasks: list[Task], path: Path, rerun: bool) -> set[str]:
    """Keys of the tasks the file already holds under their own configuration.

    Rows of a task held under another configuration are dropped from the file with
    ``rerun`` (so that it runs again), and refused without.
    """
    rows = load_results(path, repair=True)
    stored = {r["task"]: r for r in rows if r["stage"] == "final"}
    stale = [t for t in tasks if t.key in stored and stored[t.key]["config_hash"] != t.config_hash]
    gone = {t.key for t in stale}
    if stale and not rerun:
        t = stale[0]
        diff = "; ".join(config_diff(stored[t.key]["config"], t.identity))
        more = f" and {len(gone) - 1} more tasks" if len(gone) > 1 else ""
        raise ValueError(
            f"{path} holds task {t.key}{more} from a run with another configuration: {diff}. "
            "Rerun with --rerun (rerun=True) to recompute them, or write to another results file"
        )
    if stale:
        write_results(path, [r for r in rows if r["task"] not in gone])
    return {t.key for t in tasks if t.key in stored and t.key not in gone}


def _submit(tasks: list[Task], backend: str, workers: int | None, address: str | None) -> Iterator[Future]:
    if backend == "local":
        for t in tasks:
            yield _pair(t, functools.partial(run_task, t))
        return
    if backend == "process":
        import multiprocessing as mp

        n = workers or os.cpu_count() or 1
        threads = max(1, (os.cpu_count() or 1) // n)
        ctx = mp.get_context("spawn")
        with ProcessPoolExecutor(n, mp_context=ctx, initializer=_watch_parent, initargs=(os.getpid(),)) as pool:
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


def _watch_parent(parent: int) -> None:
    """Pool-worker initializer: exit as soon as the process that started the pool dies.

    A SIGKILLed sweep runs no cleanup, so its workers would run on, reparented, and the
    resource tracker with them (it waits for its last client to go).
    """
    if sys.platform.startswith("linux"):
        # The kernel's signal is immediate, even while a task holds the GIL in compiled code. It
        # follows the thread that started the worker: the sweep's own, which outlives the pool.
        pr_set_pdeathsig = 1
        ctypes.CDLL(None).prctl(pr_set_pdeathsig, signal.SIGKILL)
    if os.getppid() != parent:  # it died before the watch began
        os._exit(1)
    threading.Thread(target=_exit_with, args=(parent,), daemon=True, name="sltd-parent-watch").start()


def _exit_with(parent: int) -> None:
    # Everywhere (the portable watch): reparenting changes the parent's pid.
    while os.getppid() == parent:
        time.sleep(0.5)
    os._exit(1)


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
