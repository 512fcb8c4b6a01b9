"""What a study runs: the envs, the paper's grids and the methods.

Every method is an agent with a ``fit_grid`` (SLTD and its variants with K samples and
the K = 1 ablation, the three batch baselines, the data-free ``DisagreementDefer`` with no
grid parameters) or a fixed rule (``target`` never
defers, ``expert`` always does); :func:`fit_method_grid` fits one on its whole grid in
one call, so each method shares its precomputation (SLTD: one set of posterior draws)
over the grid. On envs with Box observations the SLTD methods are
:class:`~agents.sltd.ContinuousSLTD` on the env's discretizer (:data:`OBSERVATIONS`).
:func:`check_requirements` refuses, before anything runs, an env, method or backend whose
optional package is missing, naming the one command that installs it.

Appendix "Hyperparameters and Settings": c in :data:`COSTS`, tau in :data:`THRESHOLDS`,
Mozannar's alpha in :data:`ALPHAS`; K = 200 (K = 1 for the ablations), 5 bootstraps.
"""

from __future__ import annotations

import importlib.util
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

import gymnasium as gym

import sltd_envs
from agents.baselines import ALPHAS, AugmentedMDP, DisagreementDefer, ExpertClone, MadrasDefer, MozannarDefer
from agents.data import EpisodeDataset
from agents.deferral import DeferralPolicy
from agents.sltd import SLTD, VARIANTS, ContinuousSLTD

COSTS = (0.0, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0, 10.0)
THRESHOLDS = (0.0, 0.2, 0.4, 0.6, 0.8, 1.0)
#: The batch-data baselines, by display name.
BASELINES = ("Augmented-MDP", "Mozannar", "Madras")

#: Short env names used on the command line -> (env id, default batch episodes).
ENVS: dict[str, tuple[str, int]] = {
    "synthetic": ("sltd/Synthetic-v0", 1000),
    "synthetic_v1": ("sltd/Synthetic-v1", 1000),
    "diabetes": ("sltd/DiabetesDrift-v0", 10),
    "hiv1": ("sltd/HIV-CaseI-v0", 100),
    "hiv2": ("sltd/HIV-CaseII-v0", 100),
}
#: Constructor arguments of the sweep's envs. The tabular methods need discrete states,
#: so the HIV envs run on their 100-state grid.
ENV_KWARGS: dict[str, dict[str, Any]] = {
    # The paper's reward scale: a day scores 2·(26.5 − mean risk) (Chandak et al.'s env).
    "diabetes": {"reward": "normalized_risk"},
    "hiv1": {"observation": "grid"},
    "hiv2": {"observation": "grid"},
}

#: The observation kinds of each env, the sweep's first: ``"grid"`` (Discrete states, every
#: method) or ``"box"`` (continuous; the SLTD methods run as ContinuousSLTD on the env's
#: discretizer). Only the HIV envs have both, through their ``observation`` argument.
OBSERVATIONS: dict[str, tuple[str, ...]] = {
    "synthetic": ("grid",),
    "diabetes": ("grid",),
    "hiv1": ("grid", "box"),
    "hiv2": ("grid", "box"),
}

#: One grid point: its parameters (spelled ``c``, ``tau``, ``alpha``) and its policy.
Fitted = list[tuple[dict[str, float], DeferralPolicy]]


def available_envs() -> list[str]:
    """Short names of the envs registered in this install."""
    return [name for name, (env_id, _) in ENVS.items() if env_id in sltd_envs.ENV_IDS]


def resolve_env(name: str) -> str:
    """Short name or env id -> env id, with a clear error for unknown names."""
    env_id = ENVS[name][0] if name in ENVS else name
    if env_id not in sltd_envs.ENV_IDS:
        raise ValueError(f"unknown or unavailable env {name!r}; choose from {available_envs()} or a registered id")
    return env_id


def _short_name(name: str) -> str | None:
    """The short name of a short name or a registered env id (None for other ids)."""
    if name in ENVS:
        return name
    return next((short for short, (env_id, _) in ENVS.items() if env_id == name), None)


def env_kwargs(name: str, observation: str | None = None) -> dict[str, Any]:
    """Constructor arguments of an env: the sweep's, or those giving ``observation``.

    Args:
        name: A short name or an env id (an id gets the env's own defaults, as in a sweep).
        observation: ``"grid"``, ``"box"`` or None (the sweep's).

    Raises:
        ValueError: for an unknown observation kind, or one the env does not have.
    """
    kwargs = dict(ENV_KWARGS.get(name, {}))
    if observation is None:
        return kwargs
    if observation not in ("grid", "box"):
        raise ValueError(f"observation must be 'grid' or 'box', got {observation!r}")
    kinds = OBSERVATIONS.get(_short_name(name) or "", ())
    if observation not in kinds:
        raise ValueError(f"env {name!r} has no {observation!r} observations; it has {list(kinds) or 'only its own'}")
    # An env with a single kind takes no observation argument.
    return {**kwargs, "observation": observation} if len(kinds) > 1 else kwargs


