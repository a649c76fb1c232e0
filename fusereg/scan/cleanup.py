"""Scan cleanup: turn a raw 3D scan of a person into one clean, metric, oriented point cloud.

:func:`clean_scan` runs these steps in order, each one switchable and tunable through
:class:`CleanupConfig`, and says in a :class:`CleanupReport` how many points each removed:

1. **validate**: (N, 3) finite coordinates, not empty, not all in one spot.
2. **units**: scale to metres, given or detected from the scan's size.
3. **floor**: a RANSAC plane that holds enough of the points, has (almost) everything else on
   one side and spreads wider than the rest is the floor; its points and the points below go,
   and around the body the whole floor layer, centimetres thick where several cameras each saw
   the floor elsewhere (``floor_band``). A cloud of over three times ``target_points`` is then
   thinned to twice it (a voxel grid), so that the next steps stay quick.
4. **largest cluster**: DBSCAN; the largest piece stays, with the pieces near it that hold
   enough points (a one-view scan's leg beyond an occlusion gap: ``join_gap``), and a scan
   with several large pieces is refused rather than silently cut.
5. **statistical / radius outliers**: isolated points go.
6. **up axis**: given, else the floor normal, else the principal axis of what is left (see
   :func:`clean_scan`).
7. **downsample** to about ``target_points`` (voxel grid, farthest-point or random).
8. **normals**: estimated, oriented consistently, then pointing outwards.

Points stay in the scan's own frame (only scaled to metres); the up vector is reported, not
applied. Open3D is imported inside the functions that need it.

**A mesh stays a mesh** (:func:`clean_mesh`) when it is clean enough: one piece that holds
nearly all of its area (small fragments go), no floor, almost no non-manifold edges. Its
connectivity then carries the geodesics, so a hand resting on a hip or legs pressed together
stay apart, which a cloud of the same vertices cannot promise (on other people's meshes the
landmark detector found 2-4 extremities through the cloud and all 5 on the mesh). A mesh that
fails a test goes through the point-cloud steps above, and the report says why.
"""

from __future__ import annotations

import dataclasses
import logging
import time

import numpy as np

from fusereg.errors import ConfigError, ShapeError
from fusereg.shapes import PointCloud, TriangleMesh
from fusereg.tolerances import TINY, WELD

__all__ = [
    "DOWNSAMPLE_METHODS",
    "UNITS",
    "UP_AXES",
    "CleanupConfig",
    "CleanupReport",
    "CleanupStep",
    "clean_mesh",
    "clean_point_cloud",
    "clean_scan",
]

logger = logging.getLogger(__name__)

#: CleanupConfig.units, with the factor that turns each into metres ("auto" detects one of them).
UNIT_SCALES = {"m": 1.0, "cm": 0.01, "mm": 0.001}
UNITS = ("auto", *UNIT_SCALES)
#: CleanupConfig.up_axis.
UP_AXES = ("auto", "+x", "-x", "+y", "-y", "+z", "-z")
#: CleanupConfig.downsample. "farthest" is farthest-point sampling (Open3D), an even,
#: Poisson-disk-like spread; it costs about N x target_points distance evaluations.
DOWNSAMPLE_METHODS = ("voxel", "farthest", "random", "none")

#: RANSAC iterations of the floor search and points per hypothesis.
_RANSAC_ITERATIONS = 1000
_RANSAC_N = 3
#: A foot stands on the floor layer when it has points within this height (m) above the layer's top.
_FLOOR_BRIDGE = 0.015
#: Clouds of more than this many times target_points are thinned to twice it before clustering.
_THIN_FACTOR = 3
#: Voxel bisection: stop within this share of target_points, or after this many trials.
_VOXEL_TOLERANCE = 0.02
_VOXEL_TRIALS = 40

_AXIS_VECTORS = {f"{s}{a}": (1.0 if s == "+" else -1.0) * np.eye(3)[i] for i, a in enumerate("xyz") for s in "+-"}


