"""Tables and figures generated from experiment rows (``results/NAME.jsonl``).

:func:`collect_rows` reads the rows, :func:`markdown_sections` turns them into one markdown
section per experiment plus a ``summary`` across experiments (the sections that
:mod:`bayes_policy_search.report_regions` writes into a markdown file's marker regions), and
:func:`write_figures` draws the learning curves. Table cells are formatted by
:mod:`bayes_policy_search.report_format`.

The target of each experiment (threshold, reach_by, stays_through) and its description come
from ``experiments/NAME.toml`` where that file exists (so a changed threshold needs no rerun),
else from the spec stored in the rows. Reach and stays are judged by
:func:`bayes_policy_search.rows.reach_stays`, the one definition.

Experiments of agent "regression" (the thesis's model checks,
:mod:`bayes_policy_search.diagnostics`) have no learning curve: their section and figures are
those of :mod:`bayes_policy_search.report_regression` (figures drawn from the lowest seed's
row), and the summary table leaves them out.

A comparison (the thesis's Figs 4.9, 4.14 and 4.15: agents side by side on one task) is a
small file ``experiments/comparisons/NAME.toml`` naming the experiments to set beside each
other::

    title = "Thesis Fig. 4.9(a): BPS against DDPG on Pendulum-v1"
    experiments = ["pendulum_defaults", "pendulum_ddpg_early"]

Its section (key NAME, where one of its experiments has rows) is one line per experiment
(median evaluation after each real episode, reach, stays, wall time) and its figure
``fig_NAME.png`` their curves on one axis; experiments without rows yet are listed as not run.
The comparison named ``summary`` is not drawn: it names the experiments of the headline table
(key ``summary``), and key ``all_experiments`` has the same table for every experiment.
"""

from __future__ import annotations

import itertools
import os
import re
import statistics
import textwrap
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bayes_policy_search.experiment import ExperimentSpec, list_specs, tomllib_module
from bayes_policy_search.report_format import commits, episode, median, num, seed_list, yes
from bayes_policy_search.report_regression import (
    is_regression,
    regression_figures,
    regression_section,
)
from bayes_policy_search.rows import (
    ROW_SCHEMA,
    SeedSummary,
    episode_evals,
    read_rows,
    seed_summary,
    spec_of_row,
)

__all__ = [
    "SUMMARY_KEY",
    "Comparison",
    "changed_settings",
    "collect_rows",
    "comparison_section",
    "experiment_section",
    "load_comparisons",
    "markdown_sections",
    "summary_section",
    "write_figures",
]

SUMMARY_KEY = "summary"
"""Marker key of the headline table: the experiments of ``comparisons/summary.toml`` where that
file exists (the README's one table), else every learning experiment."""
ALL_KEY = "all_experiments"
"""Marker key of the table of every learning experiment with rows."""

_NAME_RE = re.compile(r"^[A-Za-z0-9_-]+$")


# ------------------------------------------------------------------------------------ rows
def collect_rows(
    results_dir: str | os.PathLike,
) -> tuple[dict[str, list[dict[str, Any]]], list[Path]]:
    """Rows per experiment from ``results_dir/NAME.jsonl``, each list sorted by seed.

    Files whose stem is not a plain experiment name (the ``NAME.COMMIT.jsonl`` rows moved
    aside by a rerun) are not read. Files without rows of the current schema (older formats)
    or that do not parse are returned in the second list, not read.
    """
    by_name: dict[str, list[dict[str, Any]]] = {}
    skipped: list[Path] = []
    for path in sorted(Path(results_dir).glob("*.jsonl")):
        if not _NAME_RE.match(path.stem):
            continue
        try:
            rows = [r for r in read_rows(path) if r.get("schema") == ROW_SCHEMA]
        except ValueError:
            rows = []
        if not rows:
            skipped.append(path)
            continue
        seeds = [int(r["seed"]) for r in rows]
        twice = sorted({s for s in seeds if seeds.count(s) > 1})
        if twice:  # e.g. two runs of one experiment at once: counts would include both
            raise ValueError(
                f"{path} holds more than one row of seed(s) {twice}; keep one row per seed"
            )
        by_name[path.stem] = sorted(rows, key=lambda r: int(r["seed"]))
    return by_name, skipped


