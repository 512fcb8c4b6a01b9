"""The vectorized rollout core behind evaluation, data collection and the experiments.

:func:`rollout_blocks` steps a native ``VectorEnv`` whose ``P * n`` sub-envs form ``P``
blocks of ``n``, block ``j`` under deferral rule ``j``, until every counted episode has
ended. Each step draws ``n`` uniforms and tiles them over the blocks, so each block draws
exactly what a lone rollout of ``n`` sub-envs draws (common random numbers). The plain
single-env loops of :func:`agents.evaluate` and :func:`agents.collect` are its oracles.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from agents.deferral import acting_policy_of
from sltd_envs.core.policies import env_horizon
from sltd_envs.core.sampling import categorical, categorical_one


def vector_spec(env: gym.Env | str, vectorized: bool | None = None) -> Any:
    """The env's spec when it registers a native ``vector_entry_point``, else ``None``.

    ``vectorized=False`` always gives ``None`` (the plain loop); ``True`` insists on the
    vector path and raises ValueError for an env without one.
    """
    spec = gym.spec(env) if isinstance(env, str) else env.spec
    # Gymnasium refuses the vector entry point of a spec with wrappers (a DeferralWrapper,
    # say): such an env takes the single-env path, which steps the env as it was built.
    if spec is None or spec.vector_entry_point is None or spec.additional_wrappers:
        spec = None
    if vectorized and spec is None:
        raise ValueError("this env has no vector_entry_point; use vectorized=None or False")
    return None if vectorized is False else spec


def is_permanent(deferral_policy: Any) -> bool:
    """Whether the rule hands over for good (duck-typed, so custom rules may opt in)."""
    return bool(getattr(deferral_policy, "permanent", False))


def check_shapes(
    observation_space: Any, action_space: Any, horizon: int | None, target: Any, expert: Any, rules: Sequence[Any]
) -> None:
    """Refuse tables that do not fit the env, before anything is rolled out.

    Policy tables (``.table``, (T, S, A)) and deferral tables (``.decisions``, (T, S))
    must have the env's horizon T and, for Discrete observations, its state count S; a
    policy table may not have more actions than the env. A rule's own ``acting_policy``
    (which acts where it does not defer) is checked as a policy table. Without these checks
    a (28, 100) rule would "evaluate" on the 15-step, 8-state synthetic env through clamped
    indices.

    Raises:
        ValueError: naming the table and the mismatch.
    """
    n_states = int(observation_space.n) if hasattr(observation_space, "n") else None
    n_actions = int(action_space.n) if hasattr(action_space, "n") else None
    named = [("target_policy", target, "table"), ("expert_policy", expert, "table")]
    named += [("deferral_policy", rule, "decisions") for rule in rules]
    named += [
        ("deferral_policy.acting_policy", rule.acting_policy, "table")
        for rule in rules
        if getattr(rule, "acting_policy", None) is not None
    ]
    for name, obj, attr in named:
        table = getattr(obj, attr, None)
        if not isinstance(table, np.ndarray):
            continue
        want = 3 if attr == "table" else 2
        if table.ndim != want:
            raise ValueError(f"{name}.{attr} must have {want} dimensions, got shape {table.shape}")
        if horizon is not None and table.shape[0] != horizon:
            raise ValueError(f"{name}.{attr} has horizon {table.shape[0]} but the env's horizon is {horizon}")
        if n_states is not None and table.shape[1] != n_states:
            raise ValueError(f"{name}.{attr} covers {table.shape[1]} states but the env has {n_states}")
        if attr == "table" and n_actions is not None and table.shape[2] > n_actions:
            raise ValueError(f"{name}.{attr} has {table.shape[2]} actions but the env has {n_actions}")


def action_probs(policy: Any, obs: Any, t: int) -> np.ndarray:
    """``policy.action_probs(obs, t)`` as float64."""
    return np.asarray(policy.action_probs(obs, t), dtype=np.float64)


def batch_probs(policy: Any, obs: np.ndarray, t: np.ndarray, n_actions: int) -> np.ndarray:
    """(N, A) action probabilities for a batch; tabular policies index their table at once."""
    table = getattr(policy, "table", None)
    if isinstance(table, np.ndarray) and obs.ndim == 1:
        return table[np.minimum(t, table.shape[0] - 1), obs]
    if not callable(getattr(policy, "action_probs", None)):
        raise TypeError("the vector path needs a policy with action_probs(obs, t); pass vectorized=False")
    p = np.stack([action_probs(policy, o, int(k)) for o, k in zip(obs, t, strict=True)])
    if p.shape[1] != n_actions:
        raise ValueError(f"policy.action_probs must return shape ({n_actions},), got {p.shape[1:]}")
    return p


def batch_defer(deferral_policy: Any, obs: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(N,) deferral decisions for a batch, through ``defer_batch`` where the rule has one."""
    if callable(getattr(deferral_policy, "defer_batch", None)) and obs.ndim == 1:
        horizon = getattr(deferral_policy, "horizon", None)
        tt = t if horizon is None else np.minimum(t, horizon - 1)
        return np.asarray(deferral_policy.defer_batch(obs, tt), dtype=bool)
    return np.array([bool(deferral_policy.defer(o, int(k))) for o, k in zip(obs, t, strict=True)])


