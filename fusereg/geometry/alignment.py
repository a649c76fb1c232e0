"""Closed-form similarity alignment of corresponding points (Umeyama 1991; Kabsch without scale).

Given point pairs (x_i, y_i) and weights w_i >= 0, :func:`umeyama` finds the rotation R, the
translation t and the scale s minimizing  sum_i w_i ||s R x_i + t - y_i||^2. With weighted
centroids mx, my and centred points, the SVD of the weighted cross-covariance
C = sum_i w_i (y_i - my)(x_i - mx)^T = U S V^T gives R = U D V^T, with D = diag(1, 1, det(U V^T))
so that R is a rotation, never a reflection; s = trace(S D) / sum_i w_i ||x_i - mx||^2 and
t = my - s R mx. A body fit starts from it: the scan's points and their template points.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from fusereg.errors import FuseregError
from fusereg.tolerances import NONZERO, TINY

__all__ = ["Similarity", "umeyama"]


@dataclasses.dataclass(frozen=True)
class Similarity:
    """x -> scale * rotation @ x + translation.

    Attributes:
        rotation: (3, 3) proper rotation (det +1).
        translation: (3,) in the target's units.
        scale: > 0 (1 for a rigid motion).
        rms: root mean square residual of the weighted fit (target units; lower is better).
    """

    rotation: np.ndarray
    translation: np.ndarray
    scale: float = 1.0
    rms: float = 0.0

    def apply(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) points mapped by the similarity."""
        return self.scale * np.asarray(points, dtype=np.float64) @ self.rotation.T + self.translation

    def inverse(self) -> Similarity:
        """The similarity undoing this one."""
        r = self.rotation.T
        return Similarity(r, -(r @ self.translation) / self.scale, 1.0 / self.scale, self.rms / self.scale)


def umeyama(source: np.ndarray, target: np.ndarray, weights: np.ndarray | None = None, with_scale: bool = True) -> Similarity:
    """The similarity (or, without scale, the rigid motion) best mapping ``source`` onto ``target``.

    Args:
        source, target: (N, 3) corresponding points.
        weights: (N,) non-negative weights (e.g. correspondence confidences; 0 ignores a pair).
        with_scale: estimate the scale (Umeyama); False keeps it 1 (Kabsch).

    Raises FuseregError for mismatched shapes, non-finite values, negative weights or fewer than
    three weighted, non-collinear points.
    """
    x = np.asarray(source, dtype=np.float64)
    y = np.asarray(target, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 3 or x.shape != y.shape:
        raise FuseregError(f"umeyama: expected two (N, 3) arrays of equal shape, got {x.shape} and {y.shape}")
    w = np.ones(len(x)) if weights is None else np.asarray(weights, dtype=np.float64).ravel()
    if len(w) != len(x) or (w < 0).any() or not (np.isfinite(x).all() and np.isfinite(y).all() and np.isfinite(w).all()):
        raise FuseregError("umeyama: weights must be one finite non-negative value per pair, and the points finite")
    if np.count_nonzero(w) < 3 or w.sum() <= 0:
        raise FuseregError(f"umeyama: needs at least 3 weighted pairs, got {np.count_nonzero(w)}")
    w = w / w.sum()
    mx, my = w @ x, w @ y
    xc, yc = x - mx, y - my
    cov = (yc * w[:, None]).T @ xc
    u, sv, vt = np.linalg.svd(cov)
    if sv[1] <= TINY * max(sv[0], NONZERO):
        raise FuseregError("umeyama: the points are collinear (or coincide); the rotation is undetermined")
    d = np.array([1.0, 1.0, np.sign(np.linalg.det(u @ vt)) or 1.0])
    rotation = (u * d) @ vt
    var_x = float(w @ np.sum(xc**2, axis=1))
    scale = float((sv * d).sum() / var_x) if with_scale else 1.0
    translation = my - scale * rotation @ mx
    residual = scale * x @ rotation.T + translation - y
    rms = float(np.sqrt(w @ np.sum(residual**2, axis=1)))
    return Similarity(rotation, translation, scale, rms)
