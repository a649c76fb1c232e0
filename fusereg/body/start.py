"""Where a body fit starts when no landmark labelling is trusted: the body stood up in the scan.

Fused Kinect scans, multi-camera clouds and other real captures defeat the geodesic extremity
detector (:mod:`fusereg.landmarks.detection`): legs fused into one piece, hands merged with the
hips, surfaces centimetres thick. People are scanned standing, in a few poses (arms out in a T,
down in an A, or by the sides), so a fit can start from those instead, found in two steps on a
coarse cloud of the scan:

1. **Placement** (:func:`place_canonical`). For each candidate up direction (both signs of the
   two principal axes of largest spread: a standing body's height, or in a T-pose its arm span)
   and each facing (every ``azimuth_step`` degrees about it), the model's mean body is scaled to
   the scan's height along that up, set on the scan's top and centre, and aligned by a
   similarity ICP of its torso, legs and head (the arms are left out: their pose is what is
   unknown). Each canonical pose is then scored by the trimmed two-way distance (the body's
   torso, legs and head to the scan, and the whole scan to the posed body).
2. **Coarse fits** (:func:`body_starts`). The best placement of each facing is fitted by
   :func:`fusereg.body.fit.fit_body` from its nearest-surface correspondences, with nearest-
   surface rounds whose kernel shrinks from 20 cm (``refine_sigma_start``) so that limbs a
   canonical pose puts tens of centimetres off are pulled in, and judged by the registration's
   verdict (:mod:`fusereg.body.plausibility`) on the coarse cloud. Front and back are tried both,
   since a blobby surface barely tells them apart: the feet and the face do, once fitted.
   Other poses and up directions follow only while no coarse fit passes.

A :class:`BodyStart` is a coarse fit's parameters with its verdict; the registration fits the
best one at full size (:mod:`fusereg.jobs.register`, which also ranks the FUSE route's and a
capture's joints' starts by the same coarse fit, :func:`coarse_fit`).
"""

from __future__ import annotations

import dataclasses
import logging
import time

import numpy as np

from fusereg.body.fit import BodyFit, FitConfig, closest_surface, fit_body
from fusereg.body.model import BodyParams, ParametricBody
from fusereg.body.plausibility import BodyRegions, PlausibilityConfig, Verdict, assess_fit
from fusereg.errors import ConfigError, FuseregError
from fusereg.geometry.visibility import one_view_direction

__all__ = [
    "CANONICAL_POSES",
    "COARSE_FIT",
    "StartConfig",
    "Placement",
    "BodyStart",
    "canonical_pose",
    "up_candidates",
    "place_canonical",
    "coarse_sample",
    "coarse_fit",
    "body_starts",
]

log = logging.getLogger(__name__)

#: The poses people are scanned in: each upper arm's angle below horizontal (degrees), elbows straight.
CANONICAL_POSES = {"A": 45.0, "T": 0.0, "down": 75.0}

#: The coarse fits' settings: about a third of a full fit's iterations, the nearest-surface rounds
#: reaching out from 20 cm (module doc). On this project's 2-core machine 5-8 s each. From a body's
#: own correspondences: 16 mm from it with 30 shape steps, 23 with 10.
COARSE_FIT = FitConfig(orient_steps=20, global_steps=10, pose_steps=30, shape_steps=30, refine_rounds=8, refine_steps=10, refine_sigma_start=0.2)

# Joint-name fragments of the arms (Anny and SMPL-X): their vertices stay out of the placement.
_ARM_WORDS = ("arm", "wrist", "hand", "finger", "metacarpal", "shoulder", "elbow", "thumb", "index", "middle", "ring", "pinky")


@dataclasses.dataclass(frozen=True)
class StartConfig:
    """Settings of :func:`body_starts`.

    Attributes:
        sample_points: points of the coarse cloud (a seeded subsample of the scan).
        azimuth_step: degrees between the facings tried about each up direction.
        poses: canonical poses tried, names of :data:`CANONICAL_POSES`, the first the default one.
        rigid_iterations: similarity ICP iterations of each placement.
        max_coarse: coarse fits at most (each with the settings :data:`COARSE_FIT`).
        seed: seeds the subsample.
    """

    sample_points: int = 3000
    azimuth_step: float = 30.0
    poses: tuple[str, ...] = ("A", "T", "down")
    rigid_iterations: int = 15
    max_coarse: int = 6
    seed: int = 0

    def __post_init__(self):
        if isinstance(self.sample_points, bool) or not isinstance(self.sample_points, int) or self.sample_points < 200:
            raise ConfigError(f"start.sample_points must be an integer >= 200, got {self.sample_points!r}")
        if not 0 < self.azimuth_step <= 180:
            raise ConfigError(f"start.azimuth_step must lie in (0, 180] degrees, got {self.azimuth_step!r}")
        bad = [p for p in self.poses if p not in CANONICAL_POSES]
        if bad or not self.poses:
            raise ConfigError(f"start.poses {list(self.poses)}: allowed {list(CANONICAL_POSES)} (at least one)")
        object.__setattr__(self, "poses", tuple(self.poses))
        if self.rigid_iterations < 1 or self.max_coarse < 1:
            raise ConfigError(f"start.rigid_iterations and start.max_coarse must be >= 1, got {self.rigid_iterations}, {self.max_coarse}")


