"""Run named experiments (experiments/NAME.toml) and keep their rows in results/NAME.jsonl.

    python scripts/experiment.py list
    python scripts/experiment.py run pendulum_defaults --workers 2
    python scripts/experiment.py run pendulum_defaults --seeds 0 1 --backend ray
    python scripts/experiment.py status pendulum_defaults

Each seed trains in its own process with one torch thread. Seeds that already have a row of
this commit and this resolved config are skipped, so an interrupted run resumes. Rows of
another commit or config make `run` refuse; `--rerun` moves them to
results/NAME.COMMIT.jsonl (nothing is deleted) and runs those seeds again. Logic lives in
bayes_policy_search.experiment; tables and figures: scripts/report.py.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from agents.runner import experiment_status, run_experiment  # noqa: E402
from bayes_policy_search.experiment import ExperimentSpec, list_specs, load_spec  # noqa: E402
from bayes_policy_search.rows import read_rows, seed_summary  # noqa: E402


def _table(head: list[str], rows: list[list[str]]) -> str:
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(head)]
    lines = ["  ".join(h.rjust(w) for h, w in zip(head, widths))]
    lines += ["  ".join(c.rjust(w) for c, w in zip(r, widths)) for r in rows]
    return "\n".join(lines)


def _yes(v: bool | None) -> str:
    return "-" if v is None else ("yes" if v else "no")


def _summary(spec: ExperimentSpec, rows: list[dict]) -> str:
    threshold, reach_by, stays_through = spec.criteria
    out = []
    for row in rows:
        s = seed_summary(row, spec)
        out.append(
            [
                str(s.seed),
                "-" if s.first is None else str(s.first),
                _yes(s.reached),
                _yes(s.stays),
                "-" if s.final is None else f"{s.final:.1f}",
                f"{s.wall_s:.0f}",
                str(row["commit"])[:7] + ("*" if row.get("dirty") else ""),
            ]
        )
    target = "no threshold" if threshold is None else f">= {threshold:g}"
    head = [
        "seed",
        f"first {target}",
        f"reach (by {reach_by})",
        f"stays (to {stays_through})",
        "final eval",
        "wall s",
        "commit",
    ]
    text = _table(head, out)
    if threshold is not None:
        n = len(rows)
        reached = sum(bool(seed_summary(r, spec).reached) for r in rows)
        stays = sum(bool(seed_summary(r, spec).stays) for r in rows)
        text += f"\nreach {reached} / {n}, stays {stays} / {n}"
    if any(r.get("dirty") for r in rows):
        text += "\n* rows from a dirty working tree (uncommitted changes outside results/)"
    return text


def cmd_run(args: argparse.Namespace) -> int:
    spec = load_spec(args.experiments / f"{args.name}.toml")
    print(f"{spec.name}: {spec.agent} on {spec.env}, {spec.episodes} episodes", flush=True)

    def on_row(row: dict, reused: bool) -> None:
        s = seed_summary(row, spec)
        what = "kept (done)" if reused else f"finished in {s.wall_s:.0f} s"
        final = "-" if s.final is None else f"{s.final:.1f}"
        print(f"  seed {s.seed}: {what}, final eval {final}", flush=True)

    rows = run_experiment(
        spec,
        args.results,
        seeds=args.seeds,
        workers=args.workers,
        backend=args.backend,
        rerun=args.rerun,
        on_row=on_row,
    )
    print(_summary(spec, rows))
    return 0


def cmd_list(args: argparse.Namespace) -> int:
    out = []
    for spec in list_specs(args.experiments):
        n = len(read_rows(args.results / f"{spec.name}.jsonl"))
        desc = spec.description if len(spec.description) <= 60 else spec.description[:57] + "..."
        out.append([spec.name, spec.agent, spec.env, str(len(spec.seeds)), str(spec.episodes)])
        out[-1] += [str(n), desc]
    head = ["name", "agent", "env", "seeds", "episodes", "rows", "description"]
    widths = [max(len(h), *(len(r[i]) for r in out)) for i, h in enumerate(head)] if out else []
    print("  ".join(h.ljust(w) for h, w in zip(head, widths)))
    for r in out:
        print("  ".join(c.ljust(w) for c, w in zip(r, widths)))
    return 0


def cmd_status(args: argparse.Namespace) -> int:
    spec = load_spec(args.experiments / f"{args.name}.toml")
    states = experiment_status(spec, args.results, seeds=args.seeds)
    out = [
        [
            str(s["seed"]),
            s["state"],
            "-" if s["commit"] is None else str(s["commit"])[:12],
            _yes(s["dirty"]),
            s["config_sha"] or "-",
            "-" if s["wall_s"] is None else f"{s['wall_s']:.0f}",
        ]
        for s in states
    ]
    print(_table(["seed", "state", "commit", "dirty", "config", "wall s"], out))
    done = sum(s["state"] == "done" for s in states)
    print(f"{done} / {len(states)} seeds done at this commit and config")
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__.splitlines()[0], formatter_class=argparse.RawTextHelpFormatter
    )
    p.add_argument("--experiments", type=Path, default=ROOT / "experiments", help="spec dir")
    p.add_argument("--results", type=Path, default=ROOT / "results", help="row dir")
    sub = p.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run the missing seeds of an experiment")
    run.add_argument("name", help="experiments/NAME.toml")
    run.add_argument("--seeds", type=int, nargs="+", help="instead of the spec's seeds")
    run.add_argument(
        "--workers",
        type=int,
        default=None,
        help=f"parallel seeds, one process and torch thread each (default min(2, "
        f"{os.cpu_count()} CPUs))",
    )
    run.add_argument("--backend", choices=("local", "ray"), default="local")
    run.add_argument(
        "--rerun",
        action="store_true",
        help="move rows of another commit/config to results/NAME.COMMIT.jsonl and rerun",
    )
    sub.add_parser("list", help="the experiments and their stored rows")
    status = sub.add_parser("status", help="which seeds are done at which commit")
    status.add_argument("name")
    status.add_argument("--seeds", type=int, nargs="+")
    args = p.parse_args(argv)
    commands = {"run": cmd_run, "list": cmd_list, "status": cmd_status}
    try:
        return commands[args.command](args)
    except (ValueError, FileNotFoundError, ImportError, RuntimeError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
