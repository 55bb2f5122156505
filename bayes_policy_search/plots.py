"""Matplotlib figures of the world model, in the style of the thesis's Figs 4.3 and 4.4.

The figures are plain ``matplotlib.figure.Figure`` objects rendered by Agg on demand: nothing
here imports ``matplotlib.pyplot`` or touches matplotlib's global state (backend, rcParams,
open-figure registry). Hand them to :meth:`bayes_policy_search.logger.Logger.figure`, or save
them with ``fig.savefig(path)``.

matplotlib is an optional dependency (the ``plot`` extra); it is imported when a figure is
asked for, and its absence raises a one-line :class:`ImportError` saying what to install.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from matplotlib.figure import Figure

MATPLOTLIB_HINT = "figures need matplotlib: pip install 'bayes-policy-search[plot]'"

# The thesis's colours: true curve blue, one-step prediction purple with green 1-sd error
# bars (Fig 4.3); sampled imagined trajectories red (Fig 4.4).
_TRUE = "tab:blue"
_PRED = "tab:purple"
_BAND = "tab:green"
_IMAGINED = "tab:red"


def require_matplotlib() -> None:
    """Raise a one-line ``ImportError`` naming the extra to install when matplotlib is missing."""
    try:
        import matplotlib  # noqa: F401
    except ImportError as e:
        raise ImportError(MATPLOTLIB_HINT) from e


def _as_array(x: Any) -> np.ndarray:
    if hasattr(x, "detach"):  # a torch tensor, on any device
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float64)


def _names(names: Sequence[str] | None, S: int) -> list[str]:
    if names is None:
        return [f"s[{i}]" for i in range(S)]
    names = list(names)
    if len(names) != S:
        raise ValueError(f"names: expected {S} names (one per state dim S), got {len(names)}")
    return [str(n) for n in names]


def _new_figure(S: int, width: float = 7.0, row_height: float = 1.9) -> tuple[Figure, Any]:
    require_matplotlib()
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, 0.7 + row_height * S), dpi=100, layout="constrained")
    axes = fig.subplots(S, 1, sharex=True, squeeze=False)[:, 0]
    return fig, axes


def one_step_figure(
    true_next: Any,
    pred_mean: Any,
    pred_std: Any,
    names: Sequence[str] | None = None,
    *,
    title: str | None = "One-step predictions: true vs predictive mean ± 1 sd",
) -> Figure:
    """True next states against the model's one-step predictions over one episode (Fig 4.3).

    One subplot per state dim: the true ``s_{t+1}`` (blue), the predictive mean given the real
    ``(s_t, a_t)`` (purple) and a band of ± one predictive standard deviation (green), against
    the time step ``t``.

    Args:
        true_next: (T, S) the real next states of an episode.
        pred_mean: (T, S) the predictive mean of each next state.
        pred_std: (T, S) the predictive standard deviation (non-negative).
        names: S labels for the state dims (default ``s[0]``, ``s[1]``, ...).
        title: the figure's title, or None for none.

    Returns:
        A ``matplotlib.figure.Figure`` (no pyplot involved).

    Raises:
        ValueError: on shapes that do not agree, or a negative standard deviation.
        ImportError: when matplotlib is not installed.
    """
    y = _as_array(true_next)
    mu = _as_array(pred_mean)
    sd = _as_array(pred_std)
    if y.ndim != 2 or y.shape[0] < 1 or y.shape[1] < 1:
        raise ValueError(f"true_next: expected shape (T, S) with T, S >= 1, got {y.shape}")
    for name, a in (("pred_mean", mu), ("pred_std", sd)):
        if a.shape != y.shape:
            raise ValueError(f"{name}: expected shape (T, S) = {y.shape}, got {a.shape}")
    if np.any(sd < 0):
        raise ValueError("pred_std: expected non-negative standard deviations")
    T, S = y.shape
    labels = _names(names, S)

    fig, axes = _new_figure(S)
    t = np.arange(T)
    for i, ax in enumerate(axes):
        ax.fill_between(
            t,
            mu[:, i] - sd[:, i],
            mu[:, i] + sd[:, i],
            color=_BAND,
            alpha=0.35,
            lw=0,
            label="± 1 sd",
        )
        ax.plot(t, y[:, i], color=_TRUE, lw=1.4, label="true")
        ax.plot(t, mu[:, i], color=_PRED, lw=1.1, label="predicted mean")
        ax.set_ylabel(labels[i])
        ax.grid(alpha=0.3)
    axes[0].legend(loc="best", fontsize="small", ncol=3)
    axes[-1].set_xlabel("time step t (prediction of s_{t+1})")
    if title:
        fig.suptitle(title)
    return fig


def trajectory_figure(
    real: Any,
    imagined: Any,
    names: Sequence[str] | None = None,
    *,
    title: str | None = "Imagined trajectories from the real start state, logged actions",
) -> Figure:
    """Imagined trajectories under the logged actions against the real one (Fig 4.4).

    One subplot per state dim: P sampled imagined trajectories (thin red lines), each started
    from the real start state and driven by the episode's actions, and the real trajectory
    (bold blue), against the time step.

    Args:
        real: (T+1, S) the real states ``s_0 .. s_T`` of an episode.
        imagined: (P, T+1, S) P sampled trajectories; ``imagined[:, 0]`` is normally ``real[0]``.
        names: S labels for the state dims (default ``s[0]``, ``s[1]``, ...).
        title: the figure's title, or None for none.

    Returns:
        A ``matplotlib.figure.Figure`` (no pyplot involved).

    Raises:
        ValueError: on shapes that do not agree.
        ImportError: when matplotlib is not installed.
    """
    x = _as_array(real)
    xs = _as_array(imagined)
    if x.ndim != 2 or x.shape[0] < 1 or x.shape[1] < 1:
        raise ValueError(f"real: expected shape (T+1, S) with T+1, S >= 1, got {x.shape}")
    if xs.ndim != 3 or xs.shape[0] < 1 or xs.shape[1:] != x.shape:
        raise ValueError(
            f"imagined: expected shape (P, T+1, S) = (P, {x.shape[0]}, {x.shape[1]}) "
            f"with P >= 1, got {xs.shape}"
        )
    P = xs.shape[0]
    T1, S = x.shape
    labels = _names(names, S)

    fig, axes = _new_figure(S)
    t = np.arange(T1)
    for i, ax in enumerate(axes):
        # one Line2D per trajectory would cost P artists per subplot; a single call with a
        # (T+1, P) array is the same picture
        lines = ax.plot(t, xs[:, :, i].T, color=_IMAGINED, lw=0.7, alpha=0.45)
        lines[0].set_label(f"imagined ({P} samples)")
        ax.plot(t, x[:, i], color=_TRUE, lw=2.2, label="real")
        ax.set_ylabel(labels[i])
        ax.grid(alpha=0.3)
    axes[0].legend(loc="best", fontsize="small", ncol=2)
    axes[-1].set_xlabel("time step t")
    if title:
        fig.suptitle(title)
    return fig
