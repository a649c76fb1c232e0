"""Trained flows on disk, keyed by everything they depend on, so every path shares them.

:func:`load_or_train_flow` is the one way a shape gets its flow (``fusereg match``, ``bench
match`` and the pipeline's ``train_flow`` stage): from :class:`FlowCache` under :func:`flow_key`,
else trained by :meth:`ShapeFlow.train` on the shape's GFE and stored. ``gfe`` is a
:class:`fusereg.embedding.GeodesicEmbedding` (duck-typed here, so this package stays free of
geometry imports).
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

from fusereg.errors import CheckpointError
from fusereg.flow.config import ArchConfig, TrainConfig
from fusereg.flow.shape_flow import ShapeFlow

__all__ = ["FlowCache", "flow_key", "load_or_train_flow", "default_cache_dir"]

log = logging.getLogger(__name__)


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


def flow_key(shape, gfe, arch: ArchConfig, train: TrainConfig, init: ShapeFlow | None = None) -> str:
    """Cache key of the flow :func:`load_or_train_flow` trains, from what it is trained on: the
    shape's surface or volume (its training points are sampled there), the GFE coordinates the flow carries,
    the architecture, the training settings with their seed (not the device), the flow it
    fine-tunes (``init``) and the package version. Not file names, landmarks or the orientation
    channel: whatever of them matters is in the GFE values."""
    from fusereg import __version__

    h = hashlib.sha256()
    h.update(np.ascontiguousarray(shape.points, dtype=np.float64).tobytes())
    for cells in (getattr(shape, "faces", None), getattr(shape, "tets", None)):  # a mesh's triangles, a volume's tets
        if cells is not None:
            h.update(np.ascontiguousarray(cells, dtype=np.int64).tobytes())
    h.update(np.ascontiguousarray(gfe.values[:, : len(gfe.spec.landmarks)], dtype=np.float64).tobytes())
    if init is not None:
        for value in init.model.state_dict().values():
            h.update(value.detach().cpu().numpy().tobytes())
        h.update(init.mean.numpy().tobytes() + init.std.numpy().tobytes())
    train_settings = {k: v for k, v in dataclasses.asdict(train).items() if k != "device"}
    h.update(json.dumps({"arch": dataclasses.asdict(arch), "train": train_settings, "version": __version__}, sort_keys=True).encode())
    return h.hexdigest()[:24]


def _train(shape, gfe, arch: ArchConfig, train: TrainConfig, show_progress: bool, init: ShapeFlow | None) -> ShapeFlow:
    """``shape``'s flow on its GFE at ``train.pool_size`` seeded surface samples (fine-tuning
    ``init`` when given). Flows carry the geodesic coordinates only; extra channels (orientation)
    ride along at match time (see :mod:`fusereg.correspondence.maps`)."""
    name = getattr(shape, "name", "shape")
    samples = shape.sample(train.pool_size, np.random.default_rng(train.seed))
    meta = {"embedding": gfe.spec.to_dict(), "shape": name, "points": len(shape.points), "gfe_scale": gfe.scale}
    data = gfe.at(samples)[:, : len(gfe.spec.landmarks)]
    return ShapeFlow.train(data, arch, train, meta, show_progress, desc=name, init=init)


def load_or_train_flow(
    shape,
    gfe,
    arch: ArchConfig,
    train: TrainConfig,
    cache: FlowCache | None = None,
    show_progress: bool = True,
    init: ShapeFlow | None = None,
) -> tuple[ShapeFlow, bool, float]:
    """The shape's flow from ``cache`` under :func:`flow_key`, else trained by
    training on ``shape``'s GFE at ``train.pool_size`` seeded surface samples (fine-tuning ``init``
    when given), stored there. ``cache`` None: always train, store nothing.

    Returns (flow, whether it came from the cache, seconds spent training: 0 when cached).
    """
    key = flow_key(shape, gfe, arch, train, init) if cache is not None else None
    flow = cache.load(key) if cache is not None else None
    if flow is not None:
        return flow, True, 0.0
    t0 = time.perf_counter()
    flow = _train(shape, gfe, arch, train, show_progress, init)
    train_s = time.perf_counter() - t0
    if cache is not None:
        cache.save(key, flow)
    return flow, False, train_s
