"""What the agents write to TensorBoard beyond per-episode scalars: the model pictures after
each fit and the run's hparams (the layout and tags are in ``bayes_policy_search.logger``)."""

from __future__ import annotations

import importlib.util
import math
from typing import Any

import numpy as np
import torch

from bayes_policy_search import model_checks
from bayes_policy_search.evaluation import Episode

FIGURE_PARTICLES = 10
"""Imagined trajectories drawn in the multi-step figure."""


def figures_available() -> bool:
    return importlib.util.find_spec("matplotlib") is not None


def resolve_figures(requested: bool | None, logging: bool) -> bool:
    """Whether to draw model figures: ``None`` means "where matplotlib is installed"."""
    if not logging:
        if requested:
            raise ValueError(
                "tensorboard_figures=True needs tensorboard_log=DIR (figures go to TensorBoard)"
            )
        return False
    if requested is None:
        return figures_available()
    if requested and not figures_available():
        raise ImportError(
            "tensorboard_figures=True needs matplotlib: pip install 'bayes-policy-search[plot]' "
            "(or pass tensorboard_figures=False)"
        )
    return bool(requested)


def log_model_figures(agent: Any, ep: Episode, step: int) -> None:
    """The thesis's view of the regression (Figs 4.3/4.4) on the newest real episode, before
    it joins the data: true next states against the one-step predictive (+-1 sd), and
    imagined trajectories from its start state under its logged actions."""
    from bayes_policy_search.plots import one_step_figure, trajectory_figure

    world = agent.world
    x = torch.as_tensor(np.concatenate([ep.observations, ep.actions], -1))
    mean, var = world.dynamics.predict(x)
    fig = one_step_figure(ep.next_observations, mean.numpy(), var.sqrt().numpy())
    agent.logger.figure("model/one_step", fig, step)
    gen = torch.Generator().manual_seed(step)  # a picture, not part of the run's randomness
    imagined = model_checks.imagine_under_actions(
        world,
        torch.as_tensor(ep.observations[0]),
        torch.as_tensor(ep.actions),
        FIGURE_PARTICLES,
        gen,
    )
    real = np.concatenate([ep.observations[:1], ep.next_observations], 0)
    agent.logger.figure("model/imagined_trajectories", trajectory_figure(real, imagined), step)


def final_metrics(history: list[dict[str, Any]], threshold: float | None) -> dict[str, float]:
    """``hparam/*`` metrics of a run: last and best evaluation return, and the first
    episode at or past ``threshold`` (NaN when never, or no threshold is known)."""
    evals = [(h["episode"], h["eval/mean_return"]) for h in history if "eval/mean_return" in h]
    first = math.nan
    if threshold is not None:
        first = next((float(e) for e, v in evals if v >= threshold), math.nan)
    return {
        "hparam/last_eval_return": evals[-1][1] if evals else math.nan,
        "hparam/best_eval_return": max(v for _, v in evals) if evals else math.nan,
        "hparam/episodes_to_threshold": first,
    }
