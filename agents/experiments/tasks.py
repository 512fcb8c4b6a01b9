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

import numpy as np
from gymnasium import spaces

import sltd_envs
from agents.baselines import ALPHAS
from agents.data import collect
from agents.evaluation import EvalResult
from agents.experiments.paper import PAPER_PARAMS
from agents.experiments.ranking import Ranking, evaluator, mle_model, select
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
from agents.experiments.trajectories import rollouts
from agents.identifiability import identifiability, identifiable_share
from agents.sltd import set_threads
from sltd_envs.core.checks import check_real
from sltd_envs.core.policies import TabularPolicy

#: Envs ranked on a maximum-likelihood model of the dynamics (as the paper ranks HIV).
ENV_RANKING = {"hiv1": "mle", "hiv2": "mle"}
MODEL_SEED = 987_654  #: seed of the MLE model, apart from every sweep seed
LOGGING_POLICY = "expert"  #: the policy that logs the batch data where an env declares none
#: Seed offsets of a task's three samples (data seed ``s``, selection ``10000 + s``,
#: reporting ``20000 + s``): disjoint for every ``0 <= s < 10000``, so that no figure is
#: ever measured on the episodes that chose it.
SCREEN_SEED_OFFSET = 10_000
REPORT_SEED_OFFSET = 20_000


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
    #: Extra clinicians' variability of the batch data: logged by (1 - ε)·pi_b + ε·uniform
    #: (the sensitivity study; 0 in the main tables).
    logging_epsilon: float = 0.0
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
            "logging_policy": logging_policy_name(self.env),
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


def task_seeds(seed: int) -> dict[str, int]:
    """The seeds of a task's batch data, selection (screen) episodes and reported episodes."""
    return {"data": seed, "screen": SCREEN_SEED_OFFSET + seed, "report": REPORT_SEED_OFFSET + seed}


def check_seeds(seeds: Iterable[int]) -> None:
    """Refuse seeds whose selection and reporting samples could overlap (see :func:`task_seeds`).

    Raises:
        ValueError: for a seed outside ``[0, 10000)``, or any overlap between the seeds of
            the selection and the reporting samples of the sweep.
    """
    seeds = [int(s) for s in seeds]
    bad = [s for s in seeds if not 0 <= s < SCREEN_SEED_OFFSET]
    if bad:
        raise ValueError(f"sweep seeds must lie in [0, {SCREEN_SEED_OFFSET}), got {bad}")
    screen = {task_seeds(s)["screen"] for s in seeds} | set(seeds)
    report = {task_seeds(s)["report"] for s in seeds}
    if screen & report:  # unreachable with the offsets above; kept as the protocol's guard
        raise ValueError(f"selection and reporting seeds overlap: {sorted(screen & report)}")


def make_tasks(envs: Iterable[str], seeds: Iterable[int], methods: Iterable[str], config: TaskConfig) -> list[Task]:
    """The Cartesian product, validated (seeds by :func:`check_seeds`)."""
    envs, seeds, methods = list(envs), list(seeds), list(methods)
    check_seeds(seeds)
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


def logging_policy(env: Any, epsilon: float = 0.0) -> Any:
    """The policy that logs an env's batch data: its declared ``logging_policy``, else the expert's.

    With ``epsilon > 0`` it is mixed with the uniform policy, ``(1 - ε)·pi_b + ε/A``: more
    variable clinicians (the sensitivity study); that needs a tabular ``pi_b``.

    Raises:
        ValueError: for ``epsilon`` outside [0, 1], or ``epsilon > 0`` with a policy without a table.
    """
    u = env.unwrapped
    declared = getattr(u, "logging_policy", None)
    policy = declared if declared is not None else getattr(u, f"{LOGGING_POLICY}_policy")
    if check_real(epsilon, "logging_epsilon", minimum=0.0) > 1:
        raise ValueError(f"logging_epsilon must lie in [0, 1], got {epsilon}")
    if epsilon == 0:
        return policy
    name = f"{getattr(policy, 'name', 'policy')}+uniform({epsilon:g})"
    table = getattr(policy, "table", None)
    if table is None:  # e.g. HIV's history-dependent clinicians: mixed call by call
        return UniformMix(policy, epsilon, name)
    return TabularPolicy((1.0 - epsilon) * table + epsilon / table.shape[-1], name=name)


class UniformMix:
    """``(1 - ε)·pi + ε/A`` for a policy without a table, asking ``pi`` once per call, in order.

    History-dependent logging policies (:class:`sltd_envs.hiv.policies.SwitchOnFailure`)
    keep their memory: every call reaches them exactly as an unmixed rollout would.
    """

    def __init__(self, policy: Any, epsilon: float, name: str) -> None:
        self.policy, self.epsilon, self.name = policy, float(epsilon), name
        self.n_actions = int(policy.n_actions)

    def action_probs(self, obs: Any, t: int) -> np.ndarray:
        """The mixed probabilities (A,)."""
        p = np.asarray(self.policy.action_probs(obs, t), dtype=np.float64)
        return (1.0 - self.epsilon) * p + self.epsilon / self.n_actions


