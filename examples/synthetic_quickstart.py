"""Quickstart on sltd/Synthetic-v0: batch data from the expert and exact policy values.

Builds the synthetic non-stationary env, collects batch data D* with the expert
(clinician) policy, and prints the exact values, under the true dynamics, of the
target policy, the expert policy and a simple fixed deferral rule that hands the risky
states 2, 3, 4 to the expert at every step.

Run:
    python examples/synthetic_quickstart.py --episodes 100 --seed 0
"""

from __future__ import annotations

import argparse

import gymnasium as gym
import numpy as np

import sltd_envs  # noqa: F401  (registers the envs)
from agents import collect
from sltd_envs.core.tabular import mixture_table, policy_q_values, state_occupancy
from sltd_envs.synthetic.model import RISKY_STATES

#: The paper's Table "value_results", Synthetic column (mean ± 2 s.e.).
PAPER = {"target": "-1.800 ± 0.071", "expert": "5.485 ± 0.035"}


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", type=int, default=100, help="episodes of batch data collected with the expert")
    p.add_argument("--seed", type=int, default=0, help="seed for the env and the behaviour policy")
    p.add_argument("--save", help="write the batch data to this path (.npz + JSON metadata)")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> dict[str, float]:
    args = parse_args(argv)
    env = gym.make("sltd/Synthetic-v0")
    target, expert = env.unwrapped.target_policy, env.unwrapped.expert_policy

    data = collect(env, expert, n_episodes=args.episodes, seed=args.seed)
    returns = np.add.reduceat(data.rewards, np.concatenate([[0], np.cumsum(data.episode_lengths)[:-1]]))
    print(f"batch data: {data}")
    print(f"  behaviour (expert) return in the data: {returns.mean():.3f} over {data.n_episodes} episodes")
    if args.save:
        print(f"  saved to {data.save(args.save)}")

    P, R = env.unwrapped.transition_model()
    T, S, _ = target.table.shape
    rule = np.zeros((T, S), dtype=bool)
    rule[:, list(RISKY_STATES)] = True
    start = np.eye(S)[0]
    rows = {
        "target": (target.table, np.zeros((T, S))),
        "expert": (expert.table, np.ones((T, S))),
        "defer in 2,3,4": (mixture_table(target.table, expert.table, rule), rule),
    }
    print("\nexact values under the true dynamics (start state 0, T = 15):")
    print(f"  {'policy':<16}{'value':>9}{'defer freq':>12}   paper")
    values = {}
    for name, (table, g) in rows.items():
        V = policy_q_values(P, R, table)[1]
        occupancy = state_occupancy(P, table, start)[:T]
        freq = float((occupancy * g).sum() / T)
        values[name] = float(V[0, 0])
        print(f"  {name:<16}{V[0, 0]:>9.3f}{freq:>12.3f}   {PAPER.get(name, '')}")
    return values


if __name__ == "__main__":
    main()
