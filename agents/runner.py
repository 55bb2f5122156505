"""The experiment runner: trains the agents of a named experiment, one seed per process
(a local pool or Ray), and stores their result rows (schema and the pure parts, spec files,
rows, the reach/stays rule, in :mod:`bayes_policy_search.experiment`).

It lives beside the agents because it builds them; the library below never imports agents.
Thread counts are set only inside the worker processes it starts.
"""

from __future__ import annotations

import dataclasses
import fcntl
import json
import multiprocessing
import os
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

from bayes_policy_search.experiment import ExperimentMismatchError, ExperimentSpec, list_specs
from bayes_policy_search.overrides import is_int, merge_overrides
from bayes_policy_search.rows import (
    ROW_SCHEMA,
    canonical,
    config_sha,
    cpu,
    episode_records,
    git_state,
    one_line,
    read_rows,
    versions,
)

__all__ = [
    "current_configs",
    "experiment_status",
    "resolve_config",
    "run_experiment",
    "run_seed",
    "setting_defaults",
]


def resolve_config(spec: ExperimentSpec) -> tuple[Any, dict[str, Any]]:
    """The agent config of ``spec`` and its fully resolved dict (plain JSON types).

    "bps": ``thesis_config(spec.env)`` with the overrides merged into its ``to_dict()`` and
    ``episodes = spec.episodes``, built by ``BPSConfig.from_dict``. "ddpg": the zoo settings
    for the env (``DDPGConfig()`` for other ids) with the overrides. "pilco", "deep_pilco": the
    task's default (``pilco_config``/``deep_pilco_config``) with the overrides and ``episodes =
    spec.episodes``. "regression": the BPSConfig
    as for "bps", its resolved dict with the study's settings under ``study`` (so that they
    enter the config sha): ``trajectories`` and ``state_dims`` of the spec.

    Raises:
        ValueError: one line naming an unknown override key or a value of the wrong type.
    """
    where = f"experiment {spec.name!r}"
    if spec.agent in ("bps", "regression"):
        try:
            from bayes_policy_search import thesis_config
        except ImportError:
            from bayes_policy_search.config import thesis_config
        from bayes_policy_search.tasks import resolve_episode_horizon

        # without the incumbent check, the task's own settings of it go too (Task.config)
        off = {"keep_incumbent": False} if spec.overrides.get("keep_incumbent") is False else {}
        base = thesis_config(spec.env, **off)
        cls: Any = type(base)  # BPSConfig
        merged = merge_overrides(base.to_dict(), spec.overrides, cls, where)
        merged["episodes"] = spec.episodes
        try:
            config = cls.from_dict(merged)
            # "episode" made the number the agent will run, so that the row records it
            config = resolve_episode_horizon(config, _time_limit(spec.env))
        except (TypeError, ValueError) as e:
            raise ValueError(f"{where}: {one_line(e)}") from None
        resolved = config.to_dict()
        if spec.agent == "regression":
            resolved["study"] = _study_settings(spec)
    else:
        if spec.agent == "ddpg":
            from agents.ddpg import ZOO_CONFIGS, DDPGConfig

            cls, base = DDPGConfig, ZOO_CONFIGS.get(spec.env, DDPGConfig())
        elif spec.agent == "pilco":
            from agents.pilco import PILCOConfig, pilco_config

            cls, base = PILCOConfig, pilco_config(spec.env)
        else:  # "deep_pilco"
            from agents.deep_pilco import DeepPILCOConfig, deep_pilco_config

            cls, base = DeepPILCOConfig, deep_pilco_config(spec.env)
        merged = merge_overrides(dataclasses.asdict(base), spec.overrides, cls, where)
        if spec.agent != "ddpg":  # the PILCO agents' config holds the episode count
            merged["episodes"] = spec.episodes
        try:
            config = cls(**merged)
        except (TypeError, ValueError) as e:
            raise ValueError(f"{where}: {one_line(e)}") from None
        resolved = dataclasses.asdict(config)
    return config, canonical(resolved)


