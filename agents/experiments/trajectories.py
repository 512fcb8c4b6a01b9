"""Per-step records of composed-policy rollouts, for the trajectory figures."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from agents.evaluation import _batch_defer, _batch_probs, _vector_spec


def rollouts(
    env: gym.Env | str,
    target_policy: Any,
    expert_policy: Any,
    deferral_policy: Any,
    n_episodes: int = 200,
    seed: int | None = 0,
) -> dict[str, np.ndarray]:
    """Per-step records of composed-policy rollouts (for trajectory plots).

    Envs with a native ``vector_entry_point`` roll all episodes out at once; others step
    one env at a time. A permanent deferral policy (``permanent=True``) keeps the expert in
    charge after its first deferral.

    Returns:
        ``rewards`` (N, T) and ``deferred`` (N, T) with zeros after an episode ends,
        ``alive`` (N, T) marking the steps that happened, and ``observations`` (N, T + 1)
        (discrete observations only; the last observation repeats after an episode ends).
    """
    spec = _vector_spec(env)
    if isinstance(env, str):
        env = gym.make(env)
    horizon = int(env.unwrapped.horizon)
    permanent = bool(getattr(deferral_policy, "permanent", False))
    env_seq, act_seq = np.random.SeedSequence(seed).spawn(2)
    rng = np.random.default_rng(act_seq)
    n = n_episodes
    rewards = np.zeros((n, horizon))
    deferred = np.zeros((n, horizon), dtype=bool)
    alive = np.zeros((n, horizon), dtype=bool)
    observations = np.zeros((n, horizon + 1), dtype=np.int64)
    if spec is not None:
        envs = gym.make_vec(spec, num_envs=n, vectorization_mode="vector_entry_point")
        start = int(envs.single_action_space.start)
        obs, info = envs.reset(seed=int(env_seq.generate_state(1)[0]))
        t = np.asarray(info.get("t", np.zeros(n, dtype=np.int64)), dtype=np.int64)
        active = np.ones(n, dtype=bool)
        handed = np.zeros(n, dtype=bool)
        observations[:] = np.asarray(obs, dtype=np.int64)[:, None]
        for k in range(horizon):
            if not active.any():
                break
            defer = (handed | _batch_defer(deferral_policy, obs, t)) & active
            if permanent:
                handed |= defer
            p = np.where(defer[:, None], _batch_probs(expert_policy, obs, t), _batch_probs(target_policy, obs, t))
            cdf = np.cumsum(p, axis=1)
            a = np.minimum((rng.random(n)[:, None] * cdf[:, -1:] >= cdf).sum(axis=1), p.shape[1] - 1)
            obs, r, terminated, truncated, info = envs.step(start + a)
            rewards[:, k] = np.where(active, r, 0.0)
            deferred[:, k], alive[:, k] = defer, active
            o = np.asarray(obs, dtype=np.int64)
            observations[active, k + 1 :] = o[active, None]
            t = np.asarray(info["t"], dtype=np.int64) if "t" in info else t + 1
            active &= ~(terminated | truncated)
        envs.close()
        return {"rewards": rewards, "deferred": deferred, "alive": alive, "observations": observations}
    start = int(env.action_space.start)
    for ep in range(n):
        obs, info = env.reset(seed=int(env_seq.generate_state(1)[0]) if ep == 0 else None)
        t, done, handed_over = int(info.get("t", 0)), False, False
        observations[ep, :] = int(obs)
        while not done and t < horizon:
            defer = handed_over or bool(deferral_policy.defer(obs, t))
            handed_over = defer and permanent
            p = np.asarray((expert_policy if defer else target_policy).action_probs(obs, t), dtype=np.float64)
            a = start + min(int(np.searchsorted(np.cumsum(p), rng.random(), side="right")), len(p) - 1)
            obs, r, terminated, truncated, info = env.step(a)
            rewards[ep, t], deferred[ep, t], alive[ep, t] = float(r), defer, True
            observations[ep, t + 1 :] = int(obs)
            t = int(info["t"]) if "t" in info else t + 1
            done = terminated or truncated
    return {"rewards": rewards, "deferred": deferred, "alive": alive, "observations": observations}
