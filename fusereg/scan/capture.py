"""Depth-sensor captures for the virtual scanner: time-of-flight frames, flying pixels, camera pose
errors, and Kinect-Fusion-like TSDF fusion.

:func:`fusereg.scan.scanner.scan_mesh` casts one ray per pixel of every camera; for profiles of
kind ``"depth"`` and ``"fusion"`` it hands the hits to this module, which turns them into what a
depth sensor records, in this order (each random choice from its own seeded stream):

    1. the scanner's grazing dropout, random dropout and missing regions (as for ``"rays"``);
    2. flying pixels: at a depth edge (a pixel whose 4-neighbour is nearer by more than
       :data:`FLYING_JUMP`; a pixel that sees nothing sees a background ``background_distance``
       behind the body's centre) the far pixel mixes the two returns with probability
       ``flying_pixels``: its depth falls uniformly between the near and the far one;
    3. time-of-flight noise along each ray, sigma = ``noise_sigma + noise_depth * z^2 +
       noise_grazing * (theta / (pi/2 - theta))^2`` for depth z (m) and angle theta between the
       ray and the surface normal (the form of Nguyen et al., 2012, for Kinect sensors), then
       depth quantized to ``depth_step``;
    4. pose errors: the pose each frame is placed with differs from the true one by a rigid
       motion about the body's centre, a fixed calibration error per camera
       (``calibration_shift`` m along a random direction, ``calibration_angle_deg`` about a
       random axis) composed with a random walk over the frames (``drift_shift``,
       ``drift_angle_deg``: the RMS reached at the last frame; frame 0 defines the world).

``"depth"`` then back-projects every frame with its erroneous pose and merges the clouds;
``"fusion"`` integrates the frames into a truncated signed distance volume (Open3D's
``VoxelBlockGrid``, ``voxel_size`` voxels, ``tsdf_trunc`` truncation) and returns the vertices of
its marching-cubes mesh with the mesh's normals, as Kinect Fusion writes them. Gaps narrower than
the truncation close (limbs pressed together fuse), thin extremities round off.

Truth: a point measured from a body hit keeps that hit's triangle and barycentric coordinates (the
surface point the ray met; noise and pose errors move the point, not its truth). A point that no
single ray gives (a flying pixel, a fused vertex) takes the nearest point on the scanned surface
when it lies within ``truth_radius``, else triangle -1, NaN barycentric, not body.

Coordinates are metres, relative to the body's centre (the scanner shifts them), so that Open3D's
float32 loses little. Camera frames follow OpenCV: x right, y down, z forward (depth).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from fusereg.geometry.differential import face_normals

__all__ = [
    "DepthRig",
    "FLYING_JUMP",
    "FUSION_MARGIN",
    "FUSION_MIN_FRAMES",
    "depth_cloud",
    "flying_pixels",
    "fuse_tsdf",
    "fused_cloud",
    "nearest_surface",
    "pose_errors",
    "tof_sigma",
]

#: A 4-neighbour nearer by more than this (m) makes a pixel a depth edge, where flying pixels are.
FLYING_JUMP = 0.05

#: The fusion volume is the body's bounding box enlarged by this (m) on every side: depth outside
#: is dropped before integration, as a Kinect Fusion volume placed around the person would.
FUSION_MARGIN = 0.1

#: Voxels observed (within the truncation) by fewer frames than this are left out of the fused
#: mesh: a flying pixel or a stray frame alone makes no surface.
FUSION_MIN_FRAMES = 3


@dataclasses.dataclass(frozen=True, eq=False)
class DepthRig:
    """V pinhole depth cameras, placed as the scanner placed them. Lengths in metres.

    Attributes:
        cameras: (V, 3) camera centres.
        rotations: (V, 3, 3) world-to-camera rotations; rows are the camera's right, down and
            forward (depth) axes in world coordinates.
        focal: focal length in pixels (square pixels).
        width, height: image size in pixels; pixel (row, col) centre at
            x = (col + 0.5 - width / 2) / focal, y = (row + 0.5 - height / 2) / focal.
        background: (V,) depth of the background plane seen where no ray hits (m).
    """

    cameras: np.ndarray
    rotations: np.ndarray
    focal: float
    width: int
    height: int
    background: np.ndarray

    @classmethod
    def looking_at(cls, cameras, up, fov_deg: float, width: int, height: int, background_distance: float) -> DepthRig:
        """Cameras (V, 3) looking at the origin, image up along ``up`` (3,), vertical field of
        view ``fov_deg``, the background ``background_distance`` m beyond the origin: the
        scanner's pixel rays (:func:`fusereg.scan.scanner.scan_mesh`) when the origin is the
        body's centre."""
        cameras = np.asarray(cameras, dtype=np.float64)
        forward = -cameras / np.linalg.norm(cameras, axis=1, keepdims=True)
        right = np.cross(forward, up)
        right /= np.linalg.norm(right, axis=1, keepdims=True)
        cam_up = np.cross(right, forward)
        rotations = np.stack([right, -cam_up, forward], axis=1)
        focal = height / (2.0 * math.tan(math.radians(fov_deg) / 2))
        background = np.linalg.norm(cameras, axis=1) + background_distance
        return cls(cameras, rotations, focal, int(width), int(height), background)

    @property
    def forward(self) -> np.ndarray:
        """(V, 3) unit viewing axes."""
        return self.rotations[:, 2]

    def intrinsic(self) -> np.ndarray:
        """(3, 3) pinhole matrix for Open3D's integration (which reads pixel col as [col, col+1))."""
        f = self.focal
        return np.array([[f, 0.0, self.width / 2], [0.0, f, self.height / 2], [0.0, 0.0, 1.0]])

    def extrinsics(self) -> np.ndarray:
        """(V, 4, 4) world-to-camera transforms."""
        out = np.tile(np.eye(4), (len(self.cameras), 1, 1))
        out[:, :3, :3] = self.rotations
        out[:, :3, 3] = -np.einsum("vij,vj->vi", self.rotations, self.cameras)
        return out

    def pixel_rays(self, view: np.ndarray, pixel: np.ndarray) -> np.ndarray:
        """(n, 3) unit world directions through row-major ``pixel`` (n,) of ``view`` (n,)."""
        row, col = np.divmod(pixel, self.width)
        x = (col + 0.5 - self.width / 2) / self.focal
        y = (row + 0.5 - self.height / 2) / self.focal
        local = np.column_stack([x, y, np.ones_like(x)])
        d = np.einsum("nji,nj->ni", self.rotations[view], local)
        return d / np.linalg.norm(d, axis=1, keepdims=True)


