"""fusereg.shapes: loading meshes and clouds, validation, area-uniform sampling, interpolation, barycentric blends."""

import logging

import numpy as np
import open3d as o3d
import pytest
import trimesh

from fusereg.errors import ShapeError
from fusereg.shapes import MIN_POINTS, PointCloud, Shape, SurfaceSamples, TriangleMesh, blend, load_shape, save_shape, surface_points


@pytest.fixture(scope="module")
def icosphere():
    return trimesh.creation.icosphere(subdivisions=2)  # 162 vertices, 320 faces


@pytest.fixture(scope="module")
def cloud_points():
    return np.random.default_rng(0).normal(size=(200, 3))


# --- loading meshes ----------------------------------------------------------------------------


@pytest.mark.parametrize("suffix", [".ply", ".obj", ".off"])
def test_mesh_round_trip_keeps_vertices_and_faces(tmp_path, icosphere, suffix):
    path = tmp_path / f"ball{suffix}"
    icosphere.export(path)
    mesh = load_shape(path)
    assert isinstance(mesh, TriangleMesh)
    assert mesh.name == "ball"
    np.testing.assert_allclose(mesh.vertices, icosphere.vertices, atol=1e-6)
    np.testing.assert_array_equal(mesh.faces, icosphere.faces)
    assert mesh.vertices.dtype == np.float64 and mesh.faces.dtype == np.int64


def test_stl_loads_the_same_triangles(tmp_path, icosphere):
    path = tmp_path / "ball.stl"
    icosphere.export(path)
    mesh = load_shape(path)
    assert isinstance(mesh, TriangleMesh)
    assert len(mesh.faces) == len(icosphere.faces)
    # STL stores triangles by corner positions; the loaded triangles must be the same ones.
    np.testing.assert_allclose(mesh.vertices[mesh.faces], icosphere.vertices[icosphere.faces], atol=1e-6)


def test_stl_mesh_is_connected(tmp_path, icosphere):
    path = tmp_path / "ball.stl"
    icosphere.export(path)
    mesh = load_shape(path)
    assert len(mesh.vertices) == len(icosphere.vertices)


def test_kind_cloud_reads_a_mesh_file_as_its_vertices(tmp_path, icosphere):
    path = tmp_path / "ball.off"
    icosphere.export(path)
    cloud = load_shape(path, kind="cloud")
    assert isinstance(cloud, PointCloud)
    np.testing.assert_allclose(cloud.points, icosphere.vertices, atol=1e-6)


def test_kind_mesh_rejects_a_cloud_ply(tmp_path, cloud_points):
    path = tmp_path / "scan.ply"
    o3d.io.write_point_cloud(str(path), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud_points)))
    with pytest.raises(ShapeError, match="no faces") as exc:
        load_shape(path, kind="mesh")
    assert str(path) in str(exc.value)


def test_kind_mesh_rejects_a_cloud_npy(tmp_path, cloud_points):
    path = tmp_path / "scan.npy"
    np.save(path, cloud_points)
    with pytest.raises(ShapeError):
        load_shape(path, kind="mesh")


def test_unknown_kind_is_a_value_error(tmp_path, cloud_points):
    path = tmp_path / "scan.npy"
    np.save(path, cloud_points)
    with pytest.raises(ValueError, match="kind"):
        load_shape(path, kind="surface")


# --- loading clouds ----------------------------------------------------------------------------


def _o3d_cloud(points, normals=None):
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    if normals is not None:
        pcd.normals = o3d.utility.Vector3dVector(normals)
    return pcd


@pytest.mark.parametrize("suffix", [".ply", ".pcd", ".xyz"])
def test_cloud_round_trip_through_open3d(tmp_path, cloud_points, suffix):
    path = tmp_path / f"scan{suffix}"
    assert o3d.io.write_point_cloud(str(path), _o3d_cloud(cloud_points))
    cloud = load_shape(path)
    assert isinstance(cloud, PointCloud)
    assert cloud.name == "scan"
    np.testing.assert_allclose(cloud.points, cloud_points, atol=1e-5)


