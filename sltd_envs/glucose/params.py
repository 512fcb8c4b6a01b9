"""Patient, sensor and pump parameters, read from the installed ``simglucose`` package.

``simglucose`` (0.2.11) ships the UVa/Padova virtual-patient parameters and the device
parameters as CSV files. Importing ``simglucose`` itself would import the legacy ``gym``
package (and ``pkg_resources``), so this module only *locates* the package with
:func:`importlib.util.find_spec` and reads its CSV files with the standard library.
Install the files with::

    pip install --no-deps simglucose==0.2.11

Everything is converted to float64 arrays once and cached read-only: the simulator never
looks parameters up by name in its hot loop.
"""

from __future__ import annotations

import csv
import functools
import importlib.util
from dataclasses import dataclass, fields
from pathlib import Path
from typing import TypeVar

import numpy as np

#: The command that installs the parameter files without simglucose's pinned dependencies.
INSTALL_HINT = "pip install --no-deps simglucose==0.2.11"

#: Patients this env supports: the ten adolescents (rows 0-9 of ``vpatient_params.csv``).
ADOLESCENTS: tuple[str, ...] = tuple(f"adolescent#{i:03d}" for i in range(1, 11))

#: Columns of the initial state, in state order (simglucose pads 1-9 with a space).
X0_COLUMNS: tuple[str, ...] = tuple(f"x0_{i:2d}" for i in range(1, 14))

#: Columns that are labels, not model parameters: never interpolated.
_LABEL_COLUMNS = ("Name", "i", "patient_history")

_Device = TypeVar("_Device")


def simglucose_dir() -> Path:
    """Folder of the installed ``simglucose`` package, found without importing it.

    Raises:
        ImportError: if simglucose is not installed, with the command that installs it.
    """
    try:
        spec = importlib.util.find_spec("simglucose")
    except (ImportError, ValueError):  # a broken partial install
        spec = None
    if spec is None or not spec.submodule_search_locations:
        raise ImportError(
            "sltd/DiabetesDrift-v0 reads the UVa/Padova patient parameters from the simglucose package, "
            f"which is not installed. Install its data files (without its old gym pins) with:\n    {INSTALL_HINT}"
        )
    return Path(next(iter(spec.submodule_search_locations)))


def _read_csv(name: str) -> list[dict[str, str]]:
    path = simglucose_dir() / "params" / name
    if not path.exists():
        raise ImportError(f"{path} is missing: reinstall simglucose with `{INSTALL_HINT}`")
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


@dataclass(frozen=True)
class PatientTable:
    """All virtual patients of ``vpatient_params.csv`` as arrays.

    Attributes:
        names: Patient names, one per row (``adolescent#001`` ...).
        param_names: Names of the model parameters, the columns of ``params``.
        params: (n_patients, n_params) float64, read-only. Units are simglucose's
            (``BW`` [kg], ``Vg`` [dL/kg], rates [1/min], ``u2ss`` [pmol/kg/min], ...).
        x0: (n_patients, 13) float64 initial states, read-only (see
            :mod:`sltd_envs.glucose.model` for the state's units).
    """

    names: tuple[str, ...]
    param_names: tuple[str, ...]
    params: np.ndarray
    x0: np.ndarray

    def index(self, name: str) -> int:
        """Row of patient ``name``.

        Raises:
            ValueError: for a name that is not in the table.
        """
        try:
            return self.names.index(name)
        except ValueError:
            raise ValueError(f"unknown patient {name!r}; known patients: {', '.join(self.names)}") from None

    def column(self, name: str) -> int:
        """Column of parameter ``name`` in :attr:`params`."""
        return self.param_names.index(name)


@functools.cache
def patient_table() -> PatientTable:
    """Read ``params/vpatient_params.csv`` once (cached).

    Raises:
        ImportError: if simglucose is not installed.
    """
    rows = _read_csv("vpatient_params.csv")
    header = list(rows[0])
    param_names = tuple(c for c in header if c not in _LABEL_COLUMNS and c not in X0_COLUMNS)
    params = np.array([[float(r[c]) for c in param_names] for r in rows], dtype=np.float64)
    x0 = np.array([[float(r[c]) for c in X0_COLUMNS] for r in rows], dtype=np.float64)
    params.setflags(write=False)
    x0.setflags(write=False)
    return PatientTable(tuple(r["Name"] for r in rows), param_names, params, x0)


@dataclass(frozen=True)
class SensorParams:
    """A CGM sensor of ``sensor_params.csv``.

    Attributes:
        name: Sensor name.
        pacf: Lag-one coefficient of the AR(1) noise drawn every 15 min.
        gamma, lam, delta, xi: Johnson-SU transform of the AR(1) series [mg/dL for ``lam``, ``xi``].
        sample_time: Minutes between readings.
        min_cgm, max_cgm: Reading range [mg/dL]; readings are clipped to it.
    """

    name: str
    pacf: float
    gamma: float
    lam: float
    delta: float
    xi: float
    sample_time: float
    min_cgm: float
    max_cgm: float


def _device_row(cls: type[_Device], csv_name: str, kind: str, name: str, **renamed: str) -> _Device:
    # Every field but ``name`` is a float column of the same name, unless ``renamed`` gives its column.
    for r in _read_csv(csv_name):
        if r["Name"] == name:
            values = {f.name: float(r[renamed.get(f.name, f.name)]) for f in fields(cls) if f.name != "name"}
            return cls(name=name, **values)
    raise ValueError(f"unknown {kind} {name!r}")


@functools.cache
def sensor_params(name: str = "Navigator") -> SensorParams:
    """Read one sensor's row of ``params/sensor_params.csv`` (cached)."""
    return _device_row(
        SensorParams, "sensor_params.csv", "sensor", name, pacf="PACF", lam="lambda", min_cgm="min", max_cgm="max"
    )


@dataclass(frozen=True)
class PumpParams:
    """An insulin pump of ``pump_params.csv``.

    Attributes:
        name: Pump name.
        min_bolus, max_bolus: Bolus rate limits [U/min].
        inc_bolus: Bolus increment [pmol/min] (simglucose rounds in pmol/min).
        min_basal, max_basal: Basal rate limits [U/min].
        inc_basal: Basal increment [pmol/min].
    """

    name: str
    min_bolus: float
    max_bolus: float
    inc_bolus: float
    min_basal: float
    max_basal: float
    inc_basal: float


@functools.cache
def pump_params(name: str = "Insulet") -> PumpParams:
    """Read one pump's row of ``params/pump_params.csv`` (cached)."""
    return _device_row(PumpParams, "pump_params.csv", "pump", name)
