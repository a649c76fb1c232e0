"""A raw scan's steps as stages: load, clean, find its landmarks, land it on the template, draw."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Literal

import numpy as np

from fusereg.body.fit import BodyFit
from fusereg.correspondence.maps import TRANSPORTS
from fusereg.correspondence.refine import RefineSpec
from fusereg.correspondence.template import TemplateCorrespondence
from fusereg.embedding import EmbeddingSpec, GeodesicEmbedding
from fusereg.errors import ConfigError
from fusereg.flow.config import ODEConfig
from fusereg.flow.shape_flow import ShapeFlow
from fusereg.landmarks.detection import DetectorConfig
from fusereg.landmarks.format import Landmarks
from fusereg.scan.cleanup import CleanupConfig
from fusereg.shapes import ColoredShape, Surface, TriangleMesh
from fusereg.viz import Picture

log = logging.getLogger(__name__)

TemplateMethod = Literal[("auto", *TRANSPORTS)]  # auto, fuse, knn


def load_scan(path: Path) -> tuple[Surface, dict]:
    """Read a raw scan: a point cloud, or a mesh (which :func:`clean_scan` keeps a mesh when it is
    clean enough, and otherwise cleans as the cloud of its vertices). Points with NaN or Inf
    coordinates (pixels a scanner missed) are dropped; ``report`` says how many."""
    from fusereg.shapes import load_raw_scan

    scan, dropped = load_raw_scan(path)
    return scan, {"dropped_non_finite": dropped}


def clean_scan(scan: Surface, loaded: dict | None = None, *, cleanup: CleanupConfig = CleanupConfig()) -> tuple[Surface, dict]:
    """Scan cleanup (units, floor, clutter, outliers, downsampling, normals; see fusereg.scan.cleanup).

    A mesh stays a mesh when it passes :func:`fusereg.scan.cleanup.clean_mesh`'s tests; the report's
    ``representation`` says which it became, and ``note`` why a mesh became a cloud. ``loaded``
    (:func:`load_scan`'s report) adds the points dropped on reading.
    """
    from fusereg.scan.cleanup import clean_mesh, clean_point_cloud

    cleaned, report = clean_mesh(scan, cleanup) if isinstance(scan, TriangleMesh) else clean_point_cloud(scan, cleanup)
    log.info("%s", report.summary())
    out = report.to_dict()
    dropped = int((loaded or {}).get("dropped_non_finite", 0))
    if dropped:  # a first step, so that input_points minus what each step removed stays final_points
        out["steps"] = [{"name": "non_finite", "removed": dropped, "remaining": out["input_points"], "seconds": 0.0}, *out["steps"]]
        out["input_points"] += dropped
    return cleaned, out | {"dropped_non_finite": dropped}


def detect_landmarks(
    scan: Surface,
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
    when given, else detected, see fusereg.landmarks.detection), ``scan_embedding`` and
    ``template_embedding`` (what the two GFEs are built on: detected, the labelled extremities of
    both shapes, whose definitions agree by construction; from a file, the file's and the
    template's landmarks) and ``report`` (the detection's confidence, margins and scored
    hypotheses). ``hypothesis``: follow the k-th cheapest labelling (0: the best; a
    registration tries the others when the best is in doubt).
    """
    from fusereg.landmarks import detection as ld
    from fusereg.landmarks import format as landmarks
    if landmarks_file is not None:
        lm = landmarks.load_landmarks(landmarks_file, scan.points, shape_name=scan.name)
        lm.reorder(template_landmarks.names)  # a file must name every landmark (only a detection leaves one out)
        return lm, lm, template_landmarks, {"source": str(landmarks_file), "confidence": 1.0, "alternatives": 0}
    template_info = ld.template_landmarks(template, template_landmarks, embedding.solver(template), detector)
    found = ld.detect_landmarks(scan, embedding.solver(scan), template_info, detector, hypothesis=hypothesis)
    report = {"source": "detected", **found.to_dict()}
    missing = [n for n in template_info.extremities.names if n not in found.extremities.names]
    if missing:
        report["missing"] = missing  # not found on the scan: both embeddings leave it out
    return found.landmarks, found.extremities, template_info.extremities.reorder(found.extremities.names), report


def template_correspondence(
    scan_gfe: GeodesicEmbedding,
    template_gfe: GeodesicEmbedding,
    template: TriangleMesh,
    scan_flow: ShapeFlow | None = None,
    template_flow: ShapeFlow | None = None,
    scan: Surface | None = None,
    *,
    method: TemplateMethod = "auto",
    ode: ODEConfig = ODEConfig(),
    refine: RefineSpec = RefineSpec(method="none"),
    cache: bool = True,
) -> TemplateCorrespondence:
    """Every scan point's template surface point (triangle, barycentric), nearest vertex and
    confidence; refined as ``refine`` says on the scan's and the template's eigenfunctions (the
    scan input is then needed; the bases are kept in the user's spectral cache when ``cache``).

    ``method`` "auto": FUSE, but nearest neighbour on the embedding for a scan seen from one side
    (:func:`fusereg.geometry.visibility.one_view_direction`; needs the scan input). The scan's
    embedding then covers one side of the body while the template's flow spreads it over all of
    it: on FAUST depth-camera scans with right landmarks FUSE was 0.051-0.076 against 0.031-0.050
    for nearest neighbour, and a template flow fine-tuned on the very part the camera saw still
    0.042-0.070 against 0.026-0.047 (README, One view)."""
    from fusereg.correspondence.template import match_to_template, refine_template_map

    if method == "auto":
        method = "fuse"
        if scan is not None:
            from fusereg.geometry.differential import outward_normals
            from fusereg.geometry.visibility import one_view_direction

            normals = scan.normals if getattr(scan, "normals", None) is not None else outward_normals(scan)
            if one_view_direction(normals) is not None:
                method = "knn"
                log.info("%s: seen from one side: nearest neighbour on the embedding instead of FUSE", scan.name)
    corr = match_to_template(scan_gfe.values, template_gfe.values, template, scan_flow, template_flow, method, ode)
    if not refine.enabled:
        return corr
    if scan is None:
        raise ConfigError(f"template_correspondence: refine.method = {refine.method!r} needs the scan (wire the node's scan input), or refine.method = none")
    from fusereg.correspondence.spectral import SpectralCache

    return refine_template_map(corr, scan, template, scan_gfe.values, template_gfe.values, refine, SpectralCache() if cache else None)


def color_by_template(scan: Surface, template: TriangleMesh, correspondence: TemplateCorrespondence) -> ColoredShape:
    """The scan painted with the colours of its template points (open it beside the template)."""
    from fusereg.viz import correspondence_colors

    lo_hi = correspondence_colors(np.vstack([template.vertices, correspondence.points]))
    return ColoredShape(scan, lo_hi[len(template.vertices) :])


def render_template_correspondence(
    scan: Surface,
    template: TriangleMesh,
    correspondence: TemplateCorrespondence,
    scan_landmarks: Landmarks | None = None,
    template_landmarks: Landmarks | None = None,
    fit: BodyFit | None = None,
) -> Picture:
    """Picture: the template in its colours, the scan in the colours of its template points, the
    scan turned upright beside the template: by its fitted body's frame when there is a ``fit``
    (:func:`fusereg.viz.fitted_view`), else by its landmarks' (a scan's file frame may have any
    axis up, a depth camera's y down)."""
    from fusereg import viz

    up, front = viz.body_view(template.vertices, template_landmarks)
    if fit is not None and template_landmarks is not None:
        own = viz.fitted_view(fit.vertices, template, template_landmarks)
    else:
        own = viz.body_view(scan.points, scan_landmarks) if scan_landmarks is not None else None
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
        source_view=own,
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


#: name -> (function, output names, version). Bump a version when a stage's results change meaning.
STAGES = {
    "load_scan": (load_scan, ("scan", "report"), 3),  # 2: meshes stay meshes; 3: NaN points dropped
    "clean_scan": (clean_scan, ("scan", "report"), 3),  # 3: points dropped on reading
    "detect_landmarks": (detect_landmarks, ("landmarks", "scan_embedding", "template_embedding", "report"), 4),  # 3: labelling over hypotheses; 4: four when a hand or foot is hidden
    "template_correspondence": (template_correspondence, ("correspondence",), 3),  # 2: optional refinement; 3: auto: knn for one view
    "color_by_template": (color_by_template, ("colored",), 1),
    "render_template_correspondence": (render_template_correspondence, ("picture",), 2),  # 2: the scan upright
    "summarize_template_correspondence": (summarize_template_correspondence, ("summary",), 1),
}
