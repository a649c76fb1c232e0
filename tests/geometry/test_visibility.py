"""fusereg.geometry.visibility: a one-view scan's direction, and what a camera along it sees."""

from __future__ import annotations

import numpy as np
import trimesh

from fusereg.geometry.visibility import facing_share, one_view_direction, visible_vertices


def _sphere(centre=(0.0, 0.0, 0.0), radius=0.2):
    m = trimesh.creation.icosphere(subdivisions=3, radius=radius)
    return np.asarray(m.vertices) + centre, np.asarray(m.faces)


def test_a_camera_sees_the_hemisphere_facing_it_and_not_what_is_hidden():
    v, f = _sphere()
    seen = visible_vertices(v, f, np.array([0.0, 0.0, 1.0]))
    normal_z = v[:, 2] / 0.2
    assert seen[normal_z > 0.4].all() and not seen[normal_z < 0.2].any()  # 75 degrees: cos 0.26
    # A second ball behind the first along the view: its middle is hidden, its rim is not.
    v2, f2 = _sphere(centre=(0.0, 0.0, -1.0))
    both = np.vstack([v, v2])
    seen = visible_vertices(both, np.vstack([f, f2 + len(v)]), np.array([0.0, 0.0, 1.0]))
    behind = seen[len(v) :]
    axis = np.linalg.norm(v2[:, :2], axis=1)
    assert not behind[(axis < 0.15) & (v2[:, 2] > -1.0)].any()
    assert seen[: len(v)][normal_z > 0.4].all()


def test_one_view_direction_tells_a_one_sided_scan_from_an_all_round_one():
    rng = np.random.default_rng(0)
    n = rng.normal(size=(5000, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    assert one_view_direction(n) is None and 0.4 < facing_share(n)[0] < 0.6
    front = n[n[:, 0] > 0.1]  # all facing +x
    d = one_view_direction(front)
    assert d is not None and d[0] > 0.95
    assert one_view_direction(np.zeros((4, 3))) is None
