"""SLTD fit speed and memory, against the plain loop reference, in one run.

Problems (random batch data of the given size, the posterior's shape is what matters):

* diabetes-sized: T = 96, S = 13, A = 25, K = 200, 5 bootstraps, 10 episodes;
* large: T = 30, S = 100, A = 25, K = 200, 5 bootstraps, 50 episodes.

The reference is :func:`agents.sltd.plan_loop` (Algorithm 1 as written) fed with numpy
draws; it is timed on a few samples and reported per sample. Peak memory is numpy's
allocations during the fit (tracemalloc).

The ``--grid`` section times a whole (c, tau) grid fit (the paper's 11 x 6 points, one set
of draws) on the HIV grid protocol (``sltd/HIV-CaseI-v0`` with ``observation="grid"``,
100 expert patients, T = 28, S = 100, A = 25), with and without contracting duplicate
value columns once (:data:`agents.sltd.posterior.DEDUP_COLUMNS`), checks that the two
fits are bitwise equal, and prints the ratio, the share of duplicate columns and a
profile of where the time goes.

Run:
    python benchmarks/bench_sltd.py            # everything
    python benchmarks/bench_sltd.py --quick    # skip the large problem
    python benchmarks/bench_sltd.py --grid     # only the HIV grid fit, K = 200, B = 5
    python benchmarks/bench_sltd.py --grid --samples 50   # the same with K = 50
"""

from __future__ import annotations

import argparse
import time
import tracemalloc

import numpy as np
from gymnasium import spaces

from agents import SLTD, EpisodeDataset
from agents.sltd import NumpySampler, TabularPosterior, _kernels, plan_loop


def random_dataset(T: int, S: int, A: int, n_episodes: int, seed: int = 0) -> EpisodeDataset:
    rng = np.random.default_rng(seed)
    n = T * n_episodes
    obs = rng.integers(0, S, size=(n_episodes, T + 1))
    return EpisodeDataset(
        observations=obs.ravel(),
        actions=rng.integers(0, A, size=n),
        rewards=rng.normal(size=n),
        timesteps=np.tile(np.arange(T), n_episodes),
        terminations=np.zeros(n, bool),
        truncations=np.tile(np.arange(T) == T - 1, n_episodes),
        episode_lengths=np.full(n_episodes, T),
        observation_space=spaces.Discrete(S),
        action_space=spaces.Discrete(A),
        horizon=T,
    )


def policies(T: int, S: int, A: int, seed: int = 1) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.dirichlet(np.ones(A), size=(T, S)), rng.dirichlet(np.ones(A), size=(T, S))


def timed_fit(agent: SLTD, data, tar, exp, repeats: int = 3) -> tuple[float, float]:
    """Best-of wall time and the peak traced memory (MiB) of a fit."""
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        agent.fit(data, tar, exp)
        best = min(best, time.perf_counter() - t0)
    tracemalloc.start()
    agent.fit(data, tar, exp)
    peak = tracemalloc.get_traced_memory()[1] / 2**20
    tracemalloc.stop()
    return best, peak


def loop_reference_per_sample(data, tar, exp, k: int = 2) -> float:
    """Seconds per posterior sample of the plain reference (numpy draws + Algorithm 1 loops)."""
    t0 = time.perf_counter()
    post = TabularPosterior.from_dataset(data)
    sp = NumpySampler(post, k, np.random.SeedSequence(0))
    P = [[sp.transitions(t) for t in range(data.horizon)]]
    R = [[sp.rewards(t) for t in range(data.horizon)]]
    plan_loop(P, R, tar, exp, 0.1, 0.4)
    return (time.perf_counter() - t0) / k


