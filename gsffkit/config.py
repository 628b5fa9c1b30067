"""Config plumbing shared by every component's dataclass config.

Each component owns one frozen dataclass whose fields carry documented defaults and their
source. This module turns them into plain data (``to_dict``), back (``from_dict``, rejecting
unknown keys with a did-you-mean hint) and applies ``--set a.b.c=value`` overrides.

Allowed ranges are declared once, next to each field's default (``iterations: int = bounded(150,
ge=0)``), and checked by :func:`check_fields`, which every config dataclass calls in its
``__post_init__``: a Python call, ``--set``, a reader's ``-o`` and a CLI flag all end up in the
same check. A value outside its range, or a nested config replaced by a plain value
(``--set mapping=3``), is a :class:`FieldError` (a ConfigError) naming the dotted key, the value
and the range.
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import json
import math
import numbers
import typing
from dataclasses import dataclass, field
from typing import Any, TypeVar

from gsffkit.errors import ConfigError, where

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


@functools.cache
def _field_types(cls) -> dict[str, Any]:
    hints = typing.get_type_hints(cls)
    return {f.name: hints.get(f.name, Any) for f in dataclasses.fields(cls)}


def _unknown(key: str, known: list[str], where: str) -> ConfigError:
    close = difflib.get_close_matches(key, known, n=1)
    hint = f"; did you mean '{close[0]}'?" if close else f"; known keys: {', '.join(sorted(known))}"
    return ConfigError(f"unknown config key '{where}{key}'{hint}")


def _coerce(value: Any, tp: Any, key: str) -> Any:
    origin = typing.get_origin(tp)
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        if isinstance(value, dict):
            return from_dict(tp, value, prefix=key + ".")
        if not isinstance(value, tp):
            raise _not_a_section(key, value, tp)
        return value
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
    try:
        return cls(**kwargs)
    except FieldError as exc:
        raise exc.within(prefix) from None


def split_override(item: str) -> tuple[str, str]:
    """``"a.b = value"`` -> (``"a.b"``, ``" value"``): the dotted key (stripped) and the raw
    value text of one ``--set`` string."""
    if "=" not in item:
        raise ConfigError(f"override '{item}' must look like key=value (param=--set)")
    key, raw = item.split("=", 1)
    return key.strip(), raw


def parse_value(raw: str):
    """The value of a ``key=value`` string: JSON when it parses (``3``, ``0.5``, ``true``,
    ``[1,2]``), else the text itself (``--set`` overrides and ``-o`` reader options alike)."""
    try:
        return json.loads(raw)
    except json.JSONDecodeError:
        return raw


def apply_overrides(cfg: T, overrides: list[str] | tuple[str, ...]) -> T:
    """Apply ``a.b=value`` strings to a (nested, frozen) dataclass; values as :func:`parse_value`."""
    for item in overrides:
        key, raw = split_override(item)
        cfg = _set_path(cfg, key.split("."), parse_value(raw), "")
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
    try:
        return dataclasses.replace(cfg, **{head: new})
    except FieldError as exc:
        raise exc.within(prefix) from None


# ----------------------------------------------------------------------------- declared ranges
_BOUNDS = "gsffkit.bounds"  # the field-metadata key


@dataclass(frozen=True)
class Bounds:
    """The allowed range of a numeric setting: a finite number within every limit given
    (``ge`` >=, ``gt`` >, ``le`` <=, ``lt`` <). None passes (an optional setting left unset);
    a tuple passes when each of its values does."""

    ge: float | None = None
    gt: float | None = None
    le: float | None = None
    lt: float | None = None

    def allows(self, v: Any) -> bool:
        return (self.ge is None or v >= self.ge) and (self.gt is None or v > self.gt) \
            and (self.le is None or v <= self.le) and (self.lt is None or v < self.lt)

    def describe(self) -> str:
        """``>= 0``, ``in (0, 1]``, ...; empty when only finiteness is asked for."""
        lo = f"[{_num(self.ge)}" if self.ge is not None else f"({_num(self.gt)}" if self.gt is not None else ""
        hi = f"{_num(self.le)}]" if self.le is not None else f"{_num(self.lt)})" if self.lt is not None else ""
        if lo and hi:
            return f"in {lo}, {hi}"
        if lo:
            return (">= " if lo[0] == "[" else "> ") + lo[1:]
        if hi:
            return ("<= " if hi[-1] == "]" else "< ") + hi[:-1]
        return ""


def _num(v: float) -> str:
    return str(int(v)) if float(v).is_integer() else repr(v)


def bounds(*, ge: float | None = None, gt: float | None = None, le: float | None = None,
           lt: float | None = None) -> dict[str, Bounds]:
    """Field metadata declaring a setting's range: ``field(default=0.5, metadata=bounds(ge=0, le=1))``."""
    return {_BOUNDS: Bounds(ge=ge, gt=gt, le=le, lt=lt)}


