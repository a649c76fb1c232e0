"""Per-shape flows: velocity network, flow-matching training, ODE solvers, saved and cached flows.

The public names below are resolved on first access (PEP 562), so importing this package, or
:mod:`fusereg.flow.config`, :mod:`fusereg.flow.shape_flow` and :mod:`fusereg.flow.cache`, does not import torch; the modules
that need it (model, solver, train) load when one of their names is used.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from fusereg.flow.cache import FlowCache, load_or_train_flow
    from fusereg.flow.config import COUPLINGS, ArchConfig, ODEConfig, TrainConfig
    from fusereg.flow.model import VelocityMLP
    from fusereg.flow.shape_flow import ShapeFlow
    from fusereg.flow.solver import STEPPERS, integrate
    from fusereg.flow.train import TIME_SAMPLERS, train_velocity

__all__ = [
    "ArchConfig",
    "VelocityMLP",
    "ODEConfig",
    "ShapeFlow",
    "FlowCache",
    "load_or_train_flow",
    "STEPPERS",
    "integrate",
    "COUPLINGS",
    "TIME_SAMPLERS",
    "TrainConfig",
    "train_velocity",
]

#: public name -> submodule that defines it (the torch-free one where there is a choice)
_LAZY = {
    "ArchConfig": "config",
    "ODEConfig": "config",
    "TrainConfig": "config",
    "COUPLINGS": "config",
    "ShapeFlow": "shape_flow",
    "FlowCache": "cache",
    "load_or_train_flow": "cache",
    "VelocityMLP": "model",
    "STEPPERS": "solver",
    "integrate": "solver",
    "TIME_SAMPLERS": "train",
    "train_velocity": "train",
}
_SUBMODULES = ("cache", "config", "model", "shape_flow", "solver", "train")


def __getattr__(name: str):
    if name in _LAZY:
        value = getattr(importlib.import_module(f"{__name__}.{_LAZY[name]}"), name)
    elif name in _SUBMODULES:  # ``fusereg.flow.train`` worked after a bare ``import fusereg.flow``
        value = importlib.import_module(f"{__name__}.{name}")
    else:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__) | set(_SUBMODULES))
