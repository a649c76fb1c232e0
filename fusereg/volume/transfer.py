"""Carry points and fields between two volumes through a vertex map.

A map between tet meshes A -> B gives every vertex of A a vertex of B (``target_index``, from any
matcher of :mod:`fusereg.correspondence.maps`). Between vertices it is extended linearly: a point
of A blends its tet's four corners, so its image blends the corners' images with the same weights
(:func:`map_points`), then lands in the tet of B that holds it. Fields go the other way, pulled
back from B onto A (:func:`pull_back`): a per-vertex field of B is read at the image of each
vertex of A, a per-tet field of B in the tet of B holding the image of each A tet's centroid.
Vector fields are carried component by component, in B's frame (they are not rotated).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from fusereg.errors import ShapeError
from fusereg.volume.tetmesh import TetLocation, TetMesh

__all__ = ["MappedPoints", "map_points", "pull_back", "pull_back_fields"]


@dataclasses.dataclass(frozen=True, eq=False)
class MappedPoints:
    """Points of a source volume carried into a target volume.

    Attributes:
        positions: (P, 3) their images in the target, in its units.
        location: where those images lie in the target (tet, barycentric, inside).
        source_inside: (P,) whether each point lay inside the source volume (points outside it
            are carried from the nearest tet, clamped).
    """

    positions: np.ndarray
    location: TetLocation
    source_inside: np.ndarray


def _check_map(source: TetMesh, target: TetMesh, target_index: np.ndarray) -> np.ndarray:
    idx = np.asarray(target_index, dtype=np.int64).ravel()
    if len(idx) != len(source.vertices):
        raise ShapeError(f"{source.name} -> {target.name}: the map has {len(idx)} entries for {len(source.vertices)} source vertices")
    if len(idx) and (idx.min() < 0 or idx.max() >= len(target.vertices)):
        raise ShapeError(f"{source.name} -> {target.name}: map entries out of range [0, {len(target.vertices)})")
    return idx


def map_points(source: TetMesh, target: TetMesh, target_index: np.ndarray, points: np.ndarray) -> MappedPoints:
    """Carry ``points`` (P, 3) inside ``source`` into ``target`` through the vertex map
    ``target_index`` (N_source,) (see module doc)."""
    idx = _check_map(source, target, target_index)
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    here = source.locate(points)
    images = here.interpolate(target.vertices[idx])
    return MappedPoints(images, target.locate(images), here.inside)


def pull_back(source: TetMesh, target: TetMesh, target_index: np.ndarray, field: np.ndarray, on: str = "vertices") -> np.ndarray:
    """A field of ``target`` read on ``source``: ``on="vertices"`` for a per-vertex field
    (N_target, ...) -> (N_source, ...), ``on="tets"`` for a per-tet field (T_target, ...) ->
    (T_source, ...)."""
    idx = _check_map(source, target, target_index)
    field = np.asarray(field)
    if on == "vertices":
        if len(field) != len(target.vertices):
            raise ShapeError(f"{target.name}: a per-vertex field needs {len(target.vertices)} rows, got {len(field)}")
        return field[idx]
    if on == "tets":
        if len(field) != len(target.tets):
            raise ShapeError(f"{target.name}: a per-tet field needs {len(target.tets)} rows, got {len(field)}")
        centroids = target.vertices[idx][source.tets].mean(axis=1)  # images of A's tet centroids
        return field[target.locate(centroids).tet_ids]
    raise ValueError(f"on must be 'vertices' or 'tets', got {on!r}")


def pull_back_fields(
    source: TetMesh, target: TetMesh, target_index: np.ndarray, point_data: dict | None = None, cell_data: dict | None = None
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Every named per-vertex (``point_data``) and per-tet (``cell_data``) field of ``target``
    pulled back onto ``source``, under the same names."""
    points = {name: pull_back(source, target, target_index, f, "vertices") for name, f in (point_data or {}).items()}
    cells = {name: pull_back(source, target, target_index, f, "tets") for name, f in (cell_data or {}).items()}
    return points, cells
