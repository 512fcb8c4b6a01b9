"""The HIV integrator compiled with numba: one patient per thread, no per-call overhead.

The same Rosenbrock 2(3) method, step-size controller, clipping and visit quadrature as
the numpy engine :func:`sltd_envs.hiv.integrate.advance` (read its module docstring),
written as plain loops over one patient's ``D = 3 + 3S`` compartments. At a batch of 1000
patients the numpy engine spends most of its time in per-call overhead on small arrays
and in the shrinking set of unfinished patients; here each patient runs its own loop, and
patients are spread over threads with ``prange``.

Two deliberate differences, both at round-off level: the stage systems are solved with
one LU factorization (partial pivoting) instead of an explicit inverse, and the sums run
in a different order. An accept/reject decision that sits exactly on the tolerance can
then flip, so trajectories agree with the numpy engine to within the local error
tolerance, not bit for bit (``tests/test_hiv_model.py`` checks both engines against the
tight LSODA reference and against each other). Every patient is still independent of the
batch it runs in, and the results do not depend on the number of threads.

numba is optional (the ``fast`` extra); without it :data:`HAVE_NUMBA` is False and the
numpy engine runs.
"""

from __future__ import annotations

import math
from dataclasses import fields

import numpy as np

from sltd_envs.hiv.model import FLOOR_INFLUX, MIN_POPULATION, Adams2004

try:  # optional extra "sltd[fast]"
    from numba import njit, prange

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover - exercised only without numba
    HAVE_NUMBA = False

_NAMES = [f.name for f in fields(Adams2004)]
# Column of each parameter in ParamArrays.as_matrix() (Adams2004 field order); numba
# treats these module globals as compile-time constants.
L1, D1, K1, M1, RHO1 = (_NAMES.index(n) for n in ("lambda1", "d1", "k1", "m1", "rho1"))
L2, D2, K2, F, M2, RHO2 = (_NAMES.index(n) for n in ("lambda2", "d2", "k2", "f", "m2", "rho2"))
DELTA, NT, CV = (_NAMES.index(n) for n in ("delta", "NT", "c"))
LE, BE, KB, DE, KD, DELTAE = (_NAMES.index(n) for n in ("lambdaE", "bE", "Kb", "dE", "Kd", "deltaE"))
FLOOR = float(FLOOR_INFLUX)
LOG_FLOOR = float(np.log(MIN_POPULATION))
LOG_CEIL = float(np.log(1e12))
D_GAMMA = 1.0 / (2.0 + math.sqrt(2.0))
E32 = 6.0 + math.sqrt(2.0)