def _time_limit(env_id: str) -> int | None:
    """The registered time limit of ``env_id`` in env steps (None: none)."""
    import gymnasium

    from bayes_policy_search.envs.registry import resolve_id

    return gymnasium.spec(resolve_id(env_id)).max_episode_steps


# ------------------------------------------------------------- agent "regression" (model checks)
REGRESSION_TRAJECTORIES = 50
"""Imagined trajectories of a "regression" experiment whose spec does not set them (thesis)."""


def _study_settings(spec: ExperimentSpec) -> dict[str, Any]:
    trajectories = spec.trajectories or REGRESSION_TRAJECTORIES
    dims = None if spec.state_dims is None else list(spec.state_dims)
    return {"trajectories": trajectories, "state_dims": dims}


def _run_regression(spec: ExperimentSpec, seed: int, config: Any) -> dict[str, Any]:
    """:func:`~bayes_policy_search.diagnostics.regression_study` of ``spec`` with ``seed``:
    ``spec.episodes`` random training episodes, the held-out episode's seed derived from
    ``seed``."""
    from bayes_policy_search.diagnostics import regression_study

    study = _study_settings(spec)
    bps = {k: v for k, v in config.to_dict().items() if k != "env_id"}
    return regression_study(
        spec.env,
        seed=seed,
        train_episodes=spec.episodes,
        trajectories=study["trajectories"],
        state_dims=study["state_dims"],
        config_overrides=bps,
    )


# ---------------------------------------------------------------------------------- one seed
def run_seed(spec: ExperimentSpec, seed: int) -> dict[str, Any]:
    """Train one agent of ``spec`` with ``seed`` and return its result row.

    Runs with whatever torch thread count the calling process has (the workers of
    :func:`run_experiment` set one). The row (:data:`ROW_SCHEMA` 1), plain JSON types:

    - ``schema`` (int), ``experiment`` (name), ``agent``, ``env``, ``seed``, ``episodes``
    - ``commit`` (``git rev-parse HEAD``), ``dirty`` (bool, see :func:`git_state`)
    - ``config``: the fully resolved agent config (:func:`resolve_config`);
      ``config_sha``: the first 12 hex digits of the sha256 of agent, env, episodes and config
    - ``spec``: the experiment spec as run (:meth:`ExperimentSpec.to_dict`)
    - ``versions``: python, torch, numpy, cma, gymnasium, stable_baselines3,
      bayes_policy_search (None where not installed); ``torch_threads`` (int); ``cpu``: model,
      count and vector extensions (:func:`~bayes_policy_search.rows.cpu`; rows from before
      it lack it)
    - ``started`` (UTC, ISO 8601), ``wall_s``: seconds to build and train the agent
    - ``history``: one record per real episode, in order, with the keys of ``agent.history``
      among ``episode`` (1-based), ``return``, ``steps``, ``eval/mean_return``,
      ``eval/std_return``, ``rollout/imagined_return_H``, ``rollout/real_return_H`` and every
      numeric ``cmaes/*``, where present (DDPG: ``eval/*`` only at evaluation points);
      non-finite numbers are stored as null
    - agent "regression" only: ``regression``, the dict of
      :func:`~bayes_policy_search.diagnostics.regression_study` (its metrics and the arrays of
      the figures); ``history`` is then []
    """
    import torch

    config, resolved = resolve_config(spec)
    commit, dirty = git_state()
    started = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    t0 = time.perf_counter()
    study: dict[str, Any] | None = None
    if spec.agent == "regression":
        study = _run_regression(spec, seed, config)
        agent: Any = None
    elif spec.agent == "bps":
        from agents.bps import BayesPolicySearchAgent

        agent = BayesPolicySearchAgent(spec.env, config, seed=seed)
        agent.learn()
    elif spec.agent == "ddpg":
        from agents.ddpg import DDPGAgent

        agent = DDPGAgent(spec.env, config, seed=seed)
        agent.learn(episodes=spec.episodes)
    else:
        from agents.deep_pilco import DeepPILCOAgent
        from agents.pilco import PILCOAgent

        kind = PILCOAgent if spec.agent == "pilco" else DeepPILCOAgent
        agent = kind(spec.env, config, seed=seed)
        agent.learn()
    wall = time.perf_counter() - t0
    row = {
        "schema": ROW_SCHEMA,
        "experiment": spec.name,
        "agent": spec.agent,
        "env": spec.env,
        "seed": int(seed),
        "episodes": spec.episodes,
        "commit": commit,
        "dirty": dirty,
        "config": resolved,
        "config_sha": config_sha(spec.agent, spec.env, spec.episodes, resolved),
        "spec": spec.to_dict(),
        "versions": versions(),
        "cpu": cpu(),
        "torch_threads": torch.get_num_threads(),
        "started": started,
        "wall_s": wall,
        "history": [] if agent is None else episode_records(agent.history),
    }
    if study is not None:
        row["regression"] = study
    return row


