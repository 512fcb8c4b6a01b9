"""Your own problem: a Gymnasium env you did not write, its logged records, and no simulator at decision time.

The whole real-data workflow on FrozenLake (slippery) and rainy Taxi:

1. An expert (value iteration on the env's model, ε-soft) and a corrupted copy as the
   target, given as plain (S, A) tables: no sltd policy class needed.
2. Batch data logged by the expert, turned into *records* (one row per step, as a
   hospital extract would be) and back into an :class:`agents.EpisodeDataset` with
   ``from_records``: from here on only the records are used.
3. ``fit_grid`` over a declared grid of SLTD settings (variant, prior, c, tau).
4. ``agents.select``: every grid point scored by off-policy evaluation on the records,
   ranked by the lower end of its 95% interval (the point estimate invites a winner's
   curse), the chosen rule printed with its interval.
5. Only because these envs have an exact model (``sltd_envs.core.tabular_model``): the
   chosen rule's true value beside never-defer and always-defer, a check a real-data user
   cannot run, and the reason to trust the interval.

Run:  python examples/own_env.py            (about a minute on 2 cores)
      python examples/own_env.py --episodes 200 --samples 3   (seconds)
"""

from __future__ import annotations

import argparse

import gymnasium as gym
import numpy as np

from agents import SLTD, EpisodeDataset, collect, exact_value, select
from agents.selection import format_selection
from sltd_envs.core import tabular_model
from sltd_envs.core.policies import epsilon_soft

#: The problems: (env id, gym.make keywords, horizon T, corrupted states, variants of the grid).
#: Taxi's full (per-step) posterior is dense in S^2·A·T: the stationary variant pools steps.
PROBLEMS = {
    "FrozenLake": ("FrozenLake-v1", {"is_slippery": True}, 100, 6, ("full", "stationary")),
    "Taxi": ("Taxi-v3", {"is_rainy": True, "max_episode_steps": 50}, 50, 60, ("stationary",)),
}
EPSILON = 0.2  #: the clinicians' variability: both policies are ε-soft
GAMMA = 0.99  #: the discount of the value iteration that makes the expert


def make_policies(P: np.ndarray, R: np.ndarray, n_states: int, n_corrupt: int) -> tuple[np.ndarray, np.ndarray]:
    """(S, A) target and expert tables: ε-soft value iteration, and a copy wrong in ``n_corrupt`` states."""
    P1, R1 = np.asarray(P[0]), np.asarray(R[0])
    V = np.zeros(P1.shape[0])
    for _ in range(2000):
        V = (R1 + GAMMA * P1 @ V).max(axis=1)
    greedy = (R1 + GAMMA * P1 @ V).argmax(axis=1)[:n_states]
    A = P1.shape[1]
    wrong = greedy.copy()
    cells = np.random.default_rng(1).choice(n_states, n_corrupt, replace=False)
    wrong[cells] = (wrong[cells] + 1) % A
    return epsilon_soft(wrong, EPSILON, A), epsilon_soft(greedy, EPSILON, A)


def run(name: str, n_episodes: int, n_samples: int, n_bootstraps: int, n_boot: int) -> dict:
    env_id, kwargs, T, n_corrupt, variants = PROBLEMS[name]
    if env_id.startswith("Taxi") and "Taxi-v4" in gym.envs.registry:  # gymnasium >= 1.4 names it v4
        env_id = "Taxi-v4"
    env = gym.make(env_id, **kwargs)
    P, R, p0 = tabular_model(env, T)  # only for the final check and to build the expert
    S = env.observation_space.n
    target, expert = make_policies(P, R, S, n_corrupt)

    # The logged records: one row per step, any order; from_records rebuilds the episodes.
    records = collect(env, expert, n_episodes=n_episodes, seed=0).to_records()
    data = EpisodeDataset.from_records(records, observation_space=env.observation_space, horizon=T)

    grid = {}
    for variant in variants:
        for prior in (1.0, 0.01):
            agent = SLTD(n_samples=n_samples, n_bootstraps=n_bootstraps, variant=variant, prior=prior, seed=0)
            fitted = agent.fit_grid(data, target, expert, cost=[0.0, 0.01, 0.1], threshold=[0.01, 0.2, 0.5])
            grid |= {(variant, prior, c, tau): g for (c, tau), g in fitted.items()}
    sel = select(grid, data, target, expert, by="wdr", n_boot=n_boot, seed=0)
    print(f"== {name} ({env_id}, T = {T}): {data.n_episodes} logged episodes, {len(grid)} grid points")
    print(format_selection(sel, top=5))
    truth = {
        "chosen": exact_value(P, R, target, expert, sel.policy, p0),
        "never defer": exact_value(P, R, target, expert, np.zeros((T, S)), p0),
        "always defer": exact_value(P, R, target, expert, np.ones((T, S)), p0),
    }
    key = dict(zip(("variant", "prior", "c", "tau"), sel.best_key, strict=True))
    print(f"chosen {key}: OPE {sel.best.value:.3f} [{sel.best.low:.3f}, {sel.best.high:.3f}]")
    for label, res in truth.items():
        print(f"  exact (true model) {label:<13} {res.value_mean:8.3f}   defer {res.defer_frequency:.3f}")
    return {label: res.value_mean for label, res in truth.items()}


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", type=int, default=3000, help="logged episodes per problem")
    p.add_argument("--samples", type=int, default=50, help="SLTD's K posterior samples")
    p.add_argument("--bootstraps", type=int, default=2, help="SLTD's bootstraps")
    p.add_argument("--resamples", type=int, default=500, help="OPE bootstrap resamples")
    p.add_argument("--problems", nargs="+", default=list(PROBLEMS), choices=list(PROBLEMS))
    args = p.parse_args(argv)
    return {name: run(name, args.episodes, args.samples, args.bootstraps, args.resamples) for name in args.problems}


if __name__ == "__main__":
    main()
