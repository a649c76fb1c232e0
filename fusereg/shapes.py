"""Shapes: triangle meshes and point clouds as plain arrays, loading, and surface sampling.

Signed distance fields (:class:`fusereg.sdf.SignedDistanceField`, ``.npz`` with an ``sdf`` array
or ``.vti``) load here too: a field is a point cloud of its level-set samples, with normals.

Every representation offers the same small interface (:class:`Shape`): its ``points`` (N, 3),
and ``sample(n, rng)`` giving uniform surface samples as :class:`SurfaceSamples`, i.e. positions
plus the vertices and weights that interpolate any per-vertex field (such as the geodesic
embedding) at those positions. Only sampling and geodesics depend on the representation; the
rest of fusereg works on per-point arrays.

A point on a mesh is a triangle and barycentric weights; :func:`blend` evaluates any per-vertex
field there (positions, skinning weights, embeddings) and :func:`surface_points` the positions.

:func:`load_shape` refuses files that no later step can use (fewer than :data:`MIN_POINTS`
points, OFF files cut short) and warns about non-manifold meshes.
"""

from __future__ import annotations

import dataclasses
import logging
import re
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from fusereg.errors import ShapeError

__all__ = [
    "load_raw_scan",
    "Shape",
    "TriangleMesh",
    "PointCloud",
    "SurfaceSamples",
    "blend",
    "surface_points",
    "load_shape",
    "save_shape",
    "MESH_SUFFIXES",
    "CLOUD_SUFFIXES",
    "SDF_SUFFIXES",
    "MIN_POINTS",
]

log = logging.getLogger(__name__)

MESH_SUFFIXES = (".ply", ".obj", ".off", ".stl")
CLOUD_SUFFIXES = (".ply", ".pcd", ".xyz", ".npy")
#: Signed distance grids (see :mod:`fusereg.sdf`).
SDF_SUFFIXES = (".npz", ".vti")

#: Fewest points (mesh vertices) a loaded shape may have. potpourri3d's point-cloud heat solver
#: builds its Laplacian on each point's 30 nearest neighbours and fails below 31 points ("k+1 is
#: greater than number of points"); a mesh counts the same, since scan cleanup and ``kind="cloud"``
#: may use it as the cloud of its vertices. (``fusereg register``'s cleanup then asks for
#: ``cleanup.min_points``, 500 by default.)
MIN_POINTS = 31


@dataclasses.dataclass(frozen=True)
class SurfaceSamples:
    """Points on a shape's surface and how to interpolate per-vertex fields there.

    Attributes:
        points: (n, 3) sample positions, in the shape's units.
        vertex_ids: (n, k) vertices whose values are blended (k = 3 on meshes, 1 on clouds).
        weights: (n, k) blending weights, rows sum to 1 (barycentric coordinates on meshes).
        face_ids: (n,) triangle of each sample on meshes; None on point clouds.
    """

    points: np.ndarray
    vertex_ids: np.ndarray
    weights: np.ndarray
    face_ids: np.ndarray | None = None

    def interpolate(self, field: np.ndarray) -> np.ndarray:
        """Blend a per-vertex field (N, ...) to the samples: (n, ...)."""
        return blend(field, self.vertex_ids, self.weights)


