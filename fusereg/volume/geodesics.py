"""Geodesic distances inside a tetrahedral mesh by the heat method (Crane, Weischedel and
Wardetzky, 2013), on linear finite elements.

Operators (plain functions over ``vertices`` (N, 3) and positively oriented ``tets`` (T, 4)):
:func:`tet_gradient` G (3T, N) maps a per-vertex field to its constant gradient in each tet;
:func:`cotan_laplacian` L = -G^T W G (N, N), W the tet volumes, is the cotangent (stiffness)
Laplacian, symmetric and negative semi-definite with the constants as its kernel (libigl's
``cotmatrix`` convention); :func:`lumped_mass` M (N,) gives each vertex a quarter of its tets'
volume.

:class:`TetHeatGeodesicSolver` factorizes the heat step ``(M - t L) u = u0`` and the Poisson
step ``L phi = div X`` once; a distance query is then two back-substitutions. Distances from a
set (all boundary vertices: the depth below the surface) diffuse heat from the whole set at once.
"""

from __future__ import annotations

import logging

import numpy as np

from fusereg.errors import ShapeError
from fusereg.volume.tetmesh import TetMesh, signed_volumes

__all__ = ["TetHeatGeodesicSolver", "tet_gradient", "cotan_laplacian", "lumped_mass", "mean_edge_length"]

log = logging.getLogger(__name__)

_TET_EDGES = np.array([[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]])


def tet_gradient(vertices: np.ndarray, tets: np.ndarray):
    """(3T, N) sparse G: ``(G @ f).reshape(T, 3)`` is the gradient of the piecewise-linear field
    f (N,) in each tet, in field units per length unit."""
    import scipy.sparse as sp

    a = vertices[tets[:, 0]]
    edges = np.stack([vertices[tets[:, k]] - a for k in (1, 2, 3)], axis=2)  # (T, 3, 3), edges as columns
    inv = np.linalg.inv(edges)  # row k: gradient of corner k+1's barycentric weight
    grads = np.concatenate([-inv.sum(axis=1, keepdims=True), inv], axis=1)  # (T, 4 corners, 3)
    t = len(tets)
    rows = (3 * np.arange(t)[:, None, None] + np.arange(3)[None, None, :]).repeat(4, axis=1)  # (T, 4, 3)
    cols = np.broadcast_to(tets[:, :, None], (t, 4, 3))
    return sp.csr_matrix((grads.ravel(), (rows.ravel(), cols.ravel())), shape=(3 * t, len(vertices)))


def cotan_laplacian(vertices: np.ndarray, tets: np.ndarray):
    """(N, N) sparse L = -G^T W G: symmetric, negative semi-definite, ``L @ 1 = 0``; ``-f @ L @ f``
    is the Dirichlet energy of f integrated over the volume."""
    import scipy.sparse as sp

    g = tet_gradient(vertices, tets)
    w = sp.diags(np.repeat(signed_volumes(vertices, tets), 3))
    return -(g.T @ w @ g).tocsc()


