"""Gymnasium shell over :mod:`sltd_envs.glucose.simulator` (one patient)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sltd_envs.core.checks import check_bool
from sltd_envs.core.policies import StampsEnvId
from sltd_envs.core.vector import check_reset_options
from sltd_envs.glucose import policies, task
from sltd_envs.glucose.params import ADOLESCENTS
from sltd_envs.glucose.simulator import EPISODE_MINUTES, BatchSimulator, patient_indices

DEFAULT_SPEED = 5.0  #: drift speed of the paper
RESET_OPTIONS = ("patients", "speed", "drift")


def check_speed(speed: Any) -> float:
    """Validate a drift speed (finite, >= 0) and return it as a float."""
    try:
        value = float(speed)
    except (TypeError, ValueError):
        raise TypeError(f"speed must be a number, got {speed!r}") from None
    if not math.isfinite(value) or value < 0:
        raise ValueError(f"speed must be finite and >= 0, got {speed!r}")
    return value


def check_pool(patients: Sequence[str]) -> tuple[str, ...]:
    """Validate the pool that patient pairs are drawn from (>= 2 distinct adolescents)."""
    if isinstance(patients, str):
        raise TypeError("patients must be a sequence of patient names, not one string")
    pool = tuple(patients)
    patient_indices(pool)  # raises for unknown names
    if len(set(pool)) < 2:
        raise ValueError(f"patients must hold at least two distinct names to draw a drifting pair, got {pool}")
    return pool


def check_original(original_patient: str | None, pool: tuple[str, ...]) -> tuple[int | None, np.ndarray]:
    """Validate ``original_patient`` against the pool and return its row and patient b's candidate rows.

    Args:
        original_patient: The fixed patient a, or None to draw a from ``pool`` too.
        pool: Validated pool of patient names (:func:`check_pool`).

    Returns:
        The original patient's row in the patient table (None when not fixed) and the
        rows patient b is drawn from: ``pool`` without the original patient.

    Raises:
        ValueError: for an unknown name, or when the pool holds no other patient.
        TypeError: for something that is not a string or None.
    """
    pool_rows = patient_indices(pool)
    if original_patient is None:
        return None, pool_rows
    if not isinstance(original_patient, str):
        raise TypeError(f"original_patient must be a patient name or None, got {original_patient!r}")
    try:
        row = int(patient_indices([original_patient])[0])
    except ValueError:
        raise ValueError(
            f"unknown original_patient {original_patient!r}; choose from {', '.join(ADOLESCENTS)}"
        ) from None
    others = np.unique(pool_rows[pool_rows != row])
    if others.size == 0:
        raise ValueError(f"patients {pool} hold no patient other than original_patient {original_patient!r}")
    return row, others


def pair_from_option(value: Any) -> tuple[str, str]:
    """``options["patients"]``: a pair of names (a, b), or one name for a patient without drift."""
    if isinstance(value, str):
        value = (value, value)
    try:
        a, b = value
    except (TypeError, ValueError):
        raise ValueError(f"options['patients'] must be a (patient_a, patient_b) pair of names, got {value!r}") from None
    patient_indices([a, b])
    return a, b


class DiabetesTask(StampsEnvId):
    """What :class:`DiabetesDriftEnv` and its vector env build alike: the checked arguments and the policies."""

    def _init_task(
        self, speed: float, reward: str, patients: Sequence[str], drift: bool, original_patient: str | None
    ) -> tuple[spaces.Discrete, spaces.Discrete]:
        """Check and set the constructor's task arguments and the policies; return the single-env spaces."""
        if reward not in task.REWARDS:
            raise ValueError(f"reward must be one of {task.REWARDS}, got {reward!r}")
        self.speed = check_speed(speed)
        self.reward_kind = reward
        self.patients = check_pool(patients)
        self.drift = check_bool(drift, "drift")
        self.horizon = task.HORIZON
        self.reward_inputs = task.REWARD_INPUTS[reward]
        self.target_policy = policies.target_policy(reward)
        self.expert_policy = policies.expert_policy(reward)
        # Who logs the batch data: the clinicians, i.e. the epsilon-greedy expert pi_0
        # (the paper's "epsilon-greedy version" of the drift-learned policy).
        self.logging_policy = self.expert_policy
        self.original_patient = original_patient
        self._original_row, self._b_rows = check_original(original_patient, self.patients)
        self._pool_rows = patient_indices(self.patients)
        return spaces.Discrete(task.N_BINS), spaces.Discrete(task.N_ACTIONS)