def _specs(
    by_name: Mapping[str, Sequence[Mapping[str, Any]]],
    experiments_dir: str | os.PathLike | None,
) -> dict[str, ExperimentSpec]:
    """The spec of each experiment: its TOML file where present, else the rows' last spec."""
    files: dict[str, ExperimentSpec] = {}
    if experiments_dir is not None and Path(experiments_dir).is_dir():
        files = {s.name: s for s in list_specs(experiments_dir)}
    return {name: files.get(name) or spec_of_row(rows[-1], name) for name, rows in by_name.items()}


@dataclass(frozen=True)
class Comparison:
    """Experiments set side by side (``experiments/comparisons/NAME.toml``)."""

    name: str
    title: str
    experiments: tuple[str, ...]
    kept_incumbents: bool = False
    """add the table of :func:`kept_incumbent_changes` (key ``kept_incumbents = true``)"""


def load_comparisons(experiments_dir: str | os.PathLike | None) -> list[Comparison]:
    """The comparisons in ``experiments_dir/comparisons/*.toml``, sorted by name (none where
    the folder does not exist).

    Raises:
        ValueError: one line naming the file and the bad key.
    """
    if experiments_dir is None:
        return []
    folder = Path(experiments_dir) / "comparisons"
    out = []
    for path in sorted(folder.glob("*.toml")):
        where = f"comparison {path}"
        try:
            d = tomllib_module().loads(path.read_text())
        except Exception as e:
            raise ValueError(f"{where}: not valid TOML ({str(e).splitlines()[0]})") from None
        unknown = sorted(set(d) - {"title", "experiments", "kept_incumbents"})
        if unknown:
            raise ValueError(
                f"{where}: unknown key(s) {unknown}; it takes title, experiments, kept_incumbents"
            )
        kept = d.get("kept_incumbents", False)
        if not isinstance(kept, bool):
            raise ValueError(f"{where}: kept_incumbents must be true or false")
        names = d.get("experiments")
        if not isinstance(names, list) or not names or not all(isinstance(n, str) for n in names):
            raise ValueError(f"{where}: experiments must be a non-empty list of names")
        if not _NAME_RE.match(path.stem):
            raise ValueError(f"{where}: the name may hold letters, digits, _ and - only")
        title = str(d.get("title", path.stem))
        out.append(Comparison(path.stem, title, tuple(names), kept_incumbents=kept))
    return out


# ---------------------------------------------------------------------------------- tables
def markdown_sections(
    by_name: Mapping[str, Sequence[Mapping[str, Any]]],
    experiments_dir: str | os.PathLike | None = None,
    current_configs: Mapping[str, Mapping[str, Any]] | None = None,
    setting_defaults: Mapping[str, Mapping[str, Any]] | None = None,
) -> dict[str, str]:
    """Markdown per marker key: one section per experiment (key = its name) and
    :data:`SUMMARY_KEY`, the table across experiments. No trailing newline.

    ``current_configs``: the resolved config each spec gives today (``agents.runner`` computes
    it; this module never imports agents). The summary tables mark an experiment whose rows
    were run with another value of a setting, e.g. before a default changed, so that no row
    stands for a config it was not run with (:func:`changed_settings`, with the defaults of
    each experiment's agent config from ``setting_defaults``, by experiment name)."""
    specs = _specs(by_name, experiments_dir)
    configs = current_configs or {}
    defaults = setting_defaults or {}
    sections = {
        name: regression_section(rows, specs[name])
        if is_regression(specs[name])
        else experiment_section(rows, specs[name])
        for name, rows in by_name.items()
    }
    learning = {n: r for n, r in by_name.items() if not is_regression(specs[n])}
    sections[ALL_KEY] = summary_section(
        learning, specs, current_configs=configs, setting_defaults=defaults
    )
    sections[SUMMARY_KEY] = sections[ALL_KEY]
    for comp in load_comparisons(experiments_dir):
        if comp.name == SUMMARY_KEY:  # the headline table's experiments, in its order
            headline = {n: learning[n] for n in comp.experiments if n in learning}
            sections[SUMMARY_KEY] = summary_section(
                headline, specs, ordered=True, current_configs=configs, setting_defaults=defaults
            )
        elif any(n in learning for n in comp.experiments):
            sections[comp.name] = comparison_section(comp, learning, specs)
    return sections


