"""How good is the world model? The thesis's regression checks (4.1.2 and 4.2, Figs 4.3-4.8,
4.10-4.11) as one function that returns plain-JSON numbers and arrays.

:func:`regression_study` fits the world model of a task on random-action episodes and then,
on one held-out random episode, measures

- **one step**: the predictive of ``s_{t+1}`` (and of ``r_t``) given the real ``(s_t, a_t)``
  (Figs 4.3, 4.5, 4.6, 4.8, 4.10);
- **multi step**: P imagined trajectories from the real start state under the logged actions,
  each particle tracking its own belief as in a policy-search rollout (Figs 4.4, 4.7, 4.11);

each as RMSE per dimension and *calibration*: the fraction of real values inside the
predictive mean +- 1 and +- 2 sd (about 0.68 and 0.95 if the predictive is calibrated; for
the imagined trajectories the mean and sd are those of the P samples at each step). On
MountainCar, whose random episodes never reach the goal, it also reports the reward model's
predictive sd at states at and beyond the goal against its sd along the data (the thesis:
"the model predicted an area of the state which it has never seen before, that is the goal
state, with very large uncertainty", 4.1.2).

Dimension names: T steps of the held-out episode, S state dim, A action dim, P imagined
trajectories, k kept state dims. Nothing here prints or changes global state (thread counts
are the caller's business).
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch

from bayes_policy_search import model_checks
from bayes_policy_search.config import BPSConfig
from bayes_policy_search.envs import with_action_repeat
from bayes_policy_search.evaluation import Episode, run_episode
from bayes_policy_search.seeding import Seeds
from bayes_policy_search.tasks import (
    get_task,
    resolve_config,
    resolve_episode_horizon,
    time_limit_of,
)
from bayes_policy_search.world_model import WorldModel

__all__ = [
    "STATE_NAMES",
    "coverage",
    "regression_study",
    "rmse",
    "round_sig",
    "trajectory_calibration",
]

SIGNIFICANT_DIGITS = 5
"""Arrays in the returned dict are rounded to this many significant digits (small rows)."""

STATE_NAMES: dict[str, tuple[str, ...]] = {
    "Pendulum-v1": ("cos(theta)", "sin(theta)", "theta dot"),
    "MountainCarContinuous-v0": ("position", "velocity"),
    # pybullet's WalkerBase.calc_state: 8 body terms, (position, speed) of the 8 joints, and
    # the 4 feet's ground contacts (0 or 1)
    "AntBulletEnv-v0": (
        "z - z0",
        "sin(angle to target)",
        "cos(angle to target)",
        "0.3 vx",
        "0.3 vy",
        "0.3 vz",
        "roll",
        "pitch",
        *(f"joint {j} {k}" for j in range(8) for k in ("position", "speed")),
        *(f"{foot} contact" for foot in ("front left", "front right", "left back", "right back")),
    ),
}
"""Labels of the state dims of tasks whose observation layout is known (else ``s[i]``)."""

# MountainCar goal probes: positions at and past the goal, a few velocities and actions.
_GOAL_POSITIONS = (0.45, 0.5, 0.55, 0.6)
_GOAL_VELOCITIES = (0.0, 0.035, 0.07)
_GOAL_ACTIONS = (-1.0, 0.0, 1.0)
_SLICE_VELOCITY = 0.02  # the slice over the track: this velocity, action 0
_SLICE_POINTS = 91


# ------------------------------------------------------------------------------ calibration
def coverage(
    y: np.ndarray, mean: np.ndarray, std: np.ndarray, ks: Sequence[float] = (1.0, 2.0)
) -> np.ndarray:
    """Fraction of targets inside ``mean +- k std``, per trailing dimension.

    Args:
        y, mean, std: ``(T, O)`` targets, predictive means and standard deviations (or
            ``(T,)`` for one output). A zero ``std`` covers only an exact hit.
        ks: the multiples of the sd.

    Returns:
        ``(len(ks), O)`` fractions in [0, 1] (``(len(ks),)`` for 1-D inputs).
    """
    y, mean, std = (np.asarray(a, dtype=np.float64) for a in (y, mean, std))
    if not (y.shape == mean.shape == std.shape) or y.ndim not in (1, 2) or y.shape[0] < 1:
        raise ValueError(
            f"y, mean and std must share one shape (T,) or (T, O) with T >= 1, received "
            f"{y.shape}, {mean.shape}, {std.shape}"
        )
    z = np.abs(y - mean)
    return np.stack([(z <= k * std).mean(0) for k in ks])


def rmse(y: np.ndarray, mean: np.ndarray) -> np.ndarray:
    """Root mean squared error over the leading (time) axis: ``(T, O) -> (O,)``."""
    return np.sqrt(np.mean((np.asarray(y) - np.asarray(mean)) ** 2, axis=0))


def trajectory_calibration(real: np.ndarray, imagined: np.ndarray) -> dict[str, list[float]]:
    """RMSE and calibration of a real trajectory against P imagined ones, per state dim.

    At every step t >= 1 the P samples give a mean and an sd (ddof 1); the real state is
    scored against them as a one-step prediction is against its predictive. Step 0 (the
    shared start state) is left out.

    Args:
        real: ``(T+1, S)`` real states ``s_0 .. s_T``.
        imagined: ``(P, T+1, S)`` imagined trajectories, P >= 2.

    Returns:
        ``rmse`` (of the sample mean), ``coverage_1sd``, ``coverage_2sd``, ``mean_sd``: S
        numbers each.
    """
    real = np.asarray(real, dtype=np.float64)
    imagined = np.asarray(imagined, dtype=np.float64)
    if real.ndim != 2 or imagined.ndim != 3 or imagined.shape[1:] != real.shape:
        raise ValueError(
            f"real must be (T+1, S) and imagined (P, T+1, S) with the same T+1 and S, received "
            f"{real.shape} and {imagined.shape}"
        )
    if imagined.shape[0] < 2 or real.shape[0] < 2:
        raise ValueError(
            f"need P >= 2 trajectories of T >= 1 steps, received imagined {imagined.shape}"
        )
    mean = imagined[:, 1:].mean(0)
    sd = imagined[:, 1:].std(0, ddof=1)
    cov = coverage(real[1:], mean, sd)
    return {
        "rmse": rmse(real[1:], mean).tolist(),
        "coverage_1sd": cov[0].tolist(),
        "coverage_2sd": cov[1].tolist(),
        "mean_sd": sd.mean(0).tolist(),
    }


def _one_step_metrics(y: np.ndarray, mean: np.ndarray, sd: np.ndarray) -> dict[str, list[float]]:
    cov = coverage(y, mean, sd)
    return {
        "rmse": rmse(y, mean).tolist(),
        "coverage_1sd": cov[0].tolist(),
        "coverage_2sd": cov[1].tolist(),
        "mean_sd": sd.mean(0).tolist(),
    }


# ------------------------------------------------------------------------------ plain JSON
def round_sig(x: Any, digits: int = SIGNIFICANT_DIGITS) -> Any:
    """``x`` (array-like or number) as nested lists of floats rounded to ``digits``
    significant digits; non-finite values become None (JSON has no NaN)."""
    a = np.asarray(x, dtype=np.float64)
    flat = [float(f"{v:.{digits}g}") if math.isfinite(v) else None for v in a.reshape(-1)]
    if a.ndim == 0:
        return flat[0]
    return np.asarray(flat, dtype=object).reshape(a.shape).tolist()


def _clean(d: Any) -> Any:
    """Metrics as plain JSON: floats rounded to 6 significant digits, NaN/inf as None."""
    if isinstance(d, Mapping):
        return {str(k): _clean(v) for k, v in d.items()}
    if isinstance(d, (list, tuple)):
        return [_clean(v) for v in d]
    if isinstance(d, (bool, str)) or d is None:
        return d
    if isinstance(d, (int, np.integer)):
        return int(d)
    return round_sig(float(d), 6)


# ------------------------------------------------------------------------------ the study
def regression_study(
    env_id: str,
    *,
    seed: int = 0,
    train_episodes: int = 3,
    heldout_seed: int | None = None,
    features: int | None = None,
    reward_features: int | None = None,
    trajectories: int = 50,
    state_dims: Sequence[int] | None = None,
    config_overrides: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Fit the world model on random episodes and score it on a held-out one (thesis 4.1.2).

    Args:
        env_id: a gymnasium id (its task supplies the reward function, bounds, settings).
        seed: the agent seed: random features, training episodes (env seeds and actions) and
            imagined noise come from its streams (:class:`~bayes_policy_search.seeding.Seeds`).
        train_episodes: random-action episodes to fit on (thesis: 3 on Pendulum, 1 on
            MountainCar).
        heldout_seed: env reset seed and action seed of the held-out random episode (None: the
            seed the next real episode of ``seed`` would get, ``Seeds(seed).episode_seed(
            train_episodes)``); its actions come from ``np.random.RandomState(heldout_seed)``,
            apart from the training streams.
        features: D per dynamics output (thesis: 256); None: the task's setting.
        reward_features: D of the learned reward; None: the task's setting.
        trajectories: P imagined trajectories under the held-out actions (thesis: 50), >= 2.
        state_dims: the state dims whose arrays are returned (None: all). Metrics cover all S.
        config_overrides: further :class:`BPSConfig` fields (``max_episode_steps``,
            ``shared_covariance``, ``reward_prior``, ...); ``features`` / ``reward_features``
            given as arguments win over the same keys here.

    Returns:
        Plain JSON (lists, floats, ints, strings, None):

        - ``env``, ``seed``, ``heldout_seed``, ``train_episodes``, ``train_points`` (N),
          ``steps`` (T of the held-out episode), ``features``, ``reward_features``,
          ``shared_covariance``, ``trajectories`` (P), ``state_dim`` (S), ``state_dims``
          (the k kept), ``state_names`` (k labels), ``reward`` ("learned" or "known"),
          ``fit`` (the ``model/*`` scalars of :meth:`WorldModel.fit`), ``time_s`` (collect,
          fit, one_step, imagine)
        - ``metrics``: ``one_step`` and ``multi_step``, each ``rmse``, ``coverage_1sd``,
          ``coverage_2sd``, ``mean_sd`` with S numbers (raw units); ``reward``: the same with
          one number each (None with a known reward); ``goal_reward`` (MountainCar with a
          learned reward, else absent): the reward model's predictive ``sd`` and ``mean`` and
          the ``true`` reward (min, median, max) at 36 states at and past the goal (x >= 0.45;
          s' from the env's own step) against its sd along the held-out episode (``data_sd``:
          median, max), ``sd_ratio`` (the goal's median sd over the data's), and ``slice``:
          ``position``, ``mean``, ``sd``, ``true`` (91 each) along the track at velocity
          0.02 and action 0, with ``train_positions`` (min, max of the training data)
        - ``arrays`` (rounded to 5 significant digits): ``true_next``, ``pred_mean``,
          ``pred_std`` (T, k); ``reward``, ``reward_mean``, ``reward_std`` (T,) (the last two
          None with a known reward); ``real`` (T+1, k); ``imagined`` (P, T+1, k)

    Raises:
        ValueError: ``train_episodes < 1``, ``trajectories < 2``, a state dim outside [0, S),
            or what :class:`BPSConfig` raises for a bad override.
    """
    if train_episodes < 1:
        raise ValueError(f"train_episodes must be >= 1, received {train_episodes}")
    if trajectories < 2:
        raise ValueError(f"trajectories must be >= 2 (a sample sd), received {trajectories}")
    task = get_task(env_id)
    overrides = {k: v for k, v in dict(config_overrides or {}).items() if k != "env_id"}
    if features is not None:
        overrides["features"] = features
    if reward_features is not None:
        overrides["reward_features"] = reward_features
    config: BPSConfig = resolve_config(task.config(**overrides), task)
    raw = task.make_env()
    config = resolve_episode_horizon(config, time_limit_of(raw))
    env = with_action_repeat(raw, config.action_repeat)
    try:
        S = int(env.observation_space.shape[0])
        A = int(env.action_space.shape[0])
        dims = list(range(S)) if state_dims is None else [int(i) for i in state_dims]
        if not dims or any(not 0 <= i < S for i in dims):
            raise ValueError(f"state_dims must be non-empty indices in [0, S={S}), got {dims}")
        seeds = Seeds(seed)
        if heldout_seed is None:
            heldout_seed = seeds.episode_seed(train_episodes)
        t0 = time.perf_counter()
        action_rng = seeds.numpy("random_actions")
        steps = config.max_decisions
        hold = config.random_action_hold  # the random episodes are drawn as the agent's are
        train = [
            run_episode(
                env,
                None,
                seed=seeds.episode_seed(i),
                max_steps=steps,
                random_actions=action_rng,
                hold=hold,
            )
            for i in range(train_episodes)
        ]
        test = run_episode(
            env,
            None,
            seed=int(heldout_seed),
            max_steps=steps,
            random_actions=np.random.RandomState(int(heldout_seed)),
            hold=hold,
        )
        space = env.observation_space
        low = torch.as_tensor(np.asarray(space.low, np.float64))
        high = torch.as_tensor(np.asarray(space.high, np.float64))
    finally:
        env.close()
    t_collect = time.perf_counter() - t0

    world = WorldModel(
        S, A, config, seeds, reward_fn=task.reward_fn, terminal_fn=task.terminal_fn,
        start_state_fn=task.start_state_fn, state_low=low, state_high=high,
    )  # fmt: skip
    for ep in train:
        world.add_episode(ep)
    t0 = time.perf_counter()
    fit = world.fit()
    t_fit = time.perf_counter() - t0

    t0 = time.perf_counter()
    one = _one_step(world, test)
    t_one = time.perf_counter() - t0

    t0 = time.perf_counter()
    real = np.concatenate([test.observations[:1], test.next_observations], 0)  # (T+1, S)
    imagined = (
        model_checks.imagine_under_actions(
            world,
            torch.as_tensor(test.observations[0]),
            torch.as_tensor(test.actions),
            trajectories,
            seeds.torch("rollouts"),
        )
        .cpu()
        .numpy()
    )  # (P, T+1, S)
    t_imagine = time.perf_counter() - t0

    metrics: dict[str, Any] = {
        "one_step": _one_step_metrics(test.next_observations, one["mean"], one["std"]),
        "multi_step": trajectory_calibration(real, imagined),
        "reward": None,
    }
    if one["reward_mean"] is not None:
        metrics["reward"] = _one_step_metrics(
            test.rewards[:, None], one["reward_mean"][:, None], one["reward_std"][:, None]
        )
    if task.env_id == "MountainCarContinuous-v0" and world.reward_model is not None:
        probe_env = task.make_env()
        try:
            train_obs = np.concatenate([ep.observations for ep in train], 0)
            metrics["goal_reward"] = _goal_reward(world, probe_env, one["reward_std"], train_obs)
        finally:
            probe_env.close()

    names = STATE_NAMES.get(task.env_id)
    names = names if names is not None and len(names) == S else None
    return {
        "env": task.env_id,
        "seed": int(seed),
        "heldout_seed": int(heldout_seed),
        "train_episodes": int(train_episodes),
        "train_points": int(sum(ep.steps for ep in train)),
        "steps": int(test.steps),
        "features": int(config.features),
        "reward_features": int(config.reward_features),
        "shared_covariance": bool(config.shared_covariance),
        "trajectories": int(trajectories),
        "state_dim": S,
        "state_dims": dims,
        "state_names": [names[i] if names else f"s[{i}]" for i in dims],
        "reward": "learned" if world.reward_model is not None else "known",
        "fit": _clean(fit),
        "time_s": _clean(
            {"collect": t_collect, "fit": t_fit, "one_step": t_one, "imagine": t_imagine}
        ),
        "metrics": _clean(metrics),
        "arrays": {
            "true_next": round_sig(test.next_observations[:, dims]),
            "pred_mean": round_sig(one["mean"][:, dims]),
            "pred_std": round_sig(one["std"][:, dims]),
            "reward": round_sig(test.rewards),
            "reward_mean": None if one["reward_mean"] is None else round_sig(one["reward_mean"]),
            "reward_std": None if one["reward_std"] is None else round_sig(one["reward_std"]),
            "real": round_sig(real[:, dims]),
            "imagined": round_sig(imagined[:, :, dims]),
        },
    }


