"""Batched adaptive Rosenbrock integrator for many patients at once (the envs' engine).

:meth:`Adams2004.simulate` calls ``scipy.integrate.solve_ivp`` once per patient; the
envs instead advance ``N`` patients together with the Rosenbrock 2(3) pair of
Shampine & Reichelt 1997 (MATLAB's ``ode23s``) on the log-populations ``y = log x``::

    W  = I − d·h·J,                           d = 1 / (2 + √2)
    k1 = W⁻¹ g(y)
    k2 = W⁻¹ (g(y + h/2·k1) − k1) + k1
    y⁺ = y + h·k2                             (second order, L-stable)
    k3 = W⁻¹ (g(y⁺) − e32·(k2 − g(y + h/2·k1)) − 2·(k1 − g(y))),   e32 = 6 + √2
    err = h/6 · (k1 − 2·k2 + k3)              (third-order error estimate)

``J`` is the *analytic* Jacobian of the log-space right-hand side (:func:`log_jacobian`),
one batched inverse per step serves the three stages, and the L-stability damps the fast
virion clearance (``c = 13 /day``) without resolving it.

Every patient has its own step size, chosen from its own error estimate
(``max |err| ≤`` :data:`TOL` in log units, i.e. a relative error in the populations),
so a patient's trajectory does not depend on the batch it is simulated in: one patient
alone gives the same numbers as inside a batch of 1000. A regimen change restarts at
:data:`FIRST_STEP_DAYS` (the virions re-equilibrate within hours); steps never exceed
:data:`MAX_STEP_DAYS`. Working in log space keeps every population positive and finite.
``tests/test_hiv_model.py`` checks the engine against a tight-tolerance LSODA solve.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from sltd_envs.hiv import _numba_engine
from sltd_envs.hiv.model import FLOOR_INFLUX, MIN_POPULATION, Adams2004
from sltd_envs.hiv.resistance import multistrain_rhs

TOL = 1e-2  #: local error tolerance per step [log units, i.e. relative]
MAX_STEP_DAYS = 20.0  #: largest step [day]; also bounds the quadrature of the visit means
FIRST_STEP_DAYS = 1.0 / 32  #: first step after a change of regimen [day]
MAX_STEPS = 5000  #: safety bound on steps per patient and visit [-]
ENGINES = ("numba", "numpy")
#: Default engine of :func:`advance`: the compiled loop when numba is installed.
ENGINE = "numba" if _numba_engine.HAVE_NUMBA else "numpy"
_D = 1.0 / (2.0 + np.sqrt(2.0))
_E32 = 6.0 + np.sqrt(2.0)
_LOG_FLOOR = float(np.log(MIN_POPULATION))
_LOG_CEIL = float(np.log(1e12))  #: no compartment exceeds 1e12 per mL; guards exp overflow


class ParamArrays:
    """Per-patient :class:`Adams2004` parameters as arrays of shape (N, 1).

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
            setattr(self, name, value.reshape(self.n, 1))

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
    n_steps: np.ndarray  #: accepted steps per patient [-]


def log_rhs(y: np.ndarray, p: ParamArrays, eps1, eps2, Q, w) -> np.ndarray:
    """Log-space right-hand side ``g(y) = (f(e^y) + floor) / e^y`` [per day], y of shape (N, D)."""
    x = np.exp(y)
    return (multistrain_rhs(x, p, eps1, eps2, Q, w) + FLOOR_INFLUX) / x


def _jacobian_pattern(S: int) -> np.ndarray:
    """Flat indices ``i·D + j`` of the structural non-zeros of ``∂f/∂x``, in :func:`_jacobian_values` order."""
    D = 3 + 3 * S
    iT1, iT2, iE = 0, 1, D - 1
    s1, s2, sv = np.arange(2, 2 + S), np.arange(2 + S, 2 + 2 * S), np.arange(2 + 2 * S, 2 + 3 * S)
    one = np.zeros(S, dtype=np.int64)
    rows = [
        [iT1],
        [iT2],
        iT1 + one,
        iT2 + one,
        s1,
        s2,
        np.repeat(s1, S),
        np.repeat(s2, S),
        s1,
        s2,
        s1,
        s2,
        sv,
        sv,
        sv,
        sv,
        sv,
        [iE],
        iE + one,
        iE + one,
    ]
    cols = [
        [iT1],
        [iT2],
        sv,
        sv,
        iT1 + one,
        iT2 + one,
        np.tile(sv, S),
        np.tile(sv, S),
        s1,
        s2,
        iE + one,
        iE + one,
        s1,
        s2,
        sv,
        iT1 + one,
        iT2 + one,
        [iE],
        s1,
        s2,
    ]
    return np.concatenate(rows) * D + np.concatenate(cols)