def sample_action(policy: Any, obs: Any, t: int, rng: np.random.Generator, n_actions: int) -> int:
    """One action index (from 0) of a behaviour policy: ``action_probs`` or an SB3-style ``predict``."""
    if callable(getattr(policy, "action_probs", None)):
        p = action_probs(policy, obs, t)
        if p.shape != (n_actions,):
            raise ValueError(f"policy.action_probs must return shape ({n_actions},), got {p.shape}")
        return categorical_one(p, rng.random(), "the behaviour policy's action_probs")
    if callable(getattr(policy, "predict", None)):  # SB3 models and other PolicyPredictors
        action, _ = policy.predict(obs, deterministic=False)
        return int(np.asarray(action).reshape(-1)[0])
    raise TypeError("policy must have action_probs(obs, t) or an SB3-style predict(obs)")


@dataclass(frozen=True)
class BlockRollout:
    """What :func:`rollout_blocks` returns; sub-env ``i`` is in block ``i // n``.

    ``returns`` and ``first`` (the first deferral step, -1 for none) are (N,);
    ``deferred`` and ``steps`` count the steps of counted episodes per block (P,). With
    ``record=True``, ``record`` holds (N, K) arrays over the K steps taken: ``rewards``
    (0 once an episode has ended), ``deferred``, ``alive``, ``actions`` (as sent to the
    env), ``t``, ``terminated``, ``truncated``, and ``observations`` (N, K + 1, ...), each
    frozen after its episode's end.
    """

    returns: np.ndarray
    first: np.ndarray
    deferred: np.ndarray
    steps: np.ndarray
    reset_info: dict[str, Any]
    record: dict[str, np.ndarray] | None = None


