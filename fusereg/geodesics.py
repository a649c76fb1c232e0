"""Geodesic distances by the heat method (potpourri3d), on meshes and on point clouds.

:class:`HeatGeodesicSolver` factorizes the shape's operators once; every distance query after that
is two sparse back-substitutions, so all landmarks (or many metric queries) share one setup.
:func:`shared_solver` keeps the last few solvers of the process, so the steps that need a shape's
geodesics one after the other (landmark detection, then the embedding) factorize it once.
"""

from __future__ import annotations

import hashlib
import logging
from collections import OrderedDict

import numpy as np

from fusereg.errors import ShapeError
from fusereg.geometry.differential import unit
from fusereg.shapes import PointCloud, TriangleMesh

__all__ = ["HeatGeodesicSolver", "filtered_local_triangulation", "geodesic_distances", "geodesic_diameter", "shared_solver"]

log = logging.getLogger(__name__)


class HeatGeodesicSolver:
    """Heat-method geodesic distances on a :class:`TriangleMesh` or a :class:`PointCloud`.

    Args:
        shape: the mesh or cloud.
        t_coef: diffusion time as a multiple of the squared mean edge length (potpourri3d's
            ``t_coef``); larger is smoother and more robust to noise, smaller is more exact.
        robust: on meshes, use the intrinsic Delaunay / tufted-cover Laplacian, which tolerates
            non-manifold and badly shaped triangles.
        cloud_normal_angle: on point clouds with normals, two neighbours whose normals differ by
            more than this many degrees are not joined (180: no filter). potpourri3d's cloud
            solver joins every point to its nearest neighbours, so surfaces that touch (a hand
            on a thigh, legs together) become one and geodesics jump across; their normals point
            at each other, which this filter detects. The cloud is then solved as the union of
            its filtered local triangulations (potpourri3d's own construction) with the robust
            mesh solver.
    """

    def __init__(self, shape: TriangleMesh | PointCloud, t_coef: float = 1.0, robust: bool = True, cloud_normal_angle: float = 180.0):
        import potpourri3d as pp3d  # lazy: compiled extension

        if not isinstance(shape, (TriangleMesh, PointCloud)):
            raise TypeError(f"no geodesic solver for {type(shape).__name__}; expected a TriangleMesh or PointCloud")
        self.shape = shape
        self.n = len(shape.points)
        #: (F, 3) the triangles the distances travel over (the mesh's, or the cloud's filtered
        #: local triangulation); None for potpourri3d's own cloud solver.
        self.faces: np.ndarray | None = None
        if isinstance(shape, TriangleMesh):
            _require_connected(shape)
            self.faces = shape.faces
            self._solver = pp3d.MeshHeatMethodDistanceSolver(shape.vertices, shape.faces, t_coef, robust)
        elif shape.normals is not None and cloud_normal_angle < 180.0:
            self.faces = filtered_local_triangulation(shape.points, shape.normals, cloud_normal_angle, shape.name)
            self._solver = pp3d.MeshHeatMethodDistanceSolver(shape.points, self.faces, t_coef, True)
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


#: Solvers :func:`shared_solver` keeps alive: a scan's and its template's (each holds a sparse
#: factorization, tens of MB for a large scan).
SHARED_SOLVERS = 2
_shared: OrderedDict[str, HeatGeodesicSolver] = OrderedDict()


def shared_solver(shape, t_coef: float = 1.0, robust: bool = True, cloud_normal_angle: float = 180.0) -> HeatGeodesicSolver:
    """The :class:`HeatGeodesicSolver` for ``shape`` and these settings (on a volume, a
    :class:`~fusereg.volume.geodesics.TetHeatGeodesicSolver`), built once and reused
    while it is among the last :data:`SHARED_SOLVERS` asked for. The key is the shape's content
    (points, faces, normals) and the settings, so an edited shape gets a new solver."""
    h = hashlib.sha256(repr((type(shape).__name__, float(t_coef), bool(robust), float(cloud_normal_angle))).encode())
    for array in (shape.points, getattr(shape, "faces", None), getattr(shape, "tets", None), getattr(shape, "normals", None)):
        h.update(b"-" if array is None else np.ascontiguousarray(array).tobytes())
    key = h.hexdigest()
    if key in _shared:
        _shared.move_to_end(key)
        return _shared[key]
    if hasattr(shape, "tets"):  # a volume: geodesics through its interior
        from fusereg.volume.geodesics import TetHeatGeodesicSolver

        solver = TetHeatGeodesicSolver(shape, t_coef)
    else:
        solver = HeatGeodesicSolver(shape, t_coef, robust, cloud_normal_angle)
    _shared[key] = solver
    while len(_shared) > SHARED_SOLVERS:
        _shared.popitem(last=False)
    return solver


