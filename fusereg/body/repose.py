"""Re-pose a scan with its fitted body: the scan keeps its own detail, the body lends its skeleton.

Every scan point x has a template surface point p (triangle and barycentric coordinates, from
:mod:`fusereg.correspondence.template`), and so skinning weights w(p), the barycentric blend of the model's
per-vertex weights (the skinning itself: :mod:`fusereg.body.lbs`). Two ways to move the scan
from the fitted pose to a target pose:

``lbs`` (inverse then forward linear blend skinning)
    c = (sum_j w_j T_j)^-1 x                      the scan point in the rest pose (canonical)
    x' = (sum_j w_j T'_j) (c + r'(p) - r(p))       posed again with the target transforms T'
  with T, T' the fitted and target bone transforms and r, r' the rest-pose model points under the
  fitted and target poses (they differ only by pose correctives, SMPL-X's; Anny has none).
  A point's offset from the model surface turns with its bones.

``offsets`` (the paper's simpler variant)
    x' = m'(p) + s' R' (s R)^-1 (x - m(p))
  with m, m' the model's surface point in the fitted and target poses: each point is translated
  by the motion of its template point, so its offset from the body keeps its orientation (a
  sleeve on a bent arm stays as it was while the arm straightens); only the change of global
  frame (rotation R -> R', scale s -> s') turns it.

The target body keeps the fitted shape and scale, without the global rotation and translation: a
re-posed scan sits in the model's own frame (Anny: z up, facing -y), like the model's rest body.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from fusereg.body.lbs import skin, transfer_weights, unskin
from fusereg.body.model import BodyOutput, BodyParams, ParametricBody
from fusereg.errors import FuseregError
from fusereg.shapes import surface_points

__all__ = ["Reposed", "repose_scan", "target_params", "REPOSE_METHODS"]

REPOSE_METHODS = ("lbs", "offsets")


def target_params(fitted: BodyParams, pose: np.ndarray) -> BodyParams:
    """The fitted body (shape, scale) in ``pose``, in the model's frame (module doc)."""
    return fitted.replace(pose=np.asarray(pose, dtype=np.float64), rotation=np.zeros(3), translation=np.zeros(3))


@dataclasses.dataclass(frozen=True, eq=False)
class Reposed:
    """A re-posed scan.

    Attributes:
        points: (P, 3) the scan points in the target pose.
        method: "lbs" or "offsets".
        target: the target body's parameters.
        body: the target body (its vertices, transforms, ...).
    """

    points: np.ndarray
    method: str
    target: BodyParams
    body: BodyOutput


def repose_scan(
    body: ParametricBody,
    fitted: BodyParams,
    points: np.ndarray,
    triangle: np.ndarray,
    barycentric: np.ndarray,
    pose: np.ndarray,
    method: str = "lbs",
) -> Reposed:
    """Move scan ``points`` (in the fitted body's pose) into ``pose`` (module doc).

    Args:
        body: the body model; ``fitted`` its fitted parameters.
        points: (P, 3) scan points; ``triangle`` (P,) and ``barycentric`` (P, 3) their template points.
        pose: (J, 3) target pose (e.g. ``body.named_pose("T")``).
        method: "lbs" or "offsets".
    """
    if method not in REPOSE_METHODS:
        raise FuseregError(f"unknown re-posing method {method!r}; allowed: {list(REPOSE_METHODS)}")
    x = np.asarray(points, dtype=np.float64)
    tri = np.asarray(triangle, dtype=np.int64)
    bary = np.asarray(barycentric, dtype=np.float64)
    if x.shape != (len(tri), 3) or bary.shape != (len(tri), 3):
        raise FuseregError(f"repose: {x.shape} points, {tri.shape} triangles and {bary.shape} barycentric coordinates do not match")
    target = target_params(body.check_params(fitted), pose)
    now, then = body.forward(fitted), body.forward(target)
    if method == "offsets":
        from scipy.spatial.transform import Rotation

        # Each point keeps its offset from its body point; only the global similarity between
        # the fitted and the target frames turns and scales it (no per-bone rotation).
        m_now = surface_points(now.vertices, body.faces, tri, bary)
        m_then = surface_points(then.vertices, body.faces, tri, bary)
        turn = Rotation.from_rotvec(target.rotation).as_matrix() @ Rotation.from_rotvec(fitted.rotation).as_matrix().T
        moved = m_then + (target.scale / fitted.scale) * (x - m_now) @ turn.T
    else:
        w = transfer_weights(body.weights, body.faces, tri, bary)
        correctives = surface_points(then.rest_vertices, body.faces, tri, bary) - surface_points(now.rest_vertices, body.faces, tri, bary)
        moved = skin(unskin(x, w, now.transforms) + correctives, w, then.transforms)
    return Reposed(moved, method, target, then)