def current_configs(experiments_dir: str | os.PathLike) -> dict[str, dict[str, Any]]:
    """The resolved config (:func:`resolve_config`) of every spec in ``experiments_dir`` on
    today's code, by experiment name: what the report compares old rows against."""
    if not Path(experiments_dir).is_dir():
        return {}
    return {s.name: resolve_config(s)[1] for s in list_specs(experiments_dir)}


def setting_defaults(experiments_dir: str | os.PathLike) -> dict[str, dict[str, Any]]:
    """The defaults of each spec's agent config class (not its task's settings), by
    experiment name: the value a setting a row does not record had when that row was run
    (``report.changed_settings``)."""
    if not Path(experiments_dir).is_dir():
        return {}
    by_agent: dict[str, dict[str, Any]] = {}
    out = {}
    for spec in list_specs(experiments_dir):
        if spec.agent not in by_agent:
            by_agent[spec.agent] = canonical(_default_config(spec.agent))
        out[spec.name] = by_agent[spec.agent]
    return out


def _default_config(agent: str) -> dict[str, Any]:
    """The agent's config class with every field at its default, as a dict."""
    if agent in ("bps", "regression"):
        from bayes_policy_search.config import BPSConfig

        return BPSConfig().to_dict()
    if agent == "ddpg":
        from agents.ddpg import DDPGConfig

        return dataclasses.asdict(DDPGConfig())
    if agent == "pilco":
        from agents.pilco import PILCOConfig

        return dataclasses.asdict(PILCOConfig())
    from agents.deep_pilco import DeepPILCOConfig

    return dataclasses.asdict(DeepPILCOConfig())


def _matches(row: Mapping[str, Any], commit: str, sha: str) -> bool:
    return row.get("commit") == commit and row.get("config_sha") == sha


def experiment_status(
    spec: ExperimentSpec, results_dir: str | os.PathLike, seeds: Sequence[int] | None = None
) -> list[dict[str, Any]]:
    """Per seed of ``spec`` (or ``seeds``) plus any extra seeds stored: ``seed``, ``state``
    ("done": a row of the current commit and config; "stale": only rows of another commit or
    config; "missing"), ``commit``, ``dirty``, ``config_sha``, ``wall_s`` of its row (None
    where missing), and ``current`` (whether that row would be reused by a run now)."""
    _, resolved = resolve_config(spec)
    commit, _ = git_state()
    sha = config_sha(spec.agent, spec.env, spec.episodes, resolved)
    rows = read_rows(Path(results_dir) / f"{spec.name}.jsonl")
    by_seed: dict[int, list[dict[str, Any]]] = {}
    for row in rows:
        by_seed.setdefault(int(row["seed"]), []).append(row)
    wanted = list(seeds if seeds is not None else spec.seeds)
    out = []
    for seed in wanted + sorted(set(by_seed) - set(wanted)):
        found = by_seed.get(seed, [])
        current = [r for r in found if _matches(r, commit, sha)]
        row = (current or found or [None])[0]
        out.append(
            {
                "seed": seed,
                "state": "done" if current else ("stale" if found else "missing"),
                "commit": None if row is None else row.get("commit"),
                "dirty": None if row is None else row.get("dirty"),
                "config_sha": None if row is None else row.get("config_sha"),
                "wall_s": None if row is None else row.get("wall_s"),
                "current": bool(current),
            }
        )
    return out


