"""fusereg.scan.scanner: virtual scans hit the surface, keep exact truth, and degrade as configured."""

import dataclasses
import logging

import numpy as np
import open3d as o3d
import pytest
import trimesh
from scipy.spatial import cKDTree

from fusereg.errors import ConfigError, ShapeError
from fusereg.scan.scanner import (
    PROFILES,
    ScannerProfile,
    VirtualScan,
    default_front,
    default_up,
    load_scan_truth,
    save_scan,
    scan_mesh,
)
from fusereg.shapes import PointCloud, TriangleMesh, load_shape

CLEAN = dataclasses.replace(PROFILES["body_scanner"], name="clean", noise_sigma=0.0, dropout=0.0)
Z_UP, Y_FRONT = (0.0, 0.0, 1.0), (0.0, -1.0, 0.0)


def human_sized(mesh: TriangleMesh) -> TriangleMesh:
    """The conftest capsules are 2.8 units tall; at 0.6 m a unit they are 1.7 m, like a person."""
    return TriangleMesh(mesh.vertices * 0.6, mesh.faces, name=mesh.name)


@pytest.fixture(scope="module")
def capsule(make_capsule) -> TriangleMesh:
    return human_sized(make_capsule(0))


@pytest.fixture(scope="module")
def ball() -> TriangleMesh:
    """Sphere of radius 0.5 m (2562 vertices)."""
    m = trimesh.creation.icosphere(subdivisions=4, radius=0.5)
    return TriangleMesh(m.vertices, m.faces, name="ball")


@pytest.fixture(scope="module")
def clean_scan(capsule) -> VirtualScan:
    return scan_mesh(capsule, CLEAN)


def surface_distance(mesh: TriangleMesh, points: np.ndarray) -> np.ndarray:
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)), o3d.core.Tensor(mesh.faces.astype(np.uint32)))
    return scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()


def winding_normals(mesh: TriangleMesh, triangle: np.ndarray) -> np.ndarray:
    a, b, c = (mesh.vertices[mesh.faces[triangle, i]] for i in range(3))
    return np.cross(b - a, c - a)


# --- the hits and their truth ------------------------------------------------------------------


def test_scan_fields_have_documented_shapes(clean_scan):
    s = clean_scan
    n = len(s)
    assert n > 10_000
    assert s.points.shape == s.normals.shape == s.barycentric.shape == (n, 3)
    assert s.points.dtype == s.barycentric.dtype == np.float64
    assert s.triangle.shape == s.view.shape == s.is_body.shape == (n,)
    assert s.triangle.dtype == np.int64 and s.is_body.dtype == bool
    assert s.cameras.shape == (8, 3) and s.profile == "clean"
    np.testing.assert_allclose(np.linalg.norm(s.normals, axis=1), 1.0, atol=1e-9)
    np.testing.assert_allclose(s.barycentric.sum(axis=1), 1.0, atol=1e-12)
    assert (s.barycentric >= 0).all()
    assert set(np.unique(s.view)) == set(range(8))


def test_noise_free_hits_lie_on_the_mesh_and_on_their_rays(capsule, clean_scan):
    s = clean_scan
    assert s.is_body.all()
    truth = s.truth_points(capsule.vertices, capsule.faces)
    assert np.linalg.norm(truth - s.points, axis=1).max() < 1e-6
    assert surface_distance(capsule, s.points).max() < 1e-6
    # Pinhole model: every hit projects onto a pixel centre of its camera's image.
    centre = (capsule.vertices.min(axis=0) + capsule.vertices.max(axis=0)) / 2
    forward = centre - s.cameras
    forward /= np.linalg.norm(forward, axis=1, keepdims=True)
    right = np.cross(forward, s.up)
    right /= np.linalg.norm(right, axis=1, keepdims=True)
    cam_up = np.cross(right, forward)
    pixel = 2 * np.tan(np.radians(CLEAN.fov_deg) / 2) / CLEAN.height
    rel = s.points - s.cameras[s.view]
    depth = np.einsum("nd,nd->n", rel, forward[s.view])
    col = np.einsum("nd,nd->n", rel, right[s.view]) / depth / pixel + CLEAN.width / 2
    row = CLEAN.height / 2 - np.einsum("nd,nd->n", rel, cam_up[s.view]) / depth / pixel
    for coordinate, size in ((col, CLEAN.width), (row, CLEAN.height)):
        assert np.abs(coordinate % 1 - 0.5).max() < 1e-3
        assert coordinate.min() > 0 and coordinate.max() < size


