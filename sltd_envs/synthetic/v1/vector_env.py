"""Native Gymnasium ``VectorEnv`` of ``sltd/Synthetic-v1``: N copies stepped in one numpy call."""

from __future__ import annotations

from sltd_envs.synthetic.v1.env import SyntheticV1Task
from sltd_envs.synthetic.vector_env import SyntheticVectorEnv


class SyntheticV1VectorEnv(SyntheticV1Task, SyntheticVectorEnv):
    """``num_envs`` independent copies of :class:`~sltd_envs.synthetic.v1.env.SyntheticV1Env`.

    ``gym.make_vec("sltd/Synthetic-v1", num_envs=N, vectorization_mode="vector_entry_point")``
    returns it. Every sub-env follows the same true model; all draws come from the vector
    env's ``np_random``. Episodes last ``max_episode_steps`` (the horizon, 15) and end by
    truncation; the autoreset mode is Gymnasium's default NEXT_STEP (a finished sub-env
    resets on the next call and ignores that call's action) or SAME_STEP.

    Example:
        >>> import gymnasium as gym, sltd_envs
        >>> envs = gym.make_vec("sltd/Synthetic-v1", num_envs=3, vectorization_mode="vector_entry_point")
        >>> obs, info = envs.reset(seed=0)
        >>> obs.tolist(), info["t"].tolist()
        ([0, 0, 0], [0, 0, 0])
    """

    # The constructor, reset and step are v0's vector shell, stepping this task's model.