@dataclasses.dataclass(frozen=True)
class CleanupConfig:
    """Settings of :func:`clean_scan`. Lengths are in metres, i.e. after the unit conversion.

    Attributes:
        units: units of the input coordinates: "m", "cm", "mm", or "auto" (see ``auto_extent``).
        auto_extent: (low, high) metres. With units "auto", the largest side of the scan's robust
            bounding box (1st to 99th percentile per axis) must read as low <= extent < high in
            exactly one of m, cm, mm. The default (0.5, 5.0) covers a body 0.5-2.5 m tall plus a
            floor or turntable captured around it; high <= 10 * low keeps the choice unique.
        up_axis: "auto", or the scan's up direction as "+x", "-x", "+y", "-y", "+z", "-z" (wins
            over the floor normal and the principal axis).
        remove_floor: look for a floor plane and remove it with everything below it.
        floor_distance: RANSAC inlier threshold (m): points this close to the plane are floor.
        floor_band: thickest floor layer (m) looked for around the plane away from the body
            (cameras calibrated a centimetre or two apart each see the floor elsewhere); the
            points of that layer are floor too (:func:`_floor_layer`). At most floor_distance: off.
        floor_min_share: share of the points (0-1) a plane must hold to count as a floor.
        floor_max_below: share of the non-floor points (0-1) that may lie on the far side of a
            floor; a plane with more points on both sides is not a floor (it cuts the body).
            The points below an accepted floor are removed.
        floor_min_area_ratio: the floor's area on its plane (5th-95th percentile box along its
            principal directions) must be at least this multiple of the area the rest of the
            points cover when projected onto it: a floor spreads around the body, while a flat
            patch of the body itself (a back, the side of a lying person) covers less than the
            body does.
        keep_largest_cluster: keep only the largest DBSCAN cluster (drops clutter and noise).
        cluster_eps: DBSCAN neighbourhood radius (m).
        cluster_min_points: DBSCAN points within ``cluster_eps`` that make a core point.
        max_piece_share: refuse the scan when the second-largest cluster holds more than this
            share (0-1] of the largest one's points: several large disconnected pieces.
        join_gap: clusters within this distance (m) of the kept body, holding at least
            ``join_min_share`` of its points, are kept as its parts (0: off). A depth camera cuts
            a body into pieces: a thigh hidden behind a hand or a hole leaves the lower leg
            10-20 cm from the rest, and the largest cluster alone lost a leg; a hand held out to
            the camera hides its forearm and floats 30 cm in front of the rest (at 25 cm it was
            dropped, and the fit hung that arm down unseen, 80 mm from the true body). Clutter
            kept this way is left to the fit's verdict (scan points it cannot explain).
        join_min_share: the smallest such part, as a share of the largest cluster's points.
        statistical_outliers: remove points whose mean distance to their neighbours is unusual.
        nb_neighbors: neighbours averaged by the statistical test.
        std_ratio: the statistical test removes points whose mean distance exceeds the mean over
            all points by this many standard deviations (lower removes more).
        radius_outliers: remove points with few neighbours within ``radius``.
        radius: sphere radius of the radius test (m).
        min_neighbors: points the radius test requires within ``radius`` (the point excluded).
        downsample: "voxel" (voxel grid; its size is found by bisection so the count lands near
            ``target_points``, points and normals averaged per voxel), "farthest" (farthest-point
            sampling, exactly ``target_points``), "random" (exactly ``target_points``, seeded), or
            "none". A cloud with at most ``target_points`` points is left as it is.
        target_points: point count aimed at by ``downsample``.
        normals: estimate normals (replacing any given ones) and orient them outwards. When
            False, given normals are carried through (averaged and renormalized by "voxel").
        normal_neighbors: neighbours used to fit each normal and to propagate its orientation.
        min_points: refuse the scan when fewer points than this are left at any step.
        keep_mesh: a mesh that passes :func:`clean_mesh`'s tests stays a mesh (False: every
            mesh is cleaned as the cloud of its vertices).
        mesh_max_fragments: share (0-1) of a mesh's area that small pieces apart from the main
            one may hold; more (an arm cut off by a scanning gap) sends it to the cloud steps,
            whose clustering joins pieces across gaps.
        mesh_max_nonmanifold: share (0-1) of a mesh's edges that may be shared by more than two
            triangles before it is handled as a cloud.
        seed: seeds Open3D's RANSAC, the random and farthest-point downsampling.
    """

    units: str = "auto"
    auto_extent: tuple[float, ...] = (0.5, 5.0)
    up_axis: str = "auto"
    remove_floor: bool = True
    floor_distance: float = 0.01
    floor_band: float = 0.06
    floor_min_share: float = 0.05
    floor_max_below: float = 0.05
    floor_min_area_ratio: float = 0.5
    keep_largest_cluster: bool = True
    cluster_eps: float = 0.10  # one-view scans: an arm's occlusion shadow leaves gaps of several cm
    cluster_min_points: int = 10
    max_piece_share: float = 0.5
    join_gap: float = 0.5
    join_min_share: float = 0.01
    statistical_outliers: bool = True
    nb_neighbors: int = 20
    std_ratio: float = 3.0
    radius_outliers: bool = True
    radius: float = 0.05
    min_neighbors: int = 5
    downsample: str = "voxel"
    target_points: int = 20_000
    normals: bool = True
    normal_neighbors: int = 30
    min_points: int = 500
    keep_mesh: bool = True
    mesh_max_fragments: float = 0.02
    mesh_max_nonmanifold: float = 0.001
    seed: int = 0

    def __post_init__(self):
        for key, allowed in {"units": UNITS, "up_axis": UP_AXES, "downsample": DOWNSAMPLE_METHODS}.items():
            if getattr(self, key) not in allowed:
                raise ConfigError(f"cleanup.{key} = {getattr(self, key)!r}; allowed: {', '.join(allowed)}")
        for key in ("remove_floor", "keep_largest_cluster", "statistical_outliers", "radius_outliers", "normals", "keep_mesh"):
            if not isinstance(getattr(self, key), bool):
                raise ConfigError(f"cleanup.{key} must be true or false, got {getattr(self, key)!r}")
        minimum = {"cluster_min_points": 1, "nb_neighbors": 1, "min_neighbors": 1, "target_points": 1, "normal_neighbors": 3, "min_points": 1, "seed": 0}
        for key, low in minimum.items():
            value = getattr(self, key)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
                raise ConfigError(f"cleanup.{key} must be an integer, got {value!r}")
            if value < low:
                raise ConfigError(f"cleanup.{key} must be >= {low}, got {value}")
        for key in ("floor_distance", "floor_band", "floor_min_area_ratio", "cluster_eps", "std_ratio", "radius"):
            value = getattr(self, key)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value) or value <= 0:
                raise ConfigError(f"cleanup.{key} must be a number > 0, got {value!r}")
        shares = {"floor_min_share": (0, 1, False), "floor_max_below": (0, 1, True), "max_piece_share": (0, 1, False)}
        shares |= {"mesh_max_fragments": (0, 1, True), "mesh_max_nonmanifold": (0, 1, True), "join_min_share": (0, 1, True)}
        if isinstance(self.join_gap, bool) or not isinstance(self.join_gap, (int, float)) or not np.isfinite(self.join_gap) or self.join_gap < 0:
            raise ConfigError(f"cleanup.join_gap must be a number >= 0 (m), got {self.join_gap!r}")
        for key, (low, high, closed) in shares.items():
            value = getattr(self, key)
            ok = isinstance(value, (int, float)) and not isinstance(value, bool) and (low <= value <= high if closed else low < value <= high)
            if not ok:
                interval = f"[{low}, {high}]" if closed else f"({low}, {high}]"
                raise ConfigError(f"cleanup.{key} must lie in {interval}, got {value!r}")
        extent = tuple(self.auto_extent)
        if (
            len(extent) != 2
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in extent)
            or not 0 < extent[0] < extent[1] <= 10 * extent[0]
        ):
            raise ConfigError(f"cleanup.auto_extent must be (low, high) metres with 0 < low < high <= 10 * low, got {self.auto_extent!r}")
        object.__setattr__(self, "auto_extent", (float(extent[0]), float(extent[1])))

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["auto_extent"] = list(self.auto_extent)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> CleanupConfig:
        """Build from plain data; unknown keys or ill-typed values raise ConfigError."""
        from fusereg.config import build_dataclass

        return build_dataclass(cls, d, "cleanup")


