"""Gymnasium shell over :mod:`sltd_envs.synthetic.model`."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sltd_envs.core.policies import StampsEnvId, TabularPolicy
from sltd_envs.core.sampling import categorical_one
from sltd_envs.synthetic import model
from sltd_envs.synthetic.model import SyntheticParams


class SyntheticTask(StampsEnvId):
    """What :class:`SyntheticEnv` and its vector env build alike: the params, horizon and policies.

    Declarations read by the agents (set by :meth:`_init_task`):

    * ``reward_inputs = "state"``: the reward of step ``t`` is ``r(s_t)``, whatever the
      action (``R[t, s, a] = r(s)``); :func:`agents.collect` records it in the dataset
      metadata and :class:`agents.SLTD` then pools its reward posterior over actions.
    * ``logging_policy``: the policy that logs the batch data, pi_b; here the expert pi_0
      (the default of issue 12's "who logs the data"), recorded by :func:`agents.collect`.
    """

    #: What the step reward depends on: ``"state"``, ``"state_action"`` or ``"next_state"``.
    reward_inputs = "state"
    #: The pure model module the shells step (v1's task sets its own; the shells are shared).
    _model = model

    def _init_task(self, params: SyntheticParams | None) -> tuple[spaces.Discrete, spaces.Discrete]:
        """Check and set ``params``, the horizon and the two policies; return the single-env spaces."""
        if params is not None and not isinstance(params, SyntheticParams):
            raise TypeError(f"params must be a SyntheticParams, got {type(params).__name__}")
        self.params = params or SyntheticParams()
        self.horizon = model.HORIZON
        self.target_policy = TabularPolicy(model.target_table(self.params), name="target")
        self.expert_policy = TabularPolicy(model.expert_table(self.params), name="expert")
        self.logging_policy = self.expert_policy  # pi_b = pi_0: the clinicians log the data
        return spaces.Discrete(model.N_STATES), spaces.Discrete(model.N_ACTIONS)


class SyntheticEnv(SyntheticTask, gym.Env):
    """
    ## Description

    The synthetic non-stationary MDP of the SLTD paper (Section "Synthetic Data",
    Appendix "Discrete Toy Data"). Eight states form a corridor from the start state 0
    towards an absorbing sink 7, through three *risky* states 2, 3, 4 from which the
    agent may fall into the trap state 6. A fixed ML *target* policy is unsafe in the
    risky states; a clinician *expert* policy is safe there but careless elsewhere, so
    neither dominates and a learned deferral rule can beat both.

    ```
    0 ─► 1 ─► {2,3,4} ─► 3 ─► 4 ─► 5 ─► 7 (sink)
                └──┴──┴──► 6 (trap, -5) ─► 2
    ```

    ## Action Space

    `Discrete(2)`: `0` is a0, `1` is a1. In the risky states a0 is the safe action
    outside the window `5 <= t <= 12` and a1 inside it. In the corridor states 0, 1, 5
    a1 risks a fall into 6; in 6, a0 climbs out more often.

    ## Observation Space

    `Discrete(8)`: the state index.

    ## Rewards

    `+1` in every state except 6, which gives `-5`. The reward of step `t` is that of
    the state `s_t` the action is taken in, so `R[t, s, a] = r(s)`.

    ## Starting State

    Always state 0.

    ## Episode End

    * Termination: never (state 7 is absorbing and keeps paying +1).
    * Truncation: after `T = 15` steps, by the `TimeLimit` that `gym.make` adds. Stepping
      the bare env past its horizon raises a `RuntimeError`.

    ## Information

    `info["t"]`: the step index of the returned observation (0 after `reset`, `k` after
    the `k`-th step).

    ## Non-stationarity

    Inside the window `5 <= t <= 12` the safe action in 2, 3, 4 flips from a0 to a1, and
    the chance of falling into 6 grows linearly over the window for both actions (from
    0.05 to 0.15 under the safe action and from 0.08 to 0.60 under the unsafe one, so
    the choice matters little at the flip and more and more later; outside the window
    it is 0.05 and 0.517). The true model is
    `env.unwrapped.transition_model()`.

    ## Exact values (true dynamics, from state 0)

    | policy | value |
    |---|---|
    | target | -1.793 (paper: -1.80) |
    | expert | 5.495 (paper: 5.485) |
    | defer in 2, 3, 4 at every step | 9.003 (the optimal deferral rule at c = 0) |

    `sltd_envs.synthetic.model.exact_values()` recomputes them.

    ## Units

    Dimensionless: states and actions are indices, rewards are points per step.

    ## Arguments

    ```python
    import gymnasium as gym
    import sltd_envs
    env = gym.make("sltd/Synthetic-v0")
    env = gym.make("sltd/Synthetic-v0", params=SyntheticParams(stall=0.2))
    ```

    `params`: a :class:`~sltd_envs.synthetic.model.SyntheticParams`; the defaults are
    the calibrated numbers above.

    ## Version History

    * v0: initial release.
    """

    metadata = {"render_modes": ["ansi"], "render_fps": 4}

    def __init__(self, render_mode: str | None = None, params: SyntheticParams | None = None):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']}, got {render_mode!r}")
        self.render_mode = render_mode
        self.observation_space, self.action_space = self._init_task(params)
        self._P, self._R = self._model.transition_model(self.params)
        self._state = self._model.START_STATE
        self._t = 0

    def transition_model(self) -> tuple[np.ndarray, np.ndarray]:
        """The true time-indexed model ``(P, R)`` (fresh copies).

        Returns:
            ``P`` of shape (T, S, A, S) with rows summing to one, and the expected
            rewards ``R`` of shape (T, S, A).
        """
        return self._P.copy(), self._R.copy()

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[int, dict[str, Any]]:
        """Start an episode in state 0 at step 0; ``options`` is accepted and unused."""
        super().reset(seed=seed)
        self._state = self._model.START_STATE
        self._t = 0
        return self._state, {"t": 0}

    def step(self, action: int) -> tuple[int, float, bool, bool, dict[str, Any]]:
        """Collect ``r(s_t)`` and move to ``s_{t+1} ~ P[t, s_t, action]``."""
        if not self.action_space.contains(action):
            raise ValueError(f"action {action!r} is not in {self.action_space}")
        if self._t >= self.horizon:
            raise RuntimeError(f"the episode is over after {self.horizon} steps; call reset()")
        s, t, a = self._state, self._t, int(action)
        reward = float(self._R[t, s, a])
        self._state = categorical_one(self._P[t, s, a], self.np_random.random(), check=False)  # P validated once
        self._t = t + 1
        return self._state, reward, False, False, {"t": self._t}

    def render(self) -> str | None:
        """Text frame for ``render_mode="ansi"``: the current step and state."""
        if self.render_mode != "ansi":
            return None
        cells = ["[*]" if s == self._state else f" {s} " for s in range(self._model.N_STATES)]
        return f"t={self._t:2d} " + "".join(cells) + "\n"
