"""Config plumbing shared by every component's dataclass config.

Each component owns one frozen dataclass whose fields carry documented defaults and their
source. This module turns them into plain data (``to_dict``), back (``from_dict``, rejecting
unknown keys with a did-you-mean hint) and applies ``--set a.b.c=value`` overrides.
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import typing
from typing import Any, TypeVar

from gsffkit.errors import ConfigError

T = TypeVar("T")


def to_dict(cfg: Any) -> Any:
    """Dataclass (nested) -> JSON-able dict."""
    if dataclasses.is_dataclass(cfg):
        return {f.name: to_dict(getattr(cfg, f.name)) for f in dataclasses.fields(cfg)}
    if isinstance(cfg, (list, tuple)):
        return [to_dict(x) for x in cfg]
    if isinstance(cfg, dict):
        return {k: to_dict(v) for k, v in cfg.items()}
    return cfg


def _field_types(cls) -> dict[str, Any]:
    hints = typing.get_type_hints(cls)
    return {f.name: hints.get(f.name, Any) for f in dataclasses.fields(cls)}


def _unknown(key: str, known: list[str], where: str) -> ConfigError:
    close = difflib.get_close_matches(key, known, n=1)
    hint = f"; did you mean '{close[0]}'?" if close else f"; known keys: {', '.join(sorted(known))}"
    return ConfigError(f"unknown config key '{where}{key}'{hint}")


def _coerce(value: Any, tp: Any, key: str) -> Any:
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp) and isinstance(value, dict):
        return from_dict(tp, value, prefix=key + ".")
    if origin is typing.Union or str(origin) == "types.UnionType":
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(value, a, key)
            except (ConfigError, TypeError, ValueError):
                continue
        raise ConfigError(f"config key '{key}': cannot use {value!r} as {tp}")
    if origin in (tuple, list):
        if isinstance(value, str):
            value = [v for v in value.split(",") if v]
        args = typing.get_args(tp)
        inner = args[0] if args else Any
        out = [_coerce(v, inner, key) for v in value]
        return tuple(out) if origin is tuple else out
    if origin is typing.Literal:
        if value not in typing.get_args(tp):
            raise ConfigError(f"config key '{key}': {value!r} is not one of {typing.get_args(tp)}")
        return value
    if tp is bool:
        if isinstance(value, str):
            low = value.lower()
            if low in ("1", "true", "yes", "on"):
                return True
            if low in ("0", "false", "no", "off"):
                return False
            raise ConfigError(f"config key '{key}': {value!r} is not a boolean")
        return bool(value)
    if tp in (int, float, str):
        try:
            if tp is int and isinstance(value, float) and not value.is_integer():
                raise ValueError
            return tp(value)
        except (TypeError, ValueError):
            raise ConfigError(f"config key '{key}': {value!r} is not a valid {tp.__name__}") from None
    return value


def from_dict(cls: type[T], data: dict[str, Any], prefix: str = "") -> T:
    """Build dataclass ``cls`` from a dict, recursing into nested configs; unknown keys fail."""
    types = _field_types(cls)
    kwargs = {}
    for key, value in data.items():
        if key not in types:
            raise _unknown(key, list(types), prefix)
        kwargs[key] = _coerce(value, types[key], prefix + key)
    return cls(**kwargs)


def split_override(item: str) -> tuple[str, str]:
    """``"a.b = value"`` -> (``"a.b"``, ``" value"``): the dotted key (stripped) and the raw
    value text of one ``--set`` string."""
    if "=" not in item:
        raise ConfigError(f"override '{item}' must look like key=value (param=--set)")
    key, raw = item.split("=", 1)
    return key.strip(), raw


def apply_overrides(cfg: T, overrides: list[str] | tuple[str, ...]) -> T:
    """Apply ``a.b=value`` strings to a (nested, frozen) dataclass; values parse as JSON when
    they can (``3``, ``0.5``, ``true``, ``[1,2]``), else as strings."""
    for item in overrides:
        key, raw = split_override(item)
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        cfg = _set_path(cfg, key.split("."), value, "")
    return cfg


def _set_path(cfg, parts: list[str], value, prefix: str):
    types = _field_types(type(cfg))
    head = parts[0]
    if head not in types:
        raise _unknown(head, list(types), prefix)
    if len(parts) == 1:
        new = _coerce(value, types[head], prefix + head)
    else:
        child = getattr(cfg, head)
        if not dataclasses.is_dataclass(child):
            raise ConfigError(f"config key '{prefix}{head}' has no sub-keys")
        new = _set_path(child, parts[1:], value, prefix + head + ".")
    return dataclasses.replace(cfg, **{head: new})