class DiabetesDriftEnv(DiabetesTask, gym.Env):
    """
    ## Description

    A day in the life of a type-1 diabetic adolescent whose physiology drifts into that
    of another adolescent, on the UVa/Padova simulator as packaged in simglucose (the
    SLTD paper's Diabetes benchmark, Section "Real-world simulator: Diabetes Data" and
    Appendix "Diabetes simulator"). Every 15 minutes the agent picks a bolus and a basal
    insulin rate from the discretized CGM reading; meals arrive at random times.

    ## Action Space

    `Discrete(25)`: action `a = 5 * i + j` delivers the bolus level `i` and the basal
    level `j` (rates in U/min, held for the whole 15-minute step):

    | index | bolus [U/min] (U per step) | basal [U/min] |
    |---|---|---|
    | 0 | 0 (0) | 0 |
    | 1 | 0.02 (0.3) | 0.005 |
    | 2 | 0.05 (0.75) | 0.01 |
    | 3 | 0.1 (1.5) | 0.02 |
    | 4 | 0.2 (3) | 0.04 |

    Adolescent steady-state basal rates are 0.009-0.015 U/min, and carb ratios 4-23 g/U.
    The paper's dose tables (up to 11.5 U/min) cannot be used as printed: simglucose's
    pump takes U/min, and such rates kill within minutes. Action 0 gives no insulin (BG
    climbs past 600 mg/dL within the day), while repeated large doses cause severe
    hypoglycemia. The Insulet pump limits (0-30 U/min each, 0.05 pmol/min increments)
    apply.

    ## Observation Space

    `Discrete(13)`: the bin of the 15-minute mean CGM reading. Bin `k` is
    `(edge[k-1], edge[k]]` with edges 0, 29.2, 58.5, 87.8, 116.9, 146.2, 175.4, 204.6,
    233.9, 263.1, 292.3, 321.6, 365.4 mg/dL, and bin 12 is above 365.4 mg/dL. This is the
    paper's Table "diabetes_bg", which as printed leaves (321.6, 350.8] uncovered; here
    that gap belongs to bin 11, so bin 11 is (321.6, 365.4] and the bins partition
    (0, inf). The CGM is clipped to [32, 600] mg/dL, so bin 0 never occurs.

    ## Rewards

    Kovatchev's risk index `risk(BG) = 10 * (1.509 * (ln(BG)**1.084 - 5.381))**2` of the
    step-mean CGM (CGM_0 is the reading at reset, CGM_{t+1} the one after step t):

    * `reward="risk_diff"` (default; 0.1.0's reward): simglucose's `risk_diff`,
      `risk(CGM_t) - risk(CGM_{t+1})`. It telescopes: a day's return is
      `risk(CGM_0) - risk(CGM_end)`, the start risk minus the end-of-day risk (at most
      the start risk, 1.7-4.1 for adolescent#001), whatever happened in between.
    * `reward="normalized_risk"` (the reward of the paper table,
      `agents.experiments.diabetes`): `2 * (26.5 - risk(CGM_{t+1})) / 96`, so a full day
      sums to `2 * (26.5 - mean risk)`, the daily score of the simulator the paper's is
      "modified from" (Chandak et al. 2020; `sltd_envs.glucose.task.NORMALIZED_RISK_OFFSET`
      cites the line). A severe termination at step `t` (0-based: `t + 1` steps taken)
      pays `2 * (26.5 - risk_last) * (96 - t) / 96` on that step: the last risk is held
      for the rest of the day, so the return is still `2 * (26.5 - mean risk)` over 96
      risks. On this scale the paper's 36.9 and 13.2 mean daily risks of 8.05 and 19.9.
    * `reward="risk"`: `-risk(CGM_{t+1})` at every step, with no lump sum.

    `unwrapped.reward_inputs` declares what the reward depends on (for the agents):
    `"next_state"` for `normalized_risk` and `risk` (CGM_{t+1}), `"state_action"` for
    `risk_diff` (it depends on both CGM_t and CGM_{t+1}); see `task.REWARD_INPUTS`.
    The env's `target_policy` and `expert_policy` are the ones learned under its reward
    (`sltd_envs.glucose.policies`; `risk` uses the `risk_diff` ones), and
    `unwrapped.logging_policy`, who logs the batch data, is the epsilon-greedy expert.

    ## Starting State

    Midnight, patient a's initial state from `vpatient_params.csv` (stomach empty,
    steady state under its basal). With `original_patient` set (the registered
    `sltd/DiabetesDrift-v0` sets `"adolescent#001"`), a is that patient and b is drawn
    uniformly from the other members of `patients`; with `original_patient=None` (the
    bare class's default) the pair (a, b) is drawn uniformly among distinct members of
    `patients`; meals follow simglucose's `RandomScenario` (six
    meals with probabilities .95/.3/.95/.3/.95/.3 around 7:00, 9:30, 12:00, 15:00, 18:00
    and 21:30), drawn from the env's `np_random`.

    ## Episode End

    * Termination: when the step-mean true BG leaves [10, 600] mg/dL (simglucose's
      severe-glucose bounds, `T1DSimEnv.step`).
    * Truncation: after `T = 96` steps (24 h) by the `TimeLimit` that `gym.make` adds.
      Stepping the bare env past its horizon, or after a termination, raises a
      `RuntimeError`.

    ## Information

    `info` after `reset` and every step (all floats unless noted):

    * `t` (int): step index of the returned observation;
    * `cgm`: the raw step-mean CGM [mg/dL] the observation bins; `bg`: step-mean true
      BG [mg/dL]; `risk`: risk index of `cgm`;
    * `drift_weight`: weight `w` of patient a at the last simulated minute;
    * `insulin`: mean delivered insulin over the step [U/min]; `cho`: carbohydrate
      eaten during the step [g];
    * `patient_a`, `patient_b` (int): indices into `ADOLESCENTS` (`adolescent#001` is 0).

    ## Non-stationarity

    Every simulated minute `t` (0-1439 after midnight), the dynamic parameters are
    `w * a + (1 - w) * b` with `w(t) = cos(t * speed * 0.0005) * 0.5 + 0.5`; with the
    default `speed = 5`, `w` falls from 1 at midnight to 0.5 at about 10:28 and 0.05 at
    midnight. Names and ids are not interpolated, and the state stays continuous.
    `reset(options={"drift": False})` keeps patient a all day (the target policy's
    training setting).

    The paper drifts "the adolescent patient properties to an alternative patient" and
    learns the target "on the dynamics of the original patient". The registered env
    therefore fixes the original patient a = `adolescent#001` (simglucose's own default
    patient, `T1DSimEnv(patient_name=None)`), so every episode starts as the patient the
    target policy was learned on and drifts towards one of the nine others, drawn per
    episode. Drawing a at random as well (`original_patient=None`) makes the population
    at every hour the same with and without drift, so a target learned on random
    stationary patients would not be hurt by the drift.

    ## Units

    Glucose in mg/dL, insulin in U/min, carbohydrate in g, time in minutes (decision
    steps of 15 minutes). The model's state units are in :mod:`sltd_envs.glucose.model`.

    ## Arguments

    ```python
    import gymnasium as gym
    import sltd_envs
    env = gym.make("sltd/DiabetesDrift-v0")
    env = gym.make("sltd/DiabetesDrift-v0", reward="normalized_risk")  # the paper table's scale
    env = gym.make("sltd/DiabetesDrift-v0", speed=10.0, reward="risk", render_mode="rgb_array")
    env = gym.make("sltd/DiabetesDrift-v0", original_patient="adolescent#004")
    obs, info = env.reset(seed=0, options={"patients": ("adolescent#001", "adolescent#007")})
    obs, info = env.reset(options={"patients": "adolescent#003", "drift": False})
    envs = gym.make_vec("sltd/DiabetesDrift-v0", num_envs=1000, vectorization_mode="vector_entry_point")
    ```

    * `speed` (default 5): drift speed, finite and >= 0.
    * `reward`: `"risk_diff"` (default), `"normalized_risk"` or `"risk"`.
    * `patients`: the names pairs are drawn from (default the ten adolescents).
    * `original_patient`: patient a of every episode, one of the ten adolescents, or
      None to draw a from `patients` too. The bare class defaults to None; the
      registered `sltd/DiabetesDrift-v0` passes `"adolescent#001"`
      (`gym.make("sltd/DiabetesDrift-v0", original_patient=None)` restores random pairs).
      Patient b is drawn from `patients` without the original patient.
    * `drift` (default True): False keeps patient a all day.
    * `reset(options=...)`: `patients` (a pair of names, or one name), `speed` and
      `drift` override the constructor's values for that episode only (an explicit
      `patients` pair overrides `original_patient` too).

    The parameter files come from the installed simglucose package
    (`pip install --no-deps simglucose==0.2.11`); simglucose itself is never imported.

    ## Version History

    * v0: initial release; `reward="normalized_risk"`, `reward_inputs` and
      `logging_policy` added later (the default reward is unchanged).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(
        self,
        render_mode: str | None = None,
        speed: float = DEFAULT_SPEED,
        reward: str = "risk_diff",
        patients: Sequence[str] = ADOLESCENTS,
        drift: bool = True,
        original_patient: str | None = None,
    ) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']}, got {render_mode!r}")
        self.render_mode = render_mode
        self.observation_space, self.action_space = self._init_task(speed, reward, patients, drift, original_patient)
        self._sim = BatchSimulator(1)
        self._t = 0
        self._cgm = 0.0  # step-mean CGM of the last observation [mg/dL]
        self._episode: tuple[str, str, float, bool] | None = None
        # Per-minute history of the current day, for render(); bounded by the day length.
        self._hist = np.zeros((5, EPISODE_MINUTES + 1))  # bg, cgm, insulin, cho, weight
        self._hist_len = 0
        self._terminated = False

    # --- Gymnasium API -------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[int, dict[str, Any]]:
        """Start a day at midnight; see the class docstring for ``options``."""
        super().reset(seed=seed)
        options = check_reset_options(options, RESET_OPTIONS)
        speed = check_speed(options.get("speed", self.speed))
        drift = check_bool(options.get("drift", self.drift), "options['drift']")
        if "patients" in options:
            a, b = pair_from_option(options["patients"])
            rows = patient_indices([a, b])
        elif self._original_row is not None:
            rows = np.array([self._original_row, self.np_random.choice(self._b_rows)])
        else:
            rows = self.np_random.choice(self._pool_rows, size=2, replace=False)
        self._sim.reset(self.np_random, rows[None, :], speed, drift)
        self._episode = (ADOLESCENTS[rows[0]], ADOLESCENTS[rows[1]], speed, drift)
        self._t = 0
        self._cgm = float(self._sim.cgm[0])
        self._hist[:, 0] = (self._sim.bg[0], self._cgm, 0.0, 0.0, self._sim.weights()[0])
        self._hist_len = 1
        self._terminated = False
        info = self._info(bg=float(self._sim.bg[0]), insulin=0.0, cho=0.0)
        return int(task.glucose_bin(self._cgm)), info

    def step(self, action: int) -> tuple[int, float, bool, bool, dict[str, Any]]:
        """Deliver the action's doses for 15 minutes; see the class docstring."""
        if not self.action_space.contains(action):
            raise ValueError(f"action {action!r} is not in {self.action_space}")
        if self._episode is None:
            raise RuntimeError("call reset() before step()")
        if self._t >= self.horizon:
            raise RuntimeError(f"the episode is over after {self.horizon} steps; call reset()")
        if self._terminated:
            raise RuntimeError("the episode terminated (severe glucose); call reset()")
        bolus, basal = task.action_doses(int(action))
        trace = self._sim.advance(bolus[None], basal[None], task.STEP_MINUTES)
        cgm, bg = float(trace.cgm[:, 0].mean()), float(trace.bg[:, 0].mean())
        terminated = self._terminated = bool(task.severe(bg))
        reward = float(task.step_reward(self.reward_kind, self._cgm, cgm, self._t, terminated))
        self._cgm = cgm
        self._t += 1
        k = self._hist_len
        n = task.STEP_MINUTES
        self._hist[:, k : k + n] = np.stack(
            [trace.bg[:, 0], trace.cgm[:, 0], trace.insulin[:, 0], trace.cho[:, 0], trace.weight[:, 0]]
        )
        self._hist_len = k + n
        info = self._info(bg=bg, insulin=float(trace.insulin[:, 0].mean()), cho=float(trace.cho[:, 0].sum()))
        return int(task.glucose_bin(cgm)), reward, terminated, False, info

    def render(self) -> np.ndarray | None:
        """An RGB frame of the day so far (CGM and true BG, doses, meals, drift weight)."""
        if self.render_mode != "rgb_array":
            return None
        from sltd_envs.glucose.render import day_frame

        k = max(self._hist_len, 1)
        bg, cgm, insulin, cho, weight = self._hist[:, :k]
        a, b, speed, drift = self._episode or ("?", "?", self.speed, self.drift)
        title = f"{a} -> {b} (speed {speed:g})" if drift else f"{a} (no drift)"
        return day_frame(np.arange(k), bg, cgm, insulin, cho, weight, title=f"t={self._t}  {title}")

    # --- helpers ---------------------------------------------------------------
    def _info(self, bg: float, insulin: float, cho: float) -> dict[str, Any]:
        pair = self._sim.pair[0]
        return {
            "t": self._t,
            "cgm": self._cgm,
            "bg": bg,
            "risk": float(task.risk(self._cgm)),
            "drift_weight": float(self._sim.last_weights()[0]),
            "insulin": insulin,
            "cho": cho,
            "patient_a": int(pair[0]),
            "patient_b": int(pair[1]),
        }