def test_hits_of_each_view_face_that_camera(capsule):
    s = scan_mesh(capsule, dataclasses.replace(CLEAN, max_grazing_deg=90.0))
    to_camera = s.cameras[s.view] - s.points
    facing = np.einsum("nd,nd->n", winding_normals(capsule, s.triangle), to_camera)
    assert (facing > 0).all()
    assert (np.einsum("nd,nd->n", s.normals, to_camera) > 0).all()  # normals oriented to the camera


def test_grazing_dropout_removes_oblique_hits(capsule):
    s = scan_mesh(capsule, dataclasses.replace(CLEAN, max_grazing_deg=60.0))
    ray = s.points - s.cameras[s.view]
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    angle = np.degrees(np.arccos(np.abs(np.einsum("nd,nd->n", s.normals, ray))))
    assert angle.max() <= 60.0 + 1e-6
    assert len(s) < len(scan_mesh(capsule, dataclasses.replace(CLEAN, max_grazing_deg=90.0)))


def test_noise_moves_points_along_the_ray_only(capsule):
    sigma = 0.005
    noisy = scan_mesh(capsule, dataclasses.replace(CLEAN, noise_sigma=sigma), seed=3)
    exact = scan_mesh(capsule, CLEAN, seed=3)
    np.testing.assert_array_equal(noisy.triangle, exact.triangle)
    np.testing.assert_array_equal(noisy.barycentric, exact.barycentric)
    ray = exact.points - exact.cameras[exact.view]
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    offset = noisy.points - exact.points
    along = np.einsum("nd,nd->n", offset, ray)
    assert np.abs(offset - along[:, None] * ray).max() < 1e-9
    assert abs(along.std() / sigma - 1) < 0.05 and abs(along.mean()) < sigma / 20


def test_body_scanner_covers_all_around_and_depth_camera_the_front(ball):
    def coverage(scan, verts):
        dist, _ = cKDTree(scan.points).query(verts)
        return dist < 0.02

    around = scan_mesh(ball, "body_scanner", up=Z_UP, front=Y_FRONT)
    assert coverage(around, ball.vertices).mean() > 0.9

    depth = scan_mesh(ball, "depth_camera", up=Z_UP, front=Y_FRONT)
    np.testing.assert_allclose(depth.front, Y_FRONT)
    assert np.mean(depth.points @ depth.front > 0) > 0.99
    side = ball.vertices @ depth.front
    seen = coverage(depth, ball.vertices)
    assert seen[side > 0.25].mean() > 0.6  # most of the front, despite the holes
    assert seen[side < 0].mean() < 0.02
    assert len(around) > len(depth)


def test_holes_remove_whole_regions(capsule):
    profile = dataclasses.replace(CLEAN, n_holes=4, hole_radius=(0.1, 0.1))
    holed, full = scan_mesh(capsule, profile), scan_mesh(capsule, CLEAN)
    assert len(holed) < len(full)
    missing = cKDTree(holed.points).query(full.points)[0] > 0.05
    assert missing.sum() > 100  # whole patches gone, not scattered points


def test_floor_points_lie_on_a_plane_below_the_body(capsule):
    s = scan_mesh(capsule, CLEAN, floor=True)
    floor = ~s.is_body
    assert floor.sum() > 1000
    assert (s.triangle[floor] == -1).all() and (s.view[floor] >= 0).all()
    assert np.isnan(s.barycentric[floor]).all()
    np.testing.assert_allclose(s.up, [0, 0, 1])
    height = s.points[floor] @ s.up
    lowest = (capsule.vertices @ s.up).min()
    np.testing.assert_allclose(height, lowest - CLEAN.floor_gap, atol=1e-9)
    np.testing.assert_allclose(s.normals[floor], np.tile(s.up, (floor.sum(), 1)), atol=1e-12)
    assert (s.points[s.is_body] @ s.up >= lowest - 1e-9).all()
    centre = (capsule.vertices.min(axis=0) + capsule.vertices.max(axis=0)) / 2
    assert np.abs(s.points[floor] - centre)[:, :2].max() <= CLEAN.floor_extent / 2 + 1e-9  # the square


def test_outliers_make_up_the_configured_fraction(capsule):
    s = scan_mesh(capsule, CLEAN, outliers=0.1)
    out = s.view == -1
    n_surface = int((~out).sum())
    assert out.sum() == round(0.1 * n_surface / 0.9)
    assert abs(out.mean() - 0.1) < 1e-3
    assert (s.triangle[out] == -1).all() and not s.is_body[out].any()
    lo, hi = capsule.vertices.min(axis=0), capsule.vertices.max(axis=0)
    margin = CLEAN.outlier_margin * (hi - lo)
    assert (s.points[out] >= lo - margin).all() and (s.points[out] <= hi + margin).all()
    assert np.isnan(s.truth_points(capsule.vertices, capsule.faces)[out]).all()


