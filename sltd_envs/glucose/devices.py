"""Sensor noise, pump limits and the random meal scenario, vectorized over patients.

Each follows the logic of the corresponding simglucose 0.2.11 class, but draws from a
caller-supplied :class:`numpy.random.Generator` (the env's ``np_random``), so a seeded
``reset`` fixes the whole episode:

* :func:`cgm_noise` — ``simglucose.sensor.noise_gen.CGMNoise`` (Johnson-SU transform of an
  AR(1) series drawn every 15 min, cubic-interpolated to the sensor's sample time in
  windows of 10 intervals). Given the same standard-normal innovations it returns the
  same numbers as simglucose.
* :func:`pump_rate` — ``simglucose.actuator.pump.InsulinPump.bolus`` / ``.basal``.
* :func:`random_meals` — ``simglucose.simulation.scenario_gen.RandomScenario``.
"""

from __future__ import annotations

import functools

import numpy as np
from scipy.interpolate import make_interp_spline
from scipy.special import ndtr, ndtri

from sltd_envs.glucose.params import PumpParams, SensorParams

NOISE_MODEL_STEP = 15  #: [min] spacing of the AR(1) noise series (simglucose's MDL_SAMPLE_TIME)
NOISE_WINDOW = 10  #: AR(1) intervals per interpolation window (simglucose's PRECOMPUTE)
MINUTES_PER_DAY = 1440  #: [min]
EAT_RATE = 5.0  #: [g/min] carbohydrate eaten per minute while a meal lasts (T1DPatient.EAT_RATE)


@functools.cache
def _window_matrix(sample_time: float) -> np.ndarray:
    """Linear map from one window's 11 AR(1) values to its interpolated readings.

    simglucose fits ``interp1d(kind="cubic")`` (a not-a-knot cubic spline) through the
    window and keeps every point but the first. The spline is linear in the data, so
    interpolating the identity gives the matrix once.
    """
    t15 = np.arange(NOISE_WINDOW + 1) * NOISE_MODEL_STEP
    n = int(np.floor(NOISE_WINDOW * NOISE_MODEL_STEP / sample_time)) + 1
    t = np.arange(n) * sample_time
    m = make_interp_spline(t15, np.eye(NOISE_WINDOW + 1), k=3)(t[1:])  # (n - 1, 11)
    m.setflags(write=False)
    return m