def run_experiment(
    spec: ExperimentSpec,
    results_dir: str | os.PathLike,
    *,
    seeds: Sequence[int] | None = None,
    workers: int | None = None,
    backend: str = "local",
    rerun: bool = False,
    on_row: Callable[[dict[str, Any], bool], None] | None = None,
) -> list[dict[str, Any]]:
    """Run the seeds of ``spec`` that have no current row; append each new row, as it
    finishes, to ``results_dir/NAME.jsonl``.

    Args:
        seeds: seeds to run (default ``spec.seeds``).
        workers: parallel runs; each in its own process with one torch thread (default
            ``min(2, cpu count)``; at most the cpu count, local backend; Ray: the CPUs given
            to ``ray.init`` when this call starts Ray).
        backend: "local" (a spawn-context ``ProcessPoolExecutor``) or "ray" (Ray remote tasks;
            uses a running Ray if ``ray.is_initialized()``, else starts and later stops one).
        rerun: move rows of another commit or config aside into
            ``results_dir/NAME.COMMIT.jsonl`` (appended to, never overwritten) and run anew.
            Rows of the current commit and config are reused either way.
        on_row: ``on_row(row, reused)`` for every requested seed, as its row is known.

    Returns:
        The rows of the requested seeds (reused and new), sorted by seed.

    Raises:
        ExperimentMismatchError: stored rows of another commit or config and not ``rerun``, or
            another run of the same experiment holds its lock (``.NAME.lock`` in results_dir).
        ValueError: bad ``workers``/``backend`` or a bad spec override (before any run).
        RuntimeError: some seeds failed (the rows of the others are stored).
    """
    cpus = os.cpu_count() or 1
    if workers is None:
        workers = min(2, cpus)
    if not is_int(workers) or workers < 1:
        raise ValueError(f"workers must be an integer >= 1, received {workers!r}")
    if backend == "local" and workers > cpus:
        raise ValueError(f"workers={workers} exceeds the {cpus} CPUs here; use at most {cpus}")
    if backend not in ("local", "ray"):
        raise ValueError(f"backend must be 'local' or 'ray', received {backend!r}")
    seeds = list(spec.seeds if seeds is None else seeds)
    if not all(is_int(s) and s >= 0 for s in seeds):
        raise ValueError(f"seeds must be integers >= 0, received {seeds!r}")
    _, resolved = resolve_config(spec)  # a bad override fails here, before any process starts
    commit, _ = git_state()
    sha = config_sha(spec.agent, spec.env, spec.episodes, resolved)
    results_dir = Path(results_dir)
    results_dir.mkdir(parents=True, exist_ok=True)
    path = results_dir / f"{spec.name}.jsonl"
    # one run per experiment at a time: two would each run the missing seeds and append both
    lock = (results_dir / f".{spec.name}.lock").open("w")
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        lock.close()
        raise ExperimentMismatchError(
            f"another run of experiment {spec.name!r} is writing {path}; wait for it to finish"
        ) from None
    try:
        return _run_locked(
            spec, path, results_dir, seeds, workers, backend, rerun, on_row, commit, sha
        )
    finally:
        lock.close()


