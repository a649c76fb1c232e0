"""Heat-method geodesics through tet meshes: the operators, and distances against exact ones in a
ball (straight lines) and in an L-shaped block (paths bent round the inner corner)."""

from __future__ import annotations

import numpy as np
import pytest

from fusereg.errors import ShapeError
from fusereg.volume.geodesics import TetHeatGeodesicSolver, cotan_laplacian, lumped_mass, tet_gradient
from fusereg.volume.tetmesh import TetMesh

# --- operators ---------------------------------------------------------------------------------


def test_the_laplacian_is_symmetric_negative_semidefinite_with_constants_as_kernel(cube):
    lap = cotan_laplacian(cube.vertices, cube.tets)
    dense = lap.toarray()
    assert np.abs(dense - dense.T).max() < 1e-12
    assert np.abs(dense @ np.ones(len(dense))).max() < 1e-12
    eig = np.linalg.eigvalsh(dense)
    assert eig.max() < 1e-10 * abs(eig.min())
    assert (eig > -1e-10 * abs(eig.min())).sum() == 1  # one connected piece: one zero eigenvalue


def test_the_laplacian_of_a_linear_field_vanishes_inside(cube):
    # Linear elements reproduce linear fields, whose Laplacian is 0: at interior vertices exactly.
    field = cube.vertices @ [1.0, -2.0, 0.5]
    interior = np.setdiff1d(np.arange(len(cube.vertices)), cube.boundary_vertices)
    assert np.abs(cotan_laplacian(cube.vertices, cube.tets) @ field)[interior].max() < 1e-12


def test_gradients_of_linear_fields_are_exact_and_mass_sums_to_the_volume(cube):
    grad = tet_gradient(cube.vertices, cube.tets) @ (cube.vertices @ [1.0, -2.0, 0.5] + 4)
    assert np.allclose(grad.reshape(-1, 3), [1.0, -2.0, 0.5])
    mass = lumped_mass(cube.vertices, cube.tets)
    assert (mass > 0).all() and mass.sum() == pytest.approx(1.0)


# --- distances ---------------------------------------------------------------------------------


def test_distances_in_a_ball_are_close_to_straight_lines(ball):
    solver = TetHeatGeodesicSolver(ball)
    b = ball.boundary_vertices
    source = b[np.argmax(ball.vertices[b, 2])]  # the north pole
    d = solver.distance(source)
    true = np.linalg.norm(ball.vertices - ball.vertices[source], axis=1)
    far = true > 0.2  # the heat method smooths the cone at the source: relative errors blow up there
    rel = np.abs(d - true)[far] / true[far]
    # Measured with fTetWild's ~1400 vertices (edge_length_fac 0.05), three runs: mean 0.051, max 0.25-0.27.
    assert rel.mean() < 0.08
    assert d[source] == 0 and (d >= -1e-9).all()


def test_depth_below_the_surface_of_a_ball(ball):
    depth = TetHeatGeodesicSolver(ball).boundary_depth()
    true = np.clip(1 - np.linalg.norm(ball.vertices, axis=1), 0, None)
    assert (depth >= 0).all() and np.abs(depth[ball.boundary_vertices]).max() < 0.06
    # Measured: mean error 0.006, largest 0.051 (radius 1); the deepest vertex is the centre.
    assert np.abs(depth - true).mean() < 0.015 and np.abs(depth - true).max() < 0.08
    assert np.linalg.norm(ball.vertices[np.argmax(depth)]) < 0.15


def _l_block_truth(v: np.ndarray, source: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(exact geodesic distance, whether the straight line is blocked) from ``source`` in the L
    block. The block is an L-shaped plane region times a z interval, so the distance is
    hypot(distance in the plane, z difference); in the plane, a point the removed quarter hides
    from the source is reached via the inner corner (1, 1)."""
    s = source[:2]
    steps = np.linspace(0, 1, 401)[:, None, None]
    segment = s + (v[None, :, :2] - s) * steps
    blocked = ((segment[..., 0] > 1 + 1e-9) & (segment[..., 1] > 1 + 1e-9)).any(axis=0)
    bent = np.linalg.norm(s - 1) + np.linalg.norm(v[:, :2] - 1, axis=1)
    planar = np.where(blocked, bent, np.linalg.norm(v[:, :2] - s, axis=1))
    return np.hypot(planar, v[:, 2] - source[2]), blocked


def test_distances_in_an_l_block_bend_round_the_inner_corner(l_block):
    v = l_block.vertices
    source = int(np.argmin(np.linalg.norm(v - [2.0, 0.5, 0.25], axis=1)))  # middle of the end face x = 2
    d = TetHeatGeodesicSolver(l_block).distance(source)
    true, blocked = _l_block_truth(v, v[source])
    straight = np.linalg.norm(v - v[source], axis=1)
    behind = blocked & (true > 1.15 * straight)  # well behind the corner: the detour is > 15%
    assert behind.sum() > 20
    # The heat distance takes the detour, not the straight line through the missing quarter.
    assert (d[behind] > 1.12 * straight[behind]).all()
    detour = (d - straight)[behind] / (true - straight)[behind]
    assert detour.min() > 0.8
    # Measured on 2046 vertices (cells of 0.1): mean error 0.058, max 0.074 behind the corner;
    # mean 0.046 over all vertices farther than 0.3.
    rel = np.abs(d - true)[behind] / true[behind]
    assert rel.mean() < 0.09 and rel.max() < 0.12
    far = true > 0.3
    assert (np.abs(d - true)[far] / true[far]).mean() < 0.07


def test_several_sources_give_one_column_each(l_block):
    solver = TetHeatGeodesicSolver(l_block)
    sources = [0, 100, 1500]
    d = solver.distances(sources)
    assert d.shape == (len(l_block.vertices), 3)
    assert np.allclose(d[:, 1], solver.distance(100))
    assert np.allclose(d[sources, [0, 1, 2]], 0)


def test_distance_to_a_face_from_one_solve(l_block):
    # Every point of the L block sees the face x = 0 straight ahead: the distance to it is x.
    face = np.flatnonzero(l_block.vertices[:, 0] < 1e-9)
    d = TetHeatGeodesicSolver(l_block).distance_to_set(face)
    err = np.abs(d - l_block.vertices[:, 0])
    # Measured: mean 0.006, largest 0.032 (cells of 0.1, block 2 long).
    assert err.mean() < 0.012 and err.max() < 0.06
    assert (d >= 0).all()


def test_bad_sources_and_meshes_are_refused(cube):
    solver = TetHeatGeodesicSolver(cube)
    with pytest.raises(IndexError, match="out of range"):
        solver.distance(len(cube.vertices))
    with pytest.raises(ValueError, match="no source"):
        solver.distance_to_set([])
    with pytest.raises(ValueError, match="t_coef"):
        TetHeatGeodesicSolver(cube, t_coef=0)
    with pytest.raises(TypeError, match="needs a TetMesh"):
        TetHeatGeodesicSolver(cube.vertices)
    two = TetMesh(np.vstack([cube.vertices, cube.vertices + 5]), np.vstack([cube.tets, cube.tets + len(cube.vertices)]))
    with pytest.raises(ShapeError, match="2 disconnected pieces"):
        TetHeatGeodesicSolver(two)
    loose = TetMesh(np.vstack([cube.vertices, [[3.0, 3, 3]]]), cube.tets)
    with pytest.raises(ShapeError, match="1 vertices are in no tet"):
        TetHeatGeodesicSolver(loose)
