"""TensorBoard logging: fixed tag namespaces, a dashboard layout, figures and hparams.

Tag namespaces: ``rollout/``, ``train/``, ``model/``, ``cmaes/``, ``cmaes_gen/``, ``eval/``,
``time/`` and ``hparam/`` (the HParams table's metrics).

TensorBoard scalars have one step axis per tag, and a resumed run drops (``purge_step``) every
event of its run directory at or past that step, whatever the tag. So scalars on another axis
than the real episode live in their own run sub-directory with its own purge step:

========== ================================ ======================================
axis       where                            step
========== ================================ ======================================
episode    ``log_dir``                      real episodes so far (the agent's count)
generation ``log_dir/generations``          the agent's running CMA-ES generation count
env_steps  ``log_dir/env_steps``            real environment steps so far
========== ================================ ======================================

In TensorBoard these show as the runs ``<run>``, ``<run>/generations`` and ``<run>/env_steps``;
the custom-scalars dashboard written by :meth:`Logger.layout` draws tags from all three. The
sub-directories are made only when something is written on that axis.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
import sys
from collections.abc import Iterable, Mapping
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from torch.utils.tensorboard import SummaryWriter
from torch.utils.tensorboard.summary import hparams as _hparams_summaries

if TYPE_CHECKING:
    from matplotlib.figure import Figure

Axis = Literal["episode", "generation", "env_steps"]
Kind = Literal["bps", "ddpg", "pilco"]

AXIS_SUBDIRS: dict[str, str | None] = {
    "episode": None,
    "generation": "generations",
    "env_steps": "env_steps",
}
"""The run sub-directory of each step axis (None: ``log_dir`` itself)."""

ENV_STEPS_SUFFIX = "_by_env_steps"
ENV_STEPS_TAGS = ("eval/mean_return", "rollout/episode_return")
"""The tags :meth:`Logger.episode` repeats against env steps, as ``<tag>_by_env_steps``."""


def _exact(*tags: str) -> list[str]:
    """Custom-scalars charts match their tag entries as regexes (``re.match``): anchor them."""
    return ["^" + re.escape(t) + "$" for t in tags]


def _per_output(prefix: str) -> list[str]:
    """One line per output index ``<prefix>/<i>``."""
    return ["^" + re.escape(prefix) + r"/\d+$"]


_LEARNING: dict[str, list[Any]] = {
    "return per real episode (eval mean, training episode)": [
        "Multiline",
        _exact("eval/mean_return", "rollout/episode_return"),
    ],
    "return against env steps (eval mean, training episode)": [
        "Multiline",
        _exact(*(t + ENV_STEPS_SUFFIX for t in ENV_STEPS_TAGS)),
    ],
}
_MODEL: dict[str, list[Any]] = {
    "H-step return of the chosen policy: imagined vs real": [
        "Multiline",
        _exact("rollout/imagined_return_H", "rollout/real_return_H"),
    ],
    "dynamics one-step RMSE per output, new episode before it is added": [
        "Multiline",
        _per_output("model/dynamics_rmse"),
    ],
    "dynamics one-step NLL per output, new episode before it is added": [
        "Multiline",
        _per_output("model/dynamics_nll"),
    ],
    "dynamics one-step squared error / epistemic variance per output (1: calibrated)": [
        "Multiline",
        _per_output("model/dynamics_calibration"),
    ],
    "reward one-step RMSE, new episode before it is added": [
        "Multiline",
        _exact("model/reward_rmse"),
    ],
}
_SEARCH: dict[str, list[Any]] = {
    "CMA-ES fitness per generation (imagined return: best, mean, median)": [
        "Multiline",
        _exact("cmaes_gen/best", "cmaes_gen/mean", "cmaes_gen/median"),
    ],
    "CMA-ES sigma per generation": ["Multiline", _exact("cmaes_gen/sigma")],
    "CMA-ES fitness per epoch (best, mean)": [
        "Multiline",
        _exact("cmaes/best_fitness", "cmaes/mean_fitness"),
    ],
    "CMA-ES sigma per epoch": ["Multiline", _exact("cmaes/sigma")],
    "incumbent kept (1) or replaced (0) per epoch": [
        "Multiline",
        _exact("cmaes/kept_incumbent"),
    ],
}
_CATEGORIES: dict[str, dict[str, list[Any]]] = {
    "1. Learning": _LEARNING,
    "2. Model vs reality": _MODEL,
    "3. Search health": _SEARCH,
}
_KIND_CATEGORIES: dict[str, tuple[str, ...]] = {
    "bps": ("1. Learning", "2. Model vs reality", "3. Search health"),
    "pilco": ("1. Learning", "2. Model vs reality"),
    "ddpg": ("1. Learning",),
}


def dashboard_layout(kind: Kind = "bps") -> dict[str, dict[str, list[Any]]]:
    """The custom-scalars layout of one agent kind, as ``add_custom_scalars`` takes it.

    ``{category: {chart title: ["Multiline", [tag regex, ...]]}}``; every regex is anchored
    (an exact tag is ``^<escaped tag>$``; per-output tags are ``^<prefix>/\\d+$``). Charts are
    the same objects for every kind, so TensorBoard merges the layouts of a sweep that mixes
    agent kinds into one dashboard.

    Raises:
        ValueError: for a kind other than ``"bps"``, ``"ddpg"``, ``"pilco"``.
    """
    if kind not in _KIND_CATEGORIES:
        raise ValueError(f"kind: expected one of {sorted(_KIND_CATEGORIES)}, got {kind!r}")
    return {
        c: {title: [chart[0], list(chart[1])] for title, chart in _CATEGORIES[c].items()}
        for c in _KIND_CATEGORIES[kind]
    }


def flatten_config(config: Mapping[str, Any] | Any, prefix: str = "") -> dict[str, Any]:
    """A config as HParams values: nested keys joined with dots, each value a bool-free scalar.

    ``config`` is a mapping or a dataclass instance (nested mappings and dataclasses are
    flattened). ints and floats stay numbers (numpy scalars become Python ones); strings stay;
    everything else (bools, None, tuples, lists, paths, ...) becomes its ``str``, so the table
    shows ``True``, ``None``, ``(8,)``.
    """
    if dataclasses.is_dataclass(config) and not isinstance(config, type):
        config = {f.name: getattr(config, f.name) for f in dataclasses.fields(config)}
    if not isinstance(config, Mapping):
        raise TypeError(f"config: expected a mapping or a dataclass, got {type(config).__name__}")
    out: dict[str, Any] = {}
    for k, v in config.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping) or (dataclasses.is_dataclass(v) and not isinstance(v, type)):
            out.update(flatten_config(v, key + "."))
            continue
        if isinstance(v, np.generic):
            v = v.item()
        if isinstance(v, bool) or not isinstance(v, (int, float, str)):
            v = str(v)
        out[key] = v
    return out


class Logger:
    """TensorBoard writer of one run directory, with one sub-run per extra step axis.

    Args:
        log_dir: the run directory; event files of the episode axis go here.
        purge_step: on a resumed run, the first episode-axis step to write again: TensorBoard
            hides that run directory's events at or past it (pass episodes-so-far + 1).
        generation_purge_step: the same for the ``generations`` sub-run (pass the generation
            counter at the checkpoint + 1).
        env_steps_purge_step: the same for the ``env_steps`` sub-run (env steps at the
            checkpoint + 1).

    A purge step only takes effect in the directory it names: resuming with ``purge_step``
    alone leaves the sub-runs' events past the checkpoint in place, drawn twice.
    """

    def __init__(
        self,
        log_dir: str | os.PathLike,
        *,
        purge_step: int | None = None,
        generation_purge_step: int | None = None,
        env_steps_purge_step: int | None = None,
    ) -> None:
        self.log_dir = os.fspath(log_dir)
        self.writer = SummaryWriter(self.log_dir, purge_step=purge_step)
        self._purge = {"generation": generation_purge_step, "env_steps": env_steps_purge_step}
        self._writers: dict[str, SummaryWriter] = {"episode": self.writer}

    # ------------------------------------------------------------------ basics
    def _writer(self, axis: Axis) -> SummaryWriter:
        w = self._writers.get(axis)
        if w is None:
            if axis not in AXIS_SUBDIRS:
                raise ValueError(f"axis: expected one of {list(AXIS_SUBDIRS)}, got {axis!r}")
            sub = AXIS_SUBDIRS[axis]
            assert sub is not None
            w = SummaryWriter(os.path.join(self.log_dir, sub), purge_step=self._purge[axis])
            self._writers[axis] = w
        return w

    def scalar(self, tag: str, value: float, step: int, *, axis: Axis = "episode") -> None:
        """One scalar ``tag`` at ``step`` of ``axis`` (default: the real-episode axis)."""
        self._writer(axis).add_scalar(tag, float(value), int(step))

    def text(self, tag: str, text: str) -> None:
        """A text block (rendered as code) at step 0, e.g. the resolved config as JSON."""
        self.writer.add_text(tag, "```\n" + text + "\n```", 0)

    def flush(self) -> None:
        """Write everything pending of every axis to disk."""
        for w in self._writers.values():
            w.flush()

    def close(self) -> None:
        """Flush and close every writer; the Logger is not used after this."""
        for w in self._writers.values():
            w.close()

    def __enter__(self) -> Logger:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ dashboards
    def layout(self, kind: Kind = "bps") -> None:
        """Write the custom-scalars dashboard of ``kind`` into the run (tag
        ``custom_scalars__config__``, step 0); see :func:`dashboard_layout` for the charts.

        Call once per run directory, at the start of a fresh run. Calling it again (a resumed
        run) is harmless: TensorBoard reads the first layout of each run, and merges the
        layouts of all runs by category title.

        Categories: ``bps``: 1. Learning, 2. Model vs reality, 3. Search health; ``pilco``:
        1 and 2; ``ddpg``: 1.
        """
        self.writer.add_custom_scalars(dashboard_layout(kind))

    def episode(
        self, step: int, scalars: Mapping[str, Any], *, env_steps: int | None = None
    ) -> None:
        """The scalars of one real episode, at episode ``step``.

        Writes every entry whose tag contains ``/`` and whose value is a finite int, float,
        bool, numpy scalar or 0-d tensor (others are skipped, so an info dict can be passed
        whole). With ``env_steps``, the
        tags in :data:`ENV_STEPS_TAGS` present are also written as ``<tag>_by_env_steps`` at
        step ``env_steps`` on the env-steps axis.
        """
        for tag, value in _finite_scalars(scalars.items()):
            self.scalar(tag, value, step)
            if env_steps is not None and tag in ENV_STEPS_TAGS:
                self.scalar(tag + ENV_STEPS_SUFFIX, value, env_steps, axis="env_steps")

    def generation(self, step: int, fitnesses: Any, sigma: float) -> None:
        """One CMA-ES generation at the agent's running generation counter ``step``.

        Args:
            step: the global generation count (across epochs and restarts), not the episode.
            fitnesses: (C,) the generation's fitness values, higher is better (the mean
                imagined return of each candidate); non-finite ones are left out.
            sigma: CMA-ES's step size after this generation.

        Writes ``cmaes_gen/best`` (the maximum), ``cmaes_gen/mean``, ``cmaes_gen/median``
        (only when some fitness is finite) and ``cmaes_gen/sigma``, on the generation axis.
        """
        if hasattr(fitnesses, "detach"):
            fitnesses = fitnesses.detach().cpu().numpy()
        f = np.asarray(fitnesses, dtype=np.float64)
        if f.ndim != 1 or f.size == 0:
            raise ValueError(f"fitnesses: expected shape (C,) with C >= 1, got {f.shape}")
        f = f[np.isfinite(f)]
        if f.size:
            self.scalar("cmaes_gen/best", float(f.max()), step, axis="generation")
            self.scalar("cmaes_gen/mean", float(f.mean()), step, axis="generation")
            self.scalar("cmaes_gen/median", float(np.median(f)), step, axis="generation")
        self.scalar("cmaes_gen/sigma", float(sigma), step, axis="generation")

    def figure(self, tag: str, fig: Figure, step: int, *, close: bool = True) -> None:
        """A matplotlib figure as a PNG image ``tag`` at episode ``step``.

        Rendered by Agg on the figure itself (no pyplot, no backend switch). With ``close``,
        a figure that pyplot manages is closed (only when the caller has imported pyplot).

        Raises:
            ImportError: one line naming the ``plot`` extra, when matplotlib is missing.
        """
        from bayes_policy_search.plots import require_matplotlib

        require_matplotlib()
        from matplotlib.backends.backend_agg import FigureCanvasAgg

        canvas = fig.canvas if isinstance(fig.canvas, FigureCanvasAgg) else FigureCanvasAgg(fig)
        canvas.draw()
        image = np.asarray(canvas.buffer_rgba())[:, :, :3]
        self.writer.add_image(tag, image, int(step), dataformats="HWC")
        if close and "matplotlib.pyplot" in sys.modules:
            sys.modules["matplotlib.pyplot"].close(fig)

    def hparams(
        self,
        config: Mapping[str, Any] | Any,
        metrics: Mapping[str, float],
        *,
        step: int = 0,
        experiment: bool = True,
    ) -> None:
        """The run's config and final metrics for TensorBoard's HParams table.

        Writes, into the run directory itself (not a sub-directory, unlike
        ``SummaryWriter.add_hparams``), the summaries ``_hparams_/experiment`` (with
        ``experiment``), ``_hparams_/session_start_info`` (the flattened config, see
        :func:`flatten_config`) and ``_hparams_/session_end_info`` (status success), and each
        metric as a scalar at ``step`` (the table shows each metric's latest value).

        Args:
            config: the resolved config, a mapping or a dataclass instance.
            metrics: tag -> value, tags under ``hparam/`` (e.g. ``hparam/last_eval_return``,
                ``hparam/best_eval_return``, ``hparam/episodes_to_threshold``; NaN for
                "never"): names apart from every other scalar tag.
            step: the episode step the metric scalars are written at (e.g. episodes so far).
            experiment: write ``_hparams_/experiment``, which fixes the table's columns to this
                run's config keys and these metrics. TensorBoard takes one run's experiment for
                the whole log directory, so runs that share a table should share keys; with
                False, TensorBoard builds the columns from all runs' configs, and every scalar
                tag becomes a metric column.

        Call once per run, at the end; a second call updates the metrics (latest value) but
        not the config (TensorBoard keeps the first).
        """
        hp = flatten_config(config)
        m = {str(k): float(v) for k, v in metrics.items()}
        exp, ssi, sei = _hparams_summaries(hp, m)
        fw = self.writer._get_file_writer()  # the run dir's own event file
        if experiment:
            fw.add_summary(exp, int(step))
        fw.add_summary(ssi, int(step))
        fw.add_summary(sei, int(step))
        for tag, value in m.items():
            self.scalar(tag, value, step)


def _finite_scalars(items: Iterable[tuple[str, Any]]) -> Iterable[tuple[str, float]]:
    for tag, value in items:
        if "/" not in tag:
            continue
        if isinstance(value, np.generic) or (hasattr(value, "detach") and value.ndim == 0):
            value = value.item()  # numpy scalars, 0-d torch tensors
        if isinstance(value, (int, float)) and math.isfinite(value):
            yield tag, float(value)
