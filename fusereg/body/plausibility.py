"""Is a fitted body a plausible registration of its scan? Documented tests with limits.

A wrong landmark labelling (a raised hand taken for the head, left and right mirrored) does
not stop a fit: the body still settles somewhere, and the ICP rounds pull its surface onto the
scan's. What gives it away is where the scan and the fit still disagree, and a result that
disagrees must never be handed over as a registration. :func:`assess_fit` measures, in metres:

- ``mean_distance``: the mean distance from the scan points to the fitted surface;
- ``far_share``: the share of scan points farther than ``far`` from it (parts the fit does not
  explain: an arm placed where the scan has none);
- ``misplaced_share``: the share of scan points farther than ``misplaced_distance`` (10 cm, more
  than a limb is thick) from the fitted surface: a part of the body the fit put elsewhere. A limb
  the fit hung down while the scan saw it raised leaves a few hundred such points, too few for
  ``far_share`` (a merged three-view scan whose forearm the cameras lost, fitted 77 mm from the
  true body, had 1.6 % beyond 3 cm and 0.37 % beyond 10 cm). On the calibration's fits with a
  known truth (Anny bodies: random and hard poses, body scanner, meshes, one and three depth
  views; FAUST body-scanner scans and meshes) every fit within 13 mm of the true body had none,
  and the wrong ones that passed every other test (30-110 mm) 0.37-6.7 %;
- ``part_distance``: per extremity (head top, hands, feet), the mean distance of the scan points
  whose nearest fitted vertex lies within ``part_radius`` (geodesic, on the template) of that
  landmark. A body fitted facing backwards has its toes in the scan's heels and its face in the
  back of the scan's head, which the mean over the whole body dilutes;
- ``uncovered_share``: the share of fitted vertices with no scan point within ``far``, leaving
  out those whose nearest scan point lies on a hole's rim (parts the scanner did not see);
- ``one_side_share``: the share of the scan's outward normals within 90 degrees of their mean.
  A scan taken all around a body has its normals everywhere (0.47-0.61 on the body-scanner
  scans and meshes of the benchmarks); one seen from one side (a depth camera) has them all
  facing the camera (1.0). Above ``one_view_share`` the scan is judged as **one view**
  (:mod:`fusereg.geometry.visibility`): the far side of its fit touches no scan point, so the
  tests look at the side the camera saw, the fitted vertices visible along the normals' mean
  direction. ``uncovered_share`` counts those only, and ``free_space_share`` is the share of
  them with no scan point within ``free_space_gap``: body the camera would have seen where it
  saw nothing (an arm raised into empty space because a labelling took a hand for the head
  passed every other test at 5.8 mm from the scan, 108 mm from the true body). The gap is a
  hand's length: depth scans lose hands (thin, at grazing angles), and at 8 cm a right fit
  whose hands the scan lacked failed (10 %); on the attempts of ten Anny depth-camera
  registrations (seeds 0-4, one view and three), the right fits (7-11 mm from the true body)
  had at most 0.1 % beyond 15 cm, the wrong ones (31-858 mm) 3.6-67 %. What no test
  can see is reported: ``unseen_share``, the share of all fitted vertices with no scan point
  within ``far`` (the model's guess, about half the body for one view);
- ``penetration``: for the legs, and for the arms, the share of one limb's vertices more than
  ``penetration_depth`` inside the other (below its surface along its normal), hands and feet
  left out. A labelling with only the feet (or hands) swapped fits a body whose legs (arms)
  pass through each other, and its surface can still lie within millimetres of the scan's: on
  the FAUST scans and Anny bodies of the calibration such fits had 0.4-1.8 % of a leg 3 cm deep
  in the other, along the inner thighs, every right fit none. A hand or foot pressed on a limb
  is contact, not counted: a body model does not squash, so the right fit of a person standing
  on one leg with the foot against the other knee had its foot 3 cm deep in the knee (1.0 % of
  the leg, which failed it before this rule);
- ``bend_deg``: each knee's and elbow's bend and its angle out of the hinge's plane
  (:meth:`~fusereg.body.model.ParametricBody.joint_bends`). A fit can lay a limb on the scan's
  surface turned about its own bone (an arm's surface is nearly a cylinder): the joint below
  then bends sideways. On the calibration's right fits (Anny bodies in random and hard poses,
  FAUST meshes and body-scanner scans) elbows left their plane by at most 44 degrees, knees by
  8 when straight and by 23-31 when deeply bent (squatting, sitting), hence a knee limit that
  grows with the bend. Fits that passed every other test and were wrong: a hand on the head, 31
  mm from the true body, its elbow 55 degrees out; tr_reg_003's mesh, upper arms 31-40 mm off
  in the map, elbows 70; tr_reg_047's, right shin 71 mm off, knee 34 and elbow 79 degrees out.

Each has a limit in :class:`PlausibilityConfig`; a fit beyond any is ``"failed"`` with the
reasons, in words. :attr:`Verdict.score` ranks the fits of rival labellings (lower is better).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from fusereg.errors import ConfigError
from fusereg.geometry.visibility import ONE_VIEW_SHARE, facing_share, visible_vertices

__all__ = ["PlausibilityConfig", "Verdict", "BodyRegions", "assess_fit", "body_regions", "noise_limits", "penetration", "one_side_share"]


@dataclasses.dataclass(frozen=True)
class PlausibilityConfig:
    """Limits of :func:`assess_fit` (metres, shares in [0, 1]).

    Attributes:
        max_mean_distance: largest mean distance from scan points to the fitted surface.
        far: a scan point (fitted vertex) farther than this from the fit (the scan) is unexplained.
        max_far_share: largest share of unexplained scan points.
        misplaced_distance: a scan point farther than this from the fit is body the fit put elsewhere.
        max_misplaced_share: largest share of such scan points.
        max_part_distance: largest mean distance around any one extremity.
        max_uncovered_share: largest share of unexplained fitted vertices (seen parts only).
        part_radius: geodesic radius, on the template, of each extremity's region.
        min_part_points: an extremity region with fewer scan points is not judged (unseen).
        penetration_depth: how deep (m) a limb's vertex must lie inside the other limb to count.
        max_penetration: largest share of a limb's vertices that deep inside its pair.
        one_view_share: a scan with a larger share of its normals facing one way is judged as
            one view (module doc).
        free_space_gap: a visible fitted vertex (one view) with no scan point this close is
            where the camera saw nothing (m; holes of the scan are smaller, a lost hand about as long).
        max_free_space_share: largest share of such vertices among the visible ones.
        noise_reference: the capture's surface spread (90th percentile thickness,
            :func:`fusereg.scan.noise.capture_noise`) the limits above are for (m); beyond it
            the distance limits grow (:func:`noise_limits`).
        max_hip_twist, max_knee_twist: largest turn (degrees) of a thigh, of a shin, about its own
            bone (:meth:`~fusereg.body.model.ParametricBody.limb_twists`): a hip turns its thigh
            by 45 degrees either way, a knee its shin by less.
        max_knee_side, max_elbow_side: largest angle (degrees) of a shin, of a forearm, out of
            its joint's flexion plane (:meth:`~fusereg.body.model.ParametricBody.joint_bends`):
            a hinge barely leaves it, so more is an upper bone turned about itself.
        knee_side_per_bend: degrees ``max_knee_side`` grows by times the sine of the knee's bend:
            a bent knee's plane turns with the thigh's twist, which a fit reads loosely (right
            fits of squats and sitting bodies: 23-31 degrees at 83-137 degrees of bend); a
            straight knee's cannot (a straight knee fitted 25-44 degrees out was a wrong fit).
        min_bend, max_bend: the range (degrees) of a knee's and an elbow's bend (0 straight,
            negative bent backwards).
        mean_noise_gain, far_noise_gain, misplaced_noise_gain, part_noise_gain: metres each limit
            (``max_mean_distance``, ``far``, ``misplaced_distance``, ``max_part_distance``) grows
            by per metre of spread beyond ``noise_reference`` (0: that limit stays).
    """

    max_mean_distance: float = 0.015
    far: float = 0.03
    max_far_share: float = 0.08
    misplaced_distance: float = 0.10
    max_misplaced_share: float = 0.001
    max_part_distance: float = 0.025
    max_uncovered_share: float = 0.10
    part_radius: float = 0.15
    min_part_points: int = 20
    penetration_depth: float = 0.03
    max_penetration: float = 0.003
    one_view_share: float = ONE_VIEW_SHARE
    free_space_gap: float = 0.15
    max_free_space_share: float = 0.02
    max_hip_twist: float = 60.0
    max_knee_twist: float = 45.0
    max_knee_side: float = 20.0
    knee_side_per_bend: float = 20.0
    max_elbow_side: float = 50.0
    min_bend: float = -25.0
    max_bend: float = 160.0
    noise_reference: float = 0.010
    mean_noise_gain: float = 0.25
    far_noise_gain: float = 0.5
    misplaced_noise_gain: float = 1.0
    part_noise_gain: float = 0.3

    def __post_init__(self):
        for name in ("max_mean_distance", "far", "misplaced_distance", "max_part_distance", "part_radius", "penetration_depth", "free_space_gap"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"checks.{name} must be > 0 (metres), got {getattr(self, name)}")
        for name in ("max_far_share", "max_misplaced_share", "max_uncovered_share", "max_penetration", "one_view_share", "max_free_space_share"):
            if not 0 <= getattr(self, name) <= 1:
                raise ConfigError(f"checks.{name} must lie in [0, 1], got {getattr(self, name)}")
        if self.min_part_points < 1:
            raise ConfigError(f"checks.min_part_points must be >= 1, got {self.min_part_points}")
        for name in ("max_hip_twist", "max_knee_twist", "max_knee_side", "max_elbow_side"):
            if not 0 < getattr(self, name) <= 180:
                raise ConfigError(f"checks.{name} must lie in (0, 180] degrees, got {getattr(self, name)}")
        if not -180 <= self.min_bend < self.max_bend <= 180:
            raise ConfigError(f"checks.min_bend and checks.max_bend must satisfy -180 <= min_bend < max_bend <= 180 degrees, got {self.min_bend}, {self.max_bend}")
        if not self.knee_side_per_bend >= 0:
            raise ConfigError(f"checks.knee_side_per_bend must be >= 0 degrees, got {self.knee_side_per_bend}")
        for name in ("noise_reference", "mean_noise_gain", "far_noise_gain", "misplaced_noise_gain", "part_noise_gain"):
            if not getattr(self, name) >= 0:
                raise ConfigError(f"checks.{name} must be >= 0, got {getattr(self, name)}")


@dataclasses.dataclass(frozen=True)
class Verdict:
    """The outcome of :func:`assess_fit`.

    Attributes:
        status: "ok" or "failed".
        reasons: why it failed, one sentence each (empty when ok).
        figures: the measured values (see module doc), lengths in mm.
        scan_unusable: a test failed on the scan itself, so no other labelling or fit can
            pass: a registration need not try them (no test does so now; kept for the summary).
    """

    status: str
    reasons: tuple[str, ...]
    figures: dict
    scan_unusable: bool = False

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    @property
    def score(self) -> float:
        """Mean distance plus the worst extremity's, in mm (lower is better): ranks rival fits."""
        parts = [v for v in self.figures["part_distance_mm"].values() if v is not None]
        return float(self.figures["mean_distance_mm"] + (max(parts) if parts else 0.0))

    def to_dict(self) -> dict:
        return {"status": self.status, "reasons": list(self.reasons), "figures": self.figures, "score": round(self.score, 3), "scan_unusable": self.scan_unusable}


