from __future__ import annotations

import gymnasium as gym
import pytest

import sltd_envs

ENV_IDS = list(sltd_envs.ENV_IDS)


def make_unwrapped(env_id: str, **kwargs) -> gym.Env:
    return gym.make(env_id, **kwargs).unwrapped


@pytest.fixture(params=ENV_IDS)
def env_id(request) -> str:
    return request.param
