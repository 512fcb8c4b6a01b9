"""Sweeps of the paper's grids: tasks, backends (in-process, process pool, Ray), resumable results.

A *task* is one (env, seed, method). Inside it the batch data for (env, seed) is
collected, the method is fitted on its whole parameter grid at once (SLTD reuses one set
of posterior draws for every (c, tau)), every grid point is scored (exactly on tabular
envs, on a fitted model for HIV, and otherwise by a short Monte-Carlo screen of the whole
grid in one batched rollout on common random numbers, :func:`agents.evaluate_many`), and
the best one is evaluated with
``n_eval`` episodes. Tasks are seeded by their own (env, seed) only, so every backend
gives identical results.

Results stream to an append-only JSON-lines file: each finished task appends all of its
rows in one write, each row carrying its task key and the task's row count. On start a
sweep reads the file, drops a torn last line and the rows of any task that is not
complete (rewriting the file atomically), and runs only the missing tasks, so a killed
sweep resumes with nothing lost and nothing duplicated.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

import sltd_envs
from agents.baselines import ALPHAS
from agents.data import collect
from agents.deferral import DeferralPolicy
from agents.evaluation import evaluate, evaluate_many, exact_value
from agents.experiments.sweep import COSTS, THRESHOLDS
from agents.sltd import SLTD, set_threads

#: Short env names used on the command line -> (env id, default batch episodes).
ENVS: dict[str, tuple[str, int]] = {
    "synthetic": ("sltd/Synthetic-v0", 1000),
    "diabetes": ("sltd/DiabetesDrift-v0", 10),
    "hiv1": ("sltd/HIV-CaseI-v0", 100),
    "hiv2": ("sltd/HIV-CaseII-v0", 100),
}
#: Constructor arguments of the sweep's envs. The tabular methods need discrete states,
#: so the HIV envs run on their 100-state grid.
ENV_KWARGS: dict[str, dict[str, Any]] = {"hiv1": {"observation": "grid"}, "hiv2": {"observation": "grid"}}
#: Envs whose grid points are screened on a maximum-likelihood model of the dynamics, fitted
#: from a large rollout set, as the paper evaluates HIV (exact screening where a true model
#: exists; Monte-Carlo screening otherwise).
MLE_SCREEN = {"hiv1", "hiv2"}

RESULTS_FORMAT_VERSION = 1


def available_envs() -> list[str]:
    """Short names of the envs registered in this install."""
    return [name for name, (env_id, _) in ENVS.items() if env_id in sltd_envs.ENV_IDS]


def resolve_env(name: str) -> str:
    """Short name or env id -> env id, with a clear error for unknown names."""
    if name in ENVS:
        env_id = ENVS[name][0]
    else:
        env_id = name
    if env_id not in sltd_envs.ENV_IDS:
        raise ValueError(f"unknown or unavailable env {name!r}; choose from {available_envs()} or a registered id")
    return env_id


# --- methods ---------------------------------------------------------------------------------
Fitted = list[tuple[dict[str, float], DeferralPolicy]]


def _sltd(variant: str, k1: bool) -> Callable[..., Fitted]:
    def fit(data, tar, exp, cfg: dict[str, Any], seed: int) -> Fitted:
        agent = SLTD(
            n_samples=1 if k1 else cfg["n_samples"], n_bootstraps=cfg["n_bootstraps"], variant=variant, seed=seed
        )
        grid = agent.fit_grid(data, tar, exp, cfg["costs"], cfg["thresholds"])
        return [({"c": c, "tau": tau}, pol) for (c, tau), pol in grid.items()]

    return fit


def _fixed(always: bool) -> Callable[..., Fitted]:
    def fit(data, tar, exp, cfg, seed) -> Fitted:
        T, S = data.horizon, data.n_states
        return [({}, DeferralPolicy.always(T, S) if always else DeferralPolicy.never(T, S))]

    return fit


def _baseline(cls_name: str, with_alpha: bool = False) -> Callable[..., Fitted]:
    def fit(data, tar, exp, cfg, seed) -> Fitted:
        import agents

        cls = getattr(agents, cls_name)
        out = []
        for c in cfg["costs"]:
            for alpha in cfg["alphas"] if with_alpha else [None]:
                kwargs = {"cost": c} if alpha is None else {"cost": c, "alpha": alpha}
                try:
                    agent = cls(**kwargs, seed=seed)
                except TypeError:  # agents without randomness take no seed
                    agent = cls(**kwargs)
                params = {"c": c} if alpha is None else {"c": c, "alpha": alpha}
                out.append((params, agent.fit(data, tar, exp)))
        return out

    return fit


METHODS: dict[str, Callable[..., Fitted]] = {
    "SLTD": _sltd("full", False),
    "SLTD-stationary": _sltd("stationary", False),
    "SLTD-one_step": _sltd("one_step", False),
    "SLTD (K=1)": _sltd("full", True),
    "SLTD-stationary (K=1)": _sltd("stationary", True),
    "SLTD-one_step (K=1)": _sltd("one_step", True),
    "Augmented-MDP": _baseline("AugmentedMDP"),
    "Mozannar": _baseline("MozannarDefer", with_alpha=True),
    "Madras": _baseline("MadrasDefer"),
    "target": _fixed(False),
    "expert": _fixed(True),
}


def available_methods() -> list[str]:
    """Methods whose agents exist in this install."""
    import agents

    need = {"Augmented-MDP": "AugmentedMDP", "Mozannar": "MozannarDefer", "Madras": "MadrasDefer"}
    return [m for m in METHODS if m not in need or hasattr(agents, need[m])]


# --- tasks -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class TaskConfig:
    """Budget of one task (JSON-ready)."""

    n_episodes: int | None = None  #: batch episodes (None: the env's default)
    n_samples: int = 200
    n_bootstraps: int = 5
    n_eval: int = 1000  #: Monte-Carlo episodes for the best grid point
    n_screen: int = 200  #: Monte-Carlo episodes per grid point where no exact value exists
    n_model: int = 1000  #: episodes per policy for the MLE screening model (MLE_SCREEN envs)
    costs: tuple[float, ...] = COSTS
    thresholds: tuple[float, ...] = THRESHOLDS
    alphas: tuple[float, ...] = ALPHAS


@dataclass(frozen=True)
class Task:
    """One (env, seed, method) of a sweep."""

    env: str
    seed: int
    method: str
    config: TaskConfig = field(default_factory=TaskConfig)

    @property
    def key(self) -> str:
        """Identity of the task in the results file."""
        return f"{self.env}|{self.seed}|{self.method}"


def make_tasks(envs: Iterable[str], seeds: Iterable[int], methods: Iterable[str], config: TaskConfig) -> list[Task]:
    """The Cartesian product, validated."""
    envs, seeds, methods = list(envs), list(seeds), list(methods)
    for e in envs:
        resolve_env(e)
    for m in methods:
        if m not in METHODS:
            raise ValueError(f"unknown method {m!r}; choose from {list(METHODS)}")
        if m not in available_methods():
            raise ValueError(f"method {m!r} is not available in this install")
    return [Task(e, int(s), m, config) for e in envs for s in seeds for m in methods]


def make_env(name: str) -> gym.Env:
    """The sweep's env for a short name (or an env id), with its sweep arguments."""
    return gym.make(resolve_env(name), **ENV_KWARGS.get(name, {}))