@dataclasses.dataclass(frozen=True)
class CleanupStep:
    """One point-removing step: its ``name``, points ``removed`` and ``remaining``, ``seconds``."""

    name: str
    removed: int
    remaining: int
    seconds: float


@dataclasses.dataclass(frozen=True)
class CleanupReport:
    """What :func:`clean_scan` did to a scan.

    Attributes:
        name: the scan's name.
        input_points: points given.
        steps: the point-removing steps that ran, in order ("floor", "thin", "largest_cluster",
            "statistical_outliers", "radius_outliers", "downsample"); input_points minus the
            sum of ``removed`` is ``final_points``.
        units: the input's units ("m", "cm" or "mm").
        units_how: "given" or "auto".
        scale: factor applied to the input coordinates to get metres.
        up: (3,) unit up vector, in the scan's frame.
        up_how: "given", "floor normal" or "principal axis".
        floor_plane: (a, b, c, d) of the removed floor, a x + b y + c z + d = 0 in metres with
            (a, b, c) the unit normal pointing towards the body; None when no floor was removed.
        final_points: points returned.
        seconds: wall time of the whole cleanup.
        representation: "mesh" (the scan stayed a mesh, :func:`clean_mesh`) or "cloud".
        note: why a mesh was cleaned as a cloud (empty otherwise).
    """

    name: str
    input_points: int
    steps: tuple[CleanupStep, ...]
    units: str
    units_how: str
    scale: float
    up: tuple[float, float, float]
    up_how: str
    floor_plane: tuple[float, float, float, float] | None
    final_points: int
    seconds: float
    representation: str = "cloud"
    note: str = ""

    @property
    def removed(self) -> dict[str, int]:
        """Points removed per step name."""
        return {s.name: s.removed for s in self.steps}

    def summary(self) -> str:
        """A few human-readable lines."""
        up_label = _nearest_axis(np.asarray(self.up))
        what = "mesh vertices" if self.representation == "mesh" else "points"
        lines = [
            f"{self.name}: {self.input_points} -> {self.final_points} {what} in {self.seconds:.2f} s",
            f"  units: {self.units} ({self.units_how}), scale {self.scale:g} to metres",
            f"  up: {up_label} ({', '.join(f'{v:.3f}' for v in self.up)}) from {self.up_how}",
        ]
        if self.note:
            lines.append(f"  cleaned as a point cloud: {self.note}")
        if self.floor_plane is not None:
            a, b, c, d = self.floor_plane
            lines.append(f"  floor: {a:.3f} x {b:+.3f} y {c:+.3f} z {d:+.4f} = 0 (m)")
        width = max((len(s.name) for s in self.steps), default=0)
        for s in self.steps:
            lines.append(f"  {s.name:<{width}}  removed {s.removed:>8}  remaining {s.remaining:>8}  ({s.seconds:.2f} s)")
        return "\n".join(lines)

    def to_dict(self) -> dict:
        """Plain data (JSON-ready)."""
        d = dataclasses.asdict(self)
        d["steps"] = [dataclasses.asdict(s) for s in self.steps]
        d["up"] = list(self.up)
        d["floor_plane"] = None if self.floor_plane is None else list(self.floor_plane)
        return d


