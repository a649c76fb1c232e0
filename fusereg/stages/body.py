"""Body steps as stages: the model's template, the fit, re-posing, the verdict, the fit's own map, pictures."""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path
from typing import Literal

import numpy as np

from fusereg.body.fit import BodyFit, FitConfig
from fusereg.body.plausibility import PlausibilityConfig
from fusereg.body.start import StartConfig
from fusereg.correspondence.template import TemplateCorrespondence
from fusereg.errors import ConfigError, FuseregError
from fusereg.landmarks.format import Landmarks
from fusereg.shapes import ColoredShape, PointCloud, Surface, TriangleMesh
from fusereg.viz import Picture

log = logging.getLogger(__name__)

# -- body models ----------------------------------------------------------------------------------

BodyName = Literal["anny", "smplx"]


Gender = Literal["neutral", "male", "female"]


def _body(body: str, model_file: Path | None, gender: str):
    """The body model (built once per process); SMPL-X needs the user's model file."""
    from fusereg.body import create_body

    if body == "smplx":
        if model_file is None:
            raise ConfigError(
                "the smplx body needs its model file: pass --input body_model=DIR/SMPLX_NEUTRAL.npz (SMPL-X npz "
                "files come from https://smpl-x.is.tue.mpg.de after registration); body=anny needs nothing"
            )
        return create_body("smplx", model_path=str(model_file), gender=gender)
    return create_body(body)


def body_template(model_file: Path | None = None, *, body: BodyName = "anny", gender: Gender = "neutral") -> tuple[TriangleMesh, Landmarks]:
    """The body model's template (its mean body in the rest pose) and the template's landmarks."""
    model = _body(body, model_file, gender)
    template = model.template()
    return template, model.landmarks(template)


def fit_body(
    scan: Surface,
    correspondence: TemplateCorrespondence,
    model_file: Path | None = None,
    scan_landmarks: Landmarks | None = None,
    template_landmarks: Landmarks | None = None,
    start: dict | None = None,
    *,
    body: BodyName = "anny",
    gender: Gender = "neutral",
    fit: FitConfig = FitConfig(),
) -> BodyFit:
    """Fit the body model to the scan by MSE on its template correspondences (see fusereg.body.fit).

    The scan's outward normals give the refine rounds' point-to-plane distances and, for a scan
    seen from one side, the camera's direction (only the model's side facing it must be near
    scan points); its hole rims (:func:`fusereg.body.fit.scan_boundary`; on a mesh, the vertices of edges with one
    triangle) the body parts the scanner did not see. With ``fit.landmark_weight`` > 0, the
    scan's landmarks (indices into its points) pull the template's (model vertices) of the same
    names: the graph gives the extremities both embeddings are built on, whose definitions agree.
    ``start`` (:func:`body_start`'s): the landmark-free start's body, which the fit starts from.
    """
    from fusereg.body import fit as body_fit
    from fusereg.geometry.differential import outward_normals
    from fusereg.geometry.visibility import one_view_direction

    model = _body(body, model_file, gender)
    c = correspondence
    normals = outward_normals(scan)
    view = one_view_direction(normals)
    boundary = _rims(scan, normals) if fit.model_to_scan > 0 else None
    pairs = None
    if fit.landmark_weight > 0 and scan_landmarks is not None and template_landmarks is not None:
        names = [n for n in template_landmarks.names if n in scan_landmarks.names]
        pairs = (template_landmarks.reorder(names).indices, scan.points[scan_landmarks.reorder(names).indices])
    params = None
    if start is not None:
        from fusereg.body.start import BodyStart

        params = BodyStart.from_dict(start).params
    return body_fit.fit_body(model, scan.points, c.triangle, c.barycentric, c.confidence, fit, normals=normals, boundary=boundary, landmarks=pairs, view=view, start=params)


