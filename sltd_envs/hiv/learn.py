"""How the shipped Case I target policy of the HIV envs is learned (build time).

``examples/hiv_policies.py`` runs :func:`q_learning_table` to write
``sltd_envs/hiv/data/case1_target.npz``, which :mod:`sltd_envs.hiv.policies` loads; the
envs never import this module.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from sltd_envs.core.policies import epsilon_soft
from sltd_envs.hiv.cases import CASES, HORIZON, GridDiscretizer
from sltd_envs.hiv.cohort import Cohort
from sltd_envs.hiv.policies import FIRST_LINE_NNRTI, N_ACTIONS, POLICY_EPSILON


def q_learning_table(
    n_patients: int = 256,
    rounds: int = 12,
    seed: int = 0,
    explore: float = 0.3,
    epsilon: float = POLICY_EPSILON,
) -> tuple[np.ndarray, dict[str, Any]]:
    """The Case I target: finite-horizon Q-learning on patients whose virus cannot mutate.

    Each round simulates ``n_patients`` Case I patients (one wild-type strain, no
    mutation) for a whole episode with ε-greedy actions (``explore``) and applies the
    Q-learning update ``Q[t,s,a] ← Q[t,s,a] + α·(r + max Q[t+1,s'] − Q[t,s,a])`` with
    ``α = 1/visits``. Cells never visited at step t take the most common greedy action of
    that step.

    Args:
        n_patients: Patients per round.
        rounds: Rounds (episodes per patient slot).
        seed: Seed of every draw (patients and exploration).
        explore: ε of the behaviour policy.
        epsilon: ε of the returned soft table.

    Returns:
        ``(table, metadata)`` with table of shape (T, 100, 25).
    """
    disc = GridDiscretizer()
    T, S, A = HORIZON, disc.n_states, N_ACTIONS
    Q = np.zeros((T, S, A))
    n_visits = np.zeros((T, S, A))
    root = np.random.SeedSequence(seed)
    act_rng = np.random.default_rng(root.spawn(1)[0])
    idx = np.arange(n_patients)
    for _ in range(rounds):
        cohort = Cohort(CASES["I"], n_patients, mutation=False)
        cohort.reset_patients(idx, [np.random.default_rng(s) for s in root.spawn(n_patients)])
        s = disc.transform(cohort.observe())
        for t in range(T):
            q = np.where(n_visits[t, s] > 0, Q[t, s], -np.inf)
            greedy = np.where(np.isfinite(q).any(axis=1), np.argmax(q, axis=1), act_rng.integers(0, A, n_patients))
            a = np.where(act_rng.random(n_patients) < explore, act_rng.integers(0, A, n_patients), greedy)
            rew = cohort.step(idx, a)
            s2 = disc.transform(cohort.observe())
            if t + 1 < T:
                nxt = np.where(n_visits[t + 1, s2] > 0, Q[t + 1, s2], -np.inf).max(axis=1)
                nxt = np.where(np.isfinite(nxt), nxt, 0.0)
            else:
                nxt = np.zeros(n_patients)
            target = rew + nxt
            # Sample averages per cell: batched form of α = 1/visits.
            total = np.zeros((S, A))
            count = np.zeros((S, A))
            np.add.at(total, (s, a), target)
            np.add.at(count, (s, a), 1.0)
            seen = count > 0
            n_new = n_visits[t] + count
            Q[t][seen] += (total[seen] - count[seen] * Q[t][seen]) / n_new[seen]
            n_visits[t] = n_new
            s = s2
    masked = np.where(n_visits > 0, Q, -np.inf)
    greedy = np.argmax(masked, axis=2)
    visited = np.isfinite(masked).any(axis=2)
    for t in range(T):
        common = np.bincount(greedy[t][visited[t]], minlength=A).argmax() if visited[t].any() else FIRST_LINE_NNRTI
        greedy[t][~visited[t]] = common
    meta = {"n_patients": n_patients, "rounds": rounds, "seed": seed, "explore": explore, "epsilon": epsilon}
    return epsilon_soft(greedy, epsilon, N_ACTIONS), meta
