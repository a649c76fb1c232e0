"""Shell refinement: ZoomOut, then extrinsic "smooth shells" steps on the shapes' smoothed 3D coordinates.

Idea (after Smooth Shells, Eisenberger, Lähner & Cremers, CVPR 2020; written here from the idea,
not from their code): a shape's *shell* at spectral size k is its 3D coordinates low-passed in its
first k Laplace–Beltrami eigenfunctions, X^k = Phi[:, :k] Phi[:, :k]^T M X. One shell step at k,
from the map T (source point i -> target point T[i]):

1. deform the source shell toward the target shell: the displacement field, in the source's
   first k eigenfunctions, that best fits (mass-weighted least squares) the current matches
   X_t^k[T] - X_s^k. The bases are M-orthonormal, so this is a projection, in closed form; and the
   deformed source shell works out to Phi_s[:, :k] C X̂_t with C the map's functional map and X̂_t
   the target's k coordinate coefficients: the target's coordinate functions pulled back through
   C. (The source's own coordinates drop out.)
2. move each source point to the target point whose shell position is nearest to the deformed
   source shell point, among the 64 points nearest in 3D to its current match (the target basis'
   ``neighbors``), with the embeddings appended at a small weight when given.

:func:`smooth_shells` first runs ZoomOut (:func:`fusereg.correspondence.refine.zoomout_gfe`'s
loop when embeddings are given, plain ZoomOut otherwise) over :attr:`ShellsConfig.ks`, then
``shell_iters`` shell steps at ``shell_k`` (default: the last spectral size).

Why: what ZoomOut leaves on FAUST pairs of two subjects is a sliding from the shapes'
non-isometry, mostly in spectral bands 60-200 (half its energy), not flips. A ZoomOut step compares spectral rows
``Phi_s[i]`` with ``Phi_t C^T`` (it assumes C orthogonal, i.e. an isometry); the shell step
compares the pulled-back target coordinates with the target coordinates themselves (the spectral
rows weighted by the coordinates' own coefficients), and needs no orthogonality. Started from the
ZoomOut map, its fixed point is closer to the truth on every tuning pair (started from the truth
it stays there: 0.0011 at k = 200, where a ZoomOut step drifts to 0.0036 and the whole
ZoomOut schedule to 0.0078 on tr_reg_000 -> tr_reg_011).

What did not work (tuning pairs, FUSE start, zoomout_gfe 0.0072): the product space of spectral
rows and weighted shell coordinates inside the coarse-to-fine schedule (the shells of small k
are blobs: 3D nearest neighbours there slide; 0.008-0.037 with the 3D weight); a deformation
regularized by eigenvalues (any stiffness pulls away from the truth: started from it, 0.0036 ->
0.010 in eight steps); an affine part first; shell steps interleaved from k = 40, 60 or 100
(0.0062-0.0065, slower); finishing on full-resolution coordinates (0.0070-0.0073); spectral rows
added to the shell step (0.0064-0.0065); forward recovery ``Phi_s C`` vs ``Phi_t`` in the
schedule (0.0069-0.0127); both directions at once (same error; coverage +0.01); shells of several
sizes at once, quadratic coordinates or the GFE as further pulled-back functions (all 0.0061-0.0063);
shells of 250 or 300 eigenfunctions (0.0064).

Measured (``/work/bench_runs/shells/bench.py``: the 45 FAUST pairs of ``../shared/data/faust``,
6890 vertices, bases of 201 eigenfunctions cached, one CPU thread with the other core busy;
settings chosen on the 6 pairs among tr_reg_000/003/011/016 only), mean Euclidean error
(normalized by the target's diameter), FUSE start / GFE-nearest-neighbour start:

==============  ===============  ===============  ===============
refiner         tune (6)         test (39)        all (45)
==============  ===============  ===============  ===============
zoomout         0.0074 / 0.0077  0.0109 / 0.0114  0.0104 / 0.0109
zoomout_gfe     0.0072 / 0.0077  0.0106 / 0.0107  0.0102 / 0.0103
shells, no GFE  0.0064 / 0.0068  0.0104 / 0.0110  0.0099 / 0.0104
shells          0.0061 / 0.0066  0.0101 / 0.0102  0.0096 / 0.0097
==============  ===============  ===============  ===============

Better than zoomout_gfe on 32 (34) of the 39 test pairs, at most 0.0006 worse on the others;
Dirichlet energy 1.19 -> 1.12, coverage 0.72 -> 0.74 (all pairs); 2.0-2.2 s median per pair
(2.5-3.5 s at most), about 0.5 s more than zoomout_gfe. A real but modest gain: the pairs of two
subjects stay at 0.007-0.013; the shell steps are local (64 candidates) and remove only the
finest part of the sliding. A coarser ZoomOut schedule before them (steps of 10) loses more than
they gain (tune: 0.0072).

The refiner needs the target's 3D points, which a :class:`SpectralBasis` does not hold: they come
(with the source's, checked) as the keywords ``source_points`` and ``target_points``, which the
registry entry ``shells`` of :data:`fusereg.correspondence.refine.REFINERS` forwards (its
``uses_points``). Its settings, :class:`~fusereg.correspondence.refine.ShellsConfig`, live beside
the other refiners' so that the registry needs no import of this module until it runs.
"""

