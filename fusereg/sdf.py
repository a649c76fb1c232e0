"""Signed distance fields: a voxel grid of signed distances as a fusereg shape.

A :class:`SignedDistanceField` holds the grid (``values`` (nx, ny, nz), ``origin``, ``spacing``;
node (i, j, k) lies at ``origin + (i, j, k) * spacing``; negative inside, positive outside, as
Open3D's ``RaycastingScene.compute_signed_distance`` gives) and, computed once when it is made,
samples of its zero level set with normals (:func:`level_set_samples`). The field *is a*
:class:`~fusereg.shapes.PointCloud` of those samples: geodesics (the point-cloud heat method
with the normal filter of :class:`~fusereg.geodesics.HeatGeodesicSolver`), the geodesic
embedding, flows, maps, refinement, the flow cache and the pipeline graph take it as they take
any cloud with normals, and the grid travels with it for saving and evaluation.

Level-set samples (:func:`level_set_samples`): the grid nodes with a sign change to one of their
six neighbours are projected onto the zero set of the trilinear interpolant by Newton steps
``x <- x - f(x) g / |g|^2`` (g the interpolant's gradient); those that do not converge (|f|
above 1e-4 spacings after :data:`NEWTON_STEPS` steps, a gradient below :data:`MIN_GRADIENT`, a
jump of more than two cells) are dropped; farthest-point thinning then leaves
:data:`SAMPLE_POINTS` evenly spaced samples (nearest-neighbour spacing varies by 10-15 %), and
their normals are the interpolated central-difference gradient. Measured accuracy (distance of
the samples to the true surface, in grid spacings):

- analytic unit sphere, spacing 0.05: mean 0.005, max 0.011; normals within 0.02 degrees;
- FAUST tr_reg_000 by :func:`sdf_from_mesh` at the default 8 mm: mean 0.011 (0.09 mm), 95 %
  within 0.046, max 0.34 (fingertips and other parts thinner than a cell, where the trilinear
  zero set is not the mesh); normals 4.9 degrees from the mesh's face normals on average. Parts
  thinner than about a cell (fingers at 15 mm) are lost: every mesh vertex lies within 28 mm of
  a sample at 8 mm (99 % within 10 mm), 54 mm at 15 mm.

Heat-method geodesics on the samples (the point-cloud solver with the normal filter, as on any
cloud with normals) are within 1.4 % of great circles on the sphere (spacing 0.08, 1500
samples) and within 1.2 % of the mesh's on FAUST tr_reg_000 at 8 mm (2.2 % at 10 mm). Shapes in
contact (hands on thighs) merge in the grid where their gap is below a cell, as a point cloud's
geodesics cross such gaps.

Files (:func:`load_sdf`, :func:`save_sdf`; :func:`fusereg.shapes.load_shape` reads them):

    .npz   sdf (nx, ny, nz) float, origin (3,), spacing (3,) or a scalar
    .vti   VTK ImageData (PyVista) with a point array "sdf" (or a single point array); its
           origin and spacing, no rotation

A grid of more than :data:`MAX_GRID_NODES` nodes (512³) is refused from the file's header (the
array's shape, the XML ``WholeExtent``) before anything is read.

Marching cubes (:func:`level_set_mesh`) is for pictures and evaluation only, never for the map.
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

import numpy as np

from fusereg.errors import ShapeError
from fusereg.geometry.topology import edge_face_counts
from fusereg.shapes import MIN_POINTS, SDF_SUFFIXES, PointCloud, TriangleMesh

__all__ = [
    "SignedDistanceField",
    "level_set_samples",
    "project_onto_level_set",
    "sdf_from_mesh",
    "load_sdf",
    "save_sdf",
    "level_set_mesh",
    "SDF_SUFFIXES",
    "SAMPLE_POINTS",
    "DEFAULT_SPACING",
    "FLIP_SHARE",
    "MIN_GRID",
    "MAX_GRID_NODES",
]

log = logging.getLogger(__name__)

#: Level-set samples kept after thinning. A FAUST body (1.8 m², mesh edges of 17 mm) at 15k
#: samples has them 9 mm apart, about the default grid spacing, denser than the mesh's 6890
#: vertices; 10k and 20k gave the same geodesic and embedding agreement with the mesh at 10 mm
#: (2.2 / 2.2 / 2.6 % geodesic error). More samples help the refinement, whose point-cloud
#: Laplacian is the field's weak part, but little for their cost: shells-refined sdf -> sdf on 6
#: FAUST pairs 0.0148 at 7k, 0.0122 at 15k, 0.0115 at 25k, 0.0113 at 40k; on all 45 pairs 25k
#: gave 0.0246 against 0.0242 (2026-12-18, signs by one ray), better on 33 of the 36 pairs
#: without tr_reg_016's joined hands (0.0146 vs 0.0153) and worse on its 9, for refined maps of
#: 11.8 s instead of 4.6 s. With signs by three rays, 15k gives 0.0246 (2026-12-21).
SAMPLE_POINTS = 15000

#: Largest number of isolated sign flips repaired, as a share of the grid's sign changes along x
#: (about its surface nodes); more is not flips but a grid whose distances are not in its
#: spacing's units, left to the slope check.
FLIP_SHARE = 0.01

#: Grid spacing of :func:`sdf_from_mesh` in the mesh's units: 8 mm, for bodies in metres (see
#: :func:`sdf_from_mesh` for the measurements that chose it).
DEFAULT_SPACING = 0.008

#: Fewest grid nodes along each axis: a zero crossing needs a node on each side and its gradient
#: (central differences) a neighbour on each side of those.
MIN_GRID = 4

#: Most grid nodes a file may declare: 512³ (1 GiB of float64, several times that while it is
#: checked and sampled); a body at the default 8 mm needs about 80 x 40 x 240. Checked from the
#: header, since a 2000³ header made numpy raise MemoryError and VTK abort the process.
MAX_GRID_NODES = 512**3

#: Newton steps of the projection onto the level set, and its tolerance (a fraction of the spacing).
NEWTON_STEPS = 10
NEWTON_TOL = 1e-4
#: Samples whose interpolated gradient is shorter than this are dropped: a distance field has
#: |grad| = 1, and much less means a kink (the medial axis between two close surfaces).
MIN_GRADIENT = 0.5


def _check_grid(values, origin, spacing, what: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(values (nx, ny, nz) float64, origin (3,), spacing (3,)) validated; ShapeError naming ``what``."""
    if values is None:
        raise ShapeError(f"{what}: no signed distance grid")
    if origin is None:
        raise ShapeError(f"{what}: the grid has no origin (the position of node (0, 0, 0)); give 'origin' (3,)")
    if spacing is None:
        raise ShapeError(f"{what}: the grid has no spacing (the distance between nodes); give 'spacing' (3,) or a scalar")
    values = np.asarray(values)
    if values.ndim != 3:
        raise ShapeError(f"{what}: the signed distance grid must be 3-D (nx, ny, nz), got shape {values.shape}")
    if not np.issubdtype(values.dtype, np.number) or np.iscomplexobj(values):
        raise ShapeError(f"{what}: the signed distance grid holds {values.dtype}, not real numbers")
    values = np.ascontiguousarray(values, dtype=np.float64)
    if min(values.shape) < MIN_GRID:
        raise ShapeError(f"{what}: grid of {values.shape} nodes is too small; at least {MIN_GRID} along each axis")
    bad = ~np.isfinite(values)
    if bad.any():
        raise ShapeError(f"{what}: {int(bad.sum())} grid value(s) are NaN or Inf")
    try:
        origin = np.asarray(origin, dtype=np.float64).reshape(3)
        spacing = np.broadcast_to(np.asarray(spacing, dtype=np.float64), (3,)).copy()
    except (ValueError, TypeError):
        raise ShapeError(f"{what}: origin must be 3 numbers and spacing 3 numbers or one; got {np.shape(origin)} and {np.shape(spacing)}") from None
    if not np.isfinite(origin).all():
        raise ShapeError(f"{what}: origin {origin.tolist()} is not finite")
    if not (np.isfinite(spacing).all() and (spacing > 0).all()):
        raise ShapeError(f"{what}: spacing must be positive and finite, got {spacing.tolist()}")
    if values.min() >= 0 or values.max() <= 0:
        raise ShapeError(
            f"{what}: the grid has no zero crossing (values in [{values.min():.4g}, {values.max():.4g}]), so no surface; "
            "a signed distance is negative inside and positive outside"
        )
    border = np.concatenate([a.ravel() for a in (values[0], values[-1], values[:, 0], values[:, -1], values[:, :, 0], values[:, :, -1])])
    if np.mean(border < 0) > 0.5:
        # The other sign convention would turn every normal inward (and the front/back
        # orientation channel with them): refuse rather than guess.
        raise ShapeError(f"{what}: most of the grid's border is negative; fusereg reads negative as inside and positive as outside (negate the grid?)")
    return _repair_sign_flips(values, spacing, what), origin, spacing


