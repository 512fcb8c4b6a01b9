"""HIV treatment with evolving drug resistance (issue 6): model, resistance extension, engine.

* :class:`Adams2004` — the six-compartment model of Adams, Banks, Kwon & Tran 2004.
* :class:`ResistanceModel` — several viral strains with mutation, fitness costs and
  per-strain drug efficacy; one strain and no mutation is exactly Adams 2004.
* :mod:`sltd_envs.hiv.drugs` — the paper's 25 drug combinations and their per-strain
  efficacies (Bliss independence; illustrative, not clinical).
* :mod:`sltd_envs.hiv.integrate` — batched adaptive log-space Rosenbrock 2(3) integrator
  (analytic Jacobian) for many patients.
* :mod:`sltd_envs.hiv.env` / :mod:`sltd_envs.hiv.vector_env` — `sltd/HIV-CaseI-v0` and
  `sltd/HIV-CaseII-v0`, single and native vector envs; :mod:`sltd_envs.hiv.policies`: the
  target, expert and logging policies of the paper's roles (``roles="paper"``, default) or
  of sltd 0.1.0 (``roles="0.1.0"``), and the history-dependent clinical logging policy
  :class:`~sltd_envs.hiv.policies.SwitchOnFailure`.
* :mod:`sltd_envs.hiv.cases` / :mod:`sltd_envs.hiv.cohort` — the Case I / II patient
  populations, the reward, the 100-state :class:`GridDiscretizer` and the batched engine.
"""

from sltd_envs.hiv.cases import CASES, ROLES, Case, GridDiscretizer, RewardWeights, get_case
from sltd_envs.hiv.model import (
    EARLY_INFECTION_STATE,
    EPS1_MAX,
    EPS2_MAX,
    HEALTHY_STATE,
    STATE_NAMES,
    UNHEALTHY_STATE,
    Adams2004,
)
from sltd_envs.hiv.resistance import ResistanceModel

__all__ = [
    "CASES",
    "EARLY_INFECTION_STATE",
    "EPS1_MAX",
    "EPS2_MAX",
    "HEALTHY_STATE",
    "ROLES",
    "STATE_NAMES",
    "UNHEALTHY_STATE",
    "Adams2004",
    "Case",
    "GridDiscretizer",
    "ResistanceModel",
    "RewardWeights",
    "get_case",
]
