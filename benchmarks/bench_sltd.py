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

The ``--scale`` section fits a whole (c, tau) grid (the paper's 11 x 6 points) with
``support="observed"`` (:mod:`agents.sltd.sparse`) on two problems, each in a fresh
process, and prints its time, its peak resident memory (``ru_maxrss``, the whole
process: Python, numba and the data included), the total support size, the gamma
variates drawn, and the dense form's figure ``T·S²·A·K·B`` (the physical limit of an
exact dense sampler):

* ``taxi``: rainy Taxi (Gymnasium's ``TaxiEnv(is_rainy=True)``, S = 500, A = 6) cut at
  T = 50, 5000 episodes of an expert that is 90% value-iteration-greedy; the target is
  the greedy policy with a random action in 30% of the states. K = 200, B = 5, prior 1.
* ``icu``: S = 716, A = 25, T = 20, K = 200, B = 5, prior = 0.01, data shaped like an
  ICU record set (:func:`icu_dataset`, generator fixed here): 3000 episodes of 1-20 steps,
  each state's next states spread over 30 neighbours, episodes shorter than 20 steps end
  in one of two absorbing outcomes (discharge +1, death -1), the clinicians' (expert)
  policy puts its mass on 4 actions per state, and the target is deterministic, as in
  studies of learned treatment policies; so most of the 25 actions of a state are used
  by neither policy and their rows are skipped.

With numba, each bootstrap's share of a planner step is one fused kernel
(:func:`agents.sltd._kernels.sparse_plan_step`, :data:`agents.sltd.sparse.FUSED_STEP`):
draw the support rows, mix them by the two policies, contract with the distinct value
columns and apply the deferral test, bitwise the unfused numpy step. ``--unfused`` runs
the same fits on the two-kernel path (``FUSED_STEP = False``) for comparison. Both fits of a
problem print the same deferral rate (the results are the same bits).

Run:
    python benchmarks/bench_sltd.py            # everything
    python benchmarks/bench_sltd.py --scale    # only the two support="observed" problems
    python benchmarks/bench_sltd.py --scale --unfused   # the same on the unfused sparse step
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


def _episodes_to_dataset(episodes: list, S: int, A: int, T: int, metadata: dict | None = None) -> EpisodeDataset:
    """An EpisodeDataset from ``(obs (L + 1,), actions, rewards, terminated)`` tuples."""
    obs, act, rew, ts, term, trunc, lengths = [], [], [], [], [], [], []
    for o, a, r, done in episodes:
        L = len(a)
        obs.append(o), act.append(a), rew.append(r), ts.append(np.arange(L))
        end = np.zeros(L, bool)
        end[-1] = True
        term.append(end & done), trunc.append(end & (not done)), lengths.append(L)
    cat = np.concatenate
    return EpisodeDataset(
        observations=cat(obs),
        actions=cat(act),
        rewards=cat(rew).astype(float),
        timesteps=cat(ts),
        terminations=cat(term),
        truncations=cat(trunc),
        episode_lengths=np.array(lengths),
        observation_space=spaces.Discrete(S),
        action_space=spaces.Discrete(A),
        horizon=T,
        metadata=metadata or {},
    )


def taxi_problem(n_episodes: int = 5000, T: int = 50, seed: int = 0):
    """Rainy Taxi data, the target and expert tables (T, S, A) (see the module docstring)."""
    from gymnasium.envs.toy_text.taxi import TaxiEnv

    env = TaxiEnv(is_rainy=True)
    S, A = env.observation_space.n, env.action_space.n
    M = max(len(env.P[s][a]) for s in range(S) for a in range(A))
    prob, nxt, rwd, end = np.zeros((S, A, M)), np.zeros((S, A, M), int), np.zeros((S, A, M)), np.zeros((S, A, M), bool)
    for s in range(S):
        for a in range(A):
            for i, (p, s2, r, d) in enumerate(env.P[s][a]):
                prob[s, a, i], nxt[s, a, i], rwd[s, a, i], end[s, a, i] = p, s2, r, d
    V = np.zeros(S)
    for _ in range(500):  # discounted value iteration: the greedy expert
        Q = np.sum(prob * (rwd + 0.99 * np.where(end, 0.0, V[nxt])), axis=-1)
        V = Q.max(axis=1)
    greedy = np.eye(A)[Q.argmax(axis=1)]
    rng = np.random.default_rng(seed)
    expert = 0.9 * greedy + 0.1 / A
    corrupt = rng.random(S) < 0.3
    target = greedy.copy()
    target[corrupt] = np.eye(A)[rng.integers(0, A, size=corrupt.sum())]
    p0 = np.asarray(env.initial_state_distrib, dtype=float)
    episodes = []
    for _ in range(n_episodes):
        s = int(rng.choice(S, p=p0 / p0.sum()))
        o, acts, rews, done = [s], [], [], False
        for _t in range(T):
            a = int(rng.choice(A, p=expert[s]))
            i = int(rng.choice(M, p=prob[s, a]))
            acts.append(a), rews.append(rwd[s, a, i])
            s, done = int(nxt[s, a, i]), bool(end[s, a, i])
            o.append(s)
            if done:
                break
        episodes.append((np.array(o), np.array(acts), np.array(rews), done))
    data = _episodes_to_dataset(episodes, S, A, T)
    return data, np.tile(target, (T, 1, 1)), np.tile(expert, (T, 1, 1))


def icu_dataset(n_episodes: int = 3000, S: int = 716, A: int = 25, T: int = 20, seed: int = 0):
    """ICU-shaped records and policies (see the module docstring); states S - 2, S - 1 are the outcomes."""
    rng = np.random.default_rng(seed)
    n_live = S - 2
    neighbours = np.stack([rng.choice(n_live, size=30, replace=False) for _ in range(n_live)])
    trans = rng.dirichlet(np.full(30, 0.5), size=(n_live, A))  # over each state's 30 neighbours
    risk = rng.beta(2, 5, size=n_live)  # P(death | the stay ends in this state)
    clin = np.zeros((S, A))
    for s in range(n_live):
        clin[s, rng.choice(A, size=4, replace=False)] = rng.dirichlet(np.ones(4))
    clin[n_live:] = 1.0 / A  # the outcome states are never acted in
    target = np.eye(A)[rng.integers(0, A, size=S)]
    episodes = []
    for _ in range(n_episodes):
        L = int(rng.integers(1, T + 1))
        s = int(rng.integers(n_live))
        o, acts, rews = [s], [], []
        for t in range(L):
            a = int(rng.choice(A, p=clin[s]))
            acts.append(a)
            if t == L - 1 and L < T:  # the stay ends: an absorbing outcome
                dead = rng.random() < risk[s]
                s = S - 2 if dead else S - 1
                rews.append(-1.0 if dead else 1.0)
            else:
                s = int(neighbours[s, rng.choice(30, p=trans[s, a])])
                rews.append(0.0)
            o.append(s)
        episodes.append((np.array(o), np.array(acts), np.array(rews), L < T))
    data = _episodes_to_dataset(episodes, S, A, T)
    return data, np.tile(target, (T, 1, 1)), np.tile(clin, (T, 1, 1))


SCALE_PROBLEMS = {"taxi": dict(prior=1.0), "icu": dict(prior=0.01)}


def bench_scale_one(name: str, n_samples: int = 200, n_bootstraps: int = 5, fused: bool = True) -> None:
    """Fit the (c, tau) grid of problem ``name`` with support="observed" in this process and print the figures."""
    import os
    import resource

    from agents.experiments.registry import COSTS, THRESHOLDS
    from agents.sltd import sparse
    from agents.sltd.sparse import Support

    sparse.FUSED_STEP = fused

    data, tar, exp = taxi_problem() if name == "taxi" else icu_dataset()
    T, S, A, K, B = data.horizon, data.n_states, data.n_actions, n_samples, n_bootstraps
    sup = Support.observed(data, bool(data.terminations.any()))
    used = (tar > 0) | (exp > 0)  # (T, S, A): the rows the fit draws
    drawn = int(np.sum(used * sup.lengths()[None, :, None])) * K * B
    agent = SLTD(n_samples=K, n_bootstraps=B, seed=0, support="observed", **SCALE_PROBLEMS[name])
    agent.fit(data.select(np.arange(3)), tar, exp)  # JIT warm-up (cached on disk afterwards)
    t0 = time.perf_counter()
    grid = agent.fit_grid(data, tar, exp, COSTS, THRESHOLDS)
    seconds = time.perf_counter() - t0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # KiB on Linux -> GiB
    dense = T * S * S * A * K * B
    deferral = np.mean([g.decisions.mean() for g in grid.values()])
    print(
        f"== {name} ({'fused' if fused else 'unfused'} step, load average {os.getloadavg()[0]:.1f}): "
        f"T={T}, S={S}, A={A}, K={K}, B={B}, prior={SCALE_PROBLEMS[name]['prior']}, "
        f"{data.n_episodes} episodes, {len(grid)} grid points\n"
        f"   fit_grid {seconds:6.1f} s, peak RSS {peak:5.2f} GiB; support {sup.nnz} entries "
        f"({sup.nnz / S:.1f} per state), gamma variates drawn {drawn:.2e}, dense form {dense:.2e} "
        f"({dense / drawn:.0f}x); mean deferral rate over the grid {deferral:.3f}",
        flush=True,
    )


def bench_scale(n_samples: int = 200, fused: bool = True) -> None:
    """Both --scale problems, each in a fresh process (so that ru_maxrss is its own)."""
    import subprocess
    import sys

    extra = [] if fused else ["--unfused"]
    for name in SCALE_PROBLEMS:
        subprocess.run([sys.executable, __file__, "--scale-one", name, "--samples", str(n_samples), *extra], check=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="skip the 100-state problem")
    parser.add_argument("--grid", action="store_true", help="only the HIV grid fit_grid benchmark")
    parser.add_argument("--samples", type=int, default=200, help="K of the --grid and --scale benchmarks")
    parser.add_argument("--scale", action="store_true", help="only the two support='observed' problems")
    parser.add_argument("--scale-one", choices=sorted(SCALE_PROBLEMS), help=argparse.SUPPRESS)
    parser.add_argument("--unfused", action="store_true", help="--scale on the two-kernel sparse step")
    args = parser.parse_args()
    if args.scale_one:
        bench_scale_one(args.scale_one, n_samples=args.samples, fused=not args.unfused)
        return
    print(f"numba available: {_kernels.HAVE_NUMBA}")
    if args.scale:
        bench_scale(n_samples=args.samples, fused=not args.unfused)
        return
    if args.grid:
        bench_grid(n_samples=args.samples)
        return
    bench("diabetes-sized", T=96, S=13, A=25, n_episodes=10, loop_samples=2)
    if not args.quick:
        bench("100-state", T=30, S=100, A=25, n_episodes=50, loop_samples=1)


if __name__ == "__main__":
    main()
