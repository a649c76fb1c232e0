"""Spectral refinement of point-to-point maps: ZoomOut, and ZoomOut held by FUSE's embedding.

A map sends source point i to target point ``T[i]`` (``target_index``). With the shapes'
Laplace–Beltrami bases (:mod:`fusereg.correspondence.spectral`; Phi_s (N_s, K), Phi_t (N_t, K),
source mass M_s), one ZoomOut step at spectral size k

1. turns the map into a functional map  C = Phi_s[:, :k]^T M_s Phi_t[T, :k]  (k x k; it carries a
   function on the target, in coefficients, to its pull-back on the source);
2. recovers the point-to-point map by nearest neighbours: each SOURCE row Phi_s[i, :k] is looked
   up among the TARGET's rows times the map's transpose, Phi_t[:, :k] C^T. (The other way round,
   target rows among source rows times C, made every map worse.)

:func:`zoomout` repeats this for the spectral sizes of :attr:`ZoomOutConfig.ks` (by default
20, 25, ..., 120, then 140, ..., 200) and returns the last map. Steps at small k (up to
``global_until``) search every target point; later ones, when the map only moves locally, search
the 64 points nearest in 3D to the current match (the target basis' ``neighbors``), which is 5-8
times cheaper and, on FAUST, as accurate.

``zoomout_gfe`` (:func:`zoomout_gfe`) is the same, with the shapes' embeddings appended as extra
coordinates in every nearest-neighbour step: [Phi_s[i, :k], w g_s(i)] among [(Phi_t C^T)[j], w g_t(j)].
The GFE (geodesic distances to landmarks plus the front/back orientation channel) tells left from
right and front from back, which the intrinsic spectral coordinates cannot: a plain ZoomOut that
starts near the left/right mirror map (or at too small a k) converges to it, the embedding term
holds it on the side the embedding says. ``g_s`` may be the source's raw GFE, or (better, FUSE's own information) the
source's embedding carried into the target's embedding space by FUSE
(:func:`fusereg.correspondence.maps.fuse_transport`). The weight is relative: ``weight`` 1 gives
the embedding the same root-mean-square row norm as the spectral coordinates at that step.

Every refiner has one signature, ``(source_basis, target_basis, target_index, *, source_gfe=None,
target_gfe=None, config=None) -> new target_index`` (a refiner ignores what it does not use), and
:data:`REFINERS` names them, as :data:`fusereg.correspondence.maps.MATCHERS` names matchers.
:func:`refine_correspondence` refines a :class:`~fusereg.correspondence.maps.Correspondence` and
names the result ``<initial>_<refiner>``.

Why not geomfum's ZoomOut (the library the FUSE paper used): it works on its own shape and basis
objects, its nearest-neighbour finder is scikit-learn's on one thread with no hook for extra
coordinates (so the embedding-held variant cannot be built on it), its functional map is an
unweighted least-squares solve per step, and it pulls in scikit-learn, pyfmaps, gsops and an
unpinned torch. The algorithm is a few lines of linear algebra; here it is written out, with the
nearest-neighbour step (which dominates the time) as a float32 matrix product in blocks, exact
where float32 cannot decide (see :func:`nearest_rows`).

Measured on the 45 FAUST pairs of ``../shared/data/faust`` (one CPU thread, 6890 vertices, bases
of 201 eigenfunctions cached, about 3 s each to compute): 1.5-1.7 s median per refinement (2.2 s
at most, with the other core busy); mean Euclidean error of FUSE 0.0234, refined by ``zoomout``
0.0104, by ``zoomout_gfe`` 0.0102 (nearest neighbour on the GFE: 0.0265, 0.0109, 0.0103);
Dirichlet energy 3.31 -> 1.19; coverage 0.49 -> 0.72. Three of the four pairs of one subject reach
0.004-0.006; pairs of two subjects stay at 0.007-0.016: what is left is a smooth sliding from the
shapes' non-isometry, not flips.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from typing import Literal

import numpy as np

from fusereg.correspondence.maps import Correspondence
from fusereg.correspondence.spectral import DEFAULT_K, LAPLACIANS, SpectralBasis
from fusereg.errors import ConfigError

__all__ = [
    "DEFAULT_SCHEDULE",
    "ZoomOutConfig",
    "GFEZoomOutConfig",
    "ShellsConfig",
    "zoomout",
    "zoomout_gfe",
    "functional_map",
    "pointwise_map",
    "nearest_rows",
    "Refiner",
    "REFINERS",
    "refiner",
    "refine_correspondence",
    "REFINE_CHOICES",
    "RefineSpec",
    "refine_between",
    "split_method",
]


#: ZoomOut's default spectral sizes: 20 to 120 in steps of 5, then 140 to 200 in steps of 20.
DEFAULT_SCHEDULE = (*range(20, 120, 5), *range(120, 201, 20))


def _is_int(value) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, bool)


def _is_number(value) -> bool:
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool) and bool(np.isfinite(value))


@dataclasses.dataclass(frozen=True)
class ZoomOutConfig:
    """ZoomOut's spectral schedule and search.

    Attributes:
        ks: the spectral sizes of the steps, strictly increasing, >= 1 (both bases need at least
            ``ks[-1]`` eigenfunctions). More and finer steps are slower and slightly more
            accurate.
        global_until: steps at k <= this search every target point; later steps (the map is
            then nearly right) search only the ``neighbors`` points nearest, in 3D on the
            target, to the current match (from the target basis' ``neighbors``; every point
            where the basis has none).
        neighbors: candidates of a local step (1 ... the basis' neighbours; 0: every step global).
    """

    ks: tuple[int, ...] = DEFAULT_SCHEDULE
    global_until: int = 30
    neighbors: int = 64

    def __post_init__(self):
        ks = self.ks
        if isinstance(ks, (str, bytes)) or not hasattr(ks, "__len__"):
            raise ConfigError(f"ks must be a list of spectral sizes, got {ks!r}")
        ks = tuple(ks)
        if not ks or not all(_is_int(k) for k in ks):
            raise ConfigError(f"ks must be a non-empty list of integers, got {list(ks)!r}")
        if ks[0] < 1 or any(b <= a for a, b in zip(ks, ks[1:])):
            raise ConfigError(f"ks must be strictly increasing spectral sizes >= 1, got {list(ks)}")
        object.__setattr__(self, "ks", tuple(int(k) for k in ks))
        if not _is_int(self.global_until) or self.global_until < 0:
            raise ConfigError(f"global_until must be an integer >= 0, got {self.global_until!r}")
        if not _is_int(self.neighbors) or self.neighbors < 0:
            raise ConfigError(f"neighbors must be an integer >= 0 (0: every step global), got {self.neighbors!r}")

    @property
    def k_final(self) -> int:
        """Spectral size of the last step (the eigenfunctions each basis needs)."""
        return self.ks[-1]

    @classmethod
    def linear(cls, k_init: int = 20, k_final: int = 120, step: int = 5, **kw) -> ZoomOutConfig:
        """The classic schedule k_init, k_init + step, ..., k_final (k_final always included)."""
        if not (_is_int(k_init) and _is_int(k_final) and _is_int(step)) or step < 1 or not 1 <= k_init <= k_final:
            raise ConfigError(f"linear schedule: need integers 1 <= k_init <= k_final and step >= 1, got {k_init}, {k_final}, {step}")
        return cls(ks=(*range(k_init, k_final, step), k_final), **kw)


@dataclasses.dataclass(frozen=True)
class GFEZoomOutConfig(ZoomOutConfig):
    """ZoomOut with the embedding as extra coordinates (see module doc).

    Attributes:
        weight: relative weight of the embedding at the first step (> 0; 1: as strong, in
            root-mean-square row norm, as the spectral coordinates).
        final_weight: relative weight at the last step (>= 0), interpolated linearly in k
            between; None: ``weight`` throughout.
    """

    weight: float = 1.0
    final_weight: float | None = None

    def __post_init__(self):
        super().__post_init__()
        if not _is_number(self.weight) or not self.weight > 0:
            raise ConfigError(f"weight must be a finite number > 0, got {self.weight!r}")
        fw = self.final_weight
        if fw is not None and (not _is_number(fw) or fw < 0):
            raise ConfigError(f"final_weight must be a finite number >= 0 or None, got {fw!r}")

    def weights(self) -> list[float]:
        """The relative embedding weight at each step of ``ks``."""
        ks = self.ks
        end = self.weight if self.final_weight is None else self.final_weight
        if ks[-1] == ks[0]:
            return [float(end)] * len(ks)
        return [float(self.weight + (end - self.weight) * (k - ks[0]) / (ks[-1] - ks[0])) for k in ks]


@dataclasses.dataclass(frozen=True)
class ShellsConfig(ZoomOutConfig):
    """ZoomOut's schedule (``ks``, ``global_until``, ``neighbors``: see :class:`ZoomOutConfig`),
    then the shell steps of :func:`fusereg.correspondence.shells.smooth_shells`.

    Attributes:
        weight: relative weight of the embeddings in the ZoomOut steps (> 0; as
            :class:`GFEZoomOutConfig`), when embeddings are given.
        shell_k: spectral size of the shells (1 ... ``ks[-1]``); None: ``ks[-1]``.
        shell_iters: shell steps after ZoomOut (>= 0; 0: plain ZoomOut). Each moves the map
            less; 12 is near the fixed point.
        shell_neighbors: candidates of a shell step (>= 1; at most the basis' neighbours).
        gfe_weight: relative weight of the embeddings in the shell steps (>= 0; 1: the same
            root-mean-square row norm as the shell coordinates), when embeddings are given.
    """

    weight: float = 1.0
    shell_k: int | None = None
    shell_iters: int = 12
    shell_neighbors: int = 64
    gfe_weight: float = 0.1

    def __post_init__(self):
        super().__post_init__()
        if not _is_number(self.weight) or not self.weight > 0:
            raise ConfigError(f"weight must be a finite number > 0, got {self.weight!r}")
        if self.shell_k is not None and (not _is_int(self.shell_k) or not 1 <= self.shell_k <= self.k_final):
            raise ConfigError(f"shell_k must be an integer in [1, {self.k_final}] (ks ends at {self.k_final}) or None, got {self.shell_k!r}")
        if not _is_int(self.shell_iters) or self.shell_iters < 0:
            raise ConfigError(f"shell_iters must be an integer >= 0, got {self.shell_iters!r}")
        if not _is_int(self.shell_neighbors) or self.shell_neighbors < 1:
            raise ConfigError(f"shell_neighbors must be an integer >= 1, got {self.shell_neighbors!r}")
        if not _is_number(self.gfe_weight) or self.gfe_weight < 0:
            raise ConfigError(f"gfe_weight must be a finite number >= 0, got {self.gfe_weight!r}")

    @property
    def shell_size(self) -> int:
        """The spectral size of the shell steps."""
        return self.k_final if self.shell_k is None else self.shell_k


# --- the steps ----------------------------------------------------------------------------------


#: Float32 scores within this many float32 epsilons (times the rows' magnitudes and the square
#: root of the dimension) of a query's best are re-ranked exactly in float64.
_TIE_ULPS = 4.0


def _rerank_ties(p: np.ndarray, q: np.ndarray, scores: np.ndarray, cols: np.ndarray | None, best: np.ndarray, pmax2: float, rows: slice) -> np.ndarray:
    """``best`` (n,) positions of each row's minimum in ``scores`` (n, c) (float32 expanded
    distances of queries ``q[rows]``), corrected where other positions lie within the float32
    error: those ties are re-ranked by exact float64 differences. ``cols`` (n, c) maps positions
    to rows of ``p`` (None: position j is row j). Returns the chosen rows of ``p``."""
    qb = q[rows]
    n, d = qb.shape
    qn = np.sqrt(np.einsum("ij,ij->i", qb, qb, dtype=np.float64))
    tol = _TIE_ULPS * np.finfo(np.float32).eps * np.sqrt(d) * (qn * np.sqrt(pmax2) + pmax2)
    lowest = scores[np.arange(n), best]
    near = scores <= (lowest + tol)[:, None]
    chosen = best if cols is None else cols[np.arange(n), best]
    ambiguous = np.nonzero(np.count_nonzero(near, axis=1) > 1)[0]
    if len(ambiguous) == 0:
        return chosen
    r, j = np.nonzero(near[ambiguous])
    target_rows = j if cols is None else cols[ambiguous[r], j]
    diff = p[target_rows].astype(np.float64) - qb[ambiguous[r]].astype(np.float64)
    dist = np.einsum("ij,ij->i", diff, diff)
    order = np.lexsort((dist, r))  # by query, then by exact distance
    first = np.ones(len(order), dtype=bool)
    first[1:] = r[order][1:] != r[order][:-1]
    chosen = chosen.copy()
    chosen[ambiguous[r[order][first]]] = target_rows[order][first]
    return chosen


def nearest_rows(points: np.ndarray, queries: np.ndarray, candidates: np.ndarray | None = None, block: int | None = None) -> np.ndarray:
    """(n,) index of the nearest row of ``points`` (m, d) for each row of ``queries`` (n, d),
    among all rows, or among the rows ``candidates[i]`` ((n, c) indices) for query i.

    Exhaustive, as float32 matrix products in blocks of queries (bounded memory; in the 20-200
    dimensions of spectral coordinates a KD-tree prunes little and is several times slower). The
    expanded float32 distance |p|^2 / 2 - q.p cannot tell nearly equal rows apart (at low k, the
    fingers of a hand), so the rows it scores within its rounding error of the best are re-ranked
    exactly in float64: the result is the exact nearest row (ties aside)."""
    p = np.ascontiguousarray(points, dtype=np.float32)
    q = np.ascontiguousarray(queries, dtype=np.float32)
    half_norm = 0.5 * np.einsum("ij,ij->i", p, p)  # argmin_j |q - p_j|^2 = argmin_j (|p_j|^2 / 2 - q . p_j)
    pmax2 = 2.0 * float(half_norm.max()) if len(p) else 0.0
    out = np.empty(len(q), dtype=np.int64)
    if candidates is None:
        block = block or 64
        pt = p.T.copy()
        for start in range(0, len(q), block):
            rows = slice(start, start + block)
            scores = q[rows] @ pt
            np.subtract(half_norm, scores, out=scores)
            out[rows] = _rerank_ties(p, q, scores, None, np.argmin(scores, axis=1), pmax2, rows)
    else:
        block = block or 128
        for start in range(0, len(q), block):
            rows = slice(start, start + block)
            c = candidates[rows]
            scores = half_norm[c] - np.matmul(p[c], q[rows, :, None])[..., 0]
            out[rows] = _rerank_ties(p, q, scores, c, np.argmin(scores, axis=1), pmax2, rows)
    return out


def functional_map(source: SpectralBasis, target: SpectralBasis, target_index: np.ndarray, k: int) -> np.ndarray:
    """(k, k) functional map C = Phi_s[:, :k]^T M_s Phi_t[T, :k] of the point-to-point map T: it
    carries a target function's first k coefficients to its pull-back's on the source."""
    phi_s = source.evecs[:, :k]
    return phi_s.T @ (source.mass[:, None] * target.evecs[target_index, :k])


def pointwise_map(
    source: SpectralBasis,
    target: SpectralBasis,
    fmap: np.ndarray,
    extra_source: np.ndarray | None = None,
    extra_target: np.ndarray | None = None,
    candidates: np.ndarray | None = None,
) -> np.ndarray:
    """(N_s,) point-to-point map of the (k, k) functional map: each source row Phi_s[i, :k] (with
    ``extra_source[i]`` appended) goes to its nearest target row of Phi_t[:, :k] C^T (with
    ``extra_target`` appended), among ``candidates[i]`` when given ((N_s, c) target indices)."""
    k = fmap.shape[0]
    queries = source.evecs[:, :k]
    points = target.evecs[:, :k] @ fmap.T
    if extra_source is not None:
        queries = np.hstack([queries, extra_source])
        points = np.hstack([points, extra_target])
    return nearest_rows(points, queries, candidates)


def _check_inputs(source: SpectralBasis, target: SpectralBasis, target_index, config: ZoomOutConfig) -> np.ndarray:
    t = np.asarray(target_index)
    if t.shape != (source.n,) or not np.issubdtype(t.dtype, np.integer):
        raise ConfigError(f"target_index: expected ({source.n},) integers (one per source point), got {t.dtype} {t.shape}")
    if len(t) and (t.min() < 0 or t.max() >= target.n):
        raise ConfigError(f"target_index: values must lie in [0, {target.n}); got [{t.min()}, {t.max()}]")
    short = [f"{what} has {b.k}" for what, b in (("source basis", source), ("target basis", target)) if b.k < config.k_final]
    if short:
        raise ConfigError(f"{config.k_final} eigenfunctions needed (ks ends at {config.k_final}); {', '.join(short)}")
    return t.astype(np.int64)


def _check_gfe(source_gfe, target_gfe, source: SpectralBasis, target: SpectralBasis) -> tuple[np.ndarray, np.ndarray]:
    """The (source, target) embeddings as float64, checked against the bases' sizes."""
    gs, gt = np.asarray(source_gfe, dtype=np.float64), np.asarray(target_gfe, dtype=np.float64)
    if gs.ndim != 2 or gt.ndim != 2 or gs.shape[0] != source.n or gt.shape[0] != target.n or gs.shape[1] != gt.shape[1]:
        raise ConfigError(f"embeddings: expected ({source.n}, L) and ({target.n}, L), got {gs.shape} and {gt.shape}")
    if not _rms_row_norm(gt) > 0:
        raise ConfigError("target_gfe is all zeros; it cannot hold the map")
    return gs, gt


def _local_table(target: SpectralBasis, config: ZoomOutConfig) -> np.ndarray | None:
    """(N_t, c) candidate table of the local steps, or None (every step global)."""
    if config.neighbors == 0 or target.neighbors is None:
        return None
    return np.ascontiguousarray(target.neighbors[:, : config.neighbors])


def _rms_row_norm(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.einsum("ij,ij->i", x, x))))


