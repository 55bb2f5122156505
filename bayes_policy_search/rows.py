"""Result rows of experiments (one JSON object per seed): their provenance (commit, package
versions, config hash, per-episode records), reading a rows file, and judging a row by its
spec's target with :func:`reach_stays`, the one definition of "reach" and "stays"."""

from __future__ import annotations

import hashlib
import json
import math
import os
import platform
import subprocess
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any

from bayes_policy_search.experiment import ExperimentSpec
from bayes_policy_search.overrides import is_int, is_number

__all__ = [
    "ROW_SCHEMA",
    "SeedSummary",
    "episode_evals",
    "git_state",
    "reach_stays",
    "read_rows",
    "seed_summary",
    "spec_of_row",
]

ROW_SCHEMA = 1
"""Version of the row layout written by ``agents.runner.run_seed`` (a row's ``schema``)."""

REPO_ROOT = Path(__file__).resolve().parents[1]
"""The checkout this module belongs to: where ``git`` is asked for the commit."""

# history keys copied into a row's per-episode records (where present), besides cmaes/*
_EPISODE_KEYS = (
    "episode",
    "return",
    "steps",
    "eval/mean_return",
    "eval/std_return",
    "rollout/imagined_return_H",
    "rollout/real_return_H",
)
_VERSION_DISTS = {
    "torch": "torch",
    "numpy": "numpy",
    "cma": "cma",
    "gymnasium": "gymnasium",
    "stable_baselines3": "stable-baselines3",
    "bayes_policy_search": "bayes-policy-search",
}


# ---------------------------------------------------------------------------------- one seed
def git_state(root: str | os.PathLike | None = None) -> tuple[str, bool]:
    """``(commit, dirty)`` of the checkout at ``root`` (default :data:`REPO_ROOT`).

    ``commit`` is ``git rev-parse HEAD`` ("unknown" outside a git checkout or without git);
    ``dirty`` is True when ``git status --porcelain`` lists any path outside ``results/``
    (untracked files included), and True when the state cannot be read.
    """
    root = Path(root) if root is not None else REPO_ROOT
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, check=True
        ).stdout.strip()
        status = subprocess.run(
            ["git", "--no-optional-locks", "status", "--porcelain", "--untracked-files=all"],
            cwd=root,
            capture_output=True,
            text=True,
            check=True,
        ).stdout
    except (OSError, subprocess.CalledProcessError):
        return "unknown", True
    paths = []
    for line in status.splitlines():
        entry = line[3:]
        paths += [p.strip().strip('"') for p in entry.split(" -> ")]
    dirty = any(p and not p.startswith("results/") for p in paths)
    return commit, dirty