def filtered_local_triangulation(points: np.ndarray, normals: np.ndarray, max_angle: float, name: str = "cloud") -> np.ndarray:
    """(F, 3) triangles: each point's local Delaunay fan, without triangles whose corner normals
    differ by more than ``max_angle`` degrees.

    Points the filter cuts off from the main piece (orphans, thin islands: between facing
    surfaces a point's whole fan may cross the gap) are joined back by a triangle with their two
    nearest main-piece points whose normals agree with theirs (an island follows through its
    joined points); points that still have no way in (patches of flipped normals) keep their
    whole fans. When that still leaves pieces, the unfiltered fans are used (with a warning):
    a gap in the geodesics is worse than a shortcut. Pieces even those leave apart (a one-view
    scan's head beyond the shadow under its chin, a forearm beyond its occlusion gap, several cm
    across) are joined across their narrowest gaps (:func:`join_pieces`): on separate pieces
    the heat method's distances are finite but meaningless, each piece's offset arbitrary.
    """
    import potpourri3d as pp3d
    from scipy.spatial import cKDTree

    points = np.ascontiguousarray(points, dtype=np.float64)
    tri = pp3d.PointCloudLocalTriangulation(points).get_local_triangulation().reshape(-1, 3)
    tri = tri[tri[:, 0] >= 0]
    n = np.asarray(normals, dtype=np.float64)
    n = unit(n)
    cos_min = np.cos(np.radians(max_angle))
    a, b, c = n[tri[:, 0]], n[tri[:, 1]], n[tri[:, 2]]
    ok = (np.sum(a * b, 1) >= cos_min) & (np.sum(a * c, 1) >= cos_min) & (np.sum(b * c, 1) >= cos_min)
    faces, tree = tri[ok], None
    for _ in range(3):
        main, cut = _cut_off(faces, len(points))
        if not len(cut):
            break
        # Restoring a cut point's own fan would bring back the very triangles that cross the gap.
        if tree is None:
            tree = cKDTree(points)
        faces = np.vstack([faces, _bridges(tree, n, main, cut, cos_min)])
        _, cut = _cut_off(faces, len(points))
        if not len(cut):
            break
        still = np.zeros(len(points), dtype=bool)
        still[cut] = True  # no neighbour to join facing their way (flipped normals): whole fans
        faces = np.vstack([faces, tri[~ok & still[tri[:, 0]]]])
    else:
        _, cut = _cut_off(faces, len(points))
    if len(cut):
        log.warning("%s: the normal filter (%.0f deg) splits the cloud; using unfiltered neighbourhoods", name, max_angle)
        faces = tri
    else:
        log.debug("%s: normal filter dropped %.1f%% of local triangles", name, 100 * (1 - ok.mean()))
    return join_pieces(points, np.unique(np.sort(faces, axis=1), axis=0), name)


def join_pieces(points: np.ndarray, faces: np.ndarray, name: str = "cloud", links: int = 3) -> np.ndarray:
    """``faces`` with triangles added that join every piece to the rest across its narrowest
    gap: ``links`` triangles, each from one of the piece's points nearest the rest to its two
    nearest points there (largest pieces first, so a small piece joins the body, not a crumb)."""
    from scipy.spatial import cKDTree

    from fusereg.geometry.topology import components

    labels = components(faces, len(points))
    sizes = np.bincount(labels)
    if np.count_nonzero(sizes) <= 1:
        return faces
    order = np.argsort(-sizes)
    joined = labels == order[0]
    added, widest = [], 0.0
    for piece in order[1:]:
        if sizes[piece] == 0:
            continue
        inside = np.flatnonzero(labels == piece)
        outside = np.flatnonzero(joined)
        gap, near = cKDTree(points[outside]).query(points[inside], k=2)
        pick = np.argsort(gap[:, 0])[:links]
        added.append(np.column_stack([inside[pick], outside[near[pick, 0]], outside[near[pick, 1]]]))
        widest = max(widest, float(gap[pick[0], 0]))
        joined[inside] = True
    log.info("%s: joined %d separate pieces across gaps of up to %.3f (the shape's units)", name, len(added), widest)
    return np.vstack([faces, *added])


def _cut_off(faces: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """((n,) bool: the points of the largest component, indices of the points outside it)."""
    from fusereg.geometry.topology import largest_component

    main = largest_component(faces, n)
    return main, np.nonzero(~main)[0]


def _bridges(tree, normals: np.ndarray, main: np.ndarray, cut: np.ndarray, cos_min: float, k: int = 16) -> np.ndarray:
    """(B, 3) triangles joining cut-off points to their two nearest main-piece points (``main``:
    (N,) bool) among ``k`` neighbours whose normals agree with theirs (and with each other)."""
    _, nn = tree.query(tree.data[cut], k=min(k, tree.n))
    agree = main[nn] & (np.einsum("mkd,md->mk", normals[nn], normals[cut]) >= cos_min)
    rows = np.arange(len(cut))
    first, has_first = nn[rows, np.argmax(agree, axis=1)], agree.any(axis=1)
    agree &= (nn != first[:, None]) & (np.einsum("mkd,md->mk", normals[nn], normals[first]) >= cos_min)
    second = nn[rows, np.argmax(agree, axis=1)]
    return np.column_stack([cut, first, second])[has_first & agree.any(axis=1)]


def _require_connected(mesh: TriangleMesh) -> None:
    """Refuse meshes in several pieces: the heat method returns finite but meaningless distances
    across pieces, which would silently corrupt every embedding."""
    from fusereg.geometry.topology import components

    f = mesh.faces
    used = np.unique(f)
    labels = components(f, len(mesh.points))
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