def _zoomout(source: SpectralBasis, target: SpectralBasis, t: np.ndarray, config: ZoomOutConfig, extra=None, weights=None) -> np.ndarray:
    """The ZoomOut loop on float32 copies of the bases (the nearest-neighbour steps are float32
    anyway; this halves the cost of the functional maps)."""
    table = _local_table(target, config)
    kmax = config.k_final
    phi_s = np.ascontiguousarray(source.evecs[:, :kmax], dtype=np.float32)
    phi_t = np.ascontiguousarray(target.evecs[:, :kmax], dtype=np.float32)
    weighted_s = phi_s * source.mass.astype(np.float32)[:, None]
    if extra is not None:
        gs, gt, g_norm = extra
        row_norm = np.sqrt(np.cumsum(np.mean(phi_s.astype(np.float64) ** 2, axis=0)))  # rms row norm of phi_s[:, :k] at k - 1
    for step, k in enumerate(config.ks):
        fmap = weighted_s[:, :k].T @ phi_t[t, :k]  # functional_map(), in float32
        points, queries = phi_t[:, :k] @ fmap.T, phi_s[:, :k]
        if extra is not None:
            scale = weights[step] * row_norm[k - 1] / g_norm
            queries = np.hstack([queries, (scale * gs).astype(np.float32)])
            points = np.hstack([points, (scale * gt).astype(np.float32)])
        candidates = table[t] if table is not None and k > config.global_until else None
        t = nearest_rows(points, queries, candidates)
    return t


