"""Combinatorics of triangle meshes: connected pieces, boundary (hole rims), non-manifold edges
and vertices.

Plain functions over a face array ``faces`` (M, 3) of vertex indices into ``n`` vertices.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "components",
    "largest_component",
    "edge_face_counts",
    "boundary_vertices",
    "nonmanifold_share",
    "nonmanifold_vertex_count",
]


def _graph_components(a: np.ndarray, b: np.ndarray, n: int) -> np.ndarray:
    """(n,) connected-component label of each of ``n`` nodes of the undirected graph with edges
    ``a[i]`` -- ``b[i]`` (labels 0, 1, ...; a node on no edge is a component of its own)."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    graph = sp.coo_matrix((np.ones(len(a)), (a, b)), shape=(n, n))
    return connected_components(graph, directed=False)[1]


def components(faces: np.ndarray, n: int) -> np.ndarray:
    """(n,) connected-piece label of each vertex under the triangles' edges (isolated vertices
    get labels of their own)."""
    f = np.asarray(faces, dtype=np.int64)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    return _graph_components(e[:, 0], e[:, 1], n)


def largest_component(faces: np.ndarray, n: int) -> np.ndarray:
    """(n,) bool: the vertices of the piece with the most vertices (:func:`components`; of
    pieces of equal size, the one holding the lowest vertex index)."""
    labels = components(faces, n)
    return labels == np.bincount(labels).argmax()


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


def nonmanifold_vertex_count(faces: np.ndarray) -> int:
    """Vertices whose triangles form more than one fan (joined through edges at the vertex):
    where surface sheets meet at a point (0 on a manifold mesh)."""
    f = np.asarray(faces, dtype=np.int64)
    m = len(f)
    corner_vertex = f.ravel()  # corner c = 3 * face + k
    corners = np.arange(3 * m)
    # Each corner touches two edges of its triangle at its vertex: (vertex, next) and (vertex, prev).
    after, before = np.roll(f, -1, axis=1).ravel(), np.roll(f, 1, axis=1).ravel()
    keys = np.concatenate([np.column_stack([corner_vertex, after]), np.column_stack([corner_vertex, before])])
    owner = np.concatenate([corners, corners])
    order = np.lexsort((keys[:, 1], keys[:, 0]))
    keys, owner = keys[order], owner[order]
    same = np.all(keys[1:] == keys[:-1], axis=1)  # consecutive corners sharing an edge at one vertex
    labels = _graph_components(owner[:-1][same], owner[1:][same], 3 * m)
    fans = np.unique(corner_vertex * (3 * m) + labels) // (3 * m)  # one entry per (vertex, fan)
    return int((np.bincount(fans) > 1).sum())
