"""fusereg.scan.cleanup.clean_mesh: a clean mesh stays a mesh; a mesh that fails a test is cleaned as a cloud."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from fusereg.errors import ConfigError, ShapeError
from fusereg.scan.cleanup import CleanupConfig, clean_mesh
from fusereg.shapes import PointCloud, TriangleMesh


def _body(subdivisions: int = 4) -> TriangleMesh:
    """A closed ellipsoid 1.7 m tall (2562 vertices at 4 subdivisions), in metres."""
    m = trimesh.creation.icosphere(subdivisions=subdivisions)
    return TriangleMesh(m.vertices * [0.25, 0.15, 0.85] + [0, 0, 0.85], m.faces, name="body")


def _with(mesh: TriangleMesh, other: trimesh.Trimesh) -> TriangleMesh:
    n = len(mesh.vertices)
    return TriangleMesh(np.vstack([mesh.vertices, other.vertices]), np.vstack([mesh.faces, other.faces + n]), name=mesh.name)


def test_a_clean_mesh_stays_itself():
    mesh = _body()
    out, report = clean_mesh(mesh)
    assert isinstance(out, TriangleMesh) and report.representation == "mesh" and report.note == ""
    np.testing.assert_array_equal(out.vertices, mesh.vertices)  # vertex order kept
    np.testing.assert_array_equal(out.faces, mesh.faces)
    assert report.final_points == len(mesh.vertices) and report.units == "m"
    assert "mesh vertices" in report.summary()


def test_units_are_converted_on_a_mesh():
    mesh = _body()
    out, report = clean_mesh(TriangleMesh(mesh.vertices * 1000, mesh.faces, name="mm"))
    assert report.units == "mm" and report.representation == "mesh"
    np.testing.assert_allclose(out.vertices, mesh.vertices, atol=1e-12)


def test_small_fragments_go_and_the_body_stays():
    mesh = _body()
    speck = trimesh.creation.icosphere(subdivisions=1, radius=0.01)
    speck.apply_translation([0.6, 0.0, 1.0])
    out, report = clean_mesh(_with(mesh, speck))
    assert isinstance(out, TriangleMesh) and len(out.vertices) == len(mesh.vertices)
    assert report.removed["pieces"] == len(speck.vertices)


def test_coinciding_vertices_are_welded():
    mesh = _body(3)
    soup = trimesh.Trimesh(mesh.vertices[mesh.faces].reshape(-1, 3), np.arange(3 * len(mesh.faces)).reshape(-1, 3), process=False)
    out, report = clean_mesh(TriangleMesh(soup.vertices, soup.faces, name="soup"))
    assert isinstance(out, TriangleMesh) and len(out.vertices) == len(mesh.vertices)
    assert report.removed["weld"] == len(soup.vertices) - len(mesh.vertices)


def test_a_large_mesh_is_decimated_to_the_target():
    out, report = clean_mesh(_body(5), CleanupConfig(target_points=3000))  # 10242 vertices
    assert isinstance(out, TriangleMesh) and 2400 < len(out.vertices) < 3600
    assert report.removed["decimate"] > 0


@pytest.mark.parametrize(
    "what, note",
    [("floor", "floor"), ("arm", "pieces apart from the main one"), ("keep_mesh", "keep_mesh is off")],
)
def test_a_mesh_that_fails_a_test_is_cleaned_as_a_cloud(what, note):
    mesh, config = _body(), CleanupConfig()
    if what == "floor":
        floor = trimesh.creation.box(extents=[3.0, 3.0, 0.01])
        floor = trimesh.Trimesh(*trimesh.remesh.subdivide_to_size(floor.vertices, floor.faces, 0.05))
        floor.apply_translation([0, 0, -0.006])
        mesh = _with(mesh, floor)
    elif what == "arm":
        arm = trimesh.creation.capsule(height=0.5, radius=0.05, count=[16, 16])
        arm.apply_translation([0.5, 0.0, 1.2])
        mesh = _with(mesh, arm)
    else:
        config = CleanupConfig(keep_mesh=False)
    out, report = clean_mesh(mesh, config)
    assert isinstance(out, PointCloud) and report.representation == "cloud"
    assert note in report.note and "cleaned as a point cloud" in report.summary()


def test_two_large_pieces_are_refused():
    mesh = _body()
    other = trimesh.Trimesh(mesh.vertices + [1.5, 0, 0], mesh.faces)
    with pytest.raises(ShapeError, match="several large disconnected pieces"):
        clean_mesh(_with(mesh, other))


def test_nonmanifold_meshes_go_to_the_cloud_steps():
    mesh = _body()
    # A fin: triangles on existing edges make them shared by three triangles.
    f = mesh.faces[:400]
    tip = mesh.vertices[f[:, 0]] + 0.02
    vertices = np.vstack([mesh.vertices, tip])
    fins = np.column_stack([f[:, 0], f[:, 1], len(mesh.vertices) + np.arange(len(f))])
    out, report = clean_mesh(TriangleMesh(vertices, np.vstack([mesh.faces, fins]), name="fins"))
    assert isinstance(out, PointCloud) and "non-manifold" in report.note


@pytest.mark.parametrize("key, value", [("keep_mesh", 1), ("mesh_max_fragments", 1.5), ("mesh_max_nonmanifold", -0.1)])
def test_mesh_settings_are_validated(key, value):
    with pytest.raises(ConfigError, match=f"cleanup.{key}"):
        CleanupConfig(**{key: value})