@dataclasses.dataclass(frozen=True, eq=False)
class Placement:
    """A canonical body set into the scan by a similarity (step 1 of the module doc).

    Attributes:
        up, front: (3,) unit directions of the body's up and facing in the scan's frame.
        pose: the canonical pose's name.
        rotation, scale, translation: the similarity taking the model's body into the scan.
        score: trimmed two-way distance (m; lower is better).
    """

    up: np.ndarray
    front: np.ndarray
    pose: str
    rotation: np.ndarray
    scale: float
    translation: np.ndarray
    score: float

    def describe(self) -> dict:
        return {"up": _rounded(self.up), "front": _rounded(self.front), "pose": self.pose, "placement_mm": round(1000 * self.score, 1)}


@dataclasses.dataclass(frozen=True, eq=False)
class BodyStart:
    """A start for a full fit: a coarse fit's parameters and its verdict on the coarse cloud.

    Attributes:
        route: where it came from: "canonical", "joints" or "fuse".
        params: the coarse fit's body parameters.
        verdict: its :class:`~fusereg.body.plausibility.Verdict` (``score``: lower is better).
        info: what the route says of it (pose, up, front, placement score, seconds).
    """

    route: str
    params: BodyParams
    verdict: Verdict
    info: dict

    @property
    def score(self) -> float:
        return self.verdict.score

    def to_dict(self) -> dict:
        return {"route": self.route, "params": self.params.to_dict(), "verdict": self.verdict.to_dict(), "info": self.info}

    @classmethod
    def from_dict(cls, data: dict) -> BodyStart:
        v = data["verdict"]
        verdict = Verdict(v["status"], tuple(v["reasons"]), v["figures"], bool(v.get("scan_unusable", False)))
        return cls(data["route"], BodyParams.from_dict(data["params"]), verdict, dict(data.get("info", {})))


def _rounded(v) -> list[float]:
    return [round(float(c), 4) for c in v]


def canonical_pose(body: ParametricBody, name: str) -> np.ndarray:
    """(J, 3) the canonical pose ``name`` (:data:`CANONICAL_POSES`) of ``body``, elbows straight."""
    if name not in CANONICAL_POSES:
        raise ConfigError(f"canonical pose {name!r}; allowed: {list(CANONICAL_POSES)}")
    return body.arms_pose(CANONICAL_POSES[name], straighten=True)


def up_candidates(points: np.ndarray) -> list[np.ndarray]:
    """Unit up directions to try: both signs of the principal axes of largest and second-largest
    spread (a standing body's height; in a T-pose the arm span may be the largest)."""
    centred = points - points.mean(axis=0)
    _, vectors = np.linalg.eigh(centred.T @ centred)
    return [s * vectors[:, k] for k in (2, 1) for s in (1.0, -1.0)]


def _frame(body: ParametricBody, up: np.ndarray, front: np.ndarray) -> np.ndarray:
    """(3, 3) the rotation taking the model's up and facing to ``up`` and ``front``."""
    model_front = np.cross(body.left, body.up)
    model = np.column_stack([body.up, model_front, np.cross(body.up, model_front)])
    scan = np.column_stack([up, front, np.cross(up, front)])
    return scan @ model.T


def _similarity_icp(source: np.ndarray, tree, target: np.ndarray, rotation, scale, translation, iterations: int):
    """A trimmed similarity ICP of ``source`` (n, 3) onto ``target`` (its KD-tree ``tree``): the
    closest 80 % of the pairs count each round (a body part the scan lacks must not drag it)."""
    from fusereg.geometry.alignment import umeyama

    for _ in range(iterations):
        moved = scale * source @ rotation.T + translation
        d, j = tree.query(moved)
        keep = d <= max(np.percentile(d, 80), 0.02)
        fit = umeyama(source[keep], target[j[keep]])
        rotation, scale, translation = fit.rotation, fit.scale, fit.translation
    return rotation, scale, translation


