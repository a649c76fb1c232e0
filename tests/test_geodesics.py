"""fusereg.geodesics: heat-method distances against exact great-circle distances."""

import numpy as np
import pytest
import trimesh

from fusereg.errors import ShapeError
from fusereg.geodesics import SHARED_SOLVERS, HeatGeodesicSolver, filtered_local_triangulation, geodesic_diameter, geodesic_distances, shared_solver
from fusereg.shapes import PointCloud, TriangleMesh


def _great_circle(points: np.ndarray, source: int) -> np.ndarray:
    u = points / np.linalg.norm(points, axis=1, keepdims=True)
    return np.arccos(np.clip(u @ u[source], -1.0, 1.0))


@pytest.fixture(scope="module")
def fine_sphere():
    m = trimesh.creation.icosphere(subdivisions=5)  # 10242 vertices, radius 1
    return TriangleMesh(m.vertices, m.faces, name="unit_sphere")


@pytest.fixture(scope="module")
def fine_solver(fine_sphere):
    return HeatGeodesicSolver(fine_sphere)


@pytest.mark.parametrize("source", [0, 1234, 9000])
def test_sphere_distances_match_great_circles(fine_sphere, fine_solver, source):
    d = fine_solver.distance(source)
    exact = _great_circle(fine_sphere.vertices, source)
    far = exact > 0.2  # relative error is meaningless right at the source
    rel = np.abs(d[far] - exact[far]) / exact[far]
    assert rel.mean() < 0.02
    assert d[source] == pytest.approx(0.0, abs=1e-6)
    assert (d >= -1e-9).all()


def test_distances_stack_one_column_per_source(fine_sphere, fine_solver):
    sources = [5, 50, 500]
    d = fine_solver.distances(sources)
    assert d.shape == (len(fine_sphere.vertices), 3)
    for k, s in enumerate(sources):
        np.testing.assert_array_equal(d[:, k], fine_solver.distance(s))


def test_distances_are_nearly_symmetric(fine_solver):
    i, j = 17, 4321
    assert fine_solver.distance(i)[j] == pytest.approx(fine_solver.distance(j)[i], rel=0.02)


def test_one_off_function_agrees_with_the_solver(sphere):
    solver = HeatGeodesicSolver(sphere)
    np.testing.assert_allclose(geodesic_distances(sphere, [3, 30]), solver.distances([3, 30]))


def test_distances_scale_with_the_shape(sphere):
    big = TriangleMesh(sphere.vertices * 10.0, sphere.faces)
    np.testing.assert_allclose(HeatGeodesicSolver(big).distance(0), 10.0 * HeatGeodesicSolver(sphere).distance(0), rtol=1e-6, atol=1e-6)


def test_point_cloud_distances_on_a_sphere():
    pts = trimesh.creation.icosphere(subdivisions=4).vertices
    d = HeatGeodesicSolver(PointCloud(pts)).distance(0)
    exact = _great_circle(pts, 0)
    far = exact > 0.2
    assert (np.abs(d[far] - exact[far]) / exact[far]).mean() < 0.03


def test_geodesic_diameter_of_the_unit_sphere(fine_solver):
    assert geodesic_diameter(fine_solver) == pytest.approx(np.pi, rel=0.02)


def test_geodesic_diameter_of_a_capsule():
    # End to end over the surface: two quarter circles of the caps plus the cylinder.
    m = trimesh.creation.capsule(height=3.0, radius=0.5, count=[32, 32])
    solver = HeatGeodesicSolver(TriangleMesh(m.vertices, m.faces))
    assert geodesic_diameter(solver) == pytest.approx(3.0 + np.pi * 0.5, rel=0.03)


def test_source_out_of_range(sphere):
    solver = HeatGeodesicSolver(sphere)
    with pytest.raises(IndexError, match="642"):
        solver.distance(642)
    with pytest.raises(IndexError):
        solver.distance(-1)


