"""Reward shaping wrapper."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, SupportsFloat

import gymnasium
import numpy as np
import torch
from torch import Tensor

RewardFn = Callable[[Tensor, Tensor, Tensor], Tensor]


class ShapedRewardWrapper(gymnasium.Wrapper, gymnasium.utils.RecordConstructorArgs):
    """Replace the env reward by ``reward_fn(s, a, s_next)`` (float64, on the CPU).

    The env's own reward goes to ``info["original_reward"]`` (e.g. InvertedPendulumBulletEnv-v0,
    whose +1 per step the thesis shapes to cos of the pole angle, 4.2; ``tasks.Task.wrap``).
    """

    def __init__(self, env: gymnasium.Env, reward_fn: RewardFn) -> None:
        gymnasium.utils.RecordConstructorArgs.__init__(self, reward_fn=reward_fn)
        gymnasium.Wrapper.__init__(self, env)
        if not callable(reward_fn):
            raise ValueError(
                f"ShapedRewardWrapper: reward_fn must be callable (s, a, s_next) -> r, "
                f"received {type(reward_fn).__name__}"
            )
        self._reward_fn = reward_fn
        self._last_obs: np.ndarray | None = None

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        self._last_obs = np.array(obs, dtype=np.float64)
        return obs, info

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        if self._last_obs is None:
            raise gymnasium.error.ResetNeeded(
                "ShapedRewardWrapper: call reset() before step(); the shaped reward needs s."
            )
        obs, reward, terminated, truncated, info = self.env.step(action)
        s_next = np.array(obs, dtype=np.float64)
        with torch.no_grad():
            shaped = self._reward_fn(
                torch.from_numpy(self._last_obs),
                torch.from_numpy(np.array(action, dtype=np.float64).reshape(-1)),
                torch.from_numpy(s_next),
            )
        self._last_obs = s_next
        return obs, float(shaped), terminated, truncated, {**info, "original_reward": reward}


class FiniteCheckWrapper(gymnasium.Wrapper):
    """Raise a clear ValueError when the env returns a non-finite observation or reward,
    instead of letting a learner train on it (used around DDPG's training env)."""

    def __init__(self, env: gymnasium.Env) -> None:
        super().__init__(env)
        self._t = 0

    def _check(self, what: str, value: Any) -> None:
        if not np.all(np.isfinite(np.asarray(value, dtype=np.float64))):
            raise ValueError(
                f"the env returned a non-finite {what} at step {self._t} ({value!r}); fix the "
                f"env or wrap it to clip/replace such values"
            )

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        self._t = 0
        self._check("observation", obs)
        return obs, info

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._t += 1
        self._check("observation", obs)
        self._check("reward", reward)
        return obs, reward, terminated, truncated, info
