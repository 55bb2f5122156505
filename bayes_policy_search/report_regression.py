"""The report of agent "regression" experiments (the thesis's model checks,
:mod:`bayes_policy_search.diagnostics`), which have no learning curve.

:func:`regression_section` is the markdown of one such experiment: per seed, what was fitted
and held out, and a table of RMSE and calibration (the fraction of real values inside the
predictive mean +- 1 and +- 2 sd), one step and multi step; :func:`regression_figures` draws
the thesis's figures of one row (``fig_NAME_one_step.png``, ``fig_NAME_trajectories.png``,
``fig_NAME_reward.png``, on MountainCar also ``fig_NAME_reward_goal.png``).
:func:`is_regression` tells such experiments apart; :mod:`bayes_policy_search.report` calls
these for them, draws their figures from the lowest seed's row and leaves them out of the
summary table.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from bayes_policy_search.experiment import ExperimentSpec
from bayes_policy_search.report_format import commits, frac, median, sig

__all__ = ["is_regression", "regression_figures", "regression_section"]


def is_regression(spec: ExperimentSpec) -> bool:
    """Whether ``spec`` is a model-check experiment (agent "regression")."""
    return spec.agent == "regression"


def regression_section(rows: Sequence[Mapping[str, Any]], spec: ExperimentSpec) -> str:
    """One "regression" experiment: per seed, what was fitted and held out, and a table of
    RMSE and the fraction of real values inside the predictive mean +- 1 and +- 2 sd (one
    step: the model's predictive given the real ``(s_t, a_t)``; multi step: mean and sd of
    the imagined trajectories at each step), per kept state dim and the reward; with more
    state dims than kept ones, their median too; MountainCar: the reward model's sd at the
    goal against the data's."""
    lines = [f"**{spec.name}**: {spec.agent}, {spec.env}. {spec.description}".rstrip()]
    for row in rows:
        g = row["regression"]
        m = g["metrics"]
        reward = (
            f"{g['reward_features']} for the learned reward"
            if g["reward"] == "learned"
            else "the known reward"
        )
        lines.append(
            f"Seed {row['seed']}: fitted on {g['train_episodes']} random episode(s) "
            f"({g['train_points']} points), D = {g['features']} per dynamics output"
            f"{' (shared covariance)' if g.get('shared_covariance') else ''}, {reward}; "
            f"scored on one held-out random episode of {g['steps']} steps (env seed "
            f"{g['heldout_seed']}), {g['trajectories']} imagined trajectories under its actions. "
            f"Calibrated: +-1 sd ~0.68, +-2 sd ~0.95. Wall {row['wall_s']:.0f} s; "
            f"{commits([row])}."
        )
        lines.append("")
        head = ["", "RMSE 1-step", "+-1 sd", "+-2 sd", "RMSE multi-step", "+-1 sd", "+-2 sd"]
        lines.append("| " + " | ".join(head) + " |")
        lines.append("|---|" + "---:|" * (len(head) - 1))
        one, multi = m["one_step"], m["multi_step"]
        cells = _metric_cells
        for i, label in zip(g["state_dims"], g["state_names"]):
            lines.append("| " + " | ".join([label, *cells(one, i), *cells(multi, i)]) + " |")
        if len(g["state_dims"]) < g["state_dim"]:
            label = f"median of all {g['state_dim']} state dims"
            lines.append("| " + " | ".join([label, *cells(one, None), *cells(multi, None)]) + " |")
        if m.get("reward") is not None:
            lines.append("| " + " | ".join(["reward", *cells(m["reward"], 0), "", "", ""]) + " |")
        goal = m.get("goal_reward")
        if goal is not None:
            sd, mean, true = goal["sd"], goal["mean"], goal["true"]
            lines.append("")
            lines.append(
                f"Reward model at the goal, never reached by the random data "
                f"({goal['points']} states with x >= {min(goal['positions']):g}, s' from the env's "
                f"step): predictive sd {sig(sd[1])} (median; {sig(sd[0])} to "
                f"{sig(sd[2])}) against {sig(goal['data_sd'][0])} along the held-out episode "
                f"(median; max {sig(goal['data_sd'][1])}), {sig(goal['sd_ratio'])} times "
                f"larger; predictive mean {sig(mean[1])} (median) where the true reward is "
                f"{sig(true[1])} (median)."
            )
    return "\n".join(lines)


