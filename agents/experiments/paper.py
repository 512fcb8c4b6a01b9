"""The paper's Table "value_results": (value, 2 s.e., deferral frequency) per env and method."""

from __future__ import annotations

_NAMES = (
    "SLTD",
    "SLTD-stationary",
    "SLTD-one_step",
    "SLTD (K=1)",
    "SLTD-stationary (K=1)",
    "SLTD-one_step (K=1)",
    "Augmented-MDP",
    "Mozannar",
    "Madras",
    "target",
    "expert",
)
_COLUMNS = {
    "synthetic": [
        (8.029, 0.039, 0.509),
        (5.588, 0.048, 1.000),
        (5.578, 0.050, 1.000),
        (8.011, 0.025, 0.511),
        (5.575, 0.036, 1.000),
        (5.595, 0.038, 1.000),
        (3.044, 0.023, 0.512),
        (6.369, 2.226, 0.468),
        (5.731, 0.223, 1.000),
        (-1.80, 0.071, None),
        (5.485, 0.035, None),
    ],
    "diabetes": [
        (36.931, 0.166, 0.396),
        (34.326, 0.172, 1.000),
        (36.819, 0.23, 0.412),
        (36.678, 0.289, 0.297),
        (34.320, 0.175, 1.000),
        (36.482, 0.284, 0.328),
        (13.273, 0.126, 0.000),
        (-15.155, 0.675, 0.010),
        (35.388, 0.475, 0.332),
        (13.202, 0.162, None),
        (34.241, 0.151, None),
    ],
    "hiv1": [
        (14.792, 0.267, 0.342),
        (11.020, 0.230, 0.629),
        (9.671, 0.129, 0.531),
        (9.311, 0.162, 0.517),
        (8.659, 0.027, 0.571),
        (8.640, 0.104, 0.318),
        None,
        (3.820, 0.231, 0.291),
        (3.330, 0.481, 0.400),
        (5.837, 0.171, None),
        (14.124, 0.592, None),
    ],
    "hiv2": [
        (8.754, 0.125, 0.461),
        (4.291, 0.218, 0.317),
        (4.588, 0.178, 0.337),
        (6.492, 0.388, 0.372),
        (3.662, 0.059, 0.263),
        (3.959, 0.130, 0.387),
        None,
        (4.726, 0.295, 0.416),
        (4.972, 0.125, 0.360),
        (3.292, 0.274, None),
        (5.629, 0.159, None),
    ],
}

#: ``PAPER[env][method] = (value, two standard errors, deferral frequency or None)``; the
#: paper has no Augmented-MDP numbers for HIV.
PAPER: dict[str, dict[str, tuple[float, float, float | None]]] = {
    env: {name: row for name, row in zip(_NAMES, col, strict=True) if row is not None} for env, col in _COLUMNS.items()
}

#: The paper's best parameters per env and SLTD method (Appendix tables
#: "disc_best_params", "diabetes_best_params", "hiv1_best_params", "hiv2_best_params"); the
#: paper gives none for the baselines. ``sltd reproduce`` reports each method at these
#: points too, as a selection-free row.
_BEST = {
    "synthetic": [(0.01, 0.2), (5.0, 0.0), (0.02, 0.0), (5.0, 0.0), (0.05, 0.0), (0.05, 0.0)],
    "diabetes": [(0.01, 0.4), (0.5, 0.0), (0.2, 0.4), (0.01, 0.4), (0.01, 0.0), (0.1, 0.4)],
    "hiv1": [(0.5, 0.4), (0.5, 0.0), (0.2, 0.2), (0.5, 0.2), (0.5, 0.0), (0.2, 0.2)],
    "hiv2": [(0.5, 0.2), (0.5, 0.0), (0.5, 0.2), (0.5, 0.2), (0.5, 0.0), (0.5, 0.2)],
}
PAPER_PARAMS: dict[str, dict[str, dict[str, float]]] = {
    env: {name: {"c": c, "tau": tau} for name, (c, tau) in zip(_NAMES[:6], rows, strict=True)}
    for env, rows in _BEST.items()
}

#: Envs whose reward scale differs from the paper's: their values are not comparable with
#: the paper's numbers, only their order is (our HIV model and reward are ours; the paper's
#: HIV study ran on EuResist records).
SCALE_DIFFERS: dict[str, str] = {
    "hiv1": "our simulated cohort and reward, not the paper's EuResist model",
    "hiv2": "our simulated cohort and reward, not the paper's EuResist model",
}
