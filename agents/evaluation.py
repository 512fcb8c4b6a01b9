"""Evaluate a composed policy: Monte-Carlo in the env, or exactly on a tabular model.

The composed policy acts with the target unless ``g(s, t)`` says defer, in which case
the expert acts. A rule with its own ``acting_policy`` (e.g. Mozannar's recommender,
``act="recommender"``) acts with that policy instead of the target where it does not
defer, in :func:`evaluate`, :func:`evaluate_many` and :func:`exact_value` alike. A
*permanent* deferral policy (``deferral_policy.permanent``, e.g. the Augmented-MDP
baseline) hands over for good: after its first deferral the expert acts for the rest of
the episode, and those steps count as deferred. Values are the env's own returns, never
cost-penalized (as in the paper); the deferral frequency is the fraction of the steps
taken that were deferred, E[deferred steps] / E[steps taken], in both (an episode that
terminates early takes fewer steps; a tabular model's absorbing sink takes none).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

from agents._rollout import action_probs, check_shapes, env_horizon, is_permanent, rollout_batches, vector_spec
from agents.deferral import DeferralPolicy, acting_policy_of, acting_table
from sltd_envs.core.checks import check_count
from sltd_envs.core.policies import as_policy, policy_table
from sltd_envs.core.sampling import categorical_one
from sltd_envs.core.tabular import mixture_table, policy_q_values, state_occupancy, validate_model


@dataclass(frozen=True)
class EvalResult:
    """Value and deferral statistics of a composed policy.

    Attributes:
        value_mean: Mean (or exact) return from the start state.
        value_se2: Two standard errors of ``value_mean`` (0 for exact figures).
        defer_frequency: Fraction of steps deferred.
        n_episodes: Episodes rolled out (0 for exact figures).
        first_deferral: Mean step of the first deferral over episodes that defer at all
            (``None`` when none does); a measure of how pre-emptive a rule is.
        returns: Per-episode returns (empty for exact figures).
    """

    value_mean: float
    value_se2: float
    defer_frequency: float
    n_episodes: int = 0
    first_deferral: float | None = None
    returns: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)

    def __str__(self) -> str:
        return f"{self.value_mean:.3f} ± {self.value_se2:.3f} (defer {self.defer_frequency:.3f})"


def _result(returns: np.ndarray, deferred: int, steps: int, firsts: np.ndarray) -> EvalResult:
    """The :class:`EvalResult` of Monte-Carlo returns, step counts and first-deferral steps."""
    return EvalResult(
        value_mean=float(returns.mean()),
        value_se2=float(2.0 * returns.std(ddof=1) / np.sqrt(len(returns))),
        defer_frequency=deferred / steps,
        n_episodes=len(returns),
        first_deferral=float(np.mean(firsts)) if len(firsts) else None,
        returns=returns,
    )


def _evaluate_vector(
    spec: Any,
    target_policy: Any,
    expert_policy: Any,
    policies: list[Any],
    n_episodes: int,
    seed: int | None,
    batch_size: int,
    options: dict[str, Any] | None = None,
) -> list[EvalResult]:
    """Batched rollouts through the env's native ``VectorEnv`` (:func:`rollout_batches`).

    Policy ``j`` owns block ``j`` of the vector env (``options={"replicas": P}`` gives every
    block the same patients); exactly ``n_episodes`` first episodes per block are counted.
    """
    P = len(policies)
    returns, firsts = [], []
    deferred = steps = np.zeros(P, dtype=np.int64)
    # The same streams as the plain loop of evaluate(); block j sees what a lone evaluation sees.
    for k, roll in rollout_batches(spec, target_policy, expert_policy, policies, n_episodes, seed, batch_size, options):
        returns.append(roll.returns.reshape(P, -1)[:, :k])
        firsts.append(roll.first.reshape(P, -1)[:, :k])
        deferred, steps = deferred + roll.deferred, steps + roll.steps
    ret, first = np.concatenate(returns, axis=1), np.concatenate(firsts, axis=1)
    return [_result(ret[j].copy(), int(deferred[j]), int(steps[j]), first[j][first[j] >= 0]) for j in range(P)]


def _as_policies(env: gym.Env | str, *policies: Any) -> list[Any]:
    """Every policy form (:data:`sltd_envs.core.policies.POLICY_FORMS`) as an ``action_probs`` object."""
    if all(callable(getattr(p, "action_probs", None)) for p in policies):
        return list(policies)
    e = gym.make(env) if isinstance(env, str) else env
    try:
        n_actions = int(e.action_space.n) if hasattr(e.action_space, "n") else None
        names = ("target_policy", "expert_policy")
        return [
            as_policy(p, horizon=env_horizon(e), n_actions=n_actions, name=n)
            for p, n in zip(policies, names, strict=True)
        ]
    finally:
        if e is not env:
            e.close()


def evaluate(
    env: gym.Env | str,
    target_policy: Any,
    expert_policy: Any,
    deferral_policy: DeferralPolicy,
    n_episodes: int = 1000,
    seed: int | None = 0,
    *,
    vectorized: bool | None = None,
    batch_size: int = 1000,
) -> EvalResult:
    """Roll the composed policy out in the env.

    Envs registered with a native ``vector_entry_point`` (such as
    ``sltd/DiabetesDrift-v0``) are rolled out in batches through it, from the env's spec
    (its registered kwargs included); others step one env in a plain loop.

    Args:
        env: An env or a registered env id.
        target_policy, expert_policy: Objects with ``action_probs(obs, t)``.
        deferral_policy: Object with ``defer(obs, t) -> bool``; when it has a true
            ``permanent`` attribute, its first deferral hands the episode to the expert
            for good; when it has a non-None ``acting_policy``, that policy acts where it
            does not defer (instead of ``target_policy``).
        n_episodes: Episodes to roll out, >= 2 (for a standard error).
        seed: Seed of the env and of the action draws.
        vectorized: Force (``True``) or forbid (``False``) the vector-env path; ``None``
            uses it when the env has one.
        batch_size: Sub-envs per batch on the vector path.

    Returns:
        An :class:`EvalResult` with the mean return, two standard errors and the
        fraction of steps deferred.
    """
    n_episodes = check_count(n_episodes, "n_episodes", minimum=2, expected="an integer >= 2")
    batch_size = check_count(batch_size, "batch_size")
    target_policy, expert_policy = _as_policies(env, target_policy, expert_policy)
    if not callable(getattr(deferral_policy, "defer", None)):
        raise TypeError("deferral_policy must have a defer(obs, t) method")
    spec = vector_spec(env, vectorized)
    if spec is not None:
        return _evaluate_vector(spec, target_policy, expert_policy, [deferral_policy], n_episodes, seed, batch_size)[0]
    if isinstance(env, str):
        env = gym.make(env)
    spaces = env.observation_space, env.action_space
    check_shapes(*spaces, env_horizon(env), target_policy, expert_policy, [deferral_policy])
    env_seq, act_seq = np.random.SeedSequence(seed).spawn(2)
    rng = np.random.default_rng(act_seq)
    start = int(env.action_space.start)
    returns = np.zeros(n_episodes)
    deferred_steps = total_steps = 0
    firsts = []
    permanent = is_permanent(deferral_policy)
    acting = acting_policy_of(deferral_policy, target_policy)
    for ep in range(n_episodes):
        obs, info = env.reset(seed=int(env_seq.generate_state(1)[0]) if ep == 0 else None)
        t = int(info.get("t", 0))
        first = None
        done = False
        while not done:
            # After a permanent hand-over the rule is not consulted again: the expert acts.
            defer = (permanent and first is not None) or bool(deferral_policy.defer(obs, t))
            a = start + categorical_one(action_probs(expert_policy if defer else acting, obs, t), rng.random())
            if defer:
                deferred_steps += 1
                if first is None:
                    first = t
            obs, r, terminated, truncated, info = env.step(a)
            returns[ep] += float(r)
            total_steps += 1
            t = int(info["t"]) if "t" in info else t + 1
            done = terminated or truncated
        if first is not None:
            firsts.append(first)
    return _result(returns, deferred_steps, total_steps, np.array(firsts, dtype=np.int64))


def evaluate_many(
    env: gym.Env | str,
    target_policy: Any,
    expert_policy: Any,
    deferral_policies: Sequence[Any],
    n_episodes: int = 1000,
    seed: int | None = 0,
    *,
    max_envs: int = 20_000,
) -> list[EvalResult]:
    """Evaluate several deferral policies on common random numbers, in few large batches.

    ``evaluate_many(...)[j]`` is exactly ``evaluate(env, target_policy, expert_policy,
    deferral_policies[j], n_episodes, seed)``: every policy meets the same patients, days
    and action draws. Where the env's native vector env accepts the ``replicas`` reset
    option (``sltd/DiabetesDrift-v0``), up to ``max_envs // n_episodes`` policies share
    one vector env, each in its own block of ``n_episodes`` sub-envs living the same
    replicated days, so one batched rollout serves them all (the cost of a screening
    sweep is then set by the simulator, not by per-batch overhead). Otherwise, and when
    ``n_episodes`` exceeds one batch of :func:`evaluate` (1000), it calls
    :func:`evaluate` per policy. Policies with identical decisions are rolled out once.

    Args:
        env: An env or a registered env id.
        target_policy, expert_policy: As for :func:`evaluate`.
        deferral_policies: Objects with ``defer(obs, t)`` (``DeferralPolicy`` tables are
            looked up for all blocks at once).
        n_episodes: Episodes per policy, in [2, 1000] for the batched path.
        seed: Seed of the env and of the action draws (shared by all policies).
        max_envs: Most sub-envs in one vector env (memory: about 30 kB per diabetes
            patient).

    Returns:
        One :class:`EvalResult` per policy, in order.
    """
    n_episodes = check_count(n_episodes, "n_episodes", minimum=2, expected="an integer >= 2")
    max_envs = check_count(max_envs, "max_envs")
    target_policy, expert_policy = _as_policies(env, target_policy, expert_policy)
    policies = list(deferral_policies)
    for pol in policies:
        if not callable(getattr(pol, "defer", None)):
            raise TypeError("every deferral policy must have a defer(obs, t) method")
    # Identical tables give identical rollouts: evaluate each distinct one once. The acting
    # policy is part of the key: equal decisions with different recommenders differ.
    keys, distinct, index = {}, [], []
    for pol in policies:
        dec = getattr(pol, "decisions", None)
        acting = getattr(pol, "acting_policy", None)
        acting_key = None if acting is None else np.asarray(acting.table).tobytes()
        key = (dec.tobytes(), dec.shape, is_permanent(pol), acting_key) if isinstance(dec, np.ndarray) else id(pol)
        if key not in keys:
            keys[key] = len(distinct)
            distinct.append(pol)
        index.append(keys[key])
    spec = vector_spec(env)
    per_batch = max(1, int(max_envs) // int(n_episodes))
    results: list[EvalResult] = []
    if spec is None or n_episodes > 1000 or not _supports_replicas(spec):
        results = [evaluate(env, target_policy, expert_policy, pol, n_episodes, seed) for pol in distinct]
    else:
        for j0 in range(0, len(distinct), per_batch):
            chunk = distinct[j0 : j0 + per_batch]
            opts = {"replicas": len(chunk)}
            results += _evaluate_vector(spec, target_policy, expert_policy, chunk, int(n_episodes), seed, 1000, opts)
    return [results[i] for i in index]


def _supports_replicas(spec: Any) -> bool:
    envs = gym.make_vec(spec, num_envs=1, vectorization_mode="vector_entry_point")
    try:
        return "replicas" in getattr(envs.unwrapped, "reset_options", ())
    finally:
        envs.close()


def initial_distribution(initial_state: int | np.ndarray, n_states: int) -> np.ndarray:
    """The (S,) start distribution of a state index or of a distribution, checked.

    Raises:
        ValueError: for an index outside [0, S) or a vector that is no distribution over S states.
    """
    S = n_states
    if np.ndim(initial_state) == 0:
        if not 0 <= int(initial_state) < S:
            raise ValueError(f"initial_state {initial_state} is outside [0, {S})")
        return np.eye(S)[int(initial_state)]
    d0 = np.asarray(initial_state, dtype=np.float64)
    if d0.shape != (S,) or np.any(d0 < 0) or not np.isclose(d0.sum(), 1.0):
        raise ValueError("initial_state must be a state index or a distribution of shape (S,)")
    return d0


def exact_value(
    P: np.ndarray,
    R: np.ndarray,
    target_policy: Any,
    expert_policy: Any,
    deferral_policy: DeferralPolicy | np.ndarray,
    initial_state: int | np.ndarray = 0,
    *,
    permanent: bool | None = None,
    sink: int | None = None,
) -> EvalResult:
    """Exact value and expected deferral frequency of the composed policy (no sampling).

    The deferral frequency is E[deferred steps] / E[steps taken], the figure
    :func:`evaluate` estimates by Σ deferred / Σ steps. Without a sink every episode
    takes T steps, so it is E[deferred steps] / T. Steps in an absorbing *sink* (where
    :func:`sltd_envs.core.tabular_model` sends terminated episodes) are not taken: the
    rule is never consulted there, and they count neither as deferred nor as steps.

    Policies and rules may cover the env's S states while the model has S + 1 (as
    :func:`~sltd_envs.core.tabular_model` returns): the model's last state is then the
    sink, padded with a uniform action row that never defers (any row gives the same
    value there), and an initial distribution of shape (S,) gets zero sink mass.

    Args:
        P: True transitions (T, S, A, S).
        R: True expected rewards (T, S, A).
        target_policy, expert_policy: Tabular policies (``.table``) or (T, S, A) arrays,
            or (T, S - 1, A) to leave out the sink.
        deferral_policy: A :class:`DeferralPolicy` or a (T, S) array of decisions (or
            deferral probabilities, for a stochastic rule); (T, S - 1) leaves out the sink.
            A policy's ``acting_policy`` (see :func:`agents.deferral.acting_table`)
            replaces the target where the rule does not defer, on the per-step and the
            permanent path and in the first-deferral figure.
        initial_state: A start state index, or an initial distribution of shape (S,)
            (or (S - 1,) with the sink left out).
        permanent: Whether the first deferral hands over for good; ``None`` (the
            default) reads ``deferral_policy.permanent`` (``False`` for a bare array).
        sink: Index of the absorbing, zero-reward state whose steps are not taken, for
            tables that already cover it; ``None`` means the last state when a table
            leaves it out, else no sink.

    Returns:
        An :class:`EvalResult` with ``value_se2 = 0``; ``first_deferral`` is the
        expected first-deferral step among episodes that defer.

    Raises:
        ValueError: on shapes that disagree, a ``sink`` that is not absorbing with zero
            reward, or a start in the sink.
    """
    P, R = validate_model(P, R)
    return _exact_value(P, R, target_policy, expert_policy, deferral_policy, initial_state, permanent, sink)


def exact_values(
    P: np.ndarray,
    R: np.ndarray,
    target_policy: Any,
    expert_policy: Any,
    deferral_policies: Sequence[DeferralPolicy | np.ndarray],
    initial_state: int | np.ndarray = 0,
    *,
    permanent: bool | None = None,
    sink: int | None = None,
) -> list[EvalResult]:
    """:func:`exact_value` of every rule of a grid on one model, checked once.

    The same numbers as ``[exact_value(P, R, ..., g, ...) for g in deferral_policies]``,
    bit for bit: the model's validation (a pass over all of ``P``, on the HIV grid as long
    as a rule's evaluation) is shared, and rules that a grid repeats (the same decisions,
    hand-over mode and acting policy: many (c, tau) points decide alike) are evaluated
    once, by the very same computation.
    """
    P, R = validate_model(P, R)
    done: dict[tuple, EvalResult] = {}
    out = []
    for g in deferral_policies:
        decisions = g.decisions if isinstance(g, DeferralPolicy) else np.asarray(g)
        mode = is_permanent(g) if permanent is None else permanent
        acting = getattr(g, "acting_policy", None)  # the objects outlive the loop, so ids are unique
        key = (decisions.dtype.str, decisions.shape, decisions.tobytes(), mode, None if acting is None else id(acting))
        if key not in done:
            done[key] = _exact_value(P, R, target_policy, expert_policy, g, initial_state, permanent, sink)
        out.append(done[key])
    return out


def _exact_value(
    P: np.ndarray,
    R: np.ndarray,
    target_policy: Any,
    expert_policy: Any,
    deferral_policy: DeferralPolicy | np.ndarray,
    initial_state: int | np.ndarray,
    permanent: bool | None,
    sink: int | None,
) -> EvalResult:
    """:func:`exact_value` on a model :func:`validate_model` has checked."""
    T, S, _ = R.shape
    # (S, A) tables are tiled over the model's T steps; callables and SB3 models need
    # tabulating first (sltd_envs.core.policies.tabulate), for the model may add a sink.
    tar = policy_table(target_policy, "target_policy", horizon=T)
    # Where the rule does not defer its own acting policy acts, if it has one.
    tar = acting_table(deferral_policy, tar, strict=False)  # shapes are checked after the sink padding
    exp = policy_table(expert_policy, "expert_policy", horizon=T)
    g = deferral_policy.decisions if isinstance(deferral_policy, DeferralPolicy) else np.asarray(deferral_policy)
    g = g.astype(np.float64)
    tar, exp, g, initial_state, sink = _pad_sink(P, R, tar, exp, g, initial_state, sink)
    if tar.shape != R.shape or exp.shape != R.shape:
        raise ValueError(f"policy tables must have shape {R.shape}, got {tar.shape} and {exp.shape}")
    if g.shape != (T, S):
        raise ValueError(f"deferral decisions must have shape {(T, S)}, got {g.shape}")
    d0 = initial_distribution(initial_state, S)
    live = None
    if sink is not None:
        if d0[sink] > 0:
            raise ValueError(f"initial_state puts mass on the sink state {sink}: an episode must take a step")
        live = np.arange(S) != sink
        g[:, sink] = 0.0  # the rule is never consulted where no step is taken
    if permanent is None:
        permanent = is_permanent(deferral_policy)
    if permanent:
        value, freq = _permanent_value(P, R, tar, exp, g, d0, live)
    else:
        mix = mixture_table(tar, exp, g)
        _, V = policy_q_values(P, R, mix)
        occ = state_occupancy(P, mix, d0)[:T]
        # Without a sink every episode takes T steps (dividing by T keeps the old bits).
        steps = T if live is None else occ[:, live].sum()
        freq = float((occ * g).sum() / steps)
        value = float(d0 @ V[0])
    # First deferral: propagate the mass that has not deferred yet (the same for a
    # permanent rule: before its first deferral it follows the target either way).
    alive = d0.copy()
    p_first = np.zeros(T)
    for t in range(T):
        p_first[t] = alive @ g[t]
        alive = np.einsum("s,sa,sax->x", alive * (1 - g[t]), tar[t], P[t])
    first = float(np.arange(T) @ p_first / p_first.sum()) if p_first.sum() > 0 else None
    return EvalResult(value_mean=value, value_se2=0.0, defer_frequency=freq, first_deferral=first)


def _pad_sink(
    P: np.ndarray,
    R: np.ndarray,
    tar: np.ndarray,
    exp: np.ndarray,
    g: np.ndarray,
    initial_state: int | np.ndarray,
    sink: int | None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int | np.ndarray, int | None]:
    """Pad tables that leave out the model's last state, and check the sink.

    A table over S - 1 states on an S-state model means the last state is the sink
    (absorbing, zero reward): policies get a uniform row there, the rule never defers.
    Other shapes pass through, for the callers' shape errors to name.
    """
    T, S, A = R.shape
    short = [x.ndim >= 2 and x.shape[1] == S - 1 for x in (tar, exp, g)]
    short.append(np.ndim(initial_state) == 1 and np.shape(initial_state) == (S - 1,))
    if sink is not None:
        if isinstance(sink, bool) or not isinstance(sink, (int, np.integer)) or not 0 <= sink < S:
            raise ValueError(f"sink must be a state index in [0, {S}), got {sink!r}")
        if any(short) and sink != S - 1:
            raise ValueError(f"tables over {S - 1} states leave out state {S - 1}, but sink={sink}")
        if not _is_sink(P, R, int(sink)):
            raise ValueError(f"state {sink} is not an absorbing zero-reward sink, so its steps cannot be left out")
    elif any(short) and _is_sink(P, R, S - 1):
        sink = S - 1
    else:
        return tar, exp, g, initial_state, None  # the callers' shape checks name any mismatch
    sink = int(sink)
    if short[0]:
        tar = np.insert(tar, sink, 1.0 / A, axis=1)
    if short[1]:
        exp = np.insert(exp, sink, 1.0 / A, axis=1)
    if short[2]:
        g = np.insert(g, sink, 0.0, axis=1)
    else:
        g = g.copy()  # the caller's decisions stay untouched when the sink is zeroed
    if short[3]:
        initial_state = np.insert(np.asarray(initial_state, dtype=np.float64), sink, 0.0)
    return tar, exp, g, initial_state, sink


def _is_sink(P: np.ndarray, R: np.ndarray, state: int) -> bool:
    """Whether ``state`` loops to itself under every action and step, with zero reward."""
    return bool(np.allclose(P[:, state, :, state], 1.0, rtol=0, atol=1e-12) and not np.any(R[:, state, :]))


def _permanent_value(
    P: np.ndarray,
    R: np.ndarray,
    tar: np.ndarray,
    exp: np.ndarray,
    g: np.ndarray,
    d0: np.ndarray,
    live: np.ndarray | None = None,
) -> tuple[float, float]:
    """Value and deferral frequency of a permanent hand-over rule: a 2-mode DP.

    Mode 0 (not handed over yet) hands over with probability ``g[t, s]``, and the expert
    then acts from that very step on (mode 1); otherwise the target acts and the mode
    stays 0. Backward: ``V1`` is the expert's value and
    ``V0_t = g * Q0_t + (1 - g) * Qtar_t`` with ``Q0_t`` the expert's one-step value
    into ``V1_{t+1}`` and ``Qtar_t`` the target's into ``V0_{t+1}``. Forward: the mass
    of each mode, for the expected number of expert steps (over the steps taken: the
    ``live`` states, all of them when ``None``).
    """
    T, S, _ = R.shape
    _, V1 = policy_q_values(P, R, exp)
    V0 = np.zeros(S)
    for t in range(T - 1, -1, -1):
        q_tar = np.einsum("sa,sa->s", tar[t], R[t] + P[t] @ V0)
        V0 = g[t] * V1[t] + (1 - g[t]) * q_tar
    m0, m1 = d0.copy(), np.zeros(S)
    expert_steps = 0.0
    steps = 0.0
    for t in range(T):
        handing = m0 * g[t]
        m1 = m1 + handing  # the hand-over step is the expert's, and deferred
        if live is None:
            expert_steps += m1.sum()
        else:
            expert_steps += m1[live].sum()
            steps += m0[live].sum() + m1[live].sum()
        m0 = np.einsum("s,sa,sax->x", m0 - handing, tar[t], P[t])
        m1 = np.einsum("s,sa,sax->x", m1, exp[t], P[t])
    return float(d0 @ V0), float(expert_steps / (T if live is None else steps))