def blend(field: np.ndarray, vertex_ids: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """A per-vertex field at points that blend vertices: ``sum_k weights[:, k] field[vertex_ids[:, k]]``.

    Args:
        field: (N, ...) values at the N vertices (positions, skinning weights, an embedding).
        vertex_ids: (n, k) the vertices each point blends; on a mesh the corners of its
            triangle, ``faces[triangle]`` (k = 3).
        weights: (n, k) their weights; on a mesh the barycentric coordinates (rows sum to 1).

    Returns:
        (n, ...) the blended values, in the field's units.
    """
    field = np.asarray(field)
    weights = np.asarray(weights)
    return (field[vertex_ids] * weights.reshape(weights.shape + (1,) * (field.ndim - 1))).sum(axis=1)


def surface_points(vertices: np.ndarray, faces: np.ndarray, triangle: np.ndarray, barycentric: np.ndarray) -> np.ndarray:
    """(P, 3) points on a mesh (``vertices`` (N, 3), ``faces`` (M, 3)) given by triangle index
    (P,) and barycentric weights (P, 3)."""
    return blend(vertices, faces[triangle], barycentric)


@runtime_checkable
class Shape(Protocol):
    """What every representation provides."""

    @property
    def points(self) -> np.ndarray:  # (N, 3) float64
        ...

    def sample(self, n: int, rng: np.random.Generator) -> SurfaceSamples: ...


def _check_points(points: np.ndarray, what: str) -> np.ndarray:
    points = np.ascontiguousarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ShapeError(f"{what}: expected points of shape (N, 3), got {points.shape}")
    if len(points) == 0:
        raise ShapeError(f"{what}: no points")
    if not np.isfinite(points).all():
        bad = int((~np.isfinite(points)).any(axis=1).sum())
        raise ShapeError(f"{what}: {bad} point(s) have NaN or Inf coordinates")
    if np.ptp(points, axis=0).max() <= 0:
        raise ShapeError(f"{what}: all points coincide (zero extent)")
    return points


@dataclasses.dataclass(frozen=True, eq=False)
class TriangleMesh:
    """A triangle mesh: ``vertices`` (N, 3) float64 and ``faces`` (M, 3) int64."""

    vertices: np.ndarray
    faces: np.ndarray
    name: str = "mesh"

    def __post_init__(self):
        v = _check_points(self.vertices, self.name)
        f = np.ascontiguousarray(self.faces, dtype=np.int64)
        if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
            raise ShapeError(f"{self.name}: expected triangles of shape (M, 3), got {f.shape}")
        if f.min() < 0 or f.max() >= len(v):
            raise ShapeError(f"{self.name}: face indices out of range [0, {len(v)})")
        object.__setattr__(self, "vertices", v)
        object.__setattr__(self, "faces", f)

    @property
    def points(self) -> np.ndarray:
        return self.vertices

    def face_areas(self) -> np.ndarray:
        """(M,) triangle areas, in squared units."""
        a, b, c = (self.vertices[self.faces[:, i]] for i in range(3))
        return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)

    def sample(self, n: int, rng: np.random.Generator) -> SurfaceSamples:
        """Area-uniform samples with barycentric coordinates."""
        areas = self.face_areas()
        total = areas.sum()
        if total <= 0:
            raise ShapeError(f"{self.name}: zero surface area")
        face_ids = rng.choice(len(self.faces), size=n, p=areas / total)
        # Uniform barycentrics by folding the unit square onto the triangle.
        u, v = rng.random(n), rng.random(n)
        fold = u + v > 1
        u[fold], v[fold] = 1 - u[fold], 1 - v[fold]
        weights = np.stack([1 - u - v, u, v], axis=1)
        vertex_ids = self.faces[face_ids]
        return SurfaceSamples(blend(self.vertices, vertex_ids, weights), vertex_ids, weights, face_ids)


@dataclasses.dataclass(frozen=True, eq=False)
class PointCloud:
    """A point cloud: ``points`` (N, 3) float64, optional ``normals`` (N, 3)."""

    points: np.ndarray
    normals: np.ndarray | None = None
    name: str = "cloud"

    def __post_init__(self):
        object.__setattr__(self, "points", _check_points(self.points, self.name))
        if self.normals is not None:
            n = np.ascontiguousarray(self.normals, dtype=np.float64)
            if n.shape != self.points.shape:
                raise ShapeError(f"{self.name}: normals {n.shape} do not match points {self.points.shape}")
            object.__setattr__(self, "normals", n)

    def sample(self, n: int, rng: np.random.Generator) -> SurfaceSamples:
        """Points drawn uniformly with replacement (a scan's density is its sampling)."""
        ids = rng.integers(0, len(self.points), size=n)
        return SurfaceSamples(self.points[ids], ids[:, None], np.ones((n, 1)))


