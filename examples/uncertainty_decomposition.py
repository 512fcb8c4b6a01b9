"""The uncertainty decomposition at SLTD's first deferral, and how it moves with the data (Table "interpret_decomp").

SLTD is fitted on expert batch data from sltd/Synthetic-v0 at the paper's best point
(c = 0.01, tau = 0.2); its composed policy is rolled out to the first deferral (t, s). The
return from there is decomposed, for several batch sizes at that same (t, s), into

    total = aleatoric (mean over sampled MDPs of the exact conditional variance)
          + epistemic (variance over sampled MDPs of the exact conditional mean),

with the standard error over the K sampled MDPs beside each number. The epistemic share
should grow as the data shrink. See ``agents.experiments.decomposition`` for the protocol.

Run:
    python examples/uncertainty_decomposition.py            # the declared study (about a minute)
    python examples/uncertainty_decomposition.py --sizes 20 200 --models 20 --samples 10 --bootstraps 1
"""

from __future__ import annotations

import argparse

from agents.experiments.decomposition import BATCH_SIZES, N_MODELS, DataSizeStudy, data_size_study


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """The flags, named after the keywords of ``data_size_study``."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sizes", dest="batch_sizes", type=int, nargs="+", default=list(BATCH_SIZES))
    p.add_argument("--models", dest="n_models", type=int, default=N_MODELS, help="K sampled MDPs per decomposition")
    p.add_argument("--samples", dest="n_samples", type=int, default=200, help="SLTD's K for the fit")
    p.add_argument("--bootstraps", dest="n_bootstraps", type=int, default=5, help="SLTD's B for the fit")
    p.add_argument(
        "--bagged",
        dest="decomposition_bootstraps",
        type=int,
        default=1,
        help="bootstrap resamples the decomposition pools (1: the batch's own posterior)",
    )
    p.add_argument("--rule", choices=("largest", "own"), default="largest", help="the rule followed after t")
    p.add_argument(
        "--condition",
        choices=("mdp", "step"),
        default="mdp",
        help="the epistemic part conditions on the whole sampled MDP, or (the paper's) the deferral step's model",
    )
    p.add_argument("--seed", type=int, default=0)
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> DataSizeStudy:
    args = parse_args(argv)
    study = data_size_study(**{**vars(args), "batch_sizes": tuple(args.batch_sizes)})
    print(study.table())
    return study


if __name__ == "__main__":
    main()
