"""The paper's 25 drug combinations and their per-strain efficacies (illustrative, not clinical).

Each drug has a *potency*, the fraction of infection events it blocks on its own against
a fully susceptible virus, in one of the model's two channels:

* the RTI channel ``ε1`` (blocks new infections): nucleoside and non-nucleoside
  reverse-transcriptase inhibitors, and the integrase inhibitor DTG, which also acts
  before the provirus is established;
* the PI channel ``ε2`` (blocks the production of infectious virions): protease
  inhibitors (``/r`` marks ritonavir boosting).

Resistance alleles scale a drug's potency by a residual susceptibility ``φ`` per locus
(:data:`SUSCEPTIBILITY`). Drugs combine by **Bliss independence** within a channel::

    ε_channel(strain) = 1 − Π_d (1 − potency_d · φ_d(strain) · φ_d(subtype))

The numbers are chosen so that the benchmark shows the phenomena the paper describes
(first-line failure through resistance, subtype differences); they are **illustrative,
not clinical**, and must not guide treatment. Efficacies of modern combination therapy
exceed the Adams 2004 "full dose" (ε1 = 0.7, ε2 = 0.3, calibrated on early therapy); in
this model only combinations that reach ``ε1 ≳ 0.9`` with a PI, or ``ε1 ≳ 0.97``, keep
the viral load below 1000 copies/mL, because macrophages (T2) are shielded from RTIs
(``f = 0.34``).
"""

from __future__ import annotations

import numpy as np

#: Channel ("rti" or "pi"), single-drug potency [-] and toxicity [reward points per visit].
DRUGS: dict[str, tuple[str, float, float]] = {
    "TDF": ("rti", 0.75, 0.02),
    "FTC": ("rti", 0.70, 0.01),
    "3TC": ("rti", 0.70, 0.01),
    "AZT": ("rti", 0.60, 0.08),
    "ABC": ("rti", 0.65, 0.04),
    "d4T": ("rti", 0.55, 0.15),
    "ddI": ("rti", 0.50, 0.15),
    "EFV": ("rti", 0.85, 0.05),
    "NVP": ("rti", 0.75, 0.06),
    "DTG": ("rti", 0.85, 0.03),
    "ATV/r": ("pi", 0.70, 0.05),
    # Boosted lopinavir: potency 0.85 (a high genetic barrier; the guideline second line
    # must suppress the first line's RT-resistant virus, see SUSCEPTIBILITY["RT"]["AZT"]).
    "LPV/r": ("pi", 0.85, 0.08),
    "DRV/r": ("pi", 0.80, 0.05),
    "NFV": ("pi", 0.45, 0.06),
    "SQV/r": ("pi", 0.60, 0.08),
    "IDV/r": ("pi", 0.60, 0.12),
}

# fmt: off
#: The paper's Table "hiv-drugs": discrete action -> drug combination (five a row).
REGIMENS: tuple[tuple[str, ...], ...] = tuple(
    tuple(combo.split("+"))
    for combo in (
        "TDF+FTC+EFV", "TDF+FTC+ATV/r", "3TC+AZT+LPV/r", "TDF+FTC+DRV/r", "TDF+FTC+LPV/r",  # 0-4
        "3TC+ABC+LPV/r", "3TC+TDF+d4T", "3TC+AZT+EFV", "3TC+ABC+EFV", "3TC+TDF+LPV/r",  # 5-9
        "3TC+AZT+NVP", "3TC+ddI+EFV", "TDF+FTC", "3TC+d4T+LPV/r", "3TC+DRV/r+ABC",  # 10-14
        "EFV+3TC", "EFV+3TC+FTC", "DTG+3TC+TDF", "DTG+3TC", "AZT+TDF+LPV/r",  # 15-19
        "d4T+NFV", "ddI+d4T+SQV/r", "ddI+TDF+EFV", "AZT+ddI+NVP", "ddI+d4T+IDV/r",  # 20-24
    )
)
# fmt: on
N_REGIMENS = len(REGIMENS)