def comparison_section(
    comp: Comparison,
    by_name: Mapping[str, Sequence[Mapping[str, Any]]],
    specs: Mapping[str, ExperimentSpec],
) -> str:
    """One comparison: its title, one line per experiment with rows (agent, seeds, the median
    over seeds of the evaluation mean return after each real episode, reach, stays, median
    wall time per run), and the experiments not run yet."""
    present = [n for n in comp.experiments if n in by_name]
    missing = [n for n in comp.experiments if n not in by_name]
    lines = [f"**{comp.title}** (figure `fig_{comp.name}.png`)"]
    if present:
        evals = {n: [episode_evals(r) for r in by_name[n]] for n in present}
        episodes = sorted({e for n in present for ev in evals[n] for e in ev})
        head = ["experiment", "agent", "seeds", *[str(e) for e in episodes]]
        head += ["reach", "stays", "median wall (s)"]
        lines += ["", "Median evaluation mean return over seeds after each real episode:", ""]
        lines.append("| " + " | ".join(head) + " |")
        lines.append("|---|---|" + "---:|" * (len(head) - 2))
        for name in present:
            rows, spec = by_name[name], specs[name]
            summaries = [seed_summary(r, spec) for r in rows]
            n = len(summaries)
            cells = [name, spec.agent, str(n)]
            cells += [num(median([ev[e] for ev in evals[name] if e in ev])) for e in episodes]
            if spec.criteria[0] is None:
                cells += ["", ""]
            else:
                cells.append(f"{sum(bool(s.reached) for s in summaries)} / {n}")
                cells.append(f"{sum(bool(s.stays) for s in summaries)} / {n}")
            cells.append(f"{median([s.wall_s for s in summaries]):.0f}")
            lines.append("| " + " | ".join(cells) + " |")
        lines += ["", f"Rows: {commits([r for n in present for r in by_name[n]])}."]
        if comp.kept_incumbents:
            lines += ["", *kept_incumbent_table({n: by_name[n] for n in present})]
    if missing:
        lines += ["", f"Not run yet: {', '.join(missing)}."]
    return "\n".join(lines)


def kept_incumbent_changes(rows: Sequence[Mapping[str, Any]]) -> list[float]:
    """For every episode whose policy the incumbent check kept (``cmaes/kept_incumbent`` is
    1: the previous episode's weights ran again), the change of the evaluation mean return
    from the previous episode's, when the same weights were evaluated under the previous
    fit. With the belief input off the policy is a function of the state alone, so every
    change is 0; with it on, the refitted models change what the same weights do."""
    out = []
    for row in rows:
        history = row["history"]
        for before, entry in itertools.pairwise(history):
            if entry.get("cmaes/kept_incumbent") == 1.0:
                out.append(float(entry["eval/mean_return"]) - float(before["eval/mean_return"]))
    return out


def kept_incumbent_table(by_name: Mapping[str, Sequence[Mapping[str, Any]]]) -> list[str]:
    """Markdown lines: per experiment, the episodes whose policy the incumbent check kept, how
    many of them evaluate exactly as the episode before, and the median and the largest fall
    of the change (:func:`kept_incumbent_changes`)."""
    lines = [
        "Episodes whose policy the incumbent check kept, and the change of their evaluation "
        "from the episode before (the same weights under the previous fit):",
        "",
        "| experiment | kept | unchanged | median change | largest fall |",
        "|---|---:|---:|---:|---:|",
    ]
    for name, rows in by_name.items():
        d = kept_incumbent_changes(rows)
        if not d:
            lines.append(f"| {name} | 0 |  |  |  |")
            continue
        same = sum(abs(x) <= 1e-9 for x in d)
        lines.append(f"| {name} | {len(d)} | {same} | {num(median(d))} | {num(min(min(d), 0.0))} |")
    return lines