@dataclasses.dataclass(frozen=True, eq=False)
class BodyRegions:
    """Parts of a body model's surface the tests look at, as (V,) bool vertex masks.

    Attributes:
        extremities: landmark name -> the vertices within ``part_radius`` (geodesic) of it.
        limbs: "right_hand", "left_hand", "right_foot", "left_foot" -> that arm (leg): the
            vertices nearer its hand (foot) than 0.5 (0.45) x the hand's (foot's) distance to
            the head top, i.e. up to the shoulder (the hip).
    """

    extremities: dict
    limbs: dict


def noise_limits(config: PlausibilityConfig, thickness: float | None) -> PlausibilityConfig:
    """The limits for a capture whose surface spreads ``thickness`` m (the 90th percentile of
    :func:`fusereg.scan.noise.capture_noise`'s local thickness): each distance limit grows by its
    gain times the spread beyond ``noise_reference``. Cameras calibrated apart double the
    surface, a fusion rounds and inflates it: a right fit then lies centimetres from many scan
    points. The tests that tell a wrong labelling by its shape, not its distance (limbs through
    each other, body where a camera saw nothing, the shares), stay as they are."""
    if thickness is None or not np.isfinite(thickness):
        return config
    extra = max(0.0, float(thickness) - config.noise_reference)
    return dataclasses.replace(
        config,
        max_mean_distance=config.max_mean_distance + config.mean_noise_gain * extra,
        far=config.far + config.far_noise_gain * extra,
        misplaced_distance=config.misplaced_distance + config.misplaced_noise_gain * extra,
        max_part_distance=config.max_part_distance + config.part_noise_gain * extra,
    )


