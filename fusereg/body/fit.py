"""Fit a parametric body to a scan by the mean squared distance of its correspondences.

Each scan point x_i comes with its template surface point (triangle t_i, barycentric b_i) from
:mod:`fusereg.correspondence.template`; on the posed model that point is  m_i = sum_k b_ik v[t_ik]  (the
template is the model's mean body in its rest pose, so the same triangle exists on every body).
The fit minimizes

    sum_i w_i rho(|x_i - m_i|^2) / sum_i w_i / sigma_ref^2  +  pose_prior sum_j |pose_j / spread_j|^2  +  shape_prior |(shape - mean) / range|^2
        +  hinge_prior sum_h max(0, |sin side_h| - sin free)^2 / 0.1^2

with side_h each knee's and elbow's lower bone's angle out of its flexion plane (a hinge barely
leaves it; :meth:`~fusereg.body.model.ParametricBody.hinges`; ``free``: ``hinge_free_deg``), w_i
the correspondence confidence, rho(r2) = r2 / (1 + r2 / sigma^2) a Geman-McClure weight that
caps a bad correspondence's pull at sigma (so a hand mapped onto the wrong side cannot drag the
body), and sigma_ref = 1 cm only to make the terms read in cm^2. Shape values are clamped to
the model's bounds after every step. With ``landmark_weight`` > 0 a landmark term joins the
correspondence stages (not the refine rounds): each given model vertex to its scan position,
under a Geman-McClure kernel of ``landmark_sigma``; ``fusereg register`` turns it on for its
anchored attempts only (on the FAUST meshes it moved the fit by +-1.5 mm, but pulled a foot
pressed against a knee into the knee).

Stages, each started where the previous one stopped (L-BFGS by default):

1. closed form: the similarity (rigid, or with scale) from template points to scan points
   (:func:`fusereg.geometry.alignment.umeyama`), weighted by confidence;
1b. ``orient``: each large body part (the vertices a joint dominates, 100 or more scan
   points, 8 cm or more long) gets its rotation by the same closed form, and the pose is
   solved so that each part's long axis points that way (the axis only: a limb's twist is
   ill-defined from a map that confuses its front and back). A squat or a raised knee is then
   reached directly instead of being searched for from the rest pose, where the pose stage
   fell into kneeling (two Anny squats as meshes: 17.6 and 14.6 -> 1.2 and 1.4 mm). Stages 2
   and 3 run from both starts, this one and the rest pose, and the lower loss goes on: where
   touching limbs mix the map, the parts point the wrong way;
2. ``global``: rotation and translation (and scale) refined, with a wide sigma (``sigma_start``);
3. ``pose``: the model's ``fit_joints`` added, sigma shrinking from ``sigma_start`` to ``sigma``
   (graduated non-convexity: with a 5 cm kernel from the start, raised arms 60 cm from the
   template's lowered ones would not pull at all; FAUST tr_reg_003 went from 35 to 8 mm);
4. ``shape``: the shape vector added;
5. ``refine`` (optional): ICP rounds. Each replaces every scan point's correspondence by its
   nearest point on the current fitted surface (Open3D) and adds each model vertex's nearest scan
   point (except where that is on the rim of a hole: the scanner did not see that part), with a
   tighter sigma. The dense map is centimetres off along the surface and these rounds slide the
   body to the scan. The residuals are point-to-plane (plus ``tangential_weight`` x the offset
   along the surface): with point-to-point residuals each round held the body near the last
   round's points and the rounds crept, stopping 1-2 cm off (five Anny scans, 32 rounds: 19 ->
   7 mm vertex error on the worst, 8.9 -> 3.8 mm mean; 24 rounds with 3 % of the tangential
   offset: 4.0 mm in three quarters of the time).

Measured on five Anny body-scanner scans (``fusereg bench body``), the pose prior's per-joint
scales (:attr:`~fusereg.body.model.ParametricBody.fit_joint_spread`) took the vertex error from
15 to 11 mm: with one scale for all joints the fit bent the five short spine segments in a
zig-zag and shrugged the clavicles to absorb correspondence error.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from typing import Literal

import numpy as np

from fusereg.body.model import BodyParams, ParametricBody
from fusereg.errors import ConfigError, FuseregError
from fusereg.geometry.alignment import umeyama
from fusereg.geometry.differential import face_normals
from fusereg.geometry.visibility import visible_vertices
from fusereg.shapes import TriangleMesh, surface_points

__all__ = ["FitConfig", "BodyFit", "fit_body", "closest_surface", "anneal"]

log = logging.getLogger(__name__)

_SIGMA_REF = 0.01  # metres: the data term reads in cm^2


@dataclasses.dataclass(frozen=True)
class FitConfig:
    """Settings of :func:`fit_body` (distances in metres, the scan's units after cleanup).

    Attributes:
        orient_steps, global_steps, pose_steps, shape_steps: optimizer iterations of each stage
            (module doc; 0 orient steps: the pose starts at rest).
        refine_rounds, refine_steps: nearest-surface rounds (0 rounds: off) and iterations per round.
        refine_min_gain: stop the rounds early once one lowers the loss by less than this share
            of the round before's (0: run them all).
        optimizer: "lbfgs" (default: on exact correspondences of an Anny scan it reaches 2-4 mm
            vertex error where Adam with twice the iterations stops at 4-7 mm) or "adam".
        lbfgs_iter: L-BFGS iterations per restart (the shape bounds are enforced between restarts).
        lr: Adam's learning rate (radians, metres and shape units alike).
        sigma: Geman-McClure scale of the correspondence stages.
        sigma_start: the scale the ``global`` stage uses and the ``pose`` stage starts from,
            shrinking geometrically to ``sigma`` over its L-BFGS restarts (or Adam steps).
        refine_sigma: the same for the nearest-surface rounds.
        refine_sigma_start: when set, the nearest-surface rounds' scale shrinks geometrically from
            it to ``refine_sigma`` (a start far from the scan, e.g. a canonical pose, needs the
            first rounds to pull limbs from tens of centimetres away); None: ``refine_sigma``
            throughout.
        pose_prior, shape_prior: weights of the priors (module doc).
        hinge_prior: weight of the hinge prior: each knee's and elbow's lower bone out of its
            flexion plane by more than ``hinge_free_deg``
            (:meth:`~fusereg.body.model.ParametricBody.hinges`) costs like 1 cm^2 of the data
            term per 0.1 of the sine beyond (0: off). An arm is nearly a cylinder, so without it
            a fit can lay the upper arm turned about its bone and bend the elbow sideways: FAUST
            tr_reg_003's and tr_reg_047's fits had elbows 55-71 degrees out of plane and failed
            the pose verdict; with it they are 15 degrees out and pass (``fusereg bench
            register-pairs``, the 10 FAUST meshes: 8 -> 10 registered, 0.0138 -> 0.0137 through
            the fits).
        hinge_free_deg: the side angle the hinge prior leaves free (right fits read up to
            ~15 degrees at a straight joint).
        model_to_scan: weight, in the refine rounds, of each model vertex's distance to its
            nearest scan point (0: off), which the scan -> model term alone does not see.
        tangential_weight: in the nearest-surface rounds, the weight of the part of each offset
            along the surface (the part along the normal has weight 1; with ``normals``, the
            model -> scan term too). 1 is point-to-point; less lets the body slide along the
            scan instead of being held at the last round's points, ICP's classic cure for slow
            convergence: with 1, the rounds crept and the fit stopped centimetres off.
        fit_scale: estimate a global scale too (off: the scan is in metres, the model's shape
            carries its size).
        min_confidence: correspondences below it are left out.
        landmark_weight: weight, in the correspondence stages (not the refine rounds), of the
            distance from each of the body's landmark vertices to the scan's (0: off; needs
            ``landmarks``), under a Geman-McClure kernel of scale ``landmark_sigma``.
        landmark_sigma: that kernel's scale (m).
        seed: seeds torch (the fit itself has no randomness; this keeps it so).
    """

    orient_steps: int = 40
    global_steps: int = 20
    pose_steps: int = 100
    shape_steps: int = 100
    refine_rounds: int = 24
    refine_steps: int = 20
    refine_min_gain: float = 0.0
    optimizer: Literal["lbfgs", "adam"] = "lbfgs"
    lbfgs_iter: int = 20
    lr: float = 0.02
    sigma: float = 0.05
    sigma_start: float = 0.5
    refine_sigma: float = 0.02
    refine_sigma_start: float | None = None
    pose_prior: float = 0.01
    shape_prior: float = 0.01
    hinge_prior: float = 1.0
    hinge_free_deg: float = 15.0
    model_to_scan: float = 1.0
    tangential_weight: float = 0.03
    fit_scale: bool = False
    min_confidence: float = 0.0
    landmark_weight: float = 0.0
    landmark_sigma: float = 0.1
    seed: int = 0

    def __post_init__(self):
        for name in ("orient_steps", "global_steps", "pose_steps", "shape_steps", "refine_rounds", "refine_steps"):
            if getattr(self, name) < 0:
                raise ConfigError(f"fit.{name} must be >= 0, got {getattr(self, name)}")
        for name in ("lr", "sigma", "sigma_start", "refine_sigma", "landmark_sigma"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"fit.{name} must be > 0, got {getattr(self, name)}")
        if self.refine_sigma_start is not None and not self.refine_sigma_start > 0:
            raise ConfigError(f"fit.refine_sigma_start must be > 0 or None, got {self.refine_sigma_start}")
        if not 0.0 <= self.refine_min_gain < 1.0:
            raise ConfigError(f"fit.refine_min_gain must lie in [0, 1), got {self.refine_min_gain}")
        if not 0.0 <= self.hinge_free_deg < 90.0:
            raise ConfigError(f"fit.hinge_free_deg must lie in [0, 90), got {self.hinge_free_deg}")
        for name in ("pose_prior", "shape_prior", "hinge_prior", "landmark_weight"):
            if getattr(self, name) < 0:
                raise ConfigError(f"fit.{name} must be >= 0, got {getattr(self, name)}")
        if not 0.0 <= self.tangential_weight <= 1.0:
            raise ConfigError(f"fit.tangential_weight must lie in [0, 1], got {self.tangential_weight}")
        if self.optimizer not in ("lbfgs", "adam"):
            raise ConfigError(f"fit.optimizer must be 'lbfgs' or 'adam', got {self.optimizer!r}")
        if self.lbfgs_iter < 1:
            raise ConfigError(f"fit.lbfgs_iter must be >= 1, got {self.lbfgs_iter}")
        if not 0.0 <= self.min_confidence < 1.0:
            raise ConfigError(f"fit.min_confidence must lie in [0, 1), got {self.min_confidence}")


@dataclasses.dataclass(frozen=True, eq=False)
class BodyFit:
    """A fitted body.

    Attributes:
        params: the fitted :class:`~fusereg.body.model.BodyParams`.
        vertices: (N, 3) the fitted body's vertices (faces: the model's).
        faces: (M, 3) its triangles.
        residual: (P,) per scan point, distance to its corresponding point on the fitted body.
        surface_distance: (P,) per scan point, distance (metres) to its closest point on the
            fitted surface (lower: closer).
        surface_triangle: (P,) int64, the triangle (into ``faces``) of that closest point.
        surface_barycentric: (P, 3) its barycentric weights in that triangle (rows sum to 1);
            the three are :func:`closest_surface` of ``vertices`` and the scan points.
        weight: (P,) the final robust weight of each point in [0, 1] (confidence times the
            Geman-McClure weight; low: treated as a bad correspondence).
        losses: stage name -> final loss (with both starts of step 1b, "rest_global" and
            "rest_pose" are the rest pose's; the start whose "pose" loss is lower went on).
        seconds: wall time of the fit.
    """

    params: BodyParams
    vertices: np.ndarray
    faces: np.ndarray
    residual: np.ndarray
    surface_distance: np.ndarray
    surface_triangle: np.ndarray
    surface_barycentric: np.ndarray
    weight: np.ndarray
    losses: dict
    seconds: float

    def mesh(self, name: str = "fitted_body") -> TriangleMesh:
        return TriangleMesh(self.vertices, self.faces, name=name)


def anneal(start: float, end: float, k: int, n: int) -> float:
    """Step k of n on a geometric schedule from ``start`` to ``end`` (``start`` when n is 1)."""
    return start if n <= 1 else start * (end / start) ** (k / (n - 1))


def closest_surface(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest surface point of each query point: (triangle (P,), barycentric (P, 3), distance (P,))."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))
    hit = scene.compute_closest_points(o3d.core.Tensor(np.asarray(points, dtype=np.float32)))
    tri = hit["primitive_ids"].numpy().astype(np.int64)
    uv = hit["primitive_uvs"].numpy().astype(np.float64)
    bary = np.column_stack([1.0 - uv.sum(axis=1), uv])  # Open3D's uv weigh corners 1 and 2
    bary = np.clip(bary, 0.0, 1.0)
    bary /= bary.sum(axis=1, keepdims=True)
    dist = np.linalg.norm(surface_points(vertices, faces, tri, bary) - points, axis=1)
    return tri, bary, dist


def scan_boundary(points: np.ndarray, normals: np.ndarray, radius: float = 0.02) -> np.ndarray:
    """(P,) bool: the scan points on the rim of a hole or of the scan (Open3D's boundary test:
    a gap of more than 90 degrees between the neighbours within ``radius`` m, seen along the normal)."""
    import open3d as o3d

    cloud = o3d.t.geometry.PointCloud(o3d.core.Tensor(np.asarray(points, dtype=np.float32)))
    cloud.point.normals = o3d.core.Tensor(np.asarray(normals, dtype=np.float32))
    _, mask = cloud.compute_boundary_points(radius, 30, 90.0)
    return mask.numpy().astype(bool)


@dataclasses.dataclass(frozen=True)
class _Terms:
    """One stage's (or refine round's) fixed data terms: each scan point's body point (triangle,
    barycentric) and optional normals there, the kernel scale, and each model vertex's nearest
    scan point, optionally its normal, and its weight (0: unseen)."""

    tri: object
    bary: object
    sigma: float
    normals: object = None
    scan_points: object = None
    scan_normals: object = None
    seen: object = None
    landmarks: bool = False


def _part_axes(body: ParametricBody, template, tri, bary, x, conf, min_points: int = 100, min_length: float = 0.08) -> list:
    """(joint, rest axis (3,), target axis (3,), weight) of every large part (step 1b of the
    module doc): a part is the vertices a joint dominates (any joint: Anny's thighs and upper
    arms belong to twist bones that the fit does not pose, and follow their posed parents); its
    rotation is the weighted closed form from its scan points' template points to the scan
    points, its axis the principal direction of those template points, away from the joint."""
    owner = body.weights.argmax(axis=1)
    part = owner[body.faces[tri, np.argmax(bary, axis=1)]]
    on_template = surface_points(template.vertices, body.faces, tri, bary)
    out = []
    for j in np.unique(part).tolist():
        sel = (part == j) & (conf > 0)
        if sel.sum() < min_points:
            continue
        p, q, w = on_template[sel], x[sel], conf[sel]
        if np.ptp(p, axis=0).max() < min_length:
            continue
        centre = (w[:, None] * p).sum(axis=0) / w.sum()
        axis = np.linalg.eigh(((p - centre) * w[:, None]).T @ (p - centre))[1][:, -1]
        if axis @ (centre - template.joints[j]) < 0:
            axis = -axis
        out.append((j, axis, umeyama(p, q, w).rotation @ axis, float(w.sum())))
    return out


def _check_inputs(points, triangle, barycentric, confidence, body: ParametricBody):
    x = np.asarray(points, dtype=np.float64)
    tri = np.asarray(triangle, dtype=np.int64).ravel()
    bary = np.asarray(barycentric, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 3 or len(x) == 0:
        raise FuseregError(f"fit: expected (P, 3) scan points, got {x.shape}")
    if tri.shape != (len(x),) or bary.shape != (len(x), 3):
        raise FuseregError(f"fit: {len(x)} scan points but triangle {tri.shape} and barycentric {bary.shape}")
    if not (np.isfinite(x).all() and np.isfinite(bary).all()):
        raise FuseregError("fit: scan points or barycentric coordinates hold NaN or Inf")
    if tri.min() < 0 or tri.max() >= len(body.faces):
        raise FuseregError(f"fit: triangle indices outside [0, {len(body.faces)}): is the correspondence for the {body.name} template?")
    conf = np.ones(len(x)) if confidence is None else np.clip(np.asarray(confidence, dtype=np.float64).ravel(), 0.0, 1.0)
    if conf.shape != (len(x),):
        raise FuseregError(f"fit: {len(x)} scan points but {conf.shape} confidences")
    return x, tri, bary, conf


def fit_body(
    body: ParametricBody,
    points: np.ndarray,
    triangle: np.ndarray,
    barycentric: np.ndarray,
    confidence: np.ndarray | None = None,
    config: FitConfig = FitConfig(),
    progress: bool = True,
    normals: np.ndarray | None = None,
    boundary: np.ndarray | None = None,
    landmarks: tuple[np.ndarray, np.ndarray] | None = None,
    view: np.ndarray | None = None,
    start: BodyParams | None = None,
) -> BodyFit:
    """Fit ``body`` to scan ``points`` given their template surface points (module doc).

    Args:
        body: the body model (its template is what ``triangle`` indexes).
        points: (P, 3) scan points, metres.
        triangle, barycentric: (P,), (P, 3) each point's template surface point.
        confidence: (P,) in [0, 1] (default 1): weight of each correspondence.
        config: :class:`FitConfig`.
        progress: show a progress bar.
        normals: optional (P, 3) unit normals of the scan points, for the model -> scan term's
            point-to-plane distance (``config.tangential_weight``).
        boundary: optional (P,) bool, the scan points on the rim of a hole or of the scan
            (:func:`scan_boundary`). A model vertex whose nearest scan point is one of them lies
            over a part the scanner did not see (the top of the head, the soles) and is left out
            of the model -> scan term, which would otherwise pull it in to the rim.
        landmarks: optional (model vertex indices (L,), scan positions (L, 3)) pairs for the
            landmark term (``config.landmark_weight``).
        view: for a scan seen from one side, the unit direction towards its camera
            (:func:`fusereg.geometry.visibility.one_view_direction`): the model -> scan term then
            holds only the model vertices visible along it in each refine round, since the far
            side has no scan points to be near (on exact correspondences of a scan of an Anny
            body's back, the hidden front 40.7 mm off without it, 23.5 mm with it).
        start: optional body parameters to start from instead of steps 1 and 1b (a coarse fit
            of a landmark-free start, :mod:`fusereg.body.start`, whose correspondences are its
            own closest points: from the rest pose they led a T-pose's fit astray).
    """
    import torch
    from scipy.spatial import cKDTree
    from scipy.spatial.transform import Rotation

    from fusereg.progress import progress as bar

    t0 = time.perf_counter()
    x, tri, bary, conf = _check_inputs(points, triangle, barycentric, confidence, body)
    if normals is not None:
        normals = np.asarray(normals, dtype=np.float64)
        if normals.shape != x.shape or not np.isfinite(normals).all():
            raise FuseregError(f"fit: {len(x)} scan points but normals of shape {normals.shape} (or not finite)")
    if boundary is not None:
        boundary = np.asarray(boundary, dtype=bool).ravel()
        if boundary.shape != (len(x),):
            raise FuseregError(f"fit: {len(x)} scan points but a boundary mask of shape {boundary.shape}")
    lm_idx = lm_pos = None
    if landmarks is not None and config.landmark_weight > 0:
        lm_idx, lm_pos = np.asarray(landmarks[0], dtype=np.int64).ravel(), np.asarray(landmarks[1], dtype=np.float64)
        if lm_pos.shape != (len(lm_idx), 3) or not np.isfinite(lm_pos).all() or lm_idx.min() < 0 or lm_idx.max() >= body.n_vertices:
            raise FuseregError(f"fit: landmarks need {len(lm_idx)} model vertices in [0, {body.n_vertices}) and ({len(lm_idx)}, 3) finite positions")
    conf = np.where(conf >= config.min_confidence, conf, 0.0)
    if np.count_nonzero(conf) < 10:
        raise FuseregError(f"fit: only {np.count_nonzero(conf)} correspondences above confidence {config.min_confidence}")
    torch.manual_seed(config.seed)
    dt = torch.float64

    # 1. Closed form, from the template (the mean body at rest) to the scan.
    template = body.forward(body.params())
    init = umeyama(surface_points(template.vertices, body.faces, tri, bary), x, conf, with_scale=config.fit_scale)

    fit_idx = torch.as_tensor(body.joint_index(body.fit_joints))
    parts = _part_axes(body, template, tri, bary, x, conf) if config.orient_steps and start is None else []
    if start is None:
        rotation = torch.tensor(Rotation.from_matrix(init.rotation).as_rotvec(), dtype=dt, requires_grad=True)
        translation = torch.tensor(init.translation, dtype=dt, requires_grad=True)
        log_scale = torch.tensor(np.log(init.scale), dtype=dt, requires_grad=True)
        pose = torch.zeros(len(fit_idx), 3, dtype=dt, requires_grad=True)
        shape = torch.tensor(body.shape_default, dtype=dt, requires_grad=True)
    else:
        start = body.check_params(start)
        rotation = torch.tensor(start.rotation, dtype=dt, requires_grad=True)
        translation = torch.tensor(start.translation, dtype=dt, requires_grad=True)
        log_scale = torch.tensor(np.log(start.scale), dtype=dt, requires_grad=True)
        pose = torch.tensor(start.pose[fit_idx.numpy()], dtype=dt, requires_grad=True)
        shape = torch.tensor(start.shape, dtype=dt, requires_grad=True)
    lo, hi = (torch.as_tensor(b, dtype=dt) for b in body.shape_bounds)
    span = torch.clamp(hi - lo, min=1e-6)
    mean_shape = torch.as_tensor(body.shape_default, dtype=dt)
    faces_t = torch.as_tensor(body.faces)
    pose_weight = torch.as_tensor(1.0 / body.pose_spread() ** 2, dtype=dt)[:, None]
    x_t = torch.as_tensor(x, dtype=dt)
    conf_t = torch.as_tensor(conf, dtype=dt)
    lm_idx_t = None if lm_idx is None else torch.as_tensor(lm_idx)
    lm_pos_t = None if lm_pos is None else torch.as_tensor(lm_pos, dtype=dt)

    hinges = body.hinges()
    hinge_joint = torch.as_tensor([h[1] for h in hinges])
    hinge_lower, hinge_axis = (torch.as_tensor(np.array([h[k] for h in hinges]), dtype=dt) for k in (3, 4))
    hinge_free = float(np.sin(np.radians(config.hinge_free_deg)))

    def full_pose():
        p = torch.zeros(body.n_joints, 3, dtype=dt)
        return p.index_put((fit_idx,), pose)

    def posed():
        v, *_ = body.torch_forward(shape, full_pose(), rotation, translation, torch.exp(log_scale))
        return v

    def robust(r2, sigma):
        return r2 / (1.0 + r2 / sigma**2)

    def squared(d, normals):
        # |d|^2, or with normals its part along them plus tangential_weight x the rest.
        if normals is None:
            return (d**2).sum(dim=1)
        along = (d * normals).sum(dim=1) ** 2
        return along + config.tangential_weight * ((d**2).sum(dim=1) - along)

    def loss_of(v, terms: _Terms):
        m = torch.einsum("pk,pkd->pd", terms.bary, v[faces_t[terms.tri]])
        r2 = squared(x_t - m, terms.normals)
        data = (conf_t * robust(r2, terms.sigma)).sum() / conf_t.sum() / _SIGMA_REF**2
        if terms.scan_points is not None:
            # Model -> scan: a body part longer or wider than the scan's finds no scan points.
            r2 = squared(v - terms.scan_points, terms.scan_normals)
            data = data + config.model_to_scan * (terms.seen * robust(r2, terms.sigma)).mean() / _SIGMA_REF**2
        if terms.landmarks:
            r2 = ((v[lm_idx_t] - lm_pos_t) ** 2).sum(dim=1)
            data = data + config.landmark_weight * robust(r2, config.landmark_sigma).mean() / _SIGMA_REF**2
        prior = pose_priors() + config.shape_prior * (((shape - mean_shape) / span) ** 2).sum()
        return data + prior

    def pose_priors():
        value = config.pose_prior * (pose_weight * pose**2).sum()
        if config.hinge_prior > 0:
            # Each hinge's lower bone turned by its joint (Rodrigues), its sine out of the plane.
            r = full_pose()[hinge_joint]
            angle = torch.sqrt((r**2).sum(dim=1, keepdim=True) + 1e-12)
            k = r / angle
            v = hinge_lower * torch.cos(angle) + torch.cross(k, hinge_lower, dim=1) * torch.sin(angle) + k * (k * hinge_lower).sum(dim=1, keepdim=True) * (1 - torch.cos(angle))
            beyond = torch.relu((v * hinge_axis).sum(dim=1).abs() - hinge_free)
            value = value + config.hinge_prior * (beyond**2).sum() / 0.1**2
        return value

    if parts:
        part_joint = torch.as_tensor([p[0] for p in parts])
        part_rest, part_target = (torch.as_tensor(np.array([p[k] for p in parts]), dtype=dt) for k in (1, 2))
        part_weight = torch.as_tensor([p[3] for p in parts], dtype=dt)

    def orient_loss():
        # Each part's long axis, as the pose turns it, against the axis its points call for; a
        # direction 0.1 off (6 degrees) weighs like 1 cm^2 of the data term.
        _, transforms, _, _ = body.torch_forward(shape, full_pose(), rotation, translation, torch.exp(log_scale))
        turned = torch.einsum("pab,pb->pa", transforms[part_joint, :3, :3], part_rest)
        gap = (part_weight * ((turned - part_target) ** 2).sum(dim=1)).sum() / part_weight.sum() / 0.1**2
        return gap + pose_priors()

    def objective(name, terms):
        return orient_loss() if name == "orient" else loss_of(posed(), terms)

    motion = [rotation, translation] + ([log_scale] if config.fit_scale else [])
    posing = [("global", config.global_steps, motion), ("pose", config.pose_steps, motion + [pose])]
    finish = [("shape", config.shape_steps, motion + [pose, shape])]
    finish += [(f"refine{k + 1}", config.refine_steps, motion + [pose, shape]) for k in range(config.refine_rounds if config.refine_steps else 0)]
    oriented = [("orient", config.orient_steps, [pose])] + posing if parts and config.orient_steps else []
    total = sum(s[1] for s in oriented + posing + finish)
    losses: dict[str, float] = {}
    normals_t = None if normals is None else torch.as_tensor(normals, dtype=dt)
    scan_tree = cKDTree(x)
    first = _Terms(torch.as_tensor(tri), torch.as_tensor(bary, dtype=dt), config.sigma, landmarks=lm_idx is not None)

    def run(stages, pbar, log_as: str = "") -> float:
        """Run stages one after the other; the last stage's final loss."""
        terms, value, last_round = first, float("nan"), None
        for i, (name, steps, variables) in enumerate(stages):
            if not name.startswith("refine"):
                terms = dataclasses.replace(terms, sigma=config.sigma)
            else:
                with torch.no_grad():
                    v = posed().numpy()
                near_tri, near_bary, _ = closest_surface(v, body.faces, x)
                along = torch.as_tensor(face_normals(v, body.faces[near_tri]), dtype=dt)
                k = int(name[len("refine") :]) - 1
                sigma = config.refine_sigma if config.refine_sigma_start is None else anneal(config.refine_sigma_start, config.refine_sigma, k, config.refine_rounds)
                terms = _Terms(torch.as_tensor(near_tri), torch.as_tensor(near_bary, dtype=dt), sigma, along)
                if config.model_to_scan > 0:
                    nearest = scan_tree.query(v)[1]
                    seen = np.ones(len(v), bool) if boundary is None else ~boundary[nearest]  # (fit_body's doc)
                    if view is not None:
                        seen &= visible_vertices(v, body.faces, view)
                    terms = dataclasses.replace(
                        terms,
                        scan_points=x_t[nearest],
                        scan_normals=None if normals_t is None else normals_t[nearest],
                        seen=torch.as_tensor(seen, dtype=dt),
                    )
            value = float("nan")
            if steps == 0:
                continue
            for t in (rotation, translation, log_scale, pose, shape):
                # Only this stage's variables take gradients: the shape's runs through the whole
                # body's blend shapes, and a fixed one is cached by the model.
                t.requires_grad_(any(t is v for v in variables))
            if config.optimizer == "lbfgs":
                # Restarts of at most lbfgs_iter iterations; the shape is clamped between them.
                starts = list(range(0, steps, config.lbfgs_iter))
                for r, begin in enumerate(starts):
                    n = min(config.lbfgs_iter, steps - begin)
                    if name in ("global", "pose"):
                        # Graduated non-convexity: a wide kernel first, so that limbs far from
                        # their scan points (arms raised, the template's down) still pull.
                        terms = dataclasses.replace(terms, sigma=anneal(config.sigma_start, config.sigma, r, len(starts) if name == "pose" else 1))
                    opt = torch.optim.LBFGS(variables, lr=1.0, max_iter=n, history_size=20, line_search_fn="strong_wolfe")

                    def closure(opt=opt, terms=terms, name=name):
                        opt.zero_grad()
                        loss = objective(name, terms)
                        loss.backward()
                        return loss

                    value = float(opt.step(closure).detach())
                    with torch.no_grad():
                        shape.clamp_(lo, hi)
                    pbar.update(n)
            else:
                opt = torch.optim.Adam(variables, lr=config.lr)
                for k in range(steps):
                    if name in ("global", "pose"):
                        terms = dataclasses.replace(terms, sigma=anneal(config.sigma_start, config.sigma, k, steps if name == "pose" else 1))
                    opt.zero_grad()
                    loss = objective(name, terms)
                    loss.backward()
                    opt.step()
                    with torch.no_grad():
                        shape.clamp_(lo, hi)
                    value = float(loss.detach())
                    pbar.update(1)
            losses[log_as + name] = value
            log.debug("fit stage %s%s: loss %.4g", log_as, name, value)
            if name.startswith("refine") and config.refine_min_gain > 0:
                if last_round is not None and last_round - value < config.refine_min_gain * abs(last_round):
                    pbar.update(sum(s[1] for s in stages[i + 1 :]))  # the rounds left (always last)
                    break
                last_round = value
        return value

    state = lambda: [t.detach().clone() for t in (rotation, translation, log_scale, pose, shape)]

    def restore(saved):
        with torch.no_grad():
            for t, v in zip((rotation, translation, log_scale, pose, shape), saved):
                t.copy_(v)

    with bar(total=total, desc=f"fitting {body.name}", disable=not progress) as pbar:
        if oriented and not config.global_steps + config.pose_steps:
            run(oriented, pbar)  # nothing to compare the starts by
        elif oriented:
            # Two starts, kept by the pose stage's loss: the parts' axes reach a squat or a
            # raised knee that the rest pose does not, but where touching limbs mix the map
            # they point the wrong way, and the rest pose's wide kernel forgives more.
            at_rest = state()
            from_parts = run(oriented, pbar)
            turned = state()
            restore(at_rest)
            from_rest = run(posing, pbar, log_as="rest_")
            if from_parts <= from_rest:
                restore(turned)
        else:
            run(posing, pbar)
        run(finish, pbar)

    with torch.no_grad():
        p = full_pose().numpy().copy()
        params = BodyParams(
            body.name, shape.detach().numpy().copy(), p, rotation.detach().numpy().copy(), translation.detach().numpy().copy(), float(torch.exp(log_scale))
        )
    out = body.forward(params)
    m = surface_points(out.vertices, body.faces, tri, bary)
    residual = np.linalg.norm(x - m, axis=1)
    surface_tri, surface_bary, surface = closest_surface(out.vertices, body.faces, x)
    weight = conf / (1.0 + (residual / config.sigma) ** 2) ** 2  # Geman-McClure weight: rho'(r2)
    return BodyFit(params, out.vertices, body.faces, residual, surface, surface_tri, surface_bary, weight, losses, time.perf_counter() - t0)