# --- noise, edges, poses -----------------------------------------------------------------------


def tof_sigma(depth: np.ndarray, cos: np.ndarray, base: float, per_m2: float, grazing: float) -> np.ndarray:
    """(n,) time-of-flight depth noise (m) at ``depth`` (n,) m and |cosine| ``cos`` (n,) between
    ray and normal: ``base + per_m2 * depth^2 + grazing * (theta / (pi/2 - theta))^2``."""
    theta = np.arccos(np.clip(cos, 0.0, 1.0))
    ratio = theta / np.maximum(np.pi / 2 - theta, 1e-3)  # a tangent ray: large, not infinite
    return base + per_m2 * np.asarray(depth) ** 2 + grazing * ratio**2


def flying_pixels(depth: np.ndarray, share: float, rng) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Flying pixels of the true depth images ``depth`` (V, H, W) (background filled in, m).

    Returns ``(view, pixel, z)``: for each far pixel of a depth edge chosen with probability
    ``share``, its view, row-major pixel and a depth uniform between its nearest 4-neighbour's
    and its own (m). The draws are made for every edge pixel, so ``share`` changes which pixels
    fly, not where they land."""
    pad = np.pad(depth, ((0, 0), (1, 1), (1, 1)), constant_values=np.inf)
    near = np.min([pad[:, :-2, 1:-1], pad[:, 2:, 1:-1], pad[:, 1:-1, :-2], pad[:, 1:-1, 2:]], axis=0)
    v, r, c = np.nonzero(depth - near > FLYING_JUMP)
    chosen = rng.random(len(v)) < share
    t = rng.random(len(v))
    z = near[v, r, c] + t * (depth[v, r, c] - near[v, r, c])
    return v[chosen], (r * depth.shape[2] + c)[chosen], z[chosen]


def _rotations(rotvecs: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation  # lazy: only depth captures need it

    return Rotation.from_rotvec(rotvecs).as_matrix()


def _directions(rng, n: int) -> np.ndarray:
    d = rng.standard_normal((n, 3))
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def pose_errors(
    n_views: int, calibration_shift: float, calibration_angle_deg: float, drift_shift: float, drift_angle_deg: float, rng
) -> tuple[np.ndarray, np.ndarray]:
    """Rigid errors of V camera poses about the origin: view k places a point x at
    ``R[k] @ x + t[k]``. Returns R (V, 3, 3) and t (V, 3) (m).

    Each camera has a fixed calibration error (``calibration_shift`` m along a random direction,
    ``calibration_angle_deg`` about a random axis), applied after a random walk over the views
    (i.i.d. Gaussian steps, view 0 exact, scaled so that the last view's RMS error is
    ``drift_shift`` m and ``drift_angle_deg``)."""
    cal_t = calibration_shift * _directions(rng, n_views)
    cal_r = _rotations(math.radians(calibration_angle_deg) * _directions(rng, n_views))
    # Per-axis step sigma s: after n steps the 3-D RMS is s * sqrt(3 n).
    steps = math.sqrt(3 * max(n_views - 1, 1))
    walk_t = rng.standard_normal((n_views, 3)) * drift_shift / steps
    walk_r = _rotations(rng.standard_normal((n_views, 3)) * math.radians(drift_angle_deg) / steps)
    rotations, shifts = np.empty((n_views, 3, 3)), np.empty((n_views, 3))
    r_walk, t_walk = np.eye(3), np.zeros(3)
    for k in range(n_views):
        if k:
            r_walk, t_walk = walk_r[k] @ r_walk, walk_r[k] @ t_walk + walk_t[k]
        rotations[k] = cal_r[k] @ r_walk
        shifts[k] = cal_r[k] @ t_walk + cal_t[k]
    return rotations, shifts


# --- truth of points no single ray gives -------------------------------------------------------


def nearest_surface(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray, radius: float):
    """Nearest points of the mesh (``vertices`` (Nv, 3), ``faces`` (M, 3)) to ``points`` (n, 3).

    Returns ``(triangle, barycentric, normals, found)``: (n,) int64 triangle (-1 where the surface
    is farther than ``radius`` m), (n, 3) barycentric weights (NaN rows there), (n, 3) unit
    winding normals of the triangle (zero rows there) and the (n,) bool ``found``."""
    import open3d as o3d  # lazy: heavy import

    origin = vertices.mean(axis=0)  # float32 queries: keep coordinates small
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor((vertices - origin).astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))
    ans = scene.compute_closest_points(o3d.core.Tensor((points - origin).astype(np.float32)))
    closest = ans["points"].numpy().astype(np.float64) + origin
    found = np.linalg.norm(closest - points, axis=1) <= radius
    n = len(points)
    triangle = np.full(n, -1, dtype=np.int64)
    bary = np.full((n, 3), np.nan)
    normals = np.zeros((n, 3))
    tri = ans["primitive_ids"].numpy().astype(np.int64)[found]
    uv = ans["primitive_uvs"].numpy().astype(np.float64)[found]
    weights = np.clip(np.column_stack([1.0 - uv.sum(axis=1), uv]), 0.0, None)  # Open3D: (1-u-v, u, v)
    triangle[found] = tri
    bary[found] = weights / weights.sum(axis=1, keepdims=True)
    normals[found] = face_normals(vertices, faces[tri])
    return triangle, bary, normals, found


# --- the frames both kinds start from ----------------------------------------------------------


@dataclasses.dataclass(frozen=True, eq=False)
class _Frames:
    """The n depth returns of all frames and the frames' pose errors.

    Attributes:
        view, pixel: (n,) frame and row-major pixel of each return.
        depth: (n,) measured depth along the camera axis (m), noisy and quantized.
        points: (n, 3) the returns back-projected with the true poses.
        source: (n,) index into the scanner's hits, -1 for flying pixels.
        rotations, shifts: (V, 3, 3), (V, 3) the pose errors (:func:`pose_errors`).
    """

    view: np.ndarray
    pixel: np.ndarray
    depth: np.ndarray
    points: np.ndarray
    source: np.ndarray
    rotations: np.ndarray
    shifts: np.ndarray

    def placed(self) -> np.ndarray:
        """(n, 3) the returns where their frames' erroneous poses put them."""
        return np.einsum("nij,nj->ni", self.rotations[self.view], self.points) + self.shifts[self.view]


