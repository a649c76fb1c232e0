"""The FUSE engine end to end for one shape: geodesics -> GFE -> flow (trained or cached).

:class:`FuseConfig` gathers every setting that changes a result; :func:`embed_shape` turns a
shape and its landmarks into an :class:`~fusereg.correspondence.Embedded` ready for matching, and
:class:`FlowCache` keeps trained flows on disk under :func:`flow_key`, a hash of everything they
depend on. This is FUSE's one path for a shape: ``fusereg match``, ``bench match`` and the
pipeline stages (:func:`load_or_train_flow`) train or load the same flow for the same inputs.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
import time
from pathlib import Path

import numpy as np

from fusereg.correspondence import Embedded
from fusereg.embedding import EmbeddingSpec, GeodesicEmbedding, compute_gfe
from fusereg.errors import CheckpointError
from fusereg.flow.config import ArchConfig, ODEConfig, TrainConfig
from fusereg.flow.shape_flow import ShapeFlow, train_flow
from fusereg.geodesics import HeatGeodesicSolver
from fusereg.landmarks import Landmarks

__all__ = ["FuseConfig", "FlowCache", "PreparedShape", "embed_shape", "flow_key", "train_shape_flow", "load_or_train_flow", "default_cache_dir"]

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class FuseConfig:
    """Everything that defines a FUSE result.

    Attributes:
        embedding: how the GFE is computed.
        arch: the velocity network.
        train: flow-matching training.
        ode: integration used by the maps.
    """

    embedding: EmbeddingSpec = dataclasses.field(default_factory=EmbeddingSpec)
    arch: ArchConfig = dataclasses.field(default_factory=ArchConfig)
    train: TrainConfig = dataclasses.field(default_factory=TrainConfig)
    ode: ODEConfig = dataclasses.field(default_factory=ODEConfig)

    def to_dict(self) -> dict:
        return {
            "embedding": self.embedding.to_dict(),
            "arch": dataclasses.asdict(self.arch),
            "train": dataclasses.asdict(self.train),
            "ode": dataclasses.asdict(self.ode),
        }

    @classmethod
    def from_dict(cls, d: dict) -> FuseConfig:
        """Build from plain data; unknown sections, keys or ill-typed values raise ConfigError."""
        from fusereg.config import build_dataclass
        from fusereg.errors import ConfigError

        sections = {"embedding": EmbeddingSpec, "arch": ArchConfig, "train": TrainConfig, "ode": ODEConfig}
        if not isinstance(d, dict):
            raise ConfigError(f"config: expected a mapping with sections {sorted(sections)}, got {type(d).__name__}")
        unknown = sorted(set(d) - set(sections))
        if unknown:
            raise ConfigError(f"config: unknown section(s) {unknown}; allowed: {sorted(sections)}")
        return cls(**{key: build_dataclass(typ, d.get(key) or {}, key) for key, typ in sections.items()})


def default_cache_dir() -> Path:
    """``$FUSEREG_CACHE_DIR``, else ``~/.cache/fusereg``."""
    return Path(os.environ.get("FUSEREG_CACHE_DIR", Path.home() / ".cache" / "fusereg"))


class FlowCache:
    """Trained flows on disk, one safetensors file per :func:`flow_key`.

    Each file records its key in its metadata (``cache_key``); a file whose recorded key is not
    the one it is stored under (copied or renamed by hand, or written before keys were recorded)
    is not trusted: :meth:`load` warns and returns None, so the flow is retrained.
    """

    def __init__(self, root: str | Path | None = None):
        self.root = Path(root) if root is not None else default_cache_dir() / "flows"

    def path(self, key: str) -> Path:
        return self.root / f"{key}.safetensors"

    def load(self, key: str) -> ShapeFlow | None:
        path = self.path(key)
        if not path.is_file():
            return None
        try:
            flow = ShapeFlow.load(path)
        except CheckpointError as exc:
            log.warning("ignoring unreadable cached flow (%s); it will be retrained", exc)
            return None
        # The key hashes everything the flow depends on, so the file's own key is the check.
        recorded = flow.meta.get("cache_key")
        if recorded != key:
            found = "records no key" if recorded is None else f"was stored for key {recorded}"
            shape, points = flow.meta.get("shape"), flow.meta.get("points", "?")
            log.warning("ignoring cached flow %s: it %s (shape %r, %s points), not for this file's key; it will be retrained", path, found, shape, points)
            return None
        return flow

    def save(self, key: str, flow: ShapeFlow) -> Path:
        flow.meta["cache_key"] = key  # checked by load
        return flow.save(self.path(key))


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


def flow_key(shape, gfe: GeodesicEmbedding, arch: ArchConfig, train: TrainConfig, init: ShapeFlow | None = None) -> str:
    """Cache key of the flow :func:`train_shape_flow` makes, from what it is trained on: the
    shape's surface (its training points are sampled there), the GFE coordinates the flow carries,
    the architecture, the training settings with their seed (not the device), the flow it
    fine-tunes (``init``) and the package version. Not file names, landmarks or the orientation
    channel: whatever of them matters is in the GFE values."""
    from fusereg import __version__

    h = hashlib.sha256()
    h.update(np.ascontiguousarray(shape.points, dtype=np.float64).tobytes())
    faces = getattr(shape, "faces", None)
    if faces is not None:
        h.update(np.ascontiguousarray(faces, dtype=np.int64).tobytes())
    h.update(np.ascontiguousarray(gfe.values[:, : len(gfe.spec.landmarks)], dtype=np.float64).tobytes())
    if init is not None:
        for value in init.model.state_dict().values():
            h.update(value.detach().cpu().numpy().tobytes())
        h.update(init.mean.numpy().tobytes() + init.std.numpy().tobytes())
    train_settings = {k: v for k, v in dataclasses.asdict(train).items() if k != "device"}
    h.update(json.dumps({"arch": dataclasses.asdict(arch), "train": train_settings, "version": __version__}, sort_keys=True).encode())
    return h.hexdigest()[:24]


def train_shape_flow(
    shape, gfe: GeodesicEmbedding, arch: ArchConfig, train: TrainConfig, show_progress: bool = True, init: ShapeFlow | None = None
) -> ShapeFlow:
    """Train ``shape``'s flow on its GFE at ``train.pool_size`` seeded surface samples
    (fine-tuning ``init`` when given, see :func:`fusereg.flow.shape_flow.train_flow`).

    Flows carry the geodesic coordinates only; extra channels (orientation) ride along at match
    time (see :mod:`fusereg.correspondence`).
    """
    name = getattr(shape, "name", "shape")
    samples = shape.sample(train.pool_size, np.random.default_rng(train.seed))
    meta = {"embedding": gfe.spec.to_dict(), "shape": name, "points": len(shape.points), "gfe_scale": gfe.scale}
    data = gfe.at(samples)[:, : len(gfe.spec.landmarks)]
    return train_flow(data, arch, train, meta, show_progress, desc=name, init=init)


def load_or_train_flow(
    shape,
    gfe: GeodesicEmbedding,
    arch: ArchConfig,
    train: TrainConfig,
    cache: FlowCache | None = None,
    show_progress: bool = True,
    init: ShapeFlow | None = None,
) -> tuple[ShapeFlow, bool, float]:
    """The shape's flow from ``cache`` under :func:`flow_key`, else trained by
    :func:`train_shape_flow` (and stored there). ``cache`` None: always train, store nothing.

    Returns (flow, whether it came from the cache, seconds spent training: 0 when cached).
    """
    key = flow_key(shape, gfe, arch, train, init) if cache is not None else None
    flow = cache.load(key) if cache is not None else None
    if flow is not None:
        return flow, True, 0.0
    t0 = time.perf_counter()
    flow = train_shape_flow(shape, gfe, arch, train, show_progress, init=init)
    train_s = time.perf_counter() - t0
    if cache is not None:
        cache.save(key, flow)
    return flow, False, train_s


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