def _two_way(moved: np.ndarray, core: np.ndarray, tree, target: np.ndarray, cap: float = 0.1) -> float:
    """Mean capped distance of the body's core vertices to the scan plus the scan's to the whole
    body: both an arm the body lacks and one it holds elsewhere count."""
    from scipy.spatial import cKDTree

    to_scan = np.minimum(tree.query(moved[core])[0], cap).mean()
    to_body = np.minimum(cKDTree(moved).query(target)[0], cap).mean()
    return float(to_scan + to_body)


def place_canonical(body: ParametricBody, points: np.ndarray, config: StartConfig = StartConfig()) -> list[Placement]:
    """Every (up, facing, pose) placement of the canonical bodies in ``points`` (n, 3) (metres),
    best first (module doc, step 1)."""
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(config.seed)
    tree = cKDTree(points)
    owner = np.asarray(body.joint_names)[body.weights.argmax(axis=1)]
    arm = np.array([any(w in name for w in _ARM_WORDS) for name in owner])
    take = rng.choice(body.n_vertices, size=min(2000, body.n_vertices), replace=False)
    posed = {p: body.forward(body.params(pose=canonical_pose(body, p))).vertices[take] for p in config.poses}
    core = ~arm[take]
    reference = posed[config.poses[0]]
    height = np.ptp(reference @ body.up)
    out = []
    for up in up_candidates(points):
        along = points @ up
        top, bottom = np.percentile(along, 99.5), np.percentile(along, 0.5)
        side = np.cross(up, [1.0, 0.0, 0.0] if abs(up[0]) < 0.9 else [0.0, 1.0, 0.0])
        side /= np.linalg.norm(side)
        other = np.cross(up, side)
        centre = points.mean(axis=0) - (points.mean(axis=0) @ up) * up
        for azimuth in np.arange(0.0, 360.0, config.azimuth_step):
            a = np.radians(azimuth)
            front = np.cos(a) * side + np.sin(a) * other
            rotation, scale = _frame(body, up, front), (top - bottom) / height
            moved = scale * reference @ rotation.T
            translation = (top - (moved @ up).max()) * up + centre - (moved.mean(axis=0) - (moved.mean(axis=0) @ up) * up)
            rotation, scale, translation = _similarity_icp(reference[core], tree, points, rotation, scale, translation, config.rigid_iterations)
            for pose, vertices in posed.items():
                score = _two_way(scale * vertices @ rotation.T + translation, core, tree, points)
                out.append(Placement(up, rotation @ np.cross(body.left, body.up), pose, rotation, float(scale), translation, score))
    out.sort(key=lambda p: p.score)
    return out


def coarse_sample(n_points: int, config: StartConfig = StartConfig()) -> np.ndarray:
    """Sorted indices of the coarse cloud among a scan's ``n_points`` points (seeded): every
    route's coarse fit is judged on the same points."""
    rng = np.random.default_rng(config.seed)
    return np.sort(rng.choice(n_points, size=min(config.sample_points, n_points), replace=False))


def coarse_fit(
    body: ParametricBody,
    points: np.ndarray,
    normals: np.ndarray | None,
    triangle: np.ndarray,
    barycentric: np.ndarray,
    confidence: np.ndarray | None,
    regions: BodyRegions,
    config: FitConfig = COARSE_FIT,
    checks: PlausibilityConfig = PlausibilityConfig(),
    landmarks: tuple[np.ndarray, np.ndarray] | None = None,
    thickness: float | None = None,
    scan: tuple[np.ndarray, np.ndarray | None] | None = None,
) -> tuple[BodyFit, Verdict]:
    """A quick fit of ``points`` (a coarse cloud) from its template correspondences, and its
    verdict on the whole scan ``scan`` (its points and normals; default: the coarse cloud, whose
    spacing of 2-3 cm leaves a tenth of a right fit's body "3 cm from any scan point"), without
    hole rims; ``thickness``: the scan's surface spread (:func:`fusereg.body.plausibility.noise_limits`)."""
    view = None if normals is None else one_view_direction(normals)
    fit = fit_body(body, points, triangle, barycentric, confidence, config, progress=False, normals=normals, landmarks=landmarks, view=view)
    judged, judged_normals = (points, normals) if scan is None else scan
    distance = fit.surface_distance if scan is None else closest_surface(fit.vertices, fit.faces, judged)[2]
    verdict = assess_fit(judged, fit.vertices, fit.faces, distance, regions, None, checks, judged_normals, thickness)
    return fit, verdict


