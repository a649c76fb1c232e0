"""Landmarks of a volume: on its boundary, read from a file or detected.

- Read (:func:`read_boundary_landmarks`): indices must be boundary vertices, positions snap to
  the boundary. A volume filled from a surface file (``fusereg match-volumes A.off ...``) has new
  vertices, so a landmarks file written for that surface (by hand, by ``fusereg landmarks``, or
  by the surface pipeline) means the surface's own vertices: given the surface, its indices are
  taken as positions on it and snapped onto the volume's boundary.
- Detected (:func:`detect_boundary_landmarks`): the surface detector
  (:mod:`fusereg.landmarks.detection`) on the boundary surface, against a body template's
  landmarks, its indices carried back to the volume's vertices.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fusereg.landmarks.format import Landmarks

__all__ = ["read_boundary_landmarks", "detect_boundary_landmarks"]


def read_boundary_landmarks(path: str | Path, volume, surface=None) -> Landmarks:
    """``volume``'s landmarks from the JSON file ``path`` (see
    :func:`fusereg.landmarks.format.load_landmarks`; a per-shape table is looked up by the
    volume's name). ``surface``: the surface the volume was filled from, whose vertices the
    file's indices count (module doc)."""
    from fusereg.landmarks.format import load_landmarks, parse_landmarks

    if surface is None:
        return load_landmarks(path, volume.vertices, shape_name=volume.name, allowed=volume.boundary_vertices)
    on_surface = load_landmarks(path, surface.points, shape_name=volume.name)
    positions = {name: surface.points[i].tolist() for name, i in zip(on_surface.names, on_surface.indices)}
    table = {"landmarks": positions, "order": list(on_surface.names)}
    return parse_landmarks(table, volume.vertices, what=f"{path} (on {surface.name}, snapped to the volume's boundary)", allowed=volume.boundary_vertices)


def detect_boundary_landmarks(volume, template, template_landmarks: Landmarks, detector=None, embedding=None):
    """Head top, hands and feet detected on ``volume``'s boundary surface against ``template``
    (a :class:`~fusereg.shapes.TriangleMesh`) and its ``template_landmarks``.

    Returns (landmarks on the volume's vertices, the
    :class:`~fusereg.landmarks.detection.LandmarkDetection` on the boundary mesh, whose
    confidence and margins say how sure the labelling is). Raises LandmarkError when the
    boundary has fewer than five extremities.
    """
    from fusereg.embedding import EmbeddingSpec
    from fusereg.landmarks import detection as ld

    detector = detector or ld.DetectorConfig()
    embedding = embedding or EmbeddingSpec()
    boundary, ids = volume.boundary_mesh()
    info = ld.template_landmarks(template, template_landmarks, embedding.solver(template), detector)
    found = ld.detect_landmarks(boundary, embedding.solver(boundary), info, detector)
    lm = Landmarks(found.landmarks.names, ids[np.asarray(found.landmarks.indices)], source=f"detected on {volume.name}'s boundary")
    return lm, found