def test_unknown_shape_type(sphere):
    class Blob:  # has points, but is neither a TriangleMesh nor a PointCloud
        points = sphere.vertices

    with pytest.raises(TypeError, match="Blob"):
        HeatGeodesicSolver(Blob())


def test_disconnected_mesh_is_refused():
    a = trimesh.creation.icosphere(subdivisions=2)
    b = a.copy()
    b.apply_translation([5.0, 0.0, 0.0])
    both = trimesh.util.concatenate([a, b])
    with pytest.raises(ShapeError, match="2 disconnected pieces"):
        HeatGeodesicSolver(TriangleMesh(both.vertices, both.faces))


# --- point clouds whose surfaces face each other ------------------------------------------------

FOLD_GAP, FOLD_LENGTH, FOLD_WIDTH = 0.01, 0.2, 0.05


def _folded_strip(per_sheet: int, seed: int) -> PointCloud:
    """Two parallel sheets 1 cm apart, joined by a half cylinder along one edge (a "U" in x-z).

    Outward normals: -z under the bottom sheet, +z over the top one, radial on the fold, so the
    sheets' facing points have opposite normals. Points 0 and 1 face each other at x = 0, far
    from the fold; the true geodesic between them runs round it.
    """
    rng = np.random.default_rng(seed)
    r = FOLD_GAP / 2
    n_fold = int(per_sheet * np.pi * r / FOLD_LENGTH)  # the same density on the fold
    bottom, top = (rng.random((per_sheet, 2)) * [FOLD_LENGTH, FOLD_WIDTH] for _ in range(2))
    angle, y = (rng.random(n_fold) * s for s in (np.pi, FOLD_WIDTH))
    points = np.vstack(
        [
            [[0.0, FOLD_WIDTH / 2, 0.0], [0.0, FOLD_WIDTH / 2, FOLD_GAP]],
            np.column_stack([bottom, np.zeros(per_sheet)]),
            np.column_stack([top, np.full(per_sheet, FOLD_GAP)]),
            np.column_stack([FOLD_LENGTH + r * np.sin(angle), y, r - r * np.cos(angle)]),
        ]
    )
    normals = np.vstack(
        [
            [[0.0, 0.0, -1.0], [0.0, 0.0, 1.0]],
            np.tile([0.0, 0.0, -1.0], (per_sheet, 1)),
            np.tile([0.0, 0.0, 1.0], (per_sheet, 1)),
            np.column_stack([np.sin(angle), np.zeros(n_fold), -np.cos(angle)]),
        ]
    )
    return PointCloud(points, normals, name="folded_strip")


ROUND_THE_FOLD = 2 * FOLD_LENGTH + np.pi * FOLD_GAP / 2  # 0.4157 m


@pytest.mark.parametrize("seed", range(4))
def test_normal_filter_stops_geodesics_jumping_between_facing_sheets(seed):
    strip = _folded_strip(600, seed)
    jumped = HeatGeodesicSolver(strip, cloud_normal_angle=180.0).distance(0)[1]
    assert jumped < 0.2 * ROUND_THE_FOLD  # the cloud solver joins the sheets across the gap
    filtered = HeatGeodesicSolver(strip, cloud_normal_angle=90.0).distance(0)[1]
    assert filtered == pytest.approx(ROUND_THE_FOLD, rel=0.1)


