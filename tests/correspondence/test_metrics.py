"""fusereg.correspondence.metrics: errors, coverage and Dirichlet energy against brute force and known maps."""

import numpy as np
import pytest
from scipy.spatial.distance import pdist

from fusereg.correspondence.metrics import (
    GeodesicDistanceTable,
    coverage,
    dirichlet_energy,
    euclidean_errors,
    geodesic_errors,
    max_pairwise_distance,
    shape_edges,
)
from fusereg.geodesics import HeatGeodesicSolver, geodesic_diameter
from fusereg.shapes import PointCloud, TriangleMesh


class CountingSolver(HeatGeodesicSolver):
    """The real solver, counting its distance solves."""

    def __init__(self, *args, **kw):
        super().__init__(*args, **kw)
        self.solves = 0

    def distance(self, source):
        self.solves += 1
        return super().distance(source)


@pytest.fixture(scope="module")
def sphere_solver(sphere):
    return HeatGeodesicSolver(sphere)


@pytest.fixture(scope="module")
def sphere_distance_matrix(sphere_solver):
    return sphere_solver.distances(np.arange(sphere_solver.n))  # (N, N), column j from j


# --- Euclidean ---------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", range(4))
def test_max_pairwise_distance_is_the_brute_force_maximum(seed):
    rng = np.random.default_rng(seed)
    pts = rng.normal(size=(500, 3)) * [1.0, 3.0, 0.5]
    assert max_pairwise_distance(pts) == pytest.approx(pdist(pts).max(), rel=1e-12)


def test_max_pairwise_distance_on_degenerate_input():
    rng = np.random.default_rng(0)
    flat = np.column_stack([rng.normal(size=(100, 2)), np.zeros(100)])  # coplanar: no 3-D hull
    assert max_pairwise_distance(flat) == pytest.approx(pdist(flat).max())
    line = np.outer(np.linspace(-1, 2, 30), [1.0, 2.0, 2.0])
    assert max_pairwise_distance(line) == pytest.approx(9.0)
    assert max_pairwise_distance(np.array([[0.0, 0, 0], [3.0, 4.0, 0]])) == pytest.approx(5.0)
    assert max_pairwise_distance(np.zeros((1, 3))) == 0.0


def test_euclidean_errors(sphere):
    y = sphere.vertices
    n = len(y)
    np.testing.assert_array_equal(euclidean_errors(np.arange(n), np.arange(n), y), 0.0)
    pred, gt = np.array([0, 5, 7]), np.array([1, 5, 9])
    d_e = max_pairwise_distance(y)
    assert d_e == pytest.approx(2.0, rel=0.01)
    expected = np.linalg.norm(y[pred] - y[gt], axis=1) / d_e
    np.testing.assert_allclose(euclidean_errors(pred, gt, y), expected)
    np.testing.assert_allclose(euclidean_errors(pred, gt, y, normalizer=1.0), expected * d_e)


def test_antipodal_map_has_error_one(sphere):
    y = sphere.vertices
    antipode = np.argmin(y @ y.T, axis=1)
    np.testing.assert_allclose(euclidean_errors(antipode, np.arange(len(y)), y, normalizer=2.0), 1.0, atol=1e-9)


# --- geodesic ----------------------------------------------------------------------------------


def test_geodesic_errors_zero_for_the_identity(sphere_solver):
    table = GeodesicDistanceTable(sphere_solver)
    ids = np.arange(0, 642, 7)
    np.testing.assert_allclose(geodesic_errors(ids, ids, table, np.pi), 0.0, atol=1e-6)


def test_geodesic_errors_against_the_full_matrix(sphere_solver, sphere_distance_matrix):
    rng = np.random.default_rng(0)
    gt = rng.permutation(642)  # 642 distinct rows: more than one block of 512
    pred = rng.integers(0, 642, size=642)
    diam = geodesic_diameter(sphere_solver)
    err = geodesic_errors(pred, gt, GeodesicDistanceTable(sphere_solver), diam)
    expected = sphere_distance_matrix[pred, gt] / diam  # distance at pred from source gt
    np.testing.assert_allclose(err, expected, rtol=1e-5, atol=1e-6)
    assert (err[pred != gt] > 0).all()