#: A surface as stages and graphs take it: a mesh or a cloud (a graph checks its inputs against it;
#: a signed distance field is a cloud of its level-set samples).
Surface = TriangleMesh | PointCloud


@dataclasses.dataclass(frozen=True, eq=False)
class ColoredShape:
    """A mesh or cloud with a colour per point, for files a person opens in a viewer.

    Attributes:
        shape: the mesh or cloud.
        colors: (N, 3) RGB in [0, 1], one per point.
    """

    shape: TriangleMesh | PointCloud
    colors: np.ndarray

    def __post_init__(self):
        c = np.asarray(self.colors, dtype=np.float64)
        if c.shape != (len(self.shape.points), 3):
            raise ShapeError(f"{self.shape.name}: colors {c.shape} do not match {len(self.shape.points)} points")
        object.__setattr__(self, "colors", c)


def load_shape(path: str | Path, kind: str = "auto") -> Surface:
    """Load a mesh (PLY, OBJ, OFF, STL), a point cloud (PLY, PCD, XYZ, NPY) or a signed
    distance field (NPZ with an ``sdf`` grid, VTI; :func:`fusereg.sdf.load_sdf`).

    ``kind`` is "auto" (a file with faces is a mesh), "mesh" or "cloud" (a signed distance field
    then gives the plain cloud of its level-set samples). Raises FileNotFoundError or ShapeError
    with the file name and the problem.
    """
    return _load(Path(path), kind, drop_non_finite=False)[0]


def load_raw_scan(path: str | Path) -> tuple[Surface, int]:
    """:func:`load_shape` for a raw scan: points with NaN or Inf coordinates (scanners write
    them for pixels they missed) are dropped instead of refused, with the faces that use them.

    Returns the shape and how many points were dropped.
    """
    return _load(Path(path), "auto", drop_non_finite=True)


def _load(path: Path, kind: str, drop_non_finite: bool) -> tuple[Surface, int]:
    try:
        shape, dropped = _read_shape(path, kind, drop_non_finite)
    except ShapeError as exc:
        # Checks inside the shape classes know only the shape's name; say which file it was.
        if str(path) in str(exc):
            raise
        raise ShapeError(f"{path}: {exc}") from None
    if dropped:
        log.warning("%s: dropped %d points with NaN or Inf coordinates", path, dropped)
    _check_size(shape, path)
    if isinstance(shape, TriangleMesh):
        _warn_nonmanifold(shape.faces, path)
    return shape, dropped


def _finite(vertices, faces=None, normals=None, drop: bool = False):
    """(vertices, faces, normals, dropped): without the non-finite points when ``drop``, faces
    re-indexed (those touching a dropped point go too); unchanged otherwise."""
    vertices = np.asarray(vertices, dtype=np.float64)
    if not drop or vertices.ndim != 2:
        return vertices, faces, normals, 0
    keep = np.isfinite(vertices).all(axis=1)
    dropped = int((~keep).sum())
    if dropped == 0:
        return vertices, faces, normals, 0
    if faces is not None:
        faces = np.asarray(faces)
        new_index = np.cumsum(keep) - 1
        faces = new_index[faces[keep[faces].all(axis=1)]]
    normals = None if normals is None else np.asarray(normals)[keep]
    return vertices[keep], faces, normals, dropped


def _check_size(shape: Surface, path: Path) -> None:
    # Every entry (match, run, bench, register) loads here; below the minimum, a later step fails
    # with a message about its own internals.
    n = len(shape.points)
    if n < MIN_POINTS:
        what = "vertices" if isinstance(shape, TriangleMesh) else "points"
        raise ShapeError(
            f"{path}: only {n} {what}, fewer than the {MIN_POINTS} fusereg needs "
            "(point-cloud geodesics join each point to its 30 nearest neighbours)"
        )


