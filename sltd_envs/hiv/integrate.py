"""Batched fixed-step integrator for many patients at once (the envs' engine).

:meth:`Adams2004.simulate` calls ``scipy.integrate.solve_ivp`` once per patient; the
envs instead advance ``N`` patients together with the second-order, L-stable
Rosenbrock method ROS2 (Verwer, Spee, Blom & Hundsdorfer 1999) on the log-populations,
at a fixed step of :data:`STEP_DAYS` days:

    (I − γ·h·J)·k1 = g(y)
    (I − γ·h·J)·k2 = g(y + h·k1) − 2·k1
    y ← y + h·(3/2·k1 + 1/2·k2),            γ = 1 + 1/√2

ROS2 keeps second order with *any* approximation ``J`` of the Jacobian (it is a
W-method), so ``J`` is a batched finite-difference Jacobian refreshed every
:data:`JACOBIAN_EVERY` steps; its L-stability damps the fast virion dynamics
(``c = 13 /day``) without resolving them. Working in log space keeps every population
positive and finite, and a fixed step makes each patient's trajectory independent of
the batch it is simulated in (one patient alone gives the same numbers as in a batch).
``tests/test_hiv_model.py`` checks it against a tight-tolerance Radau solve.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from sltd_envs.hiv.model import FLOOR_INFLUX, MIN_POPULATION, Adams2004
from sltd_envs.hiv.resistance import multistrain_rhs

STEP_DAYS = 1.0  #: ROS2 step [day]
JACOBIAN_EVERY = 1  #: ROS2 steps between Jacobian refreshes [-]
FIRST_STEP_DAYS = 1.0 / 64  #: first ROS2 step after a change of regimen [day]
_GAMMA = 1.0 + 1.0 / np.sqrt(2.0)
_FD_STEP = 1e-6  #: finite-difference step in log units [-]
_LOG_FLOOR = float(np.log(MIN_POPULATION))
_LOG_CEIL = float(np.log(1e12))  #: no compartment exceeds 1e12 per mL; guards exp overflow


class ParamArrays:
    """Per-patient :class:`Adams2004` parameters as arrays of shape (N, 1, 1).

    Args:
        base: The population's parameters.
        multipliers: Optional ``{name: (N,) array}`` of multiplicative perturbations.
        n: Number of patients (needed when ``multipliers`` is empty).
    """

    def __init__(self, base: Adams2004, multipliers: dict[str, np.ndarray] | None = None, n: int | None = None):
        multipliers = multipliers or {}
        names = [f.name for f in fields(Adams2004)]
        unknown = set(multipliers) - set(names)
        if unknown:
            raise ValueError(f"unknown Adams2004 parameters {sorted(unknown)}")
        if n is None:
            if not multipliers:
                raise ValueError("pass n when there are no multipliers")
            n = len(next(iter(multipliers.values())))
        self.n = int(n)
        self.names = names
        for name in names:
            value = np.full(self.n, getattr(base, name), dtype=np.float64)
            if name in multipliers:
                value = value * np.asarray(multipliers[name], dtype=np.float64).reshape(self.n)
            setattr(self, name, value.reshape(self.n, 1, 1))

    def take(self, idx: np.ndarray) -> ParamArrays:
        """The parameters of the patients ``idx``."""
        out = object.__new__(ParamArrays)
        out.names = self.names
        out.n = len(np.arange(self.n)[idx])
        for name in self.names:
            setattr(out, name, getattr(self, name)[idx])
        return out

    def as_matrix(self) -> np.ndarray:
        """All parameters as an (N, P) array, in :class:`Adams2004` field order."""
        return np.concatenate([getattr(self, n).reshape(self.n, 1) for n in self.names], axis=1)


@dataclass
class VisitSummary:
    """What one call of :func:`advance` reports per patient (arrays of shape (N,))."""

    mean_viral_load: np.ndarray  #: time-averaged total V over the interval [copies/mL]
    mean_cd4: np.ndarray  #: time-averaged T1 + Σ T1*_i over the interval [cells/mL]
    mean_effectors: np.ndarray  #: time-averaged E over the interval [cells/mL]


def _g(y: np.ndarray, p: ParamArrays, eps1, eps2, Q, w) -> np.ndarray:
    """Log-space right-hand side, y of shape (N, K, D)."""
    x = np.exp(y)
    return (multistrain_rhs(x, p, eps1, eps2, Q, w) + FLOOR_INFLUX) / x


def _jacobian(y: np.ndarray, g0: np.ndarray, p: ParamArrays, eps1, eps2, Q, w) -> np.ndarray:
    D = y.shape[-1]
    Y = y[:, None, :] + _FD_STEP * np.eye(D)[None]  # row j perturbs component j
    G = _g(Y, p, eps1, eps2, Q, w)
    return np.swapaxes(G - g0[:, None, :], 1, 2) / _FD_STEP


def step_schedule(days: float, max_step: float = STEP_DAYS, first_step: float = FIRST_STEP_DAYS) -> np.ndarray:
    """Step sizes [day] for one interval: doubling from ``first_step`` up to ``max_step``.

    The short first steps resolve the transient after a change of regimen (virions
    clear within hours); the remaining whole steps cover the rest of the interval.

    Raises:
        ValueError: if ``days`` is not a positive multiple of ``max_step``.
    """
    n_big = int(round(days / max_step))
    if n_big < 1 or abs(n_big * max_step - days) > 1e-9 * days:
        raise ValueError(f"days={days} must be a positive multiple of the step {max_step}")
    ramp = []
    h = first_step
    while h < max_step and sum(ramp) + h <= max_step / 2:
        ramp.append(h)
        h *= 2.0
    # The ramp replaces the first whole step: it covers max_step - last ramp ... exactly.
    rest = max_step - sum(ramp)
    return np.array([*ramp, rest, *([max_step] * (n_big - 1))], dtype=np.float64)


def advance(
    y: np.ndarray,
    p: ParamArrays,
    eps1: np.ndarray,
    eps2: np.ndarray,
    Q: np.ndarray | None,
    w: np.ndarray,
    days: float,
    *,
    max_step: float = STEP_DAYS,
    first_step: float = FIRST_STEP_DAYS,
    jacobian_every: int = JACOBIAN_EVERY,
) -> tuple[np.ndarray, VisitSummary]:
    """Advance ``N`` patients by ``days`` days at constant per-strain efficacies.

    Args:
        y: Log-populations, shape (N, 3 + 3S).
        p: Per-patient parameters (N patients).
        eps1, eps2: Per-strain efficacies, shape (N, S).
        Q: Mutation matrices, shape (N, S, S), or ``None`` for no mutation.
        w: Per-strain fitness, shape (N, S).
        days: Interval length [day]; a whole multiple of ``max_step``.
        max_step: Largest ROS2 step [day].
        first_step: First ROS2 step after the (possible) change of regimen [day].
        jacobian_every: Steps between Jacobian refreshes (it is also refreshed whenever
            the step size changes).

    Returns:
        ``(y_new, summary)``; ``y_new`` is clipped to the population floor and ceiling.
    """
    steps = step_schedule(days, max_step, first_step)
    N, D = y.shape
    S = (D - 3) // 3
    e1, e2 = eps1[:, None, :], eps2[:, None, :]
    Qb = None if Q is None else Q[:, None]
    wb = w[:, None, :]
    y = y[:, None, :].copy()  # (N, 1, D): K = 1 evaluation point per patient
    eye = np.eye(D)[None]

    def totals(y3: np.ndarray) -> np.ndarray:
        x = np.exp(y3[:, 0])
        return np.stack([x[:, 2 + 2 * S : 2 + 3 * S].sum(axis=1), x[:, 0] + x[:, 2 : 2 + S].sum(axis=1), x[:, -1]])

    prev = totals(y)
    acc = np.zeros_like(prev)  # trapezoid rule on the step grid
    M_inv, h_prev, age = None, -1.0, 0
    for h in steps:
        g0 = _g(y, p, e1, e2, Qb, wb)
        if h != h_prev or age >= jacobian_every:
            J = _jacobian(y[:, 0], g0[:, 0], p, e1, e2, Qb, wb)
            M_inv = np.linalg.inv(eye - (_GAMMA * h) * J)
            h_prev, age = h, 0
        age += 1
        k1 = (M_inv @ g0[:, 0, :, None])[..., 0]
        g1 = _g(np.clip(y + h * k1[:, None], _LOG_FLOOR, _LOG_CEIL), p, e1, e2, Qb, wb)
        k2 = (M_inv @ (g1[:, 0] - 2.0 * k1)[..., None])[..., 0]
        y = y + (h * (1.5 * k1 + 0.5 * k2))[:, None]
        np.clip(y, _LOG_FLOOR, _LOG_CEIL, out=y)
        cur = totals(y)
        acc += 0.5 * h * (prev + cur)
        prev = cur
    acc /= days
    summary = VisitSummary(acc[0], acc[1], acc[2])
    return y[:, 0], summary
