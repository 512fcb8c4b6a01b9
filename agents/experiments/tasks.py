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

Envs outside sltd
-----------------
A sweep also runs on any registered Gymnasium env with Discrete observation and action
spaces (FrozenLake-v1, Taxi-v3, ...), one such env per sweep, with its target and expert
policies given as ``.npz`` tables (:class:`OutsideEnv`, :class:`PolicyFile`). Such a
task's identity holds the env id and keywords and, for each policy file, its SHA-256
content hash (and its path, for display): editing a policy file changes the task's hash,
so a resumed sweep refuses the old results, and a worker that finds a file changed since
the sweep was planned refuses to run. The batch data are logged by the expert (pi_b =
pi_0, as on the sltd envs). The grid is ranked exactly where the env exposes its
transition table (``env.unwrapped.P``: :func:`sltd_envs.core.tabular_model`), else by the
Monte-Carlo screen; there are no "paper" rows (the paper has no parameters for such envs).
"""

from __future__ import annotations

import functools
import hashlib
import io
import json
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field
from pathlib import Path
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
    is_sltd_env,
    make_agent,
    make_discrete_env,
    make_env,
    resolve_env,
)
from agents.experiments.results import RESULTS_FORMAT_VERSION, config_hash
from agents.experiments.trajectories import rollouts
from agents.identifiability import identifiability, identifiable_share
from agents.sltd import set_threads
from sltd_envs.core.checks import check_real
from sltd_envs.core.policies import TabularPolicy, as_policy, check_policy_horizon, env_horizon
from sltd_envs.core.tabular import tabular_model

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


#: Names a sweep on an env outside sltd refuses, with the reason (they are no registered
#: sweep method, and "unknown method" would not say why).
NOT_SWEPT = {
    "ContinuousSLTD": "ContinuousSLTD plans over the grid cells of an env with Box observations and a "
    "discretizer; {env} has Discrete observations, where the SLTD methods are {sltd}",
    "OnlineDeferral": "OnlineDeferral trains online in the env (sltd fit --method OnlineDeferral) and is no "
    "batch method of a sweep",
}


def policy_table_from_npz(source: str | Path | io.BytesIO, label: str) -> np.ndarray:
    """A policy table from an ``.npz``: its ``table`` array ((S, A) or (T, S, A)), or its only array.

    Args:
        source: The file, or its bytes in a :class:`io.BytesIO`.
        label: Names the file in the error, e.g. ``"--target t.npz"``.

    Raises:
        ValueError: for a file without a ``table`` and with several or no arrays, or one
            numpy cannot read as an npz archive.
    """
    try:
        archive = np.load(source, allow_pickle=False)
    except (ValueError, OSError, EOFError) as err:
        if isinstance(err, FileNotFoundError):
            raise
        raise ValueError(f"{label}: not an npz archive ({err})") from err
    with archive as f:
        names = list(f.files)
        if "table" in names:
            return np.array(f["table"])
        if len(names) == 1:
            return np.array(f[names[0]])
    raise ValueError(f"{label}: expected an array named 'table' (or a single array), found {names}")


@dataclass(frozen=True)
class PolicyFile:
    """A policy table in an ``.npz`` file, pinned to its content by a SHA-256 hash.

    Attributes:
        role: ``"target"`` or ``"expert"``.
        path: The file, absolute (the same file whatever the worker's directory).
        sha256: The hash of the file's bytes when the sweep was planned.
    """

    role: str
    path: str
    sha256: str

    @classmethod
    def of(cls, path: str | Path, role: str) -> PolicyFile:
        """Pin ``path`` as it is now (and check that it holds a table).

        Raises:
            FileNotFoundError: for a missing file.
            ValueError: for a file without a policy table (:func:`policy_table_from_npz`).
        """
        raw = Path(path).read_bytes()
        policy_table_from_npz(io.BytesIO(raw), f"{role} policy file {path}")
        return cls(role, str(Path(path).resolve()), hashlib.sha256(raw).hexdigest())

    def read(self) -> np.ndarray:
        """The table, from the very bytes whose hash is checked.

        Raises:
            ValueError: if the file changed since the sweep was planned (its hash differs).
        """
        raw = Path(self.path).read_bytes()
        digest = hashlib.sha256(raw).hexdigest()
        if digest != self.sha256:
            raise ValueError(
                f"the {self.role} policy file {self.path} changed since the sweep was planned (sha256 "
                f"{digest[:12]}..., planned {self.sha256[:12]}...): restore it, or start the sweep again"
            )
        return policy_table_from_npz(io.BytesIO(raw), f"{self.role} policy file {self.path}")

    @property
    def identity(self) -> dict[str, str]:
        """``{"path", "sha256"}``: the hash makes the task's identity; the path says which file it was."""
        return {"path": self.path, "sha256": self.sha256}


@dataclass(frozen=True)
class OutsideEnv:
    """A registered Gymnasium env outside sltd, with its policies from ``.npz`` tables.

    Attributes:
        env_id: The Gymnasium id (Discrete observation and action spaces).
        target, expert: The policy files.
        kwargs_json: ``gym.make`` keywords as canonical JSON (hashable, JSON-ready).
    """

    env_id: str
    target: PolicyFile
    expert: PolicyFile
    kwargs_json: str = "{}"

    @property
    def kwargs(self) -> dict[str, Any]:
        """The ``gym.make`` keywords."""
        return json.loads(self.kwargs_json)

    def make(self) -> Any:
        """The env (:func:`~agents.experiments.registry.make_discrete_env`)."""
        return make_discrete_env(self.env_id, self.kwargs)

    def policies(self, env: Any) -> tuple[TabularPolicy, TabularPolicy]:
        """The target and expert as (T, S, A) :class:`TabularPolicy` over the env's horizon T.

        (S, A) tables are tiled over T; (T, S, A) tables must cover exactly T steps.

        Raises:
            ValueError: for a changed file (:meth:`PolicyFile.read`), a table whose horizon,
                state count or action count is not the env's.
        """
        T = env_horizon(env)
        S, A = int(env.observation_space.n), int(env.action_space.n)
        out = []
        for pf in (self.target, self.expert):
            pol = as_policy(pf.read(), horizon=T, name=pf.role)
            where = f"the {pf.role} policy ({pf.path})"
            check_policy_horizon(pol, T, f"{pf.role} policy ({pf.path})")  # it says "the ..."
            if pol.horizon != T:
                raise ValueError(
                    f"{where} covers {pol.horizon} steps but {self.env_id} runs {T} (its max_episode_steps): "
                    f"pass an (S, A) table or a ({T}, S, A) one"
                )
            if pol.table.shape[1:] != (S, A):
                raise ValueError(
                    f"{where} is a table over {pol.table.shape[1]} states and {pol.table.shape[2]} actions, "
                    f"but {self.env_id} has {S} states and {A} actions"
                )
            out.append(pol)
        return out[0], out[1]

    @property
    def identity(self) -> dict[str, Any]:
        """The part of a task's identity that names the env and pins the policy files."""
        return {
            "env_id": self.env_id,
            "env_kwargs": self.kwargs,
            "policies": {"target": self.target.identity, "expert": self.expert.identity},
        }


def outside_env(
    env_id: str, target: str | Path, expert: str | Path, env_kwargs: dict[str, Any] | None = None
) -> OutsideEnv:
    """An :class:`OutsideEnv`, checked now: the env is made and both policies are loaded onto it.

    Raises:
        ValueError: for an unknown id, spaces that are not Discrete, env keywords that are
            not a JSON object, or policies that do not fit the env (:meth:`OutsideEnv.policies`).
        FileNotFoundError: for a missing policy file.
    """
    kwargs = {} if env_kwargs is None else env_kwargs
    if not isinstance(kwargs, dict):
        raise ValueError(f"the env keywords must be a JSON object (a dict), got {kwargs!r}")
    try:
        kwargs_json = json.dumps(kwargs, sort_keys=True)
    except TypeError as err:
        raise ValueError(f"the env keywords must be JSON-ready: {err}") from err
    ext = OutsideEnv(env_id, PolicyFile.of(target, "target"), PolicyFile.of(expert, "expert"), kwargs_json)
    env = ext.make()
    try:
        ext.policies(env)
    finally:
        env.close()
    return ext


@dataclass(frozen=True)
class Task:
    """One (env, seed, method) of a sweep.

    ``outside`` is set for an env outside sltd (its id is then ``env``), ``None`` for the sltd envs.
    """

    env: str
    seed: int
    method: str
    config: TaskConfig = field(default_factory=TaskConfig)
    outside: OutsideEnv | None = None

    @property
    def key(self) -> str:
        """The task's name in the results file; one configuration per name (:attr:`identity`)."""
        return f"{self.env}|{self.seed}|{self.method}"

    @functools.cached_property
    def identity(self) -> dict[str, Any]:
        """Everything the task's results depend on, JSON-ready: written into its final row.

        The env and its arguments, the method and all its arguments, the batch size and
        logging policy, K, B, the grids, the evaluation and screening budgets and the
        screening method, the seed, and the library and results format versions. On an env
        outside sltd also the policy files' paths and content hashes (``"policies"``; the
        sltd envs' identities have no such key, so their hashes are those of before).
        """
        cfg = self.config
        agent = make_agent(self.method, n_samples=cfg.n_samples, n_bootstraps=cfg.n_bootstraps, seed=self.seed)
        ext = self.outside
        identity = {
            "env": self.env,
            "env_id": resolve_env(self.env) if ext is None else ext.env_id,
            "env_kwargs": ENV_KWARGS.get(self.env, {}) if ext is None else ext.kwargs,
            "method": self.method,
            "method_args": asdict(agent) if isinstance(agent, FixedRule) else agent.params,
            "seed": self.seed,
            "n_episodes": _batch_episodes(self),
            "logging_policy": logging_policy_name(self.env) if ext is None else LOGGING_POLICY,
            **{k: v for k, v in asdict(cfg).items() if k != "n_episodes"},
            "screen": screening(self.env) if ext is None else outside_screening(ext.env_id, ext.kwargs_json),
            **({} if ext is None else {"policies": ext.identity["policies"]}),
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


def make_tasks(
    envs: Iterable[str],
    seeds: Iterable[int],
    methods: Iterable[str],
    config: TaskConfig,
    *,
    target: str | Path | None = None,
    expert: str | Path | None = None,
    env_kwargs: dict[str, Any] | None = None,
) -> list[Task]:
    """The Cartesian product, validated (seeds by :func:`check_seeds`).

    Args:
        envs: sltd short names or ids; or a single registered Gymnasium id outside sltd
            (Discrete spaces), which needs ``target`` and ``expert``.
        seeds, methods, config: The seeds, registered methods and budget.
        target, expert: ``.npz`` policy tables ((S, A) or (T, S, A)) of the env outside
            sltd, pinned by their content hash (:class:`PolicyFile`).
        env_kwargs: ``gym.make`` keywords of the env outside sltd (JSON-ready).

    Raises:
        ValueError: for a bad seed, an unknown env or method, several envs beside one
            outside sltd, a missing policy file argument, policy files or env keywords
            for the sltd envs (which ship their own), an env without Discrete spaces,
            policies that do not fit the env, or a method that cannot run on it.
    """
    envs, seeds, methods = list(envs), list(seeds), list(methods)
    check_seeds(seeds)
    outside = [e for e in envs if not is_sltd_env(e)]
    given = [k for k, v in (("target", target), ("expert", expert), ("env_kwargs", env_kwargs)) if v is not None]
    ext = None
    if not outside:
        if given:
            raise ValueError(
                f"{' and '.join(given)} are for an env outside sltd; the sltd envs {envs} ship their own "
                "policies and the sweep's env arguments"
            )
    else:
        for e in outside:
            if e not in _gym_registry():
                resolve_env(e)  # the sltd message: an unknown name, or an unavailable sltd env
        if len(envs) != 1:
            raise ValueError(
                f"a sweep runs one env outside sltd, on its own (the policy files belong to it): got {envs}; "
                "run one sweep per env"
            )
        missing = [k for k, v in (("target", target), ("expert", expert)) if v is None]
        if missing:
            raise ValueError(
                f"{envs[0]} is not an sltd env and ships no policies: pass the {' and the '.join(missing)} "
                "policy as an .npz table ((S, A) or (T, S, A); --target/--expert on the command line)"
            )
        ext = outside_env(envs[0], target, expert, env_kwargs)
    for m in methods:
        if m not in METHODS:
            if ext is not None and m in NOT_SWEPT:
                sltd = [n for n in METHODS if n.startswith("SLTD")]
                raise ValueError(NOT_SWEPT[m].format(env=ext.env_id, sltd=sltd))
            raise ValueError(f"unknown method {m!r}; choose from {list(METHODS)}")
    return [Task(e, int(s), m, config, ext) for e in envs for s in seeds for m in methods]


def _gym_registry() -> Any:
    """Gymnasium's registry of env ids."""
    from gymnasium.envs.registration import registry

    return registry


def make_task_env(task: Task) -> Any:
    """The env of a task: the sweep's sltd env, or the Gymnasium env by id with its keywords."""
    return make_env(task.env) if task.outside is None else task.outside.make()


def task_policies(task: Task, env: Any) -> tuple[Any, Any]:
    """The target and expert of a task: the sltd env's own, or those of the (hash-checked) files."""
    if task.outside is None:
        return env.unwrapped.target_policy, env.unwrapped.expert_policy
    return task.outside.policies(env)


@functools.cache
def outside_screening(env_id: str, kwargs_json: str = "{}") -> str:
    """How a task ranks the grid on an env outside sltd: ``"exact"`` or ``"mc"``.

    ``"exact"`` where :func:`sltd_envs.core.tabular_model` builds the env's true model from
    ``env.unwrapped.P`` (FrozenLake, Taxi, CliffWalking), else ``"mc"``: also for a P that
    does not describe the dynamics (Taxi's fickle passenger), which ``tabular_model`` refuses.
    """
    env = make_discrete_env(env_id, json.loads(kwargs_json))
    try:
        if getattr(env.unwrapped, "P", None) is None:
            return "mc"
        try:
            tabular_model(env, env_horizon(env))
        except (TypeError, ValueError):
            return "mc"
        return "exact"
    finally:
        env.close()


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


def logging_policy(env: Any, epsilon: float = 0.0, *, expert_policy: Any = None) -> Any:
    """The policy that logs an env's batch data: its declared ``logging_policy``, else the expert's.

    With ``epsilon > 0`` it is mixed with the uniform policy, ``(1 - ε)·pi_b + ε/A``: more
    variable clinicians (the sensitivity study); that needs a tabular ``pi_b``.

    Args:
        env: The env.
        epsilon: The uniform share ε.
        expert_policy: The expert of an env outside sltd (from its policy file): it logs
            the data, as the expert does on the sltd envs that declare no logging policy.

    Raises:
        ValueError: for ``epsilon`` outside [0, 1], or ``epsilon > 0`` with a policy without a table.
    """
    u = env.unwrapped
    if expert_policy is not None:
        policy = expert_policy
    else:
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
    outside = task.outside is not None
    env = make_task_env(task)
    tar, exp = task_policies(task, env)  # on an env outside sltd: the files, their hashes checked
    # The data depend on (env, seed) only, so every method of a seed sees the same D*.
    seeds = task_seeds(task.seed)
    pi_b = logging_policy(env, cfg.logging_epsilon, expert_policy=exp if outside else None)
    data = collect(env, pi_b, n_episodes=_batch_episodes(task), seed=seeds["data"])
    agent = make_agent(task.method, n_samples=cfg.n_samples, n_bootstraps=cfg.n_bootstraps, seed=task.seed)
    fitted = fit_method_grid(agent, data, tar, exp, costs=cfg.costs, thresholds=cfg.thresholds, alphas=cfg.alphas)
    how = task.identity["screen"]
    model, scored_as = None, how
    if how == "mle":
        model = mle_model(resolve_env(task.env), cfg.n_model, MODEL_SEED, **ENV_KWARGS.get(task.env, {}))
    elif how == "exact" and outside:
        # The true model (with the sink of terminated episodes) has no transition_model()
        # on the env: it is scored through the ranking's model path, exact_value(P, R, .., p0).
        model, scored_as = tabular_model(env, env_horizon(env)), "mle"
    ranking = Ranking(scored_as, model, cfg.n_screen, seeds["screen"], cfg.n_finalists, cfg.n_eval, seeds["report"])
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
    i = None if outside else paper_point(task.env, task.method, [p for p, _ in fitted])
    if i is not None:
        exact = scores[i] if how == "exact" else None
        rows.append(_row(task, "paper", fitted[i][0], final(fitted[i][1]), exact=exact, n_episodes=cfg.n_eval))
    params, policy = fitted[best]
    row = _row(task, "final", params, mc, exact=scores[best] if how == "exact" else None, n_episodes=cfg.n_eval)
    if outside:
        share = sink_identifiable_share(model, tar, exp, policy, identifiability(data, tar)) if model else None
    else:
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


def sink_identifiable_share(
    model: tuple[np.ndarray, np.ndarray, np.ndarray], target: Any, expert: Any, policy: Any, mask: np.ndarray
) -> float:
    """:func:`visited_identifiable_share` on a :func:`~sltd_envs.core.tabular_model` model with its sink.

    The policies and the rule cover the env's S states, the model S + 1: the sink (where
    terminated episodes wait out the horizon) is padded with a uniform row that never
    defers, as :func:`agents.exact_value` pads it, and its visits are left out, for no step
    is taken there: the share is over the steps the env takes.
    """
    from agents.deferral import acting_table
    from agents.identifiability import visit_occupancy

    P, _, p0 = model
    T, S, A = target.table.shape

    def pad(table: np.ndarray) -> np.ndarray:
        return np.concatenate([table, np.full((T, 1, A), 1.0 / A)], axis=1)

    acting = acting_table(policy, target.table)
    g = np.concatenate([np.asarray(policy.decisions, dtype=np.float64), np.zeros((T, 1))], axis=1)
    visits = visit_occupancy(P, pad(acting), pad(expert.table), g, p0, permanent=bool(policy.permanent))[:, :S]
    return float((visits * mask).sum() / visits.sum())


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
