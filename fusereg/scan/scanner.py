"""A virtual scanner: ray-cast point clouds of a mesh whose every point knows where it came from.

Tests, benchmarks and the demo need scans that look like a real body scanner's or depth camera's
output (one side only, noisy, with holes, stray points, a floor) *and* an exact answer. This
module casts rays at a :class:`~fusereg.shapes.TriangleMesh` with Open3D's ``RaycastingScene``
and keeps, for every hit, the triangle and the barycentric coordinates of the true surface point.

Camera model
    ``n_views`` pinhole cameras of ``width`` x ``height`` square pixels and vertical field of view
    ``fov_deg``, each at ``distance`` metres from the centre of the body's bounding box, looking at
    that centre, with the body's up vector as the image's up. Camera ``k`` sits at azimuth
    ``azimuths_deg[k]`` about the up axis (0 = in front of the body, increasing counter-clockwise
    seen from above, i.e. towards the body's left when ``front`` and ``up`` follow the rules
    below) and ``elevation_deg`` above the horizontal plane through the centre. One ray per pixel
    centre; the first surface it meets is the hit.

Degradations, in this order (each drawn from its own seeded stream, so switching one on or off
or changing its strength never changes what the others do)
    1. grazing dropout: a hit whose ray meets the surface more than ``max_grazing_deg`` from the
       triangle's normal is lost (real sensors lose silhouettes first);
    2. random dropout: each remaining hit is lost with probability ``dropout``;
    3. missing regions: ``n_holes`` balls centred on random body hits, radii uniform in
       ``hole_radius``, remove every body hit inside them, in all views (hair, dark clothes);
    4. depth noise: each hit moves along its own ray by a normal deviate of ``noise_sigma``
       metres, so the triangle and barycentric truth stay exact;
    5. outliers: ``outlier_fraction`` of the final cloud is uniform random points in the body's
       bounding box enlarged by ``outlier_margin`` of its extent on every side;
    6. ``max_points``: a uniform random subset of that many points (order kept).
    A floor (``floor=True``) is a square of side ``floor_extent`` perpendicular to up, ``floor_gap``
    below the body's lowest point; it is hit, dropped and made noisy like the body.

Truth
    :class:`VirtualScan` stores per point its triangle (-1 for floor and outliers) and
    barycentric coordinates. Because the truth is a (triangle, weights) pair rather than a
    position, :meth:`VirtualScan.truth_points` evaluates it on *any* mesh with the same faces:
    a scan of one FAUST registration has known correspondence to every other FAUST shape.

Kinds
    The degradations above are those of kind ``"rays"`` (the default). Profiles of kind
    ``"depth"`` and ``"fusion"`` cast the same rays and apply 1-3, then model a time-of-flight
    depth sensor instead of 4 (flying pixels, depth-dependent noise, quantization, camera pose
    errors; ``"fusion"`` fuses the frames as a TSDF and keeps the mesh's vertices), then 5-6;
    see :mod:`fusereg.scan.capture`. A ``garment_offset`` (any kind) scans the body pushed out by
    a loose garment.

Profiles
    :data:`PROFILES` holds ``"body_scanner"`` (8 views around, ~1 mm noise, little dropout, no
    holes: about 49k points on FAUST tr_reg_000) and ``"depth_camera"`` (one frontal view, 5 mm
    noise, grazing dropout, three holes: about 14k points); outliers and the floor are off in
    both. The Kinect v2-like ``"kinect_view"`` (one frontal depth frame, ~15k points on an Anny
    body), ``"multi_camera"`` (six miscalibrated depth cameras and a floor, ~240k points) and
    ``"kinect_fusion"`` (36 frames around, fused: ~50k vertices) have their noise tuned against
    real captures of the same kinds. Change any with ``dataclasses.replace(profile, ...)`` or the
    keyword arguments of :func:`scan_mesh`. All lengths are metres.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import math
from pathlib import Path

import numpy as np

from fusereg.errors import ConfigError, FuseregError, ShapeError
from fusereg.geometry.differential import face_normals, unit, vertex_normals
from fusereg.scan import capture
from fusereg.shapes import PointCloud, TriangleMesh, surface_points
from fusereg.tolerances import NONZERO, TINY

__all__ = [
    "KINDS",
    "PROFILES",
    "ScannerProfile",
    "VirtualScan",
    "default_front",
    "default_up",
    "landmark_front",
    "load_scan_truth",
    "save_scan",
    "scan_mesh",
]

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class ScannerProfile:
    """How a virtual scanner sees a body. Lengths in metres, angles in degrees.

    Attributes:
        name: label stored with every scan.
        n_views: number of cameras (>= 1).
        azimuths_deg: azimuth of each camera about the up axis, 0 = in front of the body; None
            spreads the ``n_views`` evenly around, starting in front (0, 360/n, ...).
        elevation_deg: camera height as an angle above the horizontal plane through the body's
            centre, in (-90, 90).
        distance: camera distance from the centre of the body's bounding box (m, > 0).
        width: image width in pixels (>= 1).
        height: image height in pixels (>= 1).
        fov_deg: vertical field of view of the pinhole, in (0, 180); pixels are square.
        noise_sigma: standard deviation of the depth noise along each ray (m, >= 0).
        dropout: probability that any hit is lost, in [0, 1).
        max_grazing_deg: hits whose ray meets the surface more than this far from the normal are
            lost, in (0, 90]; 90 keeps every hit.
        n_holes: number of missing regions (>= 0).
        hole_radius: (min, max) radius of the missing regions (m, 0 <= min <= max).
        outlier_fraction: fraction of the final cloud that is random points, in [0, 1).
        outlier_margin: outliers fill the body's bounding box enlarged by this fraction of its
            extent on every side (>= 0).
        floor: add a floor plane below the body.
        floor_extent: side of the square floor, centred under the body (m, > 0).
        floor_gap: floor height below the body's lowest point (m, >= 0).
        max_points: keep at most this many points (a seeded uniform subset); None keeps all.
        kind: how the views become a cloud, one of :data:`KINDS`: ``"rays"`` (each ray's hit,
            the degradations above), ``"depth"`` (time-of-flight depth frames with flying pixels
            and per-camera pose errors, merged) or ``"fusion"`` (those frames fused as a TSDF,
            the mesh's vertices); see :mod:`fusereg.scan.capture`. The fields below marked
            *depth* apply to ``"depth"`` and ``"fusion"``, *fusion* to ``"fusion"`` only; a kind
            refuses fields it does not use unless they keep their defaults.
        garment_offset: loose clothing: the scanned surface is the body pushed out along its
            vertex normals by this much (m, >= 0), which joins limbs closer than twice the offset
            (legs pressed together, arms against the torso); the truth stays on the body (the
            garment's triangle and barycentric, evaluated on the body).
        noise_depth: *depth* time-of-flight noise growing with depth z: adds ``noise_depth *
            z^2`` to ``noise_sigma`` (m per m^2, >= 0).
        noise_grazing: *depth* noise growing at grazing angles theta: adds ``noise_grazing *
            (theta / (90 deg - theta))^2`` (m, >= 0).
        depth_step: *depth* depth quantization (m, >= 0; 0 keeps it continuous).
        flying_pixels: *depth* probability that the far pixel of a depth edge returns a mixed
            depth between the two surfaces, in [0, 1].
        background_distance: *depth* pixels that see no surface see a background this far behind
            the body's centre (m, > 0): flying pixels reach towards it.
        calibration_shift: *depth* each camera's pose is off by a translation of this length
            (m, >= 0) along a seeded random direction ...
        calibration_angle_deg: *depth* ... and by a rotation of this angle about a seeded random
            axis through the body's centre, in [0, 180).
        drift_shift: *depth* RMS translation (m, >= 0) that a random walk of the camera pose
            reaches at the last frame (Kinect Fusion tracking drift); frame 0 is exact.
        drift_angle_deg: *depth* the same walk's RMS rotation at the last frame, in [0, 180).
        truth_radius: *depth* a point no single ray gives (flying pixel, fused vertex) takes the
            nearest surface point as its truth when it is within this distance (m, > 0), else
            none (triangle -1, not body).
        voxel_size: *fusion* TSDF voxel edge (m, > 0).
        tsdf_trunc: *fusion* TSDF truncation distance (m, >= ``voxel_size``).
    """

    name: str = "custom"
    n_views: int = 8
    azimuths_deg: tuple[float, ...] | None = None
    elevation_deg: float = 10.0
    distance: float = 2.5
    width: int = 160
    height: int = 240
    fov_deg: float = 45.0
    noise_sigma: float = 0.001
    dropout: float = 0.0
    max_grazing_deg: float = 90.0
    n_holes: int = 0
    hole_radius: tuple[float, float] = (0.03, 0.08)
    outlier_fraction: float = 0.0
    outlier_margin: float = 0.1
    floor: bool = False
    floor_extent: float = 2.0
    floor_gap: float = 0.002
    max_points: int | None = None
    kind: str = "rays"
    garment_offset: float = 0.0
    noise_depth: float = 0.0
    noise_grazing: float = 0.0
    depth_step: float = 0.0
    flying_pixels: float = 0.0
    background_distance: float = 0.5
    calibration_shift: float = 0.0
    calibration_angle_deg: float = 0.0
    drift_shift: float = 0.0
    drift_angle_deg: float = 0.0
    truth_radius: float = 0.03
    voxel_size: float = 0.006
    tsdf_trunc: float = 0.024

    def __post_init__(self):
        def fail(field: str, requirement: str):
            value = getattr(self, field)
            raise ConfigError(f"scanner profile {self.name!r}: {field} {requirement}, got {value!r}")

        def number(field: str) -> float:
            value = getattr(self, field)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                fail(field, "must be a finite number")
            return float(value)

        def integer(field: str, low: int):
            value = getattr(self, field)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
                fail(field, "must be an integer")
            if value < low:
                fail(field, f"must be >= {low}")

        if not isinstance(self.name, str) or not self.name:
            fail("name", "must be a non-empty string")
        integer("n_views", 1)
        integer("width", 1)
        integer("height", 1)
        integer("n_holes", 0)
        if self.max_points is not None:
            integer("max_points", 1)
        if self.azimuths_deg is not None:
            try:
                az = tuple(float(a) for a in self.azimuths_deg)
            except (TypeError, ValueError):
                fail("azimuths_deg", "must be a sequence of numbers or None")
            if len(az) != self.n_views or not all(math.isfinite(a) for a in az):
                fail("azimuths_deg", f"must hold n_views = {self.n_views} finite angles")
            object.__setattr__(self, "azimuths_deg", az)
        ranges = {  # field: (low, high, low inclusive, high inclusive)
            "elevation_deg": (-90, 90, False, False),
            "distance": (0, math.inf, False, False),
            "fov_deg": (0, 180, False, False),
            "noise_sigma": (0, math.inf, True, False),
            "dropout": (0, 1, True, False),
            "max_grazing_deg": (0, 90, False, True),
            "outlier_fraction": (0, 1, True, False),
            "outlier_margin": (0, math.inf, True, False),
            "floor_extent": (0, math.inf, False, False),
            "floor_gap": (0, math.inf, True, False),
            "garment_offset": (0, math.inf, True, False),
            "noise_depth": (0, math.inf, True, False),
            "noise_grazing": (0, math.inf, True, False),
            "depth_step": (0, math.inf, True, False),
            "flying_pixels": (0, 1, True, True),
            "background_distance": (0, math.inf, False, False),
            "calibration_shift": (0, math.inf, True, False),
            "calibration_angle_deg": (0, 180, True, False),
            "drift_shift": (0, math.inf, True, False),
            "drift_angle_deg": (0, 180, True, False),
            "truth_radius": (0, math.inf, False, False),
            "voxel_size": (0, math.inf, False, False),
            "tsdf_trunc": (0, math.inf, False, False),
        }
        for field, (low, high, low_in, high_in) in ranges.items():
            v = number(field)
            if (v < low or (v == low and not low_in)) or (v > high or (v == high and not high_in)):
                fail(field, f"must lie in {'[' if low_in else '('}{low}, {high}{']' if high_in else ')'}")
        try:
            lo, hi = (float(r) for r in self.hole_radius)
        except (TypeError, ValueError):
            fail("hole_radius", "must be a pair (min, max) of numbers")
        if not (math.isfinite(lo) and math.isfinite(hi) and 0 <= lo <= hi):
            fail("hole_radius", "must satisfy 0 <= min <= max")
        object.__setattr__(self, "hole_radius", (lo, hi))
        if not isinstance(self.floor, bool):
            fail("floor", "must be True or False")
        if self.kind not in KINDS:
            fail("kind", f"must be one of {', '.join(KINDS)}")
        if self.tsdf_trunc < self.voxel_size:
            fail("tsdf_trunc", f"must be >= voxel_size = {self.voxel_size!r}")
        defaults = _field_defaults()
        for field in (*_DEPTH_FIELDS, *_FUSION_FIELDS):
            if field not in _KIND_FIELDS[self.kind] and getattr(self, field) != defaults[field]:
                fail(field, f"is not used by kind {self.kind!r} and must keep its default {defaults[field]!r}")

    def azimuths(self) -> np.ndarray:
        """(V,) camera azimuths in degrees (``azimuths_deg``, or evenly around from the front)."""
        if self.azimuths_deg is not None:
            return np.asarray(self.azimuths_deg, dtype=np.float64)
        return 360.0 * np.arange(self.n_views) / self.n_views


def _field_defaults() -> dict:
    return {f.name: f.default for f in dataclasses.fields(ScannerProfile)}


#: The ways a profile turns its views into a cloud (:attr:`ScannerProfile.kind`).
KINDS = ("rays", "depth", "fusion")
_DEPTH_FIELDS = (
    "noise_depth",
    "noise_grazing",
    "depth_step",
    "flying_pixels",
    "background_distance",
    "calibration_shift",
    "calibration_angle_deg",
    "drift_shift",
    "drift_angle_deg",
    "truth_radius",
)
_FUSION_FIELDS = ("voxel_size", "tsdf_trunc")
_KIND_FIELDS = {"rays": (), "depth": _DEPTH_FIELDS, "fusion": _DEPTH_FIELDS + _FUSION_FIELDS}

# The Kinect v2 depth camera: 512 x 424 pixels, about 70 x 60 degrees, 0.5-4.5 m. Its time-of-
# flight noise figures are tuned so that capture_noise reads on these profiles about what it reads
# on real Kinect v2 captures (proto script sensor_statistics; real files stay outside the package).
_KINECT = {
    "width": 512,
    "height": 424,
    "fov_deg": 60.0,
    "noise_sigma": 0.0007,
    "noise_depth": 0.0001,
    "noise_grazing": 0.0006,
    "depth_step": 0.001,
    "max_grazing_deg": 75.0,
    "dropout": 0.01,
}

PROFILES: dict[str, ScannerProfile] = {
    # A multi-camera body scanner booth: 8 columns around the body, cameras a little above the
    # waist, millimetre noise. About 49k points on a 1.7 m body (FAUST tr_reg_000).
    "body_scanner": ScannerProfile(
        name="body_scanner",
        n_views=8,
        elevation_deg=10.0,
        distance=2.5,
        width=160,
        height=240,
        fov_deg=45.0,
        noise_sigma=0.001,
        dropout=0.02,
        max_grazing_deg=80.0,
        n_holes=0,
    ),
    # One consumer depth camera (Kinect-like) in front of the body, slightly above it: one side
    # only, noisier, silhouettes lost, a few missing patches. About 14k points on a 1.7 m body.
    "depth_camera": ScannerProfile(
        name="depth_camera",
        n_views=1,
        elevation_deg=10.0,
        distance=2.5,
        width=240,
        height=360,
        fov_deg=45.0,
        noise_sigma=0.005,
        dropout=0.03,
        max_grazing_deg=70.0,
        n_holes=3,
        hole_radius=(0.03, 0.08),
    ),
    # A Kinect v2 moved once around the body (36 frames) and fused as Kinect Fusion does: a
    # smooth, blobby vertex cloud, limbs closer than the truncation joined, doubled layers where
    # the drifting frames disagree. The drift (2 cm, 2 degrees by the last frame) is more than
    # tracking alone (real captures, a person turning before a fixed sensor, also sway): 90th
    # percentile thickness 14-25 mm on Anny bodies, against 32 mm on a real fused capture whose
    # person moved; 3 cm matched that, but shifted the whole surface 13-32 mm (90th percentile)
    # from the body, more than any registration may be judged by.
    "kinect_fusion": ScannerProfile(
        name="kinect_fusion",
        kind="fusion",
        n_views=36,
        elevation_deg=10.0,
        distance=2.3,
        **_KINECT,
        flying_pixels=0.02,
        drift_shift=0.02,
        drift_angle_deg=2.0,
        voxel_size=0.0075,
        tsdf_trunc=0.03,
    ),
    # One Kinect v2 depth frame from the front: time-of-flight noise, depth in millimetre steps,
    # flying pixels trailing behind the silhouette.
    "kinect_view": ScannerProfile(
        name="kinect_view",
        kind="depth",
        n_views=1,
        elevation_deg=10.0,
        distance=2.2,
        **_KINECT,
        flying_pixels=0.02,
    ),
    # Six fixed depth cameras at 60 degrees, each calibrated a little off (1.5 cm, 1.5 degrees):
    # where two or three see the same surface it is doubled (a surface 2-3 cm thick: 90th
    # percentile thickness 31-35 mm on Anny bodies); flying pixels at every silhouette; a floor.
    # Six rather than four: with four, most of the surface is seen by one camera only. At 2 cm and
    # 2 degrees even a fit from the true correspondences was 21-23 mm from the true body.
    "multi_camera": ScannerProfile(
        name="multi_camera",
        kind="depth",
        n_views=6,
        elevation_deg=15.0,
        distance=2.3,
        **_KINECT,
        flying_pixels=0.05,
        calibration_shift=0.015,
        calibration_angle_deg=1.5,
        floor=True,
        floor_extent=1.2,
    ),
}


# --- results -----------------------------------------------------------------------------------


def _faces_digest(faces: np.ndarray) -> str:
    faces = np.ascontiguousarray(faces, dtype="<i8")
    h = hashlib.sha256(str(faces.shape).encode())
    h.update(faces.tobytes())
    return h.hexdigest()[:20]


@dataclasses.dataclass(frozen=True, eq=False)
class VirtualScan:
    """A virtual scan and its exact truth. N points, V cameras; lengths in metres.

    Attributes:
        points: (N, 3) float64 measured positions (truth moved along the ray by the noise; kinds
            ``"depth"`` and ``"fusion"`` also move them by the camera pose errors).
        normals: (N, 3) float64 unit normal of the hit triangle (or floor), turned towards the
            camera that saw it (outwards on a closed, outward-wound body); random unit vectors
            for outliers. Kind ``"fusion"``: the fused mesh's vertex normals (outwards).
        triangle: (N,) int64 body triangle of the true surface point; -1 for floor points,
            outliers and points (flying pixels, fused vertices) with no body surface within
            the profile's ``truth_radius``.
        barycentric: (N, 3) float64 weights of the triangle's corners at the true surface point
            (rows sum to 1, all >= 0); NaN rows where ``triangle`` is -1. For a point no single
            ray hit (flying pixel, fused vertex): the nearest surface point.
        view: (N,) int64 camera that saw the point (kind ``"fusion"``: the frame that faced the
            vertex most squarely); -1 for outliers.
        is_body: (N,) bool, True where ``triangle`` is a body triangle.
        profile: name of the :class:`ScannerProfile` used.
        cameras: (V, 3) float64 camera positions.
        up: (3,) unit up vector used; front: (3,) unit direction the body faces (azimuth 0).
        seed: the seed of the scan.
        faces_digest: fingerprint of the scanned mesh's faces; :meth:`truth_points` refuses
            meshes with other connectivity.
    """

    points: np.ndarray
    normals: np.ndarray
    triangle: np.ndarray
    barycentric: np.ndarray
    view: np.ndarray
    is_body: np.ndarray
    profile: str
    cameras: np.ndarray
    up: np.ndarray
    front: np.ndarray
    seed: int
    faces_digest: str

    def __len__(self) -> int:
        return len(self.points)

    def _check_faces(self, faces) -> np.ndarray:
        faces = np.asarray(faces)
        if faces.ndim != 2 or faces.shape[1] != 3:
            raise ShapeError(f"faces: expected shape (M, 3), got {faces.shape}")
        if _faces_digest(faces) != self.faces_digest:
            raise ShapeError(
                f"faces ({len(faces)} triangles) differ from the scanned mesh's: the scan's truth applies only to meshes with the same connectivity"
            )
        return faces.astype(np.int64, copy=False)

    def truth_points(self, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
        """(N, 3) true surface point of every body hit on the mesh ``vertices`` (Nv, 3),
        ``faces`` (M, 3) with the scanned mesh's connectivity; NaN rows for non-body points."""
        faces = self._check_faces(faces)
        vertices = np.asarray(vertices, dtype=np.float64)
        if vertices.ndim != 2 or vertices.shape[1] != 3 or (faces.size and faces.max() >= len(vertices)):
            raise ShapeError(f"vertices: expected shape (Nv, 3) covering the faces, got {vertices.shape}")
        out = np.full((len(self), 3), np.nan)
        body = self.triangle >= 0
        out[body] = surface_points(vertices, faces, self.triangle[body], self.barycentric[body])
        return out

    def nearest_vertex(self, faces: np.ndarray, vertices: np.ndarray | None = None) -> np.ndarray:
        """(N,) int64 corner of each body hit's triangle that is nearest the true point; -1 for
        non-body points. Without ``vertices`` the corner of largest barycentric weight; with
        ``vertices`` (Nv, 3) (any mesh of the same connectivity) the Euclidean nearest corner."""
        faces = self._check_faces(faces)
        out = np.full(len(self), -1, dtype=np.int64)
        body = self.triangle >= 0
        ids = faces[self.triangle[body]]  # (n, 3)
        if vertices is None:
            pick = np.argmax(self.barycentric[body], axis=1)
        else:
            vertices = np.asarray(vertices, dtype=np.float64)
            truth = self.truth_points(vertices, faces)[body]
            pick = np.argmin(np.linalg.norm(vertices[ids] - truth[:, None], axis=2), axis=1)
        out[body] = ids[np.arange(len(ids)), pick]
        return out

    def to_point_cloud(self, name: str = "scan") -> PointCloud:
        """The measured points and normals as a :class:`~fusereg.shapes.PointCloud`."""
        return PointCloud(self.points, self.normals, name=name)


# --- the scanner -------------------------------------------------------------------------------


def _unit(v, what: str) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64).reshape(-1)
    if v.shape != (3,) or not np.isfinite(v).all() or np.linalg.norm(v) < TINY:
        raise ConfigError(f"{what}: expected a non-zero 3-vector, got {v.tolist()}")
    return v / np.linalg.norm(v)


def default_up(vertices: np.ndarray) -> np.ndarray:
    """(3,) the coordinate axis of largest extent, positive direction (a standing body)."""
    axis = int(np.argmax(np.ptp(vertices, axis=0)))
    return np.eye(3)[axis]


def default_front(vertices: np.ndarray, up: np.ndarray) -> np.ndarray:
    """(3,) the direction the body faces when none is given.

    The body's width axis ``w`` is the coordinate axis, other than the one nearest ``up``, of
    largest extent (shoulders and arms); the body is taken to have its left side towards +w, so
    it faces ``w x up``, along the axis of smallest extent. This is the common convention of body
    models: y up facing +z (SMPL, FAUST) and z up facing -y (Blender, Anny), x to the left.
    """
    up = _unit(up, "up")
    up_axis = int(np.argmax(np.abs(up)))
    extent = np.ptp(vertices, axis=0).astype(np.float64)
    extent[up_axis] = -np.inf
    w = np.eye(3)[int(np.argmax(extent))]
    front = np.cross(w, up)
    return front / np.linalg.norm(front)


def landmark_front(landmarks: np.ndarray, up: np.ndarray) -> np.ndarray:
    """(3,) the direction a body faces from its landmarks (5, 3) in HUMAN_LANDMARKS order (head,
    right hand, right foot, left foot, left hand): ``up x right`` with right from the left foot to
    the right foot, across ``up``. Safer than :func:`default_front` when the arms reach forward or
    the legs spread: the extents then swap and a "front" camera sees the side (FAUST tr_reg_003,
    016, 068)."""
    up = _unit(up, "up")
    right = np.asarray(landmarks[2], dtype=np.float64) - np.asarray(landmarks[3], dtype=np.float64)
    right = _unit(right - (right @ up) * up, "right")
    return np.cross(up, right)


def _resolve_profile(profile: ScannerProfile | str) -> ScannerProfile:
    if isinstance(profile, ScannerProfile):
        return profile
    if isinstance(profile, str) and profile in PROFILES:
        return PROFILES[profile]
    raise ConfigError(f"scanner profile {profile!r} unknown; allowed: {', '.join(PROFILES)}")


def _camera_rays(profile: ScannerProfile, centre, up, front):
    """Camera positions (V, 3) and unit ray directions (V, H, W, 3), row 0 at the image top."""
    side = np.cross(up, front)  # front turned +90 degrees about up
    az = np.radians(profile.azimuths())
    el = math.radians(profile.elevation_deg)
    toward = math.cos(el) * (np.cos(az)[:, None] * front + np.sin(az)[:, None] * side) + math.sin(el) * up
    cameras = centre + profile.distance * toward  # (V, 3)
    forward = -toward
    right = np.cross(forward, up)
    right /= np.linalg.norm(right, axis=1, keepdims=True)
    cam_up = np.cross(right, forward)
    pixel = 2.0 * math.tan(math.radians(profile.fov_deg) / 2) / profile.height  # at unit depth
    x = (np.arange(profile.width) + 0.5 - profile.width / 2) * pixel
    y = (profile.height / 2 - np.arange(profile.height) - 0.5) * pixel
    dirs = forward[:, None, None, :] + x[None, None, :, None] * right[:, None, None, :] + y[None, :, None, None] * cam_up[:, None, None, :]
    dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
    return cameras, dirs


def _refine_hits(origins, dirs, corners, uv_fallback):
    """Float64 ray-triangle intersection of rays already known to hit ``corners`` (n, 3, 3):
    barycentric weights (n, 3), clipped into the triangle (Open3D works in float32)."""
    a, b, c = corners[:, 0], corners[:, 1], corners[:, 2]
    e1, e2 = b - a, c - a
    p = np.cross(dirs, e2)
    det = np.einsum("nd,nd->n", e1, p)
    ok = np.abs(det) > NONZERO
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = origins - a
    u = np.einsum("nd,nd->n", s, p) * inv
    v = np.einsum("nd,nd->n", dirs, np.cross(s, e1)) * inv
    u = np.where(ok, u, uv_fallback[:, 0])
    v = np.where(ok, v, uv_fallback[:, 1])
    bary = np.clip(np.column_stack([1.0 - u - v, u, v]), 0.0, None)
    return bary / bary.sum(axis=1, keepdims=True)


@dataclasses.dataclass(frozen=True, eq=False)
class _Hits:
    """The n rays of a scan that met the body or the floor, with their exact (float64) truth.

    Attributes:
        view: (n,) camera of each ray; pixel: (n,) its pixel, row-major in the image.
        direction: (n, 3) unit ray direction.
        body: (n,) bool, True for body hits (False: floor).
        triangle: (n,) body triangle hit, -1 on the floor; barycentric: (n, 3), NaN on the floor.
        truth: (n, 3) true surface point.
        normals: (n, 3) unit normal of the triangle or floor, turned towards the camera.
        cos: (n,) |cosine| between the ray and the normal.
    """

    view: np.ndarray
    pixel: np.ndarray
    direction: np.ndarray
    body: np.ndarray
    triangle: np.ndarray
    barycentric: np.ndarray
    truth: np.ndarray
    normals: np.ndarray
    cos: np.ndarray


def _with_overrides(profile: ScannerProfile, floor: bool | None, outliers: float | None) -> ScannerProfile:
    """``profile`` with the ``floor`` and ``outliers`` arguments of :func:`scan_mesh` applied."""
    changes = {}
    if floor is not None:
        changes["floor"] = floor
    if outliers is not None:
        changes["outlier_fraction"] = outliers
    if changes:
        profile = dataclasses.replace(profile, **changes)  # validated again
    return profile


def _body_axes(verts: np.ndarray, up, front) -> tuple[np.ndarray, np.ndarray]:
    """Unit up and front vectors (given or default), front made perpendicular to up."""
    up = default_up(verts) if up is None else _unit(up, "up")
    front = default_front(verts, up) if front is None else _unit(front, "front")
    front = front - (front @ up) * up
    if np.linalg.norm(front) < 1e-6:
        raise ConfigError("front: must not be parallel to up")
    front /= np.linalg.norm(front)
    return up, front


def _scene(o3d, verts, faces, profile: ScannerProfile, centre, up, front, floor_height: float):
    """One scene: the body (geometry 0) and, optionally, the floor (geometry 1). Coordinates are
    taken relative to the centre so that Open3D's float32 loses as little as possible."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor((verts - centre).astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))
    if profile.floor:
        side = np.cross(up, front)
        half = profile.floor_extent / 2
        base = centre + (floor_height - centre @ up) * up
        quad = np.array([base + half * (i * front + j * side) for i, j in ((-1, -1), (1, -1), (1, 1), (-1, 1))])
        scene.add_triangles(
            o3d.core.Tensor((quad - centre).astype(np.float32)),
            o3d.core.Tensor(np.array([[0, 1, 2], [0, 2, 3]], dtype=np.uint32)),
        )
    return scene


def _body_truth(verts, faces, triangle, uv, origins, dirs):
    """Barycentric weights (n, 3), true points (n, 3) and unit triangle normals (n, 3) of rays
    known to hit the body triangles ``triangle`` (n,), Open3D's ``uv`` (n, 2) as a fallback."""
    corners = verts[faces[triangle]]
    bary = _refine_hits(origins, dirs, corners, uv)
    truth = surface_points(verts, faces, triangle, bary)
    normals = face_normals(verts, faces[triangle])
    return bary, truth, normals


def _cast_rays(o3d, mesh: TriangleMesh, profile: ScannerProfile, centre, up, front, cameras, dirs) -> _Hits:
    """Cast every pixel's ray (``dirs`` (V, H, W, 3) from ``cameras`` (V, 3)) at the body and
    the floor; the hits with their exact truth."""
    verts, faces = mesh.vertices, mesh.faces
    H, W = dirs.shape[1:3]
    floor_height = float((verts @ up).min()) - profile.floor_gap
    scene = _scene(o3d, verts, faces, profile, centre, up, front, floor_height)
    flat_dirs = dirs.reshape(-1, 3)
    rays = np.empty((len(flat_dirs), 6), dtype=np.float32)
    rays[:, :3] = np.repeat(cameras - centre, H * W, axis=0)
    rays[:, 3:] = flat_dirs
    ans = scene.cast_rays(o3d.core.Tensor(rays))
    geometry = ans["geometry_ids"].numpy().astype(np.int64)
    hit = np.flatnonzero(geometry != scene.INVALID_ID)
    geometry = geometry[hit]
    ray_view = hit // (H * W)
    origins, d = cameras[ray_view], flat_dirs[hit]
    body = geometry == 0

    # Exact (float64) truth: triangle + barycentric for body hits, the plane for floor hits.
    n = len(hit)
    triangle = np.full(n, -1, dtype=np.int64)
    triangle[body] = ans["primitive_ids"].numpy()[hit[body]].astype(np.int64)
    bary = np.full((n, 3), np.nan)
    truth = np.empty((n, 3))
    normals = np.empty((n, 3))
    uv = ans["primitive_uvs"].numpy()[hit[body]].astype(np.float64)
    bary[body], truth[body], normals[body] = _body_truth(verts, faces, triangle[body], uv, origins[body], d[body])
    fl = ~body
    t_floor = (floor_height - origins[fl] @ up) / (d[fl] @ up)
    truth[fl] = origins[fl] + t_floor[:, None] * d[fl]
    normals[fl] = up
    cos = np.einsum("nd,nd->n", normals, d)
    normals[cos > 0] *= -1  # towards the camera
    return _Hits(ray_view, hit % (H * W), d, body, triangle, bary, truth, normals, np.abs(cos))


def _warn_if_cut_off(name: str, profile: ScannerProfile, hits: _Hits, H: int, W: int) -> None:
    """Warn when body hits lie on an image border: the body is then cut off in that view."""
    row, col = hits.pixel // W, hits.pixel % W
    edge = hits.body & ((row == 0) | (row == H - 1) | (col == 0) | (col == W - 1))
    if edge.any():
        log.warning(
            "%s: the body reaches the image border in view(s) %s of profile %r and is cut off; is the mesh in metres? (or increase distance / fov_deg)",
            name,
            sorted(set(hits.view[edge].tolist())),
            profile.name,
        )


def _surviving_hits(hits: _Hits, profile: ScannerProfile, rng_drop, rng_hole) -> np.ndarray:
    """(n,) bool: the hits kept by degradations 1-3 (grazing dropout, random dropout, holes)."""
    keep = hits.cos >= math.cos(math.radians(profile.max_grazing_deg)) - TINY
    keep &= np.linalg.norm(hits.normals, axis=1) > 0.5  # degenerate triangles have no normal
    keep &= rng_drop.random(len(keep)) >= profile.dropout
    if profile.n_holes:
        body, truth = hits.body, hits.truth
        candidates = np.flatnonzero(keep & body)
        if len(candidates):
            centres = truth[rng_hole.choice(candidates, size=profile.n_holes)]
            radii = rng_hole.uniform(*profile.hole_radius, size=profile.n_holes)
            for c, r in zip(centres, radii):
                keep &= ~(body & (np.linalg.norm(truth - c, axis=1) <= r))
    return keep


def _measured(hits: _Hits, idx: np.ndarray, noise_sigma: float, rng_noise) -> dict[str, np.ndarray]:
    """The kept hits ``idx`` as per-point arrays (named as :class:`VirtualScan`'s fields),
    moved along their rays by the depth noise (degradation 4)."""
    depth_noise = noise_sigma * rng_noise.standard_normal(len(idx))
    return {
        "points": hits.truth[idx] + depth_noise[:, None] * hits.direction[idx],
        "normals": hits.normals[idx],
        "triangle": hits.triangle[idx],
        "barycentric": hits.barycentric[idx],
        "view": hits.view[idx].astype(np.int64),
        "is_body": hits.body[idx],
    }


def _with_outliers(cloud: dict[str, np.ndarray], profile: ScannerProfile, lo, hi, rng_out) -> dict[str, np.ndarray]:
    """``cloud`` with ``profile.outlier_fraction`` of the result made of random points in the
    bounding box ``lo``-``hi`` enlarged by the margin (degradation 5), appended last."""
    f = profile.outlier_fraction
    n_out = round(f * len(cloud["points"]) / (1.0 - f))
    if not n_out:
        return cloud
    margin = profile.outlier_margin * (hi - lo)
    out_pts = rng_out.uniform(lo - margin, hi + margin, size=(n_out, 3))
    out_n = rng_out.standard_normal((n_out, 3))
    out_n = unit(out_n)
    outliers = {
        "points": out_pts,
        "normals": out_n,
        "triangle": np.full(n_out, -1, dtype=np.int64),
        "barycentric": np.full((n_out, 3), np.nan),
        "view": np.full(n_out, -1, dtype=np.int64),
        "is_body": np.zeros(n_out, dtype=bool),
    }
    return {k: np.concatenate([a, outliers[k]]) for k, a in cloud.items()}


@dataclasses.dataclass(frozen=True, eq=False)
class _Setting:
    """Where a scan happens: the body's centre (3,), box (2, 3) and up (3,), the cameras (V, 3),
    and the scanned surface (``vertices`` (Nv, 3), ``faces`` (M, 3); the body, or its garment).
    Lengths in metres, world coordinates."""

    centre: np.ndarray
    box: np.ndarray
    up: np.ndarray
    cameras: np.ndarray
    vertices: np.ndarray
    faces: np.ndarray


def _ray_cloud(hits: _Hits, idx, profile: ScannerProfile, setting: _Setting, rngs) -> dict[str, np.ndarray]:
    """Kind ``"rays"``: each kept hit moved along its ray by the depth noise (degradation 4)."""
    return _measured(hits, idx, profile.noise_sigma, rngs["noise"])


def _in_body_frame(hits: _Hits, profile: ScannerProfile, setting: _Setting):
    """The depth rig, the hits and the scanned vertices relative to the body's centre, where
    Open3D's float32 loses least (kinds ``"depth"`` and ``"fusion"``)."""
    c = setting.centre
    rig = capture.DepthRig.looking_at(setting.cameras - c, setting.up, profile.fov_deg, profile.width, profile.height, profile.background_distance)
    return rig, dataclasses.replace(hits, truth=hits.truth - c), setting.vertices - c


def _depth_cloud(hits: _Hits, idx, profile: ScannerProfile, setting: _Setting, rngs) -> dict[str, np.ndarray]:
    """Kind ``"depth"``: :func:`fusereg.scan.capture.depth_cloud`."""
    rig, local, vertices = _in_body_frame(hits, profile, setting)
    cloud = capture.depth_cloud(local, idx, profile, rig, vertices, setting.faces, (rngs["noise"], rngs["fly"], rngs["pose"]))
    return {**cloud, "points": cloud["points"] + setting.centre}


def _fused_cloud(hits: _Hits, idx, profile: ScannerProfile, setting: _Setting, rngs) -> dict[str, np.ndarray]:
    """Kind ``"fusion"``: :func:`fusereg.scan.capture.fused_cloud`."""
    rig, local, vertices = _in_body_frame(hits, profile, setting)
    box = setting.box - setting.centre
    cloud = capture.fused_cloud(local, idx, profile, rig, vertices, setting.faces, box, (rngs["noise"], rngs["fly"], rngs["pose"]))
    return {**cloud, "points": cloud["points"] + setting.centre}


#: :attr:`ScannerProfile.kind` -> how the kept hits become a cloud (degradation 4 and beyond).
_CLOUDS = {"rays": _ray_cloud, "depth": _depth_cloud, "fusion": _fused_cloud}


def _dressed(mesh: TriangleMesh, offset: float) -> TriangleMesh:
    """``mesh`` pushed out along its vertex normals by ``offset`` m (a loose garment); itself at 0."""
    if offset == 0:
        return mesh
    return TriangleMesh(mesh.vertices + offset * vertex_normals(mesh.vertices, mesh.faces), mesh.faces, name=mesh.name)


def scan_mesh(
    mesh: TriangleMesh,
    profile: ScannerProfile | str = "body_scanner",
    *,
    seed: int = 0,
    up=None,
    front=None,
    floor: bool | None = None,
    outliers: float | None = None,
) -> VirtualScan:
    """Scan ``mesh`` (vertices in metres) with a virtual scanner; deterministic under ``seed``.

    Args:
        mesh: the body; its faces should be wound outwards for outward normals.
        profile: a :class:`ScannerProfile` or the name of one in :data:`PROFILES`.
        seed: seeds every random choice (dropout, holes, noise, outliers, subset).
        up: (3,) the body's up vector; default :func:`default_up` (axis of largest extent, +).
        front: (3,) the direction the body faces, where azimuth 0 (the depth camera) is; made
            perpendicular to ``up``; default :func:`default_front` (axis of smallest extent,
            signed so that the body's left is towards its widest axis: +z for y-up FAUST/SMPL,
            -y for z-up Anny).
        floor: override ``profile.floor``.
        outliers: override ``profile.outlier_fraction``.

    Returns:
        a :class:`VirtualScan`; points are ordered by view, then pixel (row-major), outliers last.

    Raises ConfigError for bad profiles, vectors or overrides, and ShapeError when no ray hits
    the mesh (it is not in metres, or not where the cameras look).
    """
    import open3d as o3d  # lazy: heavy import

    if not isinstance(mesh, TriangleMesh):
        raise ShapeError(f"scan_mesh: expected a TriangleMesh, got {type(mesh).__name__}")
    profile = _with_overrides(_resolve_profile(profile), floor, outliers)
    verts, faces = mesh.vertices, mesh.faces
    up, front = _body_axes(verts, up, front)

    # The first five streams are those of the original scanner (spawn keys 0-4), so adding
    # streams for new degradations leaves every existing profile's scans unchanged.
    streams = [np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(7)]
    rng_drop, rng_hole, rng_noise, rng_out, rng_sub, rng_fly, rng_pose = streams

    lo, hi = verts.min(axis=0), verts.max(axis=0)
    centre = (lo + hi) / 2
    cameras, dirs = _camera_rays(profile, centre, up, front)
    seen = _dressed(mesh, profile.garment_offset)
    hits = _cast_rays(o3d, seen, profile, centre, up, front, cameras, dirs)
    _warn_if_cut_off(mesh.name, profile, hits, *dirs.shape[1:3])

    # 1-3: grazing dropout, random dropout, missing regions.
    idx = np.flatnonzero(_surviving_hits(hits, profile, rng_drop, rng_hole))
    if not hits.body[idx].any():
        raise ShapeError(
            f"{mesh.name}: no ray of profile {profile.name!r} hit the body; is the mesh in metres "
            f"and about the size of a person? (bounding box {np.round(hi - lo, 3).tolist()})"
        )
    # 4: depth noise along each ray (or the depth frames of kinds "depth" and "fusion").
    setting = _Setting(centre, np.stack([lo, hi]), up, cameras, seen.vertices, faces)
    cloud = _CLOUDS[profile.kind](hits, idx, profile, setting, {"noise": rng_noise, "fly": rng_fly, "pose": rng_pose})
    if not len(cloud["points"]):
        raise ShapeError(f"{mesh.name}: profile {profile.name!r} fused no surface; is the mesh in metres? (or make voxel_size smaller)")
    # 5: outliers, a fraction of the final cloud.
    cloud = _with_outliers(cloud, profile, lo, hi, rng_out)

    # 6: at most max_points, a uniform subset in the original order.
    if profile.max_points is not None and len(cloud["points"]) > profile.max_points:
        sub = np.sort(rng_sub.choice(len(cloud["points"]), size=profile.max_points, replace=False))
        cloud = {k: a[sub] for k, a in cloud.items()}

    return VirtualScan(
        points=np.ascontiguousarray(cloud["points"]),
        normals=np.ascontiguousarray(cloud["normals"]),
        triangle=cloud["triangle"],
        barycentric=np.ascontiguousarray(cloud["barycentric"]),
        view=cloud["view"],
        is_body=cloud["is_body"],
        profile=profile.name,
        cameras=cameras,
        up=up,
        front=front,
        seed=int(seed),
        faces_digest=_faces_digest(faces),
    )


# --- files -------------------------------------------------------------------------------------

_TRUTH_KEYS = ("points", "normals", "triangle", "barycentric", "view", "is_body", "cameras", "up", "front")


def _truth_path(path: Path) -> Path:
    name = path.name
    stem = name[: -len(".truth.npz")] if name.endswith(".truth.npz") else path.stem
    return path.with_name(f"{stem}.truth.npz")


def _write_ply(path: str, points: np.ndarray, normals: np.ndarray, comment: str) -> None:
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"comment {comment}\n"
        f"element vertex {len(points)}\n" + "".join(f"property double {p}\n" for p in ("x", "y", "z", "nx", "ny", "nz")) + "end_header\n"
    )
    data = np.ascontiguousarray(np.hstack([points, normals]), dtype="<f8")
    with open(path, "wb") as fh:
        fh.write(header.encode("ascii"))
        fh.write(data.tobytes())


