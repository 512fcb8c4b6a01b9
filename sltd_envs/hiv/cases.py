"""The two case studies: patient populations, discretizer and reward.

Everything here is plain data and numpy; :mod:`sltd_envs.hiv.env` wraps it in Gymnasium.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from sltd_envs.core.discretize import BoxGrid
from sltd_envs.hiv.drugs import LOCI, efficacy_table, regimen_toxicity
from sltd_envs.hiv.model import UNHEALTHY_STATE, Adams2004
from sltd_envs.hiv.resistance import DEFAULT_FITNESS_COST, DEFAULT_MUTATION_RATE

VISIT_DAYS = 180.0  #: days between clinical visits (one env step) [day]
HORIZON = 28  #: visits per episode: 28 × 180 days ≈ 13.8 years [-]
LLOQ = 50.0  #: viral-load assay's lower limit of quantification [copies/mL]
GENOTYPE_MIN_VL = 1000.0  #: resistance tests need at least this viral load [copies/mL]
FAILURE_VL = 1000.0  #: virologic failure threshold of the guideline [copies/mL]
LOG10_VL_MAX = 7.0  #: observation ceiling [log10 copies/mL]
CD4_MAX = 2000.0  #: observation ceiling [cells/µL]
ML_PER_UL = 1e-3  #: cells/mL -> cells/µL

#: Parameters perturbed per patient, multiplicatively, by exp(N(0, σ²)) (hip-mdp style).
PATIENT_PARAMS: tuple[str, ...] = ("lambda1", "k1", "k2", "bE")
PATIENT_SIGMA = 0.1  #: log-sd of the per-patient parameter multipliers [-]
INITIAL_SIGMA = 0.1  #: log-sd of the per-compartment initial-state multipliers [-]


@dataclass(frozen=True)
class RewardWeights:
    """Adams-style reward per visit, in clinical units, scaled so a visit scores about [−2, 1].

    ``r = −viral_load·log10(V̄) + immune·CD4̄/1000 − toxicity·Σ_d tox_d``, where ``V̄``
    [copies/mL, floored at 1] and ``CD4̄`` [cells/µL] are averages over the visit's
    interval. Adams et al. penalize ``Q·V`` and ``R·ε²`` and reward ``S·E``; on a
    180-day scale the effector term swamps the others by orders of magnitude (and
    rewards viral rebound, which stimulates E), so we use the log viral load, the CD4
    count (the clinically measured immune response) and per-drug toxicities.

    Attributes:
        viral_load: Penalty per log10 copies/mL [points].
        immune: Reward per 1000 CD4 cells/µL [points].
        toxicity: Multiplier of the regimen's toxicity (drugs.DRUGS) [-].
    """

    viral_load: float = 0.25
    immune: float = 1.0
    toxicity: float = 1.0


@dataclass(frozen=True)
class Subtype:
    """A viral subtype: baseline drug susceptibility, resistance pathways and mutation-rate multipliers.

    Attributes:
        name: Subtype label.
        susceptibility: Baseline susceptibility ``{drug: φ}`` of every strain (polymorphisms).
        mutation_multiplier: Per-locus multipliers of the case's mutation rates.
        resistance: Extra residual susceptibility ``{locus: {drug: φ}}`` of the subtype's
            resistant alleles (see :func:`sltd_envs.hiv.drugs.efficacy_table`).
    """

    name: str
    susceptibility: dict[str, float] = field(default_factory=dict)
    mutation_multiplier: tuple[float, ...] = (1.0, 1.0)
    resistance: dict[str, dict[str, float]] = field(default_factory=dict)


#: Subtype B, the commonest subtype in European cohorts such as EuResist, and our reading of
#: the paper's "subtype M" (Section "Real-world: HIV Data"): strictly, HIV-1 group M is the
#: pandemic group that contains every subtype (B and C included), so the paper's contrast
#: "subtype C" against "subtype M" can only mean C against the other, non-C group-M
#: subtypes; our model has exactly one non-C subtype, B (:data:`SUBTYPE_M`). Protease
#: polymorphisms lower the activity of lopinavir and atazanavir (illustrative); darunavir,
#: developed against subtype B, keeps its full activity, so the B first line TDF+FTC+DRV/r
#: suppresses every strain.
SUBTYPE_B = Subtype("B", {"LPV/r": 0.35, "ATV/r": 0.5}, (1.0, 1.0))
#: The paper's "subtype M" patients of Case II: our non-C subtype, B (see :data:`SUBTYPE_B`).
SUBTYPE_M = SUBTYPE_B
#: Subtype C: the RT resistance allele also carries K65R, which subtype C selects fast under
#: tenofovir (template-dependent pausing at codons 64-66) and which lowers tenofovir and
#: abacavir (illustrative φ); NNRTI resistance emerges about 10 times faster (V106M needs one
#: transition instead of two), protease mutations somewhat faster. TDF-based regimens
#: therefore fail in C, and the C first line is the TDF-sparing 3TC+AZT+LPV/r (AZT stays
#: active, hypersusceptible under M184V).
SUBTYPE_C = Subtype("C", {}, (10.0, 2.0), {"RT": {"TDF": 0.3, "ABC": 0.6}})
#: Share of subtype B (= "M") among the Case II patients. The paper's Case II asks whether
#: deferring to the clinicians' subtype-M first line helps "patients of subtype M", so every
#: patient is subtype M: the share is taken from the paper's text, not from any outcome.
#: Subtype C stays in the case with probability 0, so the subtype index in ``info`` keeps
#: its meaning (0 = B, 1 = C) and each patient consumes the same random draws as under the
#: 0.1.0 mix (common random numbers between the two populations).
CASE2_SUBTYPE_B_SHARE = 1.0
#: The 0.1.0 Case II mix (``roles="0.1.0"``): 60% B, 40% C. It was chosen from the
#: per-subtype diagnostics (with half and half the rule "target, expert in failing cells"
#: only tied the expert), i.e. on outcomes; kept only to reproduce 0.1.0.
LEGACY_CASE2_SUBTYPE_B_SHARE = 0.6
#: The reference virus of Case I.
SUBTYPE_REF = Subtype("ref", {}, (1.0, 1.0))


@dataclass(frozen=True)
class Case:
    """A patient population.

    Attributes:
        name: ``"I"`` or ``"II"``.
        subtypes: Possible subtypes and their probabilities (drawn per patient at reset).
        mutation_rates: Per-locus mutation rates of the reference virus [per infection].
        fitness_costs: Per-locus burst-size costs of the resistant alleles [-].
        base: Population-mean Adams parameters.
    """

    name: str
    subtypes: tuple[tuple[Subtype, float], ...]
    mutation_rates: tuple[float, ...] = (DEFAULT_MUTATION_RATE,) * len(LOCI)
    fitness_costs: tuple[float, ...] = (0.05, DEFAULT_FITNESS_COST)
    base: Adams2004 = field(default_factory=Adams2004)


CASES: dict[str, Case] = {
    "I": Case("I", ((SUBTYPE_REF, 1.0),)),
    "II": Case("II", ((SUBTYPE_B, CASE2_SUBTYPE_B_SHARE), (SUBTYPE_C, 1.0 - CASE2_SUBTYPE_B_SHARE))),
}
#: The populations of sltd 0.1.0 (``roles="0.1.0"``): Case I is unchanged, Case II 60% B, 40% C.
LEGACY_CASES: dict[str, Case] = {
    "I": CASES["I"],
    "II": Case("II", ((SUBTYPE_B, LEGACY_CASE2_SUBTYPE_B_SHARE), (SUBTYPE_C, 1.0 - LEGACY_CASE2_SUBTYPE_B_SHARE))),
}
#: The role sets of the envs: the paper's (default) and those of sltd 0.1.0.
ROLES: tuple[str, ...] = ("paper", "0.1.0")


def get_case(case: str | Case, roles: str = "paper") -> Case:
    """Look a case up by name, in the population of ``roles`` (``"paper"`` or ``"0.1.0"``).

    Raises:
        ValueError: for an unknown case name or role set.
    """
    if isinstance(case, Case):
        return case
    if not isinstance(roles, str) or roles not in ROLES:
        raise ValueError(f"roles must be one of {ROLES}, got {roles!r}")
    if case not in CASES:
        raise ValueError(f"unknown case {case!r}; expected one of {sorted(CASES)}")
    return (CASES if roles == "paper" else LEGACY_CASES)[case]


#: Inner bin edges of the HIV grid: log10 viral load [log10 copies/mL] and CD4 [cells/µL].
LOG10_VL_EDGES = (1.85, 2.30, 3.00, 3.50, 4.00, 4.50, 5.00, 5.50, 6.00)
CD4_EDGES = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 750.0, 900.0, 1100.0)


@dataclass(frozen=True)
class GridDiscretizer(BoxGrid):
    """The :class:`~sltd_envs.core.discretize.BoxGrid` of log10 viral load × CD4 count cells.

    ``state = vl_bin * len(cd4 bins) + cd4_bin`` with the bins defined by the inner edges
    (a value equal to an edge goes to the upper bin), read from observation columns 0 (log10
    viral load) and 1 (CD4). The default 10 × 10 grid has 100 states; viral-load bin 0 is
    "suppressed" (below 1.85 log10 ≈ 70 copies/mL, so the assay floor 1.699 = log10 50 sits
    well inside it rather than 0.001 below an edge, which matters to models that spread a
    Normal next-state distribution over the grid, :mod:`agents.sltd.continuous`), bins 0–2
    are "not failing" (< 1000 copies/mL).

    Example:
        >>> import numpy as np
        >>> d = GridDiscretizer()
        >>> d.n_states, d(np.array([1.69897, 950.0, 0.0, 0.0], dtype=np.float32))
        (100, 8)
        >>> d.transform(np.array([[4.8, 175.0, 0, 0], [6.5, 50.0, 0, 0]])).tolist()
        [61, 90]
    """

    edges: tuple[tuple[float, ...], ...] = (LOG10_VL_EDGES, CD4_EDGES)
    features: tuple[int, ...] | None = (0, 1)

    def failing(self) -> np.ndarray:
        """Boolean mask (n_states,) of cells with viral load >= 1000 copies/mL."""
        vl_bin = np.arange(self.n_states) // self.shape[1]
        lo = np.concatenate([[-np.inf], self.edges[0]])[vl_bin]
        return lo >= np.log10(FAILURE_VL) - 1e-12

    def cd4_low(self, threshold: float = 200.0) -> np.ndarray:
        """Boolean mask (n_states,) of cells whose CD4 bin lies below ``threshold`` cells/µL."""
        cd4_bin = np.arange(self.n_states) % self.shape[1]
        hi = np.concatenate([self.edges[1], [np.inf]])[cd4_bin]
        return hi <= threshold


def regimen_tables(case: Case) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-subtype efficacies ``(eps1, eps2)`` of shape (n_subtypes, 25, S) and toxicities (25,)."""
    e1, e2 = zip(*(efficacy_table(sub.susceptibility, sub.resistance) for sub, _ in case.subtypes), strict=True)
    return np.stack(e1), np.stack(e2), regimen_toxicity()


def initial_adams_state() -> np.ndarray:
    """Population-mean initial state: the untreated chronic infection of Adams et al."""
    return UNHEALTHY_STATE.copy()