def body_regions(template, landmarks, part_radius: float = PlausibilityConfig.part_radius, solver=None) -> BodyRegions:
    """The :class:`BodyRegions` of a template (its HUMAN_LANDMARKS), from heat geodesics."""
    from fusereg.geodesics import HeatGeodesicSolver
    from fusereg.landmarks.format import HUMAN_LANDMARKS

    lm = landmarks.reorder(HUMAN_LANDMARKS)
    solver = solver or HeatGeodesicSolver(template)
    d = solver.distances(lm.indices)
    head = lm.indices[0]
    extremities = {name: d[:, k] < part_radius for k, name in enumerate(lm.names)}
    share = {"right_hand": 0.5, "left_hand": 0.5, "right_foot": 0.45, "left_foot": 0.45}
    limbs = {name: d[:, k] < share[name] * d[head, k] for k, name in enumerate(lm.names) if name in share}
    return BodyRegions(extremities, limbs)


def penetration(vertices: np.ndarray, faces: np.ndarray, a: np.ndarray, b: np.ndarray, depth: float, ends: np.ndarray | None = None) -> float:
    """Share of the vertices of region ``a`` lying more than ``depth`` inside region ``b`` of the
    same closed surface (below b's nearest vertex along its outward normal, within 3 depths).
    ``ends`` (V,) bool, the hands and feet: a vertex of them, or one whose nearest vertex of b is
    one of them, is not counted. A hand or foot pressed on a limb is contact (a foot against the
    other knee: a body model does not squash, so its foot sinks centimetres into the knee);
    limbs fitted through each other overlap along their shafts (the thighs, with the feet swapped)."""
    from scipy.spatial import cKDTree

    from fusereg.geometry.differential import outward_normals
    from fusereg.shapes import TriangleMesh

    if not a.any() or not b.any():
        return 0.0
    normals = outward_normals(TriangleMesh(vertices, faces))
    ia, ib = np.flatnonzero(a), np.flatnonzero(b)
    gap, j = cKDTree(vertices[ib]).query(vertices[ia])
    q = ib[j]
    below = -np.einsum("ij,ij->i", vertices[ia] - vertices[q], normals[q])
    deep = (below > depth) & (gap < 3 * depth)
    if ends is not None:
        deep &= ~ends[ia] & ~ends[q]
    return float(np.mean(deep))