def save_scan(scan: VirtualScan, path: str | Path) -> Path:
    """Write ``scan`` atomically: the points with normals as binary PLY at ``path`` (.ply) and
    everything else, the truth, as ``<stem>.truth.npz`` beside it (byte-identical for identical
    scans). Returns the PLY path."""
    from fusereg.io import atomic_path, write_npz

    path = Path(path)
    if path.suffix.lower() != ".ply":
        raise ShapeError(f"{path}: scans are saved as .ply, not {path.suffix!r}")
    with atomic_path(path) as tmp:
        _write_ply(tmp, scan.points, scan.normals, f"fusereg virtual scan, profile {scan.profile}, seed {scan.seed}")
    meta = {"profile": scan.profile, "seed": scan.seed, "faces_digest": scan.faces_digest}
    write_npz(
        _truth_path(path),
        **{k: getattr(scan, k) for k in _TRUTH_KEYS},
        meta=np.asarray(json.dumps(meta, sort_keys=True)),
    )
    return path


def load_scan_truth(path: str | Path) -> VirtualScan:
    """Read a scan written by :func:`save_scan`, from its ``.ply`` path or its ``.truth.npz``."""
    path = _truth_path(Path(path))
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such scan truth file")
    try:
        with np.load(path, allow_pickle=False) as data:
            missing = [k for k in (*_TRUTH_KEYS, "meta") if k not in data.files]
            if missing:
                raise FuseregError(f"{path}: not a scan truth file (missing {', '.join(missing)})")
            arrays = {k: data[k] for k in _TRUTH_KEYS}
            meta = json.loads(str(data["meta"]))
    except (OSError, ValueError) as exc:
        if isinstance(exc, FuseregError):
            raise
        raise FuseregError(f"{path}: cannot read ({exc})") from None
    return VirtualScan(**arrays, profile=meta["profile"], seed=int(meta["seed"]), faces_digest=meta["faces_digest"])
