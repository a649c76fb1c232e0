"""Scan -> template correspondence: every scan point lands on a point of the template's surface.

The map itself is FUSE (or the KNN baseline) into the template's embedding space, by the
transports of :data:`fusereg.correspondence.maps.TRANSPORTS`; what this module adds is the landing.
A transported embedding ``y`` lands on the template *surface*, not only on a vertex: its nearest
template vertex in embedding space gives candidate triangles (those around that vertex), each
triangle is a flat triangle in embedding space (its corners' GFE values), and ``y`` is projected
onto the closest one. The barycentric coordinates of that projection place the point on the
template mesh.

Confidence per point: ``exp(-(d / s)^2 / 2)`` with ``d`` the embedding distance from ``y`` to its
landing and ``s = 2 x median(d)``; typical points score about 0.9, points that land far from
any template embedding (outliers, parts the template lacks) near 0.

:func:`refine_template_map` refines such a map on the scan's and the template's eigenfunctions
(:mod:`fusereg.correspondence.refine`; the scan's point-cloud Laplacian, the template's cotangent
one): each scan point then lands on its refined template vertex, its confidence from the spectral
distance to it by the same formula, and the method is named ``<method>_<refiner>``.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from fusereg.correspondence.maps import FLOW_MATCHERS, TRANSPORTS, Embedded, EmbeddingIndex
from fusereg.errors import ConfigError
from fusereg.flow.config import ODEConfig
from fusereg.shapes import TriangleMesh, surface_points
from fusereg.tolerances import DEGENERATE_GRAM, TINY

__all__ = ["TemplateCorrespondence", "land_on_surface", "match_to_template", "refine_template_map", "METHODS"]

#: The methods that carry scan points into the template's embedding space point by point.
METHODS = tuple(TRANSPORTS)


@dataclasses.dataclass(frozen=True, eq=False)
class TemplateCorrespondence:
    """Where each scan point lands on the template.

    Attributes:
        triangle: (N,) template triangle index.
        barycentric: (N, 3) weights of that triangle's corners (non-negative, sum 1).
        points: (N, 3) the template surface points (template units).
        vertex: (N,) the nearest template vertex to each landing point.
        distance: (N,) embedding distance from the transported point to its landing (lower is
            closer).
        confidence: (N,) in [0, 1], higher is surer (see module doc; 0 only by underflow, far off).
        method: "fuse" or "knn", with the refiner's name appended when refined (``fuse_zoomout_gfe``).
        seconds: wall time of the map and the landing.
    """

    triangle: np.ndarray
    barycentric: np.ndarray
    points: np.ndarray
    vertex: np.ndarray
    distance: np.ndarray
    confidence: np.ndarray
    method: str
    seconds: float


def _project(q: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Closest points of triangles (a, b, c) to q, all (n, D): (barycentric (n, 3), squared distance (n,))."""
    e1, e2, r = b - a, c - a, q - a
    d11, d12, d22 = (e1 * e1).sum(1), (e1 * e2).sum(1), (e2 * e2).sum(1)
    r1, r2 = (r * e1).sum(1), (r * e2).sum(1)
    det = d11 * d22 - d12**2
    det = np.where(np.abs(det) < DEGENERATE_GRAM, DEGENERATE_GRAM, det)
    u = (d22 * r1 - d12 * r2) / det
    v = (d11 * r2 - d12 * r1) / det
    best_w = np.stack([1 - u - v, u, v], axis=1)
    inside = (u >= 0) & (v >= 0) & (u + v <= 1)
    best_w[~inside] = np.inf
    best_d = np.where(inside, ((a + u[:, None] * e1 + v[:, None] * e2 - q) ** 2).sum(1), np.inf)
    # Outside the triangle, the closest point lies on an edge.
    for i, j, p, s in ((0, 1, a, e1), (0, 2, a, e2), (1, 2, b, c - b)):
        t = np.clip(((q - p) * s).sum(1) / np.maximum((s * s).sum(1), DEGENERATE_GRAM), 0, 1)
        d = ((p + t[:, None] * s - q) ** 2).sum(1)
        w = np.zeros((len(q), 3))
        w[:, i], w[:, j] = 1 - t, t
        better = ~inside & (d < best_d)
        best_d[better], best_w[better] = d[better], w[better]
    return best_w, best_d


