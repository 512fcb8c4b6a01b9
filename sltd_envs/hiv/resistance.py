"""Multi-strain extension of :class:`~sltd_envs.hiv.model.Adams2004` with drug resistance.

The virus comes in ``S = 2**L`` strains, one per combination of ``L`` resistance *loci*
(bit ``l`` of a strain's index says whether it carries the resistant allele at locus
``l``; strain 0 is the wild type). Target cells (T1, T2) and immune effectors (E) are
shared; each strain ``i`` has its own infected cells and virions (T1*_i, T2*_i, V_i)::

    a1_j  = (1−ε1_j)·k1·V_j·T1                 infections of T1 by strain j
    a2_j  = (1−f·ε1_j)·k2·V_j·T2               infections of T2 by strain j
    dT1   = λ1 − d1·T1 − Σ_j a1_j
    dT2   = λ2 − d2·T2 − Σ_j a2_j
    dT1*_i = Σ_j a1_j·Q[j,i] − δ·T1*_i − m1·E·T1*_i
    dT2*_i = Σ_j a2_j·Q[j,i] − δ·T2*_i − m2·E·T2*_i
    dV_i  = (1−ε2_i)·w_i·NT·δ·I_i − c·V_i − [(1−ε1_i)·ρ1·k1·T1 + (1−f·ε1_i)·ρ2·k2·T2]·V_i
    dE    = λE + bE·I/(I+Kb)·E − dE·I/(I+Kd)·E − δE·E,   I_i = T1*_i + T2*_i,  I = Σ_i I_i

* **Mutation during infection.** Reverse transcription errs: an infection by strain ``j``
  yields a cell infected by strain ``i`` with probability ``Q[j, i]``, the product over
  loci of ``μ_l`` (allele flipped) or ``1 − μ_l`` (kept). Mutation is symmetric (back
  mutation at the same rate).
* **Fitness costs.** A resistant allele at locus ``l`` multiplies the burst size by
  ``1 − cost_l`` (``w_i`` is the product over the strain's resistant loci); resistant
  strains are therefore rare without drugs and take over under drug pressure.
* **Per-strain efficacy.** ``ε1_i`` and ``ε2_i`` are given per strain (see
  :mod:`sltd_envs.hiv.drugs` for how regimens and resistance alleles set them).

With no loci (one strain) the equations, and the arithmetic, are exactly Adams 2004, and
the state order (T1, T2, T1*, T2*, V, E) is the same; see :func:`state_names` for the
general layout ``(T1, T2, T1*_0..S-1, T2*_0..S-1, V_0..S-1, E)``.

References: Rong, Feng & Perelson 2007 (resistant strains with a fitness cost and
reduced efficacy); Ribeiro & Bonhoeffer 2000 (mutants pre-exist at mutation–selection
balance); Luo, Piovoso & Zurakowski 2009 (mutation graphs over many strains).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sltd_envs.hiv.model import Adams2004, LogSpaceModel, validate_state

DEFAULT_MUTATION_RATE = 3e-5  #: per locus and infection [-] (HIV-1 RT error rate)
DEFAULT_FITNESS_COST = 0.17  #: burst-size reduction per resistant locus [-]


def n_state(n_strains: int) -> int:
    """Length of the state vector with ``n_strains`` strains: T1, T2, E and 3 per strain."""
    return 3 + 3 * n_strains


def state_names(n_strains: int) -> tuple[str, ...]:
    """Compartment names in state order; equal to Adams 2004's for one strain."""
    if n_strains == 1:
        return ("T1", "T2", "T1*", "T2*", "V", "E")
    per = [f"{c}_{i}" for c in ("T1*", "T2*", "V") for i in range(n_strains)]
    return ("T1", "T2", *per, "E")


def strain_alleles(n_loci: int) -> np.ndarray:
    """Boolean matrix ``(S, L)``: strain ``i`` carries the resistant allele at locus ``l``."""
    idx = np.arange(2**n_loci)
    return ((idx[:, None] >> np.arange(n_loci)[None, :]) & 1).astype(bool)


def mutation_matrix(mutation_rates: np.ndarray) -> np.ndarray:
    """``Q[..., j, i]``: P(an infection by strain j yields strain i), rows sum to one.

    Args:
        mutation_rates: per-locus rates, shape (L,) or (N, L) for one set per patient.

    Returns:
        Shape (S, S) or (N, S, S) with ``S = 2**L``.
    """
    mu = np.asarray(mutation_rates, dtype=np.float64)
    alleles = strain_alleles(mu.shape[-1])
    differs = alleles[:, None, :] != alleles[None, :, :]  # (S, S, L)
    mu = mu[..., None, None, :]
    return np.prod(np.where(differs, mu, 1.0 - mu), axis=-1)


