"""Laplace–Beltrami eigenbases of shapes, computed once per shape and cached like flows.

A shape's basis is the first ``k`` solutions of the generalized eigenproblem ``L phi = lambda M phi``
with L the (positive semi-definite) Laplacian and M the diagonal lumped mass (vertex areas):

- meshes (:class:`~fusereg.shapes.TriangleMesh`): the cotangent Laplacian and barycentric vertex
  areas (potpourri3d), or ``laplacian="robust"``: robust-laplacian's intrinsic tufted-cover
  Laplacian, for non-manifold or badly shaped scans;
- point clouds (:class:`~fusereg.shapes.PointCloud`, or a mesh with ``laplacian="cloud"``):
  robust-laplacian's point-cloud Laplacian on each point's nearest neighbours.

The eigenproblem is solved by ``scipy.sparse.linalg.eigsh`` in shift-invert mode around a slightly
negative shift (``L - sigma M`` is then positive definite, so it factorizes although L is
singular), from a fixed start vector; eigenvector signs are fixed too (largest entry positive), so
the same shape always gives the same arrays. Eigenvectors are M-orthonormal:
``evecs.T @ (mass[:, None] * evecs) = I``; eigenvalues are in 1 / squared shape units, ascending,
the first one about 0 (constant eigenvector) on a connected shape. A basis also keeps each
point's :data:`NEIGHBORS` nearest points in 3D, where the refiners of
:mod:`fusereg.correspondence.refine` search once a map is nearly right.

On a 6890-vertex FAUST mesh, 121 eigenpairs take about 1.2 s and 201 about 3 s (one CPU thread).

:class:`SpectralCache` keeps bases as safetensors files (never pickles), written atomically, under
:func:`spectral_key` (a hash of the points, faces, k and Laplacian); each file records its key and a
file under the wrong key is ignored. :func:`load_or_compute_basis` is the one way to get a basis
through the cache.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import time
from pathlib import Path

import numpy as np

from fusereg.errors import ConfigError

__all__ = [
    "FORMAT",
    "NEIGHBORS",
    "SpectralBasis",
    "spectral_basis",
    "laplacian_and_mass",
    "LAPLACIANS",
    "DEFAULT_K",
    "SpectralCache",
    "spectral_key",
    "load_or_compute_basis",
]

log = logging.getLogger(__name__)

#: Laplacians :func:`spectral_basis` builds; ``auto`` picks ``cotan`` on meshes, ``cloud`` on clouds.
LAPLACIANS = ("auto", "cotan", "robust", "cloud")

#: Eigenfunctions per shape by default: enough for the default ZoomOut schedule (up to k = 200).
DEFAULT_K = 201

#: Nearest points (in 3D, the point itself first) kept per point with a basis: the candidates of
#: the refiners' local nearest-neighbour steps.
NEIGHBORS = 64

#: Point-cloud Laplacian neighbourhood (robust-laplacian's default).
CLOUD_NEIGHBORS = 30

#: Version of the stored layout and of the computation; part of every cache key.
FORMAT = "fusereg-spectral-1"


@dataclasses.dataclass(frozen=True, eq=False)
class SpectralBasis:
    """The first k Laplace–Beltrami eigenpairs of a shape.

    Attributes:
        evals: (k,) eigenvalues, ascending, in 1 / squared shape units (first ~0).
        evecs: (N, k) eigenvectors, M-orthonormal (``evecs.T @ diag(mass) @ evecs = I``).
        mass: (N,) lumped mass: vertex (or point) areas, in squared shape units.
        neighbors: (N, m) indices of each point's m nearest points of the shape in 3D (the point
            itself first), or None: where refiners search once a map is nearly right.
    """

    evals: np.ndarray
    evecs: np.ndarray
    mass: np.ndarray
    neighbors: np.ndarray | None = None

    def __post_init__(self):
        n, k = np.shape(self.evecs)
        if np.shape(self.evals) != (k,) or np.shape(self.mass) != (n,):
            raise ValueError(f"SpectralBasis: evals {np.shape(self.evals)}, evecs {np.shape(self.evecs)}, mass {np.shape(self.mass)} do not agree")
        if self.neighbors is not None and (np.ndim(self.neighbors) != 2 or len(self.neighbors) != n):
            raise ValueError(f"SpectralBasis: neighbors {np.shape(self.neighbors)} do not match {n} points")

    @property
    def k(self) -> int:
        """Number of eigenfunctions."""
        return self.evecs.shape[1]

    @property
    def n(self) -> int:
        """Number of points."""
        return self.evecs.shape[0]

    def truncate(self, k: int) -> SpectralBasis:
        """The first ``k`` eigenpairs (views, no copy)."""
        if not 0 < k <= self.k:
            raise ConfigError(f"cannot truncate a basis of {self.k} eigenfunctions to {k}")
        return SpectralBasis(self.evals[:k], self.evecs[:, :k], self.mass, self.neighbors)


def _check_laplacian(laplacian: str) -> str:
    if laplacian not in LAPLACIANS:
        raise ConfigError(f"laplacian = {laplacian!r}; allowed: {', '.join(LAPLACIANS)}")
    return laplacian


def _resolve(shape, laplacian: str) -> str:
    _check_laplacian(laplacian)
    if hasattr(shape, "tets"):
        raise ConfigError(f"{getattr(shape, 'name', 'shape')}: spectral bases are for surfaces (meshes, clouds), not volumes")
    faces = getattr(shape, "faces", None)
    if laplacian == "auto":
        return "cotan" if faces is not None else "cloud"
    if laplacian in ("cotan", "robust") and faces is None:
        raise ConfigError(f"laplacian = {laplacian!r} needs a mesh; {getattr(shape, 'name', 'shape')} is a point cloud (use 'cloud')")
    return laplacian


def laplacian_and_mass(shape, laplacian: str = "auto"):
    """(L, mass): the shape's sparse (N, N) positive semi-definite Laplacian (CSC) and (N,) lumped
    mass (areas, floored at 1e-9 of their mean so that unreferenced vertices keep a positive mass)."""
    import scipy.sparse as sp

    kind = _resolve(shape, laplacian)
    points = np.ascontiguousarray(shape.points, dtype=np.float64)
    if kind == "cotan":
        import potpourri3d as pp3d

        L = pp3d.cotan_laplacian(points, shape.faces, denom_eps=1e-10)
        mass = np.asarray(pp3d.vertex_areas(points, shape.faces), dtype=np.float64)
    else:
        import robust_laplacian

        if kind == "robust":
            L, M = robust_laplacian.mesh_laplacian(points, np.asarray(shape.faces, dtype=np.int64))
        else:
            n_nb = min(CLOUD_NEIGHBORS, len(points) - 1)
            L, M = robust_laplacian.point_cloud_laplacian(points, n_neighbors=n_nb)
        mass = np.asarray(M.diagonal(), dtype=np.float64)
    mean = mass.mean()
    if not mean > 0:
        raise ConfigError(f"{getattr(shape, 'name', 'shape')}: zero total area; no spectral basis")
    return sp.csc_matrix(L, dtype=np.float64), np.maximum(mass, 1e-9 * mean)


def spectral_basis(shape, k: int = DEFAULT_K, *, laplacian: str = "auto") -> SpectralBasis:
    """The first ``k`` Laplace–Beltrami eigenpairs of ``shape`` (see module doc), with each point's
    :data:`NEIGHBORS` nearest points. Deterministic."""
    import scipy.sparse as sp
    from scipy.sparse.linalg import eigsh
    from scipy.spatial import cKDTree

    L, mass = laplacian_and_mass(shape, laplacian)
    n = L.shape[0]
    if not isinstance(k, (int, np.integer)) or not 1 <= k < n:
        raise ConfigError(f"k = {k!r}: expected an integer in [1, {n - 1}] for a shape of {n} points")
    # Shift: a small fraction of the first non-zero eigenvalue's scale (~1 / area), so L - sigma M
    # is definite but the factorization stays well conditioned.
    sigma = -1e-3 / mass.sum()
    v0 = np.ones(n) + 0.1 * np.random.default_rng(0).standard_normal(n)
    evals, evecs = eigsh(L, k=int(k), M=sp.diags(mass, format="csc"), sigma=sigma, which="LM", v0=v0)
    order = np.argsort(evals)
    evals, evecs = evals[order], evecs[:, order]
    # Signs: each eigenvector's largest-magnitude entry positive (eigsh's signs are arbitrary).
    peak = evecs[np.argmax(np.abs(evecs), axis=0), np.arange(evecs.shape[1])]
    evecs = evecs * np.where(peak < 0, -1.0, 1.0)
    points = np.asarray(shape.points, dtype=np.float64)
    _, neighbors = cKDTree(points).query(points, k=min(NEIGHBORS, n))
    neighbors = np.asarray(neighbors, dtype=np.int64).reshape(n, -1)
    neighbors[:, 0] = np.arange(n)  # itself first, also where points coincide
    return SpectralBasis(np.ascontiguousarray(evals), np.ascontiguousarray(evecs), mass, neighbors)


# --- cache --------------------------------------------------------------------------------------


def spectral_key(shape, k: int = DEFAULT_K, laplacian: str = "auto") -> str:
    """Cache key of ``spectral_basis(shape, k, laplacian=laplacian)``: a hash of the shape's points
    and faces (none on clouds), k, the resolved Laplacian and the format version (not the name)."""
    kind = _resolve(shape, laplacian)
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(shape.points, dtype=np.float64).tobytes())
    faces = getattr(shape, "faces", None)
    if faces is not None and kind != "cloud":
        h.update(np.ascontiguousarray(faces, dtype=np.int64).tobytes())
    params = {"k": int(k), "laplacian": kind, "format": FORMAT, "neighbors": NEIGHBORS}
    if kind == "cloud":
        params["cloud_neighbors"] = CLOUD_NEIGHBORS
    h.update(json.dumps(params, sort_keys=True).encode())
    return h.hexdigest()[:24]


class SpectralCache:
    """Spectral bases on disk, one safetensors file per :func:`spectral_key` (default folder:
    ``default_cache_dir() / "spectral"``).

    Each file records its key in its metadata; a file whose recorded key is not the one it is
    stored under, or that cannot be read, is not trusted: :meth:`load` warns and returns None, so
    the basis is recomputed.
    """

    def __init__(self, root: str | Path | None = None):
        from fusereg.flow.cache import default_cache_dir

        self.root = Path(root) if root is not None else default_cache_dir() / "spectral"

    def path(self, key: str) -> Path:
        return self.root / f"{key}.safetensors"

    def load(self, key: str) -> SpectralBasis | None:
        from safetensors import SafetensorError, safe_open

        path = self.path(key)
        if not path.is_file():
            return None
        try:
            with safe_open(str(path), framework="np") as fh:
                meta = json.loads((fh.metadata() or {}).get("fusereg", "{}"))
                arrays = {name: fh.get_tensor(name) for name in fh.keys()}
            basis = SpectralBasis(arrays["evals"], arrays["evecs"], arrays["mass"], arrays.get("neighbors"))
        except (SafetensorError, OSError, ValueError, KeyError, RuntimeError) as exc:
            log.warning("ignoring unreadable cached spectral basis %s (%s); it will be recomputed", path, exc)
            return None
        if meta.get("cache_key") != key or meta.get("format") != FORMAT:
            log.warning("ignoring cached spectral basis %s: it was stored for key %r, not this file's; it will be recomputed", path, meta.get("cache_key"))
            return None
        return basis

    def save(self, key: str, basis: SpectralBasis, **meta) -> Path:
        """Store ``basis`` under ``key`` (``meta``: extra JSON-able facts, e.g. the shape's name)."""
        from safetensors.numpy import save_file

        from fusereg.io import atomic_path

        header = {**meta, "format": FORMAT, "cache_key": key, "k": basis.k, "points": basis.n}
        arrays = {"evals": basis.evals, "evecs": basis.evecs, "mass": basis.mass, "neighbors": basis.neighbors}
        tensors = {name: np.ascontiguousarray(a) for name, a in arrays.items() if a is not None}
        path = self.path(key)
        with atomic_path(path) as tmp:
            save_file(tensors, tmp, metadata={"fusereg": json.dumps(header, sort_keys=True)})
        return path


def load_or_compute_basis(shape, k: int = DEFAULT_K, cache: SpectralCache | None = None, *, laplacian: str = "auto") -> tuple[SpectralBasis, bool, float]:
    """``shape``'s basis from ``cache`` under :func:`spectral_key`, else computed by
    :func:`spectral_basis` and stored there (``cache`` None: always computed, nothing stored).

    Returns (basis, whether it came from the cache, seconds spent computing: 0 when cached).
    """
    key = spectral_key(shape, k, laplacian) if cache is not None else None
    basis = cache.load(key) if cache is not None else None
    if basis is not None:
        return basis, True, 0.0
    t0 = time.perf_counter()
    basis = spectral_basis(shape, k, laplacian=laplacian)
    seconds = time.perf_counter() - t0
    if cache is not None:
        cache.save(key, basis, shape=getattr(shape, "name", "shape"), laplacian=_resolve(shape, laplacian))
    return basis, False, seconds
