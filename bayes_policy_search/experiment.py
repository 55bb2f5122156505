"""Named experiments: a spec file, one training run per seed, result rows that can be rerun.

An experiment is a small TOML file ``experiments/NAME.toml`` (the file's stem is its name)::

    description = "Thesis defaults on Pendulum."
    agent = "bps"                 # "bps", "ddpg", "pilco", "deep_pilco" or "regression"
    env = "Pendulum-v1"           # gymnasium id
    seeds = [0, 1, 2]
    episodes = 10                 # real episodes per seed, the random ones included
    threshold = -200.0            # optional: target evaluation mean return
    reach_by = 3                  # optional: the target must be reached by this episode
    stays_through = 10            # optional: ... and held through this one

    [overrides]                   # optional: changes to the env's default config
    restarts = 0
    [overrides.cmaes]             # nested config dataclasses are nested tables
    generations = 30

The resolved config is the env's default (``thesis_config(env)`` for "bps", the
rl-baselines3-zoo ``ZOO_CONFIGS[env]`` for "ddpg") with the overrides merged in key by key;
an optional field is set to None by the string ``"none"`` (TOML has no null).

Agent "regression" is no agent: the thesis's model checks (4.1.2, Figs 4.3-4.8 and 4.10-4.11,
:func:`bayes_policy_search.diagnostics.regression_study`). ``episodes`` is the number of random
training episodes, ``[overrides]`` go to the env's ``BPSConfig`` (``features``,
``reward_features``, ``max_episode_steps``, ...), two keys of its own say what to imagine and
keep: ``trajectories = 50`` (imagined trajectories) and ``state_dims = [26]`` (the state dims
whose arrays the row keeps and the figures draw; default all); ``threshold``, ``reach_by`` and
``stays_through`` do not apply.

:func:`agents.runner.run_seed` trains one agent and returns its result row;
:func:`agents.runner.run_experiment` runs the
missing seeds of a spec (a local process pool or Ray) and appends their rows to
``RESULTS/NAME.jsonl``, one JSON object per line (schema in ``run_seed``). A row is reused
only for the same commit and the same resolved config; rows of another commit or config make
``run_experiment`` refuse, or with ``rerun=True`` are moved aside into
``RESULTS/NAME.COMMIT.jsonl`` (COMMIT the first 12 hex digits of theirs) and never deleted.

:func:`reach_stays` is the one definition of the learning target ("reach" and "stays").

The library never changes the caller's global state: thread counts are set only inside the
worker processes the runner starts, never by ``run_seed``. This module holds the parts that
need no agent (spec files, rows, the reach/stays rule; the typed overrides are
:mod:`bayes_policy_search.overrides`) and never imports ``agents``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import platform
import re
import subprocess
import types
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any

from bayes_policy_search.overrides import _TYPE_NAMES, _is_int, _is_number

__all__ = [
    "ROW_SCHEMA",
    "ExperimentMismatchError",
    "ExperimentSpec",
    "SeedSummary",
    "episode_evals",
    "git_state",
    "list_specs",
    "load_spec",
    "reach_stays",
    "read_rows",
    "seed_summary",
    "spec_of_row",
]

ROW_SCHEMA = 1
"""Version of the row layout written by ``agents.runner.run_seed`` (a row's ``schema``)."""

AGENTS = ("bps", "ddpg", "pilco", "deep_pilco", "regression")

REPO_ROOT = Path(__file__).resolve().parents[1]
"""The checkout this module belongs to: where ``git`` is asked for the commit."""

_NAME_RE = re.compile(r"^[A-Za-z0-9_-]+$")
_SPEC_KEYS = (
    "name",
    "description",
    "agent",
    "env",
    "seeds",
    "episodes",
    "threshold",
    "reach_by",
    "stays_through",
    "overrides",
    # agent "regression" only
    "trajectories",
    "state_dims",
)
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


class ExperimentMismatchError(ValueError):
    """Stored rows of an experiment come from another commit or another resolved config."""


# ---------------------------------------------------------------------------------- the spec
@dataclass(frozen=True)
class ExperimentSpec:
    """One named experiment, as read from ``experiments/NAME.toml``."""

    name: str
    """the file's stem; letters, digits, ``_`` and ``-`` only (rows go to ``NAME.jsonl``)"""
    agent: str
    """"bps" (:class:`agents.bps.BayesPolicySearchAgent`), "ddpg" (:class:`agents.ddpg.
    DDPGAgent`), "pilco" and "deep_pilco" (:mod:`agents.pilco`, :mod:`agents.deep_pilco`) or
    "regression" (the model checks of :mod:`bayes_policy_search.diagnostics`)"""
    env: str
    """gymnasium id"""
    seeds: tuple[int, ...]
    """agent seeds, one training run each"""
    episodes: int
    """real episodes per run (for "bps" and the PILCO agents the random ones included; for
    "regression" the random training episodes)"""
    description: str = ""
    threshold: float | None = None
    """target evaluation mean return (None: no target)"""
    reach_by: int | None = None
    """the target must be reached at or before this episode (None: ``episodes``)"""
    stays_through: int | None = None
    """and held through this episode (None: ``episodes``)"""
    overrides: dict[str, Any] = field(default_factory=dict)
    """changes to the env's default config; nested dicts for nested config dataclasses"""
    trajectories: int | None = None
    """agent "regression" only: imagined trajectories under the held-out actions (None: 50)"""
    state_dims: tuple[int, ...] | None = None
    """agent "regression" only: state dims whose arrays the row keeps (None: all)"""

    def __post_init__(self) -> None:
        where = f"experiment {self.name!r}"
        if not _NAME_RE.match(self.name):
            raise ValueError(
                f"{where}: the name may hold only letters, digits, '_' and '-'; rename the file"
            )
        if self.agent not in AGENTS:
            raise ValueError(f"{where}: agent must be one of {AGENTS}, received {self.agent!r}")
        if not isinstance(self.env, str) or not self.env:
            raise ValueError(f"{where}: env must be a gymnasium id string, received {self.env!r}")
        if not self.seeds or not all(_is_int(s) and s >= 0 for s in self.seeds):
            raise ValueError(
                f"{where}: seeds must be a non-empty list of integers >= 0, "
                f"received {list(self.seeds)!r}"
            )
        if len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"{where}: seeds {list(self.seeds)} repeat a seed; list each once")
        if not _is_int(self.episodes) or self.episodes < 1:
            raise ValueError(
                f"{where}: episodes must be an integer >= 1, received {self.episodes!r}"
            )
        if self.agent == "regression":
            for key in ("threshold", "reach_by", "stays_through"):
                if getattr(self, key) is not None:
                    raise ValueError(f"{where}: {key} does not apply to agent 'regression'")
            if self.trajectories is not None and not (
                _is_int(self.trajectories) and self.trajectories >= 2
            ):
                raise ValueError(
                    f"{where}: trajectories must be an integer >= 2, received {self.trajectories!r}"
                )
            dims = self.state_dims
            if dims is not None and not (dims and all(_is_int(i) and i >= 0 for i in dims)):
                raise ValueError(
                    f"{where}: state_dims must be a non-empty list of integers >= 0, "
                    f"received {list(dims)!r}"
                )
        else:
            for key in ("trajectories", "state_dims"):
                if getattr(self, key) is not None:
                    raise ValueError(f"{where}: {key} applies only to agent 'regression'")
        if self.threshold is not None and not (
            _is_number(self.threshold) and math.isfinite(self.threshold)
        ):
            raise ValueError(
                f"{where}: threshold must be a finite number, received {self.threshold!r}"
            )
        for key in ("reach_by", "stays_through"):
            value = getattr(self, key)
            if value is None:
                continue
            if self.threshold is None:
                raise ValueError(f"{where}: {key} needs a threshold; add threshold = ...")
            if not _is_int(value) or not 1 <= value <= self.episodes:
                raise ValueError(
                    f"{where}: {key} must be an integer in [1, episodes={self.episodes}], "
                    f"received {value!r}"
                )
        if self.reach_by is not None and self.stays_through is not None:
            if self.reach_by > self.stays_through:
                raise ValueError(
                    f"{where}: reach_by ({self.reach_by}) cannot exceed stays_through "
                    f"({self.stays_through})"
                )
        if not isinstance(self.overrides, dict):
            raise ValueError(f"{where}: [overrides] must be a table, received {self.overrides!r}")
        for key in ("episodes", "env_id", "env"):
            if key in self.overrides:
                raise ValueError(
                    f"{where}: set {key.replace('_id', '')} at the top level of the file, not "
                    f"in [overrides]"
                )

    @property
    def criteria(self) -> tuple[float | None, int, int]:
        """``(threshold, reach_by, stays_through)`` with the None defaults filled in."""
        return (
            self.threshold,
            self.reach_by if self.reach_by is not None else self.episodes,
            self.stays_through if self.stays_through is not None else self.episodes,
        )

    def to_dict(self) -> dict[str, Any]:
        """The spec as plain JSON types (seeds as a list)."""
        d = dataclasses.asdict(self)
        d["seeds"] = list(self.seeds)
        for key in ("trajectories", "state_dims"):  # agent "regression" only
            if d[key] is None:
                del d[key]
        if self.state_dims is not None:
            d["state_dims"] = list(self.state_dims)
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], *, name: str, source: str = "") -> ExperimentSpec:
        """Build a spec from the parsed TOML table ``d``; ``name`` is the file's stem.

        Raises:
            ValueError: one line naming ``source`` and the offending key.
        """
        where = source or f"experiment {name!r}"
        unknown = [k for k in d if k not in _SPEC_KEYS]
        if unknown:
            raise ValueError(
                f"{where}: unknown key {unknown[0]!r}; known keys: {', '.join(_SPEC_KEYS)}"
            )
        for key in ("agent", "env", "seeds", "episodes"):
            if key not in d:
                raise ValueError(f"{where}: missing key {key!r}")
        if "name" in d and d["name"] != name:
            raise ValueError(
                f"{where}: name = {d['name']!r} differs from the file name {name!r}; drop the "
                f"key or rename the file"
            )
        types_ = {
            "description": (str,),
            "agent": (str,),
            "env": (str,),
            "seeds": (list,),
            "episodes": (int,),
            "threshold": (int, float),
            "reach_by": (int,),
            "stays_through": (int,),
            "overrides": (dict,),
            "trajectories": (int,),
            "state_dims": (list,),
        }
        for key, allowed in types_.items():
            value = d.get(key)
            if value is not None and (not isinstance(value, allowed) or isinstance(value, bool)):
                names = "a number" if float in allowed else _TYPE_NAMES[allowed[0]]
                raise ValueError(f"{where}: {key} must be {names}, received {value!r}")
        try:
            return cls(
                name=name,
                description=str(d.get("description", "")).strip(),
                agent=d["agent"],
                env=d["env"],
                seeds=tuple(d["seeds"]),
                episodes=d["episodes"],
                threshold=None if d.get("threshold") is None else float(d["threshold"]),
                reach_by=d.get("reach_by"),
                stays_through=d.get("stays_through"),
                overrides=dict(d.get("overrides") or {}),
                trajectories=d.get("trajectories"),
                state_dims=None if d.get("state_dims") is None else tuple(d["state_dims"]),
            )
        except ValueError as e:
            raise ValueError(f"{where}: {str(e).split(': ', 1)[-1]}") from None