# --- the refiners -------------------------------------------------------------------------------


def zoomout(
    source_basis: SpectralBasis,
    target_basis: SpectralBasis,
    target_index: np.ndarray,
    *,
    source_gfe: np.ndarray | None = None,
    target_gfe: np.ndarray | None = None,
    config: ZoomOutConfig | None = None,
) -> np.ndarray:
    """ZoomOut (Melzi et al. 2019) from the map ``target_index`` (N_s,): the refined (N_s,) map.
    The embeddings are not used."""
    config = config or ZoomOutConfig()
    t = _check_inputs(source_basis, target_basis, target_index, config)
    return _zoomout(source_basis, target_basis, t, config)


def zoomout_gfe(
    source_basis: SpectralBasis,
    target_basis: SpectralBasis,
    target_index: np.ndarray,
    *,
    source_gfe: np.ndarray | None = None,
    target_gfe: np.ndarray | None = None,
    config: GFEZoomOutConfig | None = None,
) -> np.ndarray:
    """ZoomOut with the embeddings ``source_gfe`` (N_s, L) and ``target_gfe`` (N_t, L) appended,
    weighted, in every nearest-neighbour step (see module doc): the refined (N_s,) map."""
    config = config or GFEZoomOutConfig()
    t = _check_inputs(source_basis, target_basis, target_index, config)
    if source_gfe is None or target_gfe is None:
        raise ConfigError("zoomout_gfe needs the source's and the target's embeddings (source_gfe, target_gfe)")
    gs, gt = _check_gfe(source_gfe, target_gfe, source_basis, target_basis)
    return _zoomout(source_basis, target_basis, t, config, (gs, gt, _rms_row_norm(gt)), config.weights())