def test_pcd_normals_are_kept(tmp_path, cloud_points):
    normals = cloud_points / np.linalg.norm(cloud_points, axis=1, keepdims=True)
    path = tmp_path / "scan.pcd"
    o3d.io.write_point_cloud(str(path), _o3d_cloud(cloud_points, normals))
    cloud = load_shape(path)
    assert cloud.normals is not None
    np.testing.assert_allclose(cloud.normals, normals, atol=1e-5)


def test_xyz_written_by_numpy(tmp_path, cloud_points):
    path = tmp_path / "scan.xyz"
    np.savetxt(path, cloud_points, fmt="%.9f")
    np.testing.assert_allclose(load_shape(path).points, cloud_points, atol=1e-8)


def test_npy_round_trip(tmp_path, cloud_points):
    path = tmp_path / "scan.npy"
    np.save(path, cloud_points.astype(np.float32))
    cloud = load_shape(path)
    assert isinstance(cloud, PointCloud) and cloud.points.dtype == np.float64
    np.testing.assert_allclose(cloud.points, cloud_points, atol=1e-6)


# --- loading errors ----------------------------------------------------------------------------


def test_missing_file_names_the_path(tmp_path):
    path = tmp_path / "nowhere" / "ghost.ply"
    with pytest.raises(FileNotFoundError) as exc:
        load_shape(path)
    assert str(path) in str(exc.value)


def test_unsupported_suffix_lists_the_formats(tmp_path):
    path = tmp_path / "scan.txt"
    path.write_text("0 0 0\n1 1 1\n")
    with pytest.raises(ShapeError) as exc:
        load_shape(path)
    msg = str(exc.value)
    assert str(path) in msg and ".txt" in msg
    for fmt in (".ply", ".obj", ".off", ".stl", ".pcd", ".xyz", ".npy"):
        assert fmt in msg


@pytest.mark.parametrize("suffix", [".ply", ".obj", ".off", ".stl", ".pcd", ".xyz", ".npy"])
def test_empty_file(tmp_path, suffix):
    path = tmp_path / f"empty{suffix}"
    path.touch()
    with pytest.raises(ShapeError, match="empty") as exc:
        load_shape(path)
    assert str(path) in str(exc.value)


def test_nan_coordinates_in_npy(tmp_path, cloud_points):
    pts = cloud_points.copy()
    pts[[3, 7], 1] = np.nan
    path = tmp_path / "scan.npy"
    np.save(path, pts)
    with pytest.raises(ShapeError, match="2 point\\(s\\) have NaN"):
        load_shape(path)


def test_nan_coordinates_in_off(tmp_path):
    path = tmp_path / "tri.off"
    path.write_text("OFF\n3 1 0\n0 0 0\n1 0 nan\n0 1 0\n3 0 1 2\n")
    with pytest.raises(ShapeError, match="NaN") as exc:
        load_shape(path)
    assert "tri" in str(exc.value)


def test_garbage_ply_is_a_shape_error_naming_the_file(tmp_path):
    path = tmp_path / "broken.ply"
    path.write_bytes(np.random.default_rng(0).bytes(512))
    with pytest.raises(ShapeError) as exc:
        load_shape(path)
    assert str(path) in str(exc.value)


def test_garbage_xyz_has_no_points(tmp_path):
    path = tmp_path / "broken.xyz"
    path.write_text("this is not\na point cloud\n")
    with pytest.raises(ShapeError, match="no points") as exc:
        load_shape(path)
    assert str(path) in str(exc.value)


