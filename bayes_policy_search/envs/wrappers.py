"""Reward shaping wrapper."""

from __future__ import annotations

from typing import Any, SupportsFloat

import gymnasium
import numpy as np
import torch

from bayes_policy_search.envs.registry import RewardFn, get_env_spec


class ShapedRewardWrapper(gymnasium.Wrapper, gymnasium.utils.RecordConstructorArgs):
    """Replace the env reward by ``reward_fn(s, a, s_next)`` (float64, on the CPU).

    The env's own reward goes to ``info["original_reward"]``. With ``reward_fn=None`` the
    env's known spec supplies it (``get_env_spec(env.spec.id).reward_fn``), e.g. cos of the
    pole angle for InvertedPendulumBulletEnv-v0 (thesis 4.2).
    """

    def __init__(self, env: gymnasium.Env, reward_fn: RewardFn | None = None) -> None:
        gymnasium.utils.RecordConstructorArgs.__init__(self, reward_fn=reward_fn)
        gymnasium.Wrapper.__init__(self, env)
        if reward_fn is None:
            env_id = getattr(env.spec, "id", None)
            if env_id is None:
                raise ValueError(
                    "ShapedRewardWrapper: reward_fn=None needs an env made by gymnasium.make "
                    "(its spec names the id); pass reward_fn explicitly."
                )
            reward_fn = get_env_spec(env_id).reward_fn
            if reward_fn is None:
                raise ValueError(
                    f"ShapedRewardWrapper: no known reward function for {env_id!r}; pass "
                    f"reward_fn(s, a, s_next) explicitly."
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
