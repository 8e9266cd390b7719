"""Frozen-dataclass config helpers: named preset registries, ``a.b=value`` overrides, JSON round-trips.

Every config in the package is a frozen dataclass. Presets are registered by name; the CLI applies
field overrides on top of a preset, so variants are config, never copies of code.
"""

from __future__ import annotations

import dataclasses
import json
import math
import types
import typing
from collections.abc import Iterable
from typing import Any, TypeVar

T = TypeVar("T")


class ConfigError(ValueError):
    """A config override or a serialised config does not match the dataclass it targets."""


class Registry(dict[str, Any]):
    """Name -> preset config. ``registry["name"]`` fails with the list of known names."""

    def __init__(self, kind: str):
        super().__init__()
        self.kind = kind

    def register(self, name: str, value: T) -> T:
        if name in self:
            raise ConfigError(f"{self.kind} preset {name!r} is registered twice")
        self[name] = value
        return value

    def __missing__(self, name: str):
        raise ConfigError(f"unknown {self.kind} preset {name!r}; known: {', '.join(sorted(self))}")


def _coerce(tp: Any, raw: Any, path: str) -> Any:
    """Turn a CLI string (or JSON value) into a value of the annotated type ``tp``."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if raw is None or (isinstance(raw, str) and raw.lower() in ("none", "null")):
            return None
        return _coerce(args[0], raw, path)
    if dataclasses.is_dataclass(tp):
        if isinstance(raw, dict):
            return from_dict(tp, raw)
        raise ConfigError(f"{path}: expected a mapping for {tp.__name__}")
    if origin in (tuple, list):
        args = typing.get_args(tp)
        items = raw
        if isinstance(raw, str):
            text = raw.strip()
            items = json.loads(text) if text.startswith("[") else [s for s in text.split(",") if s != ""]
        elem = args[0] if args else str
        if origin is tuple and len(args) > 1 and args[-1] is not Ellipsis and len(items) != len(args):
            raise ConfigError(f"{path}: expected {len(args)} values, got {len(items)} ({raw!r})")
        out = [_coerce(elem, v, f"{path}[]") for v in items]
        return tuple(out) if origin is tuple else out
    if origin is dict or tp is dict:
        return json.loads(raw) if isinstance(raw, str) else dict(raw)
    if origin is typing.Literal:
        choices = typing.get_args(tp)
        if raw not in choices:
            raise ConfigError(f"{path}: {raw!r} is not one of {choices}")
        return raw
    if tp is bool:
        if isinstance(raw, bool):
            return raw
        if str(raw).lower() in ("1", "true", "yes", "on"):
            return True
        if str(raw).lower() in ("0", "false", "no", "off"):
            return False
        raise ConfigError(f"{path}: {raw!r} is not a boolean")
    if tp in (int, float, str):
        try:
            value = tp(raw)
        except (TypeError, ValueError) as e:
            raise ConfigError(f"{path}: {raw!r} is not a valid {tp.__name__}") from e
        if tp is float and not math.isfinite(value):  # a NaN passes every range check after it
            raise ConfigError(f"{path}: {raw!r} is not a finite number")
        return value
    return raw


def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def override(cfg: T, assignments: Iterable[str]) -> T:
    """Apply ``a.b.c=value`` strings to a frozen dataclass, returning a new config."""
    for item in assignments:
        if "=" not in item:
            raise ConfigError(f"override {item!r} must look like field.sub=value")
        key, value = item.split("=", 1)
        cfg = _set(cfg, key.strip().split("."), value, key)
    return cfg


def _set(cfg: Any, parts: list[str], value: str, full: str) -> Any:
    fields = {f.name: f for f in dataclasses.fields(cfg)}
    name = parts[0]
    if name not in fields:
        raise ConfigError(
            f"{type(cfg).__name__} has no field {name!r} (in override {full!r}); fields: {', '.join(fields)}"
        )
    if len(parts) > 1:
        child = getattr(cfg, name)
        if not dataclasses.is_dataclass(child):
            raise ConfigError(f"{full!r}: {name} is not a nested config")
        return dataclasses.replace(cfg, **{name: _set(child, parts[1:], value, full)})
    return dataclasses.replace(cfg, **{name: _coerce(_hints(type(cfg))[name], value, full)})


def to_dict(cfg: Any) -> dict[str, Any]:
    """Dataclass -> JSON-ready dict (tuples become lists)."""
    return json.loads(json.dumps(dataclasses.asdict(cfg)))


def from_dict(cls: type[T], data: dict[str, Any], strict: bool = True) -> T:
    """JSON dict -> dataclass ``cls``; unknown keys are an error when ``strict``."""
    hints = _hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(data) - names
    if unknown and strict:
        raise ConfigError(f"{cls.__name__}: unknown fields {sorted(unknown)}")
    kwargs = {k: _coerce(hints[k], v, f"{cls.__name__}.{k}") for k, v in data.items() if k in names}
    return cls(**kwargs)


def diff(a: Any, b: Any, prefix: str = "") -> list[str]:
    """Dotted names of the fields where two configs of one type differ (for clear mismatch errors)."""
    out: list[str] = []
    for f in dataclasses.fields(a):
        va, vb = getattr(a, f.name), getattr(b, f.name, None)
        if dataclasses.is_dataclass(va) and dataclasses.is_dataclass(vb):
            out += diff(va, vb, f"{prefix}{f.name}.")
        elif va != vb:
            out.append(f"{prefix}{f.name}: {va!r} != {vb!r}")
    return out


def frozen(cls: type[T]) -> type[T]:
    """Decorator shorthand for the package's config style."""
    return dataclasses.dataclass(frozen=True, kw_only=True)(cls)
