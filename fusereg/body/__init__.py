"""Parametric body models behind one interface (:class:`ParametricBody`), chosen by name.

``create_body("anny")`` (the default, nothing to download) or ``create_body("smplx",
model_path=DIR)`` with the user's SMPL-X files. A body model turns a shape vector and a pose into
a skinned :class:`~fusereg.shapes.TriangleMesh` of a fixed topology, and names the
:data:`~fusereg.landmarks.format.HUMAN_LANDMARKS` on it. Importing this package is cheap: the model
itself (torch, the model data) loads when it is first created.
"""

from __future__ import annotations

import functools

from fusereg.body.anny_model import PHENOTYPE_RANGES, AnnyBody, random_body, standing_body
from fusereg.body.model import NAMED_POSES, BodyOutput, BodyParams, ParametricBody
from fusereg.body.poses import HARD_POSES, hard_body, hard_pose
from fusereg.errors import ConfigError

__all__ = [
    "ParametricBody",
    "BodyParams",
    "BodyOutput",
    "NAMED_POSES",
    "AnnyBody",
    "random_body",
    "standing_body",
    "PHENOTYPE_RANGES",
    "HARD_POSES",
    "hard_body",
    "hard_pose",
    "BODY_MODELS",
    "create_body",
]


def _smplx(**kwargs):
    from fusereg.body.smplx_model import SMPLXBody  # lazy: imports smplx

    return SMPLXBody(**kwargs)


#: name -> body model factory
BODY_MODELS = {"anny": AnnyBody, "smplx": _smplx}


@functools.cache
def _create(name: str, items: tuple) -> ParametricBody:
    return BODY_MODELS[name](**dict(items))


def create_body(name: str = "anny", **kwargs) -> ParametricBody:
    """The body model registered as ``name``, built with ``kwargs`` (once per process and arguments).

    ``anny`` takes ``device``; ``smplx`` takes ``model_path`` (the SMPL-X model file or its folder),
    ``gender`` and ``device``.
    """
    if name not in BODY_MODELS:
        raise ConfigError(f"body model {name!r} unknown; allowed: {sorted(BODY_MODELS)}")
    return _create(name, tuple(sorted(kwargs.items())))