def land_on_surface(y: np.ndarray, template: TriangleMesh, template_gfe: np.ndarray, index: EmbeddingIndex | None = None) -> tuple:
    """Land embedding points ``y`` (N, D) on the template (module doc).

    Returns (triangle (N,), barycentric (N, 3), distance (N,)).
    """
    faces = template.faces
    _, nearest = (index or EmbeddingIndex(template_gfe)).query(y)
    # Triangles around each vertex, padded to the largest valence with the first one.
    order = np.argsort(faces.ravel(), kind="stable")
    owner = (order // 3).astype(np.int64)
    counts = np.bincount(faces.ravel(), minlength=len(template.vertices))
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    width = int(counts.max())
    k = np.arange(width)
    ring = owner[starts[:, None] + np.minimum(k[None, :], counts[:, None] - 1)]  # (V, width)
    cand = ring[nearest]  # (N, width)
    n = len(y)
    tri = cand.ravel()
    q = np.repeat(y, width, axis=0)
    g = template_gfe[faces[tri]]  # (N*width, 3, D)
    w, d2 = _project(q, g[:, 0], g[:, 1], g[:, 2])
    d2 = d2.reshape(n, width)
    pick = np.argmin(d2, axis=1)
    rows = np.arange(n)
    triangle = cand[rows, pick]
    bary = w.reshape(n, width, 3)[rows, pick]
    return triangle, bary, np.sqrt(d2[rows, pick])


def match_to_template(
    scan_gfe: np.ndarray,
    template_gfe: np.ndarray,
    template: TriangleMesh,
    scan_flow=None,
    template_flow=None,
    method: str = "fuse",
    ode: ODEConfig = ODEConfig(),
) -> TemplateCorrespondence:
    """Map scan points to the template's surface: FUSE (both flows needed) or KNN on the GFE
    (``method``: one of :data:`METHODS`)."""
    if method not in METHODS:
        raise ConfigError(f"template correspondence method {method!r}; allowed: {', '.join(METHODS)}")
    t0 = time.perf_counter()
    if len(template_gfe) != len(template.vertices):
        raise ConfigError(f"template embedding has {len(template_gfe)} rows, the template {len(template.vertices)} vertices")
    if method in FLOW_MATCHERS and (scan_flow is None or template_flow is None):
        raise ConfigError(f"template correspondence {method!r} needs the scan's and the template's flows")
    scan = Embedded(np.asarray(scan_gfe, dtype=np.float64), scan_flow, "scan")
    y = TRANSPORTS[method](scan, Embedded(template_gfe, template_flow, "template"), ode)
    if y.shape[1] != template_gfe.shape[1]:
        raise ConfigError(f"scan and template embeddings differ in dimension ({y.shape[1]} vs {template_gfe.shape[1]})")
    triangle, bary, dist = land_on_surface(y, template, template_gfe)
    points = surface_points(template.vertices, template.faces, triangle, bary)
    corners = template.faces[triangle]
    gaps = np.linalg.norm(template.vertices[corners] - points[:, None, :], axis=2)
    vertex = corners[np.arange(len(corners)), np.argmin(gaps, axis=1)]
    return TemplateCorrespondence(triangle, bary, points, vertex, dist, _confidence(dist), method, time.perf_counter() - t0)


def _confidence(distance: np.ndarray) -> np.ndarray:
    s = 2.0 * max(float(np.median(distance)), TINY)
    return np.exp(-0.5 * (distance / s) ** 2)


def refine_template_map(
    corr: TemplateCorrespondence,
    scan,
    template: TriangleMesh,
    scan_gfe: np.ndarray,
    template_gfe: np.ndarray,
    spec=None,
    cache=None,
) -> TemplateCorrespondence:
    """``corr`` refined as ``spec`` (a :class:`~fusereg.correspondence.refine.RefineSpec`) says,
    from its nearest vertices: each scan point lands on its refined template vertex (module doc).
    Bases come from ``cache`` (a :class:`~fusereg.correspondence.spectral.SpectralCache`; None:
    computed, not stored). ``spec`` None or "none": ``corr`` as it is."""
    from fusereg.correspondence.maps import Correspondence
    from fusereg.correspondence.refine import refine_between

    if spec is None or not spec.enabled:
        return corr
    t0 = time.perf_counter()
    start = Correspondence(corr.vertex, corr.distance, corr.method, corr.seconds)
    refined, _ = refine_between(start, scan, template, spec, source_gfe=scan_gfe, target_gfe=template_gfe, cache=cache)
    vertex = refined.target_index
    triangle, corner = _a_triangle_of(template.faces, vertex)
    bary = np.zeros((len(vertex), 3))
    bary[np.arange(len(vertex)), corner] = 1.0
    seconds = corr.seconds + time.perf_counter() - t0
    return TemplateCorrespondence(triangle, bary, template.vertices[vertex], vertex, refined.distance, _confidence(refined.distance), refined.method, seconds)


def _a_triangle_of(faces: np.ndarray, vertex: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each vertex, one triangle that has it and the vertex's corner (0, 1, 2) in it."""
    flat = faces.ravel()
    first = np.full(int(flat.max()) + 1, -1, dtype=np.int64)
    first[flat[::-1]] = np.arange(len(flat) - 1, -1, -1)  # the first occurrence wins
    slot = first[vertex]
    if np.any(slot < 0):
        raise ConfigError("refined template vertices outside every triangle (the template has unreferenced vertices)")
    return slot // 3, slot % 3