@dataclasses.dataclass(frozen=True)
class Refiner:
    """A refinement strategy by name: ``refine(source_basis, target_basis, target_index, *,
    source_gfe=None, target_gfe=None, config=None) -> target_index`` and its config type.

    Attributes:
        name: its name in :data:`REFINERS` (refined methods are called ``<initial>_<name>``).
        function: the refiner.
        config_type: the frozen dataclass of its settings (``config_type()`` are the defaults).
        uses_gfe: whether it needs the shapes' embeddings.
        uses_points: whether it needs the shapes' 3D points (``source_points=``,
            ``target_points=``, forwarded only to such a refiner).
    """

    name: str
    function: Callable[..., np.ndarray]
    config_type: type
    uses_gfe: bool = False
    uses_points: bool = False

    def __call__(self, source_basis, target_basis, target_index, *, source_gfe=None, target_gfe=None, source_points=None, target_points=None, config=None) -> np.ndarray:
        config = self.config_type() if config is None else config
        if not isinstance(config, self.config_type):
            raise ConfigError(f"refiner {self.name!r}: config must be a {self.config_type.__name__}, got {type(config).__name__}")
        points = {"source_points": source_points, "target_points": target_points} if self.uses_points else {}
        return self.function(source_basis, target_basis, target_index, source_gfe=source_gfe, target_gfe=target_gfe, config=config, **points)


