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

:mod:`bayes_policy_search.rows` holds what a row is: its provenance, reading a rows file, and
:func:`~bayes_policy_search.rows.reach_stays`, the one definition of the learning target
("reach" and "stays").

The library never changes the caller's global state: thread counts are set only inside the
worker processes the runner starts, never by ``run_seed``. This module (the spec files),
:mod:`bayes_policy_search.rows` (rows, the reach/stays rule) and
:mod:`bayes_policy_search.overrides` (the typed overrides) need no agent and never import
``agents``.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
import types
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bayes_policy_search.overrides import TYPE_NAMES, is_int, is_number

__all__ = ["ExperimentMismatchError", "ExperimentSpec", "list_specs", "load_spec", "tomllib_module"]

AGENTS = ("bps", "ddpg", "pilco", "deep_pilco", "regression")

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
        if not self.seeds or not all(is_int(s) and s >= 0 for s in self.seeds):
            raise ValueError(
                f"{where}: seeds must be a non-empty list of integers >= 0, "
                f"received {list(self.seeds)!r}"
            )
        if len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"{where}: seeds {list(self.seeds)} repeat a seed; list each once")
        if not is_int(self.episodes) or self.episodes < 1:
            raise ValueError(
                f"{where}: episodes must be an integer >= 1, received {self.episodes!r}"
            )
        if self.agent == "regression":
            for key in ("threshold", "reach_by", "stays_through"):
                if getattr(self, key) is not None:
                    raise ValueError(f"{where}: {key} does not apply to agent 'regression'")
            if self.trajectories is not None and not (
                is_int(self.trajectories) and self.trajectories >= 2
            ):
                raise ValueError(
                    f"{where}: trajectories must be an integer >= 2, received {self.trajectories!r}"
                )
            dims = self.state_dims
            if dims is not None and not (dims and all(is_int(i) and i >= 0 for i in dims)):
                raise ValueError(
                    f"{where}: state_dims must be a non-empty list of integers >= 0, "
                    f"received {list(dims)!r}"
                )
        else:
            for key in ("trajectories", "state_dims"):
                if getattr(self, key) is not None:
                    raise ValueError(f"{where}: {key} applies only to agent 'regression'")
        if self.threshold is not None and not (
            is_number(self.threshold) and math.isfinite(self.threshold)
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
            if not is_int(value) or not 1 <= value <= self.episodes:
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
                names = "a number" if float in allowed else TYPE_NAMES[allowed[0]]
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
    toml = tomllib_module()
    try:
        data = toml.loads(path.read_text())
    except toml.TOMLDecodeError as e:
        raise ValueError(f"{path}: not valid TOML ({e})") from None
    return ExperimentSpec.from_dict(data, name=path.stem, source=str(path))


def tomllib_module() -> types.ModuleType:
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
