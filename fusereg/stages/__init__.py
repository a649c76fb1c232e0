"""fusereg's steps as pipeline stages: plain functions with typed inputs and keyword-only parameters.

Each function works on its own (``train_flow(shape, gfe, train=TrainConfig(steps=500))``); the
pipeline graph binds them by the names in :data:`STAGES` (conventions: see
:mod:`fusereg.pipeline.registry`). Heavy libraries load inside the functions that need them, so
listing and validating a graph stays fast. One module per use: :mod:`~fusereg.stages.fuse` (shapes,
embeddings, flows, maps), :mod:`~fusereg.stages.scan` (raw scans onto a template),
:mod:`~fusereg.stages.body` (fit, re-pose, judge), :mod:`~fusereg.stages.volume` (tet meshes).
"""

from __future__ import annotations

from fusereg.stages import body, fuse, scan, volume
from fusereg.stages.body import (  # noqa: F401  (re-exported: stages are called by name)
    assess_registration,
    body_start,
    body_starts,
    body_template,
    coarse_fit,
    fit_body,
    fit_correspondence,
    fit_distances,
    fitted_landmarks,
    render_body_fit,
    render_fit_residuals,
    render_reposed,
    repose_scan,
    summarize_body_fit,
)
from fusereg.stages.fuse import (  # noqa: F401  (re-exported: stages are called by name)
    TRUTH_MODES,
    evaluate,
    geodesic_embedding,
    load_landmarks,
    load_shape,
    match,
    render_correspondence,
    render_error_map,
    train_flow,
)
from fusereg.stages.scan import (  # noqa: F401  (re-exported: stages are called by name)
    clean_scan,
    color_by_template,
    detect_landmarks,
    load_scan,
    render_template_correspondence,
    summarize_template_correspondence,
    template_correspondence,
)
from fusereg.stages.volume import (  # noqa: F401  (re-exported: stages are called by name)
    evaluate_volumes,
    load_volume,
    load_volume_landmarks,
    render_volume_correspondence,
    transfer_fields,
)

#: name -> (function, output names, version), from each module's table.
STAGES = {**fuse.STAGES, **scan.STAGES, **body.STAGES, **volume.STAGES}

__all__ = [
    "STAGES",
    "TRUTH_MODES",
    "load_shape",
    "load_landmarks",
    "geodesic_embedding",
    "train_flow",
    "match",
    "evaluate",
    "render_correspondence",
    "render_error_map",
    "load_scan",
    "clean_scan",
    "detect_landmarks",
    "template_correspondence",
    "color_by_template",
    "render_template_correspondence",
    "summarize_template_correspondence",
    "body_template",
    "body_starts",
    "body_start",
    "coarse_fit",
    "fit_body",
    "repose_scan",
    "render_body_fit",
    "render_fit_residuals",
    "render_reposed",
    "summarize_body_fit",
    "assess_registration",
    "fit_correspondence",
    "fitted_landmarks",
    "fit_distances",
    "load_volume",
    "load_volume_landmarks",
    "transfer_fields",
    "evaluate_volumes",
    "render_volume_correspondence",
]
