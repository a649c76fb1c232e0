"""Combinatorics of triangle meshes: connected pieces, boundary (hole rims) and non-manifold edges.

Plain functions over a face array ``faces`` (M, 3) of vertex indices into ``n`` vertices.
"""

from __future__ import annotations

import numpy as np

__all__ = ["components", "edge_face_counts", "boundary_vertices", "nonmanifold_share"]


def components(faces: np.ndarray, n: int) -> np.ndarray:
    """(n,) connected-piece label of each vertex under the triangles' edges (isolated vertices
    get labels of their own)."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    f = np.asarray(faces, dtype=np.int64)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    graph = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
    return connected_components(graph, directed=False)[1]


def edge_face_counts(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(edges (E, 2) sorted vertex pairs, counts (E,) how many triangles share each)."""
    f = np.asarray(faces, dtype=np.int64)
    edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    return np.unique(edges, axis=0, return_counts=True)


def boundary_vertices(faces: np.ndarray, n: int) -> np.ndarray:
    """(n,) bool: the vertices on a hole's rim (an edge of only one triangle)."""
    edges, counts = edge_face_counts(faces)
    out = np.zeros(n, dtype=bool)
    out[edges[counts == 1].ravel()] = True
    return out


def nonmanifold_share(faces: np.ndarray) -> float:
    """Share of the edges that more than two triangles share (0 on a manifold mesh)."""
    _, counts = edge_face_counts(faces)
    return float(np.mean(counts > 2)) if len(counts) else 0.0
