"""Target, expert and logging policies of the HIV envs, over the 100-cell grid.

Actions index :data:`sltd_envs.hiv.drugs.REGIMENS`; states are
:class:`~sltd_envs.hiv.cases.GridDiscretizer` cells (log10 viral load × CD4). Every
policy is ε-soft (:data:`POLICY_EPSILON`: the clinicians' variability), so an SLTD agent
sees every action.

In the paper's experiment sections "behaviour policy" means the *target* π_tar (the
policy deferral starts from); the clinician deferred to is the *expert* π_0; the policy
that wrote the batch data is the *logging* policy π_b (:func:`logging_policy`).

Roles of the paper (``roles="paper"``, the default; Section "Real-world: HIV Data" and
the Appendix's "HIV Data"):

* Case I target: "the first line therapy estimated using Q-learning", learned on patients
  whose virus cannot mutate (blind to resistance, :func:`sltd_envs.hiv.learn.q_learning_table`);
  shipped as ``data/case1_target.npz``, written by ``examples/hiv_policies.py``.
* Case I expert: "a second line course of therapy" — the guideline second line
  3TC+AZT+LPV/r (WHO, after TDF/FTC/EFV) at every visit of the episode. It suppresses the
  strain that escapes first lines (AZT hypersusceptibility under M184V and boosted LPV,
  :mod:`sltd_envs.hiv.drugs`).
* Case II target: "a first line therapy typically used for treating patients of subtype
  C", the TDF-sparing 3TC+AZT+LPV/r at every visit (tenofovir selects K65R in subtype C).
* Case II expert: the clinicians' first line for "patients of subtype M" (our subtype B,
  :data:`sltd_envs.hiv.cases.SUBTYPE_M`), TDF+FTC+DRV/r at every visit (darunavir keeps
  its activity against B, whose polymorphisms weaken lopinavir and atazanavir).

Logging (``logging="clinical"``, the default of the paper's roles): the batch data look
like clinical records. Clinicians start on the target's regimen (the first line the target
was estimated from) and, at the first visit after the untreated visit 0 whose viral load
is ≥ 1000 copies/mL (virologic failure), switch to the expert's regimen for good
(:class:`SwitchOnFailure`: a memory of failure; the clinician never returns to a failed
first line). So the target's actions appear in the data (every visit before failure) and
so do the expert's. ``logging="expert"`` logs with π_0 (0.1.0's data), ``"mixture"``
with the per-visit mixture ½ π_tar + ½ π_0 (a Markov, tabular π_b for sensitivity studies).

Roles of sltd 0.1.0 (``roles="0.1.0"``): Case I expert = first line TDF+FTC+EFV, second
line in cells with viral load ≥ 1000 (a memoryless switch that returns to the failing
first line once the load is suppressed); Case II target = the subtype-B first line
TDF+FTC+DRV/r, expert = the subtype-C first line 3TC+AZT+LPV/r (the paper's roles
swapped), on a 60/40 B/C mix; logging = the expert.

The rule-based tables are computed at import (cheap and deterministic). Without the
Case I file (a source checkout before running the script), the Case I target falls back
to its greedy first line, TDF+FTC+EFV everywhere.
"""

from __future__ import annotations

from functools import cache
from importlib import resources
from typing import Any

import numpy as np

from sltd_envs.core.checks import check_index, check_indices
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
FIRST_LINE_DRV = 3  #: TDF+FTC+DRV/r (Case II, subtype-B = "M" first line)
FIRST_LINE_C = SECOND_LINE_PI  #: the subtype-C first line of Case II (TDF-sparing 3TC+AZT+LPV/r)
FIRST_LINE_M = FIRST_LINE_DRV  #: the clinicians' subtype-M first line of Case II
LOGGING: tuple[str, ...] = ("clinical", "expert", "mixture")  #: the logging policies π_b
DEFAULT_LOGGING = {"paper": "clinical", "0.1.0": "expert"}  #: each role set's logging policy


def _soft(greedy: np.ndarray) -> np.ndarray:
    """The :data:`POLICY_EPSILON`-soft (T, S, A) table of greedy (T, S) actions."""
    return epsilon_soft(greedy, POLICY_EPSILON, N_ACTIONS)


def first_line(action: int, discretizer: GridDiscretizer | None = None) -> np.ndarray:
    """Greedy (T, S) actions: regimen ``action`` at every visit and in every cell."""
    return np.full((HORIZON, (discretizer or GridDiscretizer()).n_states), int(action))


def switch_rule(first: int, second: int, discretizer: GridDiscretizer | None = None) -> np.ndarray:
    """Greedy (T, S) actions: ``first`` in non-failing cells, ``second`` where viral load ≥ 1000.

    Memoryless (it returns to ``first`` once the load is suppressed): the Case I expert of
    ``roles="0.1.0"``. :class:`SwitchOnFailure` is the switch with a memory of failure.
    """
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


