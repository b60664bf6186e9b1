"""Typed stage settings from the pipeline file, per-object extras and `--set` overrides."""
from __future__ import annotations

import dataclasses
import functools
import math
import types
import typing
from typing import Any, TypeVar

from .files import SHOWN, BakeError, shown

S = TypeVar("S")


def _coerce(value: Any, kind: Any, key: str) -> Any:
    origin = typing.get_origin(kind)
    args = typing.get_args(kind)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        kind = next(a for a in args if a is not type(None))
        return _coerce(value, kind, key)
    if kind is bool:
        if not isinstance(value, bool):
            raise ValueError(f"'{key}' must be true or false, got {shown(repr(value))}")
        return value
    if kind is float:
        if isinstance(value, str) and value.strip().lower() in ("inf", "infinity", ".inf"):
            return math.inf
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"'{key}' must be a number, got {shown(repr(value))}")
        if math.isnan(value):
            raise ValueError(f"'{key}' must not be NaN")
        return float(value)
    if kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                return int(value)
            raise ValueError(f"'{key}' must be an integer, got {shown(repr(value))}")
        return value
    if origin is tuple:
        if isinstance(value, str):
            value = [value]
        if not isinstance(value, (list, tuple)) or not all(isinstance(v, str) for v in value):
            raise ValueError(f"'{key}' must be a list of names, got {shown(repr(value))}")
        return tuple(value)
    return value


@functools.lru_cache(maxsize=None)
def _hints(cls: type) -> dict:
    """A settings class's resolved field types (typing.get_type_hints: 1 ms a call, and a level asks for
    every object and stage)."""
    return typing.get_type_hints(cls)


def parse(cls: type[S], values: dict, where: str) -> S:
    """Build settings dataclass `cls` from a dict; unknown keys, wrong types and bad ranges raise BakeError.

    `where` names what the values came from (a stage, or an object's extras), for the error line.
    """
    if not isinstance(values, dict):
        raise BakeError(f"{where}: settings must be a mapping, got {shown(repr(values))}")
    hints = _hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - names)
    if unknown:
        raise BakeError(f"{where}: unknown setting(s) {shown(unknown)} (known: {sorted(names)})")
    try:
        return cls(**{k: _coerce(v, hints[k], k) for k, v in values.items()})
    except ValueError as e:  # a stage's range checks, which may quote the value
        raise BakeError(f"{where}: {shown(e, 4 * SHOWN)}") from None


def as_dict(settings: Any) -> dict:
    """Settings as plain JSON values (inf as the string 'inf', tuples as lists), for hashes and manifests."""
    out = {}
    for k, v in dataclasses.asdict(settings).items():
        if isinstance(v, float) and math.isinf(v):
            v = "inf"
        elif isinstance(v, tuple):
            v = list(v)
        out[k] = v
    return out