from __future__ import annotations

import numpy as np

from fusereg.correspondence.refine import ShellsConfig, _check_gfe, _check_inputs, _rms_row_norm, _zoomout, nearest_rows
from fusereg.correspondence.spectral import SpectralBasis
from fusereg.errors import ConfigError

__all__ = ["ShellsConfig", "shell_step", "smooth_shells"]  # ShellsConfig: from refine, for convenience


# --- inputs -------------------------------------------------------------------------------------


def _check_points(points, basis: SpectralBasis, what: str) -> np.ndarray:
    if points is None:
        raise ConfigError(f"smooth_shells needs the shapes' 3D points ({what}_points)")
    p = np.asarray(points, dtype=np.float64)
    if p.shape != (basis.n, 3) or not np.all(np.isfinite(p)):
        raise ConfigError(f"{what}_points: expected ({basis.n}, 3) finite coordinates (one per basis point), got {p.shape}")
    return p


# --- the steps ----------------------------------------------------------------------------------


def shell_step(phi_s, weighted_s, target_shell, t, candidates=None, extra=None) -> np.ndarray:
    """One shell step (see module doc): the new map.

    ``phi_s`` (N_s, k) and ``weighted_s`` (M_s Phi_s) are the source basis, ``target_shell``
    (N_t, 3) the target's shell Phi_t[:, :k] Phi_t[:, :k]^T M_t X_t, ``candidates`` (N_t, c) the
    target points a point whose match is j may move to (row j; None: every point). ``extra``: (source rows, target
    rows) appended to the deformed source shell and the target shell (the embeddings)."""
    # The least-squares displacement in the source's k functions, added to the source shell, is
    # the projection of the matched target shell points: Phi_s Phi_s^T M_s X_t^k[T].
    deformed = phi_s @ (weighted_s.T @ target_shell[t])
    queries, points = deformed, target_shell
    if extra is not None:
        queries, points = np.hstack([deformed, extra[0]]), np.hstack([target_shell, extra[1]])
    return nearest_rows(points, queries, None if candidates is None else candidates[t])


def _shell_stage(source_basis: SpectralBasis, target_basis: SpectralBasis, target_points, t, config: ShellsConfig, gfe) -> np.ndarray:
    k = config.shell_size
    phi_t = target_basis.evecs[:, :k]
    centred = target_points - target_points.mean(axis=0)  # rotation/translation-free scale below
    coef = (phi_t * target_basis.mass[:, None]).T @ centred
    shell = phi_t @ coef
    extra = None
    if gfe is not None and config.gfe_weight > 0:
        gs, gt = gfe
        scale = config.gfe_weight * _rms_row_norm(shell) / _rms_row_norm(gt)
        extra = (scale * gs, scale * gt)
    nb = target_basis.neighbors
    candidates = None if nb is None else np.ascontiguousarray(nb[:, : config.shell_neighbors])  # None: global (slow)
    ps = source_basis.evecs[:, :k]
    ws = ps * source_basis.mass[:, None]
    for _ in range(config.shell_iters):
        t_new = shell_step(ps, ws, shell, t, candidates, extra)
        if np.array_equal(t_new, t):  # a fixed point: later steps would not move it
            break
        t = t_new
    return t


# --- the refiner --------------------------------------------------------------------------------


def smooth_shells(
    source_basis: SpectralBasis,
    target_basis: SpectralBasis,
    target_index: np.ndarray,
    *,
    source_gfe: np.ndarray | None = None,
    target_gfe: np.ndarray | None = None,
    source_points: np.ndarray | None = None,
    target_points: np.ndarray | None = None,
    config: ShellsConfig | None = None,
) -> np.ndarray:
    """ZoomOut from the map ``target_index`` (N_s,), then the shell steps (see module doc): the
    refined (N_s,) int64 map. ``source_points`` (N_s, 3) and ``target_points`` (N_t, 3) are
    required (the source's only for checking: the steps use the target's); the embeddings
    ``source_gfe`` (N_s, L) / ``target_gfe`` (N_t, L) are used when both are given."""
    config = config or ShellsConfig()
    t = _check_inputs(source_basis, target_basis, target_index, config)
    _check_points(source_points, source_basis, "source")
    xt = _check_points(target_points, target_basis, "target")
    gfe = None if source_gfe is None or target_gfe is None else _check_gfe(source_gfe, target_gfe, source_basis, target_basis)
    if gfe is None:
        t = _zoomout(source_basis, target_basis, t, config)
    else:  # zoomout_gfe's loop, at a constant weight
        t = _zoomout(source_basis, target_basis, t, config, (*gfe, _rms_row_norm(gfe[1])), [config.weight] * len(config.ks))
    return _shell_stage(source_basis, target_basis, xt, t, config, gfe)
