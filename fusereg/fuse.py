"""FUSE for one shape: the settings that define a result, and geodesics -> GFE -> flow.

:class:`FuseConfig` gathers every setting that changes a result; :func:`embed_shape` turns a
shape and its landmarks into a :class:`PreparedShape` (solver, GFE, flow from
:func:`fusereg.flow.cache.load_or_train_flow`) whose :attr:`~PreparedShape.embedded` is ready for
any matcher of :mod:`fusereg.correspondence.maps`.
"""

from __future__ import annotations

import dataclasses
import logging
import time

from fusereg.correspondence.maps import Embedded
from fusereg.correspondence.refine import RefineSpec
from fusereg.correspondence.verdict import VerdictConfig
from fusereg.embedding import EmbeddingSpec, GeodesicEmbedding, compute_gfe
from fusereg.flow.cache import FlowCache, load_or_train_flow
from fusereg.flow.config import ArchConfig, ODEConfig, TrainConfig
from fusereg.flow.shape_flow import ShapeFlow
from fusereg.geodesics import HeatGeodesicSolver
from fusereg.landmarks.format import Landmarks

__all__ = ["FuseConfig", "PreparedShape", "embed_shape"]

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class FuseConfig:
    """Everything that defines a FUSE result.

    Attributes:
        embedding: how the GFE is computed.
        arch: the velocity network.
        train: flow-matching training.
        ode: integration used by the maps.
        refine: the refinement after the map (``refine.method: none`` keeps the map as made).
        verdict: the limits of the map's verdict (:mod:`fusereg.correspondence.verdict`); they
            change the map's status, not the map.
    """

    embedding: EmbeddingSpec = dataclasses.field(default_factory=EmbeddingSpec)
    arch: ArchConfig = dataclasses.field(default_factory=ArchConfig)
    train: TrainConfig = dataclasses.field(default_factory=TrainConfig)
    ode: ODEConfig = dataclasses.field(default_factory=ODEConfig)
    refine: RefineSpec = dataclasses.field(default_factory=RefineSpec)
    verdict: VerdictConfig = dataclasses.field(default_factory=VerdictConfig)

    def to_dict(self) -> dict:
        return {
            "embedding": self.embedding.to_dict(),
            "arch": dataclasses.asdict(self.arch),
            "train": dataclasses.asdict(self.train),
            "ode": dataclasses.asdict(self.ode),
            "refine": dataclasses.asdict(self.refine),
            "verdict": dataclasses.asdict(self.verdict),
        }

    @classmethod
    def from_dict(cls, d: dict) -> FuseConfig:
        """Build from plain data; unknown sections, keys or ill-typed values raise ConfigError."""
        from fusereg.config import build_dataclass
        from fusereg.errors import ConfigError

        sections = {"embedding": EmbeddingSpec, "arch": ArchConfig, "train": TrainConfig, "ode": ODEConfig, "refine": RefineSpec, "verdict": VerdictConfig}
        if not isinstance(d, dict):
            raise ConfigError(f"config: expected a mapping with sections {sorted(sections)}, got {type(d).__name__}")
        unknown = sorted(set(d) - set(sections))
        if unknown:
            raise ConfigError(f"config: unknown section(s) {unknown}; allowed: {sorted(sections)}")
        return cls(**{key: build_dataclass(typ, d.get(key) or {}, key) for key, typ in sections.items()})


@dataclasses.dataclass(frozen=True, eq=False)
class PreparedShape:
    """A shape with its solver, embedding and flow, plus how long each took.

    Attributes:
        shape: the mesh or cloud.
        landmarks: its landmarks.
        solver: heat-method solver (reusable for metrics).
        gfe: its geodesic embedding.
        flow: its trained flow (None when made without one).
        geodesics_s: seconds for the factorization and the landmark solves.
        train_s: seconds spent training (0 when the flow came from the cache).
        cached: whether the flow came from the cache.
    """

    shape: object
    landmarks: Landmarks
    solver: HeatGeodesicSolver
    gfe: GeodesicEmbedding
    flow: ShapeFlow | None
    geodesics_s: float
    train_s: float
    cached: bool

    @property
    def embedded(self) -> Embedded:
        return Embedded(self.gfe.values, self.flow, getattr(self.shape, "name", "shape"))


def embed_shape(
    shape,
    landmarks: Landmarks,
    config: FuseConfig = FuseConfig(),
    cache: FlowCache | None = None,
    show_progress: bool = True,
    with_flow: bool = True,
) -> PreparedShape:
    """Geodesics, GFE and a flow for one shape; the flow is loaded from ``cache`` when present.

    ``with_flow=False`` stops after the embedding (``flow`` is None), for the flow-free baselines.
    """
    name = getattr(shape, "name", "shape")
    t0 = time.perf_counter()
    solver = config.embedding.solver(shape)
    gfe = compute_gfe(shape, landmarks, config.embedding, solver)
    geodesics_s = time.perf_counter() - t0

    if not with_flow:
        return PreparedShape(shape, landmarks, solver, gfe, None, geodesics_s, 0.0, False)
    flow, cached, train_s = load_or_train_flow(shape, gfe, config.arch, config.train, cache, show_progress)
    log.info("%s: geodesics %.2fs, flow %s", name, geodesics_s, "cached" if cached else f"trained in {train_s:.1f}s")
    return PreparedShape(shape, landmarks, solver, gfe, flow, geodesics_s, train_s, cached)