def test_pickled_npy_is_refused(tmp_path):
    path = tmp_path / "evil.npy"
    np.save(path, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(ShapeError, match="plain numeric"):
        load_shape(path)


def test_npy_of_the_wrong_shape(tmp_path):
    path = tmp_path / "flat.npy"
    np.save(path, np.zeros((10, 2)))
    with pytest.raises(ShapeError, match=r"\(N, 3\)"):
        load_shape(path)


def test_too_few_points_name_the_file_the_count_and_the_minimum(tmp_path, cloud_points):
    # 10 points once reached potpourri3d, which failed with "k+1 is greater than number of points".
    path = tmp_path / "tiny.npy"
    np.save(path, cloud_points[:10])
    with pytest.raises(ShapeError, match=rf"only 10 points, fewer than the {MIN_POINTS}") as exc:
        load_shape(path)
    assert str(path) in str(exc.value)
    np.save(path, cloud_points[:MIN_POINTS])
    assert len(load_shape(path).points) == MIN_POINTS


def test_too_few_mesh_vertices(tmp_path):
    path = tmp_path / "d20.off"
    trimesh.creation.icosphere(subdivisions=0).export(path)  # 12 vertices
    with pytest.raises(ShapeError, match=rf"d20.off: only 12 vertices, fewer than the {MIN_POINTS}"):
        load_shape(path)


def _off_lines(tmp_path, icosphere):
    path = tmp_path / "ball.off"
    icosphere.export(path)
    lines = path.read_text().splitlines()
    assert lines[:2] == ["OFF", "162 320 0"]
    return lines


def test_off_cut_in_the_vertex_block(tmp_path, icosphere):
    lines = _off_lines(tmp_path, icosphere)
    path = tmp_path / "cut.off"
    path.write_text("\n".join(lines[:62]) + "\n")  # header + 60 vertices
    with pytest.raises(ShapeError, match="cut.off: truncated: the header promises 162 vertices and 320 faces, the file holds 60 vertices and 0 faces"):
        load_shape(path)
    path.write_text("\n".join(lines[:62]) + "\n0.1 0.2")  # cut inside a line
    with pytest.raises(ShapeError, match="holds 60 vertices and 0 faces"):
        load_shape(path)


def test_off_cut_in_the_face_block(tmp_path, icosphere):
    lines = _off_lines(tmp_path, icosphere)
    path = tmp_path / "cut.off"
    path.write_text("\n".join(lines[: 2 + 162 + 100]) + "\n3 1")  # 100 faces and part of one
    with pytest.raises(ShapeError, match="truncated: the header promises 162 vertices and 320 faces, the file holds 162 vertices and 100 faces"):
        load_shape(path, kind="cloud")  # even when only the vertices are wanted: the file is damaged


def test_off_with_comments_and_the_counts_on_the_header_line(tmp_path, icosphere):
    lines = _off_lines(tmp_path, icosphere)
    path = tmp_path / "odd.off"
    path.write_text("# made by hand\nOFF 162 320 0\n\n" + "\n".join(lines[2:]) + "\n")
    mesh = load_shape(path)
    assert len(mesh.vertices) == 162 and len(mesh.faces) == 320


def test_a_non_manifold_mesh_is_loaded_with_a_warning(tmp_path, icosphere, caplog):
    a, b = icosphere.faces[0, :2]
    n = len(icosphere.vertices)
    vertices = np.vstack([icosphere.vertices, [[2, 0, 0], [3, 0, 0], [3, 1, 0]]])
    # A fin on an edge of the sphere (three triangles on one edge), and a triangle touching the
    # sphere at one vertex only (two sheets meeting at a point).
    faces = np.vstack([icosphere.faces, [[a, b, n], [0, n + 1, n + 2]]])
    path = tmp_path / "fins.ply"
    trimesh.Trimesh(vertices, faces, process=False).export(path)
    with caplog.at_level(logging.WARNING, logger="fusereg.shapes"):
        mesh = load_shape(path)
    assert len(mesh.faces) == 322
    (record,) = [r for r in caplog.records if r.name == "fusereg.shapes"]
    assert record.levelno == logging.WARNING
    assert str(path) in record.getMessage()
    assert "1 non-manifold edge" in record.getMessage() and "1 non-manifold vertex" in record.getMessage()


def test_a_manifold_mesh_loads_without_a_warning(tmp_path, icosphere, caplog):
    path = tmp_path / "ball.ply"
    icosphere.export(path)
    with caplog.at_level(logging.WARNING, logger="fusereg.shapes"):
        load_shape(path)
    assert not [r for r in caplog.records if r.name == "fusereg.shapes"]


# --- validation --------------------------------------------------------------------------------


def test_mesh_validation():
    v = np.eye(3)
    with pytest.raises(ShapeError, match="out of range"):
        TriangleMesh(v, [[0, 1, 3]])
    with pytest.raises(ShapeError, match=r"\(M, 3\)"):
        TriangleMesh(v, [[0, 1]])
    with pytest.raises(ShapeError, match=r"\(M, 3\)"):
        TriangleMesh(v, np.zeros((0, 3), dtype=int))
    with pytest.raises(ShapeError, match="coincide"):
        TriangleMesh(np.ones((3, 3)), [[0, 1, 2]])
    with pytest.raises(ShapeError, match="no points"):
        TriangleMesh(np.zeros((0, 3)), [[0, 1, 2]])


def test_cloud_validation():
    with pytest.raises(ShapeError, match="Inf"):
        PointCloud([[0, 0, 0], [1, np.inf, 0]])
    with pytest.raises(ShapeError, match="normals"):
        PointCloud(np.eye(3), normals=np.eye(3)[:2])


def test_both_representations_satisfy_the_shape_protocol(sphere):
    assert isinstance(sphere, Shape)
    assert isinstance(PointCloud(sphere.vertices), Shape)


# --- sampling ----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def two_triangles():
    """A big triangle (area 2) and a small one (area 0.02), sharing no vertices."""
    v = np.array([[0, 0, 0], [2, 0, 0], [0, 2, 0], [5, 5, 1], [5.2, 5, 1], [5, 5.2, 1]], dtype=float)
    return TriangleMesh(v, [[0, 1, 2], [3, 4, 5]])


def test_face_areas(two_triangles):
    np.testing.assert_allclose(two_triangles.face_areas(), [2.0, 0.02])


def test_sample_counts_follow_face_area(two_triangles):
    n = 200_000
    s = two_triangles.sample(n, np.random.default_rng(1))
    p_small = 0.02 / 2.02
    small = int((s.face_ids == 1).sum())
    sigma = np.sqrt(n * p_small * (1 - p_small))
    assert abs(small - n * p_small) < 5 * sigma


def test_mesh_samples_are_barycentric_and_on_their_face(two_triangles):
    s = two_triangles.sample(5000, np.random.default_rng(2))
    assert s.points.shape == (5000, 3) and s.weights.shape == (5000, 3) and s.vertex_ids.shape == (5000, 3)
    np.testing.assert_allclose(s.weights.sum(axis=1), 1.0, atol=1e-12)
    assert (s.weights >= 0).all()
    np.testing.assert_array_equal(s.vertex_ids, two_triangles.faces[s.face_ids])
    corners = two_triangles.vertices[s.vertex_ids]
    np.testing.assert_allclose(s.points, (corners * s.weights[..., None]).sum(axis=1))


def test_samples_are_uniform_within_a_triangle(two_triangles):
    s = two_triangles.sample(100_000, np.random.default_rng(3))
    w = s.weights[s.face_ids == 0]
    # Uniform on a triangle: each barycentric coordinate has mean 1/3, and the share of samples
    # in the sub-triangle at a corner with all weights scaled by 1/2 is 1/4.
    np.testing.assert_allclose(w.mean(axis=0), 1 / 3, atol=0.01)
    assert abs((w[:, 0] > 0.5).mean() - 0.25) < 0.01


def test_interpolate_reproduces_a_linear_field_exactly(sphere):
    s = sphere.sample(1000, np.random.default_rng(4))
    a, b = np.array([[0.3, -1.2], [2.0, 0.5], [-0.7, 0.1]]), np.array([1.0, -2.0])
    field = sphere.vertices @ a + b  # (N, 2)
    np.testing.assert_allclose(s.interpolate(field), s.points @ a + b, atol=1e-12)
    # 1-D fields come back 1-D
    np.testing.assert_allclose(s.interpolate(field[:, 0]), s.points @ a[:, 0] + b[0], atol=1e-12)


def test_blend_weighs_the_named_vertices():
    field = np.array([[0.0, 1.0], [10.0, 20.0], [100.0, 300.0]])
    out = blend(field, np.array([[0, 1], [2, 2]]), np.array([[0.25, 0.75], [0.5, 0.5]]))
    np.testing.assert_array_equal(out, [[7.5, 15.25], [100.0, 300.0]])
    # Any trailing shape: (N,) gives (n,), (N, 2, 2) gives (n, 2, 2).
    np.testing.assert_array_equal(blend(field[:, 0], np.array([[1, 2]]), np.array([[0.5, 0.5]])), [55.0])
    assert blend(np.zeros((3, 2, 2)), np.array([[0, 1, 2]]), np.full((1, 3), 1 / 3)).shape == (1, 2, 2)


def test_surface_points_at_corners_and_centroids(two_triangles):
    v, f = two_triangles.vertices, two_triangles.faces
    np.testing.assert_array_equal(surface_points(v, f, np.array([1, 0]), np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])), v[[4, 2]])
    np.testing.assert_allclose(surface_points(v, f, np.array([0, 1]), np.full((2, 3), 1 / 3)), [v[:3].mean(axis=0), v[3:].mean(axis=0)], atol=1e-12)