def body_starts(
    scan: Surface,
    template: TriangleMesh,
    template_landmarks: Landmarks,
    model_file: Path | None = None,
    joints: Path | None = None,
    cleanup: dict | None = None,
    *,
    body: BodyName = "anny",
    gender: Gender = "neutral",
    start: StartConfig = StartConfig(),
    checks: PlausibilityConfig = PlausibilityConfig(),
) -> dict:
    """Starts for the fit that need no landmarks (:mod:`fusereg.body.start`): the body stood up
    in the scan in the canonical poses and, with a capture's ``joints`` file (in the scan file's
    frame and units; ``cleanup``, the cleanup's report, gives the scale to metres), posed to
    them (:func:`fusereg.body.joints.pose_from_joints`; formats: :mod:`fusereg.landmarks.joints`); each coarse-fitted on a coarse cloud
    and judged, best first: ``{"starts": [BodyStart.to_dict(), ...], "seconds": ...}``."""
    import time

    from fusereg.body.plausibility import body_regions
    from fusereg.body.start import body_starts as find
    from fusereg.geometry.differential import outward_normals
    from fusereg.scan.noise import surface_noise

    t0 = time.perf_counter()
    model = _body(body, model_file, gender)
    regions = body_regions(template, template_landmarks, checks.part_radius)
    extra = ()
    if joints is not None:
        from fusereg.body.joints import pose_from_joints
        from fusereg.landmarks.joints import load_joints

        captured = load_joints(joints).scaled(float((cleanup or {}).get("scale", 1.0)))
        params, posed = pose_from_joints(model, captured)
        if posed.mirrored:
            log.warning("%s: the joints fit far better with left and right swapped (%.0f against %.0f mm): are the sides mislabelled?", joints, 1000 * posed.mirror_residual, 1000 * posed.mean_residual)
        info = {"joints": str(joints), "joints_residual_mm": round(1000 * posed.mean_residual, 1), "joints_mirrored": bool(posed.mirrored)}
        extra = (("joints", params, info),)
    normals = outward_normals(scan)
    found = find(model, scan.points, normals, regions, start, checks, extra=extra, thickness=surface_noise(scan, normals).thickness_p90)
    return {"starts": [s.to_dict() for s in found], "seconds": round(time.perf_counter() - t0, 2)}


def coarse_fit(
    scan: Surface,
    correspondence: TemplateCorrespondence,
    template: TriangleMesh,
    template_landmarks: Landmarks,
    model_file: Path | None = None,
    *,
    body: BodyName = "anny",
    gender: Gender = "neutral",
    start: StartConfig = StartConfig(),
    checks: PlausibilityConfig = PlausibilityConfig(),
) -> dict:
    """A map onto the template (FUSE's) fitted quickly on the coarse cloud of :func:`body_starts`
    and judged there, so that it ranks against the body starts: ``BodyStart.to_dict()`` (route "fuse")."""
    import time

    from fusereg.body.plausibility import body_regions
    from fusereg.body.start import COARSE_FIT, BodyStart, coarse_sample
    from fusereg.body.start import coarse_fit as fit_coarse
    from fusereg.geometry.differential import outward_normals
    from fusereg.scan.noise import surface_noise

    t0 = time.perf_counter()
    model = _body(body, model_file, gender)
    regions = body_regions(template, template_landmarks, checks.part_radius)
    take = coarse_sample(len(scan.points), start)
    c, normals = correspondence, outward_normals(scan)
    thickness = surface_noise(scan, normals).thickness_p90
    coarse = (scan.points[take], normals[take], c.triangle[take], c.barycentric[take], c.confidence[take])
    fit, verdict = fit_coarse(model, *coarse, regions, COARSE_FIT, checks, thickness=thickness, scan=(scan.points, normals))
    return BodyStart("fuse", fit.params, verdict, {"seconds": round(time.perf_counter() - t0, 2)}).to_dict()


def body_start(
    scan: Surface,
    starts: dict,
    template: TriangleMesh,
    template_landmarks: Landmarks,
    model_file: Path | None = None,
    *,
    body: BodyName = "anny",
    gender: Gender = "neutral",
    hypothesis: int = 0,
    scale: float = 0.05,
) -> tuple[TemplateCorrespondence, Landmarks, dict, dict]:
    """The ``hypothesis``-th of ``starts`` (:func:`body_starts`) as what a fit starts from, in the
    form FUSE's route gives it: every scan point's closest point on the start's body (its
    template triangle, barycentric; ``confidence`` ``exp(-(distance / scale)^2 / 2)``), the scan
    points nearest the start body's landmarks, a report (route, coarse verdict, pose), and the
    start itself (``BodyStart.to_dict()``) for the fit to start from."""
    import time

    from scipy.spatial import cKDTree

    from fusereg.body.fit import closest_surface
    from fusereg.body.start import BodyStart

    t0 = time.perf_counter()
    listed = starts.get("starts", [])
    if not 0 <= hypothesis < len(listed):
        raise FuseregError(f"body start {hypothesis}: there are {len(listed)} starts")
    chosen = BodyStart.from_dict(listed[hypothesis])
    model = _body(body, model_file, gender)
    vertices = model.forward(model.check_params(chosen.params)).vertices
    tri, bary, dist = closest_surface(vertices, model.faces, scan.points)
    correspondence = _on_template(template, tri, bary, dist, scale, f"start_{chosen.route}", t0)

    nearest = cKDTree(scan.points).query(vertices[template_landmarks.indices])[1]
    landmarks = Landmarks(template_landmarks.names, nearest)
    ok = [s for s in listed if s["verdict"]["status"] == "ok"]
    report = {
        "source": f"body start ({chosen.route})",
        "route": chosen.route,
        "chosen": hypothesis,
        "alternatives": max(len(ok) - 1, 0),
        "coarse": {"status": chosen.verdict.status, "score": round(chosen.score, 2), "reasons": list(chosen.verdict.reasons)},
        **chosen.info,
    }
    return correspondence, landmarks, report, listed[hypothesis]


