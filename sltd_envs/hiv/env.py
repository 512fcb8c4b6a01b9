"""Gymnasium shell over :class:`sltd_envs.hiv.cohort.Cohort` (one patient)."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sltd_envs.core.checks import check_bool
from sltd_envs.core.policies import StampsEnvId
from sltd_envs.hiv import policies
from sltd_envs.hiv.cases import HORIZON, VISIT_DAYS, GridDiscretizer, get_case
from sltd_envs.hiv.cohort import OBS_HIGH, OBS_LOW, OBS_NAMES, Cohort
from sltd_envs.hiv.drugs import N_REGIMENS, regimen_name

OBSERVATIONS = ("box", "grid")


#: What the reward of a visit depends on (see ``agents.collect``'s metadata and
#: ``agents.SLTD(reward_inputs=...)``): the regimen's toxicity and the viral load and CD4
#: averaged over the 180 days *after* the visit, i.e. the state at the visit, the action and
#: the interval the action governs. It is neither a function of s_t alone nor of s_{t+1}
#: alone (the toxicity needs the action; the interval's mean is not the end point), so
#: "state_action": r_t is modelled per (t, s_t, a_t).
REWARD_INPUTS = "state_action"


def make_policies(
    case: str, observation: str, discretizer: GridDiscretizer, roles: str = "paper", logging: str = "clinical"
) -> tuple[Any, Any, Any]:
    """The env's ``(target, expert, logging)``: tabular on the grid, discretizing for the Box."""
    target, expert = policies.tabular_policies(case, roles)
    box = observation == "box"
    pi_b = policies.logging_policy(case, target, expert, logging, discretizer if box else None)
    if not box:
        return target, expert, pi_b
    return policies.DiscretizedPolicy(target, discretizer), policies.DiscretizedPolicy(expert, discretizer), pi_b


class HIVTask(StampsEnvId):
    """What :class:`HIVEnv` and its vector env build alike: the case, discretizer and policies."""

    def _init_task(
        self, case: str, observation: str, mutation: bool, roles: str = "paper", logging: str | None = None
    ) -> tuple[spaces.Space, spaces.Discrete]:
        """Check and set the case, observation kind, mutation, roles and logging; return the single-env spaces."""
        self.case = get_case(case, roles)
        if observation not in OBSERVATIONS:
            raise ValueError(f"observation must be one of {OBSERVATIONS}, got {observation!r}")
        self.observation = observation
        self.mutation = check_bool(mutation, "mutation")
        self.roles = roles
        if logging is None:
            logging = policies.DEFAULT_LOGGING[roles]
        if not isinstance(logging, str) or logging not in policies.LOGGING:
            raise ValueError(f"logging must be one of {policies.LOGGING}, got {logging!r}")
        self.logging = logging
        self.reward_inputs = REWARD_INPUTS
        self.horizon = HORIZON
        self.discretizer = GridDiscretizer()
        self.obs_names = OBS_NAMES
        self.target_policy, self.expert_policy, self.logging_policy = make_policies(
            self.case.name, self.observation, self.discretizer, roles, logging
        )
        if self.observation == "box":
            return spaces.Box(OBS_LOW, OBS_HIGH, dtype=np.float32), spaces.Discrete(N_REGIMENS)
        return spaces.Discrete(self.discretizer.n_states), spaces.Discrete(N_REGIMENS)

    @property
    def spec(self) -> Any:
        """The env's spec; setting it also stamps the logging policy with the env id."""
        return StampsEnvId.spec.fget(self)

    @spec.setter
    def spec(self, value: Any) -> None:
        StampsEnvId.spec.fset(self, value)
        pol = self.__dict__.get("logging_policy")
        if pol is not None and pol is not self.__dict__.get("expert_policy") and hasattr(pol, "env_id"):
            pol.env_id = getattr(value, "id", None)