@pytest.mark.parametrize("seed", range(4))
def test_filtered_local_triangulation_is_a_valid_mesh_on_every_point(seed):
    strip = _folded_strip(600, seed)
    faces = filtered_local_triangulation(strip.points, strip.normals, 90.0)
    n = len(strip.points)
    assert faces.ndim == 2 and faces.shape[1] == 3 and len(faces) > n
    assert np.issubdtype(faces.dtype, np.integer)
    assert faces.min() >= 0 and faces.max() < n
    assert (faces[:, 0] != faces[:, 1]).all() and (faces[:, 1] != faces[:, 2]).all() and (faces[:, 0] != faces[:, 2]).all()
    np.testing.assert_array_equal(np.unique(faces), np.arange(n))
    # No triangle joins the sheets: every corner pair agrees within 90 degrees.
    nrm = strip.normals[faces]
    for i, j in ((0, 1), (1, 2), (0, 2)):
        assert (np.einsum("fd,fd->f", nrm[:, i], nrm[:, j]) >= -1e-9).all()
    # One piece, as the heat method needs.
    TriangleMesh(strip.points, faces, name="filtered")  # valid shape
    HeatGeodesicSolver(TriangleMesh(strip.points, faces))  # refuses disconnected meshes


def test_filter_off_keeps_every_local_triangle():
    strip = _folded_strip(300, 0)
    all_faces = filtered_local_triangulation(strip.points, strip.normals, 180.0)
    assert len(all_faces) > len(filtered_local_triangulation(strip.points, strip.normals, 90.0))


def test_cloud_without_normals_ignores_the_normal_filter():
    strip = _folded_strip(600, 0)
    bare = PointCloud(strip.points, name="bare")
    d90 = HeatGeodesicSolver(bare, cloud_normal_angle=90.0).distance(0)
    np.testing.assert_array_equal(d90, HeatGeodesicSolver(bare).distance(0))
    assert d90[1] < 0.2 * ROUND_THE_FOLD


def test_shared_solver_factorizes_a_shape_once(sphere):
    # Landmark detection and the embedding ask for the same shape's solver one after the other.
    first = shared_solver(sphere, 1.0)
    assert shared_solver(TriangleMesh(sphere.vertices.copy(), sphere.faces.copy(), "same"), 1.0) is first
    assert shared_solver(sphere, 2.0) is not first  # other settings
    moved = TriangleMesh(sphere.vertices * 1.01, sphere.faces)
    assert shared_solver(moved, 1.0) is not first  # another shape
    np.testing.assert_array_equal(first.distance(0), HeatGeodesicSolver(sphere, 1.0).distance(0))


def test_shared_solver_keeps_only_the_last_few(sphere):
    solvers = [shared_solver(TriangleMesh(sphere.vertices * (1 + 0.1 * k), sphere.faces), 1.0) for k in range(SHARED_SOLVERS + 1)]
    assert shared_solver(TriangleMesh(sphere.vertices * (1 + 0.1 * SHARED_SOLVERS), sphere.faces), 1.0) is solvers[-1]
    assert shared_solver(TriangleMesh(sphere.vertices * 1.0, sphere.faces), 1.0) is not solvers[0]  # the oldest was let go


def test_pieces_a_gap_cuts_apart_are_joined_across_it():
    # Two flat patches 10 cm apart (a one-view scan's head beyond the shadow under its chin):
    # joined, the distance from one patch across to the other is its way to the gap plus the gap,
    # not an arbitrary offset of the far piece.
    from fusereg.geodesics import join_pieces
    from fusereg.geometry.topology import components

    rng = np.random.default_rng(0)
    near = np.column_stack([rng.uniform(0, 0.3, 800), rng.uniform(0, 0.3, 800), np.zeros(800)])
    far = near + [0.4, 0.0, 0.0]
    points = np.vstack([near, far])
    normals = np.tile([0.0, 0.0, 1.0], (len(points), 1))
    faces = filtered_local_triangulation(points, normals, 90.0)
    assert len(np.unique(components(faces, len(points)))) == 1
    d = HeatGeodesicSolver(TriangleMesh(points, faces)).distance(int(np.argmin(near[:, 0])))
    right_edge = np.argmax(far[:, 0]) + len(near)
    assert d[right_edge] == pytest.approx(0.7, abs=0.07)  # across the patch, the 10 cm gap, the other patch
    # Already one piece: unchanged.
    assert join_pieces(near, faces[(faces < len(near)).all(axis=1)]).shape[0] == int((faces < len(near)).all(axis=1).sum())