def _smooth_shells(*args, **kwargs) -> np.ndarray:
    # Imported when used: shells builds on this module.
    from fusereg.correspondence.shells import smooth_shells

    return smooth_shells(*args, **kwargs)


#: name -> refiner: every place that refines a map (CLI, graphs, benchmarks) takes it from here.
REFINERS: dict[str, Refiner] = {
    "zoomout": Refiner("zoomout", zoomout, ZoomOutConfig),
    "zoomout_gfe": Refiner("zoomout_gfe", zoomout_gfe, GFEZoomOutConfig, uses_gfe=True),
    "shells": Refiner("shells", _smooth_shells, ShellsConfig, uses_gfe=True, uses_points=True),
}


def refiner(name: str, key: str = "refine") -> Refiner:
    """The refiner called ``name``; ConfigError naming ``key`` and the allowed names otherwise."""
    if name not in REFINERS:
        raise ConfigError(f"{key} = {name!r}; allowed: {', '.join(REFINERS)}")
    return REFINERS[name]


def refine_correspondence(
    corr: Correspondence,
    source_basis: SpectralBasis,
    target_basis: SpectralBasis,
    name: str = "zoomout",
    *,
    source_gfe: np.ndarray | None = None,
    target_gfe: np.ndarray | None = None,
    source_points: np.ndarray | None = None,
    target_points: np.ndarray | None = None,
    config=None,
) -> Correspondence:
    """``corr`` refined by the refiner ``name`` (the shapes' 3D points are needed by ``shells``): a new Correspondence with method
    ``"<corr.method>_<name>"``, ``seconds`` its own map time plus the refinement's (bases are
    given, so not their computation), and ``distance`` the spectral distance of each source row
    to its match at the full spectral size (lower is a closer match)."""
    ref = refiner(name)
    t0 = time.perf_counter()
    t = ref(source_basis, target_basis, corr.target_index, source_gfe=source_gfe, target_gfe=target_gfe, source_points=source_points, target_points=target_points, config=config)
    seconds = time.perf_counter() - t0
    k = (config or ref.config_type()).k_final
    fmap = functional_map(source_basis, target_basis, t, k)
    distance = np.linalg.norm(source_basis.evecs[:, :k] - target_basis.evecs[t, :k] @ fmap.T, axis=1)
    return Correspondence(t, distance, f"{corr.method}_{name}", corr.seconds + seconds)


