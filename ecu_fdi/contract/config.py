"""Typed, strict loading of TOML tables into frozen dataclasses.

Configuration is data (``docs/architecture.md#configuration-as-data``): every file is
validated on load, and a typo, an unknown key, a missing key or a wrong type is a
:class:`ConfigError` that names the file, the key and the problem. Both packages use this
module (``plant_sim`` for vehicle parameters and scenarios, ``ecu_fdi`` for its
calibration).
"""

from __future__ import annotations

import dataclasses
import tomllib
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

from ecu_fdi.contract.errors import ConfigError

T = TypeVar("T")


def read_toml(path: str | Path) -> dict[str, Any]:
    """Parse a TOML file; syntax errors name the file and the line."""
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"{path}: file not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: invalid TOML: {exc}") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror}") from None


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", str(tp))


def _convert(value: Any, tp: Any, where: str) -> Any:
    """Check ``value`` against the annotation ``tp`` and convert it (ints to floats, lists to tuples)."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        options = typing.get_args(tp)
        if value is None and type(None) in options:
            return None
        errors = []
        for option in options:
            if option is type(None):
                continue
            try:
                return _convert(value, option, where)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(errors[0] if len(errors) == 1 else _msg(where, f"expected {tp}, got {value!r}"))
    if origin is typing.Literal:
        allowed = typing.get_args(tp)
        if value not in allowed:
            raise ConfigError(_msg(where, f"expected one of {', '.join(map(repr, allowed))}, got {value!r}"))
        return value
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, list | tuple):
            raise ConfigError(_msg(where, f"expected an array, got {type(value).__name__} {value!r}"))
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(v, args[0], f"{where}[{i}]") for i, v in enumerate(value))
        if len(args) != len(value):
            raise ConfigError(_msg(where, f"expected an array of {len(args)} values, got {len(value)}"))
        return tuple(_convert(v, a, f"{where}[{i}]") for i, (a, v) in enumerate(zip(args, value, strict=True)))
    if origin is dict:
        key_t, val_t = typing.get_args(tp)
        if not isinstance(value, dict):
            raise ConfigError(_msg(where, f"expected a table, got {type(value).__name__}"))
        return {_convert(k, key_t, where): _convert(v, val_t, f"{where}.{k}") for k, v in value.items()}
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(_msg(where, f"expected a table, got {type(value).__name__} {value!r}"))
        return from_table(tp, value, where)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(_msg(where, f"expected a number, got {type(value).__name__} {value!r}"))
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(_msg(where, f"expected an integer, got {type(value).__name__} {value!r}"))
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(_msg(where, f"expected true or false, got {value!r}"))
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(_msg(where, f"expected a string, got {type(value).__name__} {value!r}"))
        return value
    if tp is Any:
        return value
    raise TypeError(f"config.from_table: unsupported annotation {_type_name(tp)} at {where}")


def from_table(cls: type[T], table: dict[str, Any], where: str) -> T:
    """Build dataclass ``cls`` from a TOML table, strictly.

    ``where`` is the dotted key path of the table (``""`` at the top), prefixed to messages. Fields with defaults may
    be omitted; unknown keys are errors. After conversion, a ``validate(self, where)``
    method of ``cls``, if present, checks ranges and relations.
    """
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(table) - set(fields))
    if unknown:
        raise ConfigError(_msg(where, f"unknown key {unknown[0]!r} (expected one of: {', '.join(fields)})"))
    kwargs = {}
    for name, field in fields.items():
        if name in table:
            kwargs[name] = _convert(table[name], hints[name], f"{where}.{name}" if where else name)
        elif field.default is dataclasses.MISSING and field.default_factory is dataclasses.MISSING:
            raise ConfigError(_msg(where, f"missing key {name!r}"))
    obj = cls(**kwargs)
    validate = getattr(obj, "validate", None)
    if validate is not None:
        validate(where)
    return obj


def require(cond: bool, where: str, message: str) -> None:
    """Raise ConfigError ``where: message`` unless ``cond``."""
    if not cond:
        raise ConfigError(_msg(where, message))


def _msg(where: str, text: str) -> str:
    return f"{where}: {text}" if where else text


def load_file(cls: type[T], path: str | Path) -> T:
    """Read a TOML file into dataclass ``cls``; messages read ``PATH: key: problem``."""
    table = read_toml(path)  # names the file itself
    try:
        return from_table(cls, table, "")
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None


# -- writing ------------------------------------------------------------------------------


def to_table(obj: Any) -> dict[str, Any]:
    """A dataclass as the table :func:`from_table` reads back (``None`` fields are left out)."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if value is None or not f.init:
            continue
        if dataclasses.is_dataclass(value):
            out[f.name] = to_table(value)
        elif isinstance(value, tuple):
            out[f.name] = list(value)
        else:
            out[f.name] = value
    return out


def _toml_value(value: Any, where: str) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if value != value or value in (float("inf"), float("-inf")):
            raise ValueError(f"{where}: TOML has no {value!r} for a calibration value")
        return repr(value)  # shortest repr: reads back as the same float
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v, where) for v in value) + "]"
    raise TypeError(f"{where}: cannot write {type(value).__name__} as TOML")


def dump_toml(table: dict[str, Any], header: str = "") -> str:
    """TOML text of a nested table of scalars, arrays and tables (what the calibrations hold).

    Floats are written with ``repr`` so that the file reads back to the same floats bit for
    bit; ``header`` lines are written as comments first.
    """
    lines = [f"# {line}".rstrip() for line in header.splitlines()]

    def emit(t: dict[str, Any], path: str) -> None:
        scalars = {k: v for k, v in t.items() if not isinstance(v, dict)}
        tables = {k: v for k, v in t.items() if isinstance(v, dict)}
        if path and (scalars or not tables):
            lines.append("")
            lines.append(f"[{path}]")
        for k, v in scalars.items():
            lines.append(f"{k} = {_toml_value(v, f'{path}.{k}' if path else k)}")
        for k, v in tables.items():
            emit(v, f"{path}.{k}" if path else k)

    emit(table, "")
    return "\n".join(lines).lstrip("\n") + "\n"
