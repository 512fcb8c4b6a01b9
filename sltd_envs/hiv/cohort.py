"""A batch of simulated patients: the numpy engine behind the single and vector envs.

Each patient owns a random generator; everything random about a patient (parameter
multipliers, initial state, viral subtype) is drawn from it at reset, in a fixed order,
so patient ``i`` of a vector env seeded with ``seed`` is exactly the single env seeded
with ``seed + i``.
"""

from __future__ import annotations

import numpy as np

from sltd_envs.core.checks import check_bool
from sltd_envs.core.sampling import categorical_one
from sltd_envs.hiv import integrate
from sltd_envs.hiv.cases import (
    CD4_MAX,
    GENOTYPE_MIN_VL,
    HORIZON,
    INITIAL_SIGMA,
    LLOQ,
    LOG10_VL_MAX,
    ML_PER_UL,
    PATIENT_PARAMS,
    PATIENT_SIGMA,
    VISIT_DAYS,
    Case,
    RewardWeights,
    initial_adams_state,
    regimen_tables,
)
from sltd_envs.hiv.drugs import LOCI, N_REGIMENS
from sltd_envs.hiv.resistance import ResistanceModel, mutation_matrix, strain_alleles, strain_fitness

OBS_NAMES: tuple[str, ...] = ("log10_viral_load", "cd4", *(f"resistant_fraction_{locus}" for locus in LOCI))
OBS_LOW = np.array([np.log10(LLOQ), 0.0, *([0.0] * len(LOCI))], dtype=np.float32)
OBS_HIGH = np.array([LOG10_VL_MAX, CD4_MAX, *([1.0] * len(LOCI))], dtype=np.float32)


