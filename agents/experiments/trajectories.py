"""Per-step records of composed-policy rollouts, for the trajectory figures."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from agents._rollout import action_probs, is_permanent, rollout_blocks, vector_spec
from agents.deferral import acting_policy_of
from sltd_envs.core.sampling import categorical_one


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
    charge after its first deferral; a rule with its own ``acting_policy`` acts with it
    where it does not defer (instead of the target), on both paths.

    Returns:
        ``rewards`` (N, T) and ``deferred`` (N, T) with zeros after an episode ends,
        ``alive`` (N, T) marking the steps that happened, and ``observations`` (N, T + 1)
        (discrete observations only; the last observation repeats after an episode ends).
    """
    spec = vector_spec(env)
    if isinstance(env, str):
        env = gym.make(env)
    horizon = int(env.unwrapped.horizon)
    env_seq, act_seq = np.random.SeedSequence(seed).spawn(2)
    rng = np.random.default_rng(act_seq)
    n = n_episodes
    if spec is not None:
        envs = gym.make_vec(spec, num_envs=n, vectorization_mode="vector_entry_point")
        try:
            seed0, rules = int(env_seq.generate_state(1)[0]), [deferral_policy]
            rec = rollout_blocks(
                envs, target_policy, expert_policy, rules, n, n, seed0, None, rng, record=True, max_steps=horizon
            ).record
        finally:
            envs.close()
        pad = ((0, 0), (0, horizon - rec["alive"].shape[1]))  # columns the rollout never reached
        out = {name: np.pad(rec[name], pad) for name in ("rewards", "deferred", "alive")}
        return {**out, "observations": np.pad(rec["observations"].astype(np.int64), pad, mode="edge")}
    permanent = is_permanent(deferral_policy)
    acting = acting_policy_of(deferral_policy, target_policy)
    rewards = np.zeros((n, horizon))
    deferred = np.zeros((n, horizon), dtype=bool)
    alive = np.zeros((n, horizon), dtype=bool)
    observations = np.zeros((n, horizon + 1), dtype=np.int64)
    start = int(env.action_space.start)
    for ep in range(n):
        obs, info = env.reset(seed=int(env_seq.generate_state(1)[0]) if ep == 0 else None)
        t, done, handed_over = int(info.get("t", 0)), False, False
        observations[ep, :] = int(obs)
        while not done and t < horizon:
            defer = handed_over or bool(deferral_policy.defer(obs, t))
            handed_over = defer and permanent
            p = action_probs(expert_policy if defer else acting, obs, t)
            obs, r, terminated, truncated, info = env.step(start + categorical_one(p, rng.random()))
            rewards[ep, t], deferred[ep, t], alive[ep, t] = float(r), defer, True
            observations[ep, t + 1 :] = int(obs)
            t = int(info["t"]) if "t" in info else t + 1
            done = terminated or truncated
    return {"rewards": rewards, "deferred": deferred, "alive": alive, "observations": observations}
