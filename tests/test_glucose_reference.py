"""Our batched simulator against simglucose itself (installed with --no-deps, run for real).

simglucose 0.2.11 is imported behind stand-ins for the legacy ``gym`` and ``pkg_resources``
(:mod:`sltd_envs.glucose.reference`); it needs pandas. Its patient is integrated with
scipy's dopri5 one minute at a time; ours with fixed-step RK4, batched.
"""

from __future__ import annotations

import numpy as np
import pytest

from sltd_envs.glucose import devices, params
from sltd_envs.glucose.reference import import_simglucose, patient_params, simulate_reference
from sltd_envs.glucose.simulator import BatchSimulator, patient_indices

MINUTES = devices.MINUTES_PER_DAY
TOLERANCE = 0.1  #: [mg/dL] the issue's accuracy bound
MEALS = {420: 45.0, 600: 10.0, 720: 70.0, 1080: 80.0, 1290: 10.0}  #: minute -> g


def meal_day() -> np.ndarray:
    meals = np.zeros(MINUTES)
    meals[list(MEALS)] = list(MEALS.values())
    return meals


def insulin_day(name: str, kind: str) -> np.ndarray:
    """Insulin [U/min] per minute: 'standard' basal-bolus, 'zero', 'heavy', or 'stress'
    (none until 13:00, then four times basal and large boluses)."""
    p = patient_params(name)
    basal = p.u2ss * p.BW / 6000
    cr = 12.0  # g/U, a middle adolescent carb ratio
    ins = np.zeros(MINUTES)
    if kind in ("standard", "heavy"):
        ins[:] = basal * (4 if kind == "heavy" else 1)
        for t, g in MEALS.items():
            ins[t] += g / cr * (3 if kind == "heavy" else 1)
    elif kind == "stress":
        ins[780:] = 4 * basal
        for t, g in MEALS.items():
            if t >= 780:
                ins[t] += 3 * g / cr
        ins[800] += 4.0  # a correction bolus for the morning's hyperglycemia
    elif kind != "zero":
        raise ValueError(kind)
    return devices.pump_rate(ins, params.pump_params("Insulet"), "basal")


def ours(names: list[str], meals: np.ndarray, insulin: np.ndarray, drift_to: list[str] | None = None) -> np.ndarray:
    """BG after each minute for len(names) patients at once, shape (minutes, N)."""
    n = len(names)
    a = patient_indices(names)
    b = a if drift_to is None else patient_indices(drift_to)
    sim = BatchSimulator(n)
    sim.reset(np.random.default_rng(0), np.stack([a, b], 1), 5.0, drift_to is not None, meals=np.tile(meals, (n, 1)))
    out = np.empty((MINUTES, n))
    for k in range(MINUTES):
        out[k] = sim.advance(0.0, insulin[:, k], 1).bg[0]
    assert np.all(np.isfinite(sim.x))
    return out


def max_error(ref: np.ndarray, mine: np.ndarray) -> float:
    ok = ~np.isnan(ref)  # the reference stops once BG < 10 mg/dL, where the env terminates
    assert ok.sum() > 60
    return float(np.abs(ref[ok] - mine[ok]).max())


@pytest.mark.parametrize("name", params.ADOLESCENTS)
def test_stress_day_within_tolerance_for_every_adolescent(name):
    """Zero insulin (hyperglycemia, renal excretion) then heavy insulin (hypoglycemia)."""
    meals, insulin = meal_day(), insulin_day(name, "stress")
    ref = simulate_reference(name, meals, insulin, stop_below=10.0)
    mine = ours([name], meals, insulin[None])[:, 0]
    assert np.nanmax(ref) > 300  # the zero-insulin morning is hyperglycemic
    assert max_error(ref, mine) <= TOLERANCE


def test_standard_day_and_drift_within_tolerance():
    meals = meal_day()
    a, b = "adolescent#002", "adolescent#008"
    ins = insulin_day(a, "standard")
    ref = simulate_reference(a, meals, ins)
    assert max_error(ref, ours([a], meals, ins[None])[:, 0]) <= TOLERANCE
    ref_drift = simulate_reference(a, meals, ins, drift_to=b, speed=5.0)
    mine_drift = ours([a], meals, ins[None], drift_to=[b])[:, 0]
    assert max_error(ref_drift, mine_drift) <= TOLERANCE
    assert np.abs(ref_drift - ref).max() > 5  # the drift matters


def test_namespace_params_match_stock_pandas_params():
    """The fast reference (attributes on a namespace) is simglucose's stock run, bit for bit."""
    import pandas as pd

    table = pd.read_csv(params.simglucose_dir() / "params" / "vpatient_params.csv")
    row = table.loc[table.Name == "adolescent#005"].squeeze()
    meals = np.zeros(120)
    meals[5] = 40.0
    ins = insulin_day("adolescent#005", "heavy")[:120]
    stock = simulate_reference("adolescent#005", meals, ins, params=row)
    fast = simulate_reference("adolescent#005", meals, ins)
    np.testing.assert_array_equal(stock, fast)


def test_cgm_noise_equals_simglucose_given_the_same_innovations():
    noise_gen = import_simglucose("sensor.noise_gen")
    sensor = params.sensor_params("Navigator")
    row = {"PACF": sensor.pacf, "gamma": sensor.gamma, "lambda": sensor.lam, "delta": sensor.delta,
           "xi": sensor.xi, "sample_time": sensor.sample_time}  # fmt: skip
    n_read = 400
    for seed in (0, 7):
        theirs = noise_gen.CGMNoise(row, seed=seed)
        expected = np.array([next(theirs) for _ in range(n_read)])
        z = np.random.RandomState(seed).randn(devices.noise_innovations_needed(n_read))
        np.testing.assert_allclose(devices.cgm_noise(z[None], sensor, n_read)[0], expected, rtol=1e-12, atol=1e-12)


def test_pump_equals_simglucose_insulet():
    pump_mod = import_simglucose("actuator.pump")
    theirs = pump_mod.InsulinPump.withName("Insulet")
    ours_ = params.pump_params("Insulet")
    for rate in (0.0, 0.0123456, 0.2, 29.99, 31.0, -2.0):
        assert devices.pump_rate(rate, ours_, "bolus") == pytest.approx(theirs.bolus(rate), abs=1e-15)
        assert devices.pump_rate(rate, ours_, "basal") == pytest.approx(theirs.basal(rate), abs=1e-15)


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["standard", "zero", "heavy"])
def test_stock_simglucose_days_for_every_adolescent(kind):
    """The issue's check exactly: stock simglucose (pandas Series parameters), all 10 adolescents."""
    import pandas as pd

    table = pd.read_csv(params.simglucose_dir() / "params" / "vpatient_params.csv")
    meals = meal_day()
    names = list(params.ADOLESCENTS)
    insulin = np.stack([insulin_day(n, kind) for n in names])
    mine = ours(names, meals, insulin)
    for i, name in enumerate(names):
        row = table.loc[table.Name == name].squeeze()
        ref = simulate_reference(name, meals, insulin[i], stop_below=10.0, params=row)
        assert max_error(ref, mine[:, i]) <= TOLERANCE, name