def _run_locked(
    spec: ExperimentSpec,
    path: Path,
    results_dir: Path,
    seeds: list[int],
    workers: int,
    backend: str,
    rerun: bool,
    on_row: Callable[[dict[str, Any], bool], None] | None,
    commit: str,
    sha: str,
) -> list[dict[str, Any]]:
    """:func:`run_experiment` once it holds the experiment's lock."""
    rows = read_rows(path)
    stale = [r for r in rows if not _matches(r, commit, sha)]
    if stale:
        old = str(stale[0].get("commit") or "unknown")
        if not rerun:
            what = "another config" if old == commit else f"commit {old[:12]}"
            raise ExperimentMismatchError(
                f"{path} holds {len(stale)} row(s) of {what} (now {commit[:12]}, config "
                f"{sha}); rerun with --rerun (rerun=True) to move them to "
                f"{results_dir / f'{spec.name}.{old[:12]}.jsonl'} and run again"
            )
        _move_aside(path, rows, stale, results_dir, spec.name)
        rows = [r for r in rows if _matches(r, commit, sha)]
    done: dict[int, dict[str, Any]] = {}
    for row in rows:
        done.setdefault(int(row["seed"]), row)
    out = [done[s] for s in seeds if s in done]
    if on_row is not None:
        for row in out:
            on_row(row, True)
    todo = [s for s in seeds if s not in done]
    if not todo:
        return sorted(out, key=lambda r: r["seed"])

    def store(row: dict[str, Any]) -> None:
        with path.open("a") as f:
            f.write(json.dumps(row, sort_keys=True) + "\n")
        out.append(row)
        if on_row is not None:
            on_row(row, False)

    if backend == "local":
        failures = _run_local(spec, todo, workers, store)
    else:
        failures = _run_ray(spec, todo, workers, store)
    if failures:
        seed, err = failures[0]
        raise RuntimeError(
            f"experiment {spec.name!r}: seeds {[s for s, _ in failures]} failed (rows of the "
            f"others are in {path}); first, seed {seed}: {one_line(err)}"
        ) from err
    return sorted(out, key=lambda r: r["seed"])


def _move_aside(
    path: Path, rows: list[dict[str, Any]], stale: list[dict[str, Any]], directory: Path, name: str
) -> None:
    """Append ``stale`` rows to ``NAME.COMMIT.jsonl`` per commit; rewrite ``path`` without
    them (atomically: a temporary file, then ``os.replace``)."""
    groups: dict[str, list[dict[str, Any]]] = {}
    for row in stale:
        groups.setdefault(str(row.get("commit") or "unknown")[:12], []).append(row)
    for commit, group in groups.items():
        with (directory / f"{name}.{commit}.jsonl").open("a") as f:
            for row in group:
                f.write(json.dumps(row, sort_keys=True) + "\n")
    keep = [r for r in rows if not any(r is s for s in stale)]
    tmp = path.with_suffix(".jsonl.tmp")
    tmp.write_text("".join(json.dumps(r, sort_keys=True) + "\n" for r in keep))
    os.replace(tmp, path)


def _init_worker(threads: int = 1) -> None:
    """Runs in a worker process only (never in the caller's): one torch thread."""
    os.environ["OMP_NUM_THREADS"] = str(threads)
    import torch

    torch.set_num_threads(threads)


def _worker_run_seed(spec: ExperimentSpec, seed: int) -> dict[str, Any]:
    _init_worker(1)
    return run_seed(spec, seed)


def _run_local(
    spec: ExperimentSpec, seeds: list[int], workers: int, store: Callable[[dict[str, Any]], None]
) -> list[tuple[int, BaseException]]:
    failures: list[tuple[int, BaseException]] = []
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(
        max_workers=min(workers, len(seeds)), mp_context=ctx, initializer=_init_worker
    ) as pool:
        futures: dict[Future[dict[str, Any]], int] = {
            pool.submit(run_seed, spec, s): s for s in seeds
        }
        for fut in as_completed(futures):
            try:
                row = fut.result()
            except Exception as e:  # the other seeds go on; reported together at the end
                failures.append((futures[fut], e))
                continue
            store(row)
    return failures


def _run_ray(
    spec: ExperimentSpec, seeds: list[int], workers: int, store: Callable[[dict[str, Any]], None]
) -> list[tuple[int, BaseException]]:
    try:
        import ray
    except ImportError:
        raise ImportError(
            "the ray backend needs Ray: pip install 'bayes-policy-search[ray]' (or pip install "
            "ray), or use the local backend"
        ) from None
    started = not ray.is_initialized()
    if started:
        ray.init(num_cpus=workers, include_dashboard=False, logging_level="ERROR")
    failures: list[tuple[int, BaseException]] = []
    try:
        task = ray.remote(num_cpus=1)(_worker_run_seed)
        refs = {task.remote(spec, s): s for s in seeds}
        pending = list(refs)
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            for ref in ready:
                try:
                    row = ray.get(ref)
                except Exception as e:
                    failures.append((refs[ref], e))
                    continue
                store(row)
    finally:
        if started:
            ray.shutdown()
    return failures