#: Resistance loci of the envs' virus, in bit order of the strain index.
LOCI: tuple[str, ...] = ("RT", "PR")

#: Residual susceptibility φ of each drug to the resistant allele of each locus:
#: "RT" lumps the NNRTI mutation K103N with the 3TC/FTC mutation M184V (they are
#: selected together on failing NNRTI first lines); "PR" lumps major protease mutations
#: (boosted darunavir keeps most of its activity). Unlisted drugs keep φ = 1. M184V
#: makes the virus *hypersusceptible* to zidovudine (AZT), a well-documented effect and
#: the reason 3TC+AZT+LPV/r is the WHO second line after TDF/FTC/EFV: φ = 1.5 (the AZT
#: potency 0.6 rises to 0.9), so the second line suppresses the RT-resistant strain.
SUSCEPTIBILITY: dict[str, dict[str, float]] = {
    "RT": {"EFV": 0.05, "NVP": 0.05, "3TC": 0.1, "FTC": 0.1, "AZT": 1.5},
    "PR": {"ATV/r": 0.3, "LPV/r": 0.3, "NFV": 0.2, "SQV/r": 0.3, "IDV/r": 0.3, "DRV/r": 0.7},
}


def regimen_name(action: int) -> str:
    """``"TDF+FTC+EFV"`` for action 0, and so on."""
    return "+".join(REGIMENS[int(action)])


def regimen_toxicity() -> np.ndarray:
    """Summed toxicity of each regimen [reward points per visit], shape (25,)."""
    return np.array([sum(DRUGS[d][2] for d in reg) for reg in REGIMENS])


def efficacy_table(
    subtype_susceptibility: dict[str, float] | None = None,
    subtype_resistance: dict[str, dict[str, float]] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Per-regimen, per-strain efficacies by Bliss independence.

    Args:
        subtype_susceptibility: Optional baseline susceptibility multipliers of the
            patient's viral subtype, ``{drug: φ}`` (default: 1 for every drug); they act
            on every strain.
        subtype_resistance: Optional extra residual susceptibilities of the subtype's
            resistant alleles, ``{locus: {drug: φ}}``, multiplying :data:`SUSCEPTIBILITY`
            (a subtype whose resistance pathway at a locus also hits other drugs).

    Returns:
        ``(eps1, eps2)``, each of shape (25, S) with ``S = 2**len(LOCI)`` strains
        (bit ``l`` of the strain index marks the resistant allele at ``LOCI[l]``).
    """
    base = subtype_susceptibility or {}
    extra = subtype_resistance or {}
    unknown = set(base).union(*(set(v) for v in extra.values())) - set(DRUGS)
    if unknown:
        raise ValueError(f"unknown drugs in the subtype's susceptibilities: {sorted(unknown)}")
    if set(extra) - set(LOCI):
        raise ValueError(f"unknown loci in subtype_resistance: {sorted(set(extra) - set(LOCI))}; expected {LOCI}")
    n_strains = 2 ** len(LOCI)
    eps = {"rti": np.zeros((N_REGIMENS, n_strains)), "pi": np.zeros((N_REGIMENS, n_strains))}
    for a, regimen in enumerate(REGIMENS):
        for s in range(n_strains):
            escape = {"rti": 1.0, "pi": 1.0}
            for drug in regimen:
                channel, potency, _ = DRUGS[drug]
                phi = base.get(drug, 1.0)
                for bit, locus in enumerate(LOCI):
                    if (s >> bit) & 1:
                        phi *= SUSCEPTIBILITY[locus].get(drug, 1.0) * extra.get(locus, {}).get(drug, 1.0)
                escape[channel] *= 1.0 - potency * phi
            eps["rti"][a, s] = 1.0 - escape["rti"]
            eps["pi"][a, s] = 1.0 - escape["pi"]
    return eps["rti"], eps["pi"]
