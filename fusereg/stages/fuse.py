"""FUSE's steps as stages: load shapes and landmarks, embed, train flows, match, evaluate, draw."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Literal

import numpy as np

from fusereg.correspondence.maps import MATCHERS, Correspondence, Embedded, matcher
from fusereg.correspondence.refine import RefineSpec
from fusereg.correspondence.verdict import VerdictConfig
from fusereg.embedding import EmbeddingSpec, GeodesicEmbedding, compute_gfe
from fusereg.errors import ConfigError, FuseregError
from fusereg.flow.config import ArchConfig, ODEConfig, TrainConfig
from fusereg.flow.shape_flow import ShapeFlow
from fusereg.landmarks.format import Landmarks
from fusereg.shapes import Surface
from fusereg.viz import Picture
from fusereg.volume.tetmesh import TetMesh

log = logging.getLogger(__name__)

#: How ``evaluate`` and ``render_error_map`` find the true map: "auto" uses the truth file when
#: given, else the shared vertex index when both shapes are meshes with identical faces (one
#: connectivity, as in registrations); "index" insists on the shared index; "none" skips it.
TRUTH_MODES = ("auto", "index", "none")


Truth = Literal["auto", "index", "none"]


# Parameter types spelled from the registries, so that the graph validates names against them.
Method = Literal[tuple(MATCHERS)]  # fuse, fuse_anchor, knn, ot


def load_shape(path: Path, *, kind: Literal["auto", "mesh", "cloud"] = "auto") -> Surface:
    """Read a mesh or point cloud file (see :func:`fusereg.shapes.load_shape`)."""
    from fusereg import shapes

    return shapes.load_shape(path, kind)


def load_landmarks(path: Path, shape: Surface) -> Landmarks:
    """Read a landmarks JSON for ``shape`` (a per-shape table is looked up by the shape's name)."""
    from fusereg.landmarks import format as landmarks
    return landmarks.load_landmarks(path, shape.points, shape_name=shape.name)


def geodesic_embedding(
    shape: Surface | TetMesh, landmarks: Landmarks, *, embedding: EmbeddingSpec = EmbeddingSpec(), subset: bool = False
) -> GeodesicEmbedding:
    """Heat-method geodesics from the landmarks and the GFE at every point.

    ``subset``: landmarks that are some of the settings' embed on those (the scan graphs: a
    detection that left a hidden hand out, the same on the scan and the template;
    :func:`fusereg.embedding.spec_for`); off, a missing landmark is refused with its name."""
    from fusereg.embedding import spec_for

    return compute_gfe(shape, landmarks, spec_for(embedding, landmarks.names) if subset else embedding)


def train_flow(
    shape: Surface | TetMesh,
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
    keyed by the shape, its embedding, the settings and ``init`` (:func:`fusereg.flow.cache.flow_key`,
    the key ``fusereg match`` and ``bench match`` use too), so a template's flow is trained once
    for every run and output folder.
    """
    from fusereg.flow.cache import FlowCache, load_or_train_flow

    return load_or_train_flow(shape, gfe, arch, train, FlowCache() if cache else None, init=init)[0]


def match(
    source_gfe: GeodesicEmbedding,
    target_gfe: GeodesicEmbedding,
    source_flow: ShapeFlow | None = None,
    target_flow: ShapeFlow | None = None,
    source: Surface | None = None,
    target: Surface | None = None,
    *,
    method: Method = "fuse",
    ode: ODEConfig = ODEConfig(),
    refine: RefineSpec = RefineSpec(method="none"),
    cache: bool = True,
) -> Correspondence:
    """Map every source point to a target point by a matcher of :data:`fusereg.correspondence.maps.MATCHERS`,
    then refine the map as ``refine`` says (:data:`fusereg.correspondence.refine.REFINE_CHOICES`;
    the shapes are then needed, for their eigenfunctions, kept in the user's spectral cache
    beside the flows when ``cache``). The map is named ``<method>_<refiner>`` when refined."""
    from fusereg.correspondence.refine import refine_between

    initial = matcher(method, "match.method")(Embedded(source_gfe.values, source_flow, "source"), Embedded(target_gfe.values, target_flow, "target"), ode)
    if not refine.enabled:
        return initial
    if source is None or target is None:
        raise ConfigError(f"match: refine.method = {refine.method!r} needs the source and target shapes (wire the node's source and target inputs), or refine.method = none")
    from fusereg.correspondence.spectral import SpectralCache

    refined, info = refine_between(initial, source, target, refine, source_gfe=source_gfe.values, target_gfe=target_gfe.values, cache=SpectralCache() if cache else None)
    log.info("map %s refined by %s in %.2fs", method, refine.method, info["refine_s"])
    return refined


def check_map(
    source: Surface,
    target: Surface,
    correspondence: Correspondence,
    source_gfe: GeodesicEmbedding | None = None,
    target_gfe: GeodesicEmbedding | None = None,
    source_landmarks: Landmarks | None = None,
    target_landmarks: Landmarks | None = None,
    *,
    verdict: VerdictConfig = VerdictConfig(),
) -> dict:
    """Whether a surface map is plausible, without truth (:func:`fusereg.correspondence.verdict.judge_map`):
    ``status`` ("ok" or "failed"), ``reasons`` and the checks' figures; ``fusereg run`` exits
    with code 3 when a graph's ``verdict`` node fails."""
    from fusereg.correspondence.verdict import judge_map

    found = judge_map(source, target, correspondence.target_index, source_gfe, target_gfe, source_landmarks, target_landmarks, verdict)
    if not found.plausible:
        log.warning("map implausible: %s", "; ".join(found.reasons))
    return found.to_dict()


def _truth(source: Surface, target: Surface, truth_file: Path | None, mode: str) -> np.ndarray | None:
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
    source: Surface,
    target: Surface,
    truth_file: Path | None = None,
    *,
    truth: Truth = "auto",
    within: float = 0.05,
) -> dict:
    """Metrics of a map: coverage, smoothness and, with a known truth, its errors (see fusereg.correspondence.metrics).

    ``within`` is the error threshold, as a share of the target's largest extent, for
    ``share_within``. Keys ``euclidean_*`` appear only when the true map is known.
    """
    from fusereg.correspondence.metrics import coverage, dirichlet_energy, euclidean_errors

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
    source: Surface,
    target: Surface,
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
    source: Surface,
    target: Surface,
    truth_file: Path | None = None,
    landmarks: Landmarks | None = None,
    *,
    truth: Truth = "auto",
) -> Picture:
    """Heat map on the source: each point's error when the truth is known, else its match distance.

    ``landmarks`` (the source's) orient the view of a human body (see :func:`fusereg.viz.body_view`).
    """
    from fusereg import viz
    from fusereg.correspondence.metrics import euclidean_errors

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


#: name -> (function, output names, version). Bump a version when a stage's results change meaning.
STAGES = {
    "load_shape": (load_shape, ("shape",), 1),
    "load_landmarks": (load_landmarks, ("landmarks",), 1),
    "geodesic_embedding": (geodesic_embedding, ("gfe",), 1),  # subset off (the default) is version 1's behaviour
    "train_flow": (train_flow, ("flow",), 2),
    "match": (match, ("correspondence",), 2),  # 2: optional refinement
    "evaluate": (evaluate, ("metrics",), 1),
    "check_map": (check_map, ("verdict",), 1),
    "render_correspondence": (render_correspondence, ("picture",), 2),  # 2: body-oriented view
    "render_error_map": (render_error_map, ("picture",), 1),
}
