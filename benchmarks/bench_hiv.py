"""Episodes per second of the batched HIV engine against a one-patient solve_ivp loop, in one run.

Both simulate Case I patients (4 strains, 28 visits of 180 days) under uniformly random
regimens. The batched side is the envs' ``vector_entry_point``
(``gym.make_vec(..., vectorization_mode="vector_entry_point")``: adaptive Rosenbrock
2(3) with an analytic Jacobian), run with each engine of
:func:`sltd_envs.hiv.integrate.advance`: the compiled per-patient loop (numba, the
default when installed; compiled once before timing) and the batched numpy arrays. The
reference integrates each patient's visits with ``scipy.integrate.solve_ivp`` (LSODA,
log space, rtol 1e-6) one patient at a time.

Run:
    python benchmarks/bench_hiv.py --episodes 1000 --reference-episodes 3
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np

import sltd_envs  # noqa: F401  (registers the envs)
from sltd_envs.hiv import integrate
from sltd_envs.hiv.cases import CASES, HORIZON, VISIT_DAYS
from sltd_envs.hiv.drugs import N_REGIMENS, efficacy_table
from sltd_envs.hiv.resistance import ResistanceModel


def batched(n_episodes: int, seed: int, engine: str) -> float:
    """Seconds for ``n_episodes`` whole episodes through the native vector env."""
    integrate.ENGINE = engine  # the default engine of every advance() call
    rng = np.random.default_rng(seed)
    envs = gym.make_vec("sltd/HIV-CaseI-v0", num_envs=n_episodes, vectorization_mode="vector_entry_point")
    t0 = time.perf_counter()
    envs.reset(seed=seed + 1_000_000)  # env seeds apart from the action stream
    for _ in range(HORIZON):
        envs.step(rng.integers(0, N_REGIMENS, n_episodes))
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
    ref_eps = args.reference_episodes / t_ref
    print(f"one-patient solve_ivp loop   : {ref_eps:8.3f} episodes/s ({args.reference_episodes} episodes)")
    engines = [e for e in integrate.ENGINES if e != "numba" or integrate._numba_engine.HAVE_NUMBA]
    for engine in engines:
        if engine == "numba":
            batched(2, seed=2, engine=engine)  # compile (or load the on-disk cache) before timing
        t_batch = batched(args.episodes, seed=1, engine=engine)
        eps = args.episodes / t_batch
        print(
            f"vector env, {engine:<5} engine : {eps:8.3f} episodes/s ({args.episodes} episodes, {t_batch:.1f} s)"
            f"  speed-up {eps / ref_eps:7.1f}x"
        )


if __name__ == "__main__":
    main()
