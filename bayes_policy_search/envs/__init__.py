"""Env ids, torch reward functions, reset distributions, shaping wrappers, pybullet registration.

``make_env`` builds a checked gymnasium env, ``check_env_spaces`` validates one a user built,
``get_env_spec`` says what is known about an id (reward function, start states), and
``ShapedRewardWrapper`` swaps the env reward for a shaping such as InvertedPendulum's cos(angle).
"""

from __future__ import annotations

from bayes_policy_search.envs.registry import (
    EnvSpec,
    RewardFn,
    StartStateFn,
    check_env_spaces,
    get_env_spec,
    make_env,
)
from bayes_policy_search.envs.wrappers import ShapedRewardWrapper

__all__ = [
    "EnvSpec",
    "RewardFn",
    "ShapedRewardWrapper",
    "StartStateFn",
    "check_env_spaces",
    "get_env_spec",
    "make_env",
]
