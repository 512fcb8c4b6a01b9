"""Reproduce the paper's HIV columns (Case I and II) with continuous-state SLTD.

Batch data of 20 patients (``DEFAULT_BATCH``, the low-data regime; Box observations:
log10 viral load, CD4, genotype) from each case's expert; SLTD and its variants, with K
samples and the K=1 ablation, fitted by ``agents.sltd.ContinuousSLTD`` (Normal-Gamma
dynamics mapped onto the 100-cell grid) on the paper's (c, tau) grid; the chosen points
evaluated by Monte-Carlo in the env (1000 episodes). See ``agents.experiments.hiv`` for the
protocol and ``examples/hiv_case2_diagnostics.py`` for the per-subtype diagnostics of Case II.

Ranking the grid points ("best parameters"). The paper picks the parameters with the
highest value under the true dynamics and, on real HIV records, estimates it with a
maximum-likelihood model. With a simulator we rank on the simulator itself: by default
(``--screen mc``) every grid point is screened with 200 Monte-Carlo episodes on common
random numbers (``agents.evaluate_many``), on a seed apart from the reported evaluation's.
``--screen mle`` ranks by exact value under a tabular MLE model fitted from 3000 separate
rollouts, the paper's real-data protocol; that model is Markov over cells, and in Case II
the hidden subtype makes it badly biased (it values the target at -2.8 against 5.7 by
Monte-Carlo), which is why it is not the default. Both are reported below.

Run:
    python examples/hiv_sltd.py                     # full protocol, both cases (~2-3 min per case on 2 cores)
    python examples/hiv_sltd.py --screen mle        # the MLE-model ranking
    python examples/hiv_sltd.py --cases I --grid small --samples 5 --bootstraps 1 \\
        --model-episodes 100 --eval-episodes 20 --variants full --episodes 10

Measured with ``python examples/hiv_sltd.py`` (K=50, 3 bootstraps, 20 patients, 1000
Monte-Carlo episodes, seed 0; value ± 2 s.e.; "MLE value" is the value under the MLE model;
our reward scale differs from the paper's, compare orderings), before the tables took
the one layout of ``agents.experiments.report.format_table`` (whose score column is the
ranking's: "screen" for ``--screen mc``, "MLE" for ``--screen mle``). Case I (160 s)::

    method                 value ± 2 s.e.   defer  MLE value   paper             defer   params
    SLTD                   3.343 ± 0.191    0.597   3.655     14.792 ± 0.267    0.342   c=0.5, tau=0.2
    SLTD (K=1)             2.712 ± 0.210    0.038   3.125      9.311 ± 0.162    0.517   c=0.1, tau=0.8
    SLTD-stationary        4.491 ± 0.194    0.535   4.851     11.020 ± 0.230    0.629   c=0.05, tau=0.4
    SLTD-stationary (K=1)  4.164 ± 0.202    0.419   4.324      8.659 ± 0.027    0.571   c=0.01, tau=0.4
    SLTD-one_step          3.302 ± 0.189    0.649   3.384      9.671 ± 0.129    0.531   c=0.05, tau=0.4
    SLTD-one_step (K=1)    2.744 ± 0.208    0.034   3.131      8.640 ± 0.104    0.318   c=0.1, tau=0.8
    target                 2.561 ± 0.211    N/A     3.007      5.837 ± 0.171    N/A
    expert                 0.181 ± 0.203    N/A    -0.286     14.124 ± 0.592    N/A

SLTD beats the target (+0.782, paired 2 s.e. 0.169) and the expert (+3.162 ± 0.164), and
K=1 is clearly worse (+0.631 ± 0.284). Case II (110 s)::

    method                 value ± 2 s.e.   defer  MLE value   paper             defer   params
    SLTD                   6.003 ± 0.795    0.055   6.196      8.754 ± 0.125    0.461   c=10, tau=0
    SLTD (K=1)             5.735 ± 0.831    0.000   5.954      6.492 ± 0.388    0.372   c=0, tau=1
    SLTD-stationary        6.783 ± 0.712    0.142   7.090      4.291 ± 0.218    0.317   c=5, tau=0
    SLTD-stationary (K=1)  5.735 ± 0.831    0.000   5.954      3.662 ± 0.059    0.263   c=0, tau=1
    SLTD-one_step          5.938 ± 0.787    0.068   6.226      4.588 ± 0.178    0.337   c=0.5, tau=0.2
    SLTD-one_step (K=1)    5.735 ± 0.831    0.000   5.954      3.959 ± 0.130    0.387   c=0, tau=1
    target                 5.735 ± 0.831    N/A    -2.818      3.292 ± 0.274    N/A
    expert                 5.120 ± 0.169    N/A     5.389      5.629 ± 0.159    N/A

SLTD beats the target (+0.268, paired 2 s.e. 0.077: the same patients, SLTD deferring
5.5% of visits) and the expert (+0.883 ± 0.818 paired, ± 0.812 unpaired), and every K=1
ablation's best point is "never defer" (the target), below its K=200 version. The
margins over the target are small: with patients' returns spread from -8 (subtype C on
the target) to +16 (subtype B), the unpaired intervals overlap.

With ``--screen mle`` (the same fits; measured before the one MLE model of
``agents.experiments.ranking.mle_model``, whose never-seen (cell, action) pairs are
self-loops rather than the pooled counts of the cell), Case I (136 s)::

    method                 value ± 2 s.e.   defer  MLE value   paper             defer
    SLTD                   3.343 ± 0.191    0.597   3.265      14.792 ± 0.267    0.342
    SLTD (K=1)             2.878 ± 0.203    0.050   3.197       9.311 ± 0.162    0.517
    SLTD-stationary        4.185 ± 0.203    0.227   4.652      11.020 ± 0.230    0.629
    SLTD-stationary (K=1)  4.098 ± 0.200    0.153   4.700       8.659 ± 0.027    0.571
    SLTD-one_step          2.898 ± 0.210    0.049   3.316       9.671 ± 0.129    0.531
    SLTD-one_step (K=1)    2.744 ± 0.208    0.034   3.195       8.640 ± 0.104    0.318
    target                 2.561 ± 0.211    N/A     3.007       5.837 ± 0.171    N/A
    expert                 0.181 ± 0.203    N/A    -0.286      14.124 ± 0.592    N/A

SLTD beats the target (+0.78 ± 0.29) and the expert (+3.16 ± 0.28), and K=1 is
clearly worse (+0.47 ± 0.28; seeds 1 and 2: +0.59 ± 0.28, +0.20 ± 0.29). Case II (240 s)::

    method                 value ± 2 s.e.   defer  MLE value   paper             defer
    SLTD                   5.413 ± 0.229    0.831   6.367       8.754 ± 0.125    0.461
    SLTD (K=1)             2.067 ± 0.512    0.560   1.623       6.492 ± 0.388    0.372
    SLTD-stationary        6.580 ± 0.459    0.568   6.876       4.291 ± 0.218    0.317
    SLTD-stationary (K=1)  5.141 ± 0.558    0.458   5.501       3.662 ± 0.059    0.263
    SLTD-one_step          5.512 ± 0.248    0.802   6.534       4.588 ± 0.178    0.337
    SLTD-one_step (K=1)    1.976 ± 0.512    0.559   1.479       3.959 ± 0.130    0.387
    target                 5.735 ± 0.831    N/A    -2.818       3.292 ± 0.274    N/A
    expert                 5.120 ± 0.169    N/A     5.389       5.629 ± 0.159    N/A

Under the MLE ranking K=1 is clearly worse (+3.35 ± 0.56), and SLTD beats the expert (+0.29 ± 0.29; paired
± 0.20) but not the target (−0.32 ± 0.86): it defers at 83% of visits. The MLE model,
Markov over cells while the subtype is hidden, values the target at −2.8 against 5.7 by
Monte-Carlo (a subtype-C patient suppressed by the expert and a subtype-B patient on the
target share cells), so screening favours heavy deferral; the simple rule "target,
expert in failing cells" reaches 7.77 ± 0.62 (``examples/hiv_case2_diagnostics.py``).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import sltd_envs  # noqa: F401  (registers the envs)
from agents.experiments.hiv import (
    DEFAULT_BATCH,
    DEFAULT_BOOTSTRAPS,
    DEFAULT_SAMPLES,
    ablation_gap,
    paired_difference,
    reproduce_hiv,
)
from agents.experiments.registry import COSTS, THRESHOLDS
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
    parser.add_argument(
        "--screen", choices=["mle", "mc"], default="mc", help="rank grid points by Monte-Carlo or on the MLE model"
    )
    parser.add_argument("--screen-episodes", type=int, default=200, help="episodes per grid point with --screen mc")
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
            screen=args.screen,
            n_screen=args.screen_episodes,
            seed=args.seed,
        )
        print(rep.table())
        res = rep.results
        sltd, tar, exp = res["SLTD"].mc, res["target"].mc, res["expert"].mc
        for name, other in (("target", tar), ("expert", exp)):
            gap, paired = paired_difference(sltd, other)
            unpaired = float(np.hypot(sltd.value_se2, other.value_se2))
            print(f"SLTD − {name} = {gap:+.3f} ± {unpaired:.3f} (2 s.e.; paired over common patients ± {paired:.3f})")
        print(f"SLTD − SLTD (K=1) = {ablation_gap(rep)[0]:+.3f} ± {ablation_gap(rep)[1]:.3f} (2 s.e.)")
        print(f"wall time {time.perf_counter() - start:.0f} s\n")


if __name__ == "__main__":
    main()
