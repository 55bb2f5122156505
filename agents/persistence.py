"""Saving, loading and checkpointing agents: plain tensors and dicts only, read back with
``torch.load(weights_only=True)``, so no code in a file can run."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import torch

from bayes_policy_search.config import BPSConfig
from bayes_policy_search.logger import Logger

CHECKPOINT_FORMAT = "bayes-policy-search/agent/2"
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


def atomic_torch_save(state: Any, path: Path) -> None:
    """``torch.save`` to a temporary file, fsync, then rename over ``path``."""
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        torch.save(state, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def save_agent(agent: Any, path: Path) -> None:
    """Write a :class:`~agents.bps.BayesPolicySearchAgent` to ``path``."""
    policy = agent.policy
    state = {
        "format": CHECKPOINT_FORMAT,
        "env_id": agent.task.env_id,
        "seed": agent.seed,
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
    }
    atomic_torch_save(state, path)


def read_checkpoint(path: Path) -> dict[str, Any]:
    """The state dict in ``path``; ValueError for a corrupt, unsafe or foreign file."""
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for corrupt/unsafe files
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ValueError(
            f"{path} is not a readable checkpoint (corrupt, truncated or unsafe): {first}"
        ) from None
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(
            f"{path} is not a bayes-policy-search agent checkpoint of format {CHECKPOINT_FORMAT}"
        )
    return state


def load_agent(cls: type, path: Path, env: Any = None, **kwargs: Any) -> Any:
    """Rebuild an agent saved by :func:`save_agent`."""
    state = read_checkpoint(path)
    try:
        config = BPSConfig.from_dict(state["config"])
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
    except (KeyError, RuntimeError, TypeError) as exc:
        raise ValueError(
            f"{path} does not match the agent it describes: {type(exc).__name__}: "
            f"{(str(exc).splitlines() or [''])[0]}"
        ) from None
    if agent.num_episodes != agent.world.num_episodes:
        raise ValueError(
            f"{path}: num_episodes {agent.num_episodes} disagrees with the "
            f"{agent.world.num_episodes} episodes of data it holds"
        )
    if agent.logger is not None:  # continue the curves: drop events past the checkpoint
        agent.logger.close()
        env_steps = sum(len(r) for r in agent.world.data["rew"])
        agent.logger = Logger(
            agent.tensorboard_log, purge_step=agent.num_episodes + 1,
            generation_purge_step=agent.generations + 1, env_steps_purge_step=env_steps + 1,
        )  # fmt: skip
    return agent


def checkpoint(agent: Any, directory: Path) -> Path:
    """Save to ``directory/checkpoint.pt``; the previous one, if it loads, becomes
    ``checkpoint.prev.pt`` (a file that does not load is never rotated over a good one)."""
    directory.mkdir(parents=True, exist_ok=True)
    current, previous = directory / CHECKPOINT_NAME, directory / PREVIOUS_CHECKPOINT_NAME
    if agent.logger is not None:
        agent.logger.flush()  # events up to this episode are on disk before the checkpoint
    if current.exists():
        try:
            read_checkpoint(current)
            os.replace(current, previous)
        except ValueError:
            pass  # corrupt: overwritten below, the previous good copy stays
    save_agent(agent, current)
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
