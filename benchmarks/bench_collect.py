"""Throughput of agents.collect against a bare Gymnasium loop, in one run.

Run:
    python benchmarks/bench_collect.py --episodes 2000
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np

import sltd_envs  # noqa: F401
from agents import collect


def bare_loop(env: gym.Env, table: np.ndarray, n_episodes: int, seed: int) -> int:
    rng = np.random.default_rng(seed + 1)
    steps = 0
    env.reset(seed=seed)
    for _ in range(n_episodes):
        obs, info = env.reset()
        done = False
        while not done:
            a = int(rng.random() > table[info["t"], obs, 0])
            obs, _, term, trunc, info = env.step(a)
            steps += 1
            done = term or trunc
    return steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--episodes", type=int, default=2000)
    args = parser.parse_args()
    env = gym.make("sltd/Synthetic-v0")
    expert = env.unwrapped.expert_policy
    t0 = time.perf_counter()
    steps = bare_loop(env, expert.table, args.episodes, seed=0)
    t_ref = time.perf_counter() - t0
    t0 = time.perf_counter()
    data = collect(env, expert, args.episodes, seed=0)
    t_collect = time.perf_counter() - t0
    assert data.n_transitions == steps
    print(f"bare loop : {steps / t_ref:12,.0f} steps/s")
    print(f"collect   : {steps / t_collect:12,.0f} steps/s (incl. validation)")
    print(f"ratio collect/bare time: {t_collect / t_ref:.2f}")


if __name__ == "__main__":
    main()
