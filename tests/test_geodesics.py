"""fusereg.geodesics: heat-method distances against exact great-circle distances."""

import numpy as np
import pytest
import trimesh

from fusereg.errors import ShapeError
from fusereg.geodesics import HeatGeodesicSolver, geodesic_diameter, geodesic_distances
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