def _true_depth_images(hits, rig: DepthRig) -> np.ndarray:
    """(V, H, W) depth of every hit (body or floor, before any dropout), background elsewhere."""
    depth = np.repeat(rig.background[:, None], rig.height * rig.width, axis=1)
    depth[hits.view, hits.pixel] = np.einsum("nd,nd->n", hits.truth - rig.cameras[hits.view], rig.forward[hits.view])
    return depth.reshape(len(rig.cameras), rig.height, rig.width)


def _frames(hits, kept: np.ndarray, profile, rig: DepthRig, streams) -> _Frames:
    """Steps 2-4 of the module doc for the scanner's ``hits`` of which ``kept`` (indices)
    survived step 1; ``streams``: the (noise, flying pixel, pose) generators."""
    rng_noise, rng_fly, rng_pose = streams
    true_depth = _true_depth_images(hits, rig)
    fly_view, fly_pixel, fly_z = flying_pixels(true_depth, profile.flying_pixels, rng_fly)
    # A flying pixel replaces whatever its own ray hit (a farther body part, the floor).
    size = rig.height * rig.width
    kept = kept[~np.isin(hits.view[kept] * size + hits.pixel[kept], fly_view * size + fly_pixel)]

    view = np.concatenate([hits.view[kept], fly_view]).astype(np.int64)
    pixel = np.concatenate([hits.pixel[kept], fly_pixel]).astype(np.int64)
    source = np.concatenate([kept, np.full(len(fly_view), -1)]).astype(np.int64)
    direction = np.concatenate([hits.direction[kept], rig.pixel_rays(fly_view, fly_pixel)])
    along = np.einsum("nd,nd->n", direction, rig.forward[view])  # depth per metre of ray
    z = np.concatenate([true_depth.reshape(len(rig.cameras), -1)[hits.view[kept], hits.pixel[kept]], fly_z])
    cos = np.concatenate([hits.cos[kept], np.ones(len(fly_view))])  # a mixed return has no angle

    sigma = tof_sigma(z, cos, profile.noise_sigma, profile.noise_depth, profile.noise_grazing)
    z = z + sigma * rng_noise.standard_normal(len(z)) * along  # noise along the ray, as depth
    if profile.depth_step > 0:
        z = np.round(z / profile.depth_step) * profile.depth_step
    points = rig.cameras[view] + direction * (z / along)[:, None]

    rotations, shifts = pose_errors(
        len(rig.cameras), profile.calibration_shift, profile.calibration_angle_deg, profile.drift_shift, profile.drift_angle_deg, rng_pose
    )
    order = np.lexsort((pixel, view))  # by view, then pixel, as the scanner orders its points
    return _Frames(view[order], pixel[order], z[order], points[order], source[order], rotations, shifts)


