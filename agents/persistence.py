"""Saving, loading and checkpointing agents.

File layout: a magic line, the sha256 of the payload, then the payload, a ``torch.save`` of
plain tensors and dicts only, read back with ``torch.load(weights_only=True)`` (no code in a
file can run). The checksum catches truncated and corrupted files before torch sees them; the
payload records what it belongs to (agent kind, env id and spaces, config hash, library
version, episode count), and loading checks all of it.

Every agent kind with checkpoints (:class:`~agents.bps.BayesPolicySearchAgent`, the PILCO
agents through :class:`~agents.pilco_base.PILCOBaseAgent`) writes this layout and the fields of
:func:`common_fields`; the rest of the payload is the kind's own, named by its ``agent`` field,
which each kind's loader checks first.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import io
import json
import os
import signal
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
import torch

from bayes_policy_search.config import BPSConfig
from bayes_policy_search.logger import Logger

CHECKPOINT_FORMAT = "bayes-policy-search/agent/3"
MAGIC = b"bayes-policy-search checkpoint v3\n"
CHECKPOINT_NAME = "checkpoint.pt"
PREVIOUS_CHECKPOINT_NAME = "checkpoint.prev.pt"


def rng_state(rng: np.random.RandomState) -> dict[str, Any]:
    """A legacy numpy RandomState's state as plain Python types."""
    name, key, pos, has_gauss, gauss = rng.get_state(legacy=True)
    return {
        "name": name,
        "key": [int(k) for k in key],
        "pos": int(pos),
        "has_gauss": int(has_gauss),
        "gauss": float(gauss),
    }


def set_rng_state(rng: np.random.RandomState, d: dict[str, Any]) -> None:
    rng.set_state(
        (d["name"], np.asarray(d["key"], dtype=np.uint32), d["pos"], d["has_gauss"], d["gauss"])
    )


def config_hash(config: Any) -> str:
    """12 hex digits of the sha256 of a config's canonical JSON (a dict as it is, else its
    ``to_dict()``, else the dataclass's fields)."""
    if isinstance(config, dict):
        data = config
    else:
        data = config.to_dict() if hasattr(config, "to_dict") else dataclasses.asdict(config)
    blob = json.dumps(data, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:12]


_DEFERRED = (signal.SIGINT, signal.SIGTERM)


