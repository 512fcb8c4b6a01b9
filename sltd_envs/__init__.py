"""Registered Gymnasium environments whose dynamics drift within an episode.

Importing this package registers every env under the ``sltd/`` namespace::

    import gymnasium as gym
    import sltd_envs

    env = gym.make("sltd/Synthetic-v0")
"""

from __future__ import annotations

import warnings
from importlib.metadata import PackageNotFoundError, version

from gymnasium.envs.registration import register, registry

from sltd_envs.core import Policy, TabularPolicy

try:
    # One source of truth: the version pyproject.toml gave the installed distribution.
    __version__ = version("sltd")
except PackageNotFoundError:  # run from a source tree that was never installed
    __version__ = "0+unknown"

#: Every env id this package registers, in registration order.
ENV_IDS: list[str] = []


def _register(env_id: str, family: str, name: str, max_episode_steps: int, **kwargs: str) -> None:
    """Register ``sltd_envs.<family>.env:<name>Env`` and its ``vector_env:<name>VectorEnv``."""
    # Re-importing (importlib.reload, "pkg:ns/Name" lookups) must not warn or replace.
    if env_id not in registry:
        register(
            id=env_id,
            entry_point=f"sltd_envs.{family}.env:{name}Env",
            vector_entry_point=f"sltd_envs.{family}.vector_env:{name}VectorEnv",
            max_episode_steps=max_episode_steps,
            kwargs=kwargs,
        )
    if env_id not in ENV_IDS:
        ENV_IDS.append(env_id)


_register("sltd/Synthetic-v0", "synthetic", "Synthetic", 15)
# v1: delayed harm through a rewarded state (issue 12, item 4); the same horizon. It is a
# second design beside v0, not its successor: v0 stays the paper's env. Gymnasium calls
# every lower version "out of date" on gym.make, so that one message is silenced for v0.
_register("sltd/Synthetic-v1", "synthetic.v1", "SyntheticV1", 15)
#: The message Gymnasium's ``gym.make("sltd/Synthetic-v0")`` would warn with (a regex for
#: ``warnings.filterwarnings``); code that turns warnings into errors can ignore it by name.
V0_NOT_OUT_OF_DATE = r".*sltd/Synthetic-v0 is out of date"
warnings.filterwarnings("ignore", message=V0_NOT_OUT_OF_DATE, category=DeprecationWarning)
# The glucose entry points load lazily: importing sltd_envs never needs simglucose.
# The paper's study fixes the original patient (the one the target policy is learned on)
# and drifts it into another adolescent drawn per episode.
_register("sltd/DiabetesDrift-v0", "glucose", "DiabetesDrift", 96, original_patient="adolescent#001")
# HIV variants differ only by kwargs; observation="grid" gives the 100-state tabular variant.
_register("sltd/HIV-CaseI-v0", "hiv", "HIV", 28, case="I")
_register("sltd/HIV-CaseII-v0", "hiv", "HIV", 28, case="II")

__all__ = ["ENV_IDS", "V0_NOT_OUT_OF_DATE", "Policy", "TabularPolicy", "__version__"]
