"""Throughput of the batched diabetes simulator against stock simglucose, in one run.

Stock simglucose (``T1DPatient`` with its pandas-Series parameters, dopri5, one minute per
``step``) simulates one patient-day; our native vector env then simulates ``--patients``
drifting patient-days at once under a fixed action, through ``gym.make_vec``. Both are
reported in patient-minutes per second, and the ratio per patient-day is printed.

Needs ``pip install --no-deps simglucose==0.2.11`` and pandas (for stock simglucose).

Run:
    python benchmarks/bench_glucose.py --patients 1000
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np

import sltd_envs  # noqa: F401
from sltd_envs.glucose import params
from sltd_envs.glucose.reference import simulate_reference
from sltd_envs.glucose.simulator import EPISODE_MINUTES

ACTION = 7  #: bolus 0.02 U/min + basal 0.01 U/min: keeps most patients within bounds all day


def stock_day(minutes: int) -> float:
    """Seconds stock simglucose takes for ``minutes`` minutes of one patient."""
    import pandas as pd

    table = pd.read_csv(params.simglucose_dir() / "params" / "vpatient_params.csv")
    row = table.loc[table.Name == "adolescent#001"].squeeze()
    meals = np.zeros(minutes)
    meals[min(420, minutes // 3)] = 45.0
    insulin = np.full(minutes, 0.0139)
    t0 = time.perf_counter()
    simulate_reference("adolescent#001", meals, insulin, params=row)
    return time.perf_counter() - t0


def vector_days(n: int, seed: int) -> tuple[float, int]:
    """Seconds for ``n`` drifting patient-days in the native vector env, and patient-minutes done."""
    envs = gym.make_vec("sltd/DiabetesDrift-v0", num_envs=n, vectorization_mode="vector_entry_point")
    envs.reset(seed=seed)
    actions = np.full(n, ACTION)
    steps = 0
    t0 = time.perf_counter()
    for _ in range(envs.unwrapped.horizon):
        _, _, term, trunc, info = envs.step(actions)
        steps += int(np.sum(info["t"] > 0))  # sub-envs that simulated 15 minutes this call
    return time.perf_counter() - t0, steps * 15


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--patients", type=int, default=1000, help="drifting patient-days for the vector env")
    parser.add_argument("--stock-minutes", type=int, default=EPISODE_MINUTES, help="minutes of stock simglucose")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    t_stock = stock_day(args.stock_minutes)
    stock_rate = args.stock_minutes / t_stock
    t_vec, minutes = vector_days(args.patients, args.seed)
    vec_rate = minutes / t_vec
    per_day = t_stock * EPISODE_MINUTES / args.stock_minutes
    print(f"stock simglucose : {stock_rate:12,.0f} patient-min/s ({per_day:.2f} s per patient-day)")
    print(f"sltd vector env  : {vec_rate:12,.0f} patient-min/s ({args.patients} drifting days in {t_vec:.2f} s)")
    print(f"speed-up per patient-day: {vec_rate / stock_rate:,.0f}x")


if __name__ == "__main__":
    main()
