"""Geodesic distances by the heat method (potpourri3d), on meshes and on point clouds.

:class:`HeatGeodesicSolver` factorizes the shape's operators once; every distance query after that
is two sparse back-substitutions, so all landmarks (or many metric queries) share one setup.
"""

from __future__ import annotations

import logging

import numpy as np

from fusereg.errors import ShapeError
from fusereg.shapes import PointCloud, TriangleMesh

__all__ = ["HeatGeodesicSolver", "geodesic_distances", "geodesic_diameter"]

log = logging.getLogger(__name__)


class HeatGeodesicSolver:
    """Heat-method geodesic distances on a :class:`TriangleMesh` or a :class:`PointCloud`.

    Args:
        shape: the mesh or cloud.
        t_coef: diffusion time as a multiple of the squared mean edge length (potpourri3d's
            ``t_coef``); larger is smoother and more robust to noise, smaller is more exact.
        robust: on meshes, use the intrinsic Delaunay / tufted-cover Laplacian, which tolerates
            non-manifold and badly shaped triangles.
    """

    def __init__(self, shape: TriangleMesh | PointCloud, t_coef: float = 1.0, robust: bool = True):
        import potpourri3d as pp3d  # lazy: compiled extension

        if not isinstance(shape, (TriangleMesh, PointCloud)):
            raise TypeError(f"no geodesic solver for {type(shape).__name__}; expected a TriangleMesh or PointCloud")
        self.shape = shape
        self.n = len(shape.points)
        if isinstance(shape, TriangleMesh):
            _require_connected(shape)
            self._solver = pp3d.MeshHeatMethodDistanceSolver(shape.vertices, shape.faces, t_coef, robust)
        else:
            self._solver = pp3d.PointCloudHeatSolver(shape.points, t_coef)

    def distance(self, source: int) -> np.ndarray:
        """(N,) distances from one point index, in the shape's units."""
        if not 0 <= int(source) < self.n:
            raise IndexError(f"source index {source} out of range [0, {self.n})")
        d = np.asarray(self._solver.compute_distance(int(source)), dtype=np.float64)
        if not np.isfinite(d).all():
            raise ShapeError(
                f"{self.shape.name}: geodesic distances from point {source} are not finite "
                "(disconnected pieces or degenerate geometry)"
            )
        return d

    def distances(self, sources) -> np.ndarray:
        """(N, L) distances from each of L point indices."""
        return np.stack([self.distance(s) for s in np.asarray(sources).ravel()], axis=1)


def _require_connected(mesh: TriangleMesh) -> None:
    """Refuse meshes in several pieces: the heat method returns finite but meaningless distances
    across pieces, which would silently corrupt every embedding."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    f = mesh.faces
    used = np.unique(f)
    rows = np.concatenate([f[:, 0], f[:, 1], f[:, 2]])
    cols = np.concatenate([f[:, 1], f[:, 2], f[:, 0]])
    graph = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(mesh.points.shape[0],) * 2)
    _, labels = connected_components(graph, directed=False)
    sizes = np.bincount(labels[used])
    pieces = int((sizes > 0).sum())
    unused = len(mesh.points) - len(used)
    if pieces > 1 or unused:
        detail = f"{pieces} disconnected pieces (sizes {sorted(sizes[sizes > 0].tolist(), reverse=True)[:5]})" if pieces > 1 else ""
        if unused:
            detail += (", " if detail else "") + f"{unused} vertices in no triangle"
        raise ShapeError(
            f"{mesh.name}: mesh has {detail}; geodesics need one connected surface "
            "(keep the largest piece, e.g. trimesh's mesh.split(only_watertight=False), or load it as a point cloud)"
        )


def geodesic_distances(shape, sources, t_coef: float = 1.0) -> np.ndarray:
    """One-off (N, L) geodesic distances from ``sources``; use the solver for repeated queries."""
    return HeatGeodesicSolver(shape, t_coef).distances(sources)


def geodesic_diameter(solver: HeatGeodesicSolver, sweeps: int = 4, start: int = 0) -> float:
    """Geodesic diameter by iterated farthest-point sweeps (``sweeps`` distance solves).

    Starting from ``start``, jump to the farthest point and repeat; the largest distance seen is a
    lower bound on the diameter that is tight on elongated shapes such as bodies, at the cost of a
    few solves instead of an N x N matrix.
    """
    best, src = 0.0, int(start)
    for _ in range(max(1, sweeps)):
        d = solver.distance(src)
        far = int(np.argmax(d))
        best = max(best, float(d[far]))
        src = far
    return best