def _metric_cells(block: Mapping[str, Any], i: int | None) -> list[str]:
    """RMSE, +-1 sd and +-2 sd coverage of dim ``i`` of a metrics block (None: the median
    over its dims)."""
    keys = ("rmse", "coverage_1sd", "coverage_2sd")
    vals = [block[k][i] if i is not None else median(block[k]) for k in keys]
    return [sig(vals[0]), frac(vals[1]), frac(vals[2])]


def regression_figures(name: str, row: Mapping[str, Any], out_dir: Path) -> list[Path]:
    """The thesis's model figures of one row: ``fig_NAME_one_step.png`` (Figs 4.3/4.6/4.10),
    ``fig_NAME_trajectories.png`` (4.4/4.7/4.11) and, with a learned reward,
    ``fig_NAME_reward.png`` (4.5/4.8); MountainCar also ``fig_NAME_reward_goal.png``, the
    reward model along the track up to the goal its data never reached."""
    import numpy as np

    from bayes_policy_search.plots import one_step_figure, trajectory_figure

    g = row["regression"]
    arr = g["arrays"]
    names = g["state_names"]
    fit = (
        f"{g['env']}, seed {row['seed']}: {g['train_points']} training points, D = {g['features']}"
    )

    def array(key: str) -> Any:
        return np.asarray(arr[key], dtype=np.float64)  # None (non-finite) -> nan

    figures = {
        "one_step": one_step_figure(
            array("true_next"), array("pred_mean"), array("pred_std"), names,
            title=f"One-step predictions of s_t+1: true vs predicted mean ± 1 sd\n{fit}",
        ),
        "trajectories": trajectory_figure(
            array("real"), array("imagined"), names,
            title=f"Real vs {g['trajectories']} imagined trajectories from s_0 under the logged "
            f"actions\n{fit}",
        ),
    }  # fmt: skip
    if arr.get("reward_mean") is not None:
        title = f"Rewards: true vs predicted mean ± 1 sd\n{fit}"
        goal = g["metrics"].get("goal_reward")
        if goal is not None:
            title += (
                f"\nreward sd at the unseen goal {sig(goal['sd'][1])}, along the data "
                f"{sig(goal['data_sd'][0])} (medians)"
            )
        figures["reward"] = one_step_figure(
            array("reward")[:, None],
            array("reward_mean")[:, None],
            array("reward_std")[:, None],
            ["reward r_t"],
            title=title,
        )
        figures["reward"].axes[-1].set_xlabel("time step t (prediction of r_t)")
        if goal is not None and goal.get("slice") is not None:
            figures["reward_goal"] = _goal_slice_figure(goal, fit)
    paths = []
    for kind, fig in figures.items():
        path = out_dir / f"fig_{name}_{kind}.png"
        fig.savefig(path)
        paths.append(path)
    return paths


def _goal_slice_figure(goal: Mapping[str, Any], fit: str) -> Any:
    """MountainCar (thesis Fig 4.8's point): the reward model's predictive along the track,
    true reward, mean +- 1 sd and the sd on a log scale, with the training data's positions
    shaded and the goal marked."""
    import numpy as np
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    sl = goal["slice"]
    x, mean, sd, true = (
        np.asarray(sl[k], dtype=np.float64) for k in ("position", "mean", "sd", "true")
    )
    fig = Figure(figsize=(7.0, 4.6), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    ax, ax_sd = fig.subplots(2, 1, sharex=True)
    lo, hi = sl["train_positions"]
    for a in (ax, ax_sd):
        a.axvspan(lo, hi, color="0.85", label="training positions")
        a.axvline(min(goal["positions"]), color="0.3", ls="--", lw=1, label="goal x = 0.45")
        a.grid(alpha=0.3)
    ax.fill_between(x, mean - sd, mean + sd, color="tab:green", alpha=0.35, lw=0, label="± 1 sd")
    ax.plot(x, true, color="tab:blue", lw=1.4, label="true")
    ax.plot(x, mean, color="tab:purple", lw=1.1, label="predicted mean")
    ax.set_ylabel("reward")
    ax.legend(loc="upper left", fontsize="small", ncol=3)
    ax_sd.semilogy(x, sd, color="tab:green", lw=1.4)
    ax_sd.set_ylabel("predictive sd")
    ax_sd.set_xlabel(f"position (velocity {sl['velocity']:g}, action {sl['action']:g})")
    fig.suptitle(f"Reward model along the track: the goal was never in the data\n{fit}")
    return fig
