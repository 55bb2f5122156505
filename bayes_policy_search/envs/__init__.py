"""Env-level pieces: id resolution and checked construction, torch reward/termination/reset
functions of the thesis envs (``rewards``), and the reward-shaping wrapper. What the method
knows about a task as a whole lives in :mod:`bayes_policy_search.tasks`."""

from __future__ import annotations

from bayes_policy_search.envs.registry import check_env_spaces, make_env, resolve_id
from bayes_policy_search.envs.wrappers import FiniteCheckWrapper, ShapedRewardWrapper

__all__ = [
    "FiniteCheckWrapper",
    "ShapedRewardWrapper",
    "check_env_spaces",
    "make_env",
    "resolve_id",
]