def _placement_order(placements: list[Placement], config: StartConfig) -> list[Placement]:
    """The placements worth a coarse fit, in order: the best one's frame and its opposite facing
    in the default pose; then the other poses of both; then the best frame of every other up."""
    best = placements[0]
    same_up = [p for p in placements if p.up @ best.up > 0.999]
    back = [p for p in same_up if p.front @ best.front < -0.5]
    frames = [best] + back[:1]
    order = []
    for pose in config.poses:
        for f in frames:
            cand = [p for p in same_up if p.pose == pose and p.front @ f.front > 0.999]
            order += cand[:1]
    for p in placements:  # other ups, best placement of each
        if all(p.up @ q.up < 0.999 for q in order):
            order.append(p)
    return order


def body_starts(
    body: ParametricBody,
    points: np.ndarray,
    normals: np.ndarray | None,
    regions: BodyRegions,
    config: StartConfig = StartConfig(),
    checks: PlausibilityConfig = PlausibilityConfig(),
    extra: tuple[tuple[str, BodyParams, dict], ...] = (),
    thickness: float | None = None,
) -> list[BodyStart]:
    """Coarse-fitted canonical starts of the scan ``points`` (P, 3) with outward ``normals``, best
    first (module doc); ``extra`` (route, params, info) starts (e.g. a pose fitted to a
    capture's joints) are coarse-fitted first from their own bodies; ``thickness``: the scan's
    surface spread, for the verdict's limits. Canonical placements stop
    once ``max_coarse`` coarse fits ran, or two facings and a plausible fit were tried."""
    if len(points) < 10:
        raise FuseregError(f"body starts: only {len(points)} scan points")
    t0 = time.perf_counter()
    take = coarse_sample(len(points), config)
    x = np.asarray(points, dtype=np.float64)[take]
    n = None if normals is None else np.asarray(normals, dtype=np.float64)[take]

    def from_body(vertices: np.ndarray):
        tri, bary, dist = closest_surface(vertices, body.faces, x)
        scan = (np.asarray(points, dtype=np.float64), None if normals is None else np.asarray(normals, dtype=np.float64))
        return coarse_fit(body, x, n, tri, bary, np.exp(-0.5 * (dist / 0.05) ** 2), regions, COARSE_FIT, checks, thickness=thickness, scan=scan)

    starts, bodies = [], []
    for route, params, info in extra:
        t = time.perf_counter()
        fit, verdict = from_body(body.forward(params).vertices)
        starts.append(BodyStart(route, fit.params, verdict, info | {"seconds": round(time.perf_counter() - t, 2)}))
        bodies.append(fit.vertices)
    placements = place_canonical(body, x, config)
    log.info("body starts: %d placements in %.1f s", len(placements), time.perf_counter() - t0)
    tried = 0
    for p in _placement_order(placements, config):
        if tried >= config.max_coarse or (tried >= 2 and any(s.verdict.ok for s in starts)):
            break
        t = time.perf_counter()
        vertices = body.forward(body.params(pose=canonical_pose(body, p.pose))).vertices
        fit, verdict = from_body(p.scale * vertices @ p.rotation.T + p.translation)
        info = p.describe() | {"seconds": round(time.perf_counter() - t, 2)}
        starts.append(BodyStart("canonical", fit.params, verdict, info))
        bodies.append(fit.vertices)
        log.info("body start %s: %s, score %.1f (%.1f s)", info, verdict.status, verdict.score, info["seconds"])
        tried += 1
    return _distinct(starts, bodies)


#: Coarse bodies closer than this (mean vertex distance, m) are one start: a front and a back
#: placement often converge to the same body, and its full fit would only be made twice.
SAME_BODY = 0.03


def _distinct(starts: list[BodyStart], bodies: list[np.ndarray]) -> list[BodyStart]:
    """``starts`` best first, each dropped whose coarse body (``bodies``, vertices) lies within
    :data:`SAME_BODY` of a better one's."""
    order = sorted(range(len(starts)), key=lambda i: (not starts[i].verdict.ok, starts[i].score))
    kept: list[int] = []
    for i in order:
        if all(np.linalg.norm(bodies[i] - bodies[j], axis=1).mean() > SAME_BODY for j in kept):
            kept.append(i)
        else:
            log.info("body start %s: the same body as a better one, dropped", starts[i].info)
    return [starts[i] for i in kept]