class HIVEnv(HIVTask, gym.Env):
    """
    ## Description

    Antiretroviral therapy of one chronically infected HIV patient over about 14 years,
    on the six-compartment model of Adams, Banks, Kwon & Tran (2004) extended with four
    viral strains (two resistance loci, mutation during infection, fitness costs; see
    :mod:`sltd_envs.hiv.resistance`). The SLTD paper's HIV benchmark (Section
    "Real-world: HIV Data") uses private EuResist records; this open simulator shows the
    same phenomenon: under drug pressure the virus evolves, so the best regimen changes
    within an episode. Each step is a clinical visit: the agent picks a regimen, which is
    taken for the next 180 days.

    ## Action Space

    `Discrete(25)`: the paper's Table "hiv-drugs" (`sltd_envs.hiv.drugs.REGIMENS`), e.g.
    0 = TDF+FTC+EFV, 2 = 3TC+AZT+LPV/r, 3 = TDF+FTC+DRV/r, 17 = DTG+3TC+TDF. Each drug
    has a potency in the RTI or PI channel, resistance alleles scale it, and drugs combine
    by Bliss independence: `ε = 1 − Π_d (1 − potency_d·φ_d)`. The mapping is
    **illustrative, not clinical**.

    ## Observation Space

    `observation="box"` (default): `Box(4,)` float32 with
    `(log10 viral load [copies/mL], CD4 [cells/µL], resistant fraction at RT, at PR)`,
    the clinical measurements at the visit; the viral load is floored at the assay's 50
    copies/mL (1.70) and capped at 7; CD4 in [0, 2000]; the genotype fractions read 0
    when the viral load is below 1000 copies/mL (the test does not amplify).

    `observation="grid"`: `Discrete(100)`, the `GridDiscretizer` cell
    `10·vl_bin + cd4_bin` of the Box observation (viral-load edges 1.85, 2.3, 3, 3.5, 4,
    4.5, 5, 5.5, 6 log10 copies/mL; CD4 edges 100, 200, 300, 400, 500, 600, 750, 900,
    1100 cells/µL). `env.unwrapped.discretizer` maps Box observations to cells in both
    variants.

    ## Rewards

    Per visit, `r = −0.25·log10(V̄) + CD4̄/1000 − toxicity(regimen)`, with `V̄` the
    visit's mean viral load [copies/mL] and `CD4̄` its mean CD4 count [cells/µL]
    (Adams-style: viral load and drug cost penalized, immune response rewarded; scaled so
    a visit scores about −2 to 1). See `sltd_envs.hiv.cases.RewardWeights`.

    ## Starting State

    Untreated chronic infection: the Adams et al. "unhealthy" equilibrium with each
    compartment perturbed by `exp(N(0, 0.1²))`, per-patient parameters (λ1, k1, k2, bE)
    multiplied by `exp(N(0, 0.1²))`, resistant strains at mutation–selection balance,
    and (Case II) the viral subtype drawn (always B under the paper's roles; the draw is
    made either way), all from the env's `np_random`.

    ## Episode End

    * Termination: never (the model has no death state).
    * Truncation: after `T = 28` visits (28 × 180 days ≈ 13.8 years, the paper's 4–6
      month visits over about 14 years) by the `TimeLimit` that `gym.make` adds. Stepping
      the bare env past its horizon raises a `RuntimeError`.

    ## Information

    * `t` (int): visit index of the returned observation;
    * `day` (float): days since the start of therapy;
    * `viral_load` [copies/mL], `cd4` [cells/µL]: the unclipped measurements;
    * `resistant_fraction` (ndarray (2,)): true fractions of virions carrying the RT and
      PR resistance alleles (a copy);
    * `subtype` (int): index of the patient's subtype in the case (always 0 in Case I);
    * `regimen` (str): name of the last regimen given ("" after reset).

    ## Non-stationarity

    Resistant strains, present at mutation–selection balance at the start, take over
    under the drugs they escape, so the transition kernel over the observed cells drifts
    with the treatment history (the paper: "the virus evolves in response to drug
    pressure"). Under TDF+FTC+EFV the RT strain (K103N+M184V, lumped) reaches its set
    point within the first 180-day visit: in this deterministic ODE a strain that can grow
    at all grows at rates of order 0.1/day, and a slower one has a set point below the
    1000 copies/mL failure threshold, so virologic failure arrives at the first follow-up
    visit, not after several (a known limit of the design: a delay of years would need
    stochastic emergence or a two-step mutational path). Under the greedy Case I
    clinical rule (the target's regimen, the second line from the first failing visit) 93%
    of patients fail at visit 1 and 96% by visit 2 (200 patients, seed 0). The
    floor influx of 1e-12 per mL per day (`sltd_envs.hiv.model.FLOOR_INFLUX`) seeds every
    compartment, but it is 10 orders of magnitude below the mutation supply (μ = 3e-5 per
    infection) and does not set the timing. For the same reason mutation rates barely
    matter here; what a subtype changes is which strains a regimen can suppress (its
    genetic barrier). Subtype-B (= the paper's "subtype M", `cases.SUBTYPE_M`) protease
    polymorphisms lower lopinavir (φ 0.35) and atazanavir (0.5); in subtype C the RT
    resistance allele also carries K65R (tenofovir φ 0.3, abacavir 0.6), and its NNRTI
    and protease mutation rates are 10 and 2 times higher (`cases.SUBTYPE_B`, `SUBTYPE_C`).
    The policies below are Markov in (visit, cell), so over the observed cells the process
    is a non-stationary MDP only approximately: the strain mix is hidden state.

    ## Roles: target, expert, population (`roles="paper"`, the default)

    In the paper's experiment sections "behaviour policy" means the target π_tar, the
    policy deferral starts from; the expert π_0 is the clinician deferred to.

    * Case I: target = the first line "estimated using Q-learning" (learned on patients
      whose virus cannot mutate, so blind to resistance; it mostly gives boosted-PI
      regimens); expert = "a second line course of therapy": the guideline second line
      3TC+AZT+LPV/r at every visit of the episode (ε-soft). The second line suppresses the
      evolved RT strain (M184V re-sensitizes to AZT, `drugs.SUSCEPTIBILITY`; boosted LPV
      potency 0.85). Reference virus, one subtype.
    * Case II: target = "a first line therapy typically used for treating patients of
      subtype C", the TDF-sparing 3TC+AZT+LPV/r at every visit; expert = the clinicians'
      first line for "patients of subtype M", TDF+FTC+DRV/r at every visit. Population:
      every patient subtype M (our non-C subtype B; HIV-1 group M contains every subtype, so
      the paper's "subtype C" against "subtype M" can only mean C against the others),
      taken from the paper's text (`cases.CASE2_SUBTYPE_B_SHARE = 1.0`).

    Premise (the expert alone beats the target alone; the paper: 14.12 vs 5.84 and 5.63
    vs 3.29), measured once on 1000 paired episodes (grid variant, seed 0,
    `agents.experiments.hiv.premise`): Case I target 2.700 ± 0.207, expert 7.058 ± 0.156,
    expert − target +4.358 ± 0.182 (paired 2 s.e.); Case II target 4.652 ± 0.161, expert
    15.880 ± 0.219, expert − target +11.228 ± 0.191.

    `roles="0.1.0"` restores sltd 0.1.0: Case I expert = first line TDF+FTC+EFV with the
    second line in cells with viral load ≥ 1000 (a memoryless switch that returns to the
    failing first line once suppressed; target 2.56 ± 0.21 beat it, 0.18 ± 0.20, on 1000
    episodes); Case II target = the subtype-B first line, expert = the subtype-C first line
    (the paper's roles swapped), 60% B / 40% C (a mix chosen from per-subtype outcomes,
    `examples/hiv_case2_diagnostics.py --roles 0.1.0`); logging by the expert.

    ## Who logs the data (`logging=`)

    `env.unwrapped.logging_policy` is the declared logging policy π_b of the batch data
    (`agents.collect(env, env.unwrapped.logging_policy, ...)`). `logging="clinical"` (the
    default of the paper's roles): records as clinicians write them — they start on the
    target's regimen and, at the first visit after the untreated visit 0 whose viral load is
    ≥ 1000 copies/mL, switch to the expert's regimen for good (Case I: the second line after
    a failing first line; Case II: the subtype-M first line after a failing subtype-C one),
    ε-soft throughout (`sltd_envs.hiv.policies.SwitchOnFailure`, history-dependent: a memory
    of failure). The target's actions appear at every visit before failure, the expert's
    after. `logging="expert"`: π_b = π_0 (the default of `roles="0.1.0"`);
    `logging="mixture"`: ½ π_tar + ½ π_0 at every visit (a TabularPolicy).

    `env.unwrapped.reward_inputs = "state_action"`: the reward of visit t depends on the
    regimen a_t (toxicity) and on the 180 days it governs, not on s_t or s_{t+1} alone.

    ## Units

    Viral load in copies/mL (log10 copies/mL in observations), CD4 in cells/µL, time in
    days (one step = one visit = 180 days; `info["day"]`); model state in cells or copies
    per mL (`sltd_envs.hiv.model`); rewards in points per visit (about −2 to 1, see
    Rewards); drug potencies, residual susceptibilities φ and fitness costs are
    dimensionless.

    ## Arguments

    ```python
    import gymnasium as gym
    import sltd_envs
    env = gym.make("sltd/HIV-CaseI-v0")                       # Box observations
    env = gym.make("sltd/HIV-CaseII-v0", observation="grid")  # 100 tabular states
    env = gym.make("sltd/HIV-CaseI-v0", mutation=False)       # the target's training patients
    env = gym.make("sltd/HIV-CaseII-v0", roles="0.1.0")       # sltd 0.1.0's roles and population
    envs = gym.make_vec("sltd/HIV-CaseI-v0", num_envs=1000, vectorization_mode="vector_entry_point")
    ```

    * `case`: `"I"` or `"II"` (set by the registered id).
    * `observation`: `"box"` (default) or `"grid"`.
    * `mutation` (default True): False gives one wild-type strain that never mutates.
    * `roles`: `"paper"` (default) or `"0.1.0"` (see Roles).
    * `logging`: `"clinical"`, `"expert"` or `"mixture"`; `None` (default) takes the role
      set's (`"clinical"` for the paper's, `"expert"` for 0.1.0's).
    * `render_mode`: `"ansi"` (a one-line text summary) or None.

    Target, expert and logging policies: `env.unwrapped.target_policy`, `.expert_policy`
    (`action_probs(obs, t)`; with `observation="grid"` `TabularPolicy` objects with `.table`
    of shape (28, 100, 25), with the Box they discretize internally) and `.logging_policy`
    (see `sltd_envs.hiv.policies`).

    ## Version History

    * v0: initial release. Issue 12: the paper's roles by default (`roles="0.1.0"` keeps
      the old ones), `logging_policy`, `reward_inputs`.
    """

    metadata = {"render_modes": ["ansi"], "render_fps": 1}

    def __init__(
        self,
        render_mode: str | None = None,
        case: str = "I",
        observation: str = "box",
        mutation: bool = True,
        roles: str = "paper",
        logging: str | None = None,
    ) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']}, got {render_mode!r}")
        self.render_mode = render_mode
        self.observation_space, self.action_space = self._init_task(case, observation, mutation, roles, logging)
        self._cohort = Cohort(self.case, 1, mutation=self.mutation)
        self._t = 0
        self._regimen = ""
        self._started = False

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        """Draw a new untreated patient (no reset options)."""
        super().reset(seed=seed)
        if options:
            raise ValueError(f"the HIV env takes no reset options, got {sorted(options)}")
        self._cohort.reset_patients(np.array([0]), [self.np_random])
        self._t = 0
        self._regimen = ""
        self._started = True
        return self._obs(), self._info()

    def step(self, action: int) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        """Give regimen ``action`` for one 180-day visit interval."""
        if not self.action_space.contains(action):
            raise ValueError(f"action {action!r} is not in {self.action_space}")
        if not self._started:
            raise RuntimeError("call reset() before step()")
        if self._t >= self.horizon:
            raise RuntimeError(f"the episode is over after {self.horizon} visits; call reset()")
        reward = float(self._cohort.step(np.array([0]), np.array([int(action)]))[0])
        self._t += 1
        self._regimen = regimen_name(int(action))
        return self._obs(), reward, False, False, self._info()

    def render(self) -> str | None:
        """A one-line text summary of the last visit (``render_mode="ansi"``)."""
        if self.render_mode != "ansi":
            return None
        info = self._info()
        return (
            f"visit {self._t:2d} (day {info['day']:.0f}): VL {info['viral_load']:.3g} copies/mL, "
            f"CD4 {info['cd4']:.0f} cells/uL, resistant RT/PR {info['resistant_fraction'].round(2).tolist()}, "
            f"regimen {self._regimen or '-'}"
        )

    # --- helpers ---------------------------------------------------------------
    def _obs(self) -> Any:
        box = self._cohort.observe()[0]
        return box if self.observation == "box" else int(self.discretizer(box))

    def _info(self) -> dict[str, Any]:
        m = self._cohort.measurements()
        return {
            "t": self._t,
            "day": self._t * VISIT_DAYS,
            "viral_load": float(m["viral_load"][0]),
            "cd4": float(m["cd4"][0]),
            "resistant_fraction": m["resistant_fraction"][0].copy(),
            "subtype": int(self._cohort.subtype[0]),
            "regimen": self._regimen,
        }
