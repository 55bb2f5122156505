"""What the fitted world model says about a real episode: its one-step errors and imagined
replays of the episode's logged actions (thesis Figs 4.3/4.4, the dashboards and
``scripts/diagnose.py``), and how fits on fewer episodes predict the next."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import Tensor

from bayes_policy_search.evaluation import Episode
from bayes_policy_search.rollout import RolloutEngine
from bayes_policy_search.world_model import WorldModel


def one_step_error(world: WorldModel, ep: Episode) -> dict[str, float]:
    """One-step error of the fitted models on ``ep`` (before it is added): RMSE, mean
    negative log predictive density and calibration per state dimension (raw units), overall
    RMSE and NLL (normalised units), and the reward's RMSE. Calibration is the mean squared
    error over the epistemic variance (the imagined steps' spread with ``imagined_noise =
    "epistemic"``): about 1 where the fit knows its error, below 1 where it is underconfident
    (imagined particles spread faster than the real system), above where overconfident."""
    x = torch.as_tensor(np.concatenate([ep.observations, ep.actions], -1))
    nxt = torch.as_tensor(ep.next_observations)
    mean, var = world.dynamics.predict(x)
    _, epistemic = world.dynamics.predict(x, include_noise=False)
    err2 = (mean - nxt).pow(2)
    calibration = (err2 / epistemic.clamp_min(torch.finfo(epistemic.dtype).tiny)).mean(0)
    out = {
        "model/dynamics_one_step_rmse": float(err2.mean().sqrt()),
        "model/dynamics_one_step_nll": world.dynamics.negative_log_likelihood(x, nxt),
    }
    nll = 0.5 * (torch.log(2 * torch.pi * var) + err2 / var)
    for i in range(world.state_dim):
        out[f"model/dynamics_rmse/{i}"] = float(err2[:, i].mean().sqrt())
        out[f"model/dynamics_nll/{i}"] = float(nll[:, i].mean())
        out[f"model/dynamics_calibration/{i}"] = float(calibration[i])
    if world.reward_model is not None:
        rm, _ = world.reward_model.predict(world.reward_input(x, nxt))
        pred = rm[:, 0]
        if world.terminal_bonus is not None:  # the terminal step's prediction has the bonus
            obs, act = x[:, : world.state_dim], x[:, world.state_dim :]
            ends = torch.as_tensor(world.terminal_fn(obs, act, nxt)).bool().reshape(-1)
            pred = pred + ends * world.terminal_bonus[0]
        r = torch.as_tensor(ep.rewards)
        out["model/reward_rmse"] = float((pred - r).pow(2).mean().sqrt())
    return out


def imagine_under_actions(
    world: WorldModel, s0: Tensor, actions: Tensor, num: int, generator: torch.Generator
) -> Tensor:
    """``(num, T + 1, S)`` imagined trajectories from ``s0 (S,)`` under the logged
    ``actions (T, A)`` (thesis Figs 4.4/4.7: the model's multi-step view of an episode),
    each particle tracking its own belief as in a rollout."""
    policy = _ActionReplay(actions.to(torch.float64), world.state_dim)
    c = world.config
    engine = RolloutEngine(
        world.dynamics, policy, horizon=actions.shape[0], gamma=1.0,
        reward_model=world.reward_model,
        reward_fn=world.reward_fn if world.reward_model is None else None,
        reward_inputs=c.reward_inputs, track_belief=c.belief_tracking,
        aleatoric=c.imagined_noise == "predictive",
        state_low=world.state_low, state_high=world.state_high,
    )  # fmt: skip
    starts = s0.reshape(1, -1).expand(num, -1).to(torch.float64)
    noise = engine.draw_noise(num, generator)
    res = engine.evaluate(torch.zeros(1, 1, dtype=torch.float64), starts, noise, record=True)
    return res.states[0]


class _ActionReplay:
    """A population "policy" that replays logged actions, one row per rollout step (for
    :func:`imagine_under_actions`; it ignores states and parameters)."""

    belief_dim = 0
    num_params = 1

    def __init__(self, actions: Tensor, state_dim: int) -> None:
        self.actions, self.state_dim, self.t = actions, state_dim, 0
        self.action_dim = actions.shape[-1]

    def get_flat(self) -> Tensor:
        return torch.zeros(1, dtype=torch.float64)

    def population_forward(self, thetas: Tensor, s: Tensor, e: Tensor | None = None) -> Tensor:
        a = self.actions[self.t].expand(*s.shape[:-1], self.action_dim)
        self.t += 1
        return a


def imagined_ends(
    world: WorldModel, states: Tensor, actions: Tensor
) -> tuple[np.ndarray, np.ndarray]:
    """How long recorded imagined particles last, and what ended them: from ``states (P, T +
    1, S)`` and ``actions (P, T, A)`` of ``RolloutEngine.evaluate(..., record=True)``, the
    steps each particle lasted ``(P,)`` (T where none ended it) and why ``(P,)``:
    ``"termination"`` (the task's terminal_fn), ``"boundary"`` (its boundary_fn, which wins a
    tie, as the engine ends a particle at either), or ``"none"``. Judged as the engine judges
    them, on ``(s_t, a_t, s_{t+1})``, with the functions the world's config turns on."""
    c = world.config
    s, s_next = states[:, :-1], states[:, 1:]
    T = actions.shape[1]
    lasted = np.full(states.shape[0], T)
    cause = np.full(states.shape[0], "none", dtype=object)
    checks = [
        ("termination", world.terminal_fn if c.imagined_termination else None),
        ("boundary", world.boundary_fn if c.imagined_boundary else None),
    ]
    for name, fn in checks:
        if fn is None:
            continue
        ends = torch.as_tensor(fn(s, actions, s_next)).bool().numpy()  # (P, T)
        first = np.where(ends.any(1), ends.argmax(1) + 1, T + 1)
        hit = first <= lasted
        cause[hit & (first <= T)] = name
        lasted = np.minimum(lasted, first)
    return np.minimum(lasted, T), cause


def held_out_errors(world: WorldModel, **changes: Any) -> list[dict[str, float]]:
    """How well the world's own fit, on fewer episodes, predicts the next one: for k = 1 ..
    n - 1, a fresh world of the same config with ``changes`` (``BPSConfig`` fields, say
    ``linear_features=True``) and the same seeds is fitted on episodes 1..k as the agent fits
    it (``WorldModel.fit``, but from the initial hyperparameters, where the agent's fits
    warm-start from the last), and scored on episode k + 1 by :func:`one_step_error`. One
    row per k: ``k``, ``transitions`` fitted on, ``relative_rmse`` (each state coordinate's
    RMSE over the sd of its one-step change in episode k + 1, averaged over coordinates: raw
    units weight the fast ones), and the one-step scalars."""
    rows = []
    config = world.config.replace(**changes)
    if config.variance_recalibration is not None:
        raise ValueError(
            "held_out_errors: variance_recalibration tempers each fit by scales from the fits "
            "before it, which one fresh fit on k episodes does not have; pass "
            "variance_recalibration=None to score the untempered fits"
        )
    for k in range(1, world.num_episodes):
        fresh = WorldModel(
            world.state_dim, world.action_dim, config, world.seeds,
            reward_fn=world.reward_fn, terminal_fn=world.terminal_fn,
            boundary_fn=world.boundary_fn, start_state_fn=world.start_state_fn,
            state_low=world.state_low, state_high=world.state_high,
        )  # fmt: skip
        for key, episodes in world.data.items():
            fresh.data[key] = [e.copy() for e in episodes[:k]]
        fresh.step_env_steps = [e.copy() for e in world.step_env_steps[:k]]
        fresh.fit()
        obs, act, rew, nxt = (world.data[key][k] for key in ("obs", "act", "rew", "next"))
        ep = Episode(float(rew.sum()), len(rew), obs, act, rew, nxt, terminated=False)
        n = sum(len(r) for r in fresh.data["rew"])
        out = one_step_error(fresh, ep)
        change_sd = np.maximum((nxt - obs).std(0), 1e-12)  # each coordinate's own scale
        rmse = np.array([out[f"model/dynamics_rmse/{i}"] for i in range(world.state_dim)])
        rows.append(
            {"k": k, "transitions": n, "relative_rmse": float((rmse / change_sd).mean()), **out}
        )
    return rows


def fitness_agreement(
    world: WorldModel,
    policy: Any,
    theta: Tensor,
    *,
    popsize: int,
    sigma: float,
    particles: int,
    draws: int,
    generator: torch.Generator,
) -> dict[str, float]:
    """How far one CMA-ES generation's fitness ranks its candidates by the policies rather
    than by its Monte Carlo draw. ``popsize`` candidates ``theta + sigma N(0, I)`` (a first
    generation around ``theta``, before any adaptation) are scored by the world's fitness
    engine (:meth:`WorldModel.search_engines`, this epoch's H) on ``draws`` independent draws
    of ``particles`` start states (:meth:`WorldModel.sample_start_states`) and noise, each
    draw shared by all candidates as ``fitness_draws = "generation"`` shares it. Every start
    is a fresh draw: a search's ``continued_starts`` particles, which go on from the previous
    generation's best, are not reproduced (with them the search's draws differ). Returns
    ``rank_agreement``, the mean over pairs of draws of the Spearman correlation of the two
    rankings (1: the draw does not change the ranking; 0: the ranking is the draw's);
    ``noise_sd``, a candidate's sd between draws once each draw's shift common to all
    candidates is removed; ``signal_sd``, the sd over candidates of their expected fitness
    (the variance of their mean over draws less its noise share, ``noise_sd^2 / draws``); and
    ``mean_fitness``."""
    if draws < 2 or popsize < 2 or particles < 1:
        raise ValueError(
            f"fitness_agreement needs draws >= 2, popsize >= 2 and particles >= 1, received "
            f"{draws}, {popsize}, {particles}"
        )
    engine, _ = world.search_engines(policy)
    theta = torch.as_tensor(theta, dtype=torch.float64).reshape(1, -1)
    eps = torch.randn(popsize, theta.shape[1], generator=generator, dtype=torch.float64)
    thetas = theta + sigma * eps
    returns = []
    for _ in range(draws):
        s0 = world.sample_start_states(particles, generator)
        returns.append(engine.evaluate(thetas, s0, engine.draw_noise(particles, generator)).returns)
    R = torch.stack(returns).to(torch.float64)  # (draws, popsize)
    ranks = R.argsort(1).argsort(1).to(torch.float64)
    ranks = ranks - ranks.mean(1, keepdim=True)
    unit = ranks / ranks.norm(dim=1, keepdim=True)
    corr = unit @ unit.T
    pairs = corr[torch.triu_indices(draws, draws, 1).unbind()]
    residual = R - R.mean(1, keepdim=True)
    noise_var = residual.var(0).mean()
    signal_var = (R.mean(0).var() - noise_var / draws).clamp_min(0.0)
    return {
        "rank_agreement": float(pairs.mean()),
        "noise_sd": float(noise_var.sqrt()),
        "signal_sd": float(signal_var.sqrt()),
        "mean_fitness": float(R.mean()),
    }