def _repair_sign_flips(values: np.ndarray, spacing: np.ndarray, what: str) -> np.ndarray:
    """``values`` with isolated sign flips undone: a node whose six neighbours all have the other
    sign and whose distance exceeds a spacing cannot be a distance (its neighbours are within a
    spacing of it, so they would share its sign). One ray grazing an edge makes such a node when
    a field is built by ray parity; left alone, it is a bubble of zero level set far from the
    surface, which would be sampled. Only when they are rare (:data:`FLIP_SHARE` of the surface
    nodes): many is a field whose distances are not in its spacing's units."""
    sign = values < 0
    alone = np.ones(values.shape, dtype=bool)  # beyond the border counts as the other sign
    for axis in range(3):
        lo, hi = [slice(None)] * 3, [slice(None)] * 3
        lo[axis], hi[axis] = slice(None, -1), slice(1, None)
        differs = sign[tuple(lo)] != sign[tuple(hi)]
        alone[tuple(lo)] &= differs
        alone[tuple(hi)] &= differs
    flipped = alone & (np.abs(values) > float(spacing.max()))
    count = int(flipped.sum())
    if not count or count > FLIP_SHARE * max(1, np.count_nonzero(np.diff(sign, axis=0))):
        return values
    log.warning("%s: %d isolated grid node(s) with the wrong sign (a distance over a spacing, every neighbour's sign the other); sign flipped back", what, count)
    values = values.copy()
    values[flipped] = -values[flipped]
    return values


