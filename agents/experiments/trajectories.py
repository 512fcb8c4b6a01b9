"""Per-step records of composed-policy rollouts, for the trajectory figures."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np


def rollouts(
    env: gym.Env | str,
    target_policy: Any,
    expert_policy: Any,
    deferral_policy: Any,
    n_episodes: int = 200,
    seed: int | None = 0,
) -> dict[str, np.ndarray]:
    """Per-step records of composed-policy rollouts (for trajectory plots).

    A permanent deferral policy (``permanent=True``) keeps the expert in charge after its
    first deferral.

    Returns:
        ``rewards`` (N, T) and ``deferred`` (N, T) with zeros after an episode ends,
        ``alive`` (N, T) marking the steps that happened, and ``observations`` (N, T + 1)
        (discrete observations only; the last observation repeats after an episode ends).
    """
    if isinstance(env, str):
        env = gym.make(env)
    horizon = int(env.unwrapped.horizon)
    env_seq, act_seq = np.random.SeedSequence(seed).spawn(2)
    rng = np.random.default_rng(act_seq)
    start = int(env.action_space.start)
    rewards = np.zeros((n_episodes, horizon))
    deferred = np.zeros((n_episodes, horizon), dtype=bool)
    alive = np.zeros((n_episodes, horizon), dtype=bool)
    observations = np.zeros((n_episodes, horizon + 1), dtype=np.int64)
    for ep in range(n_episodes):
        obs, info = env.reset(seed=int(env_seq.generate_state(1)[0]) if ep == 0 else None)
        t, done, handed_over = int(info.get("t", 0)), False, False
        observations[ep, :] = int(obs)
        while not done and t < horizon:
            defer = handed_over or bool(deferral_policy.defer(obs, t))
            handed_over = defer and bool(getattr(deferral_policy, "permanent", False))
            p = np.asarray((expert_policy if defer else target_policy).action_probs(obs, t), dtype=np.float64)
            a = start + min(int(np.searchsorted(np.cumsum(p), rng.random(), side="right")), len(p) - 1)
            obs, r, terminated, truncated, info = env.step(a)
            rewards[ep, t], deferred[ep, t], alive[ep, t] = float(r), defer, True
            observations[ep, t + 1 :] = int(obs)
            t = int(info["t"]) if "t" in info else t + 1
            done = terminated or truncated
    return {"rewards": rewards, "deferred": deferred, "alive": alive, "observations": observations}