def _rims(scan: Surface, normals: np.ndarray | None = None) -> np.ndarray:
    """(P,) bool: the scan points on a hole's rim (a mesh's boundary edges; a cloud's
    :func:`fusereg.body.fit.scan_boundary`)."""
    from fusereg.body.fit import scan_boundary
    from fusereg.geometry.differential import outward_normals
    from fusereg.geometry.topology import boundary_vertices

    if isinstance(scan, TriangleMesh):
        return boundary_vertices(scan.faces, len(scan.points))
    return scan_boundary(scan.points, outward_normals(scan) if normals is None else normals)


def repose_scan(
    scan: Surface,
    correspondence: TemplateCorrespondence,
    fit: BodyFit,
    model_file: Path | None = None,
    pose_file: Path | None = None,
    *,
    body: BodyName = "anny",
    gender: Gender = "neutral",
    pose: Literal["rest", "T", "A"] = "T",  # fusereg.body.NAMED_POSES
    method: Literal["lbs", "offsets"] = "lbs",
    attach: Literal["fitted_surface", "correspondence"] = "fitted_surface",
) -> ColoredShape:
    """The scan moved into a target pose (``pose_file`` wins over the named ``pose``); see fusereg.body.repose.

    ``attach``: each scan point follows the body at its nearest point on the fitted surface
    (default: within millimetres of the scan, so it picks the right body part far more often than
    the dense map, whose points can be centimetres off) or at its template correspondence.
    Coloured by the body point each scan point follows; a mesh scan stays a mesh.
    """
    from fusereg.body import repose
    from fusereg.viz import correspondence_colors

    model = _body(body, model_file, gender)
    target = model.load_pose(pose_file) if pose_file is not None else model.named_pose(pose)
    if attach == "fitted_surface":
        tri, bary = fit.surface_triangle, fit.surface_barycentric
    else:
        tri, bary = correspondence.triangle, correspondence.barycentric
    moved = repose.repose_scan(model, fit.params, scan.points, tri, bary, target, method)
    colors = correspondence_colors(np.vstack([moved.body.vertices, moved.points]))[len(moved.body.vertices) :]
    name = f"{scan.name}_{method}"
    shape = TriangleMesh(moved.points, scan.faces, name=name) if isinstance(scan, TriangleMesh) else PointCloud(moved.points, name=name)
    return ColoredShape(shape, colors)


def assess_registration(
    scan: Surface,
    fit: BodyFit,
    template: TriangleMesh,
    template_landmarks: Landmarks,
    model_file: Path | None = None,
    *,
    body: BodyName = "anny",
    gender: Gender = "neutral",
    checks: PlausibilityConfig = PlausibilityConfig(),
) -> dict:
    """Is the fit a plausible registration of the scan? The tests and limits of
    :mod:`fusereg.body.plausibility`, the distance limits grown with the capture's own surface
    spread (:func:`fusereg.scan.noise.capture_noise`, under ``noise``), the legs' twists judged
    (the model's, ``model_file`` for SMPL-X); ``status`` "ok" or "failed" with the reasons."""
    from fusereg.body.plausibility import assess_fit, body_regions
    from fusereg.geometry.differential import outward_normals
    from fusereg.scan.noise import surface_noise

    regions = body_regions(template, template_landmarks, checks.part_radius)
    # A cloud's cleanup already oriented its normals outward (one_side_share normalizes them).
    normals = outward_normals(scan) if isinstance(scan, TriangleMesh) else scan.normals
    noise = surface_noise(scan, normals)
    model = _body(body, model_file, gender)
    twists, bends = model.limb_twists(fit.params.pose), model.joint_bends(fit.params.pose)
    verdict = assess_fit(scan.points, fit.vertices, fit.faces, fit.surface_distance, regions, _rims(scan), checks, normals, noise.thickness_p90, twists, bends)
    # A cloud too sparse to measure (fewer than a dozen points within 2 cm) reads NaN: None in JSON.
    measured = {k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in dataclasses.asdict(noise).items()}
    return verdict.to_dict() | {"noise": measured}


