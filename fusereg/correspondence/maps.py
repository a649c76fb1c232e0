"""Point-to-point maps between two embedded shapes: FUSE and its baselines.

- ``fuse``: the composed map. Source embeddings go back to the anchor by the source's inverse flow,
  then forward to the target by the target's flow; each lands on its nearest target point in the
  target's embedding space. Embedding coordinates beyond the flow's dimension (the orientation
  channel, see :mod:`fusereg.embedding`) are pose-invariant labels, not distributions to
  transport: they are carried through unchanged and take part in the nearest-neighbour search.
- ``fuse_anchor``: both shapes go back to the anchor; nearest neighbour there.
- ``knn``: nearest neighbour between the raw embeddings (no flows).
- ``ot``: entropic optimal transport (Sinkhorn) between the raw embeddings with the squared
  embedding distance as the cost; each source point goes to its heaviest target in the plan.

Every matcher has one signature, ``(source, target, ode, index) -> Correspondence`` (a matcher
ignores what it does not use), and :data:`MATCHERS` names them: the CLI, the pipeline stages and
the benchmarks all pick a matcher there. ``fuse`` and ``knn`` are a nearest-neighbour search in
the target's embedding space after carrying the source there (:data:`TRANSPORTS`), which is also
what lands scan points on a template's surface (:mod:`fusereg.correspondence.template`).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable

import numpy as np

from fusereg.errors import ConfigError
from fusereg.flow.config import ODEConfig
from fusereg.flow.shape_flow import ShapeFlow

__all__ = [
    "Embedded",
    "Correspondence",
    "EmbeddingIndex",
    "match",
    "match_anchor",
    "match_knn",
    "match_ot",
    "fuse_transport",
    "Matcher",
    "MATCHERS",
    "FLOW_MATCHERS",
    "TRANSPORTS",
    "OT_MAX_POINTS",
    "matcher",
    "needs_flows",
]

#: Largest shape the dense OT baseline accepts (its plan is N x M floats).
OT_MAX_POINTS = 8000


@dataclasses.dataclass(frozen=True, eq=False)
class Embedded:
    """One shape as the matchers see it.

    Attributes:
        gfe: (N, L) embedding at the shape's points.
        flow: its trained flow (needed by the FUSE matchers only).
        name: for messages.
    """

    gfe: np.ndarray
    flow: ShapeFlow | None = None
    name: str = "shape"


@dataclasses.dataclass(frozen=True)
class Correspondence:
    """A map from every source point to a target point.

    Attributes:
        target_index: (N_source,) index of the matched target point.
        distance: (N_source,) distance to that match in the space where it was found (lower means
            a closer, more confident match).
        method: which matcher made it.
        seconds: wall time of the map (flows and nearest neighbours; not training).
    """

    target_index: np.ndarray
    distance: np.ndarray
    method: str
    seconds: float


class EmbeddingIndex:
    """A KD-tree over a shape's embedding, built once and queried by many maps."""

    def __init__(self, values: np.ndarray):
        from scipy.spatial import cKDTree

        self.values = np.asarray(values, dtype=np.float64)
        self._tree = cKDTree(self.values)

    def query(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(distance, index) of the nearest indexed point for each row of x (n, L)."""
        d, i = self._tree.query(np.asarray(x, dtype=np.float64), workers=-1)
        return d, i.astype(np.int64)


def _need_flow(e: Embedded, method: str) -> ShapeFlow:
    if e.flow is None:
        raise ConfigError(f"{method}: shape {e.name!r} has no trained flow")
    if e.flow.dim > e.gfe.shape[1]:
        raise ConfigError(f"{method}: flow of {e.name!r} has dimension {e.flow.dim}, embedding only {e.gfe.shape[1]}")
    return e.flow


def _check_dims(source: Embedded, target: Embedded) -> None:
    if source.gfe.shape[1] != target.gfe.shape[1]:
        raise ConfigError(
            f"embeddings differ in dimension: {source.name!r} has {source.gfe.shape[1]}, {target.name!r} has {target.gfe.shape[1]}"
        )


def fuse_transport(source: Embedded, target: Embedded, ode: ODEConfig = ODEConfig()) -> np.ndarray:
    """FUSE's composed map into the target's embedding space, (N_source, L):
    ``target.flow.forward(source.flow.inverse(x))`` on the flows' coordinates; the coordinates
    beyond them (the orientation channel) are carried over unchanged."""
    k = _need_flow(source, "fuse").dim
    if _need_flow(target, "fuse").dim != k:
        raise ConfigError(f"fuse: flows of {source.name!r} and {target.name!r} differ in dimension")
    y = target.flow.forward(source.flow.inverse(source.gfe[:, :k], ode), ode)
    return np.hstack([y, source.gfe[:, k:]])


def _raw(source: Embedded, target: Embedded, ode: ODEConfig = ODEConfig()) -> np.ndarray:
    """The source's embedding as it is (the KNN baseline compares raw embeddings)."""
    return source.gfe


#: name -> where each source point goes in the target's embedding space (N_source, L), for the
#: matchers that are a nearest-neighbour search there; the template landing uses these too.
TRANSPORTS: dict[str, Callable[[Embedded, Embedded, ODEConfig], np.ndarray]] = {"fuse": fuse_transport, "knn": _raw}


def _nearest(method: str, source: Embedded, target: Embedded, ode: ODEConfig, index: EmbeddingIndex | None) -> Correspondence:
    _check_dims(source, target)
    t0 = time.perf_counter()
    y = TRANSPORTS[method](source, target, ode)
    d, i = (index or EmbeddingIndex(target.gfe)).query(y)
    return Correspondence(i, d, method, time.perf_counter() - t0)


def match(source: Embedded, target: Embedded, ode: ODEConfig = ODEConfig(), index: EmbeddingIndex | None = None) -> Correspondence:
    """FUSE: :func:`fuse_transport`, then the nearest target point (``index``: target's, prebuilt)."""
    return _nearest("fuse", source, target, ode, index)


def match_anchor(source: Embedded, target: Embedded, ode: ODEConfig = ODEConfig(), index: EmbeddingIndex | None = None) -> Correspondence:
    """FUSE in the anchor: both shapes inverted to the Gaussian, nearest neighbour there (the
    target's embedding ``index`` cannot serve: the search is in the anchor)."""
    _check_dims(source, target)
    t0 = time.perf_counter()
    k = _need_flow(source, "fuse_anchor").dim
    zs = source.flow.inverse(source.gfe[:, :k], ode)
    zt = _need_flow(target, "fuse_anchor").inverse(target.gfe[:, :k], ode)
    d, i = EmbeddingIndex(np.hstack([zt, target.gfe[:, k:]])).query(np.hstack([zs, source.gfe[:, k:]]))
    return Correspondence(i, d, "fuse_anchor", time.perf_counter() - t0)


def match_knn(source: Embedded, target: Embedded, ode: ODEConfig = ODEConfig(), index: EmbeddingIndex | None = None) -> Correspondence:
    """Baseline: nearest target point in the raw embedding (no flows, ``ode`` unused)."""
    return _nearest("knn", source, target, ode, index)


def match_ot(
    source: Embedded,
    target: Embedded,
    ode: ODEConfig = ODEConfig(),
    index: EmbeddingIndex | None = None,
    *,
    reg: float = 0.05,
    max_iter: int = 300,
    max_points: int = OT_MAX_POINTS,
) -> Correspondence:
    """Baseline: entropic OT between the embeddings, uniform weights, squared-distance cost
    (no flows and no nearest-neighbour search: ``ode`` and ``index`` unused).

    ``reg`` is the entropic regularization relative to the mean cost (the cost matrix is divided by
    its mean, so ``reg`` is dimensionless). Each source point maps to its heaviest target in the
    plan. Smaller ``reg`` is sharper and more accurate but needs the log-domain solver (used below
    0.04), which is 20-70x slower. Dense: memory grows as N x M, so shapes above ``max_points`` are
    refused.
    """
    import ot  # lazy: POT
    import torch

    _check_dims(source, target)
    n, m = len(source.gfe), len(target.gfe)
    if max(n, m) > max_points:
        raise ConfigError(f"ot: {n} x {m} points exceed max_points={max_points} (dense plan)")
    t0 = time.perf_counter()
    xs = torch.as_tensor(source.gfe, dtype=torch.float32)
    xt = torch.as_tensor(target.gfe, dtype=torch.float32)
    cost = torch.cdist(xs, xt) ** 2
    cost = cost / cost.mean()
    a, b = torch.full((n,), 1.0 / n), torch.full((m,), 1.0 / m)
    method = "sinkhorn" if reg >= 0.04 else "sinkhorn_log"
    plan = ot.sinkhorn(a, b, cost, reg, method=method, numItermax=max_iter, stopThr=1e-5, warn=False)
    if not torch.isfinite(plan).all():  # underflow of exp(-cost / reg): redo in the log domain
        plan = ot.sinkhorn(a, b, cost, reg, method="sinkhorn_log", numItermax=max_iter, stopThr=1e-5, warn=False)
    i = torch.argmax(plan, dim=1).numpy().astype(np.int64)
    d = np.linalg.norm(source.gfe - target.gfe[i], axis=1)
    return Correspondence(i, d, "ot", time.perf_counter() - t0)


#: A matcher: ``(source, target, ode, index) -> Correspondence``.
Matcher = Callable[[Embedded, Embedded, ODEConfig, EmbeddingIndex | None], Correspondence]

#: name -> matcher: every place that names a matcher (CLI, stages, benchmarks) takes it from here.
MATCHERS: dict[str, Matcher] = {
    "fuse": match,
    "fuse_anchor": match_anchor,
    "knn": match_knn,
    "ot": match_ot,
}

#: The matchers that transport through the shapes' flows (the others need no training).
FLOW_MATCHERS = frozenset({"fuse", "fuse_anchor"})


def matcher(name: str, key: str = "method") -> Matcher:
    """The matcher called ``name``; ConfigError naming ``key`` and the allowed names otherwise."""
    if name not in MATCHERS:
        raise ConfigError(f"{key} = {name!r}; allowed: {', '.join(MATCHERS)}")
    return MATCHERS[name]


def needs_flows(methods) -> bool:
    """Whether any of these matcher names transports through flows (so the shapes need them)."""
    return any(m in FLOW_MATCHERS for m in methods)