# --- refinement of a map between two shapes -----------------------------------------------------

#: What a map node, ``fusereg match --refine`` and the scan template map accept: a refiner's name,
#: or "none" (the map as the matcher made it).
REFINE_CHOICES = ("none", *REFINERS)


@dataclasses.dataclass(frozen=True)
class RefineSpec:
    """Which refinement follows a map, and on which bases (the ``refine`` settings section).

    Attributes:
        method: "none" or a refiner of :data:`REFINERS` (default ``shells``: the most accurate on
            FAUST and on scans, its ZoomOut held on the embedding's side so that it cannot slide
            to the mirror map; ``zoomout_gfe`` is the same without the shell steps, 0.4 s faster).
        laplacian: the bases' Laplacian (:data:`fusereg.correspondence.spectral.LAPLACIANS`;
            ``auto``: cotangent on meshes, point-cloud on clouds; ``robust`` for broken meshes).
        weight: the relative embedding weight of ``zoomout_gfe`` and ``shells``' ZoomOut steps
            (see :class:`GFEZoomOutConfig`).
    """

    method: Literal[REFINE_CHOICES] = "shells"
    laplacian: Literal[LAPLACIANS] = "auto"
    weight: float = 1.0

    def __post_init__(self):
        if self.method not in REFINE_CHOICES:
            raise ConfigError(f"refine.method = {self.method!r}; allowed: {', '.join(REFINE_CHOICES)}")
        if self.laplacian not in LAPLACIANS:
            raise ConfigError(f"refine.laplacian = {self.laplacian!r}; allowed: {', '.join(LAPLACIANS)}")
        if not _is_number(self.weight) or not self.weight > 0:
            raise ConfigError(f"refine.weight must be a finite number > 0, got {self.weight!r}")

    @property
    def enabled(self) -> bool:
        return self.method != "none"

    def refiner_config(self, name: str | None = None):
        """The settings of refiner ``name`` (default: ``method``) under this spec; None for "none"."""
        name = self.method if name is None else name
        if name == "none":
            return None
        config_type = refiner(name, "refine.method").config_type
        has_weight = "weight" in {f.name for f in dataclasses.fields(config_type)}
        return config_type(weight=self.weight) if has_weight else config_type()