# --- kind "depth" ------------------------------------------------------------------------------


def depth_cloud(hits, kept, profile, rig: DepthRig, vertices, faces, streams) -> dict[str, np.ndarray]:
    """Kind ``"depth"``: every frame back-projected with its erroneous pose, merged.

    Args:
        hits: the scanner's ray hits (``view``, ``pixel``, ``direction``, ``body``, ``triangle``,
            ``barycentric``, ``truth``, ``normals``, ``cos``; n of each).
        kept: indices of the hits that survived dropout and holes.
        profile: the :class:`~fusereg.scan.scanner.ScannerProfile`.
        rig: the cameras.
        vertices, faces: (Nv, 3), (M, 3) the scanned surface.
        streams: the (noise, flying pixel, pose) generators.

    Returns:
        per-point arrays named as :class:`~fusereg.scan.scanner.VirtualScan`'s fields, ordered by
        view then pixel.
    """
    f = _frames(hits, kept, profile, rig, streams)
    n = len(f.view)
    triangle = np.full(n, -1, dtype=np.int64)
    bary = np.full((n, 3), np.nan)
    normals = np.empty((n, 3))
    is_body = np.zeros(n, dtype=bool)
    hit, src = f.source >= 0, f.source[f.source >= 0]
    triangle[hit], bary[hit], normals[hit], is_body[hit] = hits.triangle[src], hits.barycentric[src], hits.normals[src], hits.body[src]

    fly = ~hit
    tri, w, nrm, found = nearest_surface(vertices, faces, f.points[fly], profile.truth_radius)
    to_camera = rig.cameras[f.view[fly]] - f.points[fly]
    nrm[~found] = to_camera[~found]  # nothing near: the pixel faces its camera
    nrm[np.einsum("nd,nd->n", nrm, to_camera) < 0] *= -1.0  # towards the camera, as for hits
    triangle[fly], bary[fly], is_body[fly] = tri, w, found
    normals[fly] = nrm / np.linalg.norm(nrm, axis=1, keepdims=True)

    return {
        "points": f.placed(),
        "normals": np.einsum("nij,nj->ni", f.rotations[f.view], normals),
        "triangle": triangle,
        "barycentric": bary,
        "view": f.view,
        "is_body": is_body,
    }


# --- kind "fusion" -----------------------------------------------------------------------------