def strain_fitness(fitness_costs: np.ndarray) -> np.ndarray:
    """Relative burst size ``w_i`` of each strain, shape (S,) (or (N, S))."""
    cost = np.asarray(fitness_costs, dtype=np.float64)
    alleles = strain_alleles(cost.shape[-1])
    return np.prod(np.where(alleles, 1.0 - cost[..., None, :], 1.0), axis=-1)


def multistrain_rhs(
    x: np.ndarray, p: Any, eps1: np.ndarray, eps2: np.ndarray, Q: np.ndarray | None, w: np.ndarray
) -> np.ndarray:
    """Vectorized right-hand side [per day] over any leading batch dimensions.

    Args:
        x: States, shape (..., 3 + 3S).
        p: Object with the :class:`Adams2004` fields as floats or arrays broadcastable
            to ``x[..., :1]``.
        eps1, eps2: Per-strain efficacies broadcastable to ``(..., S)``.
        Q: Mutation matrix broadcastable to ``(..., S, S)``, or ``None`` for none.
        w: Per-strain fitness broadcastable to ``(..., S)``.

    Returns:
        ``dx/dt``, same shape as ``x``.
    """
    S = (x.shape[-1] - 3) // 3
    T1, T2 = x[..., 0:1], x[..., 1:2]
    T1s, T2s, V = x[..., 2 : 2 + S], x[..., 2 + S : 2 + 2 * S], x[..., 2 + 2 * S : 2 + 3 * S]
    E = x[..., 2 + 3 * S :]
    # Same operation order as model._adams_rhs, so one strain reproduces it bit for bit.
    a1 = (1.0 - eps1) * p.k1 * V * T1
    a2 = (1.0 - p.f * eps1) * p.k2 * V * T2
    if Q is None:
        new1, new2 = a1, a2
    else:
        new1 = (a1[..., None, :] @ Q)[..., 0, :]
        new2 = (a2[..., None, :] @ Q)[..., 0, :]
    Ii = T1s + T2s
    infected = Ii.sum(axis=-1, keepdims=True) if S > 1 else Ii
    dT1 = p.lambda1 - p.d1 * T1 - (a1.sum(axis=-1, keepdims=True) if S > 1 else a1)
    dT2 = p.lambda2 - p.d2 * T2 - (a2.sum(axis=-1, keepdims=True) if S > 1 else a2)
    dT1s = new1 - p.delta * T1s - p.m1 * E * T1s
    dT2s = new2 - p.delta * T2s - p.m2 * E * T2s
    dV = (
        (1.0 - eps2) * w * p.NT * p.delta * Ii
        - p.c * V
        - ((1.0 - eps1) * p.rho1 * p.k1 * T1 + (1.0 - p.f * eps1) * p.rho2 * p.k2 * T2) * V
    )
    dE = p.lambdaE + p.bE * infected / (infected + p.Kb) * E - p.dE * infected / (infected + p.Kd) * E - p.deltaE * E
    return np.concatenate([dT1, dT2, dT1s, dT2s, dV, dE], axis=-1)


