"""fusereg's steps as pipeline stages: plain functions with typed inputs and keyword-only parameters.

Each function works on its own (``train_flow(shape, gfe, train=TrainConfig(steps=500))``); the
pipeline graph binds them by the names in :data:`STAGES` (conventions: see
:mod:`fusereg.pipeline.registry`). Heavy libraries load inside the functions that need them, so
listing and validating a graph stays fast.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Literal

import numpy as np

from fusereg.cleanup import CleanupConfig
from fusereg.correspondence import MATCHERS, TRANSPORTS, Correspondence, Embedded, matcher
from fusereg.embedding import EmbeddingSpec, GeodesicEmbedding, compute_gfe
from fusereg.errors import ConfigError, FuseregError
from fusereg.fitting import BodyFit, FitConfig
from fusereg.flow.config import ArchConfig, ODEConfig, TrainConfig
from fusereg.flow.shape_flow import ShapeFlow
from fusereg.landmark_detection import DetectorConfig
from fusereg.landmarks import Landmarks
from fusereg.plausibility import PlausibilityConfig
from fusereg.shapes import ColoredShape, PointCloud, TriangleMesh
from fusereg.template import TemplateCorrespondence
from fusereg.viz import Picture

__all__ = [
    "STAGES",
    "load_shape",
    "load_landmarks",
    "geodesic_embedding",
    "train_flow",
    "match",
    "evaluate",
    "render_correspondence",
    "render_error_map",
    "TRUTH_MODES",
]

log = logging.getLogger(__name__)

Shape = TriangleMesh | PointCloud

#: How ``evaluate`` and ``render_error_map`` find the true map: "auto" uses the truth file when
#: given, else the shared vertex index when both shapes are meshes with identical faces (one
#: connectivity, as in registrations); "index" insists on the shared index; "none" skips it.
TRUTH_MODES = ("auto", "index", "none")
Truth = Literal["auto", "index", "none"]
# Parameter types spelled from the registries, so that the graph validates names against them.
Method = Literal[tuple(MATCHERS)]  # fuse, fuse_anchor, knn, ot
TemplateMethod = Literal[tuple(TRANSPORTS)]  # fuse, knn


def load_shape(path: Path, *, kind: Literal["auto", "mesh", "cloud"] = "auto") -> Shape:
    """Read a mesh or point cloud file (see :func:`fusereg.shapes.load_shape`)."""
    from fusereg import shapes

    return shapes.load_shape(path, kind)


def load_landmarks(path: Path, shape: Shape) -> Landmarks:
    """Read a landmarks JSON for ``shape`` (a per-shape table is looked up by the shape's name)."""
    from fusereg import landmarks

    return landmarks.load_landmarks(path, shape.points, shape_name=shape.name)


def geodesic_embedding(shape: Shape, landmarks: Landmarks, *, embedding: EmbeddingSpec = EmbeddingSpec()) -> GeodesicEmbedding:
    """Heat-method geodesics from the landmarks and the GFE at every point."""
    return compute_gfe(shape, landmarks, embedding)


def train_flow(
    shape: Shape,
    gfe: GeodesicEmbedding,
    init: ShapeFlow | None = None,
    *,
    arch: ArchConfig = ArchConfig(),
    train: TrainConfig = TrainConfig(),
    cache: bool = True,
) -> ShapeFlow:
    """Train the shape's flow from the Gaussian anchor to its GFE distribution (seeded).

    ``init``: fine-tune this flow (e.g. the template's, for a scan) instead of starting afresh.
    With ``cache``, flows are also kept in the user's flow cache (``$FUSEREG_CACHE_DIR/flows``),
    keyed by the shape, its embedding, the settings and ``init`` (:func:`fusereg.engine.flow_key`,
    the key ``fusereg match`` and ``bench match`` use too), so a template's flow is trained once
    for every run and output folder.
    """
    from fusereg.engine import FlowCache, load_or_train_flow

    return load_or_train_flow(shape, gfe, arch, train, FlowCache() if cache else None, init=init)[0]


def match(
    source_gfe: GeodesicEmbedding,
    target_gfe: GeodesicEmbedding,
    source_flow: ShapeFlow | None = None,
    target_flow: ShapeFlow | None = None,
    *,
    method: Method = "fuse",
    ode: ODEConfig = ODEConfig(),
) -> Correspondence:
    """Map every source point to a target point by a matcher of :data:`fusereg.correspondence.MATCHERS`."""
    source = Embedded(source_gfe.values, source_flow, "source")
    target = Embedded(target_gfe.values, target_flow, "target")
    return matcher(method, "match.method")(source, target, ode)


def _truth(source: Shape, target: Shape, truth_file: Path | None, mode: str) -> np.ndarray | None:
    if mode not in TRUTH_MODES:
        raise ConfigError(f"truth = {mode!r}; allowed: {', '.join(TRUTH_MODES)}")
    if mode == "none":
        return None
    if truth_file is not None and mode == "auto":
        from fusereg.dataset import load_ground_truth

        return load_ground_truth(truth_file, len(source.points), len(target.points))
    same = len(source.points) == len(target.points)
    if mode == "index":
        if not same:
            raise FuseregError(f"truth = 'index': {source.name} has {len(source.points)} points, {target.name} {len(target.points)}")
        return np.arange(len(source.points))
    faces_s, faces_t = getattr(source, "faces", None), getattr(target, "faces", None)
    if same and faces_s is not None and faces_t is not None and np.array_equal(faces_s, faces_t):
        return np.arange(len(source.points))
    return None


def evaluate(
    correspondence: Correspondence,
    source: Shape,
    target: Shape,
    truth_file: Path | None = None,
    *,
    truth: Truth = "auto",
    within: float = 0.05,
) -> dict:
    """Metrics of a map: coverage, smoothness and, with a known truth, its errors (see fusereg.metrics).

    ``within`` is the error threshold, as a share of the target's largest extent, for
    ``share_within``. Keys ``euclidean_*`` appear only when the true map is known.
    """
    from fusereg.metrics import coverage, dirichlet_energy, euclidean_errors

    pred = correspondence.target_index
    if len(pred) != len(source.points) or (len(pred) and not 0 <= pred.min() <= pred.max() < len(target.points)):
        raise FuseregError(
            f"the map ({len(pred)} points, indices up to {pred.max(initial=-1)}) does not fit "
            f"{source.name} ({len(source.points)} points) -> {target.name} ({len(target.points)} points)"
        )
    out = {
        "method": correspondence.method,
        "n_source": len(source.points),
        "n_target": len(target.points),
        "coverage": coverage(pred, len(target.points)),
        "dirichlet": dirichlet_energy(pred, source, target.points),
        "mean_match_distance": float(np.mean(correspondence.distance)),
    }
    gt = _truth(source, target, truth_file, truth)
    if gt is not None:
        known = gt >= 0
        err = euclidean_errors(pred[known], gt[known], target.points)
        out.update(
            euclidean_mean=float(err.mean()),
            euclidean_median=float(np.median(err)),
            share_within=float(np.mean(err <= within)),
            within=within,
            truth_points=int(known.sum()),
        )
    return out


def render_correspondence(
    source: Shape,
    target: Shape,
    correspondence: Correspondence,
    source_landmarks: Landmarks | None = None,
    target_landmarks: Landmarks | None = None,
    *,
    title: str = "",
) -> Picture:
    """Picture of the map: target colours pulled back to the source, landmarks as spheres."""
    from fusereg import viz

    up, front = viz.body_view(target.points, target_landmarks)
    return viz.picture_of(
        viz.render_correspondence,
        source.points,
        getattr(source, "faces", None),
        target.points,
        getattr(target, "faces", None),
        correspondence.target_index,
        landmarks_src=source_landmarks,
        landmarks_tgt=target_landmarks,
        title=title or f"{correspondence.method}: {source.name} -> {target.name}",
        up=up,
        front=front,
    )


def render_error_map(
    correspondence: Correspondence,
    source: Shape,
    target: Shape,
    truth_file: Path | None = None,
    landmarks: Landmarks | None = None,
    *,
    truth: Truth = "auto",
) -> Picture:
    """Heat map on the source: each point's error when the truth is known, else its match distance.

    ``landmarks`` (the source's) orient the view of a human body (see :func:`fusereg.viz.body_view`).
    """
    from fusereg import viz
    from fusereg.metrics import euclidean_errors

    gt = _truth(source, target, truth_file, truth)
    if gt is None:
        values, label = correspondence.distance, "match distance"
    else:
        values = np.full(len(gt), np.nan)
        known = gt >= 0
        values[known] = euclidean_errors(correspondence.target_index[known], gt[known], target.points)
        label = "error / target extent"
    up, front = viz.body_view(source.points, landmarks)
    faces = getattr(source, "faces", None)
    return viz.picture_of(viz.render_error, source.points, faces, values, title=f"{label}: {source.name}", label=label, up=up, front=front)


def load_scan(path: Path) -> tuple[Shape, dict]:
    """Read a raw scan: a point cloud, or a mesh (which :func:`clean_scan` keeps a mesh when it is
    clean enough, and otherwise cleans as the cloud of its vertices). Points with NaN or Inf
    coordinates (pixels a scanner missed) are dropped; ``report`` says how many."""
    from fusereg.shapes import load_raw_scan

    scan, dropped = load_raw_scan(path)
    return scan, {"dropped_non_finite": dropped}


def clean_scan(scan: Shape, loaded: dict | None = None, *, cleanup: CleanupConfig = CleanupConfig()) -> tuple[Shape, dict]:
    """Scan cleanup (units, floor, clutter, outliers, downsampling, normals; see fusereg.cleanup).

    A mesh stays a mesh when it passes :func:`fusereg.cleanup.clean_mesh`'s tests; the report's
    ``representation`` says which it became, and ``note`` why a mesh became a cloud. ``loaded``
    (:func:`load_scan`'s report) adds the points dropped on reading.
    """
    from fusereg.cleanup import clean_mesh, clean_point_cloud

    cleaned, report = clean_mesh(scan, cleanup) if isinstance(scan, TriangleMesh) else clean_point_cloud(scan, cleanup)
    log.info("%s", report.summary())
    out = report.to_dict()
    dropped = int((loaded or {}).get("dropped_non_finite", 0))
    if dropped:  # a first step, so that input_points minus what each step removed stays final_points
        out["steps"] = [{"name": "non_finite", "removed": dropped, "remaining": out["input_points"], "seconds": 0.0}, *out["steps"]]
        out["input_points"] += dropped
    return cleaned, out | {"dropped_non_finite": dropped}


def detect_landmarks(
    scan: Shape,
    template: TriangleMesh,
    template_landmarks: Landmarks,
    landmarks_file: Path | None = None,
    *,
    detector: DetectorConfig = DetectorConfig(),
    embedding: EmbeddingSpec = EmbeddingSpec(),
    hypothesis: int = 0,
) -> tuple[Landmarks, Landmarks, Landmarks, dict]:
    """The scan's landmarks, and the landmarks both shapes are embedded with.

    Outputs: ``landmarks`` (the scan's, in the template's definitions: from ``landmarks_file``
    when given, else detected, see fusereg.landmark_detection), ``scan_embedding`` and
    ``template_embedding`` (what the two GFEs are built on: detected, the labelled extremities of
    both shapes, whose definitions agree by construction; from a file, the file's and the
    template's landmarks) and ``report`` (the detection's confidence, margins and scored
    hypotheses). ``hypothesis``: follow the k-th cheapest labelling (0: the best; a
    registration tries the others when the best is in doubt).
    """
    from fusereg import landmark_detection as ld
    from fusereg import landmarks

    if landmarks_file is not None:
        lm = landmarks.load_landmarks(landmarks_file, scan.points, shape_name=scan.name)
        return lm, lm, template_landmarks, {"source": str(landmarks_file), "confidence": 1.0, "alternatives": 0}
    template_info = ld.template_landmarks(template, template_landmarks, embedding.solver(template), detector)
    found = ld.detect_landmarks(scan, embedding.solver(scan), template_info, detector, hypothesis=hypothesis)
    return found.landmarks, found.extremities, template_info.extremities, {"source": "detected", **found.to_dict()}


def template_correspondence(
    scan_gfe: GeodesicEmbedding,
    template_gfe: GeodesicEmbedding,
    template: TriangleMesh,
    scan_flow: ShapeFlow | None = None,
    template_flow: ShapeFlow | None = None,
    *,
    method: TemplateMethod = "fuse",
    ode: ODEConfig = ODEConfig(),
) -> TemplateCorrespondence:
    """Every scan point's template surface point (triangle, barycentric), nearest vertex and confidence."""
    from fusereg.template import match_to_template

    return match_to_template(scan_gfe.values, template_gfe.values, template, scan_flow, template_flow, method, ode)


def color_by_template(scan: Shape, template: TriangleMesh, correspondence: TemplateCorrespondence) -> ColoredShape:
    """The scan painted with the colours of its template points (open it beside the template)."""
    from fusereg.viz import correspondence_colors

    lo_hi = correspondence_colors(np.vstack([template.vertices, correspondence.points]))
    return ColoredShape(scan, lo_hi[len(template.vertices) :])


def render_template_correspondence(
    scan: Shape,
    template: TriangleMesh,
    correspondence: TemplateCorrespondence,
    scan_landmarks: Landmarks | None = None,
    template_landmarks: Landmarks | None = None,
) -> Picture:
    """Picture: the template in its colours, the scan in the colours of its template points."""
    from fusereg import viz

    up, front = viz.body_view(template.vertices, template_landmarks)
    return viz.picture_of(
        viz.render_correspondence,
        scan.points,
        getattr(scan, "faces", None),
        template.vertices,
        template.faces,
        correspondence.vertex,
        landmarks_src=scan_landmarks,
        landmarks_tgt=template_landmarks,
        title=f"{correspondence.method}: {scan.name} -> template {template.name}",
        up=up,
        front=front,
    )


def summarize_template_correspondence(correspondence: TemplateCorrespondence, template: TriangleMesh, *, low: float = 0.5) -> dict:
    """Figures of a scan -> template map without ground truth: confidence and template coverage."""
    conf = correspondence.confidence
    return {
        "method": correspondence.method,
        "points": len(conf),
        "mean_confidence": float(conf.mean()),
        "share_low_confidence": float(np.mean(conf < low)),
        "low": low,
        "template_vertices_hit": float(len(np.unique(correspondence.vertex)) / len(template.vertices)),
        "map_seconds": correspondence.seconds,
    }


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
    scan: Shape,
    correspondence: TemplateCorrespondence,
    model_file: Path | None = None,
    scan_landmarks: Landmarks | None = None,
    template_landmarks: Landmarks | None = None,
    *,
    body: BodyName = "anny",
    gender: Gender = "neutral",
    fit: FitConfig = FitConfig(),
) -> BodyFit:
    """Fit the body model to the scan by MSE on its template correspondences (see fusereg.fitting).

    The scan's outward normals give the refine rounds' point-to-plane distances, and its hole
    rims (:func:`fusereg.fitting.scan_boundary`; on a mesh, the vertices of edges with one
    triangle) the body parts the scanner did not see. With ``fit.landmark_weight`` > 0, the
    scan's landmarks (indices into its points) pull the template's (model vertices) of the same
    names: the graph gives the extremities both embeddings are built on, whose definitions agree.
    """
    from fusereg import fitting
    from fusereg.differential import outward_normals

    model = _body(body, model_file, gender)
    c = correspondence
    normals = outward_normals(scan)
    boundary = _rims(scan, normals) if fit.model_to_scan > 0 else None
    pairs = None
    if fit.landmark_weight > 0 and scan_landmarks is not None and template_landmarks is not None:
        names = [n for n in template_landmarks.names if n in scan_landmarks.names]
        pairs = (template_landmarks.reorder(names).indices, scan.points[scan_landmarks.reorder(names).indices])
    return fitting.fit_body(model, scan.points, c.triangle, c.barycentric, c.confidence, fit, normals=normals, boundary=boundary, landmarks=pairs)