def test_sampling_is_seeded(sphere):
    a = sphere.sample(100, np.random.default_rng(7))
    b = sphere.sample(100, np.random.default_rng(7))
    np.testing.assert_array_equal(a.points, b.points)
    assert not np.array_equal(a.points, sphere.sample(100, np.random.default_rng(8)).points)


def test_cloud_samples_are_its_points(cloud_points):
    cloud = PointCloud(cloud_points)
    s = cloud.sample(500, np.random.default_rng(0))
    assert s.face_ids is None and s.vertex_ids.shape == (500, 1)
    np.testing.assert_array_equal(s.weights, 1.0)
    np.testing.assert_array_equal(s.points, cloud_points[s.vertex_ids[:, 0]])
    field = np.arange(len(cloud_points), dtype=float)
    np.testing.assert_array_equal(s.interpolate(field), field[s.vertex_ids[:, 0]])


def test_zero_area_mesh_cannot_be_sampled():
    v = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0]], dtype=float)  # collinear: area 0
    with pytest.raises(ShapeError, match="zero surface area"):
        TriangleMesh(v, [[0, 1, 2]]).sample(10, np.random.default_rng(0))


def test_surface_samples_are_frozen(sphere):
    s = sphere.sample(3, np.random.default_rng(0))
    assert isinstance(s, SurfaceSamples)
    with pytest.raises(AttributeError):
        s.points = None