def episode_records(history: Iterable[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """The row's per-episode records from an agent's ``history`` (``agents.runner.run_seed``):
    the returns and every ``cmaes/*`` and ``model/*`` scalar (the search's and the models'
    health: one-step errors, recalibration scales, terminal bonus)."""
    records = []
    for h in history:
        rec = {k: json_scalar(h[k]) for k in _EPISODE_KEYS if k in h}
        for k, v in h.items():
            if k.startswith(("cmaes/", "model/")) and is_number(v):
                rec[k] = json_scalar(v)
        records.append(rec)
    return records


def config_sha(agent: str, env: str, episodes: int, config: Mapping[str, Any]) -> str:
    """12 hex digits identifying what a run computes besides the code: agent, env, episodes
    and resolved config (sha256 of their canonical JSON)."""
    blob = json.dumps(
        {"agent": agent, "env": env, "episodes": episodes, "config": config},
        sort_keys=True,
        separators=(",", ":"),
    )
    return hashlib.sha256(blob.encode()).hexdigest()[:12]


def cpu() -> dict[str, Any]:
    """The CPU a row was computed on: ``model`` (/proc/cpuinfo's model name, family and model
    numbers, else ``platform.processor()``), ``count`` and the vector ``isa`` extensions
    present. Rows of the same commit and config agree bit for bit on the same CPU kind, not
    across kinds: vector widths change the round-off of the sums, and a policy search
    amplifies it (docs/findings.md)."""
    fields: dict[str, str] = {}
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, value = line.partition(":")
                key = key.strip()
                if key in ("model name", "cpu family", "model", "flags") and key not in fields:
                    fields[key] = value.strip()
    except OSError:
        pass
    model = fields.get("model name") or platform.processor() or platform.machine()
    if "cpu family" in fields:
        model += f" (family {fields['cpu family']}, model {fields.get('model', '?')})"
    flags = set(fields.get("flags", "").split())
    isa = sorted(f for f in flags if f in _ISA_FLAGS or f.startswith("avx512"))
    return {"model": model, "count": os.cpu_count(), "isa": isa}


_ISA_FLAGS = ("sse4_2", "avx", "avx2", "fma", "amx_tile", "asimd", "sve")


def versions() -> dict[str, str | None]:
    out: dict[str, str | None] = {"python": platform.python_version()}
    for key, dist in _VERSION_DISTS.items():
        try:
            out[key] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[key] = None
    return out


# ---------------------------------------------------------------------------- the criterion
def reach_stays(
    evals: Sequence[float | None] | Mapping[int, float | None],
    threshold: float,
    reach_by: int | None = None,
    stays_through: int | None = None,
) -> tuple[int | None, bool, bool]:
    """The learning target of an experiment, for one seed's evaluation curve.

    Episodes are numbered from 1: episode 1 is the first real episode (for BPS the random
    one, ``random_episodes = 1``), and the evaluation recorded after episode k scores the
    policy that ran episode k (for BPS optimised on the data of episodes 1..k-1; after episode
    1, the initial untrained policy). ``evals`` is either a sequence whose element i is the
    evaluation mean return after episode i + 1, or a mapping episode -> return; None (or a
    missing episode) means "not evaluated after that episode" and is skipped.

    - ``first``: the first evaluated episode whose return is at or above ``threshold``
      (``>=``, so exactly the threshold counts), at any episode; None if there is none.
    - ``reached``: ``first`` exists and ``first <= reach_by`` (None: no limit).
    - ``stays``: ``reached`` and every evaluation recorded at episodes ``first`` ..
      ``stays_through`` (None: the last one recorded) is also at or above ``threshold``.

    A NaN return is never at or above the threshold. Only recorded evaluations count: a run
    must have been evaluated through ``stays_through`` for ``stays`` to mean what it says
    (the experiment runner checks ``stays_through <= episodes``).

    Returns:
        ``(first, reached, stays)``.

    Raises:
        ValueError: a non-finite threshold, episodes < 1, or ``reach_by > stays_through``.
    """
    if not (is_number(threshold) and math.isfinite(threshold)):
        raise ValueError(f"threshold must be a finite number, received {threshold!r}")
    for name, value in (("reach_by", reach_by), ("stays_through", stays_through)):
        if value is not None and (not is_int(value) or value < 1):
            raise ValueError(f"{name} must be an integer >= 1 or None, received {value!r}")
    if reach_by is not None and stays_through is not None and reach_by > stays_through:
        raise ValueError(f"reach_by ({reach_by}) cannot exceed stays_through ({stays_through})")
    items = evals.items() if isinstance(evals, Mapping) else enumerate(evals, start=1)
    curve = []
    for episode, value in items:
        if not is_int(episode) or episode < 1:
            raise ValueError(f"episodes are numbered from 1, received episode {episode!r}")
        if value is not None:
            curve.append((episode, float(value)))
    curve.sort()
    first = next((ep for ep, v in curve if v >= threshold), None)
    reached = first is not None and (reach_by is None or first <= reach_by)
    if not reached:
        return first, False, False
    end = math.inf if stays_through is None else stays_through
    stays = all(v >= threshold for ep, v in curve if first <= ep <= end)
    return first, reached, stays


def episode_evals(row: Mapping[str, Any]) -> dict[int, float]:
    """Episode (1-based) -> evaluation mean return of one row, evaluated episodes only."""
    return {
        int(rec["episode"]): float(rec["eval/mean_return"])
        for rec in row["history"]
        if rec.get("eval/mean_return") is not None
    }


def spec_of_row(row: Mapping[str, Any], name: str) -> ExperimentSpec:
    """The spec stored in ``row``, named ``name``."""
    return ExperimentSpec.from_dict(
        {k: v for k, v in row["spec"].items() if k != "name"}, name=name
    )


@dataclass(frozen=True)
class SeedSummary:
    """One row judged by :func:`reach_stays` (None fields: no threshold set)."""

    seed: int
    first: int | None
    reached: bool | None
    stays: bool | None
    final: float | None
    """evaluation mean return at the last evaluated episode"""
    wall_s: float


def seed_summary(row: Mapping[str, Any], spec: ExperimentSpec | None = None) -> SeedSummary:
    """Judge ``row`` by the criteria of ``spec`` (default: the spec stored in the row)."""
    if spec is None:
        spec = spec_of_row(row, row["experiment"])
    evals = episode_evals(row)
    final = evals[max(evals)] if evals else None
    threshold, reach_by, stays_through = spec.criteria
    first: int | None = None
    reached = stays = None
    if threshold is not None:
        first, reached, stays = reach_stays(evals, threshold, reach_by, stays_through)
    return SeedSummary(int(row["seed"]), first, reached, stays, final, float(row["wall_s"]))


# -------------------------------------------------------------------------------- row storage
def read_rows(path: str | os.PathLike) -> list[dict[str, Any]]:
    """The rows of one ``.jsonl`` file ([] if it does not exist); blank lines are skipped.

    Raises:
        ValueError: a line that is not a JSON object (one line naming file and line number).
    """
    path = Path(path)
    if not path.exists():
        return []
    rows = []
    for i, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError as e:
            raise ValueError(f"{path}:{i}: not a JSON line ({e.msg}); fix or remove it") from None
        if not isinstance(row, dict):
            raise ValueError(f"{path}:{i}: not a JSON object; fix or remove it")
        rows.append(row)
    return rows


# ------------------------------------------------------------------------------------ helpers
def json_scalar(v: Any) -> Any:
    if isinstance(v, bool) or v is None or isinstance(v, str):
        return v
    if is_number(v):
        f = float(v)
        if not math.isfinite(f):
            return None
        return int(v) if is_int(v) or type(v).__name__.startswith("int") else f
    return v


def canonical(d: Mapping[str, Any]) -> dict[str, Any]:
    """``d`` as JSON would give it back (tuples as lists, keys as strings)."""
    return json.loads(json.dumps(d, sort_keys=True))


def one_line(e: BaseException) -> str:
    text = str(e).strip() or type(e).__name__
    return text.splitlines()[0] if text else type(e).__name__
