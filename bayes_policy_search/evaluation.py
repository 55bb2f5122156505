"""The one evaluation harness every agent (ours, DDPG, ...) is measured with.

An agent needs ``predict(obs, deterministic=True) -> (action, state)`` (the stable-baselines3
surface). Agents that track a belief in real time may also have ``reset_belief()`` and
``observe(s, a, r, s_next)``; the harness calls them when present, so the policy sees the belief
it was optimised for.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import gymnasium
import numpy as np

EVAL_SEED_OFFSET = 10_000
"""Evaluation episode i resets the env with seed ``EVAL_SEED_OFFSET + i``: fixed across agents,
and apart from the seeds training episodes use."""


@dataclass
class Episode:
    """One real episode."""

    total_return: float
    steps: int
    observations: np.ndarray  # (T, S)
    actions: np.ndarray  # (T, A)
    rewards: np.ndarray  # (T,)
    next_observations: np.ndarray  # (T, S)
    terminated: bool
    info: dict[str, Any] = field(default_factory=dict)


def _check_finite(what: str, value: np.ndarray, step: int) -> None:
    if not np.all(np.isfinite(value)):
        raise ValueError(
            f"the env returned a non-finite {what} at step {step} ({value!r}); the method cannot "
            f"learn from NaN/inf: fix the env or wrap it to clip/replace such values"
        )


def run_episode(
    env: gymnasium.Env,
    agent: Any,
    *,
    seed: int | None,
    max_steps: int | None = None,
    random_actions: np.random.RandomState | None = None,
) -> Episode:
    """Run one episode: ``agent.predict`` (or uniform random actions when ``random_actions`` is
    given) until termination, truncation or ``max_steps``."""
    obs, _ = env.reset(seed=seed)
    obs = np.asarray(obs, dtype=np.float64)
    _check_finite("observation", obs, 0)
    tracks = random_actions is None and hasattr(agent, "observe")
    if tracks and hasattr(agent, "reset_belief"):
        agent.reset_belief()
    low, high = env.action_space.low, env.action_space.high
    O, A, R, O2 = [], [], [], []
    terminated = False
    t = 0
    while max_steps is None or t < max_steps:
        if random_actions is not None:
            action = random_actions.uniform(low, high).astype(env.action_space.dtype)
        else:
            action, _ = agent.predict(obs, deterministic=True)
        action = np.asarray(action, dtype=env.action_space.dtype).reshape(env.action_space.shape)
        next_obs, reward, terminated, truncated, _ = env.step(action)
        next_obs = np.asarray(next_obs, dtype=np.float64)
        reward = float(reward)
        t += 1
        _check_finite("observation", next_obs, t)
        _check_finite("reward", np.asarray(reward), t)
        O.append(obs)
        A.append(np.asarray(action, dtype=np.float64))
        R.append(reward)
        O2.append(next_obs)
        if tracks:
            agent.observe(obs, action, reward, next_obs)
        obs = next_obs
        if terminated or truncated:
            break
    S = env.observation_space.shape[0]
    return Episode(
        float(np.sum(R)),
        t,
        np.asarray(O).reshape(t, S),
        np.asarray(A).reshape(t, -1),
        np.asarray(R, dtype=np.float64),
        np.asarray(O2).reshape(t, S),
        bool(terminated),
    )


@dataclass(frozen=True)
class EvalResult:
    returns: tuple[float, ...]

    @property
    def mean(self) -> float:
        return float(np.mean(self.returns)) if self.returns else math.nan

    @property
    def std(self) -> float:
        return float(np.std(self.returns)) if self.returns else math.nan


def evaluate(
    agent: Any,
    env: gymnasium.Env,
    *,
    episodes: int = 10,
    seeds: Sequence[int] | None = None,
    max_steps: int | None = None,
) -> EvalResult:
    """Returns of ``episodes`` evaluation episodes on fixed seeds (default
    ``EVAL_SEED_OFFSET + i``), deterministic actions."""
    if seeds is None:
        seeds = [EVAL_SEED_OFFSET + i for i in range(episodes)]
    returns = [run_episode(env, agent, seed=s, max_steps=max_steps).total_return for s in seeds]
    return EvalResult(tuple(returns))