@contextlib.contextmanager
def deferred_signals() -> Iterator[None]:
    """SIGINT and SIGTERM held back until the block ends, then delivered (Ctrl-C, ``kill``).

    A checkpoint write is a critical section: an interrupt inside it would leave the rotation
    half done (only the previous checkpoint on disk). For the block, a handler that only
    records the signal stands in for each one's handler; on exit the handlers are put back
    and a signal that came is raised again, so whatever handler the process has
    (KeyboardInterrupt by default) handles it right after the write. Python runs signal
    handlers in the main thread whichever thread the OS delivered to (a TensorBoard writer's,
    a worker pool's), so this holds with other threads running; an OS signal mask would not.
    Nothing stays changed. Outside the main thread, or where a handler was not set from
    Python, the block runs as is.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = {sig: signal.getsignal(sig) for sig in _DEFERRED}
    if any(h is None for h in old.values()):
        yield
        return
    pending: list[int] = []
    for sig in _DEFERRED:
        signal.signal(sig, lambda signum, frame: pending.append(signum))
    try:
        yield
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)
        for sig in dict.fromkeys(pending):  # each once, in order of arrival
            signal.raise_signal(sig)


def _write(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` and fsync it."""
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def atomic_save(state: Any, path: Path) -> None:
    """The checksummed file of ``state`` written to a temporary file, fsynced, then renamed
    over ``path`` (a kill at any point leaves the old file or the new one, never half; Ctrl-C
    and SIGTERM wait until the rename is done)."""
    buf = io.BytesIO()
    torch.save(state, buf)
    payload = buf.getvalue()
    tmp = path.with_name(path.name + ".tmp")
    with deferred_signals():  # no half-written .tmp left behind by Ctrl-C
        _write(tmp, MAGIC + hashlib.sha256(payload).hexdigest().encode() + b"\n" + payload)
        os.replace(tmp, path)
        try:  # the rename itself on disk
            fd = os.open(path.parent, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        except OSError:
            pass


def common_fields(agent: Any, env_id: str, spaces: tuple[int, int]) -> dict[str, Any]:
    """The fields every agent checkpoint starts with: format, agent kind, library version, env
    id, spaces ``[S, A]``, config hash and seed."""
    import bayes_policy_search

    return {
        "format": CHECKPOINT_FORMAT,
        "agent": type(agent).__name__,
        "library_version": bayes_policy_search.__version__,
        "env_id": env_id,
        "spaces": [int(n) for n in spaces],
        "config_hash": config_hash(agent.config),
        "seed": agent.seed,
    }


def made_from(env: Any, user: dict[str, Any], policy: Any) -> dict[str, Any]:
    """What a BPS agent was built from that a checkpoint cannot hold (code and env objects),
    so that loading it asks for them again rather than quietly using the task's own:
    ``env`` (a description of an env object or Task that ``gymnasium.make(id)`` would not
    rebuild; None for an id or a plain ``gymnasium.make(id)``), ``functions`` (the names of
    the user's functions given) and ``policy`` (the class of a policy module given)."""
    from bayes_policy_search.tasks import Task, get_task

    what = None
    if isinstance(env, Task):
        registered = env.env_id in gymnasium.registry
        if not registered or env != get_task(env.env_id):
            what = f"a Task {env.env_id!r} other than get_task's"
    elif not isinstance(env, str):
        spec = getattr(env, "spec", None)
        if spec is None or spec.id not in gymnasium.registry:
            what = f"a {type(env.unwrapped).__name__} with no registered spec"
        else:
            reg, parts = gymnasium.spec(spec.id), []
            if spec.kwargs != reg.kwargs:
                parts.append(f"kwargs {dict(spec.kwargs)}")
            if spec.max_episode_steps != reg.max_episode_steps:
                parts.append(f"max_episode_steps={spec.max_episode_steps}")
            if spec.additional_wrappers:
                parts.append("wrappers " + ", ".join(w.name for w in spec.additional_wrappers))
            what = f"{spec.id} with {'; '.join(parts)}" if parts else None
    return {
        "env": what,
        "functions": sorted(k for k, v in user.items() if v is not None),
        "policy": None if policy is None else type(policy).__name__,
    }


def check_made_from(path: Path, state: dict[str, Any], env: Any, kwargs: dict[str, Any]) -> None:
    """One-line error where a checkpoint's agent was built from pieces (``made_from``) that
    the load does not pass again (checkpoints from before the record: no check)."""
    made = state.get("made_from") or {}
    if not isinstance(made, dict):
        raise ValueError(f"{path}: malformed made_from record ({type(made).__name__}, not a dict)")
    missing = [f"env= ({made['env']})"] if made.get("env") and env is None else []
    missing += [f"{n}=" for n in made.get("functions", []) if kwargs.get(n) is None]
    if made.get("policy") and kwargs.get("policy") is None:
        missing.append(f"policy= (a {made['policy']})")
    if missing:
        raise ValueError(
            f"{path}: the agent was built from your own pieces, which a checkpoint cannot hold; "
            f"pass {', '.join(missing)} to load it"
        )


def save_agent(agent: Any, path: Path) -> None:
    """Write a :class:`~agents.bps.BayesPolicySearchAgent` to ``path``."""
    policy = agent.policy
    state = {
        **common_fields(agent, agent.task.env_id, (agent.state_dim, agent.action_dim)),
        "config": agent.config.to_dict(),
        "num_episodes": agent.num_episodes,
        "fit_count": agent.fit_count,
        "generations": agent.generations,
        "world": agent.world.state_dict(),
        "policy": policy.state_dict()
        if hasattr(policy, "state_dict")
        else {"flat": policy.get_flat()},
        "cmaes": agent.cmaes.state_dict(),
        "rollout_generator": agent.rollout_generator.get_state(),
        "action_rng": rng_state(agent.action_rng),
        "history": agent.history,
        "made_from": agent.made_from,
    }
    atomic_save(state, path)


def read_checkpoint(path: Path) -> dict[str, Any]:
    """The state dict in ``path``; ValueError for a corrupt, unsafe or foreign file."""
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    data = path.read_bytes()
    if not data.startswith(MAGIC):
        raise ValueError(f"{path} is not a bayes-policy-search checkpoint (no header)")
    digest, _, payload = data[len(MAGIC) :].partition(b"\n")
    if hashlib.sha256(payload).hexdigest().encode() != digest:
        raise ValueError(f"{path} is corrupt or truncated (checksum mismatch)")
    try:
        state = torch.load(io.BytesIO(payload), map_location="cpu", weights_only=True)
    except Exception as exc:  # a payload that would run code, or another torch error
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        raise ValueError(f"{path} holds objects that cannot be loaded safely: {first}") from None
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(
            f"{path} is not a bayes-policy-search agent checkpoint of format {CHECKPOINT_FORMAT}"
        )
    return state


@contextlib.contextmanager
def describing(path: Path) -> Iterator[None]:
    """Rebuilding an agent from ``path``'s state: a missing field or a tensor of the wrong shape
    (KeyError, RuntimeError, TypeError) becomes a one-line ValueError naming the file."""
    try:
        yield
    except (KeyError, RuntimeError, TypeError) as exc:
        raise ValueError(
            f"{path} does not match the agent it describes: {type(exc).__name__}: "
            f"{(str(exc).splitlines() or [''])[0]}"
        ) from None


def check_spaces(path: Path, saved: Any, spaces: tuple[int, int]) -> None:
    """ValueError where the checkpoint's ``[S, A]`` are not the env's."""
    if list(spaces) != list(saved):
        raise ValueError(f"{path} is for (S, A) = {tuple(saved)}, the env has {tuple(spaces)}")


def check_config_hash(path: Path, config: dict[str, Any], saved: str) -> None:
    """ValueError where the checkpoint's config (as stored) does not hash to the recorded
    hash. The stored dict is checked, not the config rebuilt from it: a field added to the
    config since (with its default) must not make an older checkpoint unreadable."""
    if config_hash(config) != saved:
        raise ValueError(f"{path}: its config does not match its config hash")


def check_episodes(
    path: Path, num_episodes: int, held: int, what: str = "episodes of data"
) -> None:
    """ValueError where the recorded episode count is not the ``held`` count of ``what``."""
    if num_episodes != held:
        raise ValueError(
            f"{path}: num_episodes {num_episodes} disagrees with the {held} {what} it holds"
        )


def reopen_logger(agent: Any, env_steps: int, generations: int | None = None) -> None:
    """Continue a loaded agent's curves: its logger (if any) reopened on
    ``agent.tensorboard_log`` with the events past the checkpoint dropped on every axis."""
    if agent.logger is None:
        return
    agent.logger.close()
    agent.logger = Logger(
        agent.tensorboard_log, purge_step=agent.num_episodes + 1,
        generation_purge_step=None if generations is None else generations + 1,
        env_steps_purge_step=env_steps + 1,
    )  # fmt: skip


def load_agent(cls: type, path: Path, env: Any = None, **kwargs: Any) -> Any:
    """Rebuild an agent saved by :func:`save_agent`."""
    state = read_checkpoint(path)
    if state.get("agent") != cls.__name__:
        raise ValueError(f"{path} is a {state.get('agent')} checkpoint, not {cls.__name__}")
    check_made_from(path, state, env, kwargs)
    with describing(path):
        stored = dict(state["config"])
        # saved before the field existed: those agents ended no particle at a boundary, and a
        # reload or resume keeps what they were trained with
        stored.setdefault("imagined_boundary", False)
        config = BPSConfig.from_dict(stored)
        agent = cls(
            env if env is not None else state["env_id"], config, seed=state["seed"], **kwargs
        )
        agent.world.load_state_dict(state["world"])
        if hasattr(agent.policy, "load_state_dict"):
            agent.policy.load_state_dict(state["policy"])
        else:
            agent.policy.set_flat(state["policy"]["flat"])
        agent.num_episodes = int(state["num_episodes"])
        agent.fit_count, agent.generations = int(state["fit_count"]), int(state["generations"])
        agent.cmaes.load_state_dict(state["cmaes"])
        agent.rollout_generator.set_state(state["rollout_generator"])
        set_rng_state(agent.action_rng, state["action_rng"])
        agent.history = list(state["history"])
    check_spaces(path, state["spaces"], (agent.state_dim, agent.action_dim))
    check_config_hash(path, state["config"], state["config_hash"])
    check_episodes(path, agent.num_episodes, agent.world.num_episodes)
    # the env's own steps (an action repeat makes them more than the stored transitions)
    env_steps = int(sum(int(n.sum()) for n in agent.world.step_env_steps))
    reopen_logger(agent, env_steps, agent.generations)
    return agent


def checkpoint(agent: Any, directory: Path) -> Path:
    """Save ``agent`` (any agent whose ``save(path)`` writes a file :func:`read_checkpoint`
    reads) to ``directory/checkpoint.pt``; the previous one, if it loads, becomes
    ``checkpoint.prev.pt`` (a file that does not load is never rotated over a good one)."""
    directory.mkdir(parents=True, exist_ok=True)
    current, previous = directory / CHECKPOINT_NAME, directory / PREVIOUS_CHECKPOINT_NAME
    if agent.logger is not None:
        agent.logger.flush()  # events up to this episode are on disk before the checkpoint
    with deferred_signals():  # rotation and write finish before Ctrl-C/SIGTERM is handled
        if current.exists():
            try:
                read_checkpoint(current)
                os.replace(current, previous)
            except ValueError:
                pass  # corrupt: overwritten below, the previous good copy stays
        agent.save(current)
    return current


def resume(cls: type, directory: Path, **kwargs: Any) -> Any:
    """The newest readable checkpoint in ``directory`` (the previous one where the newest is
    corrupt, with a warning naming the file used)."""
    import warnings

    errors = []
    for name in (CHECKPOINT_NAME, PREVIOUS_CHECKPOINT_NAME):
        path = directory / name
        if not path.is_file():
            continue
        try:
            agent = cls.load(path, **kwargs)
        except ValueError as exc:
            errors.append(f"{name}: {exc}")
            continue
        if errors:
            warnings.warn(f"resumed from {path} because {errors[0]}", RuntimeWarning, stacklevel=3)
        return agent
    detail = "; ".join(errors) if errors else "no checkpoint files"
    raise ValueError(f"cannot resume from {directory}: {detail}")
