"""Env ids and checked construction: id resolution (with close matches), space checks."""

from __future__ import annotations

import difflib
import importlib
from typing import Any

import gymnasium
import numpy as np


def _import_pybullet_envs() -> None:
    """Import pybullet-envs-gymnasium, which registers the *BulletEnv ids on import."""
    try:
        importlib.import_module("pybullet_envs_gymnasium")
    except ImportError as e:
        raise ImportError(
            "The PyBullet envs need the pybullet-envs-gymnasium package (the old pybullet_envs "
            "needs the dead gym package); install it with `pip install pybullet-envs-gymnasium`."
        ) from e


def resolve_id(env_id: str) -> str:
    """The registry id for env_id (importing modules it names); ValueError if unknown."""
    if not isinstance(env_id, str) or not env_id:
        raise ValueError(
            f"env_id must be a non-empty str such as 'Pendulum-v1', got {env_id!r}; pass a "
            f"gymnasium id."
        )
    name = env_id
    if ":" in env_id:  # gymnasium's "module:EnvId-v0" form: importing the module registers it
        module, _, name = env_id.partition(":")
        try:
            importlib.import_module(module)
        except ImportError as e:
            raise ValueError(
                f"env_id {env_id!r} names module {module!r}, which cannot be imported ({e}); "
                f"install it or drop the 'module:' prefix."
            ) from e
    if "Bullet" in name:
        _import_pybullet_envs()
    if name in gymnasium.registry:
        return name
    # Unknown: make the PyBullet ids available to the suggestions too, if installed.
    try:
        _import_pybullet_envs()
    except ImportError:
        pass
    by_lower = {key.lower(): key for key in gymnasium.registry}
    matches = [by_lower[m] for m in difflib.get_close_matches(name.lower(), by_lower, n=3)]
    hint = (
        f"did you mean {' or '.join(repr(m) for m in matches)}?"
        if matches
        else "see gymnasium.pprint_registry() for the registered ids"
    )
    raise ValueError(
        f"Unknown environment id {env_id!r}: it is not in gymnasium's registry; {hint} "
        f"(register your own env with gymnasium.register first)."
    )


def _env_name(env: Any) -> str:
    spec = getattr(env, "spec", None)
    env_id = getattr(spec, "id", None)
    return repr(env_id) if env_id else type(env).__name__


def check_env_spaces(env: Any) -> tuple[int, int]:
    """Check env's spaces suit the method and return (S, A).

    Needs a 1-D ``gymnasium.spaces.Box`` observation space and a 1-D float Box action space
    with finite bounds (the policy outputs ``a_max * tanh(...)``). Raises ValueError otherwise.
    """
    name = _env_name(env)
    obs_space = getattr(env, "observation_space", None)
    act_space = getattr(env, "action_space", None)
    if obs_space is None or act_space is None:
        raise ValueError(
            f"env {name} has no observation_space/action_space; pass a gymnasium.Env (or an "
            f"object with gymnasium spaces)."
        )
    if not isinstance(act_space, gymnasium.spaces.Box):
        raise ValueError(
            f"env {name} has action space {act_space}, but the method needs continuous actions "
            f"in a gymnasium.spaces.Box (the policy is a tanh-squashed MLP); use an env with "
            f"continuous Box actions, e.g. 'Pendulum-v1' or 'MountainCarContinuous-v0'."
        )
    if len(act_space.shape) != 1 or act_space.shape[0] == 0:
        raise ValueError(
            f"env {name} has Box actions of shape {act_space.shape}, but the method needs a 1-D "
            f"action vector (A,); reshape the actions with a gymnasium.ActionWrapper."
        )
    if not np.issubdtype(act_space.dtype, np.floating):
        raise ValueError(
            f"env {name} has Box actions of dtype {act_space.dtype}, but the method needs "
            f"float (continuous) actions; use an env with a float Box action space."
        )
    if not (np.all(np.isfinite(act_space.low)) and np.all(np.isfinite(act_space.high))):
        raise ValueError(
            f"env {name} has unbounded actions (low {act_space.low}, high {act_space.high}), "
            f"but the policy outputs a_max * tanh(...); give the env a bounded Box action space "
            f"with a gymnasium.ActionWrapper."
        )
    if not isinstance(obs_space, gymnasium.spaces.Box):
        raise ValueError(
            f"env {name} has observation space {obs_space}, but the method needs a 1-D "
            f"gymnasium.spaces.Box; flatten it with gymnasium.wrappers.FlattenObservation."
        )
    if len(obs_space.shape) != 1 or obs_space.shape[0] == 0:
        raise ValueError(
            f"env {name} has Box observations of shape {obs_space.shape}, but the method needs "
            f"a 1-D state vector (S,); flatten it with gymnasium.wrappers.FlattenObservation."
        )
    return int(obs_space.shape[0]), int(act_space.shape[0])


def make_env(env_id: str, **kwargs: Any) -> gymnasium.Env:
    """``gymnasium.make(env_id, **kwargs)`` after checking the id and, then, the spaces.

    Ids containing 'Bullet' import pybullet-envs-gymnasium first, which registers them. Raises
    ValueError for an unknown id (with close matches), non-Box or non-1-D spaces.
    """
    name = resolve_id(env_id)
    try:
        env = gymnasium.make(name, **kwargs)
    except gymnasium.error.DependencyNotInstalled as exc:
        first = (str(exc).strip().splitlines() or [""])[0]
        raise ImportError(f"{env_id} needs a package that is not installed: {first}") from None
    try:
        check_env_spaces(env)
    except ValueError:
        env.close()
        raise
    return env