def bounds_of(f: dataclasses.Field) -> Bounds | None:
    """The range declared on dataclass field ``f``, None when it declares none."""
    return f.metadata.get(_BOUNDS)


def bounded(default: Any, *, ge: float | None = None, gt: float | None = None, le: float | None = None,
            lt: float | None = None) -> Any:
    """A dataclass field with its default and its range, the usual spelling of :func:`bounds`:
    ``iterations: int = bounded(150, ge=0)``."""
    return field(default=default, metadata=bounds(ge=ge, gt=gt, le=le, lt=lt))


class FieldError(ConfigError):
    """A config value outside what its field allows. ``name`` is the key (dotted below a nested
    config: ``mapping.iterations``); :meth:`within` re-states it under a parent key or a path."""

    def __init__(self, name: str, value: Any, problem: str, path: Any = None):
        self.name, self.value, self.problem, self.path = name, value, problem, path
        shown = value.item() if isinstance(value, numbers.Number) and hasattr(value, "item") else value  # numpy
        super().__init__(f"{name}={shown!r} {problem.format(name=name)}{where(path, param=name)}")

    def within(self, prefix: str = "", path: Any = None) -> "FieldError":
        """The same error with ``prefix`` before the key and ``path`` (when given) as its where."""
        return FieldError(prefix + self.name, self.value, self.problem, self.path if path is None else path)


def check_fields(cfg: Any, prefix: str = "") -> None:
    """Raise :class:`FieldError` for the first field of the dataclass ``cfg`` outside its declared
    :class:`Bounds`, or a nested config field (``SlamConfig.mapping``) holding anything but that
    config. Config dataclasses call it in ``__post_init__``; ``prefix`` goes before every key."""
    for name, rule, section in _checks(type(cfg)):
        value = getattr(cfg, name)
        if section is not None:
            if not isinstance(value, section):
                raise _not_a_section(prefix + name, value, section)
            continue
        values = value if isinstance(value, (tuple, list)) else (value,)
        for v in values:
            if v is None or (_is_finite(v) and rule.allows(v)):
                continue
            kind = "" if _is_finite(v) else "a finite number " if _is_number(v) else "a number "
            each = "have every value" if values is value else "be"
            raise FieldError(prefix + name, value, f"must {each} {kind}{rule.describe()}".rstrip())


def _is_number(v: Any) -> bool:
    return isinstance(v, numbers.Real) and not isinstance(v, bool)


def _is_finite(v: Any) -> bool:
    return _is_number(v) and (isinstance(v, numbers.Integral) or math.isfinite(v))


@functools.cache
def _checks(cls) -> tuple[tuple[str, Bounds | None, type | None], ...]:
    """(name, bounds, nested config class) of every field of ``cls`` that has something to check."""
    types = _field_types(cls)
    out = []
    for f in dataclasses.fields(cls):
        tp = types[f.name]
        if isinstance(tp, type) and dataclasses.is_dataclass(tp):
            out.append((f.name, None, tp))
        elif bounds_of(f) is not None:
            out.append((f.name, bounds_of(f), None))
    return tuple(out)


def _not_a_section(name: str, value: Any, tp: type) -> FieldError:
    first = dataclasses.fields(tp)[0].name
    return FieldError(name, value, f"is not a value: {{name}} is a group of settings ({tp.__name__}); "
                                   f"set one of them, e.g. {{name}}.{first}=...")
