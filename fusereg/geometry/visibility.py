"""What a one-view scan saw: its viewing direction, and which parts of a surface face it unhidden.

A depth camera (Kinect, a phone, one photogrammetry pass) sees the body from one side, and its
points' outward normals all face the camera: :func:`one_view_direction` tells such a scan from
one taken all round by the share of its normals within 90 degrees of their mean
(:data:`ONE_VIEW_SHARE`; 0.47-0.61 on the benchmarks' body-scanner scans and meshes, 1.0 on the
depth camera's), and takes that mean as the direction towards the camera.

:func:`visible_vertices` is an orthographic visibility test along that direction: a vertex is
visible when it faces the camera within ``max_angle_deg`` and a ray cast back from the camera's
side reaches it first. A real camera is a pinhole a few metres away, so the test is
approximate: parallax moves a part 30 cm in front of another by about 6 cm at 2.5 m, and faces
at grazing angles are left out for the same reason (a sensor loses them first anyway).
"""

from __future__ import annotations

import numpy as np

from fusereg.geometry.differential import unit, vertex_normals
from fusereg.tolerances import DIRECTION

__all__ = ["ONE_VIEW_SHARE", "facing_share", "one_view_direction", "visible_vertices"]

#: A scan with more of its outward normals within 90 degrees of their mean is seen from one side.
ONE_VIEW_SHARE = 0.85


def facing_share(normals: np.ndarray) -> tuple[float, np.ndarray | None]:
    """(share of ``normals`` (N, 3) within 90 degrees of their mean, the mean's unit direction);
    (0.5, None) when the normals cancel out."""
    n = unit(np.asarray(normals, dtype=np.float64))
    mean = n.mean(axis=0)
    length = float(np.linalg.norm(mean))
    if not length > DIRECTION:
        return 0.5, None
    direction = mean / length
    return float(np.mean(n @ direction > 0)), direction


def one_view_direction(normals: np.ndarray, share: float = ONE_VIEW_SHARE) -> np.ndarray | None:
    """The unit direction towards the camera of a scan seen from one side (module doc), or None
    for a scan whose normals face every way (a body scanner's, a closed mesh)."""
    facing, direction = facing_share(normals)
    return direction if direction is not None and facing > share else None


def visible_vertices(vertices: np.ndarray, faces: np.ndarray, direction: np.ndarray, max_angle_deg: float = 75.0, tolerance: float = 0.01) -> np.ndarray:
    """(V,) bool: the vertices of a closed surface that a camera far along ``direction`` sees
    (module doc): the vertex normal within ``max_angle_deg`` of ``direction``, and a ray cast
    from beyond the surface towards the vertex meeting nothing more than ``tolerance`` m before it."""
    import open3d as o3d

    v = np.asarray(vertices, dtype=np.float64)
    d = unit(np.asarray(direction, dtype=np.float64).ravel())
    facing = vertex_normals(v, faces) @ d > np.cos(np.radians(max_angle_deg))
    out = np.zeros(len(v), bool)
    if not facing.any():
        return out
    reach = float(np.ptp(v, axis=0).max()) + 1.0
    ids = np.flatnonzero(facing)
    origins = v[ids] + reach * d
    rays = np.hstack([origins, np.broadcast_to(-d, origins.shape)]).astype(np.float32)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(np.asarray(faces, dtype=np.uint32)))
    t_hit = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    out[ids] = t_hit > reach - tolerance
    return out
