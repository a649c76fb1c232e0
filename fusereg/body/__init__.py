"""Parametric body models behind one protocol, chosen by name from :data:`BODY_MODELS`.

A body model turns a phenotype and a pose into a :class:`~fusereg.shapes.TriangleMesh` of a fixed
topology, and names the :data:`~fusereg.landmarks.HUMAN_LANDMARKS` on it. Importing this package
is cheap: the model itself (torch, the model data) loads when it is first created.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Protocol

import numpy as np

from fusereg.body.anny_model import PHENOTYPE_RANGES, AnnyBody, random_body
from fusereg.errors import ConfigError
from fusereg.landmarks import Landmarks
from fusereg.shapes import TriangleMesh

__all__ = ["BodyModel", "AnnyBody", "random_body", "PHENOTYPE_RANGES", "BODY_MODELS", "create_body"]


class BodyModel(Protocol):
    """What every body model provides."""

    def generate(
        self,
        phenotype: Mapping[str, float] | None = None,
        pose: Mapping[str, np.ndarray] | None = None,
        seed: int = 0,
        name: str | None = None,
    ) -> TriangleMesh: ...

    def landmarks(self, mesh: TriangleMesh | None = None) -> Landmarks: ...


#: name -> body model class
BODY_MODELS: dict[str, type] = {"anny": AnnyBody}


def create_body(name: str = "anny", **kwargs) -> BodyModel:
    """The body model registered as ``name``, built with ``kwargs``."""
    if name not in BODY_MODELS:
        raise ConfigError(f"body model {name!r} unknown; allowed: {sorted(BODY_MODELS)}")
    return BODY_MODELS[name](**kwargs)