def fit_correspondence(scan: Surface, fit: BodyFit, template: TriangleMesh, *, scale: float = 0.02) -> TemplateCorrespondence:
    """The correspondence the fit gives: each scan point's closest point on the fitted body, whose
    triangles are the template's, so the same triangle and barycentric weights place it on the
    template (the fit found them: ``fit.surface_triangle``, ``fit.surface_barycentric``).
    ``distance`` is that closest-point distance (metres) and ``confidence``
    ``exp(-(distance / scale)^2 / 2)``."""
    import time

    t0 = time.perf_counter()
    if len(fit.surface_triangle) != len(scan.points):
        raise FuseregError(f"fit_correspondence: a fit of {len(fit.surface_triangle)} scan points, but the scan {scan.name!r} has {len(scan.points)}")
    return _on_template(template, fit.surface_triangle, fit.surface_barycentric, fit.surface_distance, scale, "fit", t0)


def _on_template(template: TriangleMesh, tri, bary, dist, scale: float, method: str, t0: float) -> TemplateCorrespondence:
    """Closest points on a body of the template's topology as a map onto the template."""
    import time

    from fusereg.shapes import surface_points

    points = surface_points(template.vertices, template.faces, tri, bary)
    vertex = template.faces[tri][np.arange(len(tri)), np.argmax(bary, axis=1)]
    confidence = np.exp(-0.5 * (dist / scale) ** 2)
    return TemplateCorrespondence(tri, bary, points, vertex, dist, confidence, method, time.perf_counter() - t0)


def fitted_landmarks(scan: Surface, fit: BodyFit, template_landmarks: Landmarks) -> dict:
    """The template's landmarks read off the fitted body: their positions (metres, the cleaned
    scan's frame), the nearest scan point of each and its distance."""
    from scipy.spatial import cKDTree

    lm = template_landmarks
    positions = fit.vertices[lm.indices]
    gap, nearest = cKDTree(scan.points).query(positions)
    return {
        "names": list(lm.names),
        "positions": positions.tolist(),
        "scan_indices": nearest.tolist(),
        "scan_distance_mm": [round(1000 * float(g), 2) for g in gap],
    }


def render_body_fit(scan: Surface, fit: BodyFit, template: TriangleMesh, template_landmarks: Landmarks) -> Picture:
    """Picture: the fitted body (grey) with the scan points over it, front and back, upright in
    the fitted body's frame (:func:`fusereg.viz.fitted_view`)."""
    from fusereg import viz

    up, front = viz.fitted_view(fit.vertices, template, template_landmarks)
    title = f"{fit.params.model} fit: mean scan-to-surface {1000 * fit.surface_distance.mean():.1f} mm"
    return viz.picture_of(viz.render_overlay, fit.vertices, fit.faces, scan.points, title=title, up=up, front=front)


def render_fit_residuals(scan: Surface, fit: BodyFit, template: TriangleMesh, template_landmarks: Landmarks, *, unseen_gap: float = 0.03) -> Picture:
    """Heat map on the scan: each point's distance to the fitted surface, in mm, over the fitted
    body drawn translucent, blue where no scan point lies within ``unseen_gap`` m (the model's
    guess: the far side of a one-view scan, holes); upright in the fitted body's frame."""
    from scipy.spatial import cKDTree

    from fusereg import viz

    up, front = viz.fitted_view(fit.vertices, template, template_landmarks)
    values = 1000 * fit.surface_distance
    unseen = cKDTree(scan.points).query(fit.vertices)[0] > unseen_gap
    title = f"scan to fitted surface (mm): {scan.name}; blue: no scan point within {1000 * unseen_gap:.0f} mm ({unseen.mean():.0%} of the body)"
    return viz.picture_of(viz.render_error, scan.points, None, values, title=title, label="mm", up=up, front=front, guess=(fit.vertices, fit.faces, unseen))


