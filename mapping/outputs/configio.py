"""Reading and writing nested configuration dataclasses as plain dicts and YAML.

Each stage has its own config dataclass (see docs/ARCHITECTURE.md); a run's root config composes
them. :func:`from_dict` builds a dataclass tree from a mapping, refusing unknown keys and wrong
types with a one-line :class:`~mapping.core.errors.ConfigError`; :func:`to_dict` goes the other way.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

import yaml

from mapping.core.errors import ConfigError
from mapping.core.fileio import atomic_write, read_yaml_mapping

T = TypeVar("T")


def to_dict(config: Any) -> Any:
    """A dataclass tree as nested dicts of plain Python values (tuples become lists)."""
    if dataclasses.is_dataclass(config) and not isinstance(config, type):
        return {f.name: to_dict(getattr(config, f.name)) for f in dataclasses.fields(config)}
    if isinstance(config, (list, tuple)):
        return [to_dict(v) for v in config]
    if isinstance(config, dict):
        return {k: to_dict(v) for k, v in config.items()}
    if hasattr(config, "item") and callable(config.item):  # numpy scalars
        return config.item()
    return config


def _coerce(value: Any, hint: Any, where: str) -> Any:
    origin = typing.get_origin(hint)
    if dataclasses.is_dataclass(hint):
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a mapping of options, got {value!r}")
        return from_dict(hint, value, where)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(hint)
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(value, arg, where)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(errors[0] if errors else f"{where}: invalid value {value!r}")
    if origin is typing.Literal:
        if value not in typing.get_args(hint):
            allowed = ", ".join(map(str, typing.get_args(hint)))
            raise ConfigError(f"{where}: must be one of {allowed}, got {value!r}")
        return value
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        return origin(value)
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected a whole number, got {value!r}")
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {value!r}")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    return value


def from_dict(cls: type[T], data: dict[str, Any], where: str = "config") -> T:
    """Build dataclass ``cls`` from a mapping; missing keys keep their defaults.

    Raises
    ------
    ConfigError
        On an unknown key, a value of the wrong type, or a value the dataclass rejects.
    """
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls) if f.init}
    unknown = set(data) - names
    if unknown:
        raise ConfigError(f"{where}: unknown option {sorted(unknown)[0]!r}; known: {', '.join(sorted(names))}")
    kwargs = {k: _coerce(v, hints[k], f"{where}.{k}") for k, v in data.items()}
    try:
        return cls(**kwargs)
    except ConfigError:
        raise
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: {exc}") from None


def merge(base: dict[str, Any], override: dict[str, Any]) -> dict[str, Any]:
    """Recursively merge ``override`` into a copy of ``base``."""
    out = dict(base)
    for key, value in override.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = merge(out[key], value)
        else:
            out[key] = value
    return out


def read_yaml_config(path: str | Path) -> dict[str, Any]:
    """Read a YAML config file as a dict.

    Raises
    ------
    ConfigError
        When the file is missing, does not parse, or is not a mapping.
    """
    return read_yaml_mapping(
        path, ConfigError, "config YAML", "sections such as simulation: and mapper:", empty_ok=True
    )


def write_yaml_config(path: str | Path, config: Any) -> None:
    """Write a dataclass tree (or dict) as YAML, atomically."""
    with atomic_write(path) as fh:
        yaml.safe_dump(to_dict(config), fh, sort_keys=False)
