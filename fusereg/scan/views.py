"""Several one-view scans of one still person, aligned into one cloud.

A user with one depth camera turns in front of it (or walks round the person) and takes a few
views. Each view is in the camera's frame, so between two views the body has turned about its
vertical axis. :func:`align_views` brings every view into the first one's frame, rigidly, and
:func:`merge_views` stacks them: the merged cloud sees the body from several sides and goes
through ``fusereg register`` like any scan (the fit does the rest: the person is still, so one
body explains every view).

How a view is aligned to the view before it (neighbours in a turn overlap most; Open3D's
registration):

1. **turn search**: the view's centroid moved onto the view before's and the view turned about
   the up axis (the first view's longest principal axis: a standing body's height) in
   ``angle_step`` steps all round; each start is refined by point-to-plane ICP within 2.5 x
   ``coarse_distance``, then within ``coarse_distance``.
   Two views of a body overlap only where both cameras saw it, so ICP alone, started from the
   identity, slides a side view onto the front;
2. **free space**: a body is round enough that a wrong turn overlaps the view before nearly
   as well as the right one (Open3D's fitness 0.49 wrong against 0.5-0.8 right on FAUST views
   45 degrees apart). What tells them apart is what each camera saw *not* to be there: a view's points
   that face another view's camera must lie on that camera's surface, not where it saw nothing
   or in front of what it saw. Each camera looks along its view's mean outward normal
   (orthographic, ``pixel`` cells dilated by one, ``margin`` of depth: a pinhole's parallax is
   a few cm); the share of such points that break this, both ways and averaged over the views,
   against every view placed so far, is subtracted from the fitness to rank the starts;
3. **finish**: the best start is refined by point-to-plane ICP within ``fine_distance``.

A view whose best fitness (share of its points within ``fine_distance`` of the view before,
after the finish) is below ``min_fitness``, or that contradicts what another camera saw on more
than ``max_violation`` of its points, is refused with those figures: views more than about 90
degrees apart share too little surface. A placement that leaves two cameras looking the same way
(within ``same_side_deg``) says the two views saw the same side, so they must overlap almost
entirely (``same_side_fitness``), or the placement laid one side over another.

Fitness counts only points whose nearest point on the view before, within ``fine_distance``,
has an outward normal within 60 degrees of theirs: a body's back laid onto its front with the
cameras opposite lies close but faces the other way (43 % within 2 cm without the normals).

Calibration (FAUST tr_reg_000, 003, 011, 016, depth-camera views 45-120 degrees apart, every
view turned and moved): views 45 and 60 degrees apart were all placed within 1-8 mm (fitness
0.47-0.81, violations up to 0.035); of those 90 degrees apart, 3 of 4 sets were refused
(fitness 0.24-0.29) and one placed within 12 mm; 120 degrees apart, all refused.
Views already in one frame (a calibrated rig) skip all this (``aligned=True``).
"""

from __future__ import annotations

import dataclasses
import logging
import math

import numpy as np

from fusereg.errors import ConfigError, ShapeError
from fusereg.shapes import PointCloud

