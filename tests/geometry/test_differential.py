"""fusereg.geometry.differential: outward normals and tangent gradients on meshes and clouds."""

import numpy as np
import pytest
import trimesh
from scipy.spatial import Delaunay

from fusereg.geometry.differential import field_gradients, outward_normals
from fusereg.shapes import PointCloud, TriangleMesh


def _radial(points):
    return points / np.linalg.norm(points, axis=1, keepdims=True)


@pytest.mark.parametrize("flip", [False, True])
def test_closed_mesh_normals_point_outward_whatever_the_winding(sphere, flip):
    mesh = TriangleMesh(sphere.vertices, sphere.faces[:, ::-1] if flip else sphere.faces)
    n = outward_normals(mesh)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-9)
    assert (np.einsum("ij,ij->i", n, _radial(sphere.vertices)) > 0.99).all()


def test_open_mesh_normals_face_away_from_the_centroid():
    m = trimesh.creation.icosphere(subdivisions=3)
    keep = m.vertices[m.faces].mean(axis=1)[:, 2] > 0.2  # a cap: open
    cap = trimesh.Trimesh(m.vertices, m.faces[keep][:, ::-1], process=False)
    cap.remove_unreferenced_vertices()
    n = outward_normals(TriangleMesh(cap.vertices, cap.faces))
    assert (np.einsum("ij,ij->i", n, _radial(cap.vertices)) > 0.95).all()


def test_cloud_normals_point_outward():
    pts = trimesh.creation.icosphere(subdivisions=3).vertices * [1.0, 0.8, 1.5]
    n = outward_normals(PointCloud(pts))
    dots = np.einsum("ij,ij->i", n, _radial(pts))
    assert (dots > 0.5).mean() > 0.98


def test_given_cloud_normals_are_used():
    pts = trimesh.creation.icosphere(subdivisions=2).vertices
    n = outward_normals(PointCloud(pts, normals=3.0 * pts))
    np.testing.assert_allclose(n, _radial(pts), atol=1e-9)


def test_gradient_of_a_linear_field_on_a_plane_is_exact():
    rng = np.random.default_rng(0)
    xy = rng.uniform(-1, 1, size=(300, 2))
    tri = trimesh.Trimesh(np.column_stack([xy, np.zeros(300)]), Delaunay(xy).simplices, process=False)
    mesh = TriangleMesh(tri.vertices, tri.faces)
    a = np.array([[0.7, -2.0, 5.0], [1.5, 0.3, -1.0]])  # two fields; the z part is normal
    g = field_gradients(mesh, mesh.vertices @ a.T)
    assert g.shape == (300, 2, 3)
    expected = np.broadcast_to(a * [1.0, 1.0, 0.0], g.shape)
    np.testing.assert_allclose(g, expected, atol=1e-9)


def test_gradient_on_a_sphere_is_the_tangent_projection(sphere):
    v = sphere.vertices
    e_z = np.array([0.0, 0.0, 1.0])
    g = field_gradients(sphere, v[:, 2:3])[:, 0]
    u = _radial(v)
    expected = e_z - (u @ e_z)[:, None] * u
    assert np.abs(g - expected).max() < 0.05


def test_cloud_gradient_approximates_the_tangent_projection():
    pts = trimesh.creation.icosphere(subdivisions=3).vertices
    cloud = PointCloud(pts)
    g = field_gradients(cloud, pts[:, :1])[:, 0]
    u = _radial(pts)
    expected = np.array([1.0, 0.0, 0.0]) - u[:, :1] * u
    assert np.median(np.linalg.norm(g - expected, axis=1)) < 0.05
    # in the estimated tangent plane by construction
    assert np.abs(np.einsum("ij,ij->i", g, outward_normals(cloud))).max() < 1e-9
