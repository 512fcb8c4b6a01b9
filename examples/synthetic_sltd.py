"""Reproduce the paper's synthetic results: SLTD, its variants, the K=1 ablations and the baselines.

Collects batch data with the expert on sltd/Synthetic-v0, sweeps c and tau over the
paper's grids for every SLTD variant (K = 200 and K = 1, 5 bootstraps) and the baselines
(Augmented-MDP, Mozannar with its alpha grid, Madras), picks each method's best
parameters by exact value, and prints value ± 2 s.e. over 1000 Monte-Carlo
episodes and the deferral frequency beside the paper's Table "value_results". It also
prints the deferral-probability maps g~(s, t) at c = 0 (the paper's Figure
"def_policy_plot") and the uncertainty decomposition at SLTD's first deferral.

Run:
    python examples/synthetic_sltd.py               # the full protocol (about a minute)
    python examples/synthetic_sltd.py --samples 20  # a quick look
"""

from __future__ import annotations

import argparse

import gymnasium as gym
import numpy as np

import sltd_envs  # noqa: F401
from agents import decompose_uncertainty
from agents.experiments.synthetic import reproduce_synthetic
from agents.sltd import SLTD


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """The flags, named as the keywords of ``reproduce_synthetic``."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", dest="n_episodes", type=int, default=1000, help="batch episodes from the expert")
    p.add_argument("--samples", dest="n_samples", type=int, default=200, help="K posterior samples per bootstrap")
    p.add_argument("--bootstraps", dest="n_bootstraps", type=int, default=5)
    p.add_argument("--eval-episodes", dest="n_eval", type=int, default=1000, help="Monte-Carlo evaluation episodes")
    p.add_argument("--seed", type=int, default=0)
    return p.parse_args(argv)


def main(argv: list[str] | None = None):
    args = parse_args(argv)
    rep = reproduce_synthetic(**vars(args))
    print(f"sltd/Synthetic-v0, {rep.dataset.n_episodes} expert episodes, seed {args.seed}\n")
    print(rep.table())
    np.set_printoptions(precision=2, suppress=True, linewidth=120)
    for name, g in rep.maps.items():
        print(f"\n{name}: g~(s, t) at c = 0 (rows: states 0..7, columns: t = 0..14)")
        print(g.T)
    env = gym.make("sltd/Synthetic-v0")
    tar, exp = env.unwrapped.target_policy, env.unwrapped.expert_policy
    agent = SLTD(n_samples=args.n_samples, n_bootstraps=args.n_bootstraps, seed=args.seed)
    best = rep.results["SLTD"].policy
    dec = decompose_uncertainty(
        env, rep.dataset, tar, exp, best, agent=agent, n_models=200, n_trajectories=50, seed=args.seed
    )
    print(
        f"\nuncertainty at SLTD's first deferral (t={dec.t}, s={dec.state}): total {dec.total:.3f} = "
        f"epistemic {dec.epistemic:.3f} + aleatoric {dec.aleatoric:.3f} (epistemic share {dec.epistemic_fraction:.1%})"
    )
    return rep


if __name__ == "__main__":
    main()