def experiment_section(rows: Sequence[Mapping[str, Any]], spec: ExperimentSpec) -> str:
    """One experiment: a line on what ran, a table seeds x evaluation mean return after each
    real episode (with first episode at the threshold, reach, stays and wall time per seed,
    medians in the last line), and the reach / stays counts."""
    threshold, reach_by, stays_through = spec.criteria
    summaries = [seed_summary(r, spec) for r in rows]
    evals = [episode_evals(r) for r in rows]
    episodes = sorted({e for ev in evals for e in ev})
    eval_n = sorted({str(r["config"].get("eval_episodes", "?")) for r in rows})
    lines = [f"**{spec.name}**: {spec.agent}, {spec.env}. {spec.description}".rstrip()]
    target = ""
    if threshold is not None:
        target = (
            f" Target: evaluation mean return >= {num(threshold)} by episode {reach_by}, "
            f"held through episode {stays_through}."
        )
    lines.append(
        f"Seeds {seed_list([s.seed for s in summaries])}, {spec.episodes} real episodes each "
        f"(episode 1 is the first; its evaluation scores the untrained policy); evaluation: "
        f"mean return of {'/'.join(eval_n)} fixed-seed episodes after each episode."
        f"{target} Rows: {commits(rows)}."
    )
    lines.append("")
    head = ["seed", *[str(e) for e in episodes]]
    if threshold is not None:
        head += [f"first >= {num(threshold)}", "reach", "stays"]
    head.append("wall (s)")
    lines.append("| " + " | ".join(head) + " |")
    lines.append("|" + "---:|" * len(head))
    for s, ev in zip(summaries, evals):
        cells = [str(s.seed), *[num(ev.get(e)) for e in episodes]]
        if threshold is not None:
            cells += [num(s.first), yes(s.reached), yes(s.stays)]
        cells.append(f"{s.wall_s:.0f}")
        lines.append("| " + " | ".join(cells) + " |")
    med = ["median", *[num(median([ev[e] for ev in evals if e in ev])) for e in episodes]]
    if threshold is not None:
        med += [episode(median([s.first for s in summaries if s.first is not None])), "", ""]
    med.append(f"{median([s.wall_s for s in summaries]):.0f}")
    lines.append("| " + " | ".join(med) + " |")
    lines.append("")
    n = len(summaries)
    wall = f"median wall time {median([s.wall_s for s in summaries]):.0f} s per seed."
    if threshold is not None:
        reached = sum(bool(s.reached) for s in summaries)
        stays = sum(bool(s.stays) for s in summaries)
        lines.append(f"Reach {reached} / {n}, stays {stays} / {n}; {wall}")
    else:
        lines.append(f"{n} seeds; {wall[0].upper()}{wall[1:]}")
    return "\n".join(lines)


def changed_settings(
    row: Mapping[str, Any],
    config: Mapping[str, Any],
    defaults: Mapping[str, Any] | None = None,
) -> list[str]:
    """The settings (dotted keys) whose value in ``row["config"]`` differs from ``config``.

    A setting the row does not record was added to the config since the row was run, with a
    default that keeps the behaviour before it (the rule every new setting here follows): it
    counts as changed where today's value differs from that default in ``defaults`` (the
    agent's config defaults; None: never). Settings the row has and today's config has not
    are ignored."""

    def diff(old: Mapping[str, Any], new: Mapping[str, Any], dflt: Any, prefix: str) -> list[str]:
        dflt = dflt if isinstance(dflt, Mapping) else None
        out = []
        for key, value in new.items():
            if key in old:
                if isinstance(old[key], Mapping) and isinstance(value, Mapping):
                    out += diff(old[key], value, (dflt or {}).get(key), f"{prefix}{key}.")
                elif old[key] != value:
                    out.append(prefix + key)
            elif dflt is not None and key in dflt and dflt[key] != value:
                out.append(prefix + key)
        return out

    return diff(row.get("config") or {}, config, defaults, "")