def split_method(name: str, matchers) -> tuple[str, str | None]:
    """``"fuse_zoomout"`` -> ("fuse", "zoomout"); a plain matcher -> (name, None). ``matchers``:
    the initial maps' names. ConfigError, with every allowed name, when it is neither."""
    if name in matchers:
        return name, None
    for ref in sorted(REFINERS, key=len, reverse=True):  # zoomout_gfe before zoomout
        initial = name[: -len(ref) - 1]
        if name.endswith("_" + ref) and initial in matchers:
            return initial, ref
    allowed = [*matchers, *(f"{m}_{r}" for m in matchers for r in REFINERS)]
    raise ConfigError(f"method {name!r}; allowed: {', '.join(allowed)}")


def refine_between(
    corr: Correspondence,
    source,
    target,
    spec: RefineSpec = RefineSpec(),
    *,
    source_gfe: np.ndarray | None = None,
    target_gfe: np.ndarray | None = None,
    cache=None,
) -> tuple[Correspondence, dict]:
    """``corr`` (source -> target shapes, meshes or clouds) refined as ``spec`` says, the shapes'
    bases taken from ``cache`` (a :class:`~fusereg.correspondence.spectral.SpectralCache`; None:
    computed, not stored). Returns the refined map (``corr`` itself when ``spec.method`` is
    "none") and facts for a summary: the refiner, the bases' seconds and whether they were cached."""
    from fusereg.correspondence.spectral import load_or_compute_basis

    if not spec.enabled:
        return corr, {"method": "none"}
    config = spec.refiner_config()
    k = max(DEFAULT_K, config.k_final + 1)
    bases, info = [], {"method": spec.method, "laplacian": spec.laplacian}
    for role, shape in (("source", source), ("target", target)):
        if len(shape.points) <= k:
            name = getattr(shape, "name", role)
            raise ConfigError(f"{name}: {len(shape.points)} points are too few for refinement on {k} eigenfunctions; refine.method = none (--refine none) skips it")
        basis, cached, seconds = load_or_compute_basis(shape, k, cache, laplacian=spec.laplacian)
        bases.append(basis)
        info[f"basis_{role}_s"], info[f"basis_{role}_cached"] = seconds, cached
    refined = refine_correspondence(
        corr, *bases, spec.method, source_gfe=source_gfe, target_gfe=target_gfe, source_points=source.points, target_points=target.points, config=config
    )
    info["refine_s"] = refined.seconds - corr.seconds
    return refined, info
