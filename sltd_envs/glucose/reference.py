"""Run simglucose's own simulator as a reference (for tests and benchmarks only).

simglucose 0.2.11's ``__init__`` registers an env with the legacy ``gym`` package, and its
modules call ``pkg_resources`` (gone from setuptools >= 82). Neither is needed to run the
patient model, so :func:`import_simglucose` imports the modules behind temporary stand-ins
for whichever of the two is missing, and removes the stand-ins again. Nothing in the env
uses this module.

It needs ``pandas`` (simglucose's modules import it) on top of
``pip install --no-deps simglucose==0.2.11``.
"""

from __future__ import annotations

import importlib
import sys
import types
from collections.abc import Iterator
from contextlib import contextmanager
from types import SimpleNamespace
from typing import Any

import numpy as np

from sltd_envs.glucose.params import X0_COLUMNS, patient_table, simglucose_dir


@contextmanager
def _stand_ins() -> Iterator[None]:
    added: list[str] = []

    def missing(name: str) -> bool:
        try:
            importlib.import_module(name)
        except ImportError:
            return True
        return False

    if missing("gym"):
        gym = types.ModuleType("gym")
        envs = types.ModuleType("gym.envs")
        registration = types.ModuleType("gym.envs.registration")
        registration.register = lambda *args, **kwargs: None  # simglucose's old-style env is not used
        gym.envs, envs.registration = envs, registration
        sys.modules.update({"gym": gym, "gym.envs": envs, "gym.envs.registration": registration})
        added += ["gym", "gym.envs", "gym.envs.registration"]
    if missing("pkg_resources"):
        pkg = types.ModuleType("pkg_resources")

        def resource_filename(package: str, resource: str) -> str:
            if package != "simglucose":
                raise ValueError(f"stand-in pkg_resources only knows simglucose, not {package!r}")
            return str(simglucose_dir() / resource)

        pkg.resource_filename = resource_filename
        sys.modules["pkg_resources"] = pkg
        added.append("pkg_resources")
    try:
        yield
    finally:
        for name in added:
            sys.modules.pop(name, None)


def import_simglucose(module: str) -> types.ModuleType:
    """Import ``simglucose.<module>`` (e.g. ``"patient.t1dpatient"``) without gym or pkg_resources.

    Raises:
        ImportError: if simglucose or pandas is not installed.
    """
    simglucose_dir()  # a clear message when simglucose is missing
    with _stand_ins():
        return importlib.import_module(f"simglucose.{module}")


def patient_params(name: str) -> SimpleNamespace:
    """A patient's CSV row as attributes, the way ``T1DPatient.model`` reads it.

    ``T1DPatient`` reads its parameters by attribute on every right-hand-side call; on a
    pandas Series that lookup is about 90% of its run time. A namespace holding the same
    floats gives identical numbers about nine times faster.
    """
    table = patient_table()
    row = table.index(name)
    values: dict[str, Any] = dict(zip(table.param_names, table.params[row].tolist(), strict=True))
    values.update({c: float(v) for c, v in zip(X0_COLUMNS, table.x0[row], strict=True)})
    values["Name"] = name
    return SimpleNamespace(**values)


def simulate_reference(
    name: str,
    meals: np.ndarray,
    insulin: np.ndarray,
    stop_below: float = 0.0,
    params: Any = None,
    drift_to: str | None = None,
    speed: float = 5.0,
) -> np.ndarray:
    """True BG [mg/dL] after each minute from simglucose's ``T1DPatient`` (dopri5).

    Args:
        name: Patient name (patient a).
        meals: Announced carbohydrate per minute [g], shape (minutes,).
        insulin: Insulin rate per minute [U/min], shape (minutes,).
        stop_below: Stop early once BG falls below this [mg/dL] (the env terminates
            at 10 mg/dL); the rest of the output is NaN.
        params: The patient's parameters; default :func:`patient_params` (attribute access).
            Pass a pandas Series row of ``vpatient_params.csv`` to run simglucose exactly stock.
        drift_to: If given, drift towards this patient: before each minute ``k`` the
            patient's parameters are replaced by ``w * a + (1 - w) * b`` with
            ``w = cos(k * speed * 0.0005) / 2 + 1 / 2``, as the env does.
        speed: Drift speed.

    Returns:
        BG after minutes 1..len(meals), shape (minutes,).
    """
    t1d = import_simglucose("patient.t1dpatient")
    p = patient_params(name) if params is None else params
    x0 = np.array([float(p[c]) if hasattr(p, "iloc") else getattr(p, c) for c in X0_COLUMNS])
    patient = t1d.T1DPatient(p, init_state=x0)
    if drift_to is not None:
        pa, pb = vars(patient_params(name)), vars(patient_params(drift_to))
        numeric = [k for k, v in pa.items() if isinstance(v, float)]
    out = np.full(len(meals), np.nan)
    for k in range(len(meals)):
        if drift_to is not None:
            w = np.cos(k * speed * 0.0005) * 0.5 + 0.5
            mixed = {key: w * pa[key] + (1 - w) * pb[key] for key in numeric}
            patient._params = SimpleNamespace(**{**pa, **mixed})
        # numpy >= 2.4 rejects array-valued actions in T1DPatient.step: pass Python floats.
        patient.step(t1d.Action(CHO=float(meals[k]), insulin=float(insulin[k])))
        out[k] = patient.observation.Gsub
        if out[k] < stop_below:
            break
    return out