def clean_point_cloud(cloud: PointCloud, config: CleanupConfig = CleanupConfig()) -> tuple[PointCloud, CleanupReport]:
    """:func:`clean_scan` on a :class:`~fusereg.shapes.PointCloud` (its normals and name)."""
    return clean_scan(cloud.points, cloud.normals, config, name=cloud.name)


def clean_mesh(mesh: TriangleMesh, config: CleanupConfig = CleanupConfig()) -> tuple[TriangleMesh | PointCloud, CleanupReport]:
    """Clean a mesh scan, keeping it a mesh when it is clean enough (module doc).

    Steps: validate; units (as :func:`clean_scan`); a floor among the vertices sends the mesh to
    the cloud steps; coinciding vertices are welded and degenerate triangles dropped (only when
    there are any, so a clean mesh keeps its vertex order); pieces apart from the largest (by
    area) go when they are small, and a second large piece is refused as for clouds; too many
    non-manifold edges, or fragments holding more than ``mesh_max_fragments`` of the area, send
    the mesh to the cloud steps; a mesh of more than 1.25 x ``target_points`` vertices is
    decimated (Open3D's quadric decimation) to about ``target_points``.

    Returns the cleaned mesh (metres, the scan's frame), or the cleaned cloud of its vertices
    when a test failed (``report.note`` says which), and the :class:`CleanupReport`.
    """
    import open3d as o3d  # lazy: heavy import

    from fusereg.geometry.topology import components, largest_component, nonmanifold_share

    t_start = time.perf_counter()
    name = mesh.name
    pts, _ = _validate(mesh.vertices, None, name)
    faces = mesh.faces
    n_input = len(pts)
    steps: list[CleanupStep] = []

    def as_cloud(reason: str):
        logger.info("%s: cleaned as a point cloud of its vertices: %s", name, reason)
        normals = _vertex_normals(mesh.vertices, mesh.faces)
        cloud, report = clean_scan(mesh.vertices, normals, config, name=name)
        return cloud, dataclasses.replace(report, note=reason, seconds=time.perf_counter() - t_start)

    if not config.keep_mesh:
        return as_cloud("keep_mesh is off")
    units, units_how, scale = _detect_units(pts, config, name)
    pts = pts * scale
    if config.remove_floor and _find_floor(o3d, pts, config, name)[0] is not None:
        return as_cloud("a floor is part of the mesh")

    t0 = time.perf_counter()
    pts, faces = _weld(pts, faces)
    steps.append(CleanupStep("weld", n_input - len(pts), len(pts), time.perf_counter() - t0))

    t0, before = time.perf_counter(), len(pts)
    labels = components(faces, len(pts))
    areas = np.bincount(labels[faces[:, 0]], weights=TriangleMesh(pts, faces, name=name).face_areas(), minlength=labels.max() + 1)
    order = np.argsort(areas)[::-1]
    if len(order) > 1 and areas[order[1]] > config.max_piece_share * areas[order[0]]:
        raise ShapeError(
            f"{name}: several large disconnected pieces (the second holds {areas[order[1]] / areas[order[0]]:.0%} of the largest's area, "
            f"more than max_piece_share = {config.max_piece_share}); crop the mesh to one person"
        )
    fragments = 1.0 - areas[order[0]] / areas.sum()
    if fragments > config.mesh_max_fragments:
        return as_cloud(f"pieces apart from the main one hold {fragments:.1%} of its area (mesh_max_fragments = {config.mesh_max_fragments})")
    pts, faces = _submesh(pts, faces, labels == order[0])
    steps.append(CleanupStep("pieces", before - len(pts), len(pts), time.perf_counter() - t0))
    if len(pts) < config.min_points:
        raise ShapeError(f"{name}: only {len(pts)} vertices left in its main piece (min_points = {config.min_points}); lower min_points")

    share = nonmanifold_share(faces)
    if share > config.mesh_max_nonmanifold:
        return as_cloud(f"{share:.2%} of its edges are non-manifold (mesh_max_nonmanifold = {config.mesh_max_nonmanifold})")

    if config.downsample != "none" and len(pts) > 1.25 * config.target_points:
        t0, before = time.perf_counter(), len(pts)
        m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(pts), o3d.utility.Vector3iVector(faces))
        m = m.simplify_quadric_decimation(2 * config.target_points)
        m.remove_degenerate_triangles()
        m.remove_unreferenced_vertices()
        pts, faces = np.asarray(m.vertices).copy(), np.asarray(m.triangles).astype(np.int64)
        # Decimation may split off slivers; the geodesics need one piece.
        pts, faces = _submesh(pts, faces, largest_component(faces, len(pts)))
        steps.append(CleanupStep("decimate", before - len(pts), len(pts), time.perf_counter() - t0))

    out = TriangleMesh(pts, faces, name=name)
    up, up_how = (_principal_axis(pts), "principal axis") if config.up_axis == "auto" else (_AXIS_VECTORS[config.up_axis], "given")
    report = _report(name, n_input, steps, (units, units_how, scale), (up, up_how), None, len(pts), t_start, "mesh")
    logger.info("%s: cleaned as a mesh, %d -> %d vertices", name, n_input, len(pts))
    return out, report