def noise_innovations_needed(n_readings: int, sample_time: float = 1.0) -> int:
    """How many standard-normal draws :func:`cgm_noise` needs for ``n_readings`` readings."""
    per_window = _window_matrix(sample_time).shape[0]
    n_windows = -(-n_readings // per_window)
    return n_windows * NOISE_WINDOW + 1


def cgm_noise(z: np.ndarray, sensor: SensorParams, n_readings: int) -> np.ndarray:
    """CGM noise [mg/dL] for each patient from standard-normal innovations.

    Args:
        z: Standard normals, shape (N, K) with ``K >= noise_innovations_needed(n_readings)``:
            ``z[:, 0]`` starts the AR(1) series and each later column is one 15-min step.
        sensor: Sensor parameters (PACF and the Johnson-SU transform).
        n_readings: Number of readings to return.

    Returns:
        Noise of shape (N, n_readings): entry ``j`` is simglucose's ``(j + 1)``-th draw
        of ``next(CGMNoise)``.
    """
    z = np.atleast_2d(np.asarray(z, dtype=np.float64))
    m = _window_matrix(sensor.sample_time)
    n_windows = -(-n_readings // m.shape[0])
    k = n_windows * NOISE_WINDOW + 1
    if z.shape[1] < k:
        raise ValueError(f"need {k} innovations per patient for {n_readings} readings, got {z.shape[1]}")
    # AR(1): e_0 = z_0, e_k = PACF * (e_{k-1} + z_k), as simglucose's noise15_iter.
    e = np.empty((z.shape[0], k))
    e[:, 0] = z[:, 0]
    for j in range(1, k):
        e[:, j] = sensor.pacf * (e[:, j - 1] + z[:, j])
    eps = sensor.xi + sensor.lam * np.sinh((e - sensor.gamma) / sensor.delta)
    # Window w spans AR(1) values 10w .. 10w + 10 (consecutive windows share an end point).
    idx = np.arange(n_windows)[:, None] * NOISE_WINDOW + np.arange(NOISE_WINDOW + 1)[None, :]
    readings = np.einsum("nwk,rk->nwr", eps[:, idx], m).reshape(z.shape[0], -1)
    return readings[:, :n_readings]


def pump_rate(rate: np.ndarray, pump: PumpParams, kind: str) -> np.ndarray:
    """Insulin rate [U/min] the pump delivers for a requested rate [U/min].

    Rounds to the pump's increment (in pmol/min, as simglucose does, which in effect
    leaves U/min rates unrounded) and clips to the pump's range.

    Args:
        rate: Requested rates [U/min].
        pump: Pump parameters.
        kind: ``"bolus"`` or ``"basal"``.
    """
    if kind == "bolus":
        inc, lo, hi = pump.inc_bolus, pump.min_bolus, pump.max_bolus
    elif kind == "basal":
        inc, lo, hi = pump.inc_basal, pump.min_basal, pump.max_basal
    else:
        raise ValueError(f"kind must be 'bolus' or 'basal', got {kind!r}")
    pmol = np.round(np.asarray(rate, dtype=np.float64) * 6000.0 / inc) * inc
    return np.clip(pmol / 6000.0, lo, hi)


# RandomScenario's six meals: breakfast, snack, lunch, snack, dinner, snack.
MEAL_PROB = np.array([0.95, 0.3, 0.95, 0.3, 0.95, 0.3])  #: chance each meal happens
MEAL_TIME_LB = np.array([5, 9, 10, 14, 16, 20]) * 60.0  #: [min after midnight] earliest time
MEAL_TIME_UB = np.array([9, 10, 14, 16, 20, 23]) * 60.0  #: [min after midnight] latest time
MEAL_TIME_MU = np.array([7, 9.5, 12, 15, 18, 21.5]) * 60.0  #: [min after midnight] mean time
MEAL_TIME_SD = np.array([60, 30, 60, 30, 60, 30], dtype=float)  #: [min]
MEAL_CHO_MU = np.array([45, 10, 70, 10, 80, 10], dtype=float)  #: [g] mean carbohydrate
MEAL_CHO_SD = np.array([10, 5, 10, 5, 10, 5], dtype=float)  #: [g]


def random_meals(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Draw one day of meals per patient, as ``RandomScenario.create_scenario`` does.

    Each of the six meals happens with its probability, at a time from a normal
    truncated to its window (rounded to the minute), with ``max(round(N(mu, sd)), 0)``
    grams of carbohydrate.

    Returns:
        ``(times, amounts)``, each of shape (n, 6): meal times in minutes after midnight
        (int64) and carbohydrate in g (0 for a skipped meal).
    """
    take = rng.random((n, 6)) < MEAL_PROB
    # Inverse-CDF sampling of the truncated normal: uniform between the bounds' CDFs.
    lo = ndtr((MEAL_TIME_LB - MEAL_TIME_MU) / MEAL_TIME_SD)
    hi = ndtr((MEAL_TIME_UB - MEAL_TIME_MU) / MEAL_TIME_SD)
    u = lo + (hi - lo) * rng.random((n, 6))
    times = np.clip(np.round(MEAL_TIME_MU + MEAL_TIME_SD * ndtri(u)), MEAL_TIME_LB, MEAL_TIME_UB).astype(np.int64)
    amounts = np.maximum(np.round(rng.normal(MEAL_CHO_MU, MEAL_CHO_SD, size=(n, 6))), 0.0)
    return times, np.where(take, amounts, 0.0)


def meal_schedule(times: np.ndarray, amounts: np.ndarray, n_minutes: int = MINUTES_PER_DAY) -> np.ndarray:
    """Announced carbohydrate per minute [g], shape (n, n_minutes).

    When two meals fall on the same minute only the first counts, as in
    ``RandomScenario.get_action`` (``list.index`` finds the first); skipped meals (0 g)
    never hide a real one.
    """
    n = times.shape[0]
    schedule = np.zeros((n, n_minutes))
    rows = np.arange(n)
    for j in reversed(range(times.shape[1])):  # earlier meals written last, so they win
        hit = (amounts[:, j] > 0) & (times[:, j] < n_minutes)
        schedule[rows[hit], times[hit, j]] = amounts[hit, j]
    return schedule