def assess_fit(
    points: np.ndarray,
    vertices: np.ndarray,
    faces: np.ndarray,
    surface_distance: np.ndarray,
    regions: BodyRegions,
    boundary: np.ndarray | None = None,
    config: PlausibilityConfig = PlausibilityConfig(),
    normals: np.ndarray | None = None,
    thickness: float | None = None,
    twists: dict | None = None,
    bends: dict | None = None,
) -> Verdict:
    """Judge a fit (module doc).

    Args:
        points: (P, 3) the cleaned scan points (metres).
        vertices, faces: (V, 3), (F, 3) the fitted body.
        surface_distance: (P,) each scan point's distance to the fitted surface.
        regions: the body's :class:`BodyRegions` (:func:`body_regions` of its template).
        boundary: optional (P,) bool, the scan points on a hole's rim.
        config: the limits.
        normals: optional (P, 3) outward normals of the scan (``one_side_share``: without them
            the scan is judged as seen all round).
        thickness: optional, the capture's surface spread (m, :func:`noise_limits`): the
            distance limits grow with it; ``figures["limits_mm"]`` says what they were.
        twists: optional, the fitted pose's limb twists in degrees
            (:meth:`~fusereg.body.model.ParametricBody.limb_twists`).
        bends: optional, its knees' and elbows' (bend, side) in degrees
            (:meth:`~fusereg.body.model.ParametricBody.joint_bends`).
    """
    from scipy.spatial import cKDTree

    points = np.asarray(points, dtype=np.float64)
    dist = np.asarray(surface_distance, dtype=np.float64)
    mm = lambda v: round(1000.0 * float(v), 2)
    config = noise_limits(config, thickness)
    _, nearest_vertex = cKDTree(vertices).query(points)
    gap, nearest_point = cKDTree(points).query(vertices)
    seen = np.ones(len(vertices), bool) if boundary is None else ~np.asarray(boundary, bool)[nearest_point]
    facing, view = facing_share(normals) if normals is not None else (None, None)
    one_view = facing is not None and view is not None and facing > config.one_view_share
    visible = visible_vertices(vertices, faces, view) if one_view else np.ones(len(vertices), bool)
    parts = {}
    for name, mask in regions.extremities.items():
        sel = mask[nearest_vertex]
        parts[name] = mm(dist[sel].mean()) if sel.sum() >= config.min_part_points else None
    misplaced = dist > config.misplaced_distance
    figures = {
        "mean_distance_mm": mm(dist.mean()),
        "far_share": round(float(np.mean(dist > config.far)), 4),
        "misplaced_share": round(float(misplaced.mean()), 4),
        "part_distance_mm": parts,
        "uncovered_share": round(float(np.mean((gap > config.far) & seen & visible) / max(visible.mean(), 1e-9)), 4),
        "one_side_share": None if facing is None else round(facing, 4),
        "one_view": bool(one_view),
        "unseen_share": round(float(np.mean(gap > config.far)), 4),
        "penetration": {},
        "thickness_mm": None if thickness is None or not np.isfinite(thickness) else mm(thickness),
        "limits_mm": {
            "mean_distance": mm(config.max_mean_distance),
            "far": mm(config.far),
            "misplaced": mm(config.misplaced_distance),
            "part_distance": mm(config.max_part_distance),
        },
    }
    if one_view:
        figures["view"] = [round(float(c), 4) for c in view]
        figures["visible_share"] = round(float(visible.mean()), 4)
        figures["free_space_share"] = round(float(np.mean(gap[visible] > config.free_space_gap)) if visible.any() else 0.0, 4)
    limbs = regions.limbs
    ends = np.zeros(len(vertices), bool)
    for name in ("right_hand", "left_hand", "right_foot", "left_foot"):
        ends |= regions.extremities.get(name, False)
    for pair, (r, l) in (("legs", ("right_foot", "left_foot")), ("arms", ("right_hand", "left_hand"))):
        if r in limbs and l in limbs:
            deep = max(
                penetration(vertices, faces, limbs[r], limbs[l], config.penetration_depth, ends),
                penetration(vertices, faces, limbs[l], limbs[r], config.penetration_depth, ends),
            )
            figures["penetration"][pair] = round(deep, 4)
    reasons = []
    if figures["mean_distance_mm"] > 1000 * config.max_mean_distance:
        reasons.append(
            f"the scan lies {figures['mean_distance_mm']:.1f} mm from the fitted surface on average (limit {1000 * config.max_mean_distance:.0f} mm)"
        )
    if figures["far_share"] > config.max_far_share:
        reasons.append(
            f"{figures['far_share']:.0%} of the scan points are more than {1000 * config.far:.0f} mm from the fitted surface (limit {config.max_far_share:.0%})"
        )
    if misplaced.mean() > config.max_misplaced_share:
        reasons.append(
            f"{figures['misplaced_share']:.1%} of the scan points ({int(misplaced.sum())}) are more than "
            f"{1000 * config.misplaced_distance:.0f} mm from the fitted surface (limit {config.max_misplaced_share:.1%}): "
            "a part of the body the fit put elsewhere (a limb the scan saw raised or bent), or clutter the cleanup kept"
        )
    bad = {k: v for k, v in parts.items() if v is not None and v > 1000 * config.max_part_distance}
    if bad:
        listed = ", ".join(f"{k} {v:.0f} mm" for k, v in bad.items())
        reasons.append(
            f"the fit misses the scan around {listed} (limit {1000 * config.max_part_distance:.0f} mm; a wrong labelling or a body facing the wrong way)"
        )
    if figures["uncovered_share"] > config.max_uncovered_share:
        side = "of the fitted body's side facing the camera " if one_view else "of the fitted body "
        reasons.append(
            f"{figures['uncovered_share']:.0%} {side}is more than {1000 * config.far:.0f} mm from any scan point (limit {config.max_uncovered_share:.0%})"
        )
    if one_view and figures["free_space_share"] > config.max_free_space_share:
        reasons.append(
            f"{figures['free_space_share']:.0%} of the fitted body's side facing the camera lies where the camera saw nothing (no scan point within "
            f"{1000 * config.free_space_gap:.0f} mm; limit {config.max_free_space_share:.0%}): a limb placed in empty space, a wrong labelling"
        )
    if twists is not None:
        figures["twist_deg"] = {k: round(float(v), 1) for k, v in twists.items()}
        limit = {"hip": config.max_hip_twist, "knee": config.max_knee_twist}
        turned = {k: v for k, v in twists.items() if k.split(".")[0] in limit and abs(v) > limit[k.split(".")[0]]}
        if turned:
            listed = ", ".join(f"{'thigh' if k.startswith('hip') else 'shin'} {'left' if k.endswith('L') else 'right'} {abs(v):.0f} degrees" for k, v in turned.items())
            reasons.append(
                f"a leg is turned about its own bone beyond what the joint allows ({listed}; limits {config.max_hip_twist:.0f} degrees at the hip, "
                f"{config.max_knee_twist:.0f} at the knee): a body facing the wrong way, its legs twisted round to fit"
            )
    if bends is not None:
        figures["bend_deg"] = {k: [round(float(b), 1), round(float(a), 1)] for k, (b, a) in bends.items()}
        reasons += _bend_reasons(bends, config)
    crossed = {k: v for k, v in figures["penetration"].items() if v > config.max_penetration}
    if crossed:
        listed = ", ".join(f"{k} {v:.1%}" for k, v in crossed.items())
        reasons.append(
            f"the fitted body's limbs pass through each other ({listed} of a limb more than {1000 * config.penetration_depth:.0f} mm inside the other; "
            f"limit {config.max_penetration:.1%}: a labelling with one pair's sides swapped)"
        )
    return Verdict("failed" if reasons else "ok", tuple(reasons), figures)