def rollout_blocks(
    envs: gym.vector.VectorEnv,
    target: Any,
    expert: Any,
    policies: Sequence[Any],
    n: int,
    n_active: int,
    reset_seed: int | None,
    options: dict[str, Any] | None,
    rng: np.random.Generator,
    *,
    record: bool = False,
    max_steps: int | None = None,
) -> BlockRollout:
    """Reset ``envs`` (``P * n`` sub-envs) once and roll each counted sub-env's first episode out.

    Args:
        envs: A native vector env.
        target, expert: Policies with ``action_probs`` (tabular ones are indexed at once).
        policies: The deferral rule of each of the P blocks; empty for one block in which
            the target always acts (data collection). Where a rule does not defer, its
            ``acting_policy`` acts if it has one, else ``target``.
        n: Sub-envs per block.
        n_active: The first ``n_active`` sub-envs of each block are counted; the others
            step along under NEXT_STEP autoreset, masked out.
        reset_seed, options: For ``envs.reset``.
        rng: The generator of the action draws.
        record: Also return the per-step arrays.
        max_steps: Truncate episodes after this many steps.
    """
    P = max(len(policies), 1)
    start, n_actions = int(envs.single_action_space.start), int(envs.single_action_space.n)
    check_shapes(envs.single_observation_space, envs.single_action_space, env_horizon(envs), target, expert, policies)
    block = np.repeat(np.arange(P), n)
    permanent = np.array([is_permanent(p) for p in policies] or [False])[block]
    tables = [getattr(p, "decisions", None) for p in policies]
    stacked = None
    if tables and all(isinstance(d, np.ndarray) and d.shape == tables[0].shape for d in tables):
        stacked = np.stack(tables)  # (P, T, S): one fancy index for every block
    # The policy acting where each block's rule does not defer (the target unless the rule
    # has its own); None when every block uses the target, the one-lookup path of 0.1.0.
    actors = [acting_policy_of(pol, target) for pol in policies]
    own_actors = any(a is not target for a in actors)
    obs, reset_info = envs.reset(seed=reset_seed, options=options)
    t = np.asarray(reset_info.get("t", np.zeros(P * n, dtype=np.int64)), dtype=np.int64)
    active = (np.arange(P * n) % n) < n_active
    ret, first = np.zeros(P * n), np.full(P * n, -1)
    handed_over = np.zeros(P * n, dtype=bool)
    deferred, steps = np.zeros(P, dtype=np.int64), np.zeros(P, dtype=np.int64)
    rows, seen, k = [], [obs], 0  # seen: observations, each frozen after its episode's end
    while active.any():
        if not policies:
            defer = np.zeros(P * n, dtype=bool)
            p = batch_probs(target, obs, t, n_actions)
        else:
            if stacked is not None and obs.ndim == 1:
                asked = stacked[block, np.minimum(t, stacked.shape[1] - 1), obs]
            else:
                cut = [slice(j * n, (j + 1) * n) for j in range(P)]
                asked = np.concatenate([batch_defer(pol, obs[c], t[c]) for pol, c in zip(policies, cut, strict=True)])
            defer = (handed_over | asked) & active
            handed_over |= defer & permanent
            if own_actors:
                cut = [slice(j * n, (j + 1) * n) for j in range(P)]
                acting = np.concatenate(
                    [batch_probs(act, obs[c], t[c], n_actions) for act, c in zip(actors, cut, strict=True)]
                )
            else:
                acting = batch_probs(target, obs, t, n_actions)
            p = np.where(defer[:, None], batch_probs(expert, obs, t, n_actions), acting)
        # Each block draws what a lone rollout draws (common random numbers).
        a = start + categorical(p, np.tile(rng.random(n), P), "the action probabilities of a policy")
        first = np.where(defer & (first < 0), t, first)
        deferred += np.bincount(block, weights=defer, minlength=P).astype(np.int64)
        steps += np.bincount(block, weights=active, minlength=P).astype(np.int64)
        obs, r, terminated, truncated, info = envs.step(a)
        k += 1
        terminated = np.asarray(terminated)
        if max_steps is not None:
            truncated = np.asarray(truncated) | ((k >= max_steps) & ~terminated)
        r = np.where(active, r, 0.0)
        ret += r
        if record:
            seen.append(np.where(active.reshape((-1,) + (1,) * (obs.ndim - 1)), obs, seen[-1]))
            rows.append((r, defer, active.copy(), a, t, terminated, truncated))
        t = np.asarray(info["t"], dtype=np.int64) if "t" in info else t + 1
        active &= ~(terminated | truncated)
    out = None
    if record:
        names = ("rewards", "deferred", "alive", "actions", "t", "terminated", "truncated")
        out = {name: np.stack(col, axis=1) for name, col in zip(names, zip(*rows, strict=True), strict=True)}
        out["rewards"] = out["rewards"].astype(np.float64)
        out["observations"] = np.stack(seen, axis=1)
    return BlockRollout(ret, first, deferred, steps, reset_info, out)


def rollout_batches(
    spec: Any,
    target: Any,
    expert: Any,
    policies: Sequence[Any],
    n_episodes: int,
    seed: int | None,
    batch_size: int,
    options: dict[str, Any] | None = None,
    **kwargs: Any,
) -> Iterator[tuple[int, BlockRollout]]:
    """:func:`rollout_blocks` batch by batch until every block has counted ``n_episodes`` episodes.

    One vector env of ``P * min(batch_size, n_episodes)`` sub-envs serves every batch. As in
    the plain loops, only the first reset is seeded, and the actions are drawn from a second
    child of ``seed``'s sequence. Yields the counted sub-envs per block (the last batch may
    need fewer) and the batch's :class:`BlockRollout`; ``kwargs`` go to :func:`rollout_blocks`.
    """
    P, n = max(len(policies), 1), min(batch_size, n_episodes)
    envs = gym.make_vec(spec, num_envs=P * n, vectorization_mode="vector_entry_point")
    env_seq, act_seq = np.random.SeedSequence(seed).spawn(2)
    rng = np.random.default_rng(act_seq)
    done = 0
    try:
        while done < n_episodes:
            k = min(n, n_episodes - done)
            seed_k = int(env_seq.generate_state(1)[0]) if done == 0 else None
            yield k, rollout_blocks(envs, target, expert, policies, n, k, seed_k, options, rng, **kwargs)
            done += k
    finally:
        envs.close()
