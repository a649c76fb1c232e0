"""Typed configs from plain data: build frozen dataclasses from dicts, checking keys and types.

Files are read with safe loaders only (JSON, or YAML through a strict ``yaml.SafeLoader``: plain
data, no key given twice in one mapping, no aliases). Integers lie within ±:data:`INT_LIMIT`, and
values echoed in messages are cut to :data:`SHOWN_CHARS` characters.
"""

from __future__ import annotations

import dataclasses
import functools
import typing
from collections.abc import Collection, Iterable
from pathlib import Path

from fusereg.errors import ConfigError

__all__ = ["apply_overrides", "build_dataclass", "coerce_value", "load_config_file", "shown", "INT_LIMIT", "SHOWN_CHARS"]

#: Largest magnitude of an integer setting: more than any count, size or step number fusereg
#: takes, and any 32-bit seed; beyond it a value overflows in numpy or torch only after work.
INT_LIMIT = 2**32 - 1

#: Longest echo of a value in an error message (a mistyped list or a whole file can be huge).
SHOWN_CHARS = 80


def shown(value) -> str:
    """``repr(value)``, cut to :data:`SHOWN_CHARS` characters with "…"."""
    text = repr(value)
    return text if len(text) <= SHOWN_CHARS else text[: SHOWN_CHARS - 1] + "…"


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
        raise ConfigError(f"{where}: expected a number, got {type(value).__name__} {shown(value)}")
    if typ in (int, str, bool):
        if type(value) is not typ:
            raise ConfigError(f"{where}: expected {typ.__name__}, got {type(value).__name__} {shown(value)}")
        if typ is int and abs(value) > INT_LIMIT:
            raise ConfigError(f"{where}: {value} is out of range; integers in settings lie within ±{INT_LIMIT}")
        return value
    if origin is typing.Literal:
        allowed = typing.get_args(typ)
        if not any(value == a and type(value) is type(a) for a in allowed):  # True is not 1
            raise ConfigError(f"{where}: {shown(value)} is not allowed; allowed: {', '.join(map(repr, allowed))}")
        return value
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {type(value).__name__} {shown(value)}")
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
    """A JSON or YAML file holding one mapping; ConfigError naming the file (and the line) on a
    parse error, a key given twice in one mapping, a YAML alias or tag."""
    from fusereg.io import require_file

    path = require_file(path, "config file")
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a text file (YAML or JSON expected)") from None
    if path.suffix.lower() == ".json":
        data = _json_mapping(text, path)
    else:
        data = _yaml_value(text, str(path))
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level")
    return data


def _json_mapping(text: str, path: Path):
    import json

    def unique(pairs):
        keys = [k for k, _ in pairs]
        twice = next((k for i, k in enumerate(keys) if k in keys[:i]), None)
        if twice is not None:
            raise ConfigError(f"{path}: key {twice!r} given twice in one mapping (only the last would count); remove one")
        return dict(pairs)

    try:
        return json.loads(text, object_pairs_hook=unique)
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{path}: cannot parse ({exc})") from None


@functools.lru_cache(maxsize=None)
def _strict_loader():
    """A ``yaml.SafeLoader`` that refuses a key given twice in one mapping (YAML keeps the last
    without a word) and aliases (they expand without limit: a billion-laughs file is a few lines)."""
    import yaml

    class StrictLoader(yaml.SafeLoader):
        def compose_node(self, parent, index):
            if self.check_event(yaml.AliasEvent):
                event = self.peek_event()
                raise _Refused(event.start_mark, f"YAML aliases (*{event.anchor}) are not allowed in settings files; write the value out")
            return super().compose_node(parent, index)

        def construct_mapping(self, node, deep=False):
            seen = []  # a list: YAML keys may be unhashable (SafeLoader refuses those itself)
            for key_node, _ in node.value:
                key = self.construct_object(key_node, deep=True)
                if key in seen:
                    raise _Refused(key_node.start_mark, f"key {shown(key)} given twice in one mapping (only the last would count); remove one")
                seen.append(key)
            return super().construct_mapping(node, deep)

    return StrictLoader


class _Refused(Exception):
    def __init__(self, mark, message: str):
        super().__init__(f"line {mark.line + 1}: {message}")


def _yaml_value(text: str, where: str, failed: str = "cannot parse"):
    """``text`` parsed as plain YAML data by the strict loader; ConfigError naming ``where`` in
    one line (PyYAML's messages span several, with the offending text)."""
    import yaml

    try:
        return yaml.load(text, Loader=_strict_loader())  # noqa: S506 (a SafeLoader)
    except _Refused as exc:
        raise ConfigError(f"{where}: {exc}") from None
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        line = f"line {mark.line + 1}: " if mark is not None else ""
        problem = " ".join(str(exc.problem or exc.context or "invalid YAML").split())
        if "constructor for the tag" in problem:
            problem += "; settings files hold plain data only"
        raise ConfigError(f"{where}: {failed} ({line}{problem})") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{where}: {failed} ({' '.join(str(exc).split())})") from None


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

    key, sep, raw = item.partition("=")
    keys = key.split(".")
    if not sep or not all(keys):
        raise ConfigError(f"--set {item!r}: expected {usage}")
    return [(keys, _yaml_value(raw, f"--set {shown(item)}", "cannot parse the value"))]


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
