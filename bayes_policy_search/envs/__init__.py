"""Env-level pieces: id resolution and checked construction, torch reward/termination/reset
functions of the thesis envs (``rewards``), and the wrappers (shaping, action repeat). What
the method knows about a task as a whole lives in :mod:`bayes_policy_search.tasks`."""

from __future__ import annotations

from bayes_policy_search.envs.registry import check_env_spaces, make_env, resolve_id
from bayes_policy_search.envs.wrappers import (
    ActionRepeat,
    FiniteCheckWrapper,
    ShapedRewardWrapper,
    with_action_repeat,
)

__all__ = [
    "ActionRepeat",
    "FiniteCheckWrapper",
    "ShapedRewardWrapper",
    "check_env_spaces",
    "make_env",
    "resolve_id",
    "with_action_repeat",
]
