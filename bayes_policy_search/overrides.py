"""Typed ``[overrides]``: a TOML table merged key by key into a config dataclass's fields.

:func:`merge_overrides` checks every key against the dataclass (an unknown key names the
closest field) and every value against the field's type hint (bools are bools, ints ints,
tuples from lists, nested dataclasses merged key-wise, the string ``"none"`` for None), so
that an experiment file fails with one line naming the key before any run starts.
"""

from __future__ import annotations

import dataclasses
import difflib
import types
import typing
from collections.abc import Mapping
from typing import Any

__all__ = ["NONE_STRING", "merge_overrides"]

NONE_STRING = "none"
"""In ``[overrides]``, this string sets an optional (``X | None``) config field to None."""

TYPE_NAMES = {
    bool: "a boolean (true or false)",
    int: "an integer",
    float: "a number",
    str: "a string",
    list: "a list",
    tuple: "a list",
    dict: "a table",
}


def merge_overrides(
    base: dict[str, Any],
    overrides: Mapping[str, Any],
    cls: type | None,
    where: str,
    prefix: str = "",
) -> dict[str, Any]:
    """``base`` with ``overrides`` merged in key by key, checked against ``cls``'s field types
    (or, without type hints, against the base value's type)."""
    hints = _field_hints(cls) if cls is not None else {}
    out = dict(base)
    for key, value in overrides.items():
        path = f"{prefix}{key}"
        if key not in base:
            owner = cls.__name__ if cls is not None else "this table"
            close = difflib.get_close_matches(key, list(base), n=1)
            hint = f"did you mean {prefix}{close[0]!r}?" if close else f"see the fields of {owner}"
            raise ValueError(f"{where}: unknown config key {path!r} in [overrides]; {hint}")
        out[key] = _coerce(value, hints.get(key), base[key], where, path)
    return out


def _coerce(value: Any, hint: Any, current: Any, where: str, path: str) -> Any:
    """``value`` converted to the field type ``hint`` (tuples from lists, floats from ints,
    nested dataclasses merged key-wise); ValueError naming ``path`` if it does not fit."""
    if hint is None:  # no annotation known: judge by the current value
        hint = Any if current is None else _type_of(current)
    arms = _union_arms(hint)
    if value == NONE_STRING and type(None) in arms and str not in arms:
        return None
    for arm in arms:
        if arm is type(None):
            continue
        ok, converted = _fits(value, arm, current, where, path)
        if ok:
            return converted
    raise ValueError(f"{where}: config key {path!r} must be {_describe(hint)}, received {value!r}")


def _fits(value: Any, arm: Any, current: Any, where: str, path: str) -> tuple[bool, Any]:
    origin = typing.get_origin(arm)
    if arm is Any:
        return True, value
    if arm is bool:
        return isinstance(value, bool), value
    if arm is int:
        return is_int(value), value
    if arm is float:
        return is_number(value), float(value) if is_number(value) else value
    if arm is str:
        return isinstance(value, str), value
    if dataclasses.is_dataclass(arm) and isinstance(arm, type):
        if not isinstance(value, dict):
            return False, value
        if isinstance(current, dict):
            base = current
        else:
            try:
                base = dataclasses.asdict(arm())
            except TypeError:  # required fields: only the given keys can be checked
                base = {f.name: None for f in dataclasses.fields(arm)}
        return True, merge_overrides(base, value, arm, where, prefix=f"{path}.")
    if arm is dict or origin is dict:
        if not isinstance(value, dict):
            return False, value
        return True, {**(current if isinstance(current, dict) else {}), **value}
    if arm in (tuple, list) or origin in (tuple, list):
        if not isinstance(value, list):
            return False, value
        args = typing.get_args(arm)
        item = args[0] if args and (len(args) == 1 or args[-1] is Ellipsis) else Any
        items = []
        for i, v in enumerate(value):
            ok, conv = _fits(v, item, None, where, f"{path}[{i}]")
            if not ok:
                return False, value
            items.append(conv)
        return True, tuple(items) if (arm is tuple or origin is tuple) else items
    if origin is typing.Literal:
        return value in typing.get_args(arm), value
    return True, value  # an annotation this checker does not know: the config checks it


def _field_hints(cls: type) -> dict[str, Any]:
    try:
        return typing.get_type_hints(cls)
    except Exception:  # unresolvable annotations: fall back to the base values' types
        return {}


def _union_arms(hint: Any) -> tuple[Any, ...]:
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        return typing.get_args(hint)
    return (hint,)


def _type_of(value: Any) -> Any:
    if isinstance(value, bool):
        return bool
    if isinstance(value, (int, float, str)):
        return float if isinstance(value, float) else type(value)
    if isinstance(value, dict):
        return dict
    if isinstance(value, (list, tuple)):
        return type(value)
    return Any


def _describe(hint: Any) -> str:
    arms = _union_arms(hint)
    names = []
    for a in arms:
        if a is type(None):
            names.append(f'"{NONE_STRING}" (None)')
        elif isinstance(a, type) and dataclasses.is_dataclass(a):
            names.append(f"a table ({a.__name__})")
        elif isinstance(a, type):
            names.append(TYPE_NAMES.get(a, f"a {a.__name__}"))
        else:
            text = str(a).replace("typing.", "")
            names.append("a list" if text.startswith(("tuple", "list")) else text)
    return " or ".join(names)


def is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def is_number(v: Any) -> bool:
    if isinstance(v, bool):
        return False
    if isinstance(v, (int, float)):
        return True
    try:  # numpy scalars
        import numpy as np
    except ImportError:  # pragma: no cover
        return False
    return isinstance(v, (np.integer, np.floating))
