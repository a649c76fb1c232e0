"""Typed configs from plain data: build frozen dataclasses from dicts, checking keys and types.

Files are read with safe loaders only (JSON, or YAML through ``yaml.safe_load``).
"""

from __future__ import annotations

import dataclasses
import typing
from collections.abc import Collection, Iterable
from pathlib import Path

from fusereg.errors import ConfigError

__all__ = ["apply_overrides", "build_dataclass", "coerce_value", "load_config_file"]


def coerce_value(value, typ, where: str):
    """``value`` checked against the type hint ``typ`` (ints are numbers for a float, and a YAML
    string like "1e-3" too; True is not 1); ConfigError naming ``where`` otherwise."""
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
        return tuple(coerce_value(v, inner, f"{where}[{i}]") if inner is not Ellipsis else v for i, v in enumerate(value))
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
    kwargs = {k: coerce_value(v, hints[k], f"{where}.{k}") for k, v in data.items()}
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


def apply_overrides(data: dict, overrides: Iterable[str | dict], nodes: Collection[str] = ()) -> dict:
    """``data`` (not modified) with ``KEY.PATH=VALUE`` items set on top, in order.

    The one reader of ``--set``, for FuseConfig sections (``train.steps=500``) and graph settings
    alike. A value is parsed as YAML (numbers, booleans, lists); an item may also be a mapping of
    typed values, set leaf by leaf as if each were a string item. With ``nodes`` (a graph's node
    names), a key starting with a node sets that node only: ``NODE.PARAM=V`` is ``nodes.NODE.PARAM``.
    Types are checked where the result is built (:func:`build_dataclass`, the graph's params).
    """
    import copy

    data = copy.deepcopy(data)
    usage = "NODE.PARAM=VALUE or PARAM=VALUE" if nodes else "key.path=value"
    for item in overrides:
        for keys, value in _override_items(item, usage):
            if keys[0] in nodes:
                if len(keys) < 2:
                    raise ConfigError(f"--set {item!r}: {keys[0]!r} is a node; name its parameter (NODE.PARAM=VALUE)")
                keys = ["nodes", *keys]
            _set_path(data, keys, value, item)
    return data


def _override_items(item, usage: str):
    """(keys, value) pairs of one override: a ``KEY.PATH=VALUE`` string or a mapping's leaves."""
    if isinstance(item, dict):
        return list(_leaves(item, []))
    import yaml

    key, sep, raw = item.partition("=")
    keys = key.split(".")
    if not sep or not all(keys):
        raise ConfigError(f"--set {item!r}: expected {usage}")
    try:
        return [(keys, yaml.safe_load(raw))]
    except yaml.YAMLError as exc:
        raise ConfigError(f"--set {item!r}: cannot parse the value ({exc})") from None


def _leaves(mapping: dict, keys: list):
    for key, value in mapping.items():
        if isinstance(value, dict) and value:
            yield from _leaves(value, [*keys, key])
        else:
            yield [*keys, key], value


def _set_path(data: dict, keys: list, value, item) -> None:
    node = data
    for key in keys[:-1]:
        node = node.setdefault(key, {})
        if not isinstance(node, dict):
            raise ConfigError(f"--set {item!r}: {key!r} is not a section")
    node[keys[-1]] = value
