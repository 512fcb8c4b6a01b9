"""Gymnasium shell over :mod:`sltd_envs.synthetic.v1.model` (``sltd/Synthetic-v1``)."""

from __future__ import annotations

from gymnasium import spaces

from sltd_envs.core.policies import StampsEnvId, TabularPolicy
from sltd_envs.synthetic.env import SyntheticEnv
from sltd_envs.synthetic.v1 import model
from sltd_envs.synthetic.v1.model import SyntheticV1Params


class SyntheticV1Task(StampsEnvId):
    """What :class:`SyntheticV1Env` and its vector env build alike.

    Attributes set by :meth:`_init_task`: ``params``, ``horizon``, ``target_policy``,
    ``expert_policy``, ``logging_policy`` (who logs the batch data: the expert, declared
    before any run) and ``reward_inputs = "state"`` (the step reward is ``r(s_t)``, so the
    first reward an action affects is ``r(s_{t+1})``).
    """

    #: The step reward depends on the state the action is taken in, not on the action.
    reward_inputs = model.REWARD_INPUTS
    #: The pure model module that v0's shells (:class:`SyntheticEnv`, its vector env) step.
    _model = model

    def _init_task(self, params: SyntheticV1Params | None) -> tuple[spaces.Discrete, spaces.Discrete]:
        """Check and set ``params``, the horizon and the policies; return the single-env spaces."""
        if params is not None and not isinstance(params, SyntheticV1Params):
            raise TypeError(f"params must be a SyntheticV1Params, got {type(params).__name__}")
        self.params = params or SyntheticV1Params()
        self.horizon = model.HORIZON
        self.target_policy = TabularPolicy(model.target_table(self.params), name="target")
        self.expert_policy = TabularPolicy(model.expert_table(self.params), name="expert")
        # The clinicians log the data: the same object as the expert, so a stamp of the
        # env id reaches it too.
        self.logging_policy = self.expert_policy
        return spaces.Discrete(model.N_STATES), spaces.Discrete(model.N_ACTIONS)


class SyntheticV1Env(SyntheticV1Task, SyntheticEnv):
    """
    ## Description

    The synthetic non-stationary MDP with *delayed harm*: v0's corridor, window flip and
    two policies, but the target's bad action in the risky states 2, 3, 4 does its harm
    two steps later, through the *deteriorating* state 8, which pays +1 like a healthy
    state. One step ahead the bad action even looks better (it falls into the trap 6
    straight away half as often), so no one-step comparison, even on the true model,
    can see the harm: deferring there has to be pre-emptive. The expert, safe in the
    risky states, *lapses* in state 5 (it takes the bad action a1 with probability 0.8)
    where the target is sensible, so "defer iff the greedy actions differ" pays for it.
    The full design is in :mod:`sltd_envs.synthetic.v1.model`.

    ```
    0 ─► 1 ─► {2,3,4} ─► 3 ─► 4 ─► 5 ─► 7 (sink)
                ││└─unsafe─► 8 (+1) ─► 6
                └┴─────────────────► 6 (trap, -5) ─► 2
    ```

    ## Action Space

    `Discrete(2)`: `0` is a0, `1` is a1. In the risky states a0 is the safe action
    outside the window `5 <= t <= 12` and a1 inside it; in the corridor states 0, 1, 5
    a1 risks a fall into 6; in 6, a0 climbs out more often; in 8 the action does nothing.

    ## Observation Space

    `Discrete(9)`: the state index.

    ## Rewards

    `+1` in every state except 6, which gives `-5`. The reward of step `t` is that of
    the state `s_t` the action is taken in, so `R[t, s, a] = r(s)`;
    `env.unwrapped.reward_inputs == "state"`.

    ## Starting State

    Always state 0.

    ## Episode End

    * Termination: never (state 7 is absorbing and keeps paying +1).
    * Truncation: after `T = 15` steps, by the `TimeLimit` that `gym.make` adds. Stepping
      the bare env past its horizon raises a `RuntimeError`.

    ## Information

    `info["t"]`: the step index of the returned observation.

    ## Batch data

    `env.unwrapped.logging_policy` is the expert: the data an offline method learns from
    are the clinicians' decisions.

    ## Exact values (true dynamics, from state 0, c = 0)

    | rule | value | deferral frequency |
    |---|---|---|
    | target | -3.506 | 0 |
    | expert | 1.224 | 1 |
    | true-model full rule (optimal deferral) | 8.276 | 0.189 |
    | true-model one-step rule | -3.506 | 0 |
    | `DisagreementDefer` | 3.902 | 0.320 |

    `sltd_envs.synthetic.v1.model.exact_values()` recomputes them;
    `python -m sltd_envs.synthetic.v1.calibrate` prints the declared scan that fixed the
    numbers from these true-model criteria before any learned method ran.

    ## Arguments

    ```python
    import gymnasium as gym
    import sltd_envs
    from sltd_envs.synthetic.v1 import SyntheticV1Params
    env = gym.make("sltd/Synthetic-v1")
    env = gym.make("sltd/Synthetic-v1", params=SyntheticV1Params(doom=0.8))
    ```

    ## Version History

    * v1: delayed harm through a rewarded state, and an expert who lapses where the
      target is better (issue 12, item 4). v0 is unchanged.
    """

    metadata = {"render_modes": ["ansi"], "render_fps": 4}
    # reset, step, render and transition_model are v0's shell, stepping this task's model.