_PATTERNS: dict[int, np.ndarray] = {}


def _rhs_and_jacobian(y: np.ndarray, p: ParamArrays, eps1, eps2, Q, w) -> tuple[np.ndarray, np.ndarray]:
    """``log_rhs(y)`` and its analytic Jacobian ``diag(1/x)·∂f/∂x·diag(x) − diag(g)``.

    One fused pass with a single scatter of the ``3 + 15S + 2S²`` structural non-zeros:
    at one patient, numpy's per-call overhead, not arithmetic, sets the cost.
    """
    x = np.exp(y)
    N, D = x.shape
    S = (D - 3) // 3
    T1, T2, E = x[:, 0:1], x[:, 1:2], x[:, D - 1 :]
    T1s, T2s, V = x[:, 2 : 2 + S], x[:, 2 + S : 2 + 2 * S], x[:, 2 + 2 * S : 2 + 3 * S]
    r1 = (1.0 - eps1) * p.k1  # (N, S) infection rate constants per strain
    r2 = (1.0 - p.f * eps1) * p.k2
    r1V, r2V = r1 * V, r2 * V
    if Q is None:
        Qm = np.broadcast_to(np.eye(S), (N, S, S))
    else:
        Qm = Q
    # new1[i] = Σ_j r1V_j·T1·Q[j, i]
    q1 = (r1V[:, None, :] @ Qm)[:, 0, :]
    q2 = (r2V[:, None, :] @ Qm)[:, 0, :]
    kill1, kill2 = p.delta + p.m1 * E, p.delta + p.m2 * E
    burst = (1.0 - eps2) * w * p.NT * p.delta
    absorb = (1.0 - eps1) * p.rho1 * p.k1 * T1 + (1.0 - p.f * eps1) * p.rho2 * p.k2 * T2
    Ii = T1s + T2s
    infected = Ii.sum(axis=1, keepdims=True)
    sat_b, sat_d = infected / (infected + p.Kb), infected / (infected + p.Kd)
    f = np.concatenate(
        [
            p.lambda1 - p.d1 * T1 - r1V.sum(axis=1, keepdims=True) * T1,
            p.lambda2 - p.d2 * T2 - r2V.sum(axis=1, keepdims=True) * T2,
            q1 * T1 - kill1 * T1s,
            q2 * T2 - kill2 * T2s,
            burst * Ii - p.c * V - absorb * V,
            p.lambdaE + (p.bE * sat_b - p.dE * sat_d) * E - p.deltaE * E,
        ],
        axis=1,
    )
    g = (f + FLOOR_INFLUX) / x
    dI = (p.bE * p.Kb / (infected + p.Kb) ** 2 - p.dE * p.Kd / (infected + p.Kd) ** 2) * E
    QT1 = np.swapaxes(r1[:, :, None] * T1[:, :, None] * Qm, 1, 2).reshape(N, S * S)
    QT2 = np.swapaxes(r2[:, :, None] * T2[:, :, None] * Qm, 1, 2).reshape(N, S * S)
    one_s = np.ones((N, S))
    values = np.concatenate(
        [
            -p.d1 - r1V.sum(axis=1, keepdims=True),
            -p.d2 - r2V.sum(axis=1, keepdims=True),
            -r1 * T1,
            -r2 * T2,
            q1,
            q2,
            QT1,
            QT2,
            -kill1 * one_s,
            -kill2 * one_s,
            -p.m1 * T1s,
            -p.m2 * T2s,
            burst * one_s,
            burst * one_s,
            -p.c - absorb,
            -(1.0 - eps1) * p.rho1 * p.k1 * V,
            -(1.0 - p.f * eps1) * p.rho2 * p.k2 * V,
            p.bE * sat_b - p.dE * sat_d - p.deltaE,
            dI * one_s,
            dI * one_s,
        ],
        axis=1,
    )
    pattern = _PATTERNS.get(S)
    if pattern is None:
        pattern = _PATTERNS[S] = _jacobian_pattern(S)
    J = np.zeros((N, D * D))
    J[:, pattern] = values
    J = J.reshape(N, D, D) * (x[:, None, :] / x[:, :, None])
    diag = np.arange(D)
    J[:, diag, diag] -= g
    return g, J