def test_wrong_matches_cost_their_geodesic_distance(sphere):
    v = sphere.vertices
    gt = np.arange(0, 600, 10)
    # each prediction is the vertex farthest from the truth (its antipode): error ~ pi / pi
    pred = np.argmin(v[gt] @ v.T, axis=1)
    err = geodesic_errors(pred, gt, GeodesicDistanceTable(HeatGeodesicSolver(sphere)), np.pi)
    np.testing.assert_allclose(err, 1.0, atol=0.03)


def test_distance_table_solves_each_source_once(sphere):
    solver = CountingSolver(sphere)
    table = GeodesicDistanceTable(solver)
    rows = table.rows(np.array([3, 8, 3]))
    assert rows.shape == (3, 642) and rows.dtype == np.float32 and solver.solves == 2
    np.testing.assert_array_equal(rows[0], rows[2])
    table.rows(np.array([8, 3]))
    assert solver.solves == 2
    geodesic_errors(np.array([1, 2]), np.array([3, 8]), table, 1.0)
    assert solver.solves == 2


# --- coverage ----------------------------------------------------------------------------------


def test_coverage():
    assert coverage(np.arange(10), 10) == 1.0
    assert coverage(np.zeros(10, dtype=int), 10) == 0.1
    assert coverage(np.array([0, 1, 1, 2]), 8) == pytest.approx(3 / 8)


# --- Dirichlet energy --------------------------------------------------------------------------


def test_shape_edges_of_a_mesh(sphere):
    e = shape_edges(sphere)
    assert e.shape == (3 * len(sphere.faces) // 2, 2)  # closed triangle mesh: E = 3F / 2
    assert (e[:, 0] < e[:, 1]).all()
    assert len(np.unique(e, axis=0)) == len(e)


def test_shape_edges_of_a_cloud(sphere):
    cloud = PointCloud(sphere.vertices)
    e = shape_edges(cloud, k=6)
    assert (e[:, 0] < e[:, 1]).all() and len(np.unique(e, axis=0)) == len(e)
    degree = np.bincount(e.ravel(), minlength=len(sphere.vertices))
    assert degree.min() >= 6


def test_identity_map_has_energy_one(sphere):
    n = len(sphere.vertices)
    assert dirichlet_energy(np.arange(n), sphere, sphere.vertices) == pytest.approx(1.0)
    cloud = PointCloud(sphere.vertices)
    assert dirichlet_energy(np.arange(n), cloud, cloud.points) == pytest.approx(1.0)


def test_energy_scales_with_stretch_and_grows_with_noise(sphere):
    n = len(sphere.vertices)
    assert dirichlet_energy(np.arange(n), sphere, 2.0 * sphere.vertices) == pytest.approx(4.0)
    scrambled = np.random.default_rng(0).permutation(n)
    assert dirichlet_energy(scrambled, sphere, sphere.vertices) > 20.0


def test_energy_with_given_edges(sphere):
    n = len(sphere.vertices)
    edges = shape_edges(sphere)
    pred = np.random.default_rng(1).permutation(n)
    assert dirichlet_energy(pred, sphere, sphere.vertices, edges) == dirichlet_energy(pred, sphere, sphere.vertices)
    # between two shapes: mapping a mesh onto a scaled copy of itself
    big = TriangleMesh(sphere.vertices * 3.0, sphere.faces)
    assert dirichlet_energy(np.arange(n), sphere, big.vertices, edges) == pytest.approx(9.0)


def test_max_pairwise_distance_of_points_all_on_a_sphere():
    # Every point of a sphere is a hull vertex: 30k of them raised ValueError (a bug's traceback).
    pts = np.random.default_rng(0).normal(size=(30000, 3))
    pts /= np.linalg.norm(pts, axis=1, keepdims=True)
    d = max_pairwise_distance(pts)
    assert 1.99 < d <= 2.0 + 1e-12