@functools.cache
def logging_policy_name(env: str) -> str:
    """The name of :func:`logging_policy` for a sweep env (part of a task's identity)."""
    e = make_env(env)
    try:
        policy = logging_policy(e)
        return str(getattr(policy, "name", None) or type(policy).__name__)
    finally:
        e.close()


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
    seeds = task_seeds(task.seed)
    pi_b = logging_policy(env, cfg.logging_epsilon)
    data = collect(env, pi_b, n_episodes=_batch_episodes(task), seed=seeds["data"])
    agent = make_agent(task.method, n_samples=cfg.n_samples, n_bootstraps=cfg.n_bootstraps, seed=task.seed)
    fitted = fit_method_grid(agent, data, tar, exp, costs=cfg.costs, thresholds=cfg.thresholds, alphas=cfg.alphas)
    how = task.identity["screen"]
    model = None
    if how == "mle":
        model = mle_model(resolve_env(task.env), cfg.n_model, MODEL_SEED, **ENV_KWARGS.get(task.env, {}))
    ranking = Ranking(how, model, cfg.n_screen, seeds["screen"], cfg.n_finalists, cfg.n_eval, seeds["report"])
    final = evaluator(env, tar, exp, cfg.n_eval, seeds["report"])
    scores, best, mc = select(env, tar, exp, [g for _, g in fitted], ranking, final)
    rows = []
    for (params, _), sc in zip(fitted, scores, strict=True):
        row = _row(
            task, "screen", params, sc, exact=sc if how == "exact" else None, n_episodes=cfg.n_screen * (how == "mc")
        )
        rows.append({**row, "screen": how})  # "exact" (true model), "mle" (fitted model) or "mc" (Monte-Carlo)
    # The method at the paper's own best grid point (Appendix tables), on the same reported
    # episodes: it needs no selection, so it is a second, selection-free row.
    i = paper_point(task.env, task.method, [p for p, _ in fitted])
    if i is not None:
        exact = scores[i] if how == "exact" else None
        rows.append(_row(task, "paper", fitted[i][0], final(fitted[i][1]), exact=exact, n_episodes=cfg.n_eval))
    params, policy = fitted[best]
    row = _row(task, "final", params, mc, exact=scores[best] if how == "exact" else None, n_episodes=cfg.n_eval)
    share = visited_identifiable_share(env, how, model, data, policy, seeds["screen"])
    rows.append(
        {
            **row,
            "identifiable": share,
            "probabilities": policy.probabilities.round(4).tolist(),
            "config": task.identity,
        }
    )
    return [{**r, "index": i, "n_rows": len(rows)} for i, r in enumerate(rows)]


def visited_identifiable_share(
    env: Any, how: str, model: tuple | None, data: Any, policy: Any, seed: int, n_episodes: int = 200
) -> float | None:
    """The share of the composed policy's visits that fall in cells the batch data identify.

    A cell (t, s) is identifiable where the logged actions cover 95% of the target's
    probability (:func:`agents.identifiability`); elsewhere any learned estimate of the
    target's value is the prior's. The visits are exact on the ranking's model (the true
    one, or the MLE model) and otherwise counted over ``n_episodes`` Monte-Carlo episodes of
    the *selection* seed. ``None`` for data without Discrete states.
    """
    u = env.unwrapped
    if not isinstance(data.observation_space, spaces.Discrete):
        return None
    tar, exp = u.target_policy, u.expert_policy
    mask = identifiability(data, tar)
    if how in ("exact", "mle"):
        P, d0 = (u.transition_model()[0], 0) if how == "exact" else (model[0], model[2])
        return float(identifiable_share(P, tar, exp, policy, mask, d0))
    run = rollouts(env, tar, exp, policy, n_episodes=n_episodes, seed=seed)
    alive = run["alive"].astype(bool)
    obs = run["observations"][:, :-1] - int(data.observation_space.start)
    t = np.broadcast_to(np.arange(alive.shape[1]), alive.shape)
    return float(mask[t[alive], obs[alive]].mean())


def paper_point(env: str, method: str, grid: list[dict[str, float]]) -> int | None:
    """The index in ``grid`` of the paper's best parameters for (env, method), if it has them."""
    want = PAPER_PARAMS.get(env, {}).get(method)
    if want is None:
        return None
    for i, params in enumerate(grid):
        if all(abs(params.get(k, float("nan")) - v) < 1e-12 for k, v in want.items()):
            return i
    return None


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
        # Per-episode returns of reported rows, on the task's reporting episodes (the same
        # for every method of a seed): what the paired differences of the claims need.
        **({"returns": np.round(res.returns, 6).tolist()} if stage != "screen" else {}),
    }
