"""The one evaluation harness every agent (ours, DDPG, ...) is measured with.

An agent needs ``predict(obs, state, episode_start, deterministic=True) -> (action, state)``,
the stable-baselines3 surface: the harness passes back the state of the previous step and
``episode_start=True`` at an episode's first step, as SB3's ``evaluate_policy`` does, so an
agent that tracks a belief (ours) sees the belief it was optimised for, and both harnesses
score the same policy.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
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
    env_steps: int | None = None
    """steps of the env itself: more than ``steps`` under an action repeat
    (``info["env_steps"]`` of each step; None: the same as ``steps``)"""
    step_env_steps: np.ndarray | None = None
    """``(T,)`` the env steps of each transition (``info["env_steps"]``); under an action
    repeat of k the last one is shorter where the env ended inside a held action. None:
    unknown (the world model takes every transition as a full one)"""

    def __post_init__(self) -> None:
        if self.env_steps is None:
            self.env_steps = self.steps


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
    hold: int = 1,
) -> Episode:
    """Run one episode: ``agent.predict`` (or uniform random actions when ``random_actions`` is
    given, each held for ``hold`` steps) until termination, truncation or ``max_steps``."""
    if isinstance(hold, bool) or not isinstance(hold, int) or hold < 1:
        raise ValueError(f"hold must be an integer >= 1 (steps per random action), received {hold}")
    if hold != 1 and random_actions is None:
        raise ValueError(
            f"hold={hold} applies to random actions only; pass random_actions (a RandomState) "
            "or leave hold at 1"
        )
    obs, _ = env.reset(seed=seed)
    obs = np.asarray(obs, dtype=np.float64)
    _check_finite("observation", obs, 0)
    state, start = None, True
    low, high = env.action_space.low, env.action_space.high
    O, A, R, O2, E = [], [], [], [], []
    terminated = False
    t = 0
    while max_steps is None or t < max_steps:
        if random_actions is not None:
            if t % hold == 0:
                action = random_actions.uniform(low, high).astype(env.action_space.dtype)
        else:
            action, state = agent.predict(obs, state, episode_start=start, deterministic=True)
            start = False
        action = np.asarray(action, dtype=env.action_space.dtype).reshape(env.action_space.shape)
        next_obs, reward, terminated, truncated, info = env.step(action)
        next_obs = np.asarray(next_obs, dtype=np.float64)
        reward = float(reward)
        t += 1
        E.append(int(info.get("env_steps", 1)))
        _check_finite("observation", next_obs, t)
        _check_finite("reward", np.asarray(reward), t)
        O.append(obs)
        A.append(np.asarray(action, dtype=np.float64))
        R.append(reward)
        O2.append(next_obs)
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
        int(np.sum(E, dtype=np.int64)),
        np.asarray(E, dtype=np.int64),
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


def run_episodes_lockstep(
    envs: Sequence[gymnasium.Env],
    agent: Any,
    *,
    seeds: Sequence[int],
    max_steps: int | None = None,
) -> list[Episode]:
    """One episode per env (``envs[i]`` reset with ``seeds[i]``), all advanced together: one
    ``agent.predict`` on ``(n, S)`` per step, the state carried for all rows. Each episode is
    what :func:`run_episode` gives on its own env and seed (up to round-off). Rows of episodes
    that have ended keep their last observation, and their actions are discarded.
    """
    n = len(seeds)
    if len(envs) != n or len(set(map(id, envs))) != n:
        raise ValueError(f"need {n} distinct envs for {n} seeds, received {len(envs)}")
    obs = []
    for env, seed in zip(envs, seeds):
        o, _ = env.reset(seed=seed)
        obs.append(np.asarray(o, dtype=np.float64))
        _check_finite("observation", obs[-1], 0)
    obs_b = np.stack(obs)
    state, starts = None, np.ones(n, dtype=bool)
    space = envs[0].action_space
    running = np.ones(n, dtype=bool)
    terminated = np.zeros(n, dtype=bool)
    traj: list[list[tuple]] = [[] for _ in range(n)]
    t = 0
    while running.any() and (max_steps is None or t < max_steps):
        actions, state = agent.predict(obs_b, state, episode_start=starts, deterministic=True)
        starts = np.zeros(n, dtype=bool)
        actions = np.asarray(actions, dtype=space.dtype).reshape(n, *space.shape)
        next_b, rew_b = obs_b.copy(), np.zeros(n)
        t += 1
        for i in np.flatnonzero(running):
            nxt, r, term, trunc, info = envs[i].step(actions[i])
            nxt = np.asarray(nxt, dtype=np.float64)
            _check_finite("observation", nxt, t)
            _check_finite("reward", np.asarray(r), t)
            a_i = np.asarray(actions[i], dtype=np.float64)
            traj[i].append((obs_b[i], a_i, float(r), nxt, int(info.get("env_steps", 1))))
            next_b[i], rew_b[i] = nxt, float(r)
            if term or trunc:
                running[i], terminated[i] = False, bool(term)
        obs_b = next_b
    S = envs[0].observation_space.shape[0]
    out = []
    for i in range(n):
        T = len(traj[i])
        O, A, R, O2, E = zip(*traj[i]) if T else ((), (), (), (), ())
        out.append(
            Episode(
                float(np.sum(R)),
                T,
                np.asarray(O).reshape(T, S),
                np.asarray(A).reshape(T, -1),
                np.asarray(R, dtype=np.float64),
                np.asarray(O2).reshape(T, S),
                bool(terminated[i]),
                int(np.sum(E, dtype=np.int64)),
                np.asarray(E, dtype=np.int64),
            )
        )
    return out


def evaluate(
    agent: Any,
    env: gymnasium.Env,
    *,
    episodes: int = 10,
    seeds: Sequence[int] | None = None,
    max_steps: int | None = None,
    envs: Sequence[gymnasium.Env] | None = None,
) -> EvalResult:
    """Returns of ``episodes`` evaluation episodes on fixed seeds (default
    ``EVAL_SEED_OFFSET + i``), deterministic actions.

    With ``envs`` (at least one per seed, each a separate instance of the same task) and an
    agent that declares ``batched_episodes = True``, the episodes run in lockstep
    (:func:`run_episodes_lockstep`); otherwise one after another on ``env``. Both give the same
    returns up to round-off between a batched and a single policy forward, which a long
    episode can amplify: on InvertedPendulum a failing policy's mean was 330.7 in lockstep and
    310.5 one after another (saturated actions switch a step apart). ``agent.evaluate()``
    always runs training's path.
    """
    if seeds is None:
        seeds = [EVAL_SEED_OFFSET + i for i in range(episodes)]
    seeds = list(seeds)
    if (
        envs is not None
        and len(envs) >= len(seeds) > 1
        and getattr(agent, "batched_episodes", False)
    ):
        eps = run_episodes_lockstep(
            list(envs)[: len(seeds)], agent, seeds=seeds, max_steps=max_steps
        )
        return EvalResult(tuple(e.total_return for e in eps))
    returns = [run_episode(env, agent, seed=s, max_steps=max_steps).total_return for s in seeds]
    return EvalResult(tuple(returns))
