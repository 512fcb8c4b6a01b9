"""Reproduce the paper's HIV columns (Case I and II) with continuous-state SLTD.

Batch data of 50 patients (Box observations: log10 viral load, CD4, genotype) from each
case's expert; SLTD and its variants, with K samples and the K=1 ablation, fitted by
``agents.sltd.ContinuousSLTD`` (Normal-Gamma dynamics mapped onto the 100-cell grid) on
the paper's (c, tau) grid; grid points screened by exact value under a maximum-likelihood
model fitted from separate rollouts (as the paper evaluates HIV); the chosen points
evaluated by Monte-Carlo in the env. See ``agents.experiments.hiv`` for the protocol.

Run:
    python examples/hiv_sltd.py                     # full protocol, both cases (~8-16 min per case on 2 shared cores)
    python examples/hiv_sltd.py --cases I --grid small --samples 5 --bootstraps 1 \\
        --model-episodes 100 --eval-episodes 20 --variants full --episodes 10
"""

from __future__ import annotations

import argparse
import time

import sltd_envs  # noqa: F401  (registers the envs)
from agents.experiments.hiv import DEFAULT_BATCH, DEFAULT_BOOTSTRAPS, DEFAULT_SAMPLES, ablation_gap, reproduce_hiv
from agents.experiments.sweep import COSTS, THRESHOLDS
from agents.sltd import VARIANTS

SMALL_GRID = ((0.0, 0.1, 1.0), (0.0, 0.4))


def main(argv: list[str] | None = None) -> None:
    """Parse the arguments, run each case and print its table."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cases", nargs="+", default=["I", "II"], choices=["I", "II"])
    parser.add_argument("--episodes", type=int, default=DEFAULT_BATCH, help="batch-data patients")
    parser.add_argument("--samples", type=int, default=DEFAULT_SAMPLES, help="K posterior samples")
    parser.add_argument("--bootstraps", type=int, default=DEFAULT_BOOTSTRAPS)
    parser.add_argument("--model-episodes", type=int, default=3000, help="rollouts of the MLE model")
    parser.add_argument("--eval-episodes", type=int, default=1000)
    parser.add_argument("--grid", choices=["paper", "small"], default="paper")
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    costs, thresholds = (COSTS, THRESHOLDS) if args.grid == "paper" else SMALL_GRID
    for case in args.cases:
        start = time.perf_counter()
        rep = reproduce_hiv(
            case,
            n_episodes=args.episodes,
            n_samples=args.samples,
            n_bootstraps=args.bootstraps,
            n_model=args.model_episodes,
            n_eval=args.eval_episodes,
            costs=costs,
            thresholds=thresholds,
            variants=args.variants,
            seed=args.seed,
        )
        print(rep.table())
        res = rep.results
        sltd, tar, exp = res["SLTD"].mc, res["target"].mc, res["expert"].mc
        print(
            f"SLTD − max(target, expert) = {sltd.value_mean - max(tar.value_mean, exp.value_mean):+.3f}; "
            f"SLTD − SLTD (K=1) = {ablation_gap(rep)[0]:+.3f} ± {ablation_gap(rep)[1]:.3f} (2 s.e.)"
        )
        print(f"wall time {time.perf_counter() - start:.0f} s\n")


if __name__ == "__main__":
    main()
