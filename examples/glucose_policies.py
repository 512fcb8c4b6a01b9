"""Regenerate the target and expert policies shipped with sltd/DiabetesDrift-v0.

* target: greedy policy learned on the original patient (the registered env's
  ``original_patient``, adolescent#001) without drift (``drift=False``);
* expert: the epsilon-greedy version (``--epsilon``, default
  :data:`sltd_envs.glucose.policies.EXPERT_EPSILON` = 0.05, fixed a priori as about one
  arbitrary dose in twenty decisions) of the greedy policy learned on drifting days
  (adolescent#001 drifting into another adolescent).

Both come from :func:`sltd_envs.glucose.policies.learn_greedy` (tabular over 96 steps x
13 CGM bins x 25 actions; Monte-Carlo Q-values with a lower confidence bound and a greedy
improvement step, rolled out through the native vector env; the module docstring says
why not bootstrapped Q-learning, which the paper uses). The script is deterministic for a seed: same seed,
same arrays. It writes ``target_policy.npz`` and ``expert_policy.npz`` (npz + JSON) into
``--out`` (default: the package's ``sltd_envs/glucose/data/``) and prints their values
(never deferring, risk_diff return) on drifting days and on the original patient without
drift. Measured for the shipped files (seed 0, 1000 episodes, ± 2 s.e.):

    target_policy  drifting      -9.989 ± 0.957
    target_policy  stationary     1.760 ± 0.154
    expert_policy  drifting      -5.278 ± 0.774
    expert_policy  stationary     0.588 ± 0.222

Run:
    python examples/glucose_policies.py                    # the shipped files (about 20 s)
    python examples/glucose_policies.py --episodes 50 --out /tmp/pol --eval-episodes 20
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np

import sltd_envs  # noqa: F401
from agents import DeferralPolicy, evaluate
from sltd_envs.core.policies import TabularPolicy
from sltd_envs.glucose import policies

DATA_DIR = Path(policies.__file__).resolve().parent / "data"


@dataclass
class Args:
    episodes: int = 4000  #: patient-days collected per learning round
    rounds: int = 1  #: rounds of collection and greedy improvement
    explore: float = 0.5  #: per-step probability of a one-level dose perturbation
    epsilon: float = policies.EXPERT_EPSILON  #: the expert's epsilon
    eval_episodes: int = 1000  #: episodes for the printed values (0: skip)
    seed: int = 0
    out: Path = DATA_DIR


def parse_args(argv: list[str] | None = None) -> Args:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", type=int, default=Args.episodes)
    p.add_argument("--rounds", type=int, default=Args.rounds)
    p.add_argument("--explore", type=float, default=Args.explore)
    p.add_argument("--epsilon", type=float, default=Args.epsilon)
    p.add_argument("--eval-episodes", type=int, default=Args.eval_episodes)
    p.add_argument("--seed", type=int, default=Args.seed)
    p.add_argument("--out", type=Path, default=Args.out)
    return Args(**{k.replace("-", "_"): v for k, v in vars(p.parse_args(argv)).items()})


def learn(args: Args) -> dict[str, tuple[np.ndarray, dict]]:
    """The two policy tables and their metadata (deterministic for ``args.seed``)."""
    # Distinct children for the two learners: never one integer for two streams.
    target_seed, expert_seed = (int(s) for s in np.random.SeedSequence(args.seed).generate_state(2))
    common = {"n_episodes": args.episodes, "rounds": args.rounds, "explore": args.explore}
    g_tar, m_tar = policies.learn_greedy(drift=False, seed=target_seed, **common)
    g_exp, m_exp = policies.learn_greedy(drift=True, seed=expert_seed, **common)
    return {
        "target_policy": (policies.epsilon_greedy(g_tar), {"name": "target", "epsilon": 0.0, **m_tar}),
        "expert_policy": (
            policies.epsilon_greedy(g_exp, args.epsilon),
            {"name": "expert", "epsilon": args.epsilon, **m_exp},
        ),
    }


def main(argv: list[str] | None = None) -> dict[str, np.ndarray]:
    args = parse_args(argv)
    learned = learn(args)
    for name, (table, meta) in learned.items():
        path = policies.save_policy(args.out / f"{name}.npz", table, {**meta, "script_seed": args.seed})
        print(f"wrote {path}")
    if args.eval_episodes >= 2:
        never = DeferralPolicy.never(96, 13)
        for name, (table, _) in learned.items():
            pol = TabularPolicy(table, name=name)
            for drift in (True, False):
                env = gym.make("sltd/DiabetesDrift-v0", drift=drift)
                res = evaluate(env, pol, pol, never, n_episodes=args.eval_episodes, seed=args.seed + 1)
                patients = "drifting" if drift else "stationary"  # stationary: the original patient
                print(f"{name:<14} {patients:<11} {res.value_mean:8.3f} ± {res.value_se2:.3f}")
    return {name: table for name, (table, _) in learned.items()}


if __name__ == "__main__":
    main()