def _bend_reasons(bends: dict, config: PlausibilityConfig) -> list[str]:
    """The knees and elbows a body cannot bend so (``bends``: :meth:`joint_bends`), in words."""
    word = lambda k: f"{'left' if k.endswith('L') else 'right'} {k.split('.')[0]}"

    def limit(joint: str, bend: float) -> float:
        if joint.startswith("elbow"):
            return config.max_elbow_side
        return config.max_knee_side + config.knee_side_per_bend * abs(np.sin(np.radians(bend)))

    out = []
    side = {k: (a, limit(k, b)) for k, (b, a) in bends.items() if abs(a) > limit(k, b)}
    if side:
        listed = ", ".join(f"{word(k)} {abs(a):.0f} degrees, limit {lim:.0f}" for k, (a, lim) in side.items())
        out.append(
            f"a knee or elbow bends sideways, out of its hinge's plane ({listed}; {config.max_knee_side:.0f} degrees at a straight knee, "
            f"{config.max_elbow_side:.0f} at the elbow): the limb above it is turned about its own bone, or the limb below is fitted elsewhere"
        )
    bad = {k: b for k, (b, a) in bends.items() if k not in side and not config.min_bend <= b <= config.max_bend}
    if bad:
        listed = ", ".join(f"{word(k)} {b:.0f} degrees" for k, b in bad.items())
        out.append(f"a knee or elbow is bent beyond what it can ({listed}; range {config.min_bend:.0f} to {config.max_bend:.0f} degrees, negative: backwards)")
    return out


def one_side_share(normals: np.ndarray) -> float:
    """The share of ``normals`` (N, 3) within 90 degrees of their mean direction (module doc)."""
    return facing_share(normals)[0]
