"""Shapes: triangle meshes and point clouds as plain arrays, loading, and surface sampling.

Every representation offers the same small interface (:class:`Shape`): its ``points`` (N, 3),
and ``sample(n, rng)`` giving uniform surface samples as :class:`SurfaceSamples`, i.e. positions
plus the vertices and weights that interpolate any per-vertex field (such as the geodesic
embedding) at those positions. Only sampling and geodesics depend on the representation; the
rest of fusereg works on per-point arrays.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from fusereg.errors import ShapeError

__all__ = [
    "Shape",
    "TriangleMesh",
    "PointCloud",
    "SurfaceSamples",
    "load_shape",
    "save_shape",
    "MESH_SUFFIXES",
    "CLOUD_SUFFIXES",
]

MESH_SUFFIXES = (".ply", ".obj", ".off", ".stl")
CLOUD_SUFFIXES = (".ply", ".pcd", ".xyz", ".npy")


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
        field = np.asarray(field)
        w = self.weights.reshape(self.weights.shape + (1,) * (field.ndim - 1))
        return (field[self.vertex_ids] * w).sum(axis=1)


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
        points = (self.vertices[vertex_ids] * weights[..., None]).sum(axis=1)
        return SurfaceSamples(points, vertex_ids, weights, face_ids)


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


def load_shape(path: str | Path, kind: str = "auto") -> TriangleMesh | PointCloud:
    """Load a mesh (PLY, OBJ, OFF, STL) or a point cloud (PLY, PCD, XYZ, NPY).

    ``kind`` is "auto" (a file with faces is a mesh), "mesh" or "cloud". Raises
    FileNotFoundError or ShapeError with the file name and the problem.
    """
    path = Path(path)
    try:
        return _read_shape(path, kind)
    except ShapeError as exc:
        # Checks inside the shape classes know only the shape's name; say which file it was.
        if str(path) in str(exc):
            raise
        raise ShapeError(f"{path}: {exc}") from None


def _read_shape(path: Path, kind: str) -> TriangleMesh | PointCloud:
    if kind not in ("auto", "mesh", "cloud"):
        raise ValueError(f"kind must be 'auto', 'mesh' or 'cloud', got {kind!r}")
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    suffix = path.suffix.lower()
    if suffix not in MESH_SUFFIXES + CLOUD_SUFFIXES:
        raise ShapeError(f"{path}: unsupported format {suffix!r}; meshes: {', '.join(MESH_SUFFIXES)}; point clouds: {', '.join(CLOUD_SUFFIXES)}")
    if path.stat().st_size == 0:
        raise ShapeError(f"{path}: file is empty")
    name = path.stem
    if kind == "mesh" and suffix in (".npy", ".pcd", ".xyz"):
        raise ShapeError(f"{path}: expected a mesh, but {suffix} files hold point clouds")
    if suffix == ".npy":
        try:
            arr = np.load(path, allow_pickle=False)
        except ValueError as exc:
            raise ShapeError(f"{path}: not a plain numeric .npy array ({exc})") from None
        return PointCloud(arr, name=name)
    if suffix in (".pcd", ".xyz"):
        return _load_cloud_open3d(path, name)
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
        return PointCloud(vertices, name=name)
    return TriangleMesh(vertices, np.asarray(faces), name=name)


def _load_cloud_open3d(path: Path, name: str) -> PointCloud:
    import open3d as o3d  # lazy: heavy import

    pcd = o3d.io.read_point_cloud(str(path))
    pts = np.asarray(pcd.points)
    if len(pts) == 0:
        raise ShapeError(f"{path}: no points could be read (corrupt or empty file)")
    normals = np.asarray(pcd.normals) if pcd.has_normals() else None
    return PointCloud(pts, normals, name=name)


def save_shape(shape: TriangleMesh | PointCloud, path: str | Path, colors: np.ndarray | None = None) -> Path:
    """Write atomically: meshes as PLY/OBJ/OFF/STL, clouds as PLY/OBJ/XYZ/NPY; ``colors`` (N, 3)
    in [0, 1] per point (PLY and OBJ keep them)."""
    import trimesh

    from fusereg.io import atomic_path

    path = Path(path)
    suffix = path.suffix.lower()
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