def _report(name, n_input, steps, units, up, floor_plane, final, t_start, representation="cloud") -> CleanupReport:
    """The :class:`CleanupReport` of a cleanup: ``units`` is (units, how, scale), ``up`` (vector, how)."""
    return CleanupReport(
        name=name,
        input_points=n_input,
        steps=tuple(steps),
        units=units[0],
        units_how=units[1],
        scale=units[2],
        up=tuple(float(v) for v in up[0]),
        up_how=up[1],
        floor_plane=floor_plane,
        final_points=final,
        seconds=time.perf_counter() - t_start,
        representation=representation,
    )


def _vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    from fusereg.geometry.differential import outward_normals

    return outward_normals(TriangleMesh(vertices, faces))


def _weld(pts: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Weld coinciding vertices and drop degenerate or repeated triangles; a mesh that has none
    is returned as it is (vertex order kept)."""
    tol = WELD * max(float(np.ptp(pts, axis=0).max()), TINY)
    key = np.round(pts / tol).astype(np.int64)
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    if len(first) < len(pts):
        pts, faces = pts[first], inverse.ravel()[faces]
    keep = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
    _, unique = np.unique(np.sort(faces, axis=1), axis=0, return_index=True)
    repeated = np.ones(len(faces), bool)
    repeated[unique] = False
    keep &= ~repeated
    if not keep.all():
        faces = faces[keep]
    used = np.zeros(len(pts), bool)
    used[faces.ravel()] = True
    return _submesh(pts, faces, used) if not used.all() else (pts, faces)


def _submesh(pts: np.ndarray, faces: np.ndarray, keep: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The kept vertices and the triangles whose corners are all kept, re-indexed."""
    if keep.all():
        return pts, faces
    remap = np.full(len(pts), -1, dtype=np.int64)
    remap[keep] = np.arange(int(keep.sum()))
    faces = remap[faces]
    return pts[keep], faces[(faces >= 0).all(axis=1)]


def _take(points: np.ndarray, normals: np.ndarray | None, keep: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """The kept rows of the points and, when there are any, of their normals."""
    return points[keep], None if normals is None else normals[keep]


def clean_scan(
    points: np.ndarray,
    normals: np.ndarray | None = None,
    config: CleanupConfig = CleanupConfig(),
    name: str = "scan",
) -> tuple[PointCloud, CleanupReport]:
    """Clean a raw scan of one person: metres, no floor, no clutter or outliers, evenly thinned,
    outward normals.

    Args:
        points: (N, 3) coordinates in the scan's units.
        normals: optional (N, 3) normals, carried through when ``config.normals`` is False.
        config: the steps and their settings (see :class:`CleanupConfig`).
        name: the scan's name, used in messages and in the result.

    Returns:
        The cleaned cloud (metres, the scan's own frame, named ``name``) and a
        :class:`CleanupReport`.

    Up axis: a given ``config.up_axis`` wins. Otherwise, when a floor was removed, its normal
    pointing towards the body. Otherwise the principal axis of largest variance of the points
    left after the cluster and outlier steps (so clutter does not tilt it), snapped to the nearest
    coordinate axis and taken with a positive sign: a body's shape does not tell head from feet
    reliably, and scanners put +y or +z up. Pass ``up_axis`` when that guess is wrong; it only
    matters for the orientation of the normals and what the report says.

    Normals are fitted to ``normal_neighbors`` neighbours, oriented consistently by
    propagation over the neighbour graph (Open3D's consistent tangent plane), then all flipped
    when most of them point towards the vertical line through the centroid, so that they
    point outwards.

    Raises:
        ShapeError: bad coordinates (shape, NaN/Inf, empty, zero extent), units that cannot be
            detected, several large pieces, or fewer than ``config.min_points`` points left;
            every message names the scan and what to change.
    """
    import open3d as o3d  # lazy: heavy import

    t_start = time.perf_counter()
    pts, nrm = _validate(points, normals, name)
    n_input = len(pts)
    if len(pts) < config.min_points:
        raise ShapeError(f"{name}: only {len(pts)} points given, fewer than min_points = {config.min_points}; lower min_points")
    if hasattr(o3d.utility, "random"):
        o3d.utility.random.seed(int(config.seed))
    rng = np.random.default_rng(config.seed)
    steps: list[CleanupStep] = []

    def record(step: str, before: int, remaining: int, t0: float, relax: str):
        steps.append(CleanupStep(step, before - remaining, remaining, time.perf_counter() - t0))
        if remaining < config.min_points:
            raise ShapeError(f"{name}: only {remaining} points left after {step} (min_points = {config.min_points}); relax {relax}, or lower min_points")

    # Units.
    units, units_how, scale = _detect_units(pts, config, name)
    pts = pts * scale

    # Floor.
    floor_plane = None
    if config.remove_floor:
        t0, before = time.perf_counter(), len(pts)
        floor_plane, keep = _find_floor(o3d, pts, config, name)
        if floor_plane is not None:
            pts, nrm = _take(pts, nrm, keep)
        record("floor", before, len(pts), t0, "floor_distance (smaller), floor_min_share or floor_min_area_ratio (larger), or set remove_floor false")

    # A dense merged cloud (several cameras, a fusion) is thinned first: clustering 200k points
    # took half a minute, and the final count is far lower anyway.
    if config.downsample != "none" and len(pts) > _THIN_FACTOR * config.target_points:
        t0, before = time.perf_counter(), len(pts)
        pts, nrm = _downsample(o3d, pts, nrm, dataclasses.replace(config, target_points=2 * config.target_points), rng)
        record("thin", before, len(pts), t0, "target_points (larger)")

    # Largest cluster and outliers.
    for step, on, kept, relax in _clutter_steps(o3d, config, name):
        if on:
            t0, before = time.perf_counter(), len(pts)
            pts, nrm = _take(pts, nrm, kept(pts))
            record(step, before, len(pts), t0, relax)

    # Up axis (needs the cleaned points when it comes from the principal axis).
    up, up_how = _up_axis(pts, floor_plane, config)
    logger.info("%s: up %s (%s)", name, _nearest_axis(up), up_how)

    # Downsample.
    if config.downsample != "none":
        t0, before = time.perf_counter(), len(pts)
        pts, nrm = _downsample(o3d, pts, nrm, config, rng)
        record("downsample", before, len(pts), t0, "target_points (larger)")

    # Normals.
    if config.normals:
        nrm = _outward_normals(o3d, pts, up, config, name)

    cloud = PointCloud(pts, nrm, name=name)
    report = _report(name, n_input, steps, (units, units_how, scale), (up, up_how), floor_plane, len(pts), t_start)
    logger.info("%s: cleaned, %d -> %d points", name, report.input_points, report.final_points)
    return cloud, report


# --- steps -------------------------------------------------------------------------------------


def _clutter_steps(o3d, config: CleanupConfig, name: str):
    """The steps that remove clutter, in order: (name, switched on, points (n, 3) -> kept mask or
    sorted indices, what to relax when too few points are left)."""

    def survivors(result) -> np.ndarray:  # Open3D's (cloud, kept indices)
        return np.sort(np.asarray(result[1], dtype=np.int64))

    return (
        (
            "largest_cluster",
            config.keep_largest_cluster,
            lambda pts: _largest_cluster(o3d, pts, config, name),
            "cluster_eps (larger) or cluster_min_points (smaller)",
        ),
        (
            "statistical_outliers",
            config.statistical_outliers,
            lambda pts: survivors(_cloud(o3d, pts).remove_statistical_outlier(config.nb_neighbors, config.std_ratio)),
            "std_ratio (larger), or set statistical_outliers false",
        ),
        (
            "radius_outliers",
            config.radius_outliers,
            lambda pts: survivors(_cloud(o3d, pts).remove_radius_outlier(config.min_neighbors, config.radius)),
            "radius (larger) or min_neighbors (smaller)",
        ),
    )


def _up_axis(pts: np.ndarray, floor_plane, config: CleanupConfig) -> tuple[np.ndarray, str]:
    """(3,) up vector and how it was found: given, else the floor normal, else the principal axis."""
    if config.up_axis != "auto":
        return _AXIS_VECTORS[config.up_axis], "given"
    if floor_plane is not None:
        return np.asarray(floor_plane[:3]), "floor normal"
    return _principal_axis(pts), "principal axis"


def _validate(points, normals, name: str) -> tuple[np.ndarray, np.ndarray | None]:
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ShapeError(f"{name}: expected points of shape (N, 3), got {pts.shape}")
    if len(pts) == 0:
        raise ShapeError(f"{name}: no points")
    finite = np.isfinite(pts).all(axis=1)
    if not finite.all():
        raise ShapeError(f"{name}: {int((~finite).sum())} of {len(pts)} points have NaN or Inf coordinates")
    if np.ptp(pts, axis=0).max() <= 0:
        raise ShapeError(f"{name}: all {len(pts)} points coincide (zero extent)")
    nrm = None
    if normals is not None:
        nrm = np.asarray(normals, dtype=np.float64)
        if nrm.shape != pts.shape:
            raise ShapeError(f"{name}: normals {nrm.shape} do not match points {pts.shape}")
        if not np.isfinite(nrm).all():
            raise ShapeError(f"{name}: {int((~np.isfinite(nrm).all(axis=1)).sum())} normals have NaN or Inf components")
    return pts, nrm


def _detect_units(pts: np.ndarray, config: CleanupConfig, name: str) -> tuple[str, str, float]:
    if config.units != "auto":
        logger.debug("%s: units %s (given)", name, config.units)
        return config.units, "given", UNIT_SCALES[config.units]
    lo, hi = np.percentile(pts, [1, 99], axis=0)
    extent = float((hi - lo).max())
    low, high = config.auto_extent
    fits = [u for u, s in UNIT_SCALES.items() if low <= extent * s < high]
    if extent <= 0 or not fits:
        raise ShapeError(
            f"{name}: cannot detect units: the robust bounding box (1st-99th percentile) is {extent:.4g} units across, "
            f"which is not {low:g}-{high:g} m in m, cm or mm; pass units ('m', 'cm' or 'mm')"
        )
    units = fits[0]
    logger.info("%s: units detected as %s (robust extent %.4g, %.3g m)", name, units, extent, extent * UNIT_SCALES[units])
    return units, "auto", UNIT_SCALES[units]


def _cloud(o3d, pts: np.ndarray, nrm: np.ndarray | None = None):
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    if nrm is not None:
        pcd.normals = o3d.utility.Vector3dVector(nrm)
    return pcd


def _find_floor(o3d, pts: np.ndarray, config: CleanupConfig, name: str):
    """(plane or None, keep mask). The RANSAC plane is refitted to its inliers by least squares;
    the floor layer around it is measured (:func:`_floor_layer`), and the plane is accepted as
    the floor only when it passes the three tests of :class:`CleanupConfig`."""
    keep_all = np.ones(len(pts), bool)
    if len(pts) < _RANSAC_N:
        return None, keep_all
    _, inliers = _cloud(o3d, pts).segment_plane(config.floor_distance, _RANSAC_N, _RANSAC_ITERATIONS)
    inliers = np.asarray(inliers, dtype=np.int64)
    if len(inliers) < _RANSAC_N:
        return None, keep_all
    centre = pts[inliers].mean(axis=0)
    basis = np.linalg.svd(pts[inliers] - centre, full_matrices=False)[2]  # rows: in-plane, in-plane, normal
    normal = basis[2]
    signed = (pts - centre) @ normal
    near = np.abs(signed) <= config.floor_distance
    if (signed[~near] < 0).sum() > (signed[~near] > 0).sum():
        normal, signed = -normal, -signed
    on, bottom = _floor_layer(signed, pts @ basis[:2].T, config)
    below = ~on & (signed < bottom)
    above = ~(on | below)
    share = on.mean()
    below_share = below.sum() / max(len(pts) - on.sum(), 1)
    area_ratio = _box_area(pts[on], centre, basis[:2]) / max(_box_area(pts[above], centre, basis[:2]), TINY)
    if share < config.floor_min_share or below_share > config.floor_max_below or area_ratio < config.floor_min_area_ratio:
        logger.info(
            "%s: no floor (best plane: %.1f%% of the points, %.1f%% of the rest below it, %.2f times the area of the rest)",
            name,
            100 * share,
            100 * below_share,
            area_ratio,
        )
        return None, keep_all
    plane = (*(float(v) for v in normal), float(-normal @ centre))
    logger.info("%s: floor with %d points removed, %d below it", name, int(on.sum()), int(below.sum()))
    return plane, above


def _floor_layer(height: np.ndarray, flat: np.ndarray, config: CleanupConfig, ankles: float = 0.1, cell: float = 0.03) -> tuple[np.ndarray, float]:
    """The points of the floor layer around a plane, given each point's ``height`` above it (m)
    and its position ``flat`` (n, 2) on it: ((n,) bool, the layer's bottom height). Cameras
    calibrated a centimetre or two apart each see the floor elsewhere, so a merged cloud's floor
    is a layer several centimetres thick, and a 1 cm band around one plane leaves most of it (and
    reads it as body below a plane that cuts the body). The layer is measured away from the
    feet, outside the footprint of the points between the layer and ``ankles`` m above the plane
    (grid cells of ``cell`` m holding 3 or more of them: stray points do not make a footprint;
    arms held out above the floor do not count), within ``floor_band`` of
    the plane: it spans their heights' 0.5th to 99.5th percentile. Within the footprint only the
    ``floor_distance`` band goes, so that soles stay (unless the cell has no point just above the
    layer: floor seen under a raised foot); toes lower than the layer's top go with it
    (the footprint of the shins, 30 cm up in 5 cm cells, left a skirt of floor 10-15 cm around
    each foot: 2.4-3.2 % of a multi-camera cloud more than 5 cm off the body, 0.8-0.9 % now)."""
    near = np.abs(height) <= config.floor_distance
    if config.floor_band <= config.floor_distance or np.mean(height > 3 * ankles) < 0.3:
        return near, -config.floor_distance  # no body stands on this plane (the front of a one-view scan, a wall)
    legs = (height > config.floor_band) & (height <= ankles)
    cells = np.floor(flat / cell).astype(np.int64)
    found, counts = np.unique(cells[legs], axis=0, return_counts=True)
    footprint = {(i, j) for (i, j) in found[counts >= 3].tolist()}
    clear = np.array([c not in footprint for c in map(tuple, cells.tolist())])
    around = clear & (np.abs(height) <= config.floor_band)
    if around.sum() < 100:
        return near, -config.floor_distance
    low, high = np.percentile(height[around], [0.5, 99.5])
    low, high = min(low, -config.floor_distance), max(high, config.floor_distance)
    layer = (height >= low) & (height <= high)
    # Under a raised foot (a heel lifted, a knee bent) the floor shows below it with a gap: a
    # footprint cell with no point just above the layer holds floor, not a foot standing on it.
    bridge = {c for c in map(tuple, cells[(height > high) & (height <= high + _FLOOR_BRIDGE)].tolist())}
    loose = np.array([c not in bridge for c in map(tuple, cells.tolist())])
    return near | (layer & (clear | loose)), float(low)


def _box_area(pts: np.ndarray, centre: np.ndarray, axes: np.ndarray) -> float:
    """Area of the 5th-95th percentile box of ``pts`` projected on the plane spanned by ``axes`` (2, 3)."""
    if len(pts) < 2:
        return 0.0
    lo, hi = np.percentile((pts - centre) @ axes.T, [5, 95], axis=0)
    return float(np.prod(hi - lo))


def _largest_cluster(o3d, pts: np.ndarray, config: CleanupConfig, name: str) -> np.ndarray:
    labels = np.asarray(_cloud(o3d, pts).cluster_dbscan(config.cluster_eps, config.cluster_min_points), dtype=np.int64)
    sizes = np.bincount(labels[labels >= 0]) if (labels >= 0).any() else np.zeros(0, np.int64)
    if len(sizes) == 0:
        raise ShapeError(
            f"{name}: DBSCAN found no cluster among {len(pts)} points (cluster_eps = {config.cluster_eps} m, "
            f"cluster_min_points = {config.cluster_min_points}); raise cluster_eps, lower cluster_min_points, or check units"
        )
    order = np.argsort(sizes)[::-1]
    if len(sizes) > 1 and sizes[order[1]] > config.max_piece_share * sizes[order[0]]:
        top = ", ".join(str(int(s)) for s in sizes[order[:4]])
        raise ShapeError(
            f"{name}: several large disconnected pieces (largest clusters: {top} of {len(pts)} points); the second holds "
            f"{sizes[order[1]] / sizes[order[0]]:.0%} of the largest, more than max_piece_share = {config.max_piece_share}. "
            f"Crop the scan to one person, or raise cluster_eps if these are parts of one body"
        )
    keep = labels == order[0]
    if config.join_gap > 0:
        from scipy.spatial import cKDTree

        # Parts of the body beyond a gap (cleanup config doc), nearest first, until none is near.
        rest = [c for c in order[1:] if sizes[c] >= config.join_min_share * sizes[order[0]]]
        while rest:
            tree = cKDTree(pts[keep])
            gaps = [float(tree.query(pts[labels == c], distance_upper_bound=config.join_gap)[0].min()) for c in rest]
            k = int(np.argmin(gaps))
            if not gaps[k] <= config.join_gap:
                break
            keep |= labels == rest.pop(k)
    return keep


def _principal_axis(pts: np.ndarray) -> np.ndarray:
    centred = pts - pts.mean(axis=0)
    axis = np.linalg.eigh(centred.T @ centred)[1][:, -1]
    i = int(np.argmax(np.abs(axis)))
    return np.eye(3)[i]


def _downsample(o3d, pts, nrm, config: CleanupConfig, rng: np.random.Generator):
    target = config.target_points
    if len(pts) <= target:
        return pts, nrm
    if config.downsample == "random":
        idx = np.sort(rng.choice(len(pts), size=target, replace=False))
        return pts[idx], None if nrm is None else nrm[idx]
    pcd = _cloud(o3d, pts, nrm)
    if config.downsample == "farthest":
        out = pcd.farthest_point_down_sample(target, int(rng.integers(len(pts))))
    else:
        out = _voxel_to_target(pcd, target, pts)
    new_pts = np.asarray(out.points).copy()
    new_nrm = None
    if nrm is not None:
        new_nrm = np.asarray(out.normals).copy()
        norm = np.linalg.norm(new_nrm, axis=1, keepdims=True)
        new_nrm = np.divide(new_nrm, norm, out=new_nrm, where=norm > 0)
    return new_pts, new_nrm


def _voxel_to_target(pcd, target: int, pts: np.ndarray):
    """Bisection on log(voxel size): the count falls (almost monotonically) as voxels grow."""
    lo, hi = np.log(np.ptp(pts, axis=0).max() * 1e-5), np.log(np.ptp(pts, axis=0).max())
    best, best_err = None, np.inf
    for _ in range(_VOXEL_TRIALS):
        mid = 0.5 * (lo + hi)
        out = pcd.voxel_down_sample(float(np.exp(mid)))
        count = len(out.points)
        err = abs(count - target)
        if err < best_err:
            best, best_err = out, err
        if err <= _VOXEL_TOLERANCE * target:
            break
        if count > target:
            lo = mid
        else:
            hi = mid
    return best


def _outward_normals(o3d, pts: np.ndarray, up: np.ndarray, config: CleanupConfig, name: str) -> np.ndarray:
    if len(pts) < 4:
        raise ShapeError(f"{name}: {len(pts)} points are too few to estimate normals; raise min_points or set normals false")
    pcd = _cloud(o3d, pts)
    k = min(config.normal_neighbors, len(pts) - 1)
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(k))
    pcd.orient_normals_consistent_tangent_plane(k)
    nrm = np.asarray(pcd.normals).copy()
    up = up / np.linalg.norm(up)
    rel = pts - pts.mean(axis=0)
    radial = rel - np.outer(rel @ up, up)
    if np.sum(np.einsum("ij,ij->i", nrm, radial) < 0) > len(pts) / 2:
        nrm = -nrm
    return nrm


def _nearest_axis(v: np.ndarray) -> str:
    i = int(np.argmax(np.abs(v)))
    return ("+" if v[i] >= 0 else "-") + "xyz"[i]