def _warn_nonmanifold(faces: np.ndarray, path: Path) -> None:
    # Accepted (scan cleanup handles them), but geodesics may cross where sheets meet.
    from fusereg.geometry.topology import edge_face_counts, nonmanifold_vertex_count

    edges = int((edge_face_counts(faces)[1] > 2).sum())
    vertices = nonmanifold_vertex_count(faces)
    if edges or vertices:
        log.warning(
            "%s: %d non-manifold edge(s) (shared by more than two triangles) and %d non-manifold vertex(es) "
            "(where surface sheets meet at a point); geodesics may jump between the sheets there",
            path,
            edges,
            vertices,
        )


def _read_shape(path: Path, kind: str, drop_non_finite: bool = False) -> tuple[Surface, int]:
    if kind not in ("auto", "mesh", "cloud"):
        raise ValueError(f"kind must be 'auto', 'mesh' or 'cloud', got {kind!r}")
    from fusereg.io import require_file

    require_file(path)
    suffix = path.suffix.lower()
    if suffix not in MESH_SUFFIXES + CLOUD_SUFFIXES + SDF_SUFFIXES:
        raise ShapeError(
            f"{path}: unsupported format {suffix!r}; meshes: {', '.join(MESH_SUFFIXES)}; point clouds: {', '.join(CLOUD_SUFFIXES)}; "
            f"signed distance fields: {', '.join(SDF_SUFFIXES)}"
        )
    if path.stat().st_size == 0:
        raise ShapeError(f"{path}: file is empty")
    name = path.stem
    if suffix in SDF_SUFFIXES:
        if kind == "mesh":
            raise ShapeError(f"{path}: expected a mesh, but {suffix} files hold signed distance fields")
        from fusereg.sdf import load_sdf

        sdf = load_sdf(path)
        return (sdf.surface if kind == "cloud" else sdf), 0
    if kind == "mesh" and suffix in (".npy", ".pcd", ".xyz"):
        raise ShapeError(f"{path}: expected a mesh, but {suffix} files hold point clouds")
    if suffix == ".npy":
        try:
            arr = np.load(path, allow_pickle=False)
        except ValueError as exc:
            raise ShapeError(f"{path}: not a plain numeric .npy array ({exc})") from None
        if arr.ndim == 3:
            raise ShapeError(
                f"{path}: a 3-D array {arr.shape} reads as a signed distance grid, but a .npy file cannot hold its origin and spacing; "
                "save it as .npz with keys sdf, origin, spacing"
            )
        arr, _, _, dropped = _finite(arr, drop=drop_non_finite)
        return PointCloud(arr, name=name), dropped
    if suffix in (".pcd", ".xyz"):
        return _load_cloud_open3d(path, name, drop_non_finite)
    if suffix == ".off":
        _check_off_complete(path)
    import trimesh  # lazy: heavy import

    try:
        loaded = trimesh.load(path, process=False, force=None)
    except Exception as exc:  # trimesh raises many types on corrupt files
        raise ShapeError(f"{path}: cannot read ({type(exc).__name__}: {exc})") from None
    if isinstance(loaded, trimesh.Scene):
        geoms = list(loaded.geometry.values())
        if not geoms:
            raise ShapeError(f"{path}: file holds no geometry")
        loaded = trimesh.util.concatenate(geoms)
    if suffix == ".stl" and hasattr(loaded, "merge_vertices"):
        # STL stores separate triangles; weld shared corners or the mesh has no connectivity.
        loaded.merge_vertices()
    faces = getattr(loaded, "faces", None)
    vertices = np.asarray(getattr(loaded, "vertices", np.empty((0, 3))))
    if len(vertices) == 0:
        raise ShapeError(f"{path}: file holds no vertices")
    if kind == "cloud" or faces is None or len(faces) == 0:
        if kind == "mesh":
            raise ShapeError(f"{path}: expected a mesh but the file has no faces")
        vertices, _, _, dropped = _finite(vertices, drop=drop_non_finite)
        return PointCloud(vertices, name=name), dropped
    vertices, faces, _, dropped = _finite(vertices, faces, drop=drop_non_finite)
    return TriangleMesh(vertices, np.asarray(faces), name=name), dropped


