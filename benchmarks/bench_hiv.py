"""Episodes per second of the batched HIV engine against a one-patient solve_ivp loop, in one run.

Both simulate Case I patients (4 strains, 28 visits of 180 days) under uniformly random
regimens; the reference integrates each patient's visits with ``scipy.integrate.solve_ivp``
(LSODA, log space, rtol 1e-6) one patient at a time.

Run:
    python benchmarks/bench_hiv.py --episodes 1000 --reference-episodes 3
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from sltd_envs.hiv.cases import CASES, HORIZON, VISIT_DAYS
from sltd_envs.hiv.cohort import Cohort
from sltd_envs.hiv.drugs import N_REGIMENS, efficacy_table
from sltd_envs.hiv.resistance import ResistanceModel


def batched(n_episodes: int, seed: int) -> float:
    rng = np.random.default_rng(seed)
    cohort = Cohort(CASES["I"], n_episodes)
    cohort.reset_patients(np.arange(n_episodes), [np.random.default_rng(seed + 1 + i) for i in range(n_episodes)])
    idx = np.arange(n_episodes)
    t0 = time.perf_counter()
    for _ in range(HORIZON):
        cohort.step(idx, rng.integers(0, N_REGIMENS, n_episodes))
    return time.perf_counter() - t0


def one_patient_loop(n_episodes: int, seed: int) -> float:
    rng = np.random.default_rng(seed)
    case = CASES["I"]
    model = ResistanceModel(base=case.base, mutation_rates=case.mutation_rates, fitness_costs=case.fitness_costs)
    e1, e2 = efficacy_table()
    t0 = time.perf_counter()
    for _ in range(n_episodes):
        x = model.initial_state(np.array([163573.0, 5.0, 11945.0, 46.0, 63919.0, 24.0]))
        for a in rng.integers(0, N_REGIMENS, HORIZON):
            x = model.simulate(x, e1[a], e2[a], VISIT_DAYS, rtol=1e-6, atol=1e-8)
    return time.perf_counter() - t0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--reference-episodes", type=int, default=3)
    args = parser.parse_args()
    t_ref = one_patient_loop(args.reference_episodes, seed=0)
    t_batch = batched(args.episodes, seed=1)
    ref_eps = args.reference_episodes / t_ref
    batch_eps = args.episodes / t_batch
    print(f"one-patient solve_ivp loop : {ref_eps:8.3f} episodes/s ({args.reference_episodes} episodes)")
    print(f"batched ROS2 cohort        : {batch_eps:8.3f} episodes/s ({args.episodes} episodes, {t_batch:.1f} s)")
    print(f"speed-up                   : {batch_eps / ref_eps:8.1f}x")


if __name__ == "__main__":
    main()