def _one_step(world: WorldModel, ep: Episode) -> dict[str, np.ndarray | None]:
    """One-step predictive of the fitted models along ``ep``: ``mean``, ``std`` (T, S) of
    ``s_{t+1}`` given the real ``(s_t, a_t)``; ``reward_mean``, ``reward_std`` (T,) of ``r_t``
    at the real ``(s_t, a_t[, s_{t+1}])`` (None with a known reward)."""
    x = torch.as_tensor(np.concatenate([ep.observations, ep.actions], -1))
    nxt = torch.as_tensor(ep.next_observations)
    mean, var = world.dynamics.predict(x)
    out: dict[str, np.ndarray | None] = {
        "mean": mean.numpy(),
        "std": var.sqrt().numpy(),
        "reward_mean": None,
        "reward_std": None,
    }
    if world.reward_model is not None:
        rm, rv = world.reward_model.predict(world.reward_input(x, nxt))
        out["reward_mean"], out["reward_std"] = rm[:, 0].numpy(), rv[:, 0].sqrt().numpy()
    return out


def _true_steps(env: Any, sa: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The env's own ``s'`` and reward from states and actions ``sa (M, S + A)``, by setting
    the unwrapped env's ``state`` (classic-control envs such as MountainCar keep it there)."""
    base = env.unwrapped
    base.reset(seed=0)
    S = base.observation_space.shape[0]
    nxt, rew = [], []
    for row in sa:
        base.state = np.asarray(row[:S], dtype=np.float64)
        s_next, r, *_ = base.step(np.asarray(row[S:], dtype=base.action_space.dtype))
        nxt.append(np.asarray(s_next, dtype=np.float64))
        rew.append(float(r))
    return np.stack(nxt), np.asarray(rew)


def _goal_reward(
    world: WorldModel, env: Any, data_sd: np.ndarray, train_obs: np.ndarray
) -> dict[str, Any]:
    """MountainCar: the reward model's predictive at states at and past the goal (positions
    ``_GOAL_POSITIONS`` x velocities x actions, ``s'`` and the true reward from the env's own
    step) against its sd along the held-out episode ``data_sd (T,)``; and along a slice of
    positions over the whole track (velocity ``_SLICE_VELOCITY``, action 0), with the range
    of training positions ``train_obs (N, S)[:, 0]``."""
    assert world.reward_model is not None
    grid = np.stack(
        np.meshgrid(_GOAL_POSITIONS, _GOAL_VELOCITIES, _GOAL_ACTIONS, indexing="ij"), -1
    ).reshape(-1, 3)  # (36, S + A) = [x, v, a]
    line = np.linspace(-1.2, 0.6, _SLICE_POINTS)
    slice_sa = np.stack([line, np.full_like(line, _SLICE_VELOCITY), np.zeros_like(line)], -1)
    out: dict[str, Any] = {}
    for name, sa in (("grid", grid), ("slice", slice_sa)):
        s_next, true = _true_steps(env, sa)
        x = torch.as_tensor(sa)
        mean, var = world.reward_model.predict(world.reward_input(x, torch.as_tensor(s_next)))
        out[name] = (mean[:, 0].numpy(), var[:, 0].sqrt().numpy(), true)
    mean, sd, true = out["grid"]
    return {
        "points": int(grid.shape[0]),
        "positions": list(_GOAL_POSITIONS),
        "sd": _min_median_max(sd),
        "mean": _min_median_max(mean),
        "true": _min_median_max(true),
        "data_sd": [float(np.median(data_sd)), float(np.max(data_sd))],
        "sd_ratio": float(np.median(sd) / np.median(data_sd)),
        "slice": {
            "velocity": _SLICE_VELOCITY,
            "action": 0.0,
            "position": round_sig(line),
            "mean": round_sig(out["slice"][0]),
            "sd": round_sig(out["slice"][1]),
            "true": round_sig(out["slice"][2]),
            "train_positions": [float(train_obs[:, 0].min()), float(train_obs[:, 0].max())],
        },
    }


def _min_median_max(a: np.ndarray) -> list[float]:
    return [float(np.min(a)), float(np.median(a)), float(np.max(a))]