if HAVE_NUMBA:

    @njit(cache=True, fastmath=False)
    def _rhs(y, x, p, e1, e2, Q, w, g):  # pragma: no cover - compiled
        """Log-space right-hand side ``g`` of one patient (x = exp(y) is filled too)."""
        D = y.shape[0]
        S = (D - 3) // 3
        for i in range(D):
            x[i] = math.exp(y[i])
        T1, T2, E = x[0], x[1], x[D - 1]
        sum1 = 0.0
        sum2 = 0.0
        infected = 0.0
        for j in range(S):
            V = x[2 + 2 * S + j]
            sum1 += (1.0 - e1[j]) * p[K1] * V * T1
            sum2 += (1.0 - p[F] * e1[j]) * p[K2] * V * T2
            infected += x[2 + j] + x[2 + S + j]
        g[0] = (p[L1] - p[D1] * T1 - sum1 + FLOOR) / T1
        g[1] = (p[L2] - p[D2] * T2 - sum2 + FLOOR) / T2
        for i in range(S):
            new1 = 0.0
            new2 = 0.0
            for j in range(S):
                V = x[2 + 2 * S + j]
                new1 += (1.0 - e1[j]) * p[K1] * V * T1 * Q[j, i]
                new2 += (1.0 - p[F] * e1[j]) * p[K2] * V * T2 * Q[j, i]
            T1s, T2s, V = x[2 + i], x[2 + S + i], x[2 + 2 * S + i]
            g[2 + i] = (new1 - p[DELTA] * T1s - p[M1] * E * T1s + FLOOR) / T1s
            g[2 + S + i] = (new2 - p[DELTA] * T2s - p[M2] * E * T2s + FLOOR) / T2s
            absorb = (1.0 - e1[i]) * p[RHO1] * p[K1] * T1 + (1.0 - p[F] * e1[i]) * p[RHO2] * p[K2] * T2
            dV = (1.0 - e2[i]) * w[i] * p[NT] * p[DELTA] * (T1s + T2s) - p[CV] * V - absorb * V
            g[2 + 2 * S + i] = (dV + FLOOR) / V
        dE = (
            p[LE]
            + p[BE] * infected / (infected + p[KB]) * E
            - p[DE] * infected / (infected + p[KD]) * E
            - p[DELTAE] * E
        )
        g[D - 1] = (dE + FLOOR) / E

    @njit(cache=True, fastmath=False)
    def _jacobian(x, g, p, e1, e2, Q, w, J):  # pragma: no cover - compiled
        """Log-space Jacobian ``diag(1/x)·∂f/∂x·diag(x) − diag(g)`` of one patient, into J."""
        D = x.shape[0]
        S = (D - 3) // 3
        iE = D - 1
        T1, T2, E = x[0], x[1], x[iE]
        for i in range(D):
            for j in range(D):
                J[i, j] = 0.0
        sum1 = 0.0
        sum2 = 0.0
        infected = 0.0
        for j in range(S):
            V = x[2 + 2 * S + j]
            sum1 += (1.0 - e1[j]) * p[K1] * V
            sum2 += (1.0 - p[F] * e1[j]) * p[K2] * V
            infected += x[2 + j] + x[2 + S + j]
        # df/dx first; scaled to log space at the end.
        J[0, 0] = -p[D1] - sum1
        J[1, 1] = -p[D2] - sum2
        dI = (p[BE] * p[KB] / (infected + p[KB]) ** 2 - p[DE] * p[KD] / (infected + p[KD]) ** 2) * E
        J[iE, iE] = p[BE] * infected / (infected + p[KB]) - p[DE] * infected / (infected + p[KD]) - p[DELTAE]
        for j in range(S):
            r1 = (1.0 - e1[j]) * p[K1]
            r2 = (1.0 - p[F] * e1[j]) * p[K2]
            v = 2 + 2 * S + j
            J[0, v] = -r1 * T1
            J[1, v] = -r2 * T2
            for i in range(S):
                J[2 + i, v] = r1 * T1 * Q[j, i]
                J[2 + S + i, v] = r2 * T2 * Q[j, i]
        for i in range(S):
            q1 = 0.0
            q2 = 0.0
            for j in range(S):
                V = x[2 + 2 * S + j]
                q1 += (1.0 - e1[j]) * p[K1] * V * Q[j, i]
                q2 += (1.0 - p[F] * e1[j]) * p[K2] * V * Q[j, i]
            a, b, v = 2 + i, 2 + S + i, 2 + 2 * S + i
            J[a, 0] = q1
            J[b, 1] = q2
            J[a, a] = -(p[DELTA] + p[M1] * E)
            J[b, b] = -(p[DELTA] + p[M2] * E)
            J[a, iE] = -p[M1] * x[a]
            J[b, iE] = -p[M2] * x[b]
            burst = (1.0 - e2[i]) * w[i] * p[NT] * p[DELTA]
            J[v, a] = burst
            J[v, b] = burst
            absorb = (1.0 - e1[i]) * p[RHO1] * p[K1] * T1 + (1.0 - p[F] * e1[i]) * p[RHO2] * p[K2] * T2
            J[v, v] = -p[CV] - absorb
            J[v, 0] = -(1.0 - e1[i]) * p[RHO1] * p[K1] * x[v]
            J[v, 1] = -(1.0 - p[F] * e1[i]) * p[RHO2] * p[K2] * x[v]
            J[iE, a] = dI
            J[iE, b] = dI
        for i in range(D):
            for j in range(D):
                J[i, j] *= x[j] / x[i]
            J[i, i] -= g[i]

    @njit(cache=True, fastmath=False)
    def _lu(W, piv):  # pragma: no cover - compiled
        """In-place LU factorization with partial pivoting (Doolittle)."""
        D = W.shape[0]
        for k in range(D):
            m = k
            big = abs(W[k, k])
            for i in range(k + 1, D):
                if abs(W[i, k]) > big:
                    big = abs(W[i, k])
                    m = i
            piv[k] = m
            if m != k:
                for j in range(D):
                    tmp = W[k, j]
                    W[k, j] = W[m, j]
                    W[m, j] = tmp
            inv = 1.0 / W[k, k]
            for i in range(k + 1, D):
                W[i, k] *= inv
                f = W[i, k]
                if f != 0.0:
                    for j in range(k + 1, D):
                        W[i, j] -= f * W[k, j]

    @njit(cache=True, fastmath=False)
    def _solve(W, piv, b, out):  # pragma: no cover - compiled
        """``out = W⁻¹ b`` from the factorization of :func:`_lu`."""
        D = W.shape[0]
        for i in range(D):
            out[i] = b[i]
        for k in range(D):
            m = piv[k]
            if m != k:
                tmp = out[k]
                out[k] = out[m]
                out[m] = tmp
        for i in range(D):
            s = out[i]
            for j in range(i):
                s -= W[i, j] * out[j]
            out[i] = s
        for i in range(D - 1, -1, -1):
            s = out[i]
            for j in range(i + 1, D):
                s -= W[i, j] * out[j]
            out[i] = s / W[i, i]

    @njit(cache=True, fastmath=False)
    def _totals(x, S, out):  # pragma: no cover - compiled
        """Total viral load, CD4 (T1 + Σ T1*) and effectors of one patient."""
        D = x.shape[0]
        v = 0.0
        cd4 = x[0]
        for j in range(S):
            v += x[2 + 2 * S + j]
            cd4 += x[2 + j]
        out[0] = v
        out[1] = cd4
        out[2] = x[D - 1]

    @njit(cache=True, fastmath=False)
    def _log_mean(a, b):  # pragma: no cover - compiled
        diff = math.log(b) - math.log(a)
        if abs(diff) < 1e-6:
            return 0.5 * (a + b)
        return (b - a) / diff

    @njit(cache=True, parallel=True, fastmath=False)
    def advance_kernel(y, P, eps1, eps2, Q, w, days, tol, max_step, first_step, max_steps, acc, n_steps):
        """Advance every patient (rows of ``y``, in place) by ``days``; fills ``acc`` and ``n_steps``.

        ``acc`` receives the visit means (viral load, CD4, effectors). Returns the number
        of patients that hit ``max_steps`` (the caller raises).
        """  # pragma: no cover - compiled
        N, D = y.shape
        S = (D - 3) // 3
        failed = np.zeros(N, dtype=np.int64)
        for n in prange(N):
            yy = np.empty(D)
            for i in range(D):
                yy[i] = min(max(y[n, i], LOG_FLOOR), LOG_CEIL)
            p, e1, e2, Qn, wn = P[n], eps1[n], eps2[n], Q[n], w[n]
            x = np.empty(D)
            g0 = np.empty(D)
            J = np.empty((D, D))
            W = np.empty((D, D))
            piv = np.empty(D, dtype=np.int64)
            k1 = np.empty(D)
            k2 = np.empty(D)
            k3 = np.empty(D)
            f1 = np.empty(D)
            g1 = np.empty(D)
            J1 = np.empty((D, D))
            ytmp = np.empty(D)
            ynew = np.empty(D)
            xnew = np.empty(D)
            rhs = np.empty(D)
            prev = np.empty(3)
            cur = np.empty(3)
            _rhs(yy, x, p, e1, e2, Qn, wn, g0)
            _jacobian(x, g0, p, e1, e2, Qn, wn, J)
            _totals(x, S, prev)
            a0 = 0.0
            a1 = 0.0
            a2 = 0.0
            t = 0.0
            h = min(first_step, days)
            steps = 0
            tries = 0
            while t < days * (1.0 - 1e-12):
                tries += 1
                if tries > 2 * max_steps:  # step size collapsed: give up like the numpy engine
                    failed[n] = 1
                    break
                ha = min(h, days - t)
                for i in range(D):
                    for j in range(D):
                        W[i, j] = -D_GAMMA * ha * J[i, j]
                    W[i, i] += 1.0
                _lu(W, piv)
                _solve(W, piv, g0, k1)
                for i in range(D):
                    ytmp[i] = min(max(yy[i] + 0.5 * ha * k1[i], LOG_FLOOR), LOG_CEIL)
                _rhs(ytmp, xnew, p, e1, e2, Qn, wn, f1)
                for i in range(D):
                    rhs[i] = f1[i] - k1[i]
                _solve(W, piv, rhs, k2)
                for i in range(D):
                    k2[i] += k1[i]
                    ynew[i] = min(max(yy[i] + ha * k2[i], LOG_FLOOR), LOG_CEIL)
                _rhs(ynew, xnew, p, e1, e2, Qn, wn, g1)
                _jacobian(xnew, g1, p, e1, e2, Qn, wn, J1)
                for i in range(D):
                    rhs[i] = g1[i] - E32 * (k2[i] - f1[i]) - 2.0 * (k1[i] - g0[i])
                _solve(W, piv, rhs, k3)
                err = 0.0
                for i in range(D):
                    e = abs(ha / 6.0 * (k1[i] - 2.0 * k2[i] + k3[i]))
                    if e != e:  # NaN: reject, as the numpy engine does
                        err = math.inf
                    elif e > err:
                        err = e
                err = err / tol
                if not math.isfinite(err):
                    err = math.inf
                if err <= 1.0:
                    _totals(xnew, S, cur)
                    a0 += ha * _log_mean(prev[0], cur[0])
                    a1 += ha * _log_mean(prev[1], cur[1])
                    a2 += ha * _log_mean(prev[2], cur[2])
                    for i in range(3):
                        prev[i] = cur[i]
                    for i in range(D):
                        yy[i] = ynew[i]
                        g0[i] = g1[i]
                        for j in range(D):
                            J[i, j] = J1[i, j]
                    t += ha
                    steps += 1
                factor = 0.8 * max(err, 1e-10) ** (-1.0 / 3.0)
                if not math.isfinite(factor):
                    factor = 0.2
                factor = min(max(factor, 0.2), 4.0)
                h = min(ha * factor, max_step)
                if steps > max_steps:
                    failed[n] = 1
                    break
            for i in range(D):
                y[n, i] = yy[i]
            acc[n, 0] = a0 / days
            acc[n, 1] = a1 / days
            acc[n, 2] = a2 / days
            n_steps[n] = steps
        return failed.sum()

    def set_threads(n: int | None) -> None:
        """Use ``n`` numba threads (all cores when ``None``)."""
        import numba

        numba.set_num_threads(numba.config.NUMBA_NUM_THREADS if n is None else n)


__all__ = ["HAVE_NUMBA"]
