"""Target and expert policies of the HIV envs, tabular over the 100-cell grid.

Actions index :data:`sltd_envs.hiv.drugs.REGIMENS`; states are
:class:`~sltd_envs.hiv.cases.GridDiscretizer` cells (log10 viral load × CD4). Every
policy is ε-soft (:data:`POLICY_EPSILON`), so an SLTD agent sees every action.

* Case I target: Q-learned on patients whose virus cannot mutate (blind to
  resistance); shipped as ``data/case1_target.npz``, written by ``examples/hiv_policies.py``.
* Case I expert: guideline first line TDF+FTC+EFV; second line 3TC+AZT+LPV/r in cells
  with viral load ≥ 1000 copies/mL (virologic failure). The second line suppresses the
  strain that escapes the first line (AZT hypersusceptibility under M184V and boosted
  LPV, :mod:`sltd_envs.hiv.drugs`), so the expert is better than the target in failing
  cells and worse in suppressed ones (it returns to the failing first line there): with
  1000 episodes, target 2.56 ± 0.21 and expert 0.18 ± 0.20 (see the env docstring).
* Case II target: the first line suited to subtype B, TDF+FTC+DRV/r, at every visit
  (darunavir keeps its activity against B; B polymorphisms weaken lopinavir and atazanavir).
  It suppresses every subtype-B strain but fails in subtype C, where tenofovir selects
  the K65R strain (the viral load rebounds within the first visits).
* Case II expert: the rule-based first line for subtype C, the TDF-sparing
  3TC+AZT+LPV/r, at every visit. It controls subtype C and leaves subtype B viremic.
  Per-subtype values over 1000 episodes (``examples/hiv_case2_diagnostics.py``): target
  15.91 (B) and −8.19 (C), expert 4.68 (B) and 5.83 (C); overall target 6.10 ± 0.83,
  expert 5.07 ± 0.17, and "target, expert in failing cells" 7.77 ± 0.62 beats both
  (see the env docstring).

The rule-based tables are computed at import (cheap and deterministic). Without the
Case I file (a source checkout before running the script), the Case I target falls back
to its greedy first line, TDF+FTC+EFV everywhere. The tables are Markov in (t, cell): the
Case I expert's switch is "second line while failing", a memoryless reading of the
guideline (which switches after failure at consecutive visits and stays on the second line).
"""

from __future__ import annotations

from functools import cache
from importlib import resources
from typing import Any

import numpy as np

from sltd_envs.core.io import load_npz
from sltd_envs.core.policies import DiscretizedPolicy, TabularPolicy  # noqa: F401 (DiscretizedPolicy: re-exported)
from sltd_envs.hiv.cases import HORIZON, GridDiscretizer

N_ACTIONS = 25
POLICY_EPSILON = 0.1  #: probability mass spread uniformly over all 25 regimens [-]
POLICY_KIND = "sltd.hiv.TabularPolicy"
POLICY_FORMAT_VERSION = 1  #: on-disk version of the shipped policy files
CASE1_TARGET_FILE = "case1_target.npz"

FIRST_LINE_NNRTI = 0  #: TDF+FTC+EFV (WHO first line)
SECOND_LINE_PI = 2  #: 3TC+AZT+LPV/r (WHO second line after TDF/FTC/EFV; Case II, subtype-C first line)
FIRST_LINE_DRV = 3  #: TDF+FTC+DRV/r (Case II, subtype-B first line)
DTG_TRIPLE = 17  #: DTG+3TC+TDF


def soft_table(greedy: np.ndarray, epsilon: float = POLICY_EPSILON) -> np.ndarray:
    """(T, S, A) table putting ``1 − ε + ε/A`` on ``greedy[t, s]`` and ``ε/A`` elsewhere."""
    greedy = np.asarray(greedy, dtype=np.int64)
    T, S = greedy.shape
    table = np.full((T, S, N_ACTIONS), epsilon / N_ACTIONS)
    table[np.arange(T)[:, None], np.arange(S)[None, :], greedy] += 1.0 - epsilon
    return table


def first_line(action: int, discretizer: GridDiscretizer | None = None) -> np.ndarray:
    """Greedy (T, S) actions: regimen ``action`` at every visit and in every cell."""
    return np.full((HORIZON, (discretizer or GridDiscretizer()).n_states), int(action))


def switch_rule(first: int, second: int, discretizer: GridDiscretizer | None = None) -> np.ndarray:
    """Greedy (T, S) actions: ``first`` in non-failing cells, ``second`` where viral load ≥ 1000."""
    failing = (discretizer or GridDiscretizer()).failing()
    return np.tile(np.where(failing, second, first), (HORIZON, 1))


@cache
def _case1_target_table() -> np.ndarray:
    path = resources.files("sltd_envs.hiv") / "data" / CASE1_TARGET_FILE
    if path.is_file():
        with resources.as_file(path) as p:
            arrays, _ = load_npz(p, kind=POLICY_KIND, version=POLICY_FORMAT_VERSION)
        return arrays["table"]
    return soft_table(np.full((HORIZON, GridDiscretizer().n_states), FIRST_LINE_NNRTI))


def tabular_policies(case: str) -> tuple[TabularPolicy, TabularPolicy]:
    """``(target, expert)`` tabular policies over grid cells for case ``"I"`` or ``"II"``."""
    if case == "I":
        target = TabularPolicy(_case1_target_table(), name="hiv-I-target-qlearning")
        expert = TabularPolicy(soft_table(switch_rule(FIRST_LINE_NNRTI, SECOND_LINE_PI)), name="hiv-I-expert-guideline")
    elif case == "II":
        target = TabularPolicy(soft_table(first_line(FIRST_LINE_DRV)), name="hiv-II-target-subtypeB")
        expert = TabularPolicy(soft_table(first_line(SECOND_LINE_PI)), name="hiv-II-expert-subtypeC")
    else:
        raise ValueError(f"unknown case {case!r}; expected one of ['I', 'II']")
    return target, expert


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
    from sltd_envs.hiv.cases import CASES
    from sltd_envs.hiv.cohort import Cohort

    disc = GridDiscretizer()
    T, S, A = HORIZON, disc.n_states, N_ACTIONS
    Q = np.zeros((T, S, A))
    n_visits = np.zeros((T, S, A))
    root = np.random.SeedSequence(seed)
    act_rng = np.random.default_rng(root.spawn(1)[0])
    idx = np.arange(n_patients)
    for r in range(rounds):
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
        del r
    masked = np.where(n_visits > 0, Q, -np.inf)
    greedy = np.argmax(masked, axis=2)
    visited = np.isfinite(masked).any(axis=2)
    for t in range(T):
        common = np.bincount(greedy[t][visited[t]], minlength=A).argmax() if visited[t].any() else FIRST_LINE_NNRTI
        greedy[t][~visited[t]] = common
    meta = {"n_patients": n_patients, "rounds": rounds, "seed": seed, "explore": explore, "epsilon": epsilon}
    return soft_table(greedy, epsilon), meta