def _rims(scan: Shape, normals: np.ndarray | None = None) -> np.ndarray:
    """(P,) bool: the scan points on a hole's rim (a mesh's boundary edges; a cloud's
    :func:`fusereg.fitting.scan_boundary`)."""
    from fusereg.differential import outward_normals
    from fusereg.fitting import scan_boundary
    from fusereg.topology import boundary_vertices

    if isinstance(scan, TriangleMesh):
        return boundary_vertices(scan.faces, len(scan.points))
    return scan_boundary(scan.points, outward_normals(scan) if normals is None else normals)


def repose_scan(
    scan: Shape,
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
    """The scan moved into a target pose (``pose_file`` wins over the named ``pose``); see fusereg.reposing.

    ``attach``: each scan point follows the body at its nearest point on the fitted surface
    (default: within millimetres of the scan, so it picks the right body part far more often than
    the dense map, whose points can be centimetres off) or at its template correspondence.
    Coloured by the body point each scan point follows; a mesh scan stays a mesh.
    """
    from fusereg import reposing
    from fusereg.viz import correspondence_colors

    model = _body(body, model_file, gender)
    target = model.load_pose(pose_file) if pose_file is not None else model.named_pose(pose)
    if attach == "fitted_surface":
        tri, bary = fit.surface_triangle, fit.surface_barycentric
    else:
        tri, bary = correspondence.triangle, correspondence.barycentric
    moved = reposing.repose_scan(model, fit.params, scan.points, tri, bary, target, method)
    colors = correspondence_colors(np.vstack([moved.body.vertices, moved.points]))[len(moved.body.vertices) :]
    name = f"{scan.name}_{method}"
    shape = TriangleMesh(moved.points, scan.faces, name=name) if isinstance(scan, TriangleMesh) else PointCloud(moved.points, name=name)
    return ColoredShape(shape, colors)


def assess_registration(scan: Shape, fit: BodyFit, template: TriangleMesh, template_landmarks: Landmarks, *, checks: PlausibilityConfig = PlausibilityConfig()) -> dict:
    """Is the fit a plausible registration of the scan? The tests and limits of
    :mod:`fusereg.plausibility`; ``status`` "ok" or "failed" with the reasons."""
    from fusereg.differential import outward_normals
    from fusereg.plausibility import assess_fit, body_regions

    regions = body_regions(template, template_landmarks, checks.part_radius)
    # A cloud's cleanup already oriented its normals outward (one_side_share normalizes them).
    normals = outward_normals(scan) if isinstance(scan, TriangleMesh) else scan.normals
    return assess_fit(scan.points, fit.vertices, fit.faces, fit.surface_distance, regions, _rims(scan), checks, normals).to_dict()


def fit_correspondence(scan: Shape, fit: BodyFit, template: TriangleMesh, *, scale: float = 0.02) -> TemplateCorrespondence:
    """The correspondence the fit gives: each scan point's closest point on the fitted body, whose
    triangles are the template's, so the same triangle and barycentric weights place it on the
    template (the fit found them: ``fit.surface_triangle``, ``fit.surface_barycentric``).
    ``distance`` is that closest-point distance (metres) and ``confidence``
    ``exp(-(distance / scale)^2 / 2)``."""
    import time

    from fusereg.shapes import surface_points

    t0 = time.perf_counter()
    if len(fit.surface_triangle) != len(scan.points):
        raise FuseregError(f"fit_correspondence: a fit of {len(fit.surface_triangle)} scan points, but the scan {scan.name!r} has {len(scan.points)}")
    tri, bary, dist = fit.surface_triangle, fit.surface_barycentric, fit.surface_distance
    points = surface_points(template.vertices, template.faces, tri, bary)
    corners = template.faces[tri]
    vertex = corners[np.arange(len(tri)), np.argmax(bary, axis=1)]
    confidence = np.exp(-0.5 * (dist / scale) ** 2)
    return TemplateCorrespondence(tri, bary, points, vertex, dist, confidence, "fit", time.perf_counter() - t0)


def fitted_landmarks(scan: Shape, fit: BodyFit, template_landmarks: Landmarks) -> dict:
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


def render_body_fit(scan: Shape, fit: BodyFit, scan_landmarks: Landmarks | None = None) -> Picture:
    """Picture: the fitted body (grey) with the scan points over it, front and back."""
    from fusereg import viz

    up, front = viz.body_view(scan.points, scan_landmarks)
    title = f"{fit.params.model} fit: mean scan-to-surface {1000 * fit.surface_distance.mean():.1f} mm"
    return viz.picture_of(viz.render_overlay, fit.vertices, fit.faces, scan.points, title=title, up=up, front=front)


def render_fit_residuals(scan: Shape, fit: BodyFit, scan_landmarks: Landmarks | None = None) -> Picture:
    """Heat map on the scan: each point's distance to the fitted surface, in mm."""
    from fusereg import viz

    up, front = viz.body_view(scan.points, scan_landmarks)
    values = 1000 * fit.surface_distance
    return viz.picture_of(viz.render_error, scan.points, None, values, title=f"scan to fitted surface (mm): {scan.name}", label="mm", up=up, front=front)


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
    "load_shape": (load_shape, ("shape",), 1),
    "load_landmarks": (load_landmarks, ("landmarks",), 1),
    "geodesic_embedding": (geodesic_embedding, ("gfe",), 1),
    "train_flow": (train_flow, ("flow",), 2),
    "match": (match, ("correspondence",), 1),
    "evaluate": (evaluate, ("metrics",), 1),
    "render_correspondence": (render_correspondence, ("picture",), 2),  # 2: body-oriented view
    "render_error_map": (render_error_map, ("picture",), 1),
    "load_scan": (load_scan, ("scan", "report"), 3),  # 2: meshes stay meshes; 3: NaN points dropped
    "clean_scan": (clean_scan, ("scan", "report"), 3),  # 3: points dropped on reading
    "detect_landmarks": (detect_landmarks, ("landmarks", "scan_embedding", "template_embedding", "report"), 3),  # 3: labelling over hypotheses
    "template_correspondence": (template_correspondence, ("correspondence",), 1),
    "color_by_template": (color_by_template, ("colored",), 1),
    "render_template_correspondence": (render_template_correspondence, ("picture",), 1),
    "summarize_template_correspondence": (summarize_template_correspondence, ("summary",), 1),
    "body_template": (body_template, ("template", "landmarks"), 1),
    # fit_body: 2: GFE-guided refine rounds; 3: point-to-plane rounds, joint spreads; 4: landmark term; 5: keeps the closest surface points
    "fit_body": (fit_body, ("fit",), 5),
    "repose_scan": (repose_scan, ("reposed",), 2),
    "render_body_fit": (render_body_fit, ("picture",), 1),
    "render_fit_residuals": (render_fit_residuals, ("picture",), 1),
    "render_reposed": (render_reposed, ("picture",), 1),
    "summarize_body_fit": (summarize_body_fit, ("summary",), 3),  # 2: status, reasons, landmark margins; 3: scan_unusable
    "assess_registration": (assess_registration, ("verdict",), 3),  # 2: limbs passing through each other; 3: one-sided scans
    "fit_correspondence": (fit_correspondence, ("correspondence",), 1),
    "fitted_landmarks": (fitted_landmarks, ("landmarks",), 1),
    "fit_distances": (fit_distances, ("distances",), 1),
}