def fuse_tsdf(
    depth: np.ndarray, intrinsic: np.ndarray, extrinsics: np.ndarray, voxel_size: float, trunc: float, min_frames: int = FUSION_MIN_FRAMES
) -> tuple[np.ndarray, np.ndarray]:
    """Fuse depth frames into a TSDF and extract its surface (marching cubes).

    Args:
        depth: (V, H, W) depth along each camera's axis (m); 0 where there is none.
        intrinsic: (3, 3) pinhole matrix (pixels).
        extrinsics: (V, 4, 4) world-to-camera transforms (OpenCV axes) the frames are placed with.
        voxel_size: voxel edge (m).
        trunc: truncation distance of the signed distance (m), at least one voxel.
        min_frames: voxels seen by fewer frames are left out of the surface.

    Returns:
        ``(vertices, normals)``: (n, 3) float64 mesh vertices in world coordinates, sorted
        lexicographically (Open3D's hash map order is not fixed), and their (n, 3) unit normals,
        the TSDF's gradient (outwards).
    """
    import open3d as o3d  # lazy: heavy import

    o3c = o3d.core
    grid = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight"),
        attr_dtypes=(o3c.float32, o3c.float32),
        attr_channels=((1), (1)),
        voxel_size=float(voxel_size),
        block_resolution=8,
        block_count=4096,  # an initial capacity: the hash map grows as needed
    )
    K = o3c.Tensor(np.asarray(intrinsic, dtype=np.float64))
    settings = {"depth_scale": 1.0, "depth_max": float(np.max(depth)) + 1.0, "trunc_voxel_multiplier": max(trunc / voxel_size, 1.0)}
    for frame, extrinsic in zip(depth, extrinsics):
        image = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(frame, dtype=np.float32)[..., None]))
        E = o3c.Tensor(np.asarray(extrinsic, dtype=np.float64))
        blocks = grid.compute_unique_block_coordinates(image, K, E, **settings)
        grid.integrate(blocks, image, K, E, **settings)
    # A voxel's weight counts the frames that saw it; Open3D keeps weights above the threshold.
    mesh = grid.extract_triangle_mesh(weight_threshold=float(min_frames) - 0.5)
    if "positions" not in mesh.vertex:
        return np.empty((0, 3)), np.empty((0, 3))
    vertices = mesh.vertex.positions.numpy().astype(np.float64)
    normals = mesh.vertex.normals.numpy().astype(np.float64)
    order = np.lexsort(vertices.T[::-1])
    normals = normals[order]
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    return vertices[order], normals


def _placed_extrinsics(rig: DepthRig, rotations: np.ndarray, shifts: np.ndarray) -> np.ndarray:
    """(V, 4, 4) world-to-camera transforms of the frames as placed with their pose errors:
    the true transform after the inverse error, so that a return lands where the error puts it."""
    inverse = np.tile(np.eye(4), (len(rotations), 1, 1))
    inverse[:, :3, :3] = np.transpose(rotations, (0, 2, 1))
    inverse[:, :3, 3] = -np.einsum("vji,vj->vi", rotations, shifts)
    return rig.extrinsics() @ inverse


def fused_cloud(hits, kept, profile, rig: DepthRig, vertices, faces, box, streams) -> dict[str, np.ndarray]:
    """Kind ``"fusion"``: the frames fused into a TSDF, the mesh's vertices as the cloud.

    Arguments as :func:`depth_cloud`, and ``box``: (2, 3) the body's bounding box; depth placed
    outside it, enlarged by :data:`FUSION_MARGIN`, is not fused.

    Returns the per-point arrays of :func:`depth_cloud`, sorted lexicographically by position;
    ``view`` is the frame that faced the vertex most squarely.
    """
    f = _frames(hits, kept, profile, rig, streams)
    inside = np.all((f.placed() >= box[0] - FUSION_MARGIN) & (f.placed() <= box[1] + FUSION_MARGIN), axis=1)
    depth = np.zeros((len(rig.cameras), rig.height * rig.width), dtype=np.float32)
    depth[f.view[inside], f.pixel[inside]] = f.depth[inside]
    depth = depth.reshape(len(rig.cameras), rig.height, rig.width)

    extrinsics = _placed_extrinsics(rig, f.rotations, f.shifts)
    points, normals = fuse_tsdf(depth, rig.intrinsic(), extrinsics, profile.voxel_size, profile.tsdf_trunc)
    triangle, bary, _, found = nearest_surface(vertices, faces, points, profile.truth_radius)
    to_cameras = rig.cameras[None] - points[:, None]  # (n, V, 3)
    facing = np.einsum("nvd,nd->nv", to_cameras, normals) / np.linalg.norm(to_cameras, axis=2)
    return {
        "points": points,
        "normals": normals,
        "triangle": triangle,
        "barycentric": bary,
        "view": np.argmax(facing, axis=1).astype(np.int64) if len(points) else np.empty(0, dtype=np.int64),
        "is_body": found,
    }
