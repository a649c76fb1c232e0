"""The stage registry: names -> plain functions, with their ports and parameters read from the signature.

A stage is any function written to one convention, so that it stays a plain function that
knows nothing of graphs:

- positional-or-keyword arguments are its **inputs**, typed with a kind's class (see
  :mod:`fusereg.pipeline.kinds`); ``X | None = None`` marks an optional input;
- keyword-only arguments (after ``*``) are its **parameters**, each with a default, typed as
  ``int``, ``float``, ``str``, ``bool``, ``tuple[...]`` or a frozen config dataclass;
- the return annotation gives the **outputs**: one value, or ``tuple[A, B]`` for several, named
  by the registration.

``register_stage(name, function, outputs)`` adds one; the built-in stages are registered lazily
from :mod:`fusereg.stages`.
"""

from __future__ import annotations

import dataclasses
import importlib
import inspect
import typing
from collections.abc import Callable

from fusereg.errors import ConfigError

__all__ = ["Port", "Param", "StageSpec", "register_stage", "get_stage", "stage_names"]


@dataclasses.dataclass(frozen=True)
class Port:
    """One input or output of a stage.

    Attributes:
        name: the argument (input) or output name.
        classes: the Python classes it takes or gives.
        kind: the kind's name (how the value is stored).
        optional: inputs only: may be left unconnected (the function gets None).
    """

    name: str
    classes: tuple[type, ...]
    kind: str
    optional: bool = False

    @property
    def type_name(self) -> str:
        names = " | ".join(c.__name__ for c in self.classes)
        return f"{names} | None" if self.optional else names


@dataclasses.dataclass(frozen=True)
class Param:
    """One parameter of a stage: its type and default."""

    name: str
    type: object
    default: object

    @property
    def type_name(self) -> str:
        if typing.get_origin(self.type) is typing.Literal:
            return "one of " + "|".join(map(str, typing.get_args(self.type)))
        if typing.get_origin(self.type) is not None:
            return str(self.type).replace("typing.", "")
        return getattr(self.type, "__name__", str(self.type))


@dataclasses.dataclass(frozen=True)
class StageSpec:
    """A registered stage.

    Attributes:
        name: its registry name.
        function: the plain function.
        inputs, params, outputs: read from the signature (see module doc).
        version: bump to invalidate cached results when the function's meaning changes.
    """

    name: str
    function: Callable
    inputs: tuple[Port, ...]
    params: tuple[Param, ...]
    outputs: tuple[Port, ...]
    version: int = 1

    @property
    def doc(self) -> str:
        """First line of the function's docstring."""
        return (inspect.getdoc(self.function) or "").split("\n")[0]

    def input(self, name: str) -> Port | None:
        return next((p for p in self.inputs if p.name == name), None)

    def output(self, name: str) -> Port | None:
        return next((p for p in self.outputs if p.name == name), None)

    def param(self, name: str) -> Param | None:
        return next((p for p in self.params if p.name == name), None)


def _port(stage: str, name: str, annotation, where: str) -> Port:
    from fusereg.pipeline.kinds import kind_of, port_types

    classes, optional = port_types(annotation)
    kind = kind_of(classes)
    if kind is None:
        raise ConfigError(f"stage {stage!r}: {where} {name!r} has type {annotation!r}, which no value kind covers")
    return Port(name, classes, kind.name, optional)


def spec_from_function(name: str, function: Callable, outputs: tuple[str, ...], version: int = 1) -> StageSpec:
    """Read a stage's ports and parameters from ``function``'s signature (see module doc)."""
    hints = typing.get_type_hints(function)
    inputs, params = [], []
    for arg in inspect.signature(function).parameters.values():
        if arg.name not in hints:
            raise ConfigError(f"stage {name!r}: argument {arg.name!r} has no type annotation")
        if arg.kind is inspect.Parameter.KEYWORD_ONLY:
            if arg.default is inspect.Parameter.empty:
                raise ConfigError(f"stage {name!r}: parameter {arg.name!r} needs a default")
            params.append(Param(arg.name, hints[arg.name], arg.default))
        elif arg.kind is inspect.Parameter.POSITIONAL_OR_KEYWORD:
            port = _port(name, arg.name, hints[arg.name], "input")
            if port.optional and arg.default is not None:
                raise ConfigError(f"stage {name!r}: optional input {arg.name!r} must default to None")
            inputs.append(port)
        else:
            raise ConfigError(f"stage {name!r}: *args/**kwargs are not allowed in a stage")
    ret = hints.get("return")
    ret_types = typing.get_args(ret) if typing.get_origin(ret) is tuple else (ret,)
    if len(ret_types) != len(outputs):
        raise ConfigError(f"stage {name!r}: returns {len(ret_types)} value(s) but names {len(outputs)} output(s) {outputs}")
    outs = tuple(_port(name, o, t, "output") for o, t in zip(outputs, ret_types))
    return StageSpec(name, function, tuple(inputs), tuple(params), outs, version)


_STAGES: dict[str, StageSpec] = {}
_BUILTINS_LOADED = False


def register_stage(name: str, function: Callable, outputs: tuple[str, ...] | str = ("out",), version: int = 1) -> StageSpec:
    """Register ``function`` as stage ``name`` (replacing any stage of that name)."""
    if isinstance(outputs, str):
        outputs = (outputs,)
    spec = spec_from_function(name, function, tuple(outputs), version)
    _STAGES[name] = spec
    return spec


def _load_builtins() -> None:
    global _BUILTINS_LOADED
    if not _BUILTINS_LOADED:
        _BUILTINS_LOADED = True
        module = importlib.import_module("fusereg.stages")
        for name, (function, outputs, version) in module.STAGES.items():
            _STAGES.setdefault(name, spec_from_function(name, function, outputs, version))


def get_stage(name: str) -> StageSpec:
    """The stage registered as ``name``; ConfigError listing the known ones otherwise."""
    _load_builtins()
    if name not in _STAGES:
        raise ConfigError(f"unknown stage {name!r}; registered: {', '.join(sorted(_STAGES))}")
    return _STAGES[name]


def stage_names() -> list[str]:
    _load_builtins()
    return sorted(_STAGES)
