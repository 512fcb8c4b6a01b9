"""Batched drifting-patient simulator: N patients, one numpy state, fixed-step RK4.

This is the pure simulation core behind both :class:`~sltd_envs.glucose.env.DiabetesDriftEnv`
(N = 1) and :class:`~sltd_envs.glucose.vector_env.DiabetesDriftVectorEnv` (N envs). It knows
nothing about Gymnasium: spaces, rewards and autoreset live in the env shells.

Per simulated minute ``k`` (0-based, minutes after midnight) and patient ``n``:

1. The drift weight is ``w = cos(k * speed * 0.0005) * 0.5 + 0.5`` (``w = 1`` without drift)
   and the dynamic parameters are ``w * a + (1 - w) * b`` for the patient pair (a, b).
2. The meal announced at minute ``k`` joins the queue, which is eaten at 5 g/min; meal
   onset bookkeeping (``last_Qsto``, ``last_foodtaken``) follows ``T1DPatient.step``.
3. The pump delivers ``bolus + basal`` [U/min] within its limits.
4. One minute of the model is integrated with RK4.
5. The CGM reads ``clip(BG + noise, 32, 600)`` mg/dL (Navigator).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sltd_envs.glucose import devices, model
from sltd_envs.glucose.integrator import MAX_STABLE_DT, integrate_minute
from sltd_envs.glucose.params import (
    ADOLESCENTS,
    PatientTable,
    PumpParams,
    SensorParams,
    patient_table,
    pump_params,
    sensor_params,
)

DRIFT_RATE = 0.0005  #: [rad/min per unit of speed] w(t) = cos(t * speed * DRIFT_RATE) / 2 + 1 / 2
EPISODE_MINUTES = devices.MINUTES_PER_DAY  #: [min] simulated time per episode (24 h from midnight)


def drift_weight(minute: np.ndarray | float, speed: np.ndarray | float) -> np.ndarray:
    """Weight ``w(t) = cos(t * speed * 0.0005) * 0.5 + 0.5`` of patient a (``t`` in minutes)."""
    return np.cos(np.asarray(minute, dtype=np.float64) * np.asarray(speed, dtype=np.float64) * DRIFT_RATE) * 0.5 + 0.5


@dataclass
class MinuteTrace:
    """Per-minute outputs of :meth:`BatchSimulator.advance`, each of shape (minutes, N).

    Attributes:
        bg: True blood glucose after each minute [mg/dL].
        cgm: CGM reading after each minute [mg/dL].
        cho: Carbohydrate eaten during each minute [g].
        insulin: Insulin delivered during each minute [U/min].
        weight: Drift weight of patient a during each minute.
    """

    bg: np.ndarray
    cgm: np.ndarray
    cho: np.ndarray
    insulin: np.ndarray
    weight: np.ndarray


def patient_indices(names: object, table: PatientTable | None = None) -> np.ndarray:
    """Row numbers in the patient table of supported patient names.

    Raises:
        ValueError: for a name that is not one of :data:`ADOLESCENTS`.
        TypeError: for something that is not a string.
    """
    table = table or patient_table()
    arr = np.asarray(names, dtype=object)
    out = np.empty(arr.shape, dtype=np.int64)
    for pos, name in np.ndenumerate(arr):
        if not isinstance(name, str):
            raise TypeError(f"patient names must be strings, got {name!r}")
        if name not in ADOLESCENTS:
            raise ValueError(f"unknown patient {name!r}; choose from {', '.join(ADOLESCENTS)}")
        out[pos] = table.index(name)
    return out


class BatchSimulator:
    """N drifting virtual patients advanced together.

    Args:
        n: Number of patients.
        substeps: RK4 steps per simulated minute (1 is within 0.1 mg/dL of simglucose).
        sensor: CGM sensor parameters (default: simglucose's Navigator).
        pump: Pump parameters (default: simglucose's Insulet).

    Raises:
        ImportError: if simglucose (the parameter files) is not installed.
    """

    def __init__(
        self, n: int, substeps: int = 1, sensor: SensorParams | None = None, pump: PumpParams | None = None
    ) -> None:
        if int(n) != n or n < 1:
            raise ValueError(f"n must be a positive integer, got {n!r}")
        if int(substeps) != substeps or substeps < 1 or 1.0 / substeps > MAX_STABLE_DT:
            raise ValueError(f"substeps must be a positive integer, got {substeps!r}")
        self.n = int(n)
        self.substeps = int(substeps)
        self.table = patient_table()
        self.sensor = sensor or sensor_params("Navigator")
        self.pump = pump or pump_params("Insulet")
        if self.sensor.sample_time != 1.0:
            raise ValueError("the simulator reads the CGM every minute; use a sensor with sample_time 1")
        cols = [self.table.column(c) for c in model.MODEL_PARAMS]
        # Extended parameters of every patient in the table, (n_patients, N_EXTENDED).
        self._ext = np.ascontiguousarray(model.extend_params(self.table.params[:, cols].T).T)
        # One reading at reset plus one after each minute of the day.
        self._n_innov = devices.noise_innovations_needed(EPISODE_MINUTES + 1, self.sensor.sample_time)
        # Per-patient episode state; filled by reset().
        N, P = self.n, model.N_EXTENDED
        self.x = np.zeros((model.N_STATE, N))
        self.pair = np.zeros((N, 2), dtype=np.int64)
        self.p_b = np.zeros((P, N))
        self.p_diff = np.zeros((P, N))  # a - b, so that params = b + w (a - b)
        self.speed = np.zeros(N)
        self.drift = np.ones(N, dtype=bool)
        self.minute = np.zeros(N, dtype=np.int64)
        self.planned = np.zeros(N)  # [g] announced carbohydrate not yet eaten
        self.last_cho = np.zeros(N)  # [g/min] intake during the previous minute
        self.last_qsto = np.zeros(N)  # [mg]
        self.last_food = np.zeros(N)  # [g]
        self.meals = np.zeros((N, EPISODE_MINUTES))  # [g] announced per minute
        self.noise = np.zeros((N, EPISODE_MINUTES + 1))  # [mg/dL]
        self.cgm = np.zeros(N)  # [mg/dL] latest reading
        self.bg = np.zeros(N)  # [mg/dL] latest true BG
        # Scratch buffers reused every minute: large temporaries cost more than the math.
        self._mixed = np.zeros((P, N))
        self._inflow = np.zeros((model.N_STATE, N))

    # --- episodes ------------------------------------------------------------
    def reset(
        self,
        rng: np.random.Generator,
        pairs: np.ndarray,
        speed: np.ndarray | float,
        drift: np.ndarray | bool,
        mask: np.ndarray | None = None,
        meals: np.ndarray | None = None,
        replicas: int = 1,
    ) -> None:
        """Start new days for the patients in ``mask`` (all by default).

        Args:
            rng: Generator for the meals and the sensor noise.
            pairs: (n_reset, 2) rows of the patient table, patient a then b.
            speed: Drift speed, scalar or (n_reset,); must be finite and >= 0.
            drift: Whether each patient drifts (False keeps patient a all day).
            mask: Boolean (N,) mask of the patients to reset.
            meals: Optional (n_reset, 1440) announced carbohydrate [g] per minute,
                replacing the random scenario (used by the reference tests).
            replicas: Draw the meals and the sensor noise for ``n_reset / replicas``
                patients and repeat them block-wise (row ``i`` shares the draws of row
                ``i mod (n_reset / replicas)``): common random numbers for comparing
                policies. The draws of the first block are exactly those of a reset
                of ``n_reset / replicas`` patients.
        """
        mask = np.ones(self.n, dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
        k = int(mask.sum())
        if k == 0:
            return
        pairs = np.asarray(pairs, dtype=np.int64).reshape(k, 2)
        speed = np.broadcast_to(np.asarray(speed, dtype=np.float64), (k,))
        if not np.all(np.isfinite(speed)) or np.any(speed < 0):
            raise ValueError(f"speed must be finite and >= 0, got {speed}")
        a, b = self._ext[pairs[:, 0]].T, self._ext[pairs[:, 1]].T
        self.pair[mask] = pairs
        self.p_b[:, mask] = b
        self.p_diff[:, mask] = a - b
        self.speed[mask] = speed
        self.drift[mask] = np.broadcast_to(np.asarray(drift, dtype=bool), (k,))
        self.x[:, mask] = self.table.x0[pairs[:, 0]].T
        self.minute[mask] = 0
        self.planned[mask] = 0.0
        self.last_cho[mask] = 0.0
        self.last_qsto[mask] = self.x[0, mask] + self.x[1, mask]
        self.last_food[mask] = 0.0
        if replicas < 1 or k % replicas:
            raise ValueError(f"replicas must be a positive divisor of the {k} patients reset, got {replicas!r}")
        m = k // replicas
        if meals is None:
            times, amounts = devices.random_meals(rng, m)
            self.meals[mask] = np.tile(devices.meal_schedule(times, amounts), (replicas, 1))
        else:
            self.meals[mask] = np.asarray(meals, dtype=np.float64).reshape(k, EPISODE_MINUTES)
        z = rng.standard_normal((m, self._n_innov))
        self.noise[mask] = np.tile(devices.cgm_noise(z, self.sensor, EPISODE_MINUTES + 1), (replicas, 1))
        w = self.weights()[mask]
        vg = self.p_b[model.BASE][model.VG, mask] + w * self.p_diff[model.BASE][model.VG, mask]
        self.bg[mask] = self.x[model.GS, mask] / vg
        self.cgm[mask] = self._read_cgm(self.bg[mask], np.flatnonzero(mask), self.minute[mask])

    def weights(self, minute: np.ndarray | None = None) -> np.ndarray:
        """Drift weight of patient a for each patient at ``minute`` (default: now), shape (N,)."""
        minute = self.minute if minute is None else minute
        return np.where(self.drift, drift_weight(minute, self.speed), 1.0)

    def last_weights(self) -> np.ndarray:
        """Drift weight during each patient's last simulated minute (at minute 0 after a reset)."""
        return self.weights(np.maximum(self.minute - 1, 0))

    def _read_cgm(self, bg: np.ndarray, rows: np.ndarray, minute: np.ndarray) -> np.ndarray:
        noise = self.noise[rows, np.minimum(minute, EPISODE_MINUTES)]
        return np.clip(bg + noise, self.sensor.min_cgm, self.sensor.max_cgm)

    # --- dynamics ------------------------------------------------------------
    def advance(
        self, bolus: np.ndarray, basal: np.ndarray, minutes: int, active: np.ndarray | None = None
    ) -> MinuteTrace:
        """Simulate ``minutes`` minutes with constant pump requests.

        Args:
            bolus: Requested bolus rate per patient [U/min], shape (N,) or scalar.
            basal: Requested basal rate per patient [U/min], shape (N,) or scalar.
            minutes: Minutes to simulate; no active patient may pass the end of its day.
            active: Optional boolean (N,) mask; patients outside it stand still (their
                trace repeats their last BG and CGM, with no food or insulin).

        Returns:
            The per-minute trace, arrays of shape (minutes, N).

        Raises:
            RuntimeError: if an active patient would run past minute 1440.
        """
        insulin = devices.pump_rate(bolus, self.pump, "bolus") + devices.pump_rate(basal, self.pump, "basal")
        insulin = np.broadcast_to(insulin, (self.n,)).astype(np.float64)
        if active is None or np.all(active):
            idx: slice | np.ndarray = slice(None)
            mixed, inflow = self._mixed, self._inflow
        else:
            idx = np.flatnonzero(active)
            mixed, inflow = np.zeros((model.N_EXTENDED, idx.size)), np.zeros((model.N_STATE, idx.size))
        trace = MinuteTrace(
            bg=np.broadcast_to(self.bg, (minutes, self.n)).copy(),
            cgm=np.broadcast_to(self.cgm, (minutes, self.n)).copy(),
            cho=np.zeros((minutes, self.n)),
            insulin=np.zeros((minutes, self.n)),
            weight=np.broadcast_to(self.weights(), (minutes, self.n)).copy(),
        )
        if isinstance(idx, np.ndarray) and idx.size == 0:
            return trace
        minute = self.minute[idx]
        if np.any(minute + minutes > EPISODE_MINUTES):
            raise RuntimeError(f"a patient would pass the end of its {EPISODE_MINUTES}-minute day; reset it first")
        # Work on the active patients' columns (views when all are active), write back at the end.
        x, p_b, p_diff = self.x[:, idx], self.p_b[:, idx], self.p_diff[:, idx]
        speed, drift = self.speed[idx], self.drift[idx]
        meals, noise = self.meals, self.noise  # indexed by global rows: no copy of the day-long arrays
        planned, last_cho = self.planned[idx].copy(), self.last_cho[idx].copy()
        last_qsto, last_food = self.last_qsto[idx].copy(), self.last_food[idx].copy()
        insulin = insulin[idx]
        rows = np.arange(self.n)[idx]
        lo, hi = self.sensor.min_cgm, self.sensor.max_cgm
        for j in range(minutes):
            w = np.where(drift, drift_weight(minute, speed), 1.0)
            np.multiply(w, p_diff, out=mixed)
            np.add(mixed, p_b, out=mixed)  # this minute's parameters: b + w (a - b)
            # Meal queue, as T1DPatient._announce_meal: eat at most 5 g/min of what is planned.
            planned = planned + meals[rows, minute]
            to_eat = np.minimum(devices.EAT_RATE, np.maximum(planned, 0.0))
            planned = np.maximum(planned - to_eat, 0.0)
            onset = (to_eat > 0) & (last_cho <= 0)
            last_qsto = np.where(onset, x[0] + x[1], last_qsto)
            # While eating every gram counts towards Dbar; a new meal restarts the tally.
            last_food = np.where(onset, 0.0, last_food) + to_eat
            last_cho = to_eat
            coef = model.minute_coefficients(mixed, to_eat, insulin, last_qsto, last_food, inflow)
            x = integrate_minute(model.rhs, x, coef, self.substeps, model.CLAMPED)
            minute = minute + 1
            bg = model.blood_glucose(x, coef.p)
            trace.bg[j, idx] = bg
            trace.cgm[j, idx] = np.clip(bg + noise[rows, minute], lo, hi)
            trace.cho[j, idx] = to_eat
            trace.insulin[j, idx] = insulin
            trace.weight[j, idx] = w
        self.x[:, idx] = x
        self.minute[idx] = minute
        self.planned[idx], self.last_cho[idx] = planned, last_cho
        self.last_qsto[idx], self.last_food[idx] = last_qsto, last_food
        self.bg = trace.bg[-1].copy()
        self.cgm = trace.cgm[-1].copy()
        return trace