def bench(name: str, T: int, S: int, A: int, n_episodes: int, loop_samples: int) -> None:
    data = random_dataset(T, S, A, n_episodes)
    tar, exp = policies(T, S, A)
    K, B = 200, 5
    n_variates = T * S * A * S * K * B
    print(f"\n== {name}: T={T}, S={S}, A={A}, K={K}, bootstraps={B} ({n_variates / 1e6:.0f} M gamma variates)")
    one_step_mib = K * B * S * A * S * 8 / 2**20
    rows = []
    for sampler in (["numba"] if _kernels.HAVE_NUMBA else []) + ["numpy"]:
        agent = SLTD(cost=0.1, threshold=0.4, n_samples=K, n_bootstraps=B, sampler=sampler, seed=0)
        if sampler == "numba":
            agent.fit(random_dataset(T, S, A, 1), tar, exp)  # JIT warm-up (cached on disk afterwards)
        seconds, peak = timed_fit(agent, data, tar, exp, repeats=3 if sampler == "numba" else 1)
        rows.append((sampler, seconds, peak))
        print(
            f"  fit [{sampler:5s}]: {seconds:7.2f} s   peak numpy memory {peak:8.1f} MiB   "
            f"({seconds / (K * B) * 1e3:.3f} ms per sample)"
        )
    ref = loop_reference_per_sample(data, tar, exp, k=loop_samples)
    print(f"  loop reference : {ref:7.3f} s per sample (measured on {loop_samples} samples)")
    for sampler, seconds, _ in rows:
        print(f"  speed-up per sample, {sampler} vs loop reference: {ref / (seconds / (K * B)):8.0f}x")
    print(f"  one step's B*K draws of P_t would take {one_step_mib:.1f} MiB; all T steps {one_step_mib * T:.0f} MiB")


def bench_grid(n_samples: int = 200, n_bootstraps: int = 5) -> None:
    """HIV grid protocol: fit_grid on the paper's (c, tau) grid with and without duplicate-column removal."""
    import cProfile
    import pstats

    import gymnasium as gym

    import sltd_envs  # noqa: F401
    from agents import collect
    from agents.experiments.registry import COSTS, THRESHOLDS
    from agents.sltd import posterior

    env = gym.make("sltd/HIV-CaseI-v0", observation="grid")
    u = env.unwrapped
    tar, exp = (getattr(p, "tabular", p) for p in (u.target_policy, u.expert_policy))
    data = collect(env, u.expert_policy, 100, seed=0)
    K, B, G = n_samples, n_bootstraps, len(COSTS) * len(THRESHOLDS)
    print(f"\n== HIV grid fit_grid: T={data.horizon}, S={data.n_states}, A={data.n_actions}, K={K}, B={B}, G={G}")
    agent = SLTD(n_samples=K, n_bootstraps=B, seed=0)
    agent.fit(data.select(np.arange(2)), tar, exp)  # JIT warm-up
    real, seen = posterior.unique_value_rows, []

    def counting(values):
        out = real(values)
        seen.append((values.shape[0], len(out[0])))
        return out

    results, times = {}, {}
    for dedup in (False, True):
        posterior.DEDUP_COLUMNS = dedup
        posterior.unique_value_rows = counting
        prof = cProfile.Profile()
        t0 = time.perf_counter()
        prof.enable()
        results[dedup] = agent.fit_grid(data, tar, exp, COSTS, THRESHOLDS)
        prof.disable()
        times[dedup] = time.perf_counter() - t0
        posterior.unique_value_rows = real
        print(f"  dedup={dedup!s:5}: {times[dedup]:7.1f} s; where the time goes:")
        stats = pstats.Stats(prof).sort_stats("tottime")
        for (_, _, fn), (_, _, tottime, _, _) in sorted(stats.stats.items(), key=lambda kv: -kv[1][2])[:4]:
            print(f"      {tottime:7.1f} s  {fn}")
    posterior.DEDUP_COLUMNS = True
    same = all(
        np.array_equal(results[True][k].probabilities, g.probabilities)
        and np.array_equal(results[True][k].decisions, g.decisions)
        and all(np.array_equal(results[True][k].arrays[n], a) for n, a in g.arrays.items())
        for k, g in results[False].items()
    )
    unique = np.array([u for _, u in seen])
    print(
        f"  distinct value columns per contraction: mean {unique.mean():.1f} of {G} "
        f"(min {unique.min()}, max {unique.max()})"
    )
    print(f"  bitwise equal: {same}; speed-up (without / with): {times[False] / times[True]:.2f}x")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="skip the 100-state problem")
    parser.add_argument("--grid", action="store_true", help="only the HIV grid fit_grid benchmark")
    parser.add_argument("--samples", type=int, default=200, help="K of the --grid benchmark")
    args = parser.parse_args()
    print(f"numba available: {_kernels.HAVE_NUMBA}")
    if args.grid:
        bench_grid(n_samples=args.samples)
        return
    bench("diabetes-sized", T=96, S=13, A=25, n_episodes=10, loop_samples=2)
    if not args.quick:
        bench("100-state", T=30, S=100, A=25, n_episodes=50, loop_samples=1)


if __name__ == "__main__":
    main()