def summary_section(
    by_name: Mapping[str, Sequence[Mapping[str, Any]]],
    specs: Mapping[str, ExperimentSpec],
    *,
    ordered: bool = False,
    current_configs: Mapping[str, Mapping[str, Any]] | None = None,
    setting_defaults: Mapping[str, Mapping[str, Any]] | None = None,
) -> str:
    """One line per experiment (sorted by name, or in ``by_name``'s order with ``ordered``):
    target, reach and stays counts, medians of the first episode at the threshold (over the
    seeds that get there), final evaluation and wall time. An experiment named in
    ``current_configs`` whose rows differ from it (:func:`changed_settings`) has "(since
    changed: KEYS)" after its commit (``setting_defaults``: see :func:`markdown_sections`)."""
    configs = current_configs or {}
    defaults = setting_defaults or {}
    head = [
        "experiment",
        "agent",
        "env",
        "seeds",
        "episodes",
        "target (reach by, stays through)",
        "reach",
        "stays",
        "median first",
        "median final eval",
        "median wall (s)",
        "commit",
    ]
    lines = [
        "| " + " | ".join(head) + " |",
        "|" + "---|" * 3 + "---:|" * 2 + "---|" + "---:|" * 5 + "---|",
    ]
    for name in by_name if ordered else sorted(by_name):
        rows, spec = by_name[name], specs[name]
        summaries: list[SeedSummary] = [seed_summary(r, spec) for r in rows]
        n = len(summaries)
        threshold, reach_by, stays_through = spec.criteria
        if threshold is None:
            target, reach, stays, first = "", "", "", ""
        else:
            target = f">= {num(threshold)} ({reach_by}, {stays_through})"
            reach = f"{sum(bool(s.reached) for s in summaries)} / {n}"
            stays = f"{sum(bool(s.stays) for s in summaries)} / {n}"
            first = episode(median([s.first for s in summaries if s.first is not None]))
        final = num(median([s.final for s in summaries if s.final is not None]))
        wall = f"{median([s.wall_s for s in summaries]):.0f}"
        cells = [name, spec.agent, spec.env, str(n), str(spec.episodes), target, reach, stays]
        changed = sorted(
            {
                k
                for r in rows
                if name in configs
                for k in changed_settings(r, configs[name], defaults.get(name))
            }
        )
        cells += [first, final, wall, commits(rows, short=True)]
        cells[-1] += f" (since changed: {', '.join(changed)})" if changed else ""
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------- figures
def write_figures(
    by_name: Mapping[str, Sequence[Mapping[str, Any]]],
    out_dir: str | os.PathLike,
    experiments_dir: str | os.PathLike | None = None,
) -> list[Path]:
    """PNG learning curves: ``curve_NAME.png`` per experiment (median and min-max band over
    seeds of the evaluation mean return vs real episode) and ``fig_NAME.png`` per comparison
    (:func:`load_comparisons`) with rows; for "regression" experiments the thesis's model figures
    instead (:func:`bayes_policy_search.report_regression.regression_figures`). Returns the
    paths written.

    Uses matplotlib's Agg canvas directly (no pyplot, no global backend change).
    """
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
        from matplotlib.ticker import MaxNLocator
    except ImportError:
        raise ImportError(
            "figures need matplotlib: pip install 'bayes-policy-search[plot]' (or skip them)"
        ) from None

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    specs = _specs(by_name, experiments_dir)
    written: list[Path] = []
    for name in sorted(by_name):
        if is_regression(specs[name]):
            written += regression_figures(name, by_name[name][0], out_dir)
    by_name = {n: r for n, r in by_name.items() if not is_regression(specs[n])}

    def draw(names: Sequence[str], title: str, path: Path) -> None:
        fig = Figure(figsize=(6.4, 4.0), dpi=100)
        FigureCanvasAgg(fig)
        ax = fig.add_subplot()
        thresholds = set()
        for name in names:
            episodes, med, lo, hi = _band([episode_evals(r) for r in by_name[name]])
            label = f"{name} ({len(by_name[name])} seeds)"
            (line,) = ax.plot(episodes, med, marker="o", markersize=3, label=label)
            ax.fill_between(episodes, lo, hi, color=line.get_color(), alpha=0.2, linewidth=0)
            if specs[name].threshold is not None:
                thresholds.add(specs[name].threshold)
        for t in sorted(thresholds):
            ax.axhline(t, color="0.4", linestyle="--", linewidth=1, label=f"threshold {t:g}")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.set_xlabel("real episode")
        ax.set_ylabel("evaluation mean return")
        wrapped = "\n".join(textwrap.fill(line, 90) for line in title.splitlines())
        ax.set_title(wrapped, fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(path)
        written.append(path)

    for name in sorted(by_name):
        spec = specs[name]
        draw(
            [name],
            f"{name}: {spec.env} ({spec.agent}); median, min-max",
            out_dir / f"curve_{name}.png",
        )
    for comp in load_comparisons(experiments_dir):
        names = [n for n in comp.experiments if n in by_name]
        if names and comp.name != SUMMARY_KEY:
            draw(
                names,
                f"{comp.title}\nmedian and min-max over seeds",
                out_dir / f"fig_{comp.name}.png",
            )
    return written


def _band(
    evals: Sequence[Mapping[int, float]],
) -> tuple[list[int], list[float], list[float], list[float]]:
    episodes = sorted({e for ev in evals for e in ev})
    values = [[ev[e] for ev in evals if e in ev] for e in episodes]
    return (
        episodes,
        [statistics.median(v) for v in values],
        [min(v) for v in values],
        [max(v) for v in values],
    )
