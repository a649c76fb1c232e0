"""Correspondence quality metrics. Lower is better unless said otherwise.

Notation: a map sends source point i to target point ``pred[i]``; its true image is ``gt[i]``;
``Y`` are the target's points (M, 3).

- Euclidean error:  e_i = ||Y[pred_i] - Y[gt_i]|| / D_E, with D_E = max_{a,b} ||Y_a - Y_b|| the
  target's largest pairwise Euclidean distance (exact: the pair lies on the convex hull).
- Geodesic error:   g_i = d_geo(pred_i, gt_i) / D_G, with D_G the target's geodesic diameter
  (see :func:`fusereg.geodesics.geodesic_diameter`).
- Dirichlet energy: E = mean_{(i,j) in edges} ||Y[pred_i] - Y[pred_j]||^2 / mean ||X_i - X_j||^2
  over the source's edges (mesh edges, or a k-NN graph on clouds), X the source's points. A map
  that preserves local lengths scores about 1; scattered, noisy maps score far more.
- Coverage:         |{pred_i}| / M, the share of target points hit (higher is better; 1 for a
  bijection, small when the map collapses onto a few points).
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "max_pairwise_distance",
    "euclidean_errors",
    "GeodesicDistanceTable",
    "geodesic_errors",
    "dirichlet_energy",
    "coverage",
    "shape_edges",
]


def max_pairwise_distance(points: np.ndarray) -> float:
    """Largest Euclidean distance between two of ``points`` (N, 3): exact, via the convex hull."""
    from scipy.spatial import ConvexHull, QhullError
    from scipy.spatial.distance import pdist

    points = np.asarray(points, dtype=np.float64)
    try:
        hull = points[ConvexHull(points).vertices]
    except QhullError:  # flat or degenerate input: every point is a candidate
        hull = points
    if len(hull) <= 20000:
        return float(pdist(hull).max()) if len(hull) > 1 else 0.0
    # Points all on a sphere are all hull vertices: the same maximum in row blocks of bounded
    # memory (about 160 MB), instead of one n^2 / 2 table.
    from scipy.spatial.distance import cdist

    block = max(1, 20_000_000 // len(hull))
    return float(max(cdist(hull[i : i + block], hull[i:]).max() for i in range(0, len(hull), block)))


def euclidean_errors(pred, gt, target_points: np.ndarray, normalizer: float | None = None) -> np.ndarray:
    """(n,) per-point Euclidean errors e_i (see module doc); ``normalizer`` defaults to D_E."""
    pred, gt = np.asarray(pred), np.asarray(gt)
    norm = max_pairwise_distance(target_points) if normalizer is None else normalizer
    return np.linalg.norm(target_points[pred] - target_points[gt], axis=1) / norm


class GeodesicDistanceTable:
    """Rows of the target's geodesic distance matrix, solved on demand and kept (float32).

    Reuse one table for every map into the same target: each source row costs one heat solve.
    """

    def __init__(self, solver):
        self.solver = solver
        self._rows: dict[int, np.ndarray] = {}

    def rows(self, sources: np.ndarray) -> np.ndarray:
        """(len(sources), M) distances from each source index."""
        out = np.empty((len(sources), self.solver.n), dtype=np.float32)
        for k, s in enumerate(np.asarray(sources).tolist()):
            row = self._rows.get(s)
            if row is None:
                row = self._rows[s] = self.solver.distance(s).astype(np.float32)
            out[k] = row
        return out


def geodesic_errors(pred, gt, table: GeodesicDistanceTable, diameter: float) -> np.ndarray:
    """(n,) per-point geodesic errors g_i = d_geo(pred_i, gt_i) / diameter."""
    pred, gt = np.asarray(pred), np.asarray(gt)
    out = np.empty(len(gt))
    uniq, inv = np.unique(gt, return_inverse=True)
    for start in range(0, len(uniq), 512):  # bounded memory: 512 rows at a time
        block = uniq[start : start + 512]
        rows = table.rows(block)
        sel = np.nonzero((inv >= start) & (inv < start + len(block)))[0]
        out[sel] = rows[inv[sel] - start, pred[sel]]
    return out / diameter


def shape_edges(shape, k: int = 8) -> np.ndarray:
    """(E, 2) unique undirected edges: mesh edges, or a k-nearest-neighbour graph on clouds."""
    faces = getattr(shape, "faces", None)
    if faces is not None:
        e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    else:
        from scipy.spatial import cKDTree

        _, nn = cKDTree(shape.points).query(shape.points, k=k + 1)
        e = np.stack([np.repeat(np.arange(len(nn)), k), nn[:, 1:].ravel()], axis=1)
    e = np.sort(e, axis=1)
    return np.unique(e[e[:, 0] != e[:, 1]], axis=0)


def dirichlet_energy(pred, source_shape, target_points: np.ndarray, edges: np.ndarray | None = None) -> float:
    """Dirichlet energy of the map (see module doc); about 1 for a smooth, length-preserving map."""
    edges = shape_edges(source_shape) if edges is None else edges
    x = source_shape.points
    mapped = target_points[np.asarray(pred)]
    num = np.mean(np.sum((mapped[edges[:, 0]] - mapped[edges[:, 1]]) ** 2, axis=1))
    den = np.mean(np.sum((x[edges[:, 0]] - x[edges[:, 1]]) ** 2, axis=1))
    return float(num / den)


def coverage(pred, n_target: int) -> float:
    """Share of the ``n_target`` target points that the map hits (higher is better)."""
    return len(np.unique(np.asarray(pred))) / n_target
