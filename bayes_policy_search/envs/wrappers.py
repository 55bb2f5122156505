"""Env wrappers: reward shaping, action repeat, a finiteness check."""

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


class ActionRepeat(gymnasium.Wrapper, gymnasium.utils.RecordConstructorArgs):
    """Hold each action for ``k`` env steps: one ``step`` runs up to ``k`` steps of the env,
    stops early where it terminates or truncates, and returns the last observation and the sum
    of the rewards (of ``info["original_reward"]`` too, where a shaping wrapper set it).
    ``info["env_steps"]`` is how many env steps the call ran (``evaluation.run_episode`` adds
    them up), so an episode's return and length are the env's own.

    Not in the thesis (``BPSConfig.action_repeat``): the models then learn the k-step
    transition and its summed reward, and an imagined step is k env steps.
    """

    def __init__(self, env: gymnasium.Env, k: int) -> None:
        if isinstance(k, bool) or not isinstance(k, int) or k < 1:
            raise ValueError(f"ActionRepeat: k must be an integer >= 1, received {k!r}")
        gymnasium.utils.RecordConstructorArgs.__init__(self, k=k)
        gymnasium.Wrapper.__init__(self, env)
        self.k = k

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        total, original, n = 0.0, 0.0, 0
        terminated = truncated = False
        info: dict[str, Any] = {}
        obs = None
        while n < self.k and not (terminated or truncated):
            obs, reward, terminated, truncated, info = self.env.step(action)
            total += float(reward)
            original += float(info.get("original_reward", reward))
            n += 1
        info = {**info, "env_steps": n}
        if "original_reward" in info:
            info["original_reward"] = original
        return obs, total, terminated, truncated, info


def with_action_repeat(env: gymnasium.Env, k: int) -> gymnasium.Env:
    """``env`` with each action held for ``k`` steps (``env`` itself for k = 1)."""
    return env if k == 1 else ActionRepeat(env, k)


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
