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


def policy_table(policy: Any, name: str) -> np.ndarray:
    """The (T, S, A) table of a tabular policy object (or of an array), validated."""
    table = getattr(policy, "table", policy)
    if not isinstance(table, np.ndarray):
        raise TypeError(f"{name} must be a tabular policy with a .table of shape (T, S, A) or an array")
    return validate_policy_table(table, name)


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
        target_policy, expert_policy: Tabular policies or (T, S, A) arrays.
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
    target = policy_table(target_policy, "target_policy")
    expert = policy_table(expert_policy, "expert_policy")
    check_same_env(dataset, ("target_policy", target_policy), ("expert_policy", expert_policy))
    if target.shape != expert.shape:
        raise ValueError(f"target {target.shape} and expert {expert.shape} policy tables differ in shape")
    whose = "dataset's" if n_states is None else "dataset's (or discretizer's)"
    expected = (dataset.horizon, int(dataset.observation_space.n) if n_states is None else n_states, dataset.n_actions)
    for what, got, want in zip(("horizon", "state count", "action count"), target.shape, expected, strict=True):
        if got != want:
            raise ValueError(f"the {whose} {what} is {want} but the policies' is {got}")
    return target, expert