def _check_off_complete(path: Path) -> None:
    """ShapeError when an ASCII OFF file holds fewer vertices or faces than its header promises.

    Reads lines as trimesh does (comments stripped, blank lines skipped, one vertex or face per
    line); otherwise a cut file fails in numpy ("inhomogeneous shape") or loads as a mesh in
    pieces. Headers it does not recognise are left to trimesh.
    """
    text = path.read_text(errors="replace")
    lines = [ln.split("#", 1)[0].split() for ln in text.splitlines()]
    lines = [ln for ln in lines if ln]
    if not lines or not re.fullmatch(r"C?OFF", lines[0][0]):
        return
    counts = lines[0][1:] or (lines[1] if len(lines) > 1 else [])
    body = lines[1:] if lines[0][1:] else lines[2:]
    try:
        n_vertices, n_faces = int(counts[0]), int(counts[1])
    except (IndexError, ValueError):
        return
    # A line cut short (the last one, usually) does not count.
    found_v = sum(len(ln) >= 3 for ln in body[:n_vertices])
    found_f = sum(ln[0].isdigit() and len(ln) > int(ln[0]) for ln in body[n_vertices : n_vertices + n_faces])
    if found_v < n_vertices or found_f < n_faces:
        raise ShapeError(
            f"{path}: truncated: the header promises {n_vertices} vertices and {n_faces} faces, "
            f"the file holds {found_v} vertices and {found_f} faces"
        )


def _load_cloud_open3d(path: Path, name: str, drop_non_finite: bool = False) -> tuple[PointCloud, int]:
    import open3d as o3d  # lazy: heavy import

    pcd = o3d.io.read_point_cloud(str(path))
    pts = np.asarray(pcd.points)
    if len(pts) == 0:
        raise ShapeError(f"{path}: no points could be read (corrupt or empty file)")
    normals = np.asarray(pcd.normals) if pcd.has_normals() else None
    pts, _, normals, dropped = _finite(pts, normals=normals, drop=drop_non_finite)
    return PointCloud(pts, normals, name=name), dropped


def save_shape(shape: Surface, path: str | Path, colors: np.ndarray | None = None) -> Path:
    """Write atomically: meshes as PLY/OBJ/OFF/STL, clouds as PLY/OBJ/XYZ/NPY, signed distance
    fields as NPZ/VTI (the grid; :func:`fusereg.sdf.save_sdf`) or as any cloud format (their
    level-set samples); ``colors`` (N, 3) in [0, 1] per point (PLY and OBJ keep them)."""
    import trimesh

    from fusereg.io import atomic_path

    path = Path(path)
    suffix = path.suffix.lower()
    if suffix in SDF_SUFFIXES:
        from fusereg.sdf import SignedDistanceField, save_sdf

        if not isinstance(shape, SignedDistanceField):
            raise ShapeError(f"{path}: {suffix} files hold signed distance fields; {shape.name} is a {type(shape).__name__}")
        return save_sdf(shape, path)
    if isinstance(shape, PointCloud) and suffix not in (".ply", ".obj", ".xyz", ".npy"):
        raise ShapeError(f"{path}: point clouds are saved as .ply, .obj, .xyz or .npy, not {suffix!r}")
    if suffix in (".xyz", ".npy"):
        with atomic_path(path) as tmp:
            if suffix == ".npy":
                with open(tmp, "wb") as fh:
                    np.save(fh, shape.points)
            else:
                np.savetxt(tmp, shape.points, fmt="%.9g")
        return path
    vcolors = None if colors is None else (np.clip(colors, 0, 1) * 255).astype(np.uint8)
    if isinstance(shape, TriangleMesh):
        obj = trimesh.Trimesh(shape.vertices, shape.faces, vertex_colors=vcolors, process=False)
    else:
        obj = trimesh.PointCloud(shape.points, colors=vcolors)
    with atomic_path(path) as tmp:
        obj.export(tmp, file_type=path.suffix.lstrip(".").lower())
    return path
