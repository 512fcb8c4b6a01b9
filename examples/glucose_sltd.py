"""Reproduce the paper's Diabetes column: SLTD, its variants, K=1 ablations, baselines.

Collects 10 drifting-patient days with the shipped expert of sltd/DiabetesDrift-v0 (the
paper's batch size; ``--episodes`` for more), sweeps c and tau over the paper's grids
for every SLTD variant (K = 200 and K = 1, 5 bootstraps) and the baselines, ranks the
grid points by Monte-Carlo value (screening through the native vector env, then the
finalists with 1000 episodes), and prints value ± 2 s.e. and the deferral frequency
beside the paper's Table "value_results" (see agents.experiments.diabetes).

Run:
    python examples/glucose_sltd.py                           # the full protocol
    python examples/glucose_sltd.py --samples 20 --screen 50  # a quick look
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass, field

import sltd_envs  # noqa: F401
from agents.experiments.diabetes import reproduce_diabetes
from agents.experiments.registry import COSTS, THRESHOLDS
from agents.sltd import VARIANTS


@dataclass
class Args:
    episodes: int = 10  #: batch days from the expert (the paper's 10)
    samples: int = 200  #: K posterior samples per bootstrap
    bootstraps: int = 5  #: bootstrap resamples
    screen: int = 200  #: episodes per grid point when screening
    finalists: int = 3  #: grid points per method evaluated with --eval-episodes
    eval_episodes: int = 1000  #: episodes of the reported evaluation
    grid: str = "paper"  #: "paper" (11 x 6) or "small" (4 x 3)
    no_baselines: bool = False
    no_ablations: bool = False
    variants: list[str] = field(default_factory=lambda: list(VARIANTS))
    seed: int = 0


def parse_args(argv: list[str] | None = None) -> Args:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    for name in ("episodes", "samples", "bootstraps", "screen", "finalists", "eval-episodes", "seed"):
        p.add_argument(f"--{name}", type=int, default=getattr(Args, name.replace("-", "_")))
    p.add_argument("--grid", choices=("paper", "small"), default=Args.grid)
    p.add_argument("--no-baselines", action="store_true")
    p.add_argument("--no-ablations", action="store_true", help="skip the K=1 ablations")
    p.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    return Args(**{k.replace("-", "_"): v for k, v in vars(p.parse_args(argv)).items()})


def main(argv: list[str] | None = None):
    args = parse_args(argv)
    costs, thresholds = (COSTS, THRESHOLDS) if args.grid == "paper" else ((0.0, 0.01, 0.1, 1.0), (0.0, 0.4, 0.8))
    start = time.perf_counter()
    rep = reproduce_diabetes(
        n_episodes=args.episodes,
        n_samples=args.samples,
        n_bootstraps=args.bootstraps,
        n_screen=args.screen,
        n_finalists=args.finalists,
        n_eval=args.eval_episodes,
        costs=costs,
        thresholds=thresholds,
        variants=args.variants,
        ablations=not args.no_ablations,
        baselines=not args.no_baselines,
        seed=args.seed,
    )
    print(f"sltd/DiabetesDrift-v0, {rep.dataset.n_episodes} expert days, seed {args.seed}\n")
    print(rep.table())
    print(f"\nwall time {time.perf_counter() - start:.1f} s")
    return rep


if __name__ == "__main__":
    main()