class Cohort:
    """State of ``n`` patients of one case.

    Args:
        case: The patient population.
        n: Number of patients.
        mutation: If False, the virus cannot mutate (one wild-type strain), as for the
            patients the Case I target policy was trained on.
        reward: Reward weights.
    """

    def __init__(self, case: Case, n: int, *, mutation: bool = True, reward: RewardWeights | None = None):
        self.case = case
        self.n = int(n)
        self.mutation = check_bool(mutation, "mutation")
        self.reward = reward or RewardWeights()
        self.n_loci = len(LOCI) if mutation else 0
        self.n_strains = 2**self.n_loci
        e1, e2, self.toxicity = regimen_tables(case)
        if not mutation:  # only the wild-type column
            e1, e2 = e1[..., :1], e2[..., :1]
        self._eps1_by_subtype, self._eps2_by_subtype = e1, e2
        self._subtype_p = np.array([p for _, p in case.subtypes])
        self._alleles = strain_alleles(self.n_loci)  # (S, L)
        d = 3 + 3 * self.n_strains
        self.y = np.zeros((self.n, d))
        self.subtype = np.zeros(self.n, dtype=np.int64)
        self.multipliers = np.ones((self.n, len(PATIENT_PARAMS)))
        self.t = np.zeros(self.n, dtype=np.int64)
        self._refresh_params()

    # --- per-patient draws -----------------------------------------------------
    def reset_patients(self, idx: np.ndarray, rngs: list[np.random.Generator]) -> None:
        """Draw new patients at positions ``idx``, each from its own generator."""
        base_x = initial_adams_state()
        for i, rng in zip(np.atleast_1d(idx), rngs, strict=True):
            mult = np.exp(PATIENT_SIGMA * rng.standard_normal(len(PATIENT_PARAMS)))
            x6 = base_x * np.exp(INITIAL_SIGMA * rng.standard_normal(6))
            sub = categorical_one(self._subtype_p, rng.random(), "the case's subtype mix")
            self.multipliers[i] = mult
            self.subtype[i] = sub
            model = self._strain_model(sub)
            x = model.initial_state(x6) if self.mutation else x6
            self.y[i] = np.log(np.maximum(x, integrate.MIN_POPULATION))
            self.t[i] = 0
        self._refresh_params()

    def _mutation_rates(self, sub: int) -> np.ndarray:
        mult = np.asarray(self.case.subtypes[sub][0].mutation_multiplier, dtype=np.float64)
        return np.asarray(self.case.mutation_rates) * mult

    def _strain_model(self, sub: int) -> ResistanceModel:
        return ResistanceModel(
            base=self.case.base, mutation_rates=tuple(self._mutation_rates(sub)), fitness_costs=self.case.fitness_costs
        )

    def _refresh_params(self) -> None:
        mults = {name: self.multipliers[:, k] for k, name in enumerate(PATIENT_PARAMS)}
        self.params = integrate.ParamArrays(self.case.base, mults, n=self.n)
        if self.mutation:
            mu = np.stack([self._mutation_rates(s) for s in range(len(self.case.subtypes))])
            self._Q_by_subtype = mutation_matrix(mu)  # (n_subtypes, S, S)
            self.w = np.tile(strain_fitness(np.asarray(self.case.fitness_costs)), (self.n, 1))
        else:
            self._Q_by_subtype = None
            self.w = np.ones((self.n, 1))

    # --- dynamics ----------------------------------------------------------------
    def state(self, idx: np.ndarray | slice = slice(None)) -> np.ndarray:
        """Populations (cells or copies per mL), shape (k, 3 + 3S) (a fresh array)."""
        return np.exp(self.y[idx])

    def measurements(self, idx: np.ndarray | slice = slice(None)) -> dict[str, np.ndarray]:
        """Unclipped viral load [copies/mL], CD4 [cells/µL] and true resistant fractions (k, L)."""
        x = self.state(idx)
        S = self.n_strains
        V = x[:, 2 + 2 * S : 2 + 3 * S]
        vl = V.sum(axis=1)
        frac = (V @ self._alleles.astype(np.float64)) / vl[:, None] if self.mutation else np.zeros((len(x), len(LOCI)))
        return {
            "viral_load": vl,
            "cd4": (x[:, 0] + x[:, 2 : 2 + S].sum(axis=1)) * ML_PER_UL,
            "resistant_fraction": frac,
        }

    def observe(self, idx: np.ndarray | slice = slice(None)) -> np.ndarray:
        """Box observations, shape (k, 2 + L), float32."""
        x = self.state(idx)
        S = self.n_strains
        V = x[:, 2 + 2 * S : 2 + 3 * S]
        vl = V.sum(axis=1)
        cd4 = (x[:, 0] + x[:, 2 : 2 + S].sum(axis=1)) * ML_PER_UL
        frac = np.zeros((len(x), len(LOCI)))
        if self.mutation:
            frac = (V @ self._alleles.astype(np.float64)) / vl[:, None]
            frac[vl < GENOTYPE_MIN_VL] = 0.0  # the resistance test fails to amplify
        obs = np.column_stack([np.log10(np.maximum(vl, LLOQ)), cd4, frac])
        return np.clip(obs, OBS_LOW, OBS_HIGH).astype(np.float32)

    def step(self, idx: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """Treat patients ``idx`` with regimens ``actions`` for one visit; return rewards."""
        idx = np.asarray(idx, dtype=np.int64)
        actions = np.asarray(actions, dtype=np.int64)
        if np.any(actions < 0) or np.any(actions >= N_REGIMENS):
            raise ValueError(f"actions must lie in [0, {N_REGIMENS})")
        sub = self.subtype[idx]
        eps1 = self._eps1_by_subtype[sub, actions]
        eps2 = self._eps2_by_subtype[sub, actions]
        Q = None if self._Q_by_subtype is None else self._Q_by_subtype[sub]
        y, summary = integrate.advance(self.y[idx], self.params.take(idx), eps1, eps2, Q, self.w[idx], VISIT_DAYS)
        self.y[idx] = y
        self.t[idx] += 1
        r = self.reward
        return (
            -r.viral_load * np.log10(np.maximum(summary.mean_viral_load, 1.0))
            + r.immune * summary.mean_cd4 * ML_PER_UL / 1000.0
            - r.toxicity * self.toxicity[actions]
        )


__all__ = ["HORIZON", "OBS_HIGH", "OBS_LOW", "OBS_NAMES", "Cohort"]
