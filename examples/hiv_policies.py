"""Regenerate the shipped Case I target policy of the HIV envs (deterministic).

The Case I target is learned by finite-horizon Q-learning on patients whose virus cannot
mutate (``sltd_envs.hiv.learn.q_learning_table``), so it is blind to resistance. The
other policies are rule-based tables computed at import (the paper's roles: Case I expert
= the second line at every visit; Case II target = the subtype-C first line, expert = the
subtype-M first line). With the defaults this writes ``sltd_envs/hiv/data/case1_target.npz``
(a few minutes on one core) and prints the returns of the target, the expert and the
declared logging policy (``env.unwrapped.logging_policy``, the clinical switch on failure)
in both cases under mutation.

Run:
    python examples/hiv_policies.py                      # regenerate the shipped file
    python examples/hiv_policies.py --patients 8 --rounds 1 --out /tmp/hiv --eval-episodes 8
"""

from __future__ import annotations

import argparse
from pathlib import Path

import gymnasium as gym
import numpy as np

import sltd_envs  # noqa: F401  (registers the envs)
from agents import collect
from sltd_envs.core.io import save_npz
from sltd_envs.hiv import learn, policies

DATA_DIR = Path(policies.__file__).parent / "data"


def evaluate(env_id: str, which: str, episodes: int, seed: int) -> float:
    """Mean return of the env's ``which`` policy over ``episodes`` vectorized episodes."""
    envs = gym.make_vec(env_id, num_envs=episodes, vectorization_mode="vector_entry_point", observation="grid")
    pol = getattr(envs.unwrapped, f"{which}_policy")
    rng = np.random.default_rng(seed + 10_000)  # a different stream from the env seeds
    obs, info = envs.reset(seed=seed)
    total = np.zeros(episodes)
    for t in range(envs.unwrapped.horizon):
        p = pol.table[t, obs]  # (N, 25)
        a = (p.cumsum(axis=1) > rng.random((episodes, 1))).argmax(axis=1)
        obs, r, _, _, info = envs.step(a)
        total += r
    return float(total.mean())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--patients", type=int, default=256, help="patients per Q-learning round")
    parser.add_argument("--rounds", type=int, default=12, help="Q-learning rounds")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=DATA_DIR, help="folder of case1_target.npz")
    parser.add_argument("--eval-episodes", type=int, default=200)
    args = parser.parse_args()
    table, meta = learn.q_learning_table(args.patients, args.rounds, args.seed)
    path = save_npz(
        args.out / policies.CASE1_TARGET_FILE,
        {"table": table},
        {**meta, "name": "hiv-I-target-qlearning", "script": "examples/hiv_policies.py"},
        kind=policies.POLICY_KIND,
        version=policies.POLICY_FORMAT_VERSION,
    )
    greedy = np.bincount(table.argmax(axis=2).ravel(), minlength=25)
    print(f"wrote {path}; greedy actions over (t, cell): most common {np.argsort(greedy)[::-1][:3].tolist()}")
    if args.out.resolve() != DATA_DIR.resolve():
        print("(evaluation below uses the installed policy file, not the one just written)")
    for env_id in ("sltd/HIV-CaseI-v0", "sltd/HIV-CaseII-v0"):
        for which in ("target", "expert"):
            value = evaluate(env_id, which, args.eval_episodes, seed=args.seed + 1)
            print(f"{env_id:20s} {which:7s} mean return {value:8.3f} ({args.eval_episodes} episodes)")
        # The logging policy is history-dependent (no table): roll it out through collect.
        env = gym.make(env_id, observation="grid")
        data = collect(env, env.unwrapped.logging_policy, args.eval_episodes, seed=args.seed + 1)
        value = float(data.rewards.sum() / data.n_episodes)
        name = data.metadata["policy"]
        print(f"{env_id:20s} logging mean return {value:8.3f} ({args.eval_episodes} episodes, {name})")


if __name__ == "__main__":
    main()