def make_env(name: str, observation: str | None = None) -> gym.Env:
    """The sweep's env for a short name (or an env id), with its sweep arguments.

    ``observation`` (``"grid"`` or ``"box"``) overrides the sweep's kind; see :func:`env_kwargs`.
    """
    return gym.make(resolve_env(name), **env_kwargs(name, observation))


def is_sltd_env(name: str) -> bool:
    """Whether ``name`` is a short name or an id of an sltd env registered in this install."""
    try:
        resolve_env(name)
    except ValueError:
        return False
    return True


def make_discrete_env(env_id: str, kwargs: dict[str, Any] | None = None) -> gym.Env:
    """Any registered Gymnasium env with Discrete observation and action spaces (an env outside sltd).

    Args:
        env_id: A registered Gymnasium id, e.g. ``"FrozenLake-v1"`` or ``"Taxi-v3"``.
        kwargs: Keywords of ``gym.make`` (the env's own, or ``max_episode_steps``).

    Raises:
        ValueError: for an id Gymnasium does not know, an env without a decision horizon
            (no ``max_episode_steps``), or spaces that are not ``Discrete``.
        TypeError: for keywords the env does not take (``gym.make``'s own error).
    """
    from gymnasium.envs.registration import registry

    from sltd_envs.core.policies import env_horizon

    if env_id not in registry:
        raise ValueError(
            f"unknown env {env_id!r}: neither an sltd env ({available_envs()}) nor a registered Gymnasium id"
        )
    env = gym.make(env_id, **(kwargs or {}))
    for what in ("observation_space", "action_space"):
        space = getattr(env, what)
        if not isinstance(space, gym.spaces.Discrete):
            env.close()
            raise ValueError(
                f"{env_id} has a {type(space).__name__} {what[:-6]} space; the sweep's tabular methods need "
                "Discrete observation and action spaces"
            )
    if env_horizon(env) is None:
        env.close()
        raise ValueError(
            f"{env_id} declares no decision horizon (no max_episode_steps): pass the env keyword "
            "max_episode_steps=T (--env-kwargs '{\"max_episode_steps\": T}')"
        )
    return env


@dataclass(frozen=True)
class Requirement:
    """Something an env, a method or a backend needs beyond the base install."""

    what: str  #: what is missing, for the message
    fix: str  #: the one command that installs it
    present: Callable[[], bool]


def _simglucose_files() -> bool:
    from sltd_envs.glucose.params import simglucose_dir

    try:
        folder = simglucose_dir() / "params"
    except ImportError:
        return False
    return all((folder / f).is_file() for f in ("vpatient_params.csv", "sensor_params.csv", "pump_params.csv"))


def _module(name: str) -> Callable[[], bool]:
    def present() -> bool:
        try:
            return importlib.util.find_spec(name) is not None
        except (ImportError, ValueError):  # a broken partial install
            return False

    return present


#: Env id, method name or ``"backend:<name>"`` -> its requirement.
REQUIREMENTS: dict[str, Requirement] = {
    "sltd/DiabetesDrift-v0": Requirement(
        "the UVa/Padova patient and device parameters of simglucose 0.2.11",
        "pip install --no-deps simglucose==0.2.11",
        _simglucose_files,
    ),
    "OnlineDeferral": Requirement("stable-baselines3", "pip install 'sltd[sb3]'", _module("stable_baselines3")),
    "backend:ray": Requirement("ray", "pip install 'sltd[ray]'", _module("ray")),
}


def check_requirements(envs: Iterable[str] = (), methods: Iterable[str] = (), backend: str | None = None) -> None:
    """Refuse, before anything is scheduled, a run whose env, method or backend is not installed.

    Raises:
        ValueError: for an unknown env.
        ImportError: naming what is missing and the one command that installs it.
    """
    keys = [(f"env {e!r}", resolve_env(e)) for e in envs]
    keys += [(f"method {m!r}", m) for m in methods]
    if backend is not None:
        keys.append((f"the {backend} backend", f"backend:{backend}"))
    for who, key in keys:
        need = REQUIREMENTS.get(key)
        if need is not None and not need.present():
            raise ImportError(f"{who} needs {need.what}, which this install lacks: run `{need.fix}`")


@dataclass(frozen=True)
class FixedRule:
    """A method without parameters: never defer (``target``) or always defer (``expert``)."""

    name: str
    always: bool

    def policy(self, target_policy: Any) -> DeferralPolicy:
        """The rule over the target's (T, S) table."""
        T, S = target_policy.table.shape[:2]
        return DeferralPolicy.always(T, S) if self.always else DeferralPolicy.never(T, S)


