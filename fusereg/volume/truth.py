"""The true map between two volumes, and a map's errors against it.

A truth file (``.npy``) for a source volume A and a target volume B holds either

- ``(N_A,)`` integers: the target vertex each source vertex corresponds to, or
- ``(N_A, 3)`` floats: each source vertex's true position inside B, in B's units (volumes
  meshed independently share no vertices, so this is the exact form).

Errors are distances from each source vertex's matched target vertex to its true position,
divided by the target's largest extent (its largest pairwise distance), as on surfaces; they
are reported over interior vertices, boundary vertices and all.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fusereg.correspondence.metrics import max_pairwise_distance
from fusereg.errors import ShapeError
from fusereg.volume.tetmesh import TetMesh

__all__ = ["check_truth", "read_truth", "load_truth", "volume_errors"]


def check_truth(truth: np.ndarray, n_source: int, n_target: int, path: str | Path) -> None:
    """ShapeError naming ``path`` unless ``truth`` is one of the two forms (module doc) for
    ``n_source`` source and ``n_target`` target vertices."""
    if truth.shape == (n_source,) and np.issubdtype(truth.dtype, np.integer):
        if n_source and (truth.min() < 0 or truth.max() >= n_target):
            raise ShapeError(f"{path}: target vertex indices must lie in [0, {n_target}), got [{truth.min()}, {truth.max()}]")
        return
    if truth.shape == (n_source, 3) and np.issubdtype(truth.dtype, np.floating) and np.isfinite(truth).all():
        return
    raise ShapeError(
        f"{path}: expected ({n_source},) target vertex indices or ({n_source}, 3) finite positions, "
        f"got an array of shape {truth.shape} and type {truth.dtype}"
    )


def read_truth(path: str | Path, mmap: bool = False) -> np.ndarray:
    """The array of a truth file, as stored (FileNotFoundError or ShapeError naming it)."""
    from fusereg.io import require_file

    path = require_file(path, "truth file")
    try:
        return np.load(path, mmap_mode="r" if mmap else None, allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise ShapeError(f"{path}: not a readable .npy array ({exc})") from None


def load_truth(path: str | Path, source: TetMesh, target: TetMesh) -> np.ndarray:
    """(N_source, 3) true positions in ``target`` from a truth file of either form (module doc)."""
    truth = read_truth(path)
    check_truth(truth, len(source.vertices), len(target.vertices), path)
    return target.vertices[truth] if truth.ndim == 1 else truth.astype(np.float64)


def volume_errors(source: TetMesh, target: TetMesh, target_index: np.ndarray, truth: np.ndarray, extent: float | None = None) -> dict:
    """Mean (and median) error of the vertex map ``target_index`` (N_source,) against the true
    positions ``truth`` (N_source, 3), as shares of ``extent`` (default: the target's largest
    pairwise distance), over all, interior and boundary source vertices."""
    extent = extent or max_pairwise_distance(target.vertices)
    err = np.linalg.norm(target.vertices[np.asarray(target_index)] - truth, axis=1) / extent
    boundary = np.zeros(len(source.vertices), dtype=bool)
    boundary[source.boundary_vertices] = True
    return {
        "eucl": float(err.mean()),
        "median_eucl": float(np.median(err)),
        "interior_eucl": float(err[~boundary].mean()) if (~boundary).any() else float("nan"),
        "boundary_eucl": float(err[boundary].mean()),
        "interior_share": float((~boundary).mean()),
    }