def test_max_points_is_respected(capsule, clean_scan):
    s = scan_mesh(capsule, dataclasses.replace(CLEAN, max_points=5000))
    assert len(s) == 5000
    truth = s.truth_points(capsule.vertices, capsule.faces)
    assert np.linalg.norm(truth - s.points, axis=1).max() < 1e-6  # truth follows the subset
    assert len(scan_mesh(capsule, dataclasses.replace(CLEAN, max_points=10**7))) == len(clean_scan)


def test_same_seed_same_scan_other_seed_other_noise(capsule):
    a = scan_mesh(capsule, "depth_camera", seed=5)
    b = scan_mesh(capsule, "depth_camera", seed=5)
    c = scan_mesh(capsule, "depth_camera", seed=6)
    for field in ("points", "normals", "triangle", "barycentric", "view", "is_body", "cameras"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
    assert len(a) != len(c) or not np.array_equal(a.points, c.points)
    common = np.intersect1d(a.triangle, c.triangle)
    assert len(common) > 100


# --- truth on other meshes ---------------------------------------------------------------------


def test_truth_points_on_a_mesh_of_the_same_connectivity(make_capsule, capsule):
    s = scan_mesh(capsule, "depth_camera")
    other = human_sized(make_capsule(1))
    truth = s.truth_points(other.vertices, other.faces)
    corners = other.vertices[other.faces[s.triangle]]
    expected = (s.barycentric[:, :, None] * corners).sum(axis=1)
    np.testing.assert_allclose(truth, expected, atol=1e-12)
    assert surface_distance(other, truth).max() < 1e-6
    assert np.abs(truth - s.points).max() > 0.01  # a different shape


def test_nearest_vertex_is_a_corner_of_the_hit_triangle(capsule):
    s = scan_mesh(capsule, CLEAN, outliers=0.05)
    body = s.is_body
    by_weight = s.nearest_vertex(capsule.faces)
    by_distance = s.nearest_vertex(capsule.faces, capsule.vertices)
    assert (by_weight[~body] == -1).all() and (by_distance[~body] == -1).all()
    corners = capsule.faces[s.triangle[body]]
    assert (corners == by_weight[body, None]).any(axis=1).all()
    d_pick = np.linalg.norm(capsule.vertices[by_distance[body]] - s.points[body], axis=1)
    d_all = np.linalg.norm(capsule.vertices[corners] - s.points[body, None], axis=2).min(axis=1)
    np.testing.assert_allclose(d_pick, d_all, atol=1e-12)
    assert np.mean(by_weight[body] == by_distance[body]) > 0.8


def test_truth_refuses_other_connectivity(clean_scan, ball):
    with pytest.raises(ShapeError, match="connectivity"):
        clean_scan.truth_points(ball.vertices, ball.faces)
    with pytest.raises(ShapeError, match="connectivity"):
        clean_scan.nearest_vertex(ball.faces)


def test_to_point_cloud(clean_scan):
    cloud = clean_scan.to_point_cloud("front")
    assert isinstance(cloud, PointCloud) and cloud.name == "front"
    np.testing.assert_array_equal(cloud.points, clean_scan.points)
    np.testing.assert_array_equal(cloud.normals, clean_scan.normals)


# --- files -------------------------------------------------------------------------------------


def test_save_and_load_round_trip(tmp_path, capsule):
    s = scan_mesh(capsule, "depth_camera", seed=2, floor=True, outliers=0.02)
    path = save_scan(s, tmp_path / "scan.ply")
    truth_file = tmp_path / "scan.truth.npz"
    assert path == tmp_path / "scan.ply" and truth_file.is_file()
    for source in (path, truth_file):
        back = load_scan_truth(source)
        for field in ("points", "normals", "triangle", "barycentric", "view", "is_body", "cameras", "up", "front"):
            np.testing.assert_array_equal(getattr(back, field), getattr(s, field))
        assert (back.profile, back.seed, back.faces_digest) == (s.profile, s.seed, s.faces_digest)
    cloud = load_shape(path)
    np.testing.assert_array_equal(cloud.points, s.points)
    o3d_cloud = o3d.io.read_point_cloud(str(path))
    np.testing.assert_array_equal(np.asarray(o3d_cloud.normals), s.normals)
    first = truth_file.read_bytes()
    save_scan(s, path)
    assert truth_file.read_bytes() == first  # deterministic


def test_save_and_load_errors(tmp_path, clean_scan):
    with pytest.raises(ShapeError, match=".ply"):
        save_scan(clean_scan, tmp_path / "scan.xyz")
    with pytest.raises(FileNotFoundError):
        load_scan_truth(tmp_path / "missing.ply")


# --- validation --------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "field, value",
    [
        ("n_views", 0),
        ("n_views", 2.5),
        ("azimuths_deg", (0.0, 90.0)),
        ("elevation_deg", 90.0),
        ("distance", 0.0),
        ("width", 0),
        ("height", True),
        ("fov_deg", 180.0),
        ("noise_sigma", -0.001),
        ("noise_sigma", float("nan")),
        ("dropout", 1.0),
        ("max_grazing_deg", 0.0),
        ("max_grazing_deg", 95.0),
        ("n_holes", -1),
        ("hole_radius", (0.1, 0.05)),
        ("hole_radius", 0.1),
        ("outlier_fraction", 1.0),
        ("outlier_margin", -0.1),
        ("floor", "yes"),
        ("floor_extent", 0.0),
        ("floor_gap", -1.0),
        ("max_points", 0),
        ("name", ""),
    ],
)
def test_bad_profile_values_name_the_field(field, value):
    with pytest.raises(ConfigError, match=field):
        dataclasses.replace(PROFILES["body_scanner"], **{field: value})