def log_jacobian(y: np.ndarray, p: ParamArrays, eps1, eps2, Q, w) -> np.ndarray:
    """Analytic Jacobian of :func:`log_rhs` [per day], shape (N, D, D)."""
    return _rhs_and_jacobian(y, p, eps1, eps2, Q, w)[1]


def _log_mean(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Mean over a step of a quantity that moves exponentially from ``a`` to ``b`` (> 0).

    Exact for exponential growth or decay, which is how viral loads move; the trapezoid
    rule would overstate a 1000-fold drop within one step by a factor of about 70.
    """
    la, lb = np.log(a), np.log(b)
    diff = lb - la
    small = np.abs(diff) < 1e-6
    safe = np.where(small, 1.0, diff)
    return np.where(small, 0.5 * (a + b), (b - a) / safe)


def _totals(y: np.ndarray, S: int) -> np.ndarray:
    """(N, 3): total viral load, CD4 (T1 + Σ T1*_i) and effectors."""
    x = np.exp(y)
    return np.stack([x[:, 2 + 2 * S : 2 + 3 * S].sum(axis=1), x[:, 0] + x[:, 2 : 2 + S].sum(axis=1), x[:, -1]], 1)


def _advance_numba(y, p, eps1, eps2, Q, w, days, tol, max_step, first_step) -> tuple[np.ndarray, VisitSummary]:
    N, D = y.shape
    S = (D - 3) // 3
    # Writable C-contiguous float64 everywhere: numba compiles one specialization per
    # array type, and read-only broadcast views would be another type.
    as_float = lambda a, shape: np.require(np.broadcast_to(np.asarray(a, np.float64), shape), None, "CW")  # noqa: E731
    Qm = np.broadcast_to(np.eye(S), (N, S, S)) if Q is None else Q
    acc = np.zeros((N, 3))
    n_steps = np.zeros(N, dtype=np.int64)
    failed = _numba_engine.advance_kernel(
        y,
        np.ascontiguousarray(p.as_matrix()),
        as_float(eps1, (N, S)),
        as_float(eps2, (N, S)),
        as_float(Qm, (N, S, S)),
        as_float(w, (N, S)),
        days,
        float(tol),
        float(max_step),
        float(first_step),
        MAX_STEPS,
        acc,
        n_steps,
    )
    if failed:
        raise RuntimeError(f"the HIV integrator needed more than {MAX_STEPS} steps for one visit")
    return y, VisitSummary(acc[:, 0], acc[:, 1], acc[:, 2], n_steps)


def advance(
    y: np.ndarray,
    p: ParamArrays,
    eps1: np.ndarray,
    eps2: np.ndarray,
    Q: np.ndarray | None,
    w: np.ndarray,
    days: float,
    *,
    tol: float = TOL,
    max_step: float = MAX_STEP_DAYS,
    first_step: float = FIRST_STEP_DAYS,
    engine: str | None = None,
) -> tuple[np.ndarray, VisitSummary]:
    """Advance ``N`` patients by ``days`` days at constant per-strain efficacies.

    Args:
        y: Log-populations, shape (N, 3 + 3S).
        p: Per-patient parameters (N patients).
        eps1, eps2: Per-strain efficacies, shape (N, S).
        Q: Mutation matrices, shape (N, S, S), or ``None`` for no mutation.
        w: Per-strain fitness, shape (N, S).
        days: Interval length [day], > 0.
        tol: Local error tolerance per step [log units].
        max_step: Largest step [day].
        first_step: First step of the interval [day].
        engine: ``"numba"`` (the compiled per-patient loop of
            :mod:`sltd_envs.hiv._numba_engine`, about ten times faster), ``"numpy"``
            (batched arrays), or ``None`` for :data:`ENGINE` (numba when installed).

    Returns:
        ``(y_new, summary)``; ``y_new`` is clipped to the population floor and ceiling.

    Raises:
        ValueError: for a non-positive ``days`` or ``tol``, or an unknown ``engine``.
        RuntimeError: if a patient needs more than :data:`MAX_STEPS` steps.
    """
    days = float(days)
    if not np.isfinite(days) or days <= 0:
        raise ValueError(f"days must be a positive number, got {days!r}")
    if not tol > 0:
        raise ValueError(f"tol must be > 0, got {tol!r}")
    engine = ENGINE if engine is None else engine
    if engine not in ENGINES:
        raise ValueError(f"engine must be one of {ENGINES}, got {engine!r}")
    if engine == "numba" and not _numba_engine.HAVE_NUMBA:
        raise ValueError("engine='numba' needs numba: pip install 'sltd[fast]'")
    y = np.clip(np.array(y, dtype=np.float64), _LOG_FLOOR, _LOG_CEIL)
    N, D = y.shape
    S = (D - 3) // 3
    if engine == "numba":
        return _advance_numba(y, p, eps1, eps2, Q, w, days, tol, max_step, first_step)
    t = np.zeros(N)
    h = np.full(N, min(first_step, days))
    acc = np.zeros((N, 3))
    prev = _totals(y, S)
    n_steps = np.zeros(N, dtype=np.int64)
    g0_all, J_all = _rhs_and_jacobian(y, p, eps1, eps2, Q, w)
    for _ in range(MAX_STEPS * 2):
        act = np.flatnonzero(t < days * (1.0 - 1e-12))
        if act.size == 0:
            break
        full = act.size == N
        # Work on the unfinished patients only; with all of them, skip the copies.
        ya, ga, J = (y, g0_all, J_all) if full else (y[act], g0_all[act], J_all[act])
        pa = p if full else p.take(act)
        e1, e2, wa = (eps1, eps2, w) if full else (eps1[act], eps2[act], w[act])
        Qa = None if Q is None else (Q if full else Q[act])
        ha = np.minimum(h[act], days - t[act])[:, None]
        W_inv = np.linalg.inv(np.eye(D) - (_D * ha)[:, :, None] * J)

        def solve(b: np.ndarray, W_inv: np.ndarray = W_inv) -> np.ndarray:
            return (W_inv @ b[:, :, None])[:, :, 0]

        k1 = solve(ga)
        f1 = log_rhs(np.clip(ya + 0.5 * ha * k1, _LOG_FLOOR, _LOG_CEIL), pa, e1, e2, Qa, wa)
        k2 = solve(f1 - k1) + k1
        y_new = np.clip(ya + ha * k2, _LOG_FLOOR, _LOG_CEIL)
        # FSAL: the end-point derivative and Jacobian start the next step when accepted.
        g_new, J_new = _rhs_and_jacobian(y_new, pa, e1, e2, Qa, wa)
        k3 = solve(g_new - _E32 * (k2 - f1) - 2.0 * (k1 - ga))
        # Log errors are relative errors, so every compartment, however small, counts:
        # the rare resistant strains set the timing of virologic failure.
        err = np.abs(ha / 6.0 * (k1 - 2.0 * k2 + k3)).max(axis=1) / tol
        err = np.where(np.isfinite(err), err, np.inf)
        ok = err <= 1.0
        # Standard controller for an order-2 method with an order-3 estimate.
        factor = np.clip(0.8 * np.maximum(err, 1e-10) ** (-1.0 / 3.0), 0.2, 4.0)
        factor = np.where(np.isfinite(factor), factor, 0.2)
        acc_idx = act[ok]
        if acc_idx.size:
            cur = _totals(y_new[ok], S)
            acc[acc_idx] += ha[ok] * _log_mean(prev[acc_idx], cur)
            prev[acc_idx] = cur
            y[acc_idx] = y_new[ok]
            g0_all[acc_idx] = g_new[ok]
            J_all[acc_idx] = J_new[ok]
            t[acc_idx] += ha[ok, 0]
            n_steps[acc_idx] += 1
        h[act] = np.minimum(ha[:, 0] * factor, max_step)
        if np.any(n_steps > MAX_STEPS):
            raise RuntimeError(f"the HIV integrator needed more than {MAX_STEPS} steps for one visit")
    else:  # pragma: no cover - guarded by MAX_STEPS
        raise RuntimeError("the HIV integrator did not finish the interval")
    acc /= days
    return y, VisitSummary(acc[:, 0], acc[:, 1], acc[:, 2], n_steps)