def tabular_policies(case: str, roles: str = "paper") -> tuple[TabularPolicy, TabularPolicy]:
    """``(target, expert)`` tabular policies over grid cells for case ``"I"`` or ``"II"``.

    Args:
        case: ``"I"`` or ``"II"``.
        roles: ``"paper"`` (default; the module docstring) or ``"0.1.0"`` (the roles of sltd 0.1.0).

    Raises:
        ValueError: for an unknown case or role set.
    """
    if not isinstance(roles, str) or roles not in DEFAULT_LOGGING:
        raise ValueError(f"roles must be one of {tuple(DEFAULT_LOGGING)}, got {roles!r}")
    if case == "I":
        target = TabularPolicy(_case1_target_table(), name="hiv-I-target-qlearning")
        if roles == "paper":
            expert = TabularPolicy(_soft(first_line(SECOND_LINE_PI)), name="hiv-I-expert-second-line")
        else:
            expert = TabularPolicy(_soft(switch_rule(FIRST_LINE_NNRTI, SECOND_LINE_PI)), name="hiv-I-expert-guideline")
    elif case == "II":
        c_line = TabularPolicy(_soft(first_line(FIRST_LINE_C)), name="hiv-II-subtypeC-first-line")
        m_line = TabularPolicy(_soft(first_line(FIRST_LINE_M)), name="hiv-II-subtypeM-first-line")
        if roles == "paper":
            target, expert = c_line, m_line
        else:  # 0.1.0's names, roles swapped against the paper
            target = TabularPolicy(m_line.table, name="hiv-II-target-subtypeB")
            expert = TabularPolicy(c_line.table, name="hiv-II-expert-subtypeC")
    else:
        raise ValueError(f"unknown case {case!r}; expected one of ['I', 'II']")
    return target, expert


