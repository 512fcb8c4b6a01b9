"""Policy objects shared by every env: the protocol and the tabular implementation.

Every env ships a *target* (ML) and an *expert* (clinician) policy. A policy is any
object with ``action_probs(obs, t) -> ndarray (A,)``; tabular policies also carry
``.table`` of shape (T, S, A). They additionally speak stable-baselines3's
``predict(observation, state, episode_start, deterministic)`` protocol, using the
recurrent ``state`` slot to carry the step index, so SB3's ``evaluate_policy`` can run
them and SB3 models can stand where our policies stand.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np
from gymnasium import spaces

from sltd_envs.core.checks import check_count, check_index
from sltd_envs.core.sampling import categorical_one
from sltd_envs.core.tabular import validate_policy_table


@runtime_checkable
class Policy(Protocol):
    """What agents, wrappers and evaluation need from a policy."""

    n_actions: int

    def action_probs(self, obs: Any, t: int) -> np.ndarray:
        """Action probabilities, shape (A,), for observation ``obs`` at step ``t``."""
        ...


class TabularPolicy:
    """A time-indexed stochastic policy over a discrete state space.

    Args:
        table: Probabilities ``pi[t, s, a]`` of shape (T, S, A); rows sum to one.
        name: Short name used in reprs and saved metadata.
        env_id: The registered id of the env the policy belongs to, when known; the envs set
            it (see :class:`StampsEnvId`) so that a fit on another env's data is refused.
            Never saved: it describes where the object came from, not the table.

    Example:
        >>> import numpy as np
        >>> pi = TabularPolicy(np.full((3, 2, 2), 0.5), name="uniform")
        >>> pi.action_probs(1, t=0)
        array([0.5, 0.5])
    """

    def __init__(self, table: np.ndarray, name: str = "policy", *, env_id: str | None = None) -> None:
        table = validate_policy_table(table, name)
        table.setflags(write=False)  # shared by envs and agents; nobody may mutate it
        self.table = table
        self.name = name
        if env_id is not None and not isinstance(env_id, str):
            raise TypeError(f"env_id must be a string or None, got {type(env_id).__name__}")
        self.env_id = env_id

    @classmethod
    def stationary(
        cls, table: np.ndarray, horizon: int, name: str = "policy", *, env_id: str | None = None
    ) -> TabularPolicy:
        """A policy that acts the same at every step: an (S, A) table tiled to (T, S, A).

        Args:
            table: Probabilities ``pi[s, a]`` of shape (S, A); rows sum to one.
            horizon: The number of decision steps T (for a Gymnasium env, its ``max_episode_steps``).
            name, env_id: As for the constructor.

        Raises:
            ValueError: if ``table`` is not 2-d or not a table of probabilities, or
                ``horizon`` is not a positive integer.

        Example:
            >>> pi = TabularPolicy.stationary(np.array([[0.2, 0.8], [1.0, 0.0]]), horizon=3)
            >>> pi.table.shape, pi.action_probs(0, t=2)
            ((3, 2, 2), array([0.2, 0.8]))
        """
        horizon = check_count(horizon, "horizon")
        table = np.asarray(table, dtype=np.float64)
        if table.ndim != 2:
            raise ValueError(f"a stationary {name} table must have shape (S, A), got {table.shape}")
        # Check the (S, A) rows once, before tiling them T times.
        validate_policy_table(table[None], name)
        # A real copy, not a stride-0 broadcast view: callers may copy and edit single steps.
        return cls(np.tile(table, (horizon, 1, 1)), name=name, env_id=env_id)

    @property
    def horizon(self) -> int:
        """Number of decision steps T."""
        return self.table.shape[0]

    @property
    def n_states(self) -> int:
        """Number of discrete states S."""
        return self.table.shape[1]

    @property
    def n_actions(self) -> int:
        """Number of actions A."""
        return self.table.shape[2]

    def action_probs(self, obs: Any, t: int) -> np.ndarray:
        """Return ``pi[t, obs, :]`` (a read-only view)."""
        s, t = check_index(obs, t, self.horizon, self.n_states)
        return self.table[t, s]

    def sample(self, obs: Any, t: int, rng: np.random.Generator) -> int:
        """Draw one action for ``obs`` at step ``t`` with the caller's generator."""
        return categorical_one(self.action_probs(obs, t), rng.random(), check=False)  # a validated table

    def greedy(self, obs: Any, t: int) -> int:
        """The most probable action (ties go to the lowest index)."""
        return int(np.argmax(self.action_probs(obs, t)))

    def predict(
        self,
        observation: Any,
        state: np.ndarray | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
        rng: np.random.Generator | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """SB3's ``PolicyPredictor`` protocol for a batch of observations.

        The step index travels in ``state``: pass back the returned state on the next
        call, as SB3 does for recurrent policies; ``episode_start`` resets it to 0.

        Args:
            observation: Batch of discrete observations, shape (n,), or a scalar.
            state: Step indices from the previous call, or ``None`` at the start.
            episode_start: Boolean mask of sub-envs that just started an episode.
            deterministic: Take the most probable action instead of sampling.
            rng: Generator for sampling; a fresh unseeded one is *not* created
                silently, so a stochastic call without ``rng`` raises.

        Returns:
            ``(actions, next_state)``.
        """
        obs = np.atleast_1d(np.asarray(observation)).astype(np.int64)
        t = np.zeros(obs.shape[0], dtype=np.int64) if state is None else np.asarray(state).copy()
        if episode_start is not None:
            t[np.asarray(episode_start, dtype=bool)] = 0
        if deterministic:
            actions = np.array([self.greedy(o, k) for o, k in zip(obs, t, strict=True)])
        else:
            if rng is None:
                raise ValueError("stochastic predict needs a seeded rng (or deterministic=True)")
            actions = np.array([self.sample(o, k, rng) for o, k in zip(obs, t, strict=True)])
        return actions, np.minimum(t + 1, self.horizon - 1)

    def __repr__(self) -> str:
        T, S, A = self.table.shape
        return f"TabularPolicy(name={self.name!r}, T={T}, S={S}, A={A})"


class DiscretizedPolicy:
    """A tabular policy over the cells of a discretizer, acting on continuous observations.

    It maps each observation to a cell with ``discretizer`` (any callable ``obs -> cell``,
    e.g. a :class:`~sltd_envs.core.discretize.BoxGrid`) and has no ``.table`` (its states
    are not the env's observations); the tabular policy is ``.tabular``.

    Args:
        tabular: The policy over cells.
        discretizer: Maps one observation to a cell.
    """

    def __init__(self, tabular: TabularPolicy, discretizer: Any) -> None:
        self.tabular = tabular
        self.discretizer = discretizer
        self.name = tabular.name
        self.n_actions = tabular.n_actions

    @property
    def env_id(self) -> str | None:
        """The env id of the tabular policy over cells."""
        return self.tabular.env_id

    @env_id.setter
    def env_id(self, value: str | None) -> None:
        self.tabular.env_id = value

    def action_probs(self, obs: Any, t: int) -> np.ndarray:
        """Probabilities (A,) of the observation's cell at step ``t``."""
        return self.tabular.action_probs(self.discretizer(np.asarray(obs)), t)

    def sample(self, obs: Any, t: int, rng: np.random.Generator) -> int:
        """Draw one action with the caller's generator."""
        return self.tabular.sample(self.discretizer(np.asarray(obs)), t, rng)

    def __repr__(self) -> str:
        return f"DiscretizedPolicy({self.tabular!r})"


class StampsEnvId:
    """Env mixin: once gymnasium sets the env's spec, its target and expert policies carry the id.

    ``gym.make`` sets ``env.unwrapped.spec`` after the constructor has built the policies,
    so the id is stamped here rather than passed in; an env built directly has no spec and
    its policies no id (nothing is checked then).
    """

    @property
    def spec(self) -> Any:
        """The env's :class:`gymnasium.envs.registration.EnvSpec`, or ``None``."""
        return self.__dict__.get("_spec")

    @spec.setter
    def spec(self, value: Any) -> None:
        self.__dict__["_spec"] = value
        for name in ("target_policy", "expert_policy"):
            policy = self.__dict__.get(name)
            if policy is not None and hasattr(policy, "env_id"):
                policy.env_id = getattr(value, "id", None)


def policy_env_ids(*named: tuple[str, Any]) -> dict[str, str]:
    """The known env ids of ``(name, policy)`` pairs, refusing policies of two envs.

    Raises:
        ValueError: if two of the policies belong to different envs.
    """
    ids = {name: pol.env_id for name, pol in named if isinstance(getattr(pol, "env_id", None), str)}
    if len(set(ids.values())) > 1:
        (n1, e1), (n2, e2) = list(ids.items())[:2]
        raise ValueError(f"the {n1} belongs to env {e1!r} but the {n2} to {e2!r}")
    return ids


def check_same_env(dataset: Any, *named: tuple[str, Any]) -> None:
    """Refuse policies of another env than the dataset's, where both ids are known.

    Raises:
        ValueError: naming both env ids.
    """
    data_env = (getattr(dataset, "metadata", None) or {}).get("env_id")
    for name, env_id in policy_env_ids(*named).items():
        if isinstance(data_env, str) and env_id != data_env:
            raise ValueError(f"the dataset was collected on env {data_env!r} but the {name} belongs to {env_id!r}")


class CallablePolicy:
    """A policy given as a function ``f(obs, t) -> probabilities`` of shape (A,).

    Every call's output is checked (shape, finite, non-negative, sums to one), so that a
    wrong function fails where it is called, naming the observation and the step.

    Args:
        fn: The function.
        n_actions: A, the number of actions.
        name: Short name used in reprs and saved metadata.
    """

    def __init__(self, fn: Any, n_actions: int, name: str = "policy") -> None:
        if not callable(fn):
            raise TypeError(f"{name} must be callable, got {type(fn).__name__}")
        self.fn, self.n_actions, self.name = fn, check_count(n_actions, "n_actions"), name

    def action_probs(self, obs: Any, t: int) -> np.ndarray:
        """``fn(obs, t)``, validated."""
        p = np.asarray(self.fn(obs, t), dtype=np.float64)
        if p.shape != (self.n_actions,):
            raise ValueError(f"{self.name}(obs={obs!r}, t={t}) returned shape {p.shape}, expected ({self.n_actions},)")
        if not np.all(np.isfinite(p)) or np.any(p < 0) or abs(p.sum() - 1.0) > 1e-6:
            raise ValueError(f"{self.name}(obs={obs!r}, t={t}) returned {p}, not probabilities that sum to 1")
        return p

    def sample(self, obs: Any, t: int, rng: np.random.Generator) -> int:
        """Draw one action with the caller's generator."""
        return categorical_one(self.action_probs(obs, t), rng.random(), check=False)

    def __repr__(self) -> str:
        return f"CallablePolicy({self.name!r}, A={self.n_actions})"


class SB3Policy:
    """A stable-baselines3 model as a policy (``action_probs``), for Discrete actions.

    * Actor-critic models (PPO, A2C, ...: their ``policy`` has ``get_distribution``) give
      the probabilities of their action distribution, ``pi(a | obs)``.
    * Value-based models (DQN, QR-DQN, ...) have no distribution: they give the greedy
      one-hot of ``predict(obs, deterministic=True)``, i.e. the action they would take.

    SB3 policies are stationary: ``t`` is ignored. Draws use the caller's generator, not
    torch's, so a seeded rollout is reproducible.

    Args:
        model: A stable-baselines3 model (``BaseAlgorithm``) with a Discrete action space.
        name: Short name (default: the model's class name).

    Raises:
        TypeError: for a model whose action space is not Discrete.
    """

    def __init__(self, model: Any, name: str | None = None) -> None:
        if not isinstance(getattr(model, "action_space", None), spaces.Discrete):
            raise TypeError(f"an SB3 model needs a Discrete action space, got {getattr(model, 'action_space', None)}")
        self.model = model
        self.n_actions = int(model.action_space.n)
        self.name = name or type(model).__name__
        self.distributional = hasattr(model.policy, "get_distribution")

    def batch_probs(self, observations: np.ndarray) -> np.ndarray:
        """Action probabilities (N, A) for a batch of observations (one forward pass)."""
        obs = np.asarray(observations)
        if self.distributional:
            import torch as th

            policy = self.model.policy
            tensor, _ = policy.obs_to_tensor(obs)
            with th.no_grad():
                probs = policy.get_distribution(tensor).distribution.probs.cpu().numpy().astype(np.float64)
            return probs / probs.sum(axis=-1, keepdims=True)
        actions, _ = self.model.predict(obs, deterministic=True)
        actions = np.asarray(actions, dtype=np.int64).reshape(-1) - int(self.model.action_space.start)
        return np.eye(self.n_actions)[actions]

    def action_probs(self, obs: Any, t: int) -> np.ndarray:
        """``pi(. | obs)``, shape (A,)."""
        return self.batch_probs(np.asarray([obs]))[0]

    def sample(self, obs: Any, t: int, rng: np.random.Generator) -> int:
        """Draw one action with the caller's generator."""
        return categorical_one(self.action_probs(obs, t), rng.random(), check=False)

    def __repr__(self) -> str:
        kind = "distribution" if self.distributional else "greedy one-hot"
        return f"SB3Policy({self.name!r}, {kind}, A={self.n_actions})"


#: The policy forms :func:`as_policy` accepts, for error messages.
POLICY_FORMS = (
    "a tabular policy (TabularPolicy), an (S, A) stationary or (T, S, A) table, any object with "
    "action_probs(obs, t), a callable f(obs, t) -> probabilities, or a stable-baselines3 model"
)


def is_sb3_model(obj: Any) -> bool:
    """Whether ``obj`` looks like a stable-baselines3 model (duck-typed: SB3 stays optional)."""
    return all(hasattr(obj, k) for k in ("predict", "policy", "action_space", "learn"))


def as_policy(policy: Any, *, horizon: int | None = None, n_actions: int | None = None, name: str = "policy") -> Any:
    """Any accepted policy form as an object with ``action_probs(obs, t)``.

    Args:
        policy: One of :data:`POLICY_FORMS`. An (S, A) table is tiled over ``horizon``
            steps (:meth:`TabularPolicy.stationary`); objects with ``action_probs`` are
            returned as they are.
        horizon: T, needed for an (S, A) table.
        n_actions: A, needed for a callable.
        name: The policy's role, for messages and the name of a new policy object.

    Raises:
        TypeError: for anything else, listing the accepted forms.
        ValueError: for an (S, A) table without ``horizon``, a table of another rank, or
            a callable without ``n_actions``.
    """
    if isinstance(policy, (np.ndarray, list, tuple)):
        table = np.asarray(policy, dtype=np.float64)
        if table.ndim == 3:
            return TabularPolicy(table, name=name)
        if table.ndim == 2:
            if horizon is None:
                raise ValueError(f"the stationary (S, A) {name} table needs the horizon T: pass horizon=")
            return TabularPolicy.stationary(table, horizon, name=name)
        raise ValueError(f"a {name} table must have shape (S, A) or (T, S, A), got {table.shape}")
    if is_sb3_model(policy):
        return SB3Policy(policy)
    if callable(getattr(policy, "action_probs", None)) or callable(getattr(policy, "predict", None)):
        return policy  # ours, or another SB3-style PolicyPredictor (sampled through its predict)
    if callable(policy):
        if n_actions is None:
            raise ValueError(f"the callable {name} needs the action count: pass n_actions=")
        return CallablePolicy(policy, n_actions, name=getattr(policy, "__name__", name))
    raise TypeError(f"{name} must be {POLICY_FORMS}; got {type(policy).__name__}")


def env_horizon(env: Any) -> int | None:
    """An env's decision horizon T: ``unwrapped.horizon``, else the spec's ``max_episode_steps``."""
    horizon = getattr(getattr(env, "unwrapped", env), "horizon", None)
    if horizon is None:
        spec = getattr(env, "spec", None)
        horizon = getattr(spec, "max_episode_steps", None)
    return None if horizon is None else int(horizon)


def check_policy_horizon(policy: Any, steps: int | None, name: str = "policy") -> None:
    """Refuse a tabular policy shorter than the episodes it must act in.

    A Gymnasium env may run up to its ``max_episode_steps`` (FrozenLake-v1: 100, Taxi-v3:
    200); a table with fewer steps would fail mid-episode, so it is refused up front.

    Raises:
        ValueError: naming both horizons and how to build a long enough policy.
    """
    T = getattr(policy, "horizon", None)
    if steps is not None and isinstance(T, (int, np.integer)) and T < steps:
        raise ValueError(
            f"the {name} covers {T} steps but the env runs up to {steps} (its horizon or max_episode_steps); "
            f"pass TabularPolicy.stationary(table, horizon={steps}), an (S, A) table, or a ({steps}, S, A) table"
        )


def tabulate(policy: Any, horizon: int, n_states: int, *, start: int = 0, name: str = "policy") -> TabularPolicy:
    """The (T, S, A) :class:`TabularPolicy` of any policy on Discrete states ``start .. start + S - 1``.

    An SB3 model is queried once, in one batch (it is stationary); other policies once per
    (t, s). The table is validated like any other.
    """
    horizon, n_states = check_count(horizon, "horizon"), check_count(n_states, "n_states")
    if isinstance(policy, SB3Policy) or is_sb3_model(policy):
        pol = policy if isinstance(policy, SB3Policy) else SB3Policy(policy)
        probs = pol.batch_probs(np.arange(start, start + n_states))
        return TabularPolicy(np.tile(probs, (horizon, 1, 1)), name=pol.name)
    pol = as_policy(policy, horizon=horizon, name=name)
    if getattr(pol, "table", None) is not None:
        return pol
    rows = [
        [np.asarray(pol.action_probs(start + s, t), dtype=np.float64) for s in range(n_states)] for t in range(horizon)
    ]
    return TabularPolicy(np.array(rows), name=getattr(pol, "name", name))


def policy_table(
    policy: Any,
    name: str,
    *,
    horizon: int | None = None,
    n_states: int | None = None,
    n_actions: int | None = None,
    start: int = 0,
) -> np.ndarray:
    """The (T, S, A) table of any policy form (:data:`POLICY_FORMS`), validated.

    Tabular policies and (T, S, A) arrays are read as they are; an (S, A) table needs
    ``horizon``; callables and SB3 models are tabulated (:func:`tabulate`) and need
    ``horizon`` and ``n_states`` (and a callable ``n_actions``).
    """
    table = getattr(policy, "table", policy)
    if isinstance(table, np.ndarray) and table.ndim == 2 and horizon is not None:
        return TabularPolicy.stationary(table, horizon, name=name).table
    if isinstance(table, np.ndarray):
        return validate_policy_table(table, name)
    if horizon is not None and n_states is not None and (callable(policy) or is_sb3_model(policy)):
        pol = as_policy(policy, horizon=horizon, n_actions=n_actions, name=name)
        return tabulate(pol, horizon, n_states, start=start, name=name).table
    raise TypeError(f"{name} must be {POLICY_FORMS}; got {type(policy).__name__}")


def epsilon_soft(greedy: np.ndarray, epsilon: float, n_actions: int) -> np.ndarray:
    """(T, S, A) table putting ``1 - ε + ε/A`` on action ``greedy[t, s]`` and ``ε/A`` on the others.

    Raises:
        ValueError: if ``epsilon`` is not in [0, 1].
    """
    if not 0.0 <= epsilon <= 1.0:
        raise ValueError(f"epsilon must lie in [0, 1], got {epsilon}")
    greedy = np.asarray(greedy, dtype=np.int64)
    table = np.full((*greedy.shape, n_actions), epsilon / n_actions)
    np.put_along_axis(table, greedy[..., None], 1.0 - epsilon + epsilon / n_actions, axis=-1)
    return table


def check_fit_inputs(
    dataset: Any, target_policy: Any, expert_policy: Any, n_states: int | None = None, *, who: str = "this agent"
) -> tuple[np.ndarray, np.ndarray]:
    """Check an agent's ``fit`` arguments and return the (T, S, A) target and expert tables.

    Args:
        dataset: An :class:`agents.EpisodeDataset`, duck-typed (envs do not depend on agents).
        target_policy, expert_policy: Any policy form (:data:`POLICY_FORMS`); (S, A)
            tables are tiled over the dataset's horizon, callables and SB3 models tabulated.
        n_states: The state count the agent models (e.g. a discretizer's); ``None``
            reads it from the dataset, whose observations must then be Discrete.
        who: The agent's name, for the Discrete-observations message.

    Raises:
        TypeError: if ``dataset`` is not a dataset or a policy has no table.
        ValueError: for non-Discrete observations without ``n_states``, sizes that
            disagree between the dataset and the policies, or policies of another env than
            the dataset's (``metadata["env_id"]`` against the policies' ``env_id``, where known).
    """
    if not all(hasattr(dataset, k) for k in ("observation_space", "action_space", "horizon", "n_actions")):
        raise TypeError(f"dataset must be an EpisodeDataset, got {type(dataset).__name__}")
    if n_states is None and not isinstance(dataset.observation_space, spaces.Discrete):
        raise ValueError(f"{who} needs Discrete observations; discretize continuous states first")
    S = int(dataset.observation_space.n) if n_states is None else n_states
    start = int(getattr(dataset.observation_space, "start", 0)) if n_states is None else 0
    forms = {"horizon": dataset.horizon, "n_states": S, "n_actions": dataset.n_actions, "start": start}
    target = policy_table(target_policy, "target_policy", **forms)
    expert = policy_table(expert_policy, "expert_policy", **forms)
    check_same_env(dataset, ("target_policy", target_policy), ("expert_policy", expert_policy))
    if target.shape != expert.shape:
        raise ValueError(f"target {target.shape} and expert {expert.shape} policy tables differ in shape")
    whose = "dataset's" if n_states is None else "dataset's (or discretizer's)"
    expected = (dataset.horizon, int(dataset.observation_space.n) if n_states is None else n_states, dataset.n_actions)
    for what, got, want in zip(("horizon", "state count", "action count"), target.shape, expected, strict=True):
        if got != want:
            raise ValueError(f"the {whose} {what} is {want} but the policies' is {got}")
    return target, expert