def _trilinear(values: np.ndarray, spacing: np.ndarray, coords: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The trilinear interpolant of ``values`` and its gradient at fractional node coordinates
    ``coords`` (M, 3) (clamped to the grid): ((M,), (M, 3)).

    The interpolant's own gradient, not interpolated central differences: across a part thinner
    than two cells (a finger at 10 mm) central differences cancel to about zero, while the
    interpolant's gradient at its zero crossing is the edge's slope, about 1."""
    upper = np.array(values.shape) - 1
    c = np.clip(coords, 0, upper)
    i0 = np.minimum(np.floor(c).astype(np.int64), upper - 1)
    t = c - i0
    i, j, k = i0.T
    # corner values c[a][b][d] at offsets (a, b, d)
    v = [[[values[i + a, j + b, k + d] for d in (0, 1)] for b in (0, 1)] for a in (0, 1)]
    tx, ty, tz = t.T
    # interpolate along z, then y, then x, keeping the differences for the gradient
    vz = [[v[a][b][0] * (1 - tz) + v[a][b][1] * tz for b in (0, 1)] for a in (0, 1)]
    dz = [[v[a][b][1] - v[a][b][0] for b in (0, 1)] for a in (0, 1)]
    vy = [vz[a][0] * (1 - ty) + vz[a][1] * ty for a in (0, 1)]
    dy = [vz[a][1] - vz[a][0] for a in (0, 1)]
    dzy = [dz[a][0] * (1 - ty) + dz[a][1] * ty for a in (0, 1)]
    f = vy[0] * (1 - tx) + vy[1] * tx
    grad = np.column_stack([vy[1] - vy[0], dy[0] * (1 - tx) + dy[1] * tx, dzy[0] * (1 - tx) + dzy[1] * tx]) / spacing
    return f, grad


def _normals(values: np.ndarray, spacing: np.ndarray, coords: np.ndarray) -> np.ndarray:
    """(M, 3) unit outward normals at node coordinates ``coords`` (M, 3): the trilinearly
    interpolated central-difference gradient, which is continuous (the interpolant's own gradient
    jumps between cells: 1.3 degrees off on the test sphere against 0.01), or the interpolant's
    gradient where central differences cancel (parts thinner than two cells)."""
    from scipy.ndimage import map_coordinates

    g = _trilinear(values, spacing, coords)[1]
    smooth = np.stack([map_coordinates(d, coords.T, order=1, mode="nearest") for d in np.gradient(values, *spacing)], axis=1)
    use = np.linalg.norm(smooth, axis=1) >= MIN_GRADIENT
    g[use] = smooth[use]
    return g / np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-12)


def _node_coords(points: np.ndarray, origin: np.ndarray, spacing: np.ndarray) -> np.ndarray:
    return (points - origin) / spacing


def project_onto_level_set(values: np.ndarray, origin: np.ndarray, spacing: np.ndarray, points: np.ndarray, steps: int = NEWTON_STEPS) -> np.ndarray:
    """(M, 3) ``points`` moved onto the zero set of the grid's trilinear interpolant by Newton
    steps ``x <- x - f(x) g / |g|^2`` (no convergence check: see :func:`level_set_samples`)."""
    x = np.array(points, dtype=np.float64).reshape(-1, 3)
    for _ in range(steps):
        f, g = _trilinear(values, spacing, _node_coords(x, origin, spacing))
        x -= (f / np.maximum(np.einsum("ij,ij->i", g, g), 1e-12))[:, None] * g
    return x


def level_set_samples(
    values: np.ndarray, origin: np.ndarray, spacing: np.ndarray, n_points: int = SAMPLE_POINTS, what: str = "sdf"
) -> tuple[np.ndarray, np.ndarray]:
    """Evenly spaced points on the zero level set of a signed distance grid, with normals.

    Args:
        values: (nx, ny, nz) signed distances (negative inside), validated.
        origin: (3,) position of node (0, 0, 0); spacing: (3,) node spacing, in the grid's units.
        n_points: samples kept by farthest-point thinning (all of them when fewer converge).
        what: name for messages.

    Returns:
        points (N, 3) on the level set (see the module doc for the accuracy) and normals (N, 3),
        the unit interpolated gradient (outward).
    """
    import open3d as o3d  # lazy: heavy import

    h = float(spacing.min())
    inside = values < 0
    # Nodes with a neighbour across the surface along an axis: within one cell of it.
    near = np.zeros(values.shape, dtype=bool)
    for axis in range(3):
        lo = [slice(None)] * 3
        hi = [slice(None)] * 3
        lo[axis], hi[axis] = slice(None, -1), slice(1, None)
        cross = inside[tuple(lo)] != inside[tuple(hi)]
        near[tuple(lo)] |= cross
        near[tuple(hi)] |= cross
    start = origin + np.argwhere(near) * spacing
    x = project_onto_level_set(values, origin, spacing, start)
    coords = _node_coords(x, origin, spacing)
    f, g = _trilinear(values, spacing, coords)
    upper = np.array(values.shape) - 1
    ok = (
        (np.abs(f) <= NEWTON_TOL * h)
        & (np.linalg.norm(g, axis=1) >= MIN_GRADIENT)
        & (np.linalg.norm(x - start, axis=1) <= 2 * float(spacing.max()))
        & (coords >= 0).all(axis=1)
        & (coords <= upper).all(axis=1)
    )
    slope = float(np.median(np.linalg.norm(g, axis=1))) if len(g) else 0.0
    x = x[ok]
    log.debug("%s: %d of %d level-set candidates converged", what, len(x), len(start))
    if len(x) < MIN_POINTS:
        raise ShapeError(
            f"{what}: only {len(x)} points found on the zero level set, fewer than the {MIN_POINTS} fusereg needs: a grid too coarse for the "
            f"surface, or distances and spacing in different units (a distance field's gradient is 1, this one's {slope:.3g})"
        )
    if len(x) > n_points:
        # Farthest-point thinning (deterministic from the first candidate): even spacing, which
        # the cloud Laplacian and the flows' uniform training samples both assume.
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(x))
        x = np.asarray(pcd.farthest_point_down_sample(int(n_points), 0).points, dtype=np.float64)
    normals = _normals(values, spacing, _node_coords(x, origin, spacing))
    return x, normals


@dataclasses.dataclass(frozen=True, eq=False)
class SignedDistanceField(PointCloud):
    """A signed distance grid and its level-set samples; a :class:`~fusereg.shapes.PointCloud`
    of those samples for every step that takes a shape.

    Made with keywords: ``SignedDistanceField(values=..., origin=..., spacing=..., name=...)``
    (the samples are computed then, a second or two on a body; :func:`sdf_from_mesh` builds one
    from a closed mesh).

    Attributes:
        values: (nx, ny, nz) float64 signed distances, negative inside, in the grid's units.
        origin: (3,) position of node (0, 0, 0).
        spacing: (3,) distance between nodes along x, y, z (a scalar is taken for all three).
        n_points: level-set samples kept (:data:`SAMPLE_POINTS`).
        name: the shape's name.
        points: (N, 3) level-set samples (derived, see :func:`level_set_samples`).
        normals: (N, 3) unit outward normals there (derived: the gradient).
    """

    points: np.ndarray = dataclasses.field(init=False, repr=False)
    normals: np.ndarray = dataclasses.field(init=False, repr=False)
    values: np.ndarray = dataclasses.field(kw_only=True, repr=False)
    origin: np.ndarray = dataclasses.field(kw_only=True)
    spacing: np.ndarray = dataclasses.field(kw_only=True)
    n_points: int = dataclasses.field(default=SAMPLE_POINTS, kw_only=True)
    name: str = dataclasses.field(default="sdf", kw_only=True)

    def __post_init__(self):
        values, origin, spacing = _check_grid(self.values, self.origin, self.spacing, self.name)
        if int(self.n_points) < MIN_POINTS:
            raise ShapeError(f"{self.name}: n_points = {self.n_points}; at least {MIN_POINTS}")
        object.__setattr__(self, "values", values)
        object.__setattr__(self, "origin", origin)
        object.__setattr__(self, "spacing", spacing)
        object.__setattr__(self, "n_points", int(self.n_points))
        points, normals = level_set_samples(values, origin, spacing, self.n_points, self.name)
        object.__setattr__(self, "points", points)
        object.__setattr__(self, "normals", normals)
        super().__post_init__()

    @property
    def shape(self) -> tuple[int, int, int]:
        """Grid nodes along x, y, z."""
        return tuple(self.values.shape)

    @property
    def surface(self) -> PointCloud:
        """The level-set samples and normals as a plain :class:`~fusereg.shapes.PointCloud`."""
        return PointCloud(self.points, self.normals, name=self.name)

    def distance(self, points: np.ndarray) -> np.ndarray:
        """(M,) trilinearly interpolated signed distance at ``points`` (M, 3) (clamped to the grid)."""
        return _trilinear(self.values, self.spacing, _node_coords(np.asarray(points, dtype=np.float64), self.origin, self.spacing))[0]

    def gradient(self, points: np.ndarray) -> np.ndarray:
        """(M, 3) interpolated gradient of the field at ``points`` (M, 3)."""
        return _trilinear(self.values, self.spacing, _node_coords(np.asarray(points, dtype=np.float64), self.origin, self.spacing))[1]

    def project(self, points: np.ndarray, steps: int = NEWTON_STEPS) -> np.ndarray:
        """(M, 3) ``points`` projected onto the field's zero level set (Newton steps along the gradient)."""
        return project_onto_level_set(self.values, self.origin, self.spacing, points, steps)

    def nearest_samples(self, positions: np.ndarray) -> np.ndarray:
        """(M,) index of the level-set sample nearest each of ``positions`` (M, 3): how a 3D
        point (a landmark, a mesh vertex) is carried onto the field's surface."""
        from scipy.spatial import cKDTree

        return cKDTree(self.points).query(np.asarray(positions, dtype=np.float64).reshape(-1, 3))[1].astype(np.int64)


def sdf_from_mesh(mesh: TriangleMesh, spacing: float = DEFAULT_SPACING, padding: int = 3, n_points: int = SAMPLE_POINTS, name: str | None = None) -> SignedDistanceField:
    """The signed distance field of a closed mesh on a regular grid (Open3D's ``RaycastingScene``).

    Args:
        mesh: a closed (watertight) triangle mesh, else refused; the sign comes from counting
            ray crossings (majority of three rays), so self-intersections flip it locally.
        spacing: grid spacing in the mesh's units (:data:`DEFAULT_SPACING`, 8 mm for bodies in
            metres).
        padding: nodes of margin beyond the mesh's bounding box on every side.
        n_points: level-set samples kept.
        name: the field's name (default: the mesh's).

    Measured on ../shared/data/faust tr_reg_000 (this 2-core machine, busy with a benchmark, so
    times vary by 2x; build = grid + samples, embed = geodesics and GFE of the 15k samples;
    geodesic error against the mesh's; "identity" = mean 3D distance, over the extent, from
    each mesh vertex to the SDF sample nearest it in embedding space):

    ======= ======= ===== ========= ======== ====================================
    spacing build   embed geodesic  identity note
    ======= ======= ===== ========= ======== ====================================
    15 mm   0.6-1 s 0.5 s 2.9 %     0.0217   fingers lost; 13k samples converge
    10 mm   2-5 s   0.6 s 2.2 %     0.0191
    8 mm    4-9 s   0.7 s 1.2 %     0.0138   the default
    6 mm    20 s    0.7 s           (tr_reg_047: no better than 8 mm)
    ======= ======= ===== ========= ======== ====================================

    For comparison, 15k uniform samples of the mesh as a cloud with the mesh's normals give
    0.0173 identity error: at 8 mm the SDF is as good an input as a clean cloud.
    """
    import open3d as o3d  # lazy: heavy import

    if not spacing > 0:
        raise ShapeError(f"{mesh.name}: spacing must be > 0, got {spacing}")
    open_edges = int((edge_face_counts(mesh.faces)[1] == 1).sum())
    if open_edges:  # ray parity has no inside to count for an open surface: signs would be noise
        raise ShapeError(
            f"{mesh.name}: not closed ({open_edges} open edge(s), in only one triangle, rim its holes); a signed distance field needs "
            "a closed mesh: close or repair it first (e.g. trimesh's fill_holes, or a watertight remesh), or match the mesh itself"
        )
    v = mesh.vertices
    origin = v.min(axis=0) - padding * spacing
    counts = np.ceil((v.max(axis=0) + padding * spacing - origin) / spacing).astype(int) + 1
    axes = [origin[i] + spacing * np.arange(counts[i]) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(mesh.faces.astype(np.uint32)))
    # float32 inside Open3D: 1e-7 relative, far below any spacing used here.
    # Signs by a majority of three rays: one ray grazing an edge or a vertex flips a node's sign
    # (13 nodes of tr_reg_016 at 5 mm, none with three rays; same time).
    query = o3d.core.Tensor(grid.reshape(-1, 3).astype(np.float32))
    values = scene.compute_signed_distance(query, nsamples=3).numpy().reshape(grid.shape[:3])
    return SignedDistanceField(values=values.astype(np.float64), origin=origin, spacing=spacing, n_points=n_points, name=name or mesh.name)


def load_sdf(path: str | Path, n_points: int = SAMPLE_POINTS) -> SignedDistanceField:
    """Read a signed distance grid from ``.npz`` or ``.vti`` (see the module doc); ShapeError
    naming the file and the problem."""
    from fusereg.io import require_file

    path = require_file(path)
    suffix = path.suffix.lower()
    if suffix == ".npz":
        values, origin, spacing = _read_npz(path)
    elif suffix == ".vti":
        values, origin, spacing = _read_vti(path)
    else:
        raise ShapeError(f"{path}: signed distance grids are read from {', '.join(SDF_SUFFIXES)}, not {suffix!r}")
    try:
        return SignedDistanceField(values=values, origin=origin, spacing=spacing, n_points=n_points, name=path.stem)
    except ShapeError as exc:
        raise ShapeError(f"{path}: {str(exc).removeprefix(path.stem + ': ')}") from None


def _check_declared(path: Path, dims) -> None:
    """ShapeError naming the file when its header declares more than :data:`MAX_GRID_NODES` nodes."""
    if dims is None:
        return
    count = int(np.prod([int(d) for d in dims], dtype=object))
    if count > MAX_GRID_NODES:
        shape = " x ".join(str(int(d)) for d in dims)
        raise ShapeError(
            f"{path}: the grid declares {shape} = {count:,} nodes, more than the {MAX_GRID_NODES:,} (512³) fusereg reads; "
            "resample it with a coarser spacing"
        )


def _declared_npz_shape(path: Path) -> tuple[int, ...] | None:
    """The shape the .npz's ``sdf.npy`` header declares, without reading the array (None when
    there is no such member or header: the reader says why)."""
    import zipfile

    try:
        with zipfile.ZipFile(path) as zf, zf.open("sdf.npy") as fh:
            version = np.lib.format.read_magic(fh)
            read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
            shape, _, _ = read_header(fh)
    except (KeyError, ValueError, OSError, zipfile.BadZipFile, EOFError):
        return None
    return tuple(shape)


def _read_npz(path: Path):
    import zipfile

    _check_declared(path, _declared_npz_shape(path))
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except (ValueError, OSError, zipfile.BadZipFile) as exc:
        raise ShapeError(f"{path}: not a readable .npz of plain arrays ({exc})") from None
    if "sdf" not in arrays:
        raise ShapeError(f"{path}: no 'sdf' array (keys: {sorted(arrays)}); a signed distance file holds sdf (nx, ny, nz), origin (3,), spacing")
    return arrays["sdf"], arrays.get("origin"), arrays.get("spacing")


#: How much of a .vti is read for its header (the XML before any appended data).
_VTI_HEAD_BYTES = 1 << 16


def _vti_head(path: Path) -> tuple[str | None, str | None]:
    """(the VTKFile's ``type``, the ImageData's ``WholeExtent``) from the file's XML header; None
    for what is not there."""
    import re

    with open(path, "rb") as fh:
        head = fh.read(_VTI_HEAD_BYTES).decode("latin-1")
    kind = re.search(r"<VTKFile\b[^>]*?\btype\s*=\s*[\"']([^\"']*)", head)
    extent = re.search(r"<ImageData\b[^>]*?\bWholeExtent\s*=\s*[\"']([^\"']*)", head)
    return (kind.group(1) if kind else None), (extent.group(1) if extent else None)


def _declared_vti_dims(path: Path) -> tuple[int, ...] | None:
    """Nodes per axis the header's WholeExtent (x0 x1 y0 y1 z0 z1) declares; None without one."""
    _, extent = _vti_head(path)
    try:
        lo_hi = [int(v) for v in extent.split()]
    except (AttributeError, ValueError):
        return None
    return tuple(hi - lo + 1 for lo, hi in zip(lo_hi[0::2], lo_hi[1::2])) if len(lo_hi) == 6 else None


def _read_vti(path: Path):
    import pyvista as pv  # lazy: heavy import

    # VTK reads any XML by the suffix's reader and aborts on a huge extent: the header first.
    kind, _ = _vti_head(path)
    if kind != "ImageData":
        found = "not a VTK XML file" if kind is None else f"a VTK {kind} file"
        raise ShapeError(f"{path}: not a VTK ImageData file ({found}); a .vti signed distance field is a VTK XML ImageData with a point array 'sdf'")
    _check_declared(path, _declared_vti_dims(path))
    try:
        image = pv.read(path)
    except Exception as exc:  # VTK's readers raise many types on corrupt files
        raise ShapeError(f"{path}: cannot read ({type(exc).__name__}: {exc})") from None
    if not isinstance(image, pv.ImageData):
        raise ShapeError(f"{path}: expected VTK ImageData (a regular grid), got {type(image).__name__}")
    direction = np.asarray(getattr(image, "direction_matrix", np.eye(3)))
    if not np.allclose(direction, np.eye(3)):
        raise ShapeError(f"{path}: the grid is rotated (direction matrix {direction.tolist()}); fusereg reads axis-aligned grids")
    names = list(image.point_data.keys())
    name = "sdf" if "sdf" in names else (names[0] if len(names) == 1 else None)
    if name is None:
        raise ShapeError(f"{path}: no point array named 'sdf' among {names}")
    dims = tuple(int(d) for d in image.dimensions)
    values = np.asarray(image.point_data[name])
    if values.size != int(np.prod(dims)):
        raise ShapeError(f"{path}: point array {name!r} has {values.size} values for {dims} nodes (one scalar per node expected)")
    # VTK orders points x fastest: Fortran order in (nx, ny, nz).
    return values.reshape(dims, order="F"), np.asarray(image.origin), np.asarray(image.spacing)


def save_sdf(sdf: SignedDistanceField, path: str | Path) -> Path:
    """Write the grid atomically as ``.npz`` (keys sdf, origin, spacing) or ``.vti`` (point array "sdf")."""
    from fusereg.io import atomic_path, write_npz

    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".npz":
        return write_npz(path, sdf=sdf.values, origin=sdf.origin, spacing=sdf.spacing)
    if suffix == ".vti":
        import pyvista as pv

        image = pv.ImageData(dimensions=sdf.values.shape, spacing=tuple(sdf.spacing), origin=tuple(sdf.origin))
        image.point_data["sdf"] = sdf.values.ravel(order="F")
        with atomic_path(path) as tmp:
            image.save(tmp)
        return path
    raise ShapeError(f"{path}: signed distance fields are saved as {', '.join(SDF_SUFFIXES)}, not {suffix!r}")


def level_set_mesh(sdf: SignedDistanceField, level: float = 0.0) -> TriangleMesh:
    """A triangle mesh of the level set by marching cubes (PyVista's contour), for pictures and
    evaluation only: maps use the level-set samples."""
    import pyvista as pv

    image = pv.ImageData(dimensions=sdf.values.shape, spacing=tuple(sdf.spacing), origin=tuple(sdf.origin))
    image.point_data["sdf"] = sdf.values.ravel(order="F")
    surface = image.contour([level], scalars="sdf", method="marching_cubes").triangulate().clean()
    return TriangleMesh(np.asarray(surface.points, dtype=np.float64), surface.regular_faces, name=f"{sdf.name}_level_set")