__all__ = ["ViewAlignConfig", "ViewAlignment", "align_views", "merge_views"]

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class ViewAlignConfig:
    """Settings of :func:`align_views` (metres, degrees).

    Attributes:
        angle_step: turn search step about the up axis (degrees, in (0, 180]).
        coarse_distance, fine_distance: ICP correspondence distances of the two stages (m).
        coarse_iterations, fine_iterations: ICP iterations of each.
        voxel: views are thinned to this voxel size for the alignment (m).
        min_fitness: a view is refused below this share of points near the others (0-1).
        pixel, margin: cell size and depth margin of the free-space test (m).
        max_violation: a view is refused when more than this share of its points breaks the
            free-space test after alignment (0-1).
        same_side_deg, same_side_fitness: a placement that leaves its camera within this angle
            of the view before's must have at least this fitness (module doc).
    """

    angle_step: float = 20.0
    coarse_distance: float = 0.10
    fine_distance: float = 0.02
    coarse_iterations: int = 30
    fine_iterations: int = 60
    voxel: float = 0.015
    min_fitness: float = 0.35
    pixel: float = 0.02
    margin: float = 0.05
    max_violation: float = 0.05
    same_side_deg: float = 25.0
    same_side_fitness: float = 0.6

    def __post_init__(self):
        if not 0 < self.angle_step <= 180:
            raise ConfigError(f"views.angle_step must lie in (0, 180] degrees, got {self.angle_step}")
        for name in ("coarse_distance", "fine_distance", "voxel", "pixel", "margin"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"views.{name} must be > 0 (m), got {getattr(self, name)}")
        if self.coarse_iterations < 1 or self.fine_iterations < 1:
            raise ConfigError("views: ICP iterations must be >= 1")
        if not 0 <= self.same_side_deg <= 180:
            raise ConfigError(f"views.same_side_deg must lie in [0, 180] degrees, got {self.same_side_deg}")
        for name in ("min_fitness", "max_violation", "same_side_fitness"):
            if not 0 <= getattr(self, name) <= 1:
                raise ConfigError(f"views.{name} must lie in [0, 1], got {getattr(self, name)}")


@dataclasses.dataclass(frozen=True, eq=False)
class ViewAlignment:
    """Where each view went.

    Attributes:
        transforms: (V, 4, 4) rigid transforms taking each view into the first one's frame
            (the first is the identity).
        fitness: (V,) share of each view's points within ``fine_distance`` of the view before
            it, once placed (1 for the first).
        rmse: (V,) RMS distance of those points (m; 0 for the first).
        turns_deg: (V,) the turn about the up axis each view's best start had (degrees).
        violation: (V,) share of each view's points breaking the free-space test against the
            views before it, and theirs against it (module doc; 0 for the first).
    """

    transforms: np.ndarray
    fitness: np.ndarray
    rmse: np.ndarray
    turns_deg: np.ndarray
    violation: np.ndarray

    def to_dict(self) -> dict:
        return {
            "transforms": self.transforms.round(6).tolist(),
            "fitness": [round(float(f), 4) for f in self.fitness],
            "rmse_mm": [round(1000 * float(r), 2) for r in self.rmse],
            "turns_deg": [round(float(t), 1) for t in self.turns_deg],
            "free_space_violation": [round(float(v), 4) for v in self.violation],
        }


def _o3d_cloud(o3d, points: np.ndarray, voxel: float):
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    cloud = cloud.voxel_down_sample(voxel)
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=4 * voxel, max_nn=30))
    return cloud


def _camera_frame(direction: np.ndarray) -> np.ndarray:
    """(3, 3) rows: two axes across the view and the direction towards the camera."""
    d = direction / np.linalg.norm(direction)
    a = np.eye(3)[int(np.argmin(np.abs(d)))]
    e1 = np.cross(d, a)
    e1 /= np.linalg.norm(e1)
    return np.array([e1, np.cross(d, e1), d])


def _violation(points: np.ndarray, normals: np.ndarray, seen: np.ndarray, direction: np.ndarray, pixel: float, margin: float) -> float:
    """Share of ``points`` facing a camera along ``direction`` (outward normal within 60
    degrees of it) that lie where that camera, which saw ``seen``, saw nothing, or more than
    ``margin`` in front of what it saw (orthographic, cells of ``pixel``, dilated by one)."""
    frame = _camera_frame(direction)
    facing = normals @ frame[2] > 0.5
    if not facing.any():
        return 0.0
    a, b = seen @ frame.T, points[facing] @ frame.T
    lo = np.minimum(a[:, :2].min(axis=0), b[:, :2].min(axis=0))
    ia, ib = np.floor((a[:, :2] - lo) / pixel).astype(int) + 1, np.floor((b[:, :2] - lo) / pixel).astype(int) + 1
    shape = np.maximum(ia.max(axis=0), ib.max(axis=0)) + 2
    front = np.full(shape, -np.inf)
    np.maximum.at(front, (ia[:, 0], ia[:, 1]), a[:, 2])  # the nearest surface the camera saw per cell
    near = front.copy()
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            near = np.maximum(near, np.roll(np.roll(front, dx, axis=0), dy, axis=1))
    depth = near[ib[:, 0], ib[:, 1]]
    broken = ~np.isfinite(depth) | (b[:, 2] > depth + margin)
    return float(broken.mean())