def lumped_mass(vertices: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """(N,) a quarter of the volume of each vertex's tets, in cubed units (sums to the volume)."""
    vol = np.repeat(signed_volumes(vertices, tets) / 4.0, 4)
    return np.bincount(tets.ravel(), weights=vol, minlength=len(vertices))


def mean_edge_length(vertices: np.ndarray, tets: np.ndarray) -> float:
    """Mean length of the mesh's distinct edges, in length units."""
    edges = np.unique(np.sort(tets[:, _TET_EDGES].reshape(-1, 2), axis=1), axis=0)
    return float(np.linalg.norm(vertices[edges[:, 0]] - vertices[edges[:, 1]], axis=1).mean())


class TetHeatGeodesicSolver:
    """Heat-method geodesic distances through the interior of a :class:`TetMesh`.

    Args:
        mesh: the tets; must be one connected piece with every vertex in a tet.
        t_coef: diffusion time as a multiple of the squared mean edge length (as in
            :class:`~fusereg.geodesics.HeatGeodesicSolver`); larger is smoother, smaller is
            closer to the exact distance on fine meshes.
    """

    def __init__(self, mesh: TetMesh, t_coef: float = 1.0):
        import scipy.sparse as sp
        from scipy.sparse.linalg import splu

        if not isinstance(mesh, TetMesh):
            raise TypeError(f"TetHeatGeodesicSolver needs a TetMesh, got {type(mesh).__name__}")
        if not t_coef > 0:
            raise ValueError(f"t_coef must be > 0, got {t_coef}")
        _require_connected(mesh)
        v, t = mesh.vertices, mesh.tets
        self.mesh = mesh
        self.n = len(v)
        self.t = t_coef * mean_edge_length(v, t) ** 2
        self._grad = tet_gradient(v, t)
        self._vol = mesh.tet_volumes()
        #: (N, N) cotangent Laplacian (negative semi-definite) and (N,) lumped mass.
        self.laplacian = cotan_laplacian(v, t)
        self.mass = lumped_mass(v, t)
        self._heat = splu((sp.diags(self.mass) - self.t * self.laplacian).tocsc())
        # L has the constants as its kernel: pin vertex 0 to 0 and solve for the rest (the
        # divergence sums to 0, so the pinned system is exact); distances are shifted afterwards.
        self._poisson = splu((-self.laplacian[1:, 1:]).tocsc())

    def distance(self, source: int) -> np.ndarray:
        """(N,) distances from one vertex, in the mesh's units."""
        return self.distances([source])[:, 0]

    def distances(self, sources) -> np.ndarray:
        """(N, L) distances from each of L vertex indices (one column per source)."""
        ids = self._check_ids(sources)
        # Each column is shifted to 0 at its own source (its own free constant).
        u0 = np.zeros((self.n, len(ids)))
        u0[ids, np.arange(len(ids))] = 1.0
        phi = self._solve(u0)
        return phi - phi[ids, np.arange(len(ids))]

    def distance_to_set(self, vertex_ids) -> np.ndarray:
        """(N,) distance to the nearest of ``vertex_ids``, from one solve: heat diffused from all
        of them at once (initial temperature 1 on the set).

        Meant for dense, connected sets (a surface patch, the whole boundary), whose potential is
        nearly constant on the set; it is shifted so that its mean there is 0, and clipped at 0.
        A few scattered points each get an offset of their own (up to a few edge lengths, more
        where one lies in a corner); take the minimum over :meth:`distances` for those.
        """
        ids = self._check_ids(vertex_ids)
        u0 = np.zeros((self.n, 1))
        u0[ids] = 1.0
        phi = self._solve(u0)[:, 0]
        return np.maximum(phi - phi[ids].mean(), 0.0)

    def boundary_depth(self) -> np.ndarray:
        """(N,) distance from each vertex to the boundary surface (about 0 on it), in the mesh's
        units: :meth:`distance_to_set` of the boundary vertices."""
        return self.distance_to_set(self.mesh.boundary_vertices)

    def _solve(self, u0: np.ndarray) -> np.ndarray:
        """(N, L) heat-method potentials for L initial temperature columns u0 (N, L), each up to
        a constant."""
        # Backward Euler from temperature u0: weighting by the mass keeps the heat of a set even
        # along it (a vertex with little volume, in a corner, would run hot from a plain 1).
        u = self._heat.solve(self.mass[:, None] * u0)
        grad = (self._grad @ u).reshape(-1, 3, u.shape[1])  # (T, 3, L)
        # Unit vectors pointing away from the heat (down its gradient); flat heat gives no direction.
        norm = np.linalg.norm(grad, axis=1, keepdims=True)
        x = -grad / np.where(norm > 0, norm, 1.0)
        # L phi = div X, integrated against each hat function: -K phi = -G^T W X with K = -L.
        div = self._grad.T @ (x * self._vol[:, None, None]).reshape(-1, u.shape[1])
        phi = np.zeros_like(u)
        phi[1:] = self._poisson.solve(np.ascontiguousarray(div[1:]))
        if not np.isfinite(phi).all():
            raise ShapeError(f"{self.mesh.name}: heat-method distances are not finite (degenerate tets?)")
        return phi

    def _check_ids(self, ids) -> np.ndarray:
        ids = np.asarray(ids).ravel()
        if len(ids) == 0:
            raise ValueError("no source vertices given")
        if not np.issubdtype(ids.dtype, np.integer):
            raise TypeError(f"source vertices must be integer indices, got {ids.dtype}")
        if ids.min() < 0 or ids.max() >= self.n:
            bad = ids[(ids < 0) | (ids >= self.n)][0]
            raise IndexError(f"source index {bad} out of range [0, {self.n})")
        return ids


def _require_connected(mesh: TetMesh) -> None:
    """Refuse meshes in several pieces or with vertices in no tet: the pinned Poisson system is
    singular there (a piece of its own has its own free constant)."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    e = mesh.tets[:, _TET_EDGES].reshape(-1, 2)
    n = len(mesh.vertices)
    graph = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
    pieces, labels = connected_components(graph, directed=False)
    unused = n - len(np.unique(mesh.tets))
    if unused:
        raise ShapeError(f"{mesh.name}: {unused} vertices are in no tet; drop them before computing geodesics")
    if pieces > 1:
        sizes = sorted(np.bincount(labels).tolist(), reverse=True)[:5]
        raise ShapeError(f"{mesh.name}: tet mesh has {pieces} disconnected pieces (vertex counts {sizes}); geodesics need one connected solid")
