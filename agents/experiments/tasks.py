"""The tasks of a sweep: one (env, seed, method) each.

Inside a task the batch data for (env, seed) is collected, the method is fitted on its
whole parameter grid at once (:func:`~agents.experiments.registry.fit_method_grid`), and
the grid is ranked (:mod:`agents.experiments.ranking`): exactly on envs with a true
tabular model, on the MLE model for HIV (:data:`ENV_RANKING`; the *grid* HIV protocol,
see :mod:`agents.experiments.hiv`), and otherwise by a Monte-Carlo screen of the whole
grid on common random numbers. The best point is evaluated with ``n_eval`` episodes.
Tasks are seeded by their own (env, seed) only, so every backend gives identical results.
A task's identity (:attr:`Task.identity`) is its full configuration, hashed into every
result row, so that results made under another configuration are never taken for its own.
"""

from __future__ import annotations

import functools
import json
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field
from typing import Any

import sltd_envs
from agents.baselines import ALPHAS
from agents.data import collect
from agents.evaluation import EvalResult
from agents.experiments.ranking import Ranking, mle_model, select
from agents.experiments.registry import (
    COSTS,
    ENV_KWARGS,
    ENVS,
    METHODS,
    THRESHOLDS,
    FixedRule,
    fit_method_grid,
    make_agent,
    make_env,
    resolve_env,
)
from agents.experiments.results import RESULTS_FORMAT_VERSION, config_hash
from agents.sltd import set_threads

#: Envs ranked on a maximum-likelihood model of the dynamics (as the paper ranks HIV).
ENV_RANKING = {"hiv1": "mle", "hiv2": "mle"}
MODEL_SEED = 987_654  #: seed of the MLE model, apart from every sweep seed
LOGGING_POLICY = "expert"  #: the env policy that collects the batch data


@dataclass(frozen=True)
class TaskConfig:
    """Budget of one task (JSON-ready)."""

    n_episodes: int | None = None  #: batch episodes (None: the env's default)
    n_samples: int = 200
    n_bootstraps: int = 5
    n_eval: int = 1000  #: Monte-Carlo episodes for the best grid point
    n_screen: int = 200  #: Monte-Carlo episodes per grid point where no exact value exists
    n_model: int = 1000  #: rollouts of the MLE model (ENV_RANKING envs)
    n_finalists: int = 1  #: best-screened points evaluated with n_eval episodes (Monte-Carlo ranking)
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
        """The task's name in the results file; one configuration per name (:attr:`identity`)."""
        return f"{self.env}|{self.seed}|{self.method}"

    @functools.cached_property
    def identity(self) -> dict[str, Any]:
        """Everything the task's results depend on, JSON-ready: written into its final row.

        The env and its arguments, the method and all its arguments, the batch size and
        logging policy, K, B, the grids, the evaluation and screening budgets and the
        screening method, the seed, and the library and results format versions.
        """
        cfg = self.config
        agent = make_agent(self.method, n_samples=cfg.n_samples, n_bootstraps=cfg.n_bootstraps, seed=self.seed)
        identity = {
            "env": self.env,
            "env_id": resolve_env(self.env),
            "env_kwargs": ENV_KWARGS.get(self.env, {}),
            "method": self.method,
            "method_args": asdict(agent) if isinstance(agent, FixedRule) else agent.params,
            "seed": self.seed,
            "n_episodes": _batch_episodes(self),
            "logging_policy": LOGGING_POLICY,
            **{k: v for k, v in asdict(cfg).items() if k != "n_episodes"},
            "screen": screening(self.env),
            "version": sltd_envs.__version__,
            "format_version": RESULTS_FORMAT_VERSION,
        }
        # Tuples become lists, as in the file, so a stored identity compares equal to its task's.
        return json.loads(json.dumps(identity, default=_json_scalar))

    @property
    def config_hash(self) -> str:
        """The hash of :attr:`identity`, written into every row of the task."""
        return config_hash(self.identity)


def make_tasks(envs: Iterable[str], seeds: Iterable[int], methods: Iterable[str], config: TaskConfig) -> list[Task]:
    """The Cartesian product, validated."""
    envs, seeds, methods = list(envs), list(seeds), list(methods)
    for e in envs:
        resolve_env(e)
    for m in methods:
        if m not in METHODS:
            raise ValueError(f"unknown method {m!r}; choose from {list(METHODS)}")
    return [Task(e, int(s), m, config) for e in envs for s in seeds for m in methods]


@functools.cache
def screening(env: str) -> str:
    """How a task ranks the grid on ``env``: ``"exact"`` (true model), ``"mle"`` or ``"mc"``."""
    e = make_env(env)
    try:
        return "exact" if hasattr(e.unwrapped, "transition_model") else ENV_RANKING.get(env, "mc")
    finally:
        e.close()


def _batch_episodes(task: Task) -> int:
    return task.config.n_episodes or ENVS.get(task.env, ("", 100))[1]


def _json_scalar(value: Any) -> Any:
    if hasattr(value, "item"):  # a numpy scalar
        return value.item()
    raise TypeError(f"a task's configuration must be JSON-ready; got {value!r}")


def run_task(task: Task, threads: int | None = None) -> list[dict[str, Any]]:
    """Run one task and return its result rows (JSON-ready dicts)."""
    if threads is not None:
        set_threads(threads)
    cfg = task.config
    env = make_env(task.env)
    u = env.unwrapped
    tar, exp = u.target_policy, u.expert_policy
    # The data depend on (env, seed) only, so every method of a seed sees the same D*.
    data = collect(env, getattr(u, f"{LOGGING_POLICY}_policy"), n_episodes=_batch_episodes(task), seed=task.seed)
    agent = make_agent(task.method, n_samples=cfg.n_samples, n_bootstraps=cfg.n_bootstraps, seed=task.seed)
    fitted = fit_method_grid(agent, data, tar, exp, costs=cfg.costs, thresholds=cfg.thresholds, alphas=cfg.alphas)
    how = task.identity["screen"]
    model = None
    if how == "mle":
        model = mle_model(resolve_env(task.env), cfg.n_model, MODEL_SEED, **ENV_KWARGS.get(task.env, {}))
    eval_seed = task.seed + 10_000
    ranking = Ranking(how, model, cfg.n_screen, eval_seed, cfg.n_finalists, cfg.n_eval, eval_seed + 1)
    scores, best, mc = select(env, tar, exp, [g for _, g in fitted], ranking)
    rows = []
    for (params, _), sc in zip(fitted, scores, strict=True):
        row = _row(
            task, "screen", params, sc, exact=sc if how == "exact" else None, n_episodes=cfg.n_screen * (how == "mc")
        )
        rows.append({**row, "screen": how})  # "exact" (true model), "mle" (fitted model) or "mc" (Monte-Carlo)
    params, policy = fitted[best]
    final = _row(task, "final", params, mc, exact=scores[best] if how == "exact" else None, n_episodes=cfg.n_eval)
    rows.append({**final, "probabilities": policy.probabilities.round(4).tolist(), "config": task.identity})
    return [{**r, "index": i, "n_rows": len(rows)} for i, r in enumerate(rows)]


def _row(task: Task, stage: str, params: dict, res: EvalResult, *, exact: EvalResult | None, n_episodes: int) -> dict:
    return {
        "format_version": RESULTS_FORMAT_VERSION,
        "task": task.key,
        "config_hash": task.config_hash,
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
        "exact": None if exact is None else {"value": exact.value_mean, "defer_frequency": exact.defer_frequency},
    }