class SwitchOnFailure:
    """A clinician with a memory of failure: ``first`` until virologic failure, then ``second`` for good.

    At visit ``t`` the clinician sees the patient's cell ``s_t``. The patient has *failed*
    once some visit ``1 <= t' <= t`` lay in a failing cell (viral load ≥ 1000 copies/mL,
    :meth:`GridDiscretizer.failing`); visit 0 is the untreated baseline, where every
    patient is viremic, and never counts. Before failure the action probabilities are
    ``first``'s at ``(t, s_t)``, from the failing visit on ``second``'s: the clinician never
    returns to the failed first line (the guideline switch, which a Markov table over
    (t, cell) cannot express, hence this class). One failing visit suffices: visits are 180
    days apart, longer than the guideline's confirmation interval.

    The rule is history-dependent, so it keeps one memory per episode. Through
    ``action_probs(obs, t)`` it must see every visit of every episode it acts in, in step
    order, once per episode and step: either one episode at a time (``t = 0, 1, ..., T-1``,
    then the next episode from 0), or a batch of episodes stepped together and asked in
    the same order at every step (``N`` calls at ``t = 0``, then ``N`` at ``t = 1``, ...),
    which is how :func:`agents.collect` calls it on both of its paths. Any other call
    sequence (a step skipped, as when the rule only acts on deferred steps) raises
    RuntimeError instead of mixing patients' memories. :meth:`probs` and
    :meth:`episode_probs` are the stateless forms (for importance weights: π_b(a_t | h_t)).

    Args:
        first: The tabular policy before failure (T, S, A) over grid cells.
        second: The tabular policy after failure, same shape.
        name: Short name (recorded as the dataset's logging policy).
        discretizer: Maps a Box observation to its grid cell; ``None`` when observations
            already are grid cells. The failing cells are always the grid's
            (:class:`GridDiscretizer`).

    Raises:
        ValueError: if the two tables differ in shape or do not cover the grid's cells.

    Example:
        >>> import numpy as np
        >>> target, expert = tabular_policies("II")  # 3TC+AZT+LPV/r (2), TDF+FTC+DRV/r (3)
        >>> pi_b = SwitchOnFailure(target, expert)
        >>> cells = GridDiscretizer().transform(np.array([[5.0, 300, 0, 0], [4.5, 300, 0, 0], [1.7, 500, 0, 0]]))
        >>> # visit 0 is untreated, visit 1 fails: the expert's regimen from then on, suppressed or not
        >>> [int(p.argmax()) for p in pi_b.episode_probs(cells)]
        [2, 3, 3]
    """

    def __init__(
        self, first: TabularPolicy, second: TabularPolicy, name: str = "switch-on-failure", discretizer: Any = None
    ) -> None:
        grid = GridDiscretizer()
        if first.table.shape != second.table.shape:
            raise ValueError(f"first {first.table.shape} and second {second.table.shape} tables differ in shape")
        if first.n_states != grid.n_states:
            raise ValueError(f"the tables cover {first.n_states} states but the HIV grid has {grid.n_states}")
        self.first, self.second = first, second
        self.name = name
        self.discretizer = discretizer
        self.n_actions = first.n_actions
        self.horizon = first.horizon
        self.env_id: str | None = None
        self._failing = grid.failing()
        self.reset()

    def reset(self) -> None:
        """Forget every episode's memory (the next call must be at visit 0)."""
        self._t = -1  # the visit of the current sweep of calls; -1: none yet
        self._n = 0  # episodes in the current batch
        self._slot = 0  # calls served in the current sweep
        self._building = False  # True while the visit-0 sweep is still growing the batch
        self._failed: list[bool] = []

    def _cells(self, obs: np.ndarray) -> np.ndarray:
        if self.discretizer is None:
            return np.asarray(obs)
        obs = np.asarray(obs)
        return self.discretizer.transform(obs) if obs.ndim == 2 else np.asarray(self.discretizer(obs))

    def failed_after(self, cells: np.ndarray) -> np.ndarray:
        """Whether the patient has failed by each visit of a cell sequence (visit 0 first), shape (k,)."""
        cells, t = check_indices(np.asarray(cells), np.arange(len(cells)), self.horizon + 1, len(self._failing))
        return np.logical_or.accumulate(self._failing[cells] & (t >= 1))

    def probs(self, cells: np.ndarray, t: np.ndarray, failed: np.ndarray) -> np.ndarray:
        """Stateless (N, A) probabilities at cells ``(N,)``, visits ``t`` and failure flags ``failed``."""
        cells, t = check_indices(cells, t, self.horizon, len(self._failing))
        failed = np.asarray(failed, dtype=bool)
        return np.where(failed[..., None], self.second.table[t, cells], self.first.table[t, cells])

    def episode_probs(self, observations: np.ndarray) -> np.ndarray:
        """π_b(· | h_t) at each visit of one episode's observations (visit 0 first), shape (k, A)."""
        cells = self._cells(observations)
        return self.probs(cells, np.arange(len(cells)), self.failed_after(cells))

    def action_probs(self, obs: Any, t: int) -> np.ndarray:
        """Probabilities (A,) at the next visit of the call sequence (see the class docstring).

        Raises:
            RuntimeError: if the call does not continue the episodes' visits in order.
            ValueError: for a cell or step outside the tables.
        """
        s, t = check_index(self._cells(obs), t, self.horizon, len(self._failing))
        if t == 0:
            if not (self._building and self._t == 0):  # a new batch of episodes
                self._n, self._failed, self._building = 0, [], True
            self._t, slot = 0, self._n
            self._n += 1
            self._slot = self._n
            self._failed.append(False)
        elif t == self._t and self._slot < self._n:
            slot = self._slot
            self._slot += 1
        elif t == self._t + 1 and self._slot == self._n:
            self._t, self._building, slot, self._slot = t, False, 0, 1
        else:
            raise RuntimeError(
                f"{self.name} is history-dependent and must see every visit of its episodes in order: "
                f"asked at visit {t} after {self._slot} of {self._n} episodes at visit {self._t}; "
                "use probs()/episode_probs() for other call patterns, or reset()"
            )
        if t >= 1:  # the untreated visit 0 never counts as failure
            self._failed[slot] = self._failed[slot] or bool(self._failing[s])
        return (self.second if self._failed[slot] else self.first).table[t, s]

    def __repr__(self) -> str:
        return f"SwitchOnFailure(name={self.name!r}, first={self.first.name!r}, second={self.second.name!r})"


def logging_policy(
    case: str, target: TabularPolicy, expert: TabularPolicy, logging: str, discretizer: Any = None
) -> Any:
    """The logging policy π_b of a case, over grid cells or (with ``discretizer``) Box observations.

    Args:
        case: ``"I"`` or ``"II"`` (names the policy).
        target, expert: The case's tabular policies over grid cells.
        logging: ``"clinical"`` (:class:`SwitchOnFailure` from the target's regimen to the
            expert's), ``"expert"`` (π_0 itself) or ``"mixture"`` (½ π_tar + ½ π_0 at every visit).
        discretizer: ``None`` for grid observations, else the Box → cell map.

    Raises:
        ValueError: for an unknown ``logging``.
    """
    if logging == "clinical":
        return SwitchOnFailure(target, expert, name=f"hiv-{case}-clinical-switch-on-failure", discretizer=discretizer)
    if logging == "expert":
        pol = expert
    elif logging == "mixture":
        pol = TabularPolicy(0.5 * target.table + 0.5 * expert.table, name=f"hiv-{case}-mixture-target-expert")
    else:
        raise ValueError(f"logging must be one of {LOGGING}, got {logging!r}")
    return pol if discretizer is None else DiscretizedPolicy(pol, discretizer)
