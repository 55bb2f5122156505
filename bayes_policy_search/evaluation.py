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


def run_episodes_lockstep(
    envs: Sequence[gymnasium.Env],
    agent: Any,
    *,
    seeds: Sequence[int],
    max_steps: int | None = None,
) -> list[Episode]:
    """One episode per env (``envs[i]`` reset with ``seeds[i]``), all advanced together: one
    ``agent.predict`` on ``(n, S)`` per step, and for an agent that tracks beliefs
    ``reset_belief(num=n)`` and ``observe`` on ``(n, ...)`` rows. Each episode is what
    :func:`run_episode` gives on its own env and seed (up to round-off). Rows of episodes that
    have ended repeat their last transition, whose results are discarded.
    """
    n = len(seeds)
    if len(envs) != n or len(set(map(id, envs))) != n:
        raise ValueError(f"need {n} distinct envs for {n} seeds, received {len(envs)}")
    tracks = hasattr(agent, "observe")
    obs = []
    for env, seed in zip(envs, seeds):
        o, _ = env.reset(seed=seed)
        obs.append(np.asarray(o, dtype=np.float64))
        _check_finite("observation", obs[-1], 0)
    obs_b = np.stack(obs)
    if tracks and hasattr(agent, "reset_belief"):
        agent.reset_belief(num=n)
    space = envs[0].action_space
    running = np.ones(n, dtype=bool)
    terminated = np.zeros(n, dtype=bool)
    traj: list[list[tuple]] = [[] for _ in range(n)]
    last = [None] * n
    t = 0
    while running.any() and (max_steps is None or t < max_steps):
        actions, _ = agent.predict(obs_b, deterministic=True)
        actions = np.asarray(actions, dtype=space.dtype).reshape(n, *space.shape)
        next_b, rew_b = obs_b.copy(), np.zeros(n)
        t += 1
        for i in np.flatnonzero(running):
            nxt, r, term, trunc, _ = envs[i].step(actions[i])
            nxt = np.asarray(nxt, dtype=np.float64)
            _check_finite("observation", nxt, t)
            _check_finite("reward", np.asarray(r), t)
            last[i] = (obs_b[i], np.asarray(actions[i], dtype=np.float64), float(r), nxt)
            traj[i].append(last[i])
            next_b[i], rew_b[i] = nxt, float(r)
            if term or trunc:
                running[i], terminated[i] = False, bool(term)
        if tracks:
            rows = [last[i] for i in range(n)]  # an ended episode repeats its last transition
            agent.observe(
                np.stack([r[0] for r in rows]),
                np.stack([r[1] for r in rows]),
                np.array([r[2] for r in rows]),
                np.stack([r[3] for r in rows]),
            )
        obs_b = next_b
    S = envs[0].observation_space.shape[0]
    out = []
    for i in range(n):
        T = len(traj[i])
        O, A, R, O2 = zip(*traj[i]) if T else ((), (), (), ())
        out.append(
            Episode(
                float(np.sum(R)),
                T,
                np.asarray(O).reshape(T, S),
                np.asarray(A).reshape(T, -1),
                np.asarray(R, dtype=np.float64),
                np.asarray(O2).reshape(T, S),
                bool(terminated[i]),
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
    returns up to round-off.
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