def _turn(axis: np.ndarray, angle: float, about: np.ndarray, to: np.ndarray) -> np.ndarray:
    """4x4: turn by ``angle`` (radians) about ``axis`` through ``about``, then move ``about`` to ``to``."""
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(axis * angle).as_matrix()
    T[:3, 3] = to - T[:3, :3] @ about
    return T


def _thinned(view: PointCloud, voxel: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(points, outward normals, unit direction towards the camera) of a view, voxel-thinned."""
    from fusereg.geometry.differential import outward_normals

    normals = view.normals if view.normals is not None else outward_normals(view)
    keys = np.floor(np.asarray(view.points) / voxel).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    p, nrm = np.asarray(view.points)[first], np.asarray(normals)[first]
    d = nrm.mean(axis=0)
    return p, nrm, d / max(float(np.linalg.norm(d)), 1e-12)


def _moved(thinned, T: np.ndarray):
    p, nrm, d = thinned
    R = T[:3, :3]
    return p @ R.T + T[:3, 3], nrm @ R.T, d @ R.T


def _overlap(thinned, T: np.ndarray, other, distance: float) -> tuple[float, float]:
    """(share of a view's points, moved by ``T``, within ``distance`` of another view's points
    whose outward normals agree with theirs (within 60 degrees), RMS distance of those): a body's
    back laid onto its front lies close but faces the other way."""
    from scipy.spatial import cKDTree

    p, nrm, _ = _moved(thinned, T)
    gap, j = cKDTree(other[0]).query(p, distance_upper_bound=distance)
    near = np.isfinite(gap)
    near[near] &= np.einsum("ij,ij->i", nrm[near], other[1][j[near]]) > 0.5
    return float(near.mean()), float(np.sqrt(np.mean(gap[near] ** 2))) if near.any() else 0.0


def _apart(thinned, T: np.ndarray, other) -> float:
    """Angle (degrees) between a view's camera direction, moved by ``T``, and another view's."""
    return math.degrees(math.acos(float(np.clip(_moved(thinned, T)[2] @ other[2], -1.0, 1.0))))


def align_views(views: list[PointCloud], config: ViewAlignConfig = ViewAlignConfig(), aligned: bool = False) -> ViewAlignment:
    """Rigid transforms taking every view into the first one's frame (module doc); raises
    ShapeError naming a view that overlaps the others too little."""
    import open3d as o3d

    if len(views) < 1:
        raise ConfigError("align_views: no views given")
    n = len(views)
    transforms, fitness, rmse, turns = [np.eye(4)], [1.0], [0.0], [0.0]
    if aligned or n == 1:
        return ViewAlignment(np.repeat(np.eye(4)[None], n, axis=0), np.ones(n), np.zeros(n), np.zeros(n), np.zeros(n))
    first = np.asarray(views[0].points, dtype=np.float64)
    centred = first - first.mean(axis=0)
    up = np.linalg.eigh(centred.T @ centred)[1][:, -1]
    placed = first
    point_to_plane = o3d.pipelines.registration.TransformationEstimationPointToPlane()
    # (points, outward normals, direction towards its camera) of each placed view, thinned.
    thin = [_thinned(views[0], config.voxel)]
    violation = [0.0]

    def clash(T) -> float:
        p, nrm, d = _moved(candidate, T)
        shares = []
        for q, qn, dq in thin:
            shares.append(_violation(p, nrm, q, dq, config.pixel, config.margin))
            shares.append(_violation(q, qn, p, d, config.pixel, config.margin))
        return float(np.mean(shares))

    for k in range(1, n):
        pts = np.asarray(views[k].points, dtype=np.float64)
        candidate = _thinned(views[k], config.voxel)
        target = _o3d_cloud(o3d, placed, config.voxel)
        source = _o3d_cloud(o3d, pts, config.voxel)
        best = None
        for step in range(int(math.ceil(360.0 / config.angle_step))):
            angle = math.radians(step * config.angle_step)
            coarse = _turn(up, angle, pts.mean(axis=0), placed.mean(axis=0))
            # A side view's centroid lies half a body's depth from a front view's: a wide
            # first pass reaches it, a narrower one settles.
            for reach in (2.5 * config.coarse_distance, config.coarse_distance):
                coarse = o3d.pipelines.registration.registration_icp(
                    source, target, reach, np.asarray(coarse), point_to_plane,
                    o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=config.coarse_iterations),
                ).transformation
            fit, err = _overlap(candidate, np.asarray(coarse), thin[-1], config.fine_distance)
            broken = clash(np.asarray(coarse))
            # A placement that lays another side over the view before (module doc) ranks last.
            laid_over = _apart(candidate, np.asarray(coarse), thin[-1]) < config.same_side_deg and fit < config.same_side_fitness
            key = (fit - broken - float(laid_over), -err)
            log.debug("view %d start %.0f: fitness %.3f, free-space violation %.3f", k, step * config.angle_step, fit, broken)
            if best is None or key > best[0]:
                best = (key, coarse, step * config.angle_step)
        _, start, turn = best
        result = o3d.pipelines.registration.registration_icp(
            source, target, config.fine_distance, start, point_to_plane,
            o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=config.fine_iterations),
        )
        name = getattr(views[k], "name", f"view {k}")
        T = np.asarray(result.transformation)
        fit, err = _overlap(candidate, T, thin[-1], config.fine_distance)
        broken = clash(T)
        apart = _apart(candidate, T, thin[-1])
        log.info("view %s: fitness %.3f, rmse %.1f mm, free-space violation %.3f, %.0f degrees from the view before", name, fit, 1000 * err, broken, apart)
        if apart < config.same_side_deg and fit < config.same_side_fitness:
            raise ShapeError(
                f"{name}: its best placement looks the same way as the view before ({apart:.0f} degrees apart) but overlaps it only "
                f"{fit:.0%} (same_side_fitness {config.same_side_fitness:.0%}): a view of another side laid over this one, "
                "so the views share too little surface (take views at most about 60 degrees apart)"
            )
        if fit < config.min_fitness or broken > config.max_violation:
            raise ShapeError(
                f"{name}: after alignment only {fit:.0%} of its points lie within {1000 * config.fine_distance:.0f} mm of the "
                f"view before (min_fitness {config.min_fitness:.0%}) and {broken:.0%} contradict what another camera saw, lying where it saw "
                f"nothing or in front of what it saw (max_violation {config.max_violation:.0%}): the views share too little surface (take views "
                "at most about 60 degrees apart), or they are not of the same still person"
            )
        thin.append(_moved(candidate, T))
        violation.append(broken)
        transforms.append(T)
        fitness.append(fit)
        rmse.append(err)
        turns.append(turn)
        placed = pts @ T[:3, :3].T + T[:3, 3]  # the next view is aligned to this one: neighbours overlap most
    return ViewAlignment(np.array(transforms), np.array(fitness), np.array(rmse), np.array(turns), np.array(violation))


def merge_views(views: list[PointCloud], alignment: ViewAlignment, name: str = "views") -> PointCloud:
    """One cloud of every view moved by its transform (normals turned with it, when all have them)."""
    moved, normals = [], []
    for view, T in zip(views, alignment.transforms):
        moved.append(np.asarray(view.points) @ T[:3, :3].T + T[:3, 3])
        normals.append(None if view.normals is None else np.asarray(view.normals) @ T[:3, :3].T)
    points = np.vstack(moved)
    if not np.isfinite(points).all():
        raise ShapeError(f"{name}: the merged views hold NaN or Inf")
    return PointCloud(points, None if any(n is None for n in normals) else np.vstack(normals), name=name)