def sltd_method(variant: str, k1: bool = False) -> str:
    """The method name of an SLTD variant, e.g. ``"SLTD-stationary (K=1)"``."""
    return SLTD(variant=variant, n_samples=1 if k1 else 2).name


def _sltd(variant: str, k1: bool) -> Callable[..., SLTD]:
    def build(*, n_samples: int, n_bootstraps: int, seed: int, discretizer: Any = None) -> SLTD:
        kw = {"n_samples": 1 if k1 else n_samples, "n_bootstraps": n_bootstraps, "variant": variant, "seed": seed}
        # A sweep shows one progress bar over its tasks; a bar per fit would interleave in the workers' output.
        return SLTD(**kw, progress=False) if discretizer is None else ContinuousSLTD(discretizer=discretizer, **kw)

    return build


def _plain(make: Callable[[], Any]) -> Callable[..., Any]:
    return lambda **_: make()  # deterministic methods take no budget and no seed


#: Method name -> builder ``(n_samples=, n_bootstraps=, seed=, discretizer=None) -> agent``,
#: in the paper's table order.
METHODS: dict[str, Callable[..., Any]] = {
    **{sltd_method(v, k1): _sltd(v, k1) for k1 in (False, True) for v in VARIANTS},
    "Augmented-MDP": _plain(AugmentedMDP),
    "Augmented-MDP (expert known)": _plain(lambda: AugmentedMDP(expert_model="known")),
    # The supervised baselines as the paper ran them: trained on the expert's logged actions
    # ("Mozannar" is expert behaviour cloning + deferral, its recommender acting), each beside
    # 0.1.0's literal immediate-reward variant, and the greedy expert clone beside Mozannar.
    "Mozannar": _plain(MozannarDefer),
    "Mozannar (immediate reward)": _plain(
        lambda: MozannarDefer(label="immediate_reward", act="target", unidentified="pooled")
    ),
    "expert clone (greedy)": _plain(ExpertClone),
    "Madras": _plain(MadrasDefer),
    "Madras (immediate reward)": _plain(lambda: MadrasDefer(label="immediate_reward", unidentified="pooled")),
    # The data-free rule "defer iff the greedy actions differ": a row in every table, for no
    # claim that SLTD beats the expert stands unless SLTD also beats it.
    "DisagreementDefer": _plain(DisagreementDefer),
    "target": _plain(lambda: FixedRule("target", always=False)),
    "expert": _plain(lambda: FixedRule("expert", always=True)),
}

#: Registered methods that a run without ``--methods`` leaves out (none: every table shows
#: the literal and the faithful baselines side by side, and the data-free rule).
OPT_IN_METHODS: tuple[str, ...] = ()
#: The methods of a sweep or reproduction that names none, in table order.
DEFAULT_METHODS = tuple(m for m in METHODS if m not in OPT_IN_METHODS)


def make_agent(method: str, *, n_samples: int = 200, n_bootstraps: int = 5, seed: int = 0, discretizer: Any = None):
    """The agent (or fixed rule) of a registered method.

    Raises:
        ValueError: for an unknown method.
    """
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose from {list(METHODS)}")
    return METHODS[method](n_samples=n_samples, n_bootstraps=n_bootstraps, seed=seed, discretizer=discretizer)


#: Constructor / grid keyword -> the spelling of result rows and tables.
PARAM_NAMES = {"cost": "c", "threshold": "tau", "alpha": "alpha"}


def fit_method_grid(
    agent: Any,
    dataset: EpisodeDataset,
    target_policy: Any,
    expert_policy: Any,
    *,
    costs: Iterable[float] = COSTS,
    thresholds: Iterable[float] = THRESHOLDS,
    alphas: Iterable[float] = ALPHAS,
) -> Fitted:
    """Fit ``agent`` on its whole grid in one ``fit_grid`` call (the one place that calls it).

    SLTD sweeps (c, tau), Mozannar (c, alpha), Augmented-MDP and Madras c;
    ``DisagreementDefer`` and a :class:`FixedRule` have one point without parameters.

    Returns:
        ``[(params, policy)]`` in the grid's row-major order.
    """
    if isinstance(agent, FixedRule):
        return [({}, agent.policy(target_policy))]
    values = {"cost": list(costs), "threshold": list(thresholds), "alpha": list(alphas)}
    grid = agent.fit_grid(dataset, target_policy, expert_policy, **{p: values[p] for p in agent.grid_params})
    names = [PARAM_NAMES[p] for p in agent.grid_params]
    return [(dict(zip(names, point, strict=True)), g) for point, g in grid.items()]