def test_profiles_are_valid_and_named():
    assert set(PROFILES) == {"body_scanner", "depth_camera", "kinect_view", "multi_camera", "kinect_fusion"}
    for name, profile in PROFILES.items():
        assert profile.name == name and profile.outlier_fraction == 0
        assert profile.floor == (name == "multi_camera")  # the fused multi-camera cloud keeps its floor
    np.testing.assert_allclose(ScannerProfile(n_views=4).azimuths(), [0, 90, 180, 270])
    assert ScannerProfile(n_views=2, azimuths_deg=[0, 30]).azimuths_deg == (0.0, 30.0)


def test_bad_arguments(capsule):
    with pytest.raises(ConfigError, match="allowed: body_scanner, depth_camera, "):
        scan_mesh(capsule, "lidar")
    with pytest.raises(ConfigError, match="outlier_fraction"):
        scan_mesh(capsule, "body_scanner", outliers=1.5)
    with pytest.raises(ConfigError, match="up"):
        scan_mesh(capsule, up=(0, 0, 0))
    with pytest.raises(ConfigError, match="front"):
        scan_mesh(capsule, up=(0, 0, 1), front=(0, 0, 2))
    with pytest.raises(ShapeError, match="TriangleMesh"):
        scan_mesh(capsule.vertices)


def test_mesh_out_of_view_or_too_large(capsule, caplog):
    tiny = TriangleMesh(capsule.vertices * 1e-3, capsule.faces, name="tiny")  # millimetres read as metres
    with pytest.raises(ShapeError, match="metres"):
        scan_mesh(tiny, "depth_camera")
    big = TriangleMesh(capsule.vertices * 3, capsule.faces, name="big")
    with caplog.at_level(logging.WARNING, logger="fusereg.scan.scanner"):
        scan_mesh(big, "depth_camera")
    assert "image border" in caplog.text


def test_default_up_and_front_follow_body_model_conventions():
    rng = np.random.default_rng(0)
    blob = rng.normal(size=(500, 3))
    y_up = blob * [0.4, 0.9, 0.15]  # FAUST/SMPL: y up, arms along x, facing +z
    np.testing.assert_array_equal(default_up(y_up), [0, 1, 0])
    np.testing.assert_allclose(default_front(y_up, [0, 1, 0]), [0, 0, 1])
    z_up = blob * [0.4, 0.15, 0.9]  # Anny/Blender: z up, facing -y
    np.testing.assert_array_equal(default_up(z_up), [0, 0, 1])
    np.testing.assert_allclose(default_front(z_up, [0, 0, 1]), [0, -1, 0])


# --- FAUST -------------------------------------------------------------------------------------


def test_faust_body_scan_is_dense_and_on_the_surface(faust_dir):
    mesh = load_shape(faust_dir / "tr_reg_000.off")
    other = load_shape(faust_dir / "tr_reg_003.off")
    s = scan_mesh(mesh, dataclasses.replace(PROFILES["body_scanner"], noise_sigma=0.0))
    assert 30_000 <= len(s) <= 60_000
    np.testing.assert_allclose(s.front, [0, 0, 1])  # FAUST faces +z
    assert surface_distance(mesh, s.points[s.is_body]).max() < 1e-6
    assert np.isfinite(s.truth_points(other.vertices, other.faces)).all()  # same template
    assert 10_000 <= len(scan_mesh(mesh, "depth_camera")) <= 25_000
