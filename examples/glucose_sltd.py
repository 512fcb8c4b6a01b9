"""Reproduce the paper's Diabetes column: SLTD, its variants, K=1 ablations, baselines.

Collects 10 drifting-patient days with the shipped expert of sltd/DiabetesDrift-v0 (the
paper's batch size; ``--episodes`` for more), sweeps c and tau over the paper's grids
for every SLTD variant (K = 200 and K = 1, 5 bootstraps) and the baselines, ranks the
grid points by a 100-episode Monte-Carlo screen through the native vector env (the protocol
and budgets of ``sltd reproduce --env diabetes``), evaluates the best with 1000 fresh
episodes, and prints value ± 2 s.e. and the deferral frequency
beside the paper's Table "value_results" (see agents.experiments.diabetes). The reward is
``normalized_risk`` (a day scores 2·(26.5 − mean risk), the paper's scale); ``--reward
risk_diff`` gives 0.1.0's table.

Run:
    python examples/glucose_sltd.py                           # the full protocol
    python examples/glucose_sltd.py --samples 20 --screen 50  # a quick look
"""

from __future__ import annotations

import argparse
import time

import sltd_envs  # noqa: F401
from agents.experiments.diabetes import REWARD, reproduce_diabetes
from agents.experiments.registry import COSTS, THRESHOLDS
from agents.sltd import VARIANTS
from sltd_envs.glucose.task import REWARDS

SMALL_GRID = ((0.0, 0.01, 0.1, 1.0), (0.0, 0.4, 0.8))


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """The flags, named as the keywords of ``reproduce_diabetes`` (but ``--grid``)."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", dest="n_episodes", type=int, default=10, help="batch days from the expert (paper: 10)")
    p.add_argument("--samples", dest="n_samples", type=int, default=200, help="K posterior samples per bootstrap")
    p.add_argument("--bootstraps", dest="n_bootstraps", type=int, default=5, help="bootstrap resamples")
    p.add_argument("--screen", dest="n_screen", type=int, default=100, help="episodes per grid point when screening")
    p.add_argument("--finalists", dest="n_finalists", type=int, default=1, help="grid points per method re-evaluated")
    p.add_argument("--eval-episodes", dest="n_eval", type=int, default=1000, help="episodes of the reported evaluation")
    p.add_argument("--grid", choices=("paper", "small"), default="paper", help="(c, tau): paper 11 x 6, small 4 x 3")
    p.add_argument("--no-baselines", dest="baselines", action="store_false")
    p.add_argument("--no-ablations", dest="ablations", action="store_false", help="skip the K=1 ablations")
    p.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--reward",
        choices=REWARDS,
        default=REWARD,
        help="env reward (default normalized_risk, the paper's scale; risk_diff: 0.1.0's table)",
    )
    return p.parse_args(argv)


def main(argv: list[str] | None = None):
    kwargs = vars(parse_args(argv))
    costs, thresholds = (COSTS, THRESHOLDS) if kwargs.pop("grid") == "paper" else SMALL_GRID
    start = time.perf_counter()
    rep = reproduce_diabetes(**kwargs, costs=costs, thresholds=thresholds)
    print(f"sltd/DiabetesDrift-v0 ({kwargs['reward']}), {rep.dataset.n_episodes} expert days, seed {kwargs['seed']}\n")
    print(rep.table())
    print(f"\nwall time {time.perf_counter() - start:.1f} s")
    return rep


if __name__ == "__main__":
    main()
