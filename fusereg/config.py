"""Typed configs from plain data: build frozen dataclasses from dicts, checking keys and types.

Files are read with safe loaders only (JSON, or YAML through ``yaml.safe_load``).
"""

from __future__ import annotations

import dataclasses
import typing
from pathlib import Path

from fusereg.errors import ConfigError

__all__ = ["build_dataclass", "load_config_file", "apply_overrides"]


def _coerce(value, typ, where: str):
    origin = typing.get_origin(typ)
    if typ is float:
        if isinstance(value, str):
            # YAML 1.1 reads 1e-3 (no dot) as a string; take it when it is a number.
            try:
                return float(value)
            except ValueError:
                pass
        elif isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        raise ConfigError(f"{where}: expected a number, got {type(value).__name__} {value!r}")
    if typ in (int, str, bool):
        if type(value) is not typ:
            raise ConfigError(f"{where}: expected {typ.__name__}, got {type(value).__name__} {value!r}")
        return value
    if origin is typing.Literal:
        allowed = typing.get_args(typ)
        if not any(value == a and type(value) is type(a) for a in allowed):  # True is not 1
            raise ConfigError(f"{where}: {value!r} is not allowed; allowed: {', '.join(map(repr, allowed))}")
        return value
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {type(value).__name__} {value!r}")
        (inner, *_) = typing.get_args(typ) or (object,)
        return tuple(_coerce(v, inner, f"{where}[{i}]") if inner is not Ellipsis else v for i, v in enumerate(value))
    return value


def build_dataclass(cls, data: dict, where: str):
    """``cls(**data)`` after checking that every key is a field and every value has its type."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a mapping, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - fields)
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {unknown}; allowed: {sorted(fields)}")
    kwargs = {k: _coerce(v, hints[k], f"{where}.{k}") for k, v in data.items()}
    try:
        return cls(**kwargs)
    except ConfigError as exc:
        raise ConfigError(f"{where}: {exc}") from None


def load_config_file(path: str | Path) -> dict:
    """A JSON or YAML file holding one mapping."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such config file")
    text = path.read_text()
    try:
        if path.suffix.lower() == ".json":
            import json

            data = json.loads(text)
        else:
            import yaml

            data = yaml.safe_load(text)
    except Exception as exc:  # parse errors of either loader
        raise ConfigError(f"{path}: cannot parse ({exc})") from None
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level")
    return data


def apply_overrides(data: dict, overrides: list[str]) -> dict:
    """Apply ``a.b.c=value`` strings (value parsed as YAML: numbers, booleans, lists)."""
    import copy

    import yaml

    data = copy.deepcopy(data)
    for item in overrides:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise ConfigError(f"--set {item!r}: expected key.path=value")
        node = data
        *parents, leaf = key.split(".")
        for p in parents:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ConfigError(f"--set {item!r}: {p!r} is not a section")
        node[leaf] = yaml.safe_load(raw)
    return data
