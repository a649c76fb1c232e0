"""Volume steps as stages: load or fill a volume, its boundary landmarks, carry fields, score, draw.

The FUSE steps in between (geodesic_embedding, train_flow, match) are the surface ones: they take
a :class:`~fusereg.volume.tetmesh.TetMesh` as they take a mesh.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Literal

import numpy as np

from fusereg.correspondence.maps import Correspondence
from fusereg.correspondence.verdict import VerdictConfig
from fusereg.landmarks.detection import DetectorConfig
from fusereg.landmarks.format import Landmarks
from fusereg.viz import Picture
from fusereg.volume.tetmesh import TetMesh, TetMeshFile
from fusereg.volume.tetrahedralize import TetrahedralizeConfig

log = logging.getLogger(__name__)


def load_volume(path: Path, *, tetrahedra: TetrahedralizeConfig = TetrahedralizeConfig()) -> TetMesh:
    """A tet mesh file as it is, or a closed surface file filled with tets (``tetrahedra``: the
    fill's settings; an open surface is refused, see :func:`fusereg.volume.tetrahedralize.check_closed`)."""
    from fusereg.volume import tetmesh, tetrahedralize

    if _is_tet_file(path):
        return tetmesh.load_tetmesh(path)
    from fusereg.errors import ShapeError
    from fusereg.shapes import TriangleMesh, load_shape

    surface = load_shape(path, "mesh")
    if not isinstance(surface, TriangleMesh):
        raise ShapeError(f"{path}: a volume needs a tet file or a closed triangle mesh")
    try:
        return tetrahedralize.tetrahedralize(surface, tetrahedra)
    except ShapeError as exc:
        raise ShapeError(f"{path}: {exc}") from None


def load_volume_landmarks(
    volume: TetMesh,
    path: Path | None = None,
    volume_file: Path | None = None,
    own_path: Path | None = None,
    *,
    body: Literal["anny"] = "anny",
    detector: DetectorConfig = DetectorConfig(),
) -> Landmarks:
    """The volume's landmarks, on its boundary (see :mod:`fusereg.volume.landmarks`): read from
    the JSON file ``own_path`` (this volume's own file, e.g. ``--target-landmarks``) or else
    ``path`` (positions snap to the boundary, indices must be boundary vertices; when
    ``volume_file`` is a surface the volume was filled from, indices count that surface's
    vertices), or, without a file, detected on the boundary surface against ``body``'s template
    (Anny's mean body, built once and cached). Errors name the file read."""
    from fusereg.volume import landmarks as vl

    path = own_path if own_path is not None else path
    if path is not None:
        surface = None
        if volume_file is not None and not _is_tet_file(volume_file):
            from fusereg.shapes import load_shape

            surface = load_shape(volume_file, "mesh")
        return vl.read_boundary_landmarks(path, volume, surface)
    from fusereg.stages.body import body_template

    template, template_landmarks = body_template(body=body)
    found, detection = vl.detect_boundary_landmarks(volume, template, template_landmarks, detector)
    log.info("%s: landmarks detected on the boundary (confidence %.2f)", volume.name, detection.confidence)
    return found


def _is_tet_file(path: Path) -> bool:
    from fusereg.volume.tetmesh import TET_SUFFIXES

    return Path(path).suffix.lower() in TET_SUFFIXES


def _target_fields(target: TetMesh, fields: Path | None) -> tuple[dict, dict]:
    """The arrays to carry: those of ``fields`` (a tet file over the target's vertices and tets),
    else an example: each target vertex's position (``target_position``)."""
    if fields is None:
        return {"target_position": target.vertices}, {}
    from fusereg.errors import ShapeError
    from fusereg.volume.tetmesh import read_tetmesh

    given = read_tetmesh(fields)
    if given.mesh.vertices.shape != target.vertices.shape or not np.array_equal(given.mesh.tets, target.tets):
        raise ShapeError(f"{fields}: its tets are not the target volume's ({len(given.mesh.vertices)} vertices, {len(target.vertices)} in the target)")
    if not given.point_data and not given.cell_data:
        raise ShapeError(f"{fields}: holds no per-vertex or per-tet arrays to transfer")
    return given.point_data, given.cell_data


def transfer_fields(source: TetMesh, target: TetMesh, correspondence: Correspondence, fields: Path | None = None) -> TetMeshFile:
    """The source volume with the map and the target's fields on it: ``target_vertex`` (each
    source vertex's match), ``correspondence_rgb`` (the target's position colours pulled back),
    ``map_distance`` and each array of ``fields`` pulled back under its own name (see
    :mod:`fusereg.volume.transfer`; without ``fields``, the example ``target_position``)."""
    from fusereg.viz import correspondence_colors
    from fusereg.volume.transfer import pull_back_fields

    index = correspondence.target_index
    point_data, cell_data = _target_fields(target, fields)
    point_data = {**point_data, "correspondence_rgb": correspondence_colors(target.vertices)}
    pulled_points, pulled_cells = pull_back_fields(source, target, index, point_data, cell_data)
    pulled_points.update(target_vertex=index, map_distance=correspondence.distance)
    return TetMeshFile(source, pulled_points, pulled_cells)


def evaluate_volumes(source: TetMesh, target: TetMesh, correspondence: Correspondence, truth_file: Path | None = None) -> dict:
    """Map quality against the truth, when given (:func:`fusereg.volume.truth.volume_errors`):
    the mean error over all, interior and boundary source vertices, as a share of the target's
    largest extent; without truth, only the map's own figures."""
    from fusereg.correspondence.metrics import coverage

    out = {"source_vertices": len(source.vertices), "target_vertices": len(target.vertices), "map_s": round(correspondence.seconds, 3)}
    out["coverage"] = coverage(correspondence.target_index, len(target.vertices))
    if truth_file is None:
        return out
    from fusereg.volume.truth import load_truth, volume_errors

    truth = load_truth(truth_file, source, target)
    return {**out, **volume_errors(source, target, correspondence.target_index, truth)}


def check_volume_map(
    source: TetMesh,
    target: TetMesh,
    correspondence: Correspondence,
    source_landmarks: Landmarks | None = None,
    target_landmarks: Landmarks | None = None,
    *,
    verdict: VerdictConfig = VerdictConfig(),
) -> dict:
    """Whether the map is plausible, without truth (:func:`fusereg.correspondence.verdict.judge_volume_map`):
    ``status`` ("ok" or "failed"), ``reasons``, the share of neighbourhoods turned inside out and
    each landmark's error."""
    from fusereg.correspondence.verdict import judge_volume_map

    found = judge_volume_map(source, target, correspondence.target_index, source_landmarks, target_landmarks, verdict)
    if not found.plausible:
        log.warning("volume map implausible: %s", "; ".join(found.reasons))
    return found.to_dict()


def render_volume_correspondence(source: TetMesh, target: TetMesh, correspondence: Correspondence) -> Picture:
    """Both volumes cut by a plane through their middle, the target coloured by position and the
    source by the colours its map pulls back, each inside its faint surface."""
    from fusereg import viz

    return viz.picture_of(viz.render_volumes, source, target, correspondence.target_index)


#: name -> (function, output names, version). Bump a version when a stage's results change meaning.
STAGES = {
    "load_volume": (load_volume, ("volume",), 1),
    "load_volume_landmarks": (load_volume_landmarks, ("landmarks",), 2),  # 2: detection; surface indices
    "transfer_fields": (transfer_fields, ("volume",), 1),
    "evaluate_volumes": (evaluate_volumes, ("metrics",), 1),
    "check_volume_map": (check_volume_map, ("verdict",), 1),
    "render_volume_correspondence": (render_volume_correspondence, ("picture",), 1),
}