# --- saving ------------------------------------------------------------------------------------


@pytest.mark.parametrize("suffix", [".ply", ".obj", ".off"])
def test_save_shape_round_trip(tmp_path, sphere, suffix):
    path = save_shape(sphere, tmp_path / f"out{suffix}")
    back = load_shape(path)
    np.testing.assert_allclose(back.vertices, sphere.vertices, atol=1e-6)
    np.testing.assert_array_equal(back.faces, sphere.faces)
    assert not list(tmp_path.glob(".*.tmp*")), "temporary file left behind"


def test_save_shape_writes_colours(tmp_path, sphere):
    colors = np.clip(sphere.vertices * 0.5 + 0.5, 0, 1)
    path = save_shape(sphere, tmp_path / "painted.ply", colors=colors)
    back = trimesh.load(path, process=False)
    np.testing.assert_allclose(back.visual.vertex_colors[:, :3] / 255.0, colors, atol=1 / 255 + 1e-9)


@pytest.mark.parametrize("suffix", [".ply", ".obj"])
def test_save_cloud(tmp_path, cloud_points, suffix):
    path = save_shape(PointCloud(cloud_points), tmp_path / f"cloud{suffix}")
    back = load_shape(path)
    assert isinstance(back, PointCloud)
    np.testing.assert_allclose(back.points, cloud_points, atol=1e-6)


@pytest.mark.parametrize("suffix", [".off", ".stl"])
def test_save_cloud_to_a_mesh_only_format(tmp_path, cloud_points, suffix):
    path = tmp_path / f"cloud{suffix}"
    try:
        save_shape(PointCloud(cloud_points), path)
    except ValueError:  # a clear refusal (ShapeError is a ValueError) is fine
        assert not path.exists()
        return
    np.testing.assert_allclose(load_shape(path).points, cloud_points, atol=1e-6)

