"""Fixed-step integration of the batched model.

simglucose integrates each minute with scipy's adaptive ``dopri5`` (about 18.5
right-hand-side calls per simulated minute). A fixed-step classical Runge-Kutta scheme
with ``dt = 1`` min needs 4 calls, vectorizes over patients, and stays within a few
hundredths of a mg/dL of dopri5 (``tests/test_glucose_reference.py`` checks this against
simglucose itself). The model's fastest eigenvalue is about 1.24 /min, so RK4 is stable
for ``dt`` up to about 2.2 min; :data:`MAX_STABLE_DT` keeps a margin.

Fixed steps also avoid a trap of scipy's ``ode`` with LSODA: it carries internal state
across ``integrate()`` calls while the inputs change every minute.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

MAX_STABLE_DT = 1.0  #: [min] largest step we allow (RK4's stability limit is ~2.2 min here)


def rk4_step(f: Callable[[np.ndarray, Any], np.ndarray], x: np.ndarray, dt: float, args: Any) -> np.ndarray:
    """One classical Runge-Kutta step of ``dx/dt = f(x, args)`` (autonomous within the step).

    Args:
        f: Right-hand side, ``f(x, args) -> dx/dt`` with the shape of ``x``.
        x: State at the start of the step.
        dt: Step length, in the time unit of ``f``.
        args: Inputs held constant over the step.

    Returns:
        The state after ``dt`` (a new array; ``f`` must return a fresh array).
    """
    half = 0.5 * dt
    k1 = f(x, args)
    k2 = f(x + half * k1, args)
    k3 = f(x + half * k2, args)
    k4 = f(x + dt * k3, args)
    # x + dt/6 (k1 + 2 k2 + 2 k3 + k4), in place on the stage arrays (fewer temporaries).
    k2 += k3
    k2 *= 2.0
    k2 += k1
    k2 += k4
    k2 *= dt / 6.0
    k2 += x
    return k2


def integrate_minute(
    f: Callable[[np.ndarray, Any], np.ndarray],
    x: np.ndarray,
    args: Any,
    substeps: int = 1,
    nonnegative: tuple[slice, ...] = (),
) -> np.ndarray:
    """Advance ``x`` by one minute in ``substeps`` equal RK4 steps.

    The rows in ``nonnegative`` are clamped at zero after every step. Under maximum
    insulin plasma glucose falls so fast that a fixed-step RK4 step overshoots it below
    zero (by up to 0.3 mg/kg), which simglucose's adaptive dopri5 does not do; its model
    then freezes a negative state (``dx *= x >= 0``), so the overshoot would persist.

    Raises:
        ValueError: if ``substeps`` is not a positive integer.
    """
    if int(substeps) != substeps or substeps < 1:
        raise ValueError(f"substeps must be a positive integer, got {substeps!r}")
    dt = 1.0 / substeps
    for _ in range(int(substeps)):
        x = rk4_step(f, x, dt, args)
        for rows in nonnegative:
            np.maximum(x[rows], 0.0, out=x[rows])
    return x
