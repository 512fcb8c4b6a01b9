"""Target and expert policies of the HIV envs, tabular over the 100-cell grid.

Actions index :data:`sltd_envs.hiv.drugs.REGIMENS`; states are
:class:`~sltd_envs.hiv.cases.GridDiscretizer` cells (log10 viral load × CD4). Every
policy is ε-soft (:data:`POLICY_EPSILON`), so an SLTD agent sees every action.

* Case I target: Q-learned on patients whose virus cannot mutate (blind to
  resistance, :func:`sltd_envs.hiv.learn.q_learning_table`); shipped as
  ``data/case1_target.npz``, written by ``examples/hiv_policies.py``.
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

import numpy as np

from sltd_envs.core.io import load_npz
from sltd_envs.core.policies import DiscretizedPolicy, TabularPolicy, epsilon_soft  # noqa: F401 (DiscretizedPolicy: re-exported)
from sltd_envs.hiv.cases import HORIZON, GridDiscretizer

N_ACTIONS = 25
POLICY_EPSILON = 0.1  #: probability mass spread uniformly over all 25 regimens [-]
POLICY_KIND = "sltd.hiv.TabularPolicy"
POLICY_FORMAT_VERSION = 1  #: on-disk version of the shipped policy files
CASE1_TARGET_FILE = "case1_target.npz"

FIRST_LINE_NNRTI = 0  #: TDF+FTC+EFV (WHO first line)
SECOND_LINE_PI = 2  #: 3TC+AZT+LPV/r (WHO second line after TDF/FTC/EFV; Case II, subtype-C first line)
FIRST_LINE_DRV = 3  #: TDF+FTC+DRV/r (Case II, subtype-B first line)


def _soft(greedy: np.ndarray) -> np.ndarray:
    """The :data:`POLICY_EPSILON`-soft (T, S, A) table of greedy (T, S) actions."""
    return epsilon_soft(greedy, POLICY_EPSILON, N_ACTIONS)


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
    return _soft(np.full((HORIZON, GridDiscretizer().n_states), FIRST_LINE_NNRTI))


def tabular_policies(case: str) -> tuple[TabularPolicy, TabularPolicy]:
    """``(target, expert)`` tabular policies over grid cells for case ``"I"`` or ``"II"``."""
    if case == "I":
        target = TabularPolicy(_case1_target_table(), name="hiv-I-target-qlearning")
        expert = TabularPolicy(_soft(switch_rule(FIRST_LINE_NNRTI, SECOND_LINE_PI)), name="hiv-I-expert-guideline")
    elif case == "II":
        target = TabularPolicy(_soft(first_line(FIRST_LINE_DRV)), name="hiv-II-target-subtypeB")
        expert = TabularPolicy(_soft(first_line(SECOND_LINE_PI)), name="hiv-II-expert-subtypeC")
    else:
        raise ValueError(f"unknown case {case!r}; expected one of ['I', 'II']")
    return target, expert
