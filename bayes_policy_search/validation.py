"""Checks of user values at the public entry points: by type, not by truthiness.

Booleans must be bools (``"False"`` is not), integers ints (numpy integers welcome, ``True`` and
``2.5`` are not), floats finite real numbers; arrays have the expected shape and no NaN/inf.
Each check raises a one-line ``ValueError`` naming the value and what was expected.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import typing
from typing import Any

import numpy as np


def as_int(name: str, value: Any, low: int | None = None) -> int:
    """``value`` as a Python int (numpy integers accepted; bools, floats, strings refused)."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Integral):
        raise ValueError(f"{name} must be an integer, received {value!r}")
    value = int(value)
    if low is not None and value < low:
        raise ValueError(f"{name} must be an integer >= {low}, received {value}")
    return value


def as_float(name: str, value: Any) -> float:
    """``value`` as a finite Python float (ints and numpy numbers accepted; bools refused)."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
        raise ValueError(f"{name} must be a real number, received {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, received {value}")
    return value


def as_bool(name: str, value: Any) -> bool:
    """``value`` as a bool (numpy bools accepted; strings and numbers refused)."""
    if not isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{name} must be True or False, received {value!r}")
    return bool(value)


def _coerce(name: str, value: Any, annotation: str) -> Any:
    """``value`` checked (and normalised) against a field annotation string."""
    parts = [p.strip() for p in annotation.split("|")]
    if "None" in parts:
        if value is None:
            return None
        parts = [p for p in parts if p != "None"]
    kind = parts[0] if len(parts) == 1 else annotation
    if len(parts) == 2 and parts[0] == "int" and parts[1].startswith("Literal"):
        choices = typing.get_args(eval(parts[1], {"Literal": typing.Literal}))
        if value in choices and isinstance(value, str):
            return value
        if isinstance(value, str):
            raise ValueError(
                f"{name} must be an integer or one of {list(choices)}, received {value!r}"
            )
        return as_int(name, value)
    if kind == "int":
        return as_int(name, value)
    if kind == "float":
        return as_float(name, value)
    if kind == "bool":
        return as_bool(name, value)
    if kind == "str" or kind.startswith("Literal"):
        if not isinstance(value, str):
            raise ValueError(f"{name} must be a string, received {value!r}")
        if kind.startswith("Literal"):
            choices = typing.get_args(eval(kind, {"Literal": typing.Literal}))
            if value not in choices:
                raise ValueError(f"{name} must be one of {list(choices)}, received {value!r}")
        return value
    if kind.startswith("tuple[int"):
        if isinstance(value, (str, bytes)) or not hasattr(value, "__iter__"):
            raise ValueError(f"{name} must be a sequence of integers, received {value!r}")
        return tuple(as_int(f"{name}[{i}]", v) for i, v in enumerate(value))
    return value  # nested dataclasses are checked by their own __post_init__


def check_fields(obj: Any) -> None:
    """Type-check and normalise every field of a frozen dataclass in place (``__post_init__``)."""
    for f in dataclasses.fields(obj):
        if not isinstance(f.type, str):
            continue
        value = _coerce(f.name, getattr(obj, f.name), f.type)
        object.__setattr__(obj, f.name, value)


def as_array(name: str, value: Any, shape: tuple[int | None, ...]) -> np.ndarray:
    """``value`` as a finite float64 array of ``shape`` (None: any size on that axis)."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be numeric, received {type(value).__name__}") from None
    if arr.ndim != len(shape) or any(s is not None and s != n for s, n in zip(shape, arr.shape)):
        want = (
            "("
            + ", ".join("n" if s is None else str(s) for s in shape)
            + ("," * (len(shape) == 1))
            + ")"
        )
        raise ValueError(f"{name} must have shape {want}, received {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or inf: {arr.tolist()!r:.120}")
    return arr


def as_observations(observation: Any, state_dim: int) -> tuple[Any, bool]:
    """``observation`` of shape ``(S,)`` or ``(n, S)`` as a float64 ``(n, S)`` tensor, and
    whether it was a single one."""
    import torch

    try:
        obs = np.asarray(observation, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(
            f"observation must be numeric, received {type(observation).__name__}"
        ) from None
    if obs.ndim not in (1, 2) or obs.shape[-1] != state_dim:
        raise ValueError(f"observation must be (S={state_dim},) or (n, S), received {obs.shape}")
    rows = as_array("observation", obs.reshape(-1, state_dim), (None, state_dim))
    return torch.as_tensor(rows), obs.ndim == 1


def as_device(device: Any) -> Any:
    """``device`` as a ``torch.device`` that exists here: "cpu", or "cuda" where CUDA is."""
    import torch

    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError):
        raise ValueError(f"unknown device {device!r}: use 'cpu' or 'cuda'") from None
    if dev.type not in ("cpu", "cuda"):
        raise ValueError(f"device {device!r} is not supported: use 'cpu' or 'cuda'")
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {device!r} requested but CUDA is not available here; use 'cpu'")
    return dev


def check_episode_limit(config: Any, env: Any) -> None:
    """``config.incumbent_bias_correction`` compares the incumbent's real return over the
    check's horizon: refuse an env whose own time limit (``env.spec.max_episode_steps``, in
    env steps) ends every episode before it, where the correction could never apply.
    ``config.max_episode_steps`` is checked by the config itself."""
    if not config.incumbent_bias_correction or config.max_episode_steps is not None:
        return
    limit = getattr(getattr(env, "spec", None), "max_episode_steps", None)
    steps = config.incumbent_horizon or config.horizon
    if limit is not None and limit // config.action_repeat < steps:
        raise ValueError(
            f"incumbent_bias_correction compares the incumbent's real return over the check's "
            f"{steps} steps, and the env's time limit ends episodes after "
            f"{limit // config.action_repeat}: set incumbent_horizon <= "
            f"{limit // config.action_repeat}"
        )
