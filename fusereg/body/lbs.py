"""Linear blend skinning, the one place it is written: for the body models' forward pass (torch,
differentiable) and for re-posing scans (numpy).

A point with skinning weights ``w`` (J,) (non-negative, summing to 1) moves by the blend of its
bones' transforms, ``x' = (sum_j w_j T_j) x``, with ``T_j`` (4, 4) carrying a rest-pose point of
bone j to its posed place. :func:`skin` and :func:`blend_transforms` take numpy arrays or torch
tensors (all of one kind) and return the same kind; :func:`unskin` and :func:`transfer_weights`
are numpy.
"""

from __future__ import annotations

import numpy as np

from fusereg.errors import FuseregError
from fusereg.shapes import blend
from fusereg.tolerances import DIRECTION

__all__ = ["blend_transforms", "skin", "unskin", "transfer_weights"]


def _einsum(array):
    """np.einsum for numpy arrays, torch.einsum for torch tensors."""
    if isinstance(array, np.ndarray):
        return np.einsum
    import torch  # lazy: only a tensor brings it here

    return torch.einsum


def blend_transforms(weights, transforms):
    """(P, 4, 4) each point's blended transform: (P, J) weights, (J, 4, 4) transforms."""
    return _einsum(weights)("pj,jab->pab", weights, transforms)


def skin(points, weights, transforms):
    """Linear blend skinning of rest-pose points: (P, 3), (P, J), (J, 4, 4) -> (P, 3), numpy or
    torch. Torch weights may be a sparse CSR tensor: a vertex has a handful of bones, and the
    sparse product (only the transforms' top three rows) made a fit's skinning 2.5x quicker."""
    if getattr(weights, "layout", None) is not None and str(weights.layout) == "torch.sparse_csr":
        m = (weights @ transforms[:, :3, :].reshape(len(transforms), 12)).reshape(-1, 3, 4)
        return (m[:, :, :3] @ points[:, :, None])[:, :, 0] + m[:, :, 3]
    m = blend_transforms(weights, transforms)
    return _einsum(points)("pab,pb->pa", m[:, :3, :3], points) + m[:, :3, 3]


def unskin(points: np.ndarray, weights: np.ndarray, transforms: np.ndarray) -> np.ndarray:
    """Inverse of :func:`skin` with the same weights and transforms: posed points -> rest pose.

    Raises FuseregError where a point's blended transform is singular (weights that blend
    opposite rotations), which a real skeleton's neighbouring bones do not produce.
    """
    m = blend_transforms(weights, transforms)
    a = m[:, :3, :3]
    if np.any(np.abs(np.linalg.det(a)) < DIRECTION):
        raise FuseregError("unskin: a blended skinning transform is singular; cannot undo the pose")
    return np.linalg.solve(a, (points - m[:, :3, 3])[..., None])[..., 0]


def transfer_weights(weights: np.ndarray, faces: np.ndarray, triangle: np.ndarray, barycentric: np.ndarray) -> np.ndarray:
    """(P, J) skinning weights of surface points (triangle (P,), barycentric (P, 3)), blended
    from their triangle's corner weights ``weights`` (N, J)."""
    return blend(weights, faces[triangle], barycentric)