def render_reposed(reposed: ColoredShape, template: TriangleMesh, template_landmarks: Landmarks | None = None) -> Picture:
    """Picture of a re-posed scan (in template colours), viewed like the template body."""
    from fusereg import viz

    up, front = viz.body_view(template.vertices, template_landmarks)
    return viz.picture_of(
        viz.render_overlay, None, None, reposed.shape.points, colors=reposed.colors, title=f"re-posed scan: {reposed.shape.name}", up=up, front=front
    )


def summarize_body_fit(
    fit: BodyFit,
    correspondence: TemplateCorrespondence,
    verdict: dict | None = None,
    landmarks_report: dict | None = None,
    model_file: Path | None = None,
    *,
    body: BodyName = "anny",
    gender: Gender = "neutral",
) -> dict:
    """Figures of a fit without ground truth (mm): residuals, scan-to-surface distances, time,
    parameters; with ``verdict`` (:func:`assess_registration`), its ``status`` and ``reasons``;
    with ``landmarks_report``, the landmark detection's confidence and margins."""
    model = _body(body, model_file, gender)
    mm = lambda a: round(float(1000 * a), 3)
    out = {}
    if verdict is not None:
        out.update(status=verdict["status"], reasons=verdict["reasons"], checks=verdict["figures"], check_score=verdict["score"])
        out["scan_unusable"] = bool(verdict.get("scan_unusable", False))
        figures = verdict["figures"]
        # One view: the far side is the model's guess, and says so (fusereg.body.plausibility).
        out["one_view"] = bool(figures.get("one_view", False))
        out["unseen_share"] = figures.get("unseen_share")
        if "noise" in verdict:
            out["noise"] = verdict["noise"]
    if landmarks_report is not None:
        keys = ("source", "confidence", "parts", "chosen", "alternatives", "up", "front")
        out["landmarks"] = {k: landmarks_report[k] for k in keys if k in landmarks_report}
    return out | {
        "model": fit.params.model,
        "points": len(fit.residual),
        "correspondence_residual_mm": {"mean": mm(fit.residual.mean()), "median": mm(np.median(fit.residual))},
        "scan_to_surface_mm": {
            "mean": mm(fit.surface_distance.mean()),
            "median": mm(np.median(fit.surface_distance)),
            "p95": mm(np.percentile(fit.surface_distance, 95)),
        },
        "share_downweighted": float(np.mean(fit.weight < 0.5 * correspondence.confidence)),
        "fit_seconds": round(fit.seconds, 2),
        "losses": fit.losses,
        "params": fit.params.to_dict(model),
    }


def fit_distances(fit: BodyFit) -> np.ndarray:
    """(P,) each scan point's distance to the fitted body's surface, metres (``fit.surface_distance``)."""
    return fit.surface_distance


#: name -> (function, output names, version). Bump a version when a stage's results change meaning.
STAGES = {
    "body_template": (body_template, ("template", "landmarks"), 1),
    # fit_body: 2: GFE-guided refine rounds; 3: point-to-plane rounds, joint spreads; 4: landmark term; 5: keeps the closest surface points
    "fit_body": (fit_body, ("fit",), 7),  # 6: one view: the model -> scan term on the visible side; 7: a start
    "body_starts": (body_starts, ("starts",), 3),  # 1: canonical poses and a capture's joints; 2: noise; 3: judged on the whole scan
    "body_start": (body_start, ("correspondence", "landmarks", "report", "start"), 2),  # 2: the start itself
    "coarse_fit": (coarse_fit, ("start",), 3),  # 2: noise; 3: judged on the whole scan
    "repose_scan": (repose_scan, ("reposed",), 2),
    "render_body_fit": (render_body_fit, ("picture",), 2),  # 2: upright in the fitted body's frame
    "render_fit_residuals": (render_fit_residuals, ("picture",), 3),  # 2: the unseen part of the fit; 3: upright
    "render_reposed": (render_reposed, ("picture",), 1),
    "summarize_body_fit": (summarize_body_fit, ("summary",), 5),  # 2: status, reasons, landmark margins; 3: scan_unusable; 4: one_view; 5: noise
    "assess_registration": (assess_registration, ("verdict",), 7),  # 2: limbs through each other; 3: one-sided scans; 4: one view; 5: noise; 6: leg twists; 7: joint bends
    "fit_correspondence": (fit_correspondence, ("correspondence",), 1),
    "fitted_landmarks": (fitted_landmarks, ("landmarks",), 1),
    "fit_distances": (fit_distances, ("distances",), 1),
}
