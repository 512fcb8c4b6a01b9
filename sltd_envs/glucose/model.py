"""The UVa/Padova type-1 diabetes model of simglucose, vectorized over N patients.

Pure numpy, no Gymnasium. It reproduces ``simglucose.patient.t1dpatient.T1DPatient.model``
(simglucose 0.2.11) term by term, with every ``if`` turned into ``np.where``/``np.maximum``
so that one call evaluates N patients with N different parameter sets at once.

State ``x`` has shape (13, N) (one column per patient, so each state row is contiguous):

| row | symbol | meaning | unit |
|---|---|---|---|
| 0 | Qsto1 | glucose in the stomach, solid phase | mg |
| 1 | Qsto2 | glucose in the stomach, liquid phase | mg |
| 2 | Qgut | glucose in the gut | mg |
| 3 | Gp | plasma glucose | mg/kg |
| 4 | Gt | tissue glucose | mg/kg |
| 5 | Ip | plasma insulin | pmol/kg |
| 6 | X | insulin action on glucose utilization | pmol/L |
| 7 | I' | delayed insulin signal | pmol/L |
| 8 | XL | insulin action on glucose production | pmol/L |
| 9 | Il | liver insulin | pmol/kg |
| 10 | Isc1 | subcutaneous insulin, compartment 1 | pmol/kg |
| 11 | Isc2 | subcutaneous insulin, compartment 2 | pmol/kg |
| 12 | Gs | subcutaneous glucose | mg/kg |

Blood glucose is ``BG = Gs / Vg`` [mg/dL]. Inputs are carbohydrate intake ``cho`` [g/min]
and insulin ``insulin`` [U/min], held constant within each minute as simglucose does.

Parameters are an array of shape (len(MODEL_PARAMS), N): the rows are named by
:data:`MODEL_PARAMS` and hold the CSV's values in simglucose's units. The parameters
that do not depend on the state are folded into :class:`MinuteCoefficients` once per
minute, so the four right-hand-side calls of an RK4 step do only state-dependent work.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

N_STATE = 13  #: length of the state vector
GS = 12  #: row of the subcutaneous glucose Gs [mg/kg]

#: Parameters the right-hand side and the observation read, in row order.
MODEL_PARAMS: tuple[str, ...] = (
    "kmax", "kmin", "b", "d", "kabs", "f", "BW", "kp1", "kp2", "kp3", "Fsnc", "ke1", "ke2", "k1", "k2",
    "Vm0", "Vmx", "Km0", "m1", "m2", "m4", "m30", "ka1", "ka2", "kd", "Vi", "p2u", "Ib", "ki", "ksc",
    "Vg", "u2ss",
)  # fmt: skip
_P = {name: i for i, name in enumerate(MODEL_PARAMS)}
VG = _P["Vg"]  #: row of the glucose distribution volume Vg [dL/kg]
BW = _P["BW"]  #: row of the body weight [kg]

U_TO_PMOL = 6000.0  #: [pmol/U] insulin unit conversion used by simglucose
MG_PER_G = 1000.0  #: [mg/g]

#: States whose derivative simglucose zeroes while they are negative (``dx *= x >= 0``):
#: the glucose and insulin masses that its adaptive solver keeps (all but) non-negative.
CLAMPED = (slice(3, 6), slice(9, 13))

#: For each row, the state feeding its one linear inflow (rows 0, 2 and 10 have none: gain 0).
#: 1 <- 0 (kmax), 3 <- 4 (k2), 4 <- 3 (k1), 5 <- 9 (m1), 6 <- 5 (p2u/Vi), 7 <- 5 (ki/Vi),
#: 8 <- 7 (ki), 9 <- 5 (m2), 11 <- 10 (kd), 12 <- 3 (ksc).
_SOURCE = np.array([0, 0, 0, 4, 3, 9, 5, 5, 7, 5, 0, 10, 3])

# Extended parameter rows. The fast right-hand side writes the linear part of dx/dt as
# ``decay * x + gain * x[_SOURCE] + inflow``. ``decay`` and ``gain`` are linear in the
# parameters (sums of rates), except gain rows 6 and 7 (p2u/Vi, ki/Vi), so they can be
# stored beside the parameters and mixed with them in one operation per minute; the two
# ratios are recomputed after mixing.
DECAY = slice(0, N_STATE)  #: rows of the extended array holding ``decay``
GAIN = slice(N_STATE, 2 * N_STATE)  #: rows holding ``gain``
BASE = slice(2 * N_STATE, 2 * N_STATE + len(MODEL_PARAMS))  #: rows holding the MODEL_PARAMS
N_EXTENDED = BASE.stop  #: number of extended parameter rows


def extend_params(p: np.ndarray) -> np.ndarray:
    """Extended parameter array (``decay``, ``gain``, then the base parameters), (N_EXTENDED, N).

    Args:
        p: Base parameters, shape (len(MODEL_PARAMS), N), rows named by :data:`MODEL_PARAMS`.
    """
    p = np.asarray(p, dtype=np.float64)
    g = {name: p[i] for i, name in enumerate(MODEL_PARAMS)}
    zero = np.zeros_like(g["kmax"])
    decay = [-g["kmax"], zero, -g["kabs"], -g["k1"], -g["k2"], -(g["m2"] + g["m4"]), -g["p2u"], -g["ki"], -g["ki"],
             -(g["m1"] + g["m30"]), -(g["ka1"] + g["kd"]), -g["ka2"], -g["ksc"]]  # fmt: skip
    gain = [zero, g["kmax"], zero, g["k2"], g["k1"], g["m1"], g["p2u"] / g["Vi"], g["ki"] / g["Vi"], g["ki"], g["m2"],
            zero, g["kd"], g["ksc"]]  # fmt: skip
    return np.concatenate([np.stack(decay), np.stack(gain), p])


class MinuteCoefficients(NamedTuple):
    """State-independent terms of the right-hand side for one minute (arrays over N patients)."""

    p: np.ndarray  #: (len(MODEL_PARAMS), N) parameters of this minute
    decay: np.ndarray  #: (13, N) linear self-coefficient of each state [1/min]
    gain: np.ndarray  #: (13, N) coefficient of the linear inflow from state ``_SOURCE[row]`` [1/min]
    inflow: np.ndarray  #: (13, N) inputs: meal [mg/min], -Fsnc, -p2u Ib, insulin [pmol/kg/min]
    dbar: np.ndarray  #: Dbar = last_Qsto + 1000 last_foodtaken [mg]
    has_dbar: np.ndarray  #: bool, Dbar > 0 (else kgut = kmax)
    all_dbar: bool  #: every patient has Dbar > 0
    aa2: np.ndarray  #: 2 aa = 5 / (Dbar (1 - b)) [1/mg]
    cc2: np.ndarray  #: 2 cc = 5 / (Dbar d) [1/mg]
    aa2_b_dbar: np.ndarray  #: 2 aa b Dbar (dimensionless)
    cc2_d_dbar: np.ndarray  #: 2 cc d Dbar (dimensionless)
    kgut_half: np.ndarray  #: (kmax - kmin) / 2 [1/min]
    rat_gain: np.ndarray  #: f kabs / BW [1/(kg min)]


def minute_coefficients(
    ext: np.ndarray,
    cho: np.ndarray,
    insulin: np.ndarray,
    last_qsto: np.ndarray,
    last_foodtaken: np.ndarray,
    inflow: np.ndarray | None = None,
) -> MinuteCoefficients:
    """Fold the inputs and the state-independent parameter terms of one minute.

    Args:
        ext: Extended parameters of this minute, (N_EXTENDED, N) (see
            :func:`extend_params`); gain rows 6 and 7 are recomputed in place, since the
            ratio of mixed parameters is not the mix of their ratios.
        cho: Carbohydrate eaten this minute [g/min], shape (N,).
        insulin: Insulin delivered this minute [U/min], shape (N,).
        last_qsto: Stomach content at the onset of the current meal [mg], shape (N,).
        last_foodtaken: Carbohydrate eaten since that onset [g], shape (N,).
        inflow: Optional (13, N) buffer to fill (saves an allocation per minute).
    """
    p = ext[BASE]
    gain = ext[GAIN]
    vi = p[_P["Vi"]]
    np.divide(p[_P["p2u"]], vi, out=gain[6])
    np.divide(p[_P["ki"]], vi, out=gain[7])
    if inflow is None:
        inflow = np.zeros((N_STATE, p.shape[1]))
    inflow[0] = cho * MG_PER_G
    inflow[3] = -p[_P["Fsnc"]]
    inflow[6] = -p[_P["p2u"]] * p[_P["Ib"]]
    inflow[10] = insulin * U_TO_PMOL / p[BW]
    # simglucose's issue #41: Dbar is in mg, so the food taken (g) is scaled by 1000.
    dbar = last_qsto + last_foodtaken * MG_PER_G
    has_dbar = dbar > 0
    safe = np.where(has_dbar, dbar, 1.0)  # the value is discarded where Dbar = 0; avoids 1/0
    b, d = p[_P["b"]], p[_P["d"]]
    aa2 = 5.0 / (safe * (1.0 - b))
    cc2 = 5.0 / (safe * d)
    return MinuteCoefficients(
        p=p,
        decay=ext[DECAY],
        gain=gain,
        inflow=inflow,
        dbar=dbar,
        has_dbar=has_dbar,
        all_dbar=bool(has_dbar.all()),
        aa2=aa2,
        cc2=cc2,
        aa2_b_dbar=aa2 * b * dbar,
        cc2_d_dbar=cc2 * d * dbar,
        kgut_half=(p[_P["kmax"]] - p[_P["kmin"]]) / 2.0,
        rat_gain=p[_P["f"]] * p[_P["kabs"]] / p[BW],
    )


_EXP_CAP = 80.0  #: exp(80) ~ 5.5e34 is finite; 2 / (exp(80) + 1) is 0 to double precision


def rhs(x: np.ndarray, c: MinuteCoefficients) -> np.ndarray:
    """Time derivative of the state, ``dx/dt`` [state units per minute], shape (13, N).

    The same numbers as :func:`rhs_reference` (simglucose's equations) up to rounding,
    in about half the numpy calls: the linear terms of all 13 rows are three whole-array
    operations (``decay * x + gain * x[_SOURCE] + inflow``); only the nonlinear terms
    (gastric emptying, glucose production, renal excretion, Michaelis-Menten uptake) and
    row 5's two extra inflows are added row by row. ``tanh(u) = 1 - 2 / (exp(2u) + 1)``
    because numpy's exp is several times faster than its tanh; the argument is capped
    where ``exp`` would overflow (tanh is exactly 1.0 in float64 there).
    """
    p = c.p
    dx = c.decay * x
    dx += c.gain * x[_SOURCE]
    dx += c.inflow
    dx[5] += p[_P["ka1"]] * x[10] + p[_P["ka2"]] * x[11]

    # kgut = kmin + (kmax - kmin)/2 * (tanh(aa (q - b Dbar)) - tanh(cc (q - d Dbar)) + 2), and
    # tanh(u) - tanh(v) = 2 / (exp(2v) + 1) - 2 / (exp(2u) + 1).
    qsto = x[0] + x[1]
    eu = np.exp(np.minimum(c.aa2 * qsto - c.aa2_b_dbar, _EXP_CAP))
    ev = np.exp(np.minimum(c.cc2 * qsto - c.cc2_d_dbar, _EXP_CAP))
    kgut = p[_P["kmin"]] + c.kgut_half * (2.0 / (ev + 1.0) - 2.0 / (eu + 1.0) + 2.0)
    if not c.all_dbar:  # only before a patient's first meal
        kgut = np.where(c.has_dbar, kgut, p[_P["kmax"]])
    gut_flow = kgut * x[1]
    dx[1] -= gut_flow
    dx[2] += gut_flow

    egp = np.maximum(p[_P["kp1"]] - p[_P["kp2"]] * x[3] - p[_P["kp3"]] * x[8], 0.0)
    renal = p[_P["ke1"]] * np.maximum(x[3] - p[_P["ke2"]], 0.0)
    dx[3] += egp + c.rat_gain * x[2] - renal
    dx[4] -= (p[_P["Vm0"]] + p[_P["Vmx"]] * x[6]) * x[4] / (p[_P["Km0"]] + x[4])

    # Clamp only when needed: the clamped compartments are almost always non-negative.
    for rows in CLAMPED:
        block = x[rows]
        if block.min() < 0:
            dx[rows] *= block >= 0
    return dx


def rhs_reference(x: np.ndarray, c: MinuteCoefficients) -> np.ndarray:
    """Time derivative of the state, ``dx/dt`` [state units per minute], shape (13, N).

    Term by term the same as simglucose's ``T1DPatient.model``, in its order; see the
    module docstring for the state rows and their units. :func:`rhs` computes the same
    numbers with fewer numpy calls and is what the simulator uses; the tests check that
    the two agree.
    """
    p = c.p
    kmax, kmin, kabs, bw = p[_P["kmax"]], p[_P["kmin"]], p[_P["kabs"]], p[BW]
    k1, k2, ki, ksc = p[_P["k1"]], p[_P["k2"]], p[_P["ki"]], p[_P["ksc"]]
    m1, m2, ka1, ka2, kd = p[_P["m1"]], p[_P["m2"]], p[_P["ka1"]], p[_P["ka2"]], p[_P["kd"]]
    p2u = p[_P["p2u"]]
    meal = c.inflow[0]  # [mg/min]
    insulin = c.inflow[10]  # [pmol/kg/min]
    dbar = c.dbar
    safe = np.where(c.has_dbar, dbar, 1.0)
    dx = np.empty_like(x)

    qsto = x[0] + x[1]
    aa = 5 / (2 * safe * (1 - p[_P["b"]]))
    cc = 5 / (2 * safe * p[_P["d"]])
    kgut = kmin + (kmax - kmin) / 2 * (
        np.tanh(aa * (qsto - p[_P["b"]] * dbar)) - np.tanh(cc * (qsto - p[_P["d"]] * dbar)) + 2
    )
    kgut = np.where(c.has_dbar, kgut, kmax)
    dx[0] = -kmax * x[0] + meal
    dx[1] = kmax * x[0] - x[1] * kgut
    dx[2] = kgut * x[1] - kabs * x[2]

    rat = p[_P["f"]] * kabs * x[2] / bw
    egpt = p[_P["kp1"]] - p[_P["kp2"]] * x[3] - p[_P["kp3"]] * x[8]
    uiit = p[_P["Fsnc"]]
    et = np.where(x[3] > p[_P["ke2"]], p[_P["ke1"]] * (x[3] - p[_P["ke2"]]), 0.0)
    dx[3] = np.maximum(egpt, 0) + rat - uiit - et - k1 * x[3] + k2 * x[4]
    dx[3] = (x[3] >= 0) * dx[3]
    vmt = p[_P["Vm0"]] + p[_P["Vmx"]] * x[6]
    uidt = vmt * x[4] / (p[_P["Km0"]] + x[4])
    dx[4] = -uidt + k1 * x[3] - k2 * x[4]
    dx[4] = (x[4] >= 0) * dx[4]

    dx[5] = -(m2 + p[_P["m4"]]) * x[5] + m1 * x[9] + ka1 * x[10] + ka2 * x[11]
    it = x[5] / p[_P["Vi"]]
    dx[5] = (x[5] >= 0) * dx[5]
    dx[6] = -p2u * x[6] + p2u * (it - p[_P["Ib"]])
    dx[7] = -ki * (x[7] - it)
    dx[8] = -ki * (x[8] - x[7])
    dx[9] = -(m1 + p[_P["m30"]]) * x[9] + m2 * x[5]
    dx[9] = (x[9] >= 0) * dx[9]
    dx[10] = insulin - (ka1 + kd) * x[10]
    dx[10] = (x[10] >= 0) * dx[10]
    dx[11] = kd * x[10] - ka2 * x[11]
    dx[11] = (x[11] >= 0) * dx[11]
    dx[12] = -ksc * x[12] + ksc * x[3]
    dx[12] = (x[12] >= 0) * dx[12]
    return dx


def blood_glucose(x: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Observed blood glucose ``Gs / Vg`` [mg/dL], shape (N,)."""
    return x[GS] / p[VG]


#: Below this BG [mg/dL] the risk saturates at 100 (simglucose's later releases do the
#: same; 0.2.11 returns 0 for BG in (0, 1) and 1.8e308 at 0).
RISK_BG_FLOOR = 20.0


def risk(bg: np.ndarray | float) -> np.ndarray:
    """Kovatchev's risk index of one glucose value, ``10 * fBG**2`` (dimensionless).

    ``fBG = 1.509 * (ln(BG)**1.084 - 5.381)``; the risk is zero at BG ~ 112.5 mg/dL and
    about 7.8 at 70 and 180 mg/dL. BG below :data:`RISK_BG_FLOOR` counts as the floor, so
    the result is always finite.
    """
    bg = np.maximum(np.asarray(bg, dtype=np.float64), RISK_BG_FLOOR)
    fbg = 1.509 * (np.log(bg) ** 1.084 - 5.381)
    return 10.0 * fbg**2