_MLE_CACHE: dict[tuple[str, int], tuple[np.ndarray, np.ndarray, np.ndarray]] = {}


def screening_model(name: str, n_episodes: int = 1000) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Maximum-likelihood tabular model ``(P, R, d0)`` of an env without a true model.

    Fitted from ``n_episodes`` episodes of each of the target and the expert (seeded
    independently of every sweep seed), counting transitions per step; unvisited
    (s, a, t) get uniform rows and zero reward; ``d0`` is the empirical start-state
    distribution. Cached per process.

    Raises:
        ValueError: if episodes terminate early (the model would need a terminal state).
    """
    if (name, n_episodes) not in _MLE_CACHE:
        from agents.data import EpisodeDataset
        from agents.sltd.posterior import TabularPosterior

        env = make_env(name)
        u = env.unwrapped
        parts = [
            collect(env, pol, n_episodes, seed=987_654 + i) for i, pol in enumerate((u.target_policy, u.expert_policy))
        ]
        both = EpisodeDataset.concatenate(parts)
        if both.terminations.any():
            raise ValueError(f"{name}: MLE screening needs episodes that run to the horizon")
        tiny = 1e-9  # a vanishing prior: the posterior mean is the MLE where there is data
        post = TabularPosterior.from_dataset(both, prior=tiny, reward_prior=tiny, reward_model="normal_gamma")
        T, S = both.horizon, post.n_states
        P = np.stack([post.mean_transitions(t) for t in range(T)])
        visited = post.alpha.sum(axis=-1) > S * tiny * 2
        R = np.where(visited, np.stack([post.mean_rewards(t) for t in range(T)]), 0.0)
        starts = both.observations[np.concatenate([[0], np.cumsum(both.episode_lengths + 1)[:-1]])]
        d0 = np.bincount(starts, minlength=S) / len(starts)
        _MLE_CACHE[(name, n_episodes)] = (P, R, d0)
    return _MLE_CACHE[(name, n_episodes)]


def run_task(task: Task, threads: int | None = None) -> list[dict[str, Any]]:
    """Run one task and return its result rows (JSON-ready dicts)."""
    if threads is not None:
        set_threads(threads)
    cfg = asdict(task.config)
    env_id = resolve_env(task.env)
    env = make_env(task.env)
    u = env.unwrapped
    tar, exp = u.target_policy, u.expert_policy
    n_episodes = cfg["n_episodes"] or ENVS.get(task.env, (env_id, 100))[1]
    # The data depend on (env, seed) only, so every method of a seed sees the same D*.
    data = collect(env, exp, n_episodes=n_episodes, seed=task.seed)
    fitted = METHODS[task.method](data, tar, exp, cfg, task.seed)
    if hasattr(u, "transition_model"):
        screen, (P, R), d0 = "exact", u.transition_model(), 0
    elif task.env in MLE_SCREEN:
        screen, (P, R, d0) = "mle", screening_model(task.env, cfg["n_model"])
    else:
        screen = "mc"
    eval_seed = task.seed + 10_000
    rows: list[dict[str, Any]] = []
    scores = []
    if screen == "mc":  # one batched rollout on common random numbers for the whole grid
        mc_scores = evaluate_many(env, tar, exp, [pol for _, pol in fitted], n_episodes=cfg["n_screen"], seed=eval_seed)
    for i, (params, policy) in enumerate(fitted):
        if screen == "mc":
            score = mc_scores[i]
        else:
            score = exact_value(P, R, tar, exp, policy, initial_state=d0)
        scores.append(score.value_mean)
        row = _row(
            task,
            "screen",
            params,
            score,
            exact=score if screen == "exact" else None,
            n_episodes=cfg["n_screen"] if screen == "mc" else 0,
        )
        row["screen"] = screen  # "exact" (true model), "mle" (fitted model) or "mc" (Monte-Carlo)
        rows.append(row)
    best = int(np.argmax(scores))
    params, policy = fitted[best]
    mc = evaluate(env, tar, exp, policy, n_episodes=cfg["n_eval"], seed=eval_seed + 1)
    final = _row(task, "final", params, mc, exact=rows[best].get("exact"), n_episodes=cfg["n_eval"])
    final["probabilities"] = policy.probabilities.round(4).tolist()
    rows.append(final)
    for r in rows:
        r["n_rows"] = len(rows)
    return rows


def _row(task: Task, stage: str, params: dict, res: Any, *, exact: Any, n_episodes: int) -> dict[str, Any]:
    exact_dict = (
        exact
        if isinstance(exact, dict)
        else (None if exact is None else {"value": exact.value_mean, "defer_frequency": exact.defer_frequency})
    )
    return {
        "format_version": RESULTS_FORMAT_VERSION,
        "task": task.key,
        "env": task.env,
        "seed": task.seed,
        "method": task.method,
        "stage": stage,
        "params": dict(params),
        "value_mean": float(res.value_mean),
        "value_se2": float(res.value_se2),
        "defer_frequency": float(res.defer_frequency),
        "first_deferral": None if res.first_deferral is None else float(res.first_deferral),
        "n_episodes": n_episodes,
        "exact": exact_dict,
    }


# --- results file ----------------------------------------------------------------------------
def load_results(path: str | os.PathLike, *, repair: bool = False) -> list[dict[str, Any]]:
    """Rows of complete tasks in a results file (missing file: no rows).

    Args:
        path: The JSON-lines file.
        repair: Rewrite the file without a torn last line and without the rows of
            incomplete tasks (what a resuming sweep does).

    Raises:
        ValueError: for a line in the middle of the file that is not valid JSON, or a
            row of another format version.
    """
    path = Path(path)
    if not path.exists():
        return []
    raw = path.read_text()
    lines = raw.split("\n")
    torn = lines[-1] != ""  # a final line without its newline was cut off mid-write
    body = lines[:-1]
    rows = []
    for i, line in enumerate(body):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError as err:
            raise ValueError(f"{path}:{i + 1} is not valid JSON ({err}); the results file is corrupt") from err
        if row.get("format_version") != RESULTS_FORMAT_VERSION:
            raise ValueError(f"{path}:{i + 1} has format version {row.get('format_version')!r}")
        rows.append(row)
    counts: dict[str, int] = {}
    for r in rows:
        counts[r["task"]] = counts.get(r["task"], 0) + 1
    complete = [r for r in rows if counts[r["task"]] == r["n_rows"]]
    if repair and (torn or len(complete) != len(rows)):
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text("".join(json.dumps(r) + "\n" for r in complete))
        os.replace(tmp, path)
    return complete


def _append(path: Path, rows: list[dict[str, Any]]) -> None:
    with open(path, "a") as fh:
        fh.write("".join(json.dumps(r) + "\n" for r in rows))  # one write per task
        fh.flush()
        os.fsync(fh.fileno())


# --- backends --------------------------------------------------------------------------------
def _submit(tasks: list[Task], backend: str, workers: int | None, address: str | None) -> Iterator[Future]:
    if backend == "local":
        for t in tasks:
            fut: Future = Future()
            try:
                fut.set_result((t, run_task(t)))
            except BaseException as err:  # surfaced by the caller's .result()
                fut.set_exception(err)
            yield fut
        return
    if backend == "process":
        import multiprocessing as mp

        n = workers or os.cpu_count() or 1
        threads = max(1, (os.cpu_count() or 1) // n)
        with ProcessPoolExecutor(max_workers=n, mp_context=mp.get_context("spawn")) as pool:
            futs = {pool.submit(run_task, t, threads): t for t in tasks}
            for f in as_completed(futs):
                yield _pair(futs[f], f)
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
                yield _pair(futs[f], f)
        finally:
            if started:
                ray.shutdown()
        return
    raise ValueError(f"backend must be 'local', 'process' or 'ray', got {backend!r}")


def _pair(task: Task, fut: Future) -> Future:
    out: Future = Future()
    try:
        out.set_result((task, fut.result()))
    except BaseException as err:
        out.set_exception(err)
    return out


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
        tasks: From :func:`make_tasks`.
        results: JSON-lines file, created if missing, appended to, resumed from.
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
            _append(path, rows)
            if bar is not None:
                bar.set_postfix_str(task.key, refresh=False)
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    keys = {t.key for t in tasks}
    return [r for r in load_results(path) if r["task"] in keys]


def _progress(total: int, initial: int, enabled: bool):
    if not enabled:
        return None
    try:
        from tqdm import tqdm
    except ImportError:
        return None
    return tqdm(total=total, initial=initial, desc="sweep", unit="task")