def load_spec(path: str | os.PathLike) -> ExperimentSpec:
    """Read one experiment file (TOML); its name is the file's stem.

    Raises:
        FileNotFoundError: no such file.
        ValueError: not valid TOML, or an unknown key, a missing key or a bad value (one line).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(
            f"no experiment file {path}; `scripts/experiment.py list` shows the experiments"
        )
    toml = _tomllib()
    try:
        data = toml.loads(path.read_text())
    except toml.TOMLDecodeError as e:
        raise ValueError(f"{path}: not valid TOML ({e})") from None
    return ExperimentSpec.from_dict(data, name=path.stem, source=str(path))


def _tomllib() -> types.ModuleType:
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10: the same parser as the tomli package
        try:
            import tomli as tomllib
        except ModuleNotFoundError:
            raise ImportError(
                "reading experiment files on Python 3.10 needs tomli: pip install tomli "
                "(Python >= 3.11 has tomllib)"
            ) from None
    return tomllib


def list_specs(experiments_dir: str | os.PathLike) -> list[ExperimentSpec]:
    """All ``*.toml`` experiments in ``experiments_dir``, sorted by name."""
    return [load_spec(p) for p in sorted(Path(experiments_dir).glob("*.toml"))]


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
        rec = {k: _json_scalar(h[k]) for k in _EPISODE_KEYS if k in h}
        for k, v in h.items():
            if k.startswith(("cmaes/", "model/")) and _is_number(v):
                rec[k] = _json_scalar(v)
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


def _versions() -> dict[str, str | None]:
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
    if not (_is_number(threshold) and math.isfinite(threshold)):
        raise ValueError(f"threshold must be a finite number, received {threshold!r}")
    for name, value in (("reach_by", reach_by), ("stays_through", stays_through)):
        if value is not None and (not _is_int(value) or value < 1):
            raise ValueError(f"{name} must be an integer >= 1 or None, received {value!r}")
    if reach_by is not None and stays_through is not None and reach_by > stays_through:
        raise ValueError(f"reach_by ({reach_by}) cannot exceed stays_through ({stays_through})")
    items = evals.items() if isinstance(evals, Mapping) else enumerate(evals, start=1)
    curve = []
    for episode, value in items:
        if not _is_int(episode) or episode < 1:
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
def _json_scalar(v: Any) -> Any:
    if isinstance(v, bool) or v is None or isinstance(v, str):
        return v
    if _is_number(v):
        f = float(v)
        if not math.isfinite(f):
            return None
        return int(v) if _is_int(v) or type(v).__name__.startswith("int") else f
    return v


def _canonical(d: Mapping[str, Any]) -> dict[str, Any]:
    """``d`` as JSON would give it back (tuples as lists, keys as strings)."""
    return json.loads(json.dumps(d, sort_keys=True))


def _one_line(e: BaseException) -> str:
    text = str(e).strip() or type(e).__name__
    return text.splitlines()[0] if text else type(e).__name__
