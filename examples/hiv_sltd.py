"""Reproduce the paper's HIV columns (Case I and II) with continuous-state SLTD.

Batch data of 100 patients (``DEFAULT_BATCH``, declared in the CHANGELOG; Box observations:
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
Monte-Carlo episodes, seed 0; value ± 2 s.e., deferral frequency and the chosen point,
before the tables took the one layout of ``agents.experiments.report.format_table``, which
also prints the ranking's score and the paper's numbers; our reward scale differs from the
paper's, compare orderings). Case I took 160 s, Case II 110 s::

    method                 Case I                                 Case II
    SLTD                   3.343 ± 0.191  0.597  c=0.5, tau=0.2    6.003 ± 0.795  0.055  c=10, tau=0
    SLTD (K=1)             2.712 ± 0.210  0.038  c=0.1, tau=0.8    5.735 ± 0.831  0.000  c=0, tau=1
    SLTD-stationary        4.491 ± 0.194  0.535  c=0.05, tau=0.4   6.783 ± 0.712  0.142  c=5, tau=0
    SLTD-stationary (K=1)  4.164 ± 0.202  0.419  c=0.01, tau=0.4   5.735 ± 0.831  0.000  c=0, tau=1
    SLTD-one_step          3.302 ± 0.189  0.649  c=0.05, tau=0.4   5.938 ± 0.787  0.068  c=0.5, tau=0.2
    SLTD-one_step (K=1)    2.744 ± 0.208  0.034  c=0.1, tau=0.8    5.735 ± 0.831  0.000  c=0, tau=1
    target                 2.561 ± 0.211    N/A                    5.735 ± 0.831    N/A
    expert                 0.181 ± 0.203    N/A                    5.120 ± 0.169    N/A

Case I: SLTD beats the target (+0.782, paired 2 s.e. 0.169) and the expert (+3.162 ±
0.164), and K=1 is clearly worse (+0.631 ± 0.284). Case II: SLTD beats the target (+0.268,
paired 2 s.e. 0.077: the same patients, SLTD deferring 5.5% of visits) and the expert
(+0.883 ± 0.818 paired, ± 0.812 unpaired), and every K=1 ablation's best point is "never
defer" (the target), below its K=200 version. The margins over the target are small: with
patients' returns spread from -8 (subtype C on the target) to +16 (subtype B), the unpaired
intervals overlap. Under the MLE model the target's value is 2.999 in Case I and -2.839 in
Case II.

With ``--screen mle`` (the same fits; value ± 2 s.e., deferral frequency and the value
under the one MLE model, ``agents.experiments.ranking.mle_model``). Case I took 147 s,
Case II 96 s::

    method                 Case I                        Case II
    SLTD                   3.343 ± 0.191  0.597   3.263    5.413 ± 0.229  0.831   6.359
    SLTD (K=1)             2.878 ± 0.203  0.050   3.189    2.067 ± 0.512  0.560   1.598
    SLTD-stationary        4.185 ± 0.203  0.227   4.641    6.580 ± 0.459  0.568   6.857
    SLTD-stationary (K=1)  4.098 ± 0.200  0.153   4.690    5.141 ± 0.558  0.458   5.472
    SLTD-one_step          2.898 ± 0.210  0.049   3.307    5.512 ± 0.248  0.802   6.526
    SLTD-one_step (K=1)    2.744 ± 0.208  0.034   3.187    1.976 ± 0.512  0.559   1.453
    target                 2.561 ± 0.211    N/A   2.999    5.735 ± 0.831    N/A  -2.839
    expert                 0.181 ± 0.203    N/A  -0.286    5.120 ± 0.169    N/A   5.378

The one MLE model (never-seen (t, cell, action) fall back to the cell-action counts pooled
over visits, then to a self-loop) moves the MLE values by at most 0.03 against the former
fallback (pooled counts of the cell); every method picks the same grid point.
Case I: SLTD beats the target (+0.78 ± 0.29) and the expert (+3.16 ± 0.28), and K=1 is
clearly worse (+0.47 ± 0.28; seeds 1 and 2: +0.59 ± 0.28, +0.20 ± 0.29). Case II: K=1 is
clearly worse (+3.35 ± 0.56), and SLTD beats the expert (+0.29 ± 0.29; paired ± 0.20) but
not the target (−0.32 ± 0.86): it defers at 83% of visits. The MLE model, Markov over
cells while the subtype is hidden, values the target at −2.8 against 5.7 by Monte-Carlo (a
subtype-C patient suppressed by the expert and a subtype-B patient on the target share
cells), so screening favours heavy deferral; the simple rule "target, expert in failing
cells" reaches 7.77 ± 0.62 (``examples/hiv_case2_diagnostics.py``).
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


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """The flags, named as the keywords of ``reproduce_hiv`` (but ``--cases`` and ``--grid``)."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--cases", nargs="+", default=["I", "II"], choices=["I", "II"])
    p.add_argument("--episodes", dest="n_episodes", type=int, default=DEFAULT_BATCH, help="batch-data patients")
    p.add_argument("--samples", dest="n_samples", type=int, default=DEFAULT_SAMPLES, help="K posterior samples")
    p.add_argument("--bootstraps", dest="n_bootstraps", type=int, default=DEFAULT_BOOTSTRAPS)
    p.add_argument("--model-episodes", dest="n_model", type=int, default=3000, help="rollouts of the MLE model")
    p.add_argument("--eval-episodes", dest="n_eval", type=int, default=1000)
    p.add_argument("--grid", choices=["paper", "small"], default="paper")
    p.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    p.add_argument("--screen", choices=["mle", "mc"], default="mc", help="rank grid points by Monte-Carlo or MLE model")
    p.add_argument("--screen-episodes", dest="n_screen", type=int, default=200, help="episodes per point, --screen mc")
    p.add_argument("--seed", type=int, default=0)
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> None:
    """Run each case and print its table and the claims' differences."""
    kwargs = vars(parse_args(argv))
    cases = kwargs.pop("cases")
    costs, thresholds = (COSTS, THRESHOLDS) if kwargs.pop("grid") == "paper" else SMALL_GRID
    for case in cases:
        start = time.perf_counter()
        rep = reproduce_hiv(case, **kwargs, costs=costs, thresholds=thresholds)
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
