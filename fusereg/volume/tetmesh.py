"""Tetrahedral meshes: a solid as plain arrays, its boundary surface, volume sampling, point
location, and file input and output through meshio.

A :class:`TetMesh` holds ``vertices`` (N, 3) and ``tets`` (T, 4). Every tet is positively
oriented (``det[b - a, c - a, d - a] > 0``): inverted tets are flipped on construction and flat
ones refused, so volumes, gradients and outward boundary normals need no sign checks later. Like
:class:`~fusereg.shapes.TriangleMesh` it offers ``points`` and ``sample(n, rng)``, here uniform in
volume, with the four corners and barycentric weights that blend any per-vertex field.

Files: :func:`load_tetmesh` reads what meshio reads (``.vtu``, ``.vtk``, ``.msh``, ``.mesh``,
TetGen ``.node``/``.ele`` pairs); :func:`save_tetmesh` writes ``.vtu`` or ``.msh`` atomically, with
named per-vertex and per-tet arrays.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
from pathlib import Path

import numpy as np

from fusereg.errors import ShapeError
from fusereg.shapes import SurfaceSamples, TriangleMesh, _check_points, blend

__all__ = [
    "TetMesh",
    "TetLocation",
    "TetMeshFile",
    "signed_volumes",
    "load_tetmesh",
    "read_tetmesh",
    "save_tetmesh",
    "TET_SUFFIXES",
    "FLAT_TOLERANCE",
]

log = logging.getLogger(__name__)

#: Suffixes :func:`load_tetmesh` reads (TetGen's pair is named by either of its files).
TET_SUFFIXES = (".vtu", ".vtk", ".msh", ".mesh", ".node", ".ele")

_LOCATE_CHUNK = 16384  # query points per batch in TetMesh.locate

#: A tet is flat when its volume is at most this times the cube of the mesh's largest extent.
FLAT_TOLERANCE = 1e-12

# The faces of a positively oriented tet (a, b, c, d) whose normals, by the right-hand rule,
# point out of it: the face opposite corner k is row k.
_OUTWARD_FACES = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]])


def signed_volumes(vertices: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """(T,) signed volumes ``det[b - a, c - a, d - a] / 6`` of tets (T, 4) over ``vertices``
    (N, 3), in cubed units; positive when (b, c, d) turn anticlockwise seen from a."""
    a, b, c, d = (vertices[tets[:, k]] for k in range(4))
    return np.einsum("ij,ij->i", np.cross(b - a, c - a), d - a) / 6.0


@dataclasses.dataclass(frozen=True)
class TetLocation:
    """Where query points lie in a :class:`TetMesh`.

    Attributes:
        tet_ids: (P,) containing tet of each point (the nearest one when outside).
        vertex_ids: (P, 4) its corners, ``tets[tet_ids]``.
        weights: (P, 4) barycentric weights, rows sum to 1 and lie in [0, 1] (clamped and
            renormalized for points outside).
        inside: (P,) True where the point lies in the mesh, False where it was snapped.
    """

    tet_ids: np.ndarray
    vertex_ids: np.ndarray
    weights: np.ndarray
    inside: np.ndarray

    def interpolate(self, field: np.ndarray) -> np.ndarray:
        """Blend a per-vertex field (N, ...) to the located points: (P, ...)."""
        return blend(field, self.vertex_ids, self.weights)


@dataclasses.dataclass(frozen=True, eq=False)
class TetMesh:
    """A tetrahedral mesh: ``vertices`` (N, 3) float64 and positively oriented ``tets`` (T, 4)
    int64."""

    vertices: np.ndarray
    tets: np.ndarray
    name: str = "volume"

    def __post_init__(self):
        v = _check_points(self.vertices, self.name)
        t = np.array(self.tets, dtype=np.int64, copy=True)  # copied: inverted tets are flipped in place
        if t.ndim != 2 or t.shape[1] != 4 or len(t) == 0:
            raise ShapeError(f"{self.name}: expected tetrahedra of shape (T, 4), got {t.shape}")
        if t.min() < 0 or t.max() >= len(v):
            raise ShapeError(f"{self.name}: tet indices out of range [0, {len(v)})")
        vol = signed_volumes(v, t)
        flat = np.abs(vol) <= FLAT_TOLERANCE * np.ptp(v, axis=0).max() ** 3
        if flat.any():
            first = np.flatnonzero(flat)[:5].tolist()
            raise ShapeError(f"{self.name}: {int(flat.sum())} of {len(t)} tets have zero volume (first: {first}); remove or repair them")
        inverted = vol < 0
        if inverted.any():
            # Swapping two corners reverses the orientation and keeps the tet.
            t[inverted, 2], t[inverted, 3] = t[inverted, 3].copy(), t[inverted, 2].copy()
            log.warning("%s: re-oriented %d of %d inverted tets (negative volume)", self.name, int(inverted.sum()), len(t))
        object.__setattr__(self, "vertices", v)
        object.__setattr__(self, "tets", t)

    @property
    def points(self) -> np.ndarray:
        return self.vertices

    def tet_volumes(self) -> np.ndarray:
        """(T,) tet volumes, in cubed units (all positive)."""
        return signed_volumes(self.vertices, self.tets)

    @functools.cached_property
    def boundary_faces(self) -> np.ndarray:
        """(B, 3) the triangles of exactly one tet, oriented with outward normals."""
        faces = self.tets[:, _OUTWARD_FACES].reshape(-1, 3)
        _, index, counts = np.unique(np.sort(faces, axis=1), axis=0, return_index=True, return_counts=True)
        return faces[np.sort(index[counts == 1])]

    @functools.cached_property
    def boundary_vertices(self) -> np.ndarray:
        """(Nb,) sorted ids of the vertices on the boundary surface."""
        return np.unique(self.boundary_faces)

    def boundary_mesh(self) -> tuple[TriangleMesh, np.ndarray]:
        """The boundary surface as a mesh of its own vertices, and (Nb,) the tet-mesh vertex of
        each of them (``mesh.vertices == self.vertices[ids]``)."""
        ids = self.boundary_vertices
        faces = np.searchsorted(ids, self.boundary_faces)
        return TriangleMesh(self.vertices[ids], faces, name=f"{self.name}_boundary"), ids

    @functools.cached_property
    def _inverse_edges(self) -> np.ndarray:
        """(T, 3, 3) inverses of ``[b - a, c - a, d - a]`` (edges as columns): they map a point
        minus ``a`` to its barycentric weights of b, c, d."""
        a = self.vertices[self.tets[:, 0]]
        edges = np.stack([self.vertices[self.tets[:, k]] - a for k in (1, 2, 3)], axis=2)
        return np.linalg.inv(edges)

    def barycentric(self, points: np.ndarray, tet_ids: np.ndarray) -> np.ndarray:
        """(P, 4) barycentric weights of ``points`` (P, 3) in tets ``tet_ids`` (P,); negative
        entries mean the point lies outside that tet."""
        rel = points - self.vertices[self.tets[tet_ids, 0]]
        bcd = np.einsum("pij,pj->pi", self._inverse_edges[tet_ids], rel)
        return np.column_stack([1.0 - bcd.sum(axis=1), bcd])

    def sample(self, n: int, rng: np.random.Generator) -> SurfaceSamples:
        """``n`` points uniform in volume: tets drawn by volume, barycentrics uniform inside.

        The result's ``vertex_ids`` and ``weights`` are (n, 4) and ``face_ids`` holds the tet ids,
        so per-vertex fields (embeddings) blend to the samples as on a surface.
        """
        volumes = self.tet_volumes()
        tet_ids = rng.choice(len(self.tets), size=n, p=volumes / volumes.sum())
        # The gaps between three sorted uniforms are uniform on the simplex (Dirichlet(1, 1, 1, 1)).
        u = np.sort(rng.random((n, 3)), axis=1)
        weights = np.diff(u, axis=1, prepend=0.0, append=1.0)
        vertex_ids = self.tets[tet_ids]
        return SurfaceSamples(blend(self.vertices, vertex_ids, weights), vertex_ids, weights, tet_ids)

    @functools.cached_property
    def _centroid_tree(self):
        from scipy.spatial import cKDTree

        return cKDTree(self.vertices[self.tets].mean(axis=1))

    def locate(self, points: np.ndarray, tolerance: float = 1e-9) -> TetLocation:
        """The tet holding each of ``points`` (P, 3) and its barycentric weights.

        Candidates are the tets with the nearest centroids (8, then 64 for points not yet found);
        a point counts as inside when all four weights are >= ``-tolerance``. A point in none of
        them (outside the mesh, or inside a sliver whose centroid lies farther) gets the
        candidate whose clamped, renormalized weights land nearest to it, with ``inside`` False.
        """
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if not np.isfinite(points).all():
            raise ShapeError(f"{self.name}: cannot locate query points with NaN or Inf coordinates")
        # In chunks: 64 candidates of 3 x 3 matrices per point would take 4.6 kB a point at once.
        starts = range(0, max(len(points), 1), _LOCATE_CHUNK)  # one (empty) chunk for no points
        tet_ids, weights, inside = (np.concatenate(x) for x in zip(*(self._locate(points[i : i + _LOCATE_CHUNK], tolerance) for i in starts)))
        return TetLocation(tet_ids, self.tets[tet_ids], weights, inside)

    def _locate(self, points: np.ndarray, tolerance: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(tet ids (P,), weights (P, 4), inside (P,)) of :meth:`locate` for one chunk."""
        tet_ids = np.zeros(len(points), dtype=np.int64)
        weights = np.zeros((len(points), 4))
        todo = np.arange(len(points))
        for k in (8, 64):
            cand, w = self._candidates(points[todo], min(k, len(self.tets)))
            holds = w.min(axis=2) >= -tolerance  # (P, k)
            found = holds.any(axis=1)
            rows, first = np.flatnonzero(found), holds[found].argmax(axis=1)
            tet_ids[todo[found]], weights[todo[found]] = cand[rows, first], w[rows, first]
            todo, cand, w = todo[~found], cand[~found], w[~found]
            if not len(todo) or k >= len(self.tets):
                break
        tet_ids[todo], weights[todo] = self._snap(points[todo], cand, w)
        inside = np.ones(len(points), dtype=bool)
        inside[todo] = False
        weights = np.clip(weights, 0.0, None)
        return tet_ids, weights / weights.sum(axis=1, keepdims=True), inside

    def _candidates(self, points: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """((P, k) candidate tets by centroid distance, (P, k, 4) the points' weights in them)."""
        _, cand = self._centroid_tree.query(points, k=k)
        cand = cand.reshape(len(points), k)
        w = self.barycentric(np.repeat(points, k, axis=0), cand.ravel()).reshape(len(points), k, 4)
        return cand, w

    def _snap(self, points: np.ndarray, cand: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """For points outside: the candidate (of (P, k)) whose clamped weights land nearest."""
        clamped = np.clip(w, 0.0, None)
        clamped /= clamped.sum(axis=2, keepdims=True)
        landed = np.einsum("pkc,pkcd->pkd", clamped, self.vertices[self.tets[cand]])
        best = np.linalg.norm(landed - points[:, None], axis=2).argmin(axis=1)
        rows = np.arange(len(points))
        return cand[rows, best], clamped[rows, best]


@dataclasses.dataclass(frozen=True, eq=False)
class TetMeshFile:
    """A tet mesh as read from a file, with the arrays stored beside it.

    Attributes:
        mesh: the tets (inverted ones re-oriented; the order of tets and vertices is the file's).
        point_data: name -> (N, ...) per-vertex arrays.
        cell_data: name -> (T, ...) per-tet arrays (of the file's tetra blocks, in order).
    """

    mesh: TetMesh
    point_data: dict[str, np.ndarray]
    cell_data: dict[str, np.ndarray]


def load_tetmesh(path: str | Path) -> TetMesh:
    """Read a tet mesh (see :data:`TET_SUFFIXES`); FileNotFoundError or ShapeError naming the
    file and the problem. :func:`read_tetmesh` also returns the stored arrays."""
    return read_tetmesh(path).mesh


def read_tetmesh(path: str | Path) -> TetMeshFile:
    """A tet mesh file's tets with its per-vertex and per-tet arrays (:class:`TetMeshFile`).

    Other cells in the file (boundary triangles of a gmsh file, say) are ignored.
    """
    path = Path(path)
    _check_files(path)
    read = _read_tetgen if path.suffix.lower() in (".node", ".ele") else _read_meshio
    try:
        points, tets, point_data, cell_data = read(path)
        mesh = TetMesh(points, tets, name=path.stem)
    except ShapeError as exc:
        # Checks inside TetMesh know only the mesh's name; say which file it was.
        if str(path.with_suffix("")) in str(exc):
            raise
        raise ShapeError(f"{path}: {exc}") from None
    return TetMeshFile(mesh, point_data, cell_data)


def _check_files(path: Path) -> None:
    if path.suffix.lower() not in TET_SUFFIXES:
        raise ShapeError(f"{path}: unsupported tet-mesh format {path.suffix!r}; expected one of {', '.join(TET_SUFFIXES)}")
    files = [path]
    if path.suffix.lower() in (".node", ".ele"):
        # TetGen keeps vertices in .node and tets in .ele; either name stands for the pair.
        files = [path.with_suffix(".node"), path.with_suffix(".ele")]
    from fusereg.io import require_file

    for f in files:
        if not f.exists():
            raise FileNotFoundError(f"{f}: no such file" + (f" (TetGen's {path.stem}.node and .ele go together)" if f != path else ""))
        require_file(f)
        if f.stat().st_size == 0:
            raise ShapeError(f"{f}: file is empty")


def _read_meshio(path: Path):
    """(points, tets, point_data, cell_data) of the file's tetra blocks, through meshio."""
    import meshio  # lazy: only file input and output need it

    try:
        mesh = meshio.read(path)
    except (Exception, SystemExit) as exc:  # meshio raises many types, and exits when no reader fits
        raise ShapeError(f"{path}: cannot read as a tet mesh ({type(exc).__name__}: {exc})") from None
    blocks = [i for i, block in enumerate(mesh.cells) if block.type == "tetra"]
    if not blocks:
        found = sorted({block.type for block in mesh.cells}) or ["none"]
        raise ShapeError(f"{path}: no tetrahedra in the file (cell types: {', '.join(found)})")
    tets = np.concatenate([mesh.cells[i].data for i in blocks])
    point_data = {k: np.asarray(v) for k, v in mesh.point_data.items()}
    cell_data = {k: np.concatenate([np.asarray(v[i]) for i in blocks]) for k, v in mesh.cell_data.items()}
    return mesh.points, tets, point_data, cell_data


def _read_tetgen(path: Path):
    """(points, tets, point_data, cell_data) of a TetGen ``.node``/``.ele`` pair.

    Read here: meshio 5.3's TetGen reader fails under numpy 2 ("could not be read to its end").
    Attributes come back as ``attr1``, ``attr2``, ... and the boundary marker as ``marker``.
    """
    nodes = _tetgen_table(path.with_suffix(".node"), "points")
    n, dim, n_attr, n_marker = (int(x) for x in nodes[0][:4])
    if dim != 3:
        raise ShapeError(f"{path.with_suffix('.node')}: TetGen points of dimension {dim}; expected 3")
    rows = _tetgen_rows(nodes[1:], n, 4 + n_attr + n_marker, path.with_suffix(".node"))
    base = int(rows[0, 0]) if n else 0  # TetGen numbers from 0 or from 1, as the first node says
    point_data = {f"attr{k + 1}": rows[:, 4 + k] for k in range(n_attr)}
    if n_marker:
        point_data["marker"] = rows[:, 4 + n_attr].astype(np.int64)
    eles = _tetgen_table(path.with_suffix(".ele"), "tets")
    t, corners, t_attr = (int(x) for x in eles[0][:3])
    if corners not in (4, 10):
        raise ShapeError(f"{path.with_suffix('.ele')}: {corners} nodes per tet; expected 4 (or 10, of which the first 4 are corners)")
    cells = _tetgen_rows(eles[1:], t, 1 + corners + t_attr, path.with_suffix(".ele"))
    tets = cells[:, 1:5].astype(np.int64) - base
    cell_data = {f"attr{k + 1}": cells[:, 1 + corners + k] for k in range(t_attr)}
    return rows[:, 1:4], tets, point_data, cell_data


def _tetgen_table(path: Path, what: str) -> list[list[str]]:
    """Lines of a TetGen file split into fields, comments (``#`` to line end) and blanks gone."""
    lines = [ln.split("#", 1)[0].split() for ln in path.read_text(errors="replace").splitlines()]
    lines = [ln for ln in lines if ln]
    if not lines or len(lines[0]) < (4 if what == "points" else 3):
        raise ShapeError(f"{path}: no TetGen header line (count of {what} and their fields)")
    return lines


def _tetgen_rows(lines: list[list[str]], n: int, width: int, path: Path) -> np.ndarray:
    """(n, width) numbers of the first ``n`` lines; ShapeError when the file holds fewer."""
    good = [ln[:width] for ln in lines[:n] if len(ln) >= width]
    if len(good) < n:
        raise ShapeError(f"{path}: truncated: the header promises {n} rows of {width} numbers, the file holds {len(good)}")
    try:
        return np.array(good, dtype=np.float64).reshape(n, width)
    except ValueError as exc:
        raise ShapeError(f"{path}: not a TetGen file ({exc})") from None


#: Writers by suffix: (meshio format, options). Gmsh files are written binary because meshio 5.3
#: cannot read back the per-vertex and per-tet data of the ASCII files it writes.
_WRITERS = {".vtu": ("vtu", {}), ".msh": ("gmsh", {"binary": True})}


def save_tetmesh(
    mesh: TetMesh,
    path: str | Path,
    point_data: dict[str, np.ndarray] | None = None,
    cell_data: dict[str, np.ndarray] | None = None,
) -> Path:
    """Write ``mesh`` atomically as ``.vtu`` (VTK, ParaView) or ``.msh`` (gmsh 4.1, binary).

    Args:
        mesh: the tets.
        path: the file; its suffix picks the format.
        point_data: name -> (N,) or (N, C) per-vertex arrays (gmsh: C in 1, 3, 9).
        cell_data: name -> (T,) or (T, C) per-tet arrays (gmsh: C in 1, 3, 9).
    """
    import meshio

    from fusereg.io import atomic_path

    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in _WRITERS:
        raise ShapeError(f"{path}: tet meshes are saved as {' or '.join(_WRITERS)}, not {suffix!r}")
    fmt, options = _WRITERS[suffix]
    point_data = _check_data(point_data, len(mesh.vertices), "point_data", "vertex", path)
    cell_data = _check_data(cell_data, len(mesh.tets), "cell_data", "tet", path)
    out = meshio.Mesh(mesh.vertices, [("tetra", mesh.tets)], point_data=point_data, cell_data={k: [v] for k, v in cell_data.items()})
    with atomic_path(path) as tmp:
        meshio.write(tmp, out, file_format=fmt, **options)
    return path


def _check_data(data: dict | None, n: int, what: str, of: str, path: Path) -> dict[str, np.ndarray]:
    """``data`` as arrays, refused (naming the key) unless each has ``n`` rows and, in gmsh files,
    1, 3 or 9 components."""
    out = {}
    for key, value in (data or {}).items():
        arr = np.asarray(value)
        if arr.ndim == 0 or len(arr) != n:
            raise ShapeError(f"{path}: {what}[{key!r}] has shape {arr.shape}; expected {n} rows, one per {of}")
        width = int(np.prod(arr.shape[1:]))
        if path.suffix.lower() == ".msh" and width not in (1, 3, 9):
            raise ShapeError(f"{path}: {what}[{key!r}] has {width} components per row; gmsh stores 1, 3 or 9 (save as .vtu instead)")
        out[str(key)] = arr
    return out