@dataclass(frozen=True)
class ResistanceModel(LogSpaceModel):
    """Adams 2004 with ``L`` resistance loci, mutation and fitness costs.

    Attributes:
        base: The Adams 2004 parameters shared by every strain.
        mutation_rates: Per-locus probability that one infection flips the allele [-].
        fitness_costs: Per-locus burst-size reduction of the resistant allele, in [0, 1).

    Example:
        >>> import numpy as np
        >>> from sltd_envs.hiv import Adams2004, ResistanceModel, UNHEALTHY_STATE
        >>> one = ResistanceModel(mutation_rates=(), fitness_costs=())
        >>> np.array_equal(one.rhs(UNHEALTHY_STATE, 0.7, 0.3), Adams2004().rhs(UNHEALTHY_STATE, 0.7, 0.3))
        True
        >>> two_loci = ResistanceModel()
        >>> two_loci.n_strains, two_loci.initial_state(UNHEALTHY_STATE).shape
        (4, (15,))
    """

    base: Adams2004 = field(default_factory=Adams2004)
    mutation_rates: tuple[float, ...] = (DEFAULT_MUTATION_RATE, DEFAULT_MUTATION_RATE)
    fitness_costs: tuple[float, ...] = (DEFAULT_FITNESS_COST, DEFAULT_FITNESS_COST)

    def __post_init__(self) -> None:
        if not isinstance(self.base, Adams2004):
            raise TypeError(f"base must be an Adams2004, got {type(self.base).__name__}")
        mu = np.asarray(self.mutation_rates, dtype=np.float64)
        cost = np.asarray(self.fitness_costs, dtype=np.float64)
        if mu.ndim != 1 or cost.shape != mu.shape:
            raise ValueError(
                f"mutation_rates and fitness_costs need one entry per locus, got {mu.shape} and {cost.shape}"
            )
        if np.any(~np.isfinite(mu)) or np.any(mu < 0) or np.any(mu > 0.5):
            raise ValueError(f"mutation_rates must lie in [0, 0.5], got {self.mutation_rates}")
        if np.any(~np.isfinite(cost)) or np.any(cost < 0) or np.any(cost >= 1):
            raise ValueError(f"fitness_costs must lie in [0, 1), got {self.fitness_costs}")
        object.__setattr__(self, "mutation_rates", tuple(float(v) for v in mu))
        object.__setattr__(self, "fitness_costs", tuple(float(v) for v in cost))

    @property
    def n_loci(self) -> int:
        """Number of resistance loci L."""
        return len(self.mutation_rates)

    @property
    def n_strains(self) -> int:
        """Number of strains S = 2**L."""
        return 2**self.n_loci

    @property
    def n_state(self) -> int:
        """Length of the state vector, 3 + 3S."""
        return n_state(self.n_strains)

    @property
    def state_names(self) -> tuple[str, ...]:
        """Compartment names in state order."""
        return state_names(self.n_strains)

    def mutation_matrix(self) -> np.ndarray:
        """``Q[j, i]``, shape (S, S)."""
        return mutation_matrix(np.asarray(self.mutation_rates))

    def fitness(self) -> np.ndarray:
        """Relative burst size per strain, shape (S,)."""
        return strain_fitness(np.asarray(self.fitness_costs))

    def _efficacies(self, eps1: Any, eps2: Any) -> tuple[np.ndarray, np.ndarray]:
        out = []
        for name, eps in (("eps1", eps1), ("eps2", eps2)):
            e = (
                np.broadcast_to(np.asarray(eps, dtype=np.float64), (self.n_strains,))
                if np.ndim(eps) == 0
                else (np.asarray(eps, dtype=np.float64))
            )
            if e.shape != (self.n_strains,):
                raise ValueError(f"{name} needs one efficacy per strain, shape ({self.n_strains},), got {e.shape}")
            if np.any(~np.isfinite(e)) or np.any(e < 0) or np.any(e > 1):
                raise ValueError(f"{name} must lie in [0, 1], got {e}")
            out.append(e)
        return out[0], out[1]

    def derivative(self, eps1: Any, eps2: Any) -> Callable[[np.ndarray], np.ndarray]:
        """Check the per-strain (or scalar) efficacies and return ``x -> dx/dt`` [per day]."""
        e1, e2 = self._efficacies(eps1, eps2)
        Q = self.mutation_matrix() if self.n_strains > 1 else None
        w = self.fitness()
        return lambda x: multistrain_rhs(x, self.base, e1, e2, Q, w)

    def initial_state(self, adams_state: np.ndarray) -> np.ndarray:
        """Spread an Adams 2004 state over the strains at mutation–selection balance.

        Each locus carries the resistant allele with frequency ``μ_l / cost_l`` (capped
        at 0.5), independently across loci, as in Ribeiro & Bonhoeffer 2000.

        Args:
            adams_state: (T1, T2, T1*, T2*, V, E), shape (6,).

        Returns:
            The multi-strain state, shape (3 + 3S,).
        """
        x = validate_state(adams_state, 6, name="adams_state")
        mu, cost = np.asarray(self.mutation_rates), np.asarray(self.fitness_costs)
        q = np.where(cost > 0, np.minimum(mu / np.where(cost > 0, cost, 1.0), 0.5), np.where(mu > 0, 0.5, 0.0))
        alleles = strain_alleles(self.n_loci)
        freq = np.prod(np.where(alleles, q, 1.0 - q), axis=-1)  # (S,)
        return np.concatenate([x[:2], x[2] * freq, x[3] * freq, x[4] * freq, x[5:]])
