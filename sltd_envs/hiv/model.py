"""The six-compartment HIV model of Adams, Banks, Kwon & Tran (2004), with no Gymnasium.

"Dynamic multidrug therapies for HIV: optimal and STI control approaches", Mathematical
Biosciences and Engineering 1(2), 2004. With ``I = T1* + T2*``::

    dT1  = λ1 − d1·T1 − (1−ε1)·k1·V·T1
    dT2  = λ2 − d2·T2 − (1−f·ε1)·k2·V·T2
    dT1* = (1−ε1)·k1·V·T1 − δ·T1* − m1·E·T1*
    dT2* = (1−f·ε1)·k2·V·T2 − δ·T2* − m2·E·T2*
    dV   = (1−ε2)·NT·δ·I − c·V − [(1−ε1)·ρ1·k1·T1 + (1−f·ε1)·ρ2·k2·T2]·V
    dE   = λE + bE·I/(I+Kb)·E − dE·I/(I+Kd)·E − δE·E

The state order is always :data:`STATE_NAMES` = (T1, T2, T1*, T2*, V, E): T1 are CD4+ T
cells, T2 macrophages (both in cells/mL), the starred compartments their infected
counterparts, V free virions (copies/mL) and E cytotoxic effector cells (cells/mL); time
is in days. ``ε1`` is the reverse-transcriptase-inhibitor (RTI) efficacy, at most 0.7,
and ``ε2`` the protease-inhibitor (PI) efficacy, at most 0.3.

The system is stiff (populations span 1e-4 to 1e6 and the virion clearance rate
``c = 13 /day`` is 1000 times faster than the T-cell turnover), so :meth:`Adams2004.simulate`
integrates the logarithms of the populations with LSODA at ``rtol = 1e-8`` and
``atol = 1e-10`` (log units, i.e. relative error in the populations). The logarithm
keeps every population positive. So that an extinct compartment (a virus suppressed for
years) stays finite in log space, every compartment receives a floor influx of
:data:`MIN_POPULATION` per day, far below one cell in the whole body; it moves populations
above 1e-6 by less than one part in a million.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any, ClassVar

import numpy as np
from scipy.integrate import solve_ivp

#: Names of the six compartments, in state order.
STATE_NAMES: tuple[str, ...] = ("T1", "T2", "T1*", "T2*", "V", "E")
N_COMPARTMENTS = len(STATE_NAMES)
IDX_T1, IDX_T2, IDX_T1S, IDX_T2S, IDX_V, IDX_E = range(N_COMPARTMENTS)

EPS1_MAX = 0.7  #: full RTI efficacy ε1 [-]
EPS2_MAX = 0.3  #: full PI efficacy ε2 [-]

#: Populations below this are treated as this value when integrating in log space
#: [cells/mL or copies/mL]; far below one cell in the whole body.
MIN_POPULATION = 1e-12

#: Influx added to every compartment by the log-space integrators [per mL per day]; see
#: the module docstring.
FLOOR_INFLUX = MIN_POPULATION

#: Solver settings of :meth:`Adams2004.simulate` (log-space state, so relative errors).
SIMULATE_METHOD = "LSODA"
SIMULATE_RTOL = 1e-8
SIMULATE_ATOL = 1e-10

#: The untreated, chronically infected equilibrium of Adams et al. 2004, in state order.
UNHEALTHY_STATE = np.array([163573.0, 5.0, 11945.0, 46.0, 63919.0, 24.0])
#: The immune-controlled ("healthy") equilibrium of Adams et al. 2004, in state order.
HEALTHY_STATE = np.array([967839.0, 621.0, 76.0, 6.0, 415.0, 353108.0])
#: An early-infection state (Adams et al. 2004), in state order.
EARLY_INFECTION_STATE = np.array([1e6, 3198.0, 1e-4, 1e-4, 1.0, 10.0])


class LogSpaceModel:
    """The ``rhs`` and log-space ``simulate`` shared by :class:`Adams2004` and its resistance extension.

    A subclass gives ``n_state`` and :meth:`derivative`.
    """

    n_state: int

    def derivative(self, eps1: Any, eps2: Any) -> Callable[[np.ndarray], np.ndarray]:
        """Check the efficacies and return ``x -> dx/dt`` [per day] at those efficacies."""
        raise NotImplementedError

    def rhs(self, state: np.ndarray, eps1: Any, eps2: Any) -> np.ndarray:
        """Time derivative of the state, in state order [per day].

        Args:
            state: The state, shape (n_state,) or (..., n_state).
            eps1: RTI efficacy in [0, 1] (the model's full efficacy is 0.7); for the
                resistance model one scalar for all strains or one per strain, shape (S,).
            eps2: PI efficacy in [0, 1] (the model's full efficacy is 0.3); likewise.

        Returns:
            The derivatives, same shape as ``state``.
        """
        x = validate_state(state, self.n_state, allow_batch=True)
        return self.derivative(eps1, eps2)(x)

    def simulate(
        self,
        state: np.ndarray,
        eps1: Any,
        eps2: Any,
        days: float,
        *,
        t_eval: np.ndarray | None = None,
        rtol: float = SIMULATE_RTOL,
        atol: float = SIMULATE_ATOL,
        method: str = SIMULATE_METHOD,
    ) -> np.ndarray:
        """Integrate ``days`` days at constant efficacies.

        The log-populations are integrated (so the result is positive and finite);
        compartments at zero start at :data:`MIN_POPULATION`.

        Args:
            state: Initial state, shape (n_state,), all >= 0.
            eps1: RTI efficacy, as in :meth:`rhs`.
            eps2: PI efficacy, as in :meth:`rhs`.
            days: Duration [day], > 0.
            t_eval: Optional times in ``[0, days]`` at which to report the state.
            rtol: Relative tolerance of the log-space solve.
            atol: Absolute tolerance of the log-space solve.
            method: Any ``scipy.integrate.solve_ivp`` method.

        Returns:
            The state after ``days`` days, shape (n_state,), or shape (len(t_eval), n_state).

        Raises:
            ValueError: for a malformed or negative state, bad efficacies, a non-positive
                duration, or a failed solve.
        """
        x0 = validate_state(state, self.n_state)
        rhs = self.derivative(eps1, eps2)
        days = float(days)
        if not np.isfinite(days) or days <= 0:
            raise ValueError(f"days must be a positive number, got {days!r}")
        y0 = np.log(np.maximum(x0, MIN_POPULATION))

        def f(_t: float, y: np.ndarray) -> np.ndarray:
            x = np.exp(y)
            return (rhs(x) + FLOOR_INFLUX) / x

        sol = solve_ivp(f, (0.0, days), y0, method=method, rtol=rtol, atol=atol, t_eval=t_eval)
        if not sol.success:
            raise ValueError(f"the ODE solve failed: {sol.message}")
        out = np.exp(sol.y[:, -1] if t_eval is None else sol.y.T)
        if not np.all(np.isfinite(out)):
            raise ValueError("the ODE solve produced a non-finite population")
        return out


@dataclass(frozen=True)
class Adams2004(LogSpaceModel):
    """Parameters of the Adams et al. 2004 model, and its right-hand side.

    Attributes:
        lambda1: T1 production rate [cells/(mL·day)].
        d1: T1 death rate [1/day].
        k1: T1 infection rate [mL/(copies·day)].
        m1: Immune-induced clearance of T1* [mL/(cells·day)].
        rho1: Virions consumed per T1 infection [copies/cell].
        lambda2: T2 production rate [cells/(mL·day)].
        d2: T2 death rate [1/day].
        k2: T2 infection rate [mL/(copies·day)].
        f: Relative RTI efficacy in T2 (macrophages) [-].
        m2: Immune-induced clearance of T2* [mL/(cells·day)].
        rho2: Virions consumed per T2 infection [copies/cell].
        delta: Death rate of infected cells [1/day].
        NT: Virions produced per infected cell [copies/cell].
        c: Virion clearance rate [1/day].
        lambdaE: Effector production rate [cells/(mL·day)].
        bE: Maximal effector birth rate [1/day].
        Kb: Saturation constant of effector birth [cells/mL].
        dE: Maximal effector death rate [1/day].
        Kd: Saturation constant of effector death [cells/mL].
        deltaE: Natural effector death rate [1/day].

    Example:
        >>> from sltd_envs.hiv import Adams2004, UNHEALTHY_STATE
        >>> model = Adams2004()
        >>> bool(abs(model.rhs(UNHEALTHY_STATE, 0.0, 0.0)[0]) < 50.0)  # near equilibrium
        True
        >>> model.simulate(UNHEALTHY_STATE, 0.7, 0.3, days=5.0).shape
        (6,)
    """

    n_state: ClassVar[int] = N_COMPARTMENTS

    lambda1: float = 1e4
    d1: float = 0.01
    k1: float = 8e-7
    m1: float = 1e-5
    rho1: float = 1.0
    lambda2: float = 31.98
    d2: float = 0.01
    k2: float = 1e-4
    f: float = 0.34
    m2: float = 1e-5
    rho2: float = 1.0
    delta: float = 0.7
    NT: float = 100.0
    c: float = 13.0
    lambdaE: float = 1.0
    bE: float = 0.3
    Kb: float = 100.0
    dE: float = 0.25
    Kd: float = 500.0
    deltaE: float = 0.1

    def __post_init__(self) -> None:
        for name, value in asdict(self).items():
            if not np.isfinite(value) or value < 0:
                raise ValueError(f"Adams2004 parameter {name} must be finite and >= 0, got {value!r}")

    def derivative(self, eps1: float, eps2: float) -> Callable[[np.ndarray], np.ndarray]:
        """Check the scalar efficacies and return ``x -> dx/dt`` [per day]; see :meth:`rhs`."""
        eps1, eps2 = _check_efficacy(eps1, "eps1"), _check_efficacy(eps2, "eps2")
        return lambda x: _adams_rhs(self, x, eps1, eps2)


def _adams_rhs(p: Adams2004, x: np.ndarray, eps1: float, eps2: float) -> np.ndarray:
    T1, T2, T1s, T2s, V, E = np.moveaxis(x, -1, 0)
    # The operation order here is mirrored in resistance.py so that the one-strain
    # extension reproduces these numbers bit for bit.
    inf1 = (1.0 - eps1) * p.k1 * V * T1
    inf2 = (1.0 - p.f * eps1) * p.k2 * V * T2
    infected = T1s + T2s
    out = np.empty_like(x)
    out[..., IDX_T1] = p.lambda1 - p.d1 * T1 - inf1
    out[..., IDX_T2] = p.lambda2 - p.d2 * T2 - inf2
    out[..., IDX_T1S] = inf1 - p.delta * T1s - p.m1 * E * T1s
    out[..., IDX_T2S] = inf2 - p.delta * T2s - p.m2 * E * T2s
    out[..., IDX_V] = (
        (1.0 - eps2) * p.NT * p.delta * infected
        - p.c * V
        - ((1.0 - eps1) * p.rho1 * p.k1 * T1 + (1.0 - p.f * eps1) * p.rho2 * p.k2 * T2) * V
    )
    out[..., IDX_E] = (
        p.lambdaE + p.bE * infected / (infected + p.Kb) * E - p.dE * infected / (infected + p.Kd) * E - p.deltaE * E
    )
    return out


def validate_state(state: np.ndarray, n: int, *, allow_batch: bool = False, name: str = "state") -> np.ndarray:
    """Return ``state`` as a float array after checking its shape and values.

    Raises:
        ValueError: if the shape is not (n,) (or (..., n) with ``allow_batch``), or any
            entry is NaN, infinite or negative.
    """
    try:
        x = np.asarray(state, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name} must be numeric with {n} compartments: {err}") from err
    if x.ndim == 0 or x.shape[-1] != n or (x.ndim > 1 and not allow_batch):
        raise ValueError(f"{name} must have shape ({n},){' or (..., n)' if allow_batch else ''}, got {x.shape}")
    if not np.all(np.isfinite(x)):
        raise ValueError(f"{name} contains NaN or inf: {x}")
    if np.any(x < 0):
        bad = np.flatnonzero(np.any(x.reshape(-1, n) < 0, axis=0))
        raise ValueError(f"{name} has a negative compartment (index {bad.tolist()}); populations must be >= 0")
    return x


def _check_efficacy(eps: float, name: str) -> float:
    value = float(eps)
    if not 0.0 <= value <= 1.0:
        raise ValueError(f"{name} must lie in [0, 1], got {eps!r}")
    return value
