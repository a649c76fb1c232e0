"""fusereg.scan.capture: depth-sensor profiles keep their truth, make their artefacts, and validate."""

import dataclasses

import numpy as np
import open3d as o3d
import pytest
import trimesh

from fusereg.errors import ConfigError
from fusereg.scan.capture import (
    FLYING_JUMP,
    flying_pixels,
    fuse_tsdf,
    nearest_surface,
    pose_errors,
    tof_sigma,
)
from fusereg.scan.noise import capture_noise
from fusereg.scan.scanner import KINDS, PROFILES, ScannerProfile, scan_mesh
from fusereg.shapes import TriangleMesh

NEW = ("kinect_view", "multi_camera", "kinect_fusion")
# Smaller images and fewer frames than the profiles: the same artefacts at a fraction of the cost.
SMALL = {"width": 256, "height": 212}
Z_UP, Y_FRONT = (0.0, 0.0, 1.0), (0.0, -1.0, 0.0)


def small(name: str, **changes) -> ScannerProfile:
    extra = {"n_views": 12} if PROFILES[name].kind == "fusion" else {}
    return dataclasses.replace(PROFILES[name], **{**SMALL, **extra, **changes})


def quiet(name: str, **changes) -> ScannerProfile:
    """``name`` without any noise, flying pixel, dropout or pose error."""
    off = dict.fromkeys(("noise_sigma", "noise_depth", "noise_grazing", "depth_step", "flying_pixels", "dropout"), 0.0)
    if PROFILES[name].kind != "rays":
        off.update(dict.fromkeys(("calibration_shift", "calibration_angle_deg", "drift_shift", "drift_angle_deg"), 0.0))
    return small(name, **{**off, **changes})


@pytest.fixture(scope="module")
def capsule(make_capsule) -> TriangleMesh:
    """A 1.7 m deformed capsule (the conftest capsule is 2.8 units tall)."""
    mesh = make_capsule(0)
    return TriangleMesh(mesh.vertices * 0.6, mesh.faces, name=mesh.name)


@pytest.fixture(scope="module")
def scans(capsule) -> dict:
    return {name: scan_mesh(capsule, small(name), seed=1) for name in NEW}


def surface_distance(mesh: TriangleMesh, points: np.ndarray) -> np.ndarray:
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)), o3d.core.Tensor(mesh.faces.astype(np.uint32)))
    return scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()


def cylinder(x: float, radius: float = 0.05, height: float = 1.6) -> trimesh.Trimesh:
    c = trimesh.creation.cylinder(radius=radius, height=height, sections=48)
    c.apply_translation([x, 0.0, 0.0])
    return c


# --- profiles ----------------------------------------------------------------------------------


def test_new_profiles_are_registered_with_their_kinds():
    assert set(NEW) <= set(PROFILES) and set(KINDS) == {"rays", "depth", "fusion"}
    kinds = {name: PROFILES[name].kind for name in NEW}
    assert kinds == {"kinect_view": "depth", "multi_camera": "depth", "kinect_fusion": "fusion"}
    assert PROFILES["kinect_view"].n_views == 1 and PROFILES["multi_camera"].n_views > 1
    assert PROFILES["multi_camera"].floor and PROFILES["multi_camera"].calibration_shift > 0
    assert PROFILES["kinect_fusion"].drift_shift > 0
    for name in ("body_scanner", "depth_camera"):
        assert PROFILES[name].kind == "rays"
    # The benchmarks turn one-view profiles to any azimuth and move every camera.
    turned = dataclasses.replace(PROFILES["kinect_view"], azimuths_deg=(45.0,), distance=3.2)
    assert turned.azimuths_deg == (45.0,)


@pytest.mark.parametrize("name", NEW)
def test_scans_are_non_empty_with_consistent_truth(scans, capsule, name):
    s = scans[name]
    n = len(s)
    assert n > 1000 and s.profile == name
    assert s.points.shape == s.normals.shape == s.barycentric.shape == (n, 3)
    assert s.triangle.shape == s.view.shape == s.is_body.shape == (n,)
    assert s.triangle.dtype == np.int64 and s.is_body.dtype == bool
    np.testing.assert_allclose(np.linalg.norm(s.normals, axis=1), 1.0, atol=1e-6)
    np.testing.assert_array_equal(s.is_body, s.triangle >= 0)
    body = s.is_body
    np.testing.assert_allclose(s.barycentric[body].sum(axis=1), 1.0, atol=1e-9)
    assert (s.barycentric[body] >= 0).all() and np.isnan(s.barycentric[~body]).all()
    assert ((s.view >= 0) & (s.view < small(name).n_views)).all() and len(s.cameras) == small(name).n_views
    truth = s.truth_points(capsule.vertices, capsule.faces)
    assert np.isfinite(truth[body]).all()


def test_kinect_view_points_lie_near_the_surface(scans, capsule):
    s = scans["kinect_view"]
    err = np.linalg.norm(s.points - s.truth_points(capsule.vertices, capsule.faces), axis=1)[s.is_body]
    assert np.median(err) < 0.003  # time-of-flight noise of a few mm
    assert err.max() <= PROFILES["kinect_view"].truth_radius + 0.02


def test_multi_camera_points_are_off_by_the_calibration(scans, capsule):
    s = scans["multi_camera"]
    p = PROFILES["multi_camera"]
    err = np.linalg.norm(s.points - s.truth_points(capsule.vertices, capsule.faces), axis=1)[s.is_body]
    # A shift plus a rotation about the centre: at most shift + angle * (distance to centre).
    centre = (capsule.vertices.min(axis=0) + capsule.vertices.max(axis=0)) / 2
    lever = np.linalg.norm(capsule.vertices - centre, axis=1).max()
    assert np.median(err) > 0.005
    assert np.percentile(err, 99) < p.calibration_shift + np.radians(p.calibration_angle_deg) * lever + 0.02
    floor = ~s.is_body
    assert floor.sum() > 1000  # the floor, and flying pixels far from the body


def test_fused_vertices_lie_within_two_voxels_of_the_mesh(capsule):
    voxel = PROFILES["kinect_fusion"].voxel_size
    s = scan_mesh(capsule, small("kinect_fusion", drift_shift=0.0, drift_angle_deg=0.0), seed=1)
    assert s.is_body.all()  # no floor, no outliers: every vertex has a body point near it
    d = surface_distance(capsule, s.points)
    assert np.median(d) < voxel / 2 and np.percentile(d, 95) < voxel and d.max() < 2 * voxel
    truth = s.truth_points(capsule.vertices, capsule.faces)
    np.testing.assert_allclose(np.linalg.norm(s.points - truth, axis=1), d, atol=1e-4)  # nearest
    outward = np.einsum("nd,nd->n", s.normals, s.points - capsule.vertices.mean(axis=0))
    assert np.mean(outward > 0) > 0.98


def test_fusion_drift_doubles_the_surface(scans, capsule):
    s = scans["kinect_fusion"]
    voxel = PROFILES["kinect_fusion"].voxel_size
    d = surface_distance(capsule, s.points)
    assert np.median(d) < 2 * voxel and np.percentile(d, 95) > voxel  # off where frames disagree
    assert s.is_body.mean() > 0.98 and (d[~s.is_body] > PROFILES["kinect_fusion"].truth_radius - 1e-3).all()
    still = scan_mesh(capsule, small("kinect_fusion", drift_shift=0.0, drift_angle_deg=0.0), seed=1)
    assert capture_noise(s.points).thickness_p90 > 1.1 * capture_noise(still.points).thickness_p90


@pytest.mark.parametrize("name", NEW)
def test_same_seed_same_scan_other_seed_other_scan(capsule, name):
    a, b, c = (scan_mesh(capsule, small(name), seed=s) for s in (5, 5, 6))
    for field in ("points", "normals", "triangle", "barycentric", "view", "is_body"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
    assert len(a) != len(c) or not np.array_equal(a.points, c.points)


def test_noise_free_depth_frames_equal_the_ray_hits(capsule):
    """The depth path's own camera model reproduces the scanner's rays exactly."""
    rays = scan_mesh(capsule, quiet("body_scanner", max_grazing_deg=75.0, width=160, height=240), seed=2)
    depth = scan_mesh(capsule, quiet("multi_camera", floor=False, n_views=8, elevation_deg=10.0, distance=2.5, width=160, height=240, fov_deg=45.0), seed=2)
    np.testing.assert_array_equal(depth.triangle, rays.triangle)
    np.testing.assert_array_equal(depth.view, rays.view)
    np.testing.assert_allclose(depth.points, rays.points, atol=1e-9)
    np.testing.assert_allclose(depth.normals, rays.normals, atol=1e-12)


# --- artefacts ---------------------------------------------------------------------------------


def test_kinect_view_has_flying_pixels_behind_the_silhouette(capsule):
    none = scan_mesh(capsule, small("kinect_view", flying_pixels=0.0), seed=0)
    some = scan_mesh(capsule, small("kinect_view", flying_pixels=0.5), seed=0)
    assert none.is_body.all()
    far = ~some.is_body  # farther than truth_radius from any surface: they fly
    assert far.sum() > 20
    centre = (capsule.vertices.min(axis=0) + capsule.vertices.max(axis=0)) / 2
    forward = (centre - some.cameras[0]) / np.linalg.norm(centre - some.cameras[0])
    depth = (some.points - some.cameras[0]) @ forward
    nearest_body = ((capsule.vertices - some.cameras[0]) @ forward).min()
    background = np.linalg.norm(centre - some.cameras[0]) + PROFILES["kinect_view"].background_distance
    assert (depth[far] > nearest_body - 0.01).all() and (depth[far] < background + 0.05).all()
    assert capture_noise(some.points).isolated_share > capture_noise(none.points).isolated_share
    # The default profile has them too.
    default = scan_mesh(capsule, small("kinect_view"), seed=0)
    assert len(default) != len(none) or not np.array_equal(default.is_body, none.is_body)


def test_multi_camera_is_thicker_than_body_scanner(capsule):
    clean = capture_noise(scan_mesh(capsule, "body_scanner", seed=0).points)
    multi = scan_mesh(capsule, small("multi_camera", floor=False), seed=0)
    thick = capture_noise(multi.points)
    assert clean.thickness_median < 0.004
    assert thick.thickness_median > 3 * clean.thickness_median and thick.thickness_median > 0.008


def test_fusion_joins_limbs_closer_than_the_truncation():
    """Two parallel cylinders 1 cm apart fuse into one surface; 8 cm apart they stay two."""

    def fused(gap: float) -> np.ndarray:
        r = 0.05
        legs = trimesh.util.concatenate([cylinder(-(r + gap / 2)), cylinder(r + gap / 2)])
        mesh = TriangleMesh(legs.vertices, legs.faces, name="legs")
        profile = quiet("kinect_fusion", n_views=16)
        return scan_mesh(mesh, profile, seed=0, up=Z_UP, front=Y_FRONT).points

    def bridging(points: np.ndarray) -> int:
        """Vertices within 1 cm of the plane between the cylinders, along their middle."""
        return int(((np.abs(points[:, 2]) < 0.5) & (np.abs(points[:, 0]) < 0.01)).sum())

    joined, apart = fused(0.01), fused(0.08)
    assert bridging(joined) > 20  # a surface across the gap, in front of it and behind it
    assert bridging(apart) == 0
    walls = (np.abs(apart[:, 2]) < 0.5) & (np.abs(np.abs(apart[:, 0]) - 0.04) < 0.004) & (np.abs(apart[:, 1]) < 0.01)
    assert walls.sum() > 50  # the open gap's inner walls


def test_garment_pushes_the_surface_out_and_keeps_the_truth_on_the_body(capsule):
    bare = scan_mesh(capsule, "body_scanner", seed=0)
    dressed = scan_mesh(capsule, dataclasses.replace(PROFILES["body_scanner"], noise_sigma=0.0, garment_offset=0.02), seed=0)
    truth = dressed.truth_points(capsule.vertices, capsule.faces)
    np.testing.assert_allclose(np.median(np.linalg.norm(dressed.points - truth, axis=1)), 0.02, atol=0.002)
    assert np.median(surface_distance(capsule, dressed.points)) > 0.015
    assert np.median(surface_distance(capsule, bare.points)) < 0.002


# --- building blocks ---------------------------------------------------------------------------


def test_tof_sigma_grows_with_depth_and_grazing_angle():
    depth = np.array([1.0, 2.0, 2.0, 2.0])
    cos = np.cos(np.radians([0.0, 0.0, 45.0, 75.0]))
    s = tof_sigma(depth, cos, 0.001, 0.0002, 0.0005)
    np.testing.assert_allclose(s[0], 0.0012)
    np.testing.assert_allclose(s[2], 0.001 + 0.0008 + 0.0005)  # 45 deg: theta / (90 - theta) = 1
    assert s[0] < s[1] < s[2] < s[3]


def test_flying_pixels_lie_between_the_two_sides_of_an_edge():
    depth = np.full((1, 6, 8), 3.0)
    depth[0, :, :4] = 2.0  # a step 1 m deep
    rng = np.random.default_rng(0)
    view, pixel, z = flying_pixels(depth, 1.0, rng)
    np.testing.assert_array_equal(pixel % 8, 4)  # the far side of the edge
    assert len(pixel) == 6 and (view == 0).all() and ((z >= 2.0) & (z <= 3.0)).all()
    assert len(flying_pixels(depth, 0.0, rng)[0]) == 0
    shallow = np.where(depth > 2.0, 2.0 + FLYING_JUMP / 2, 2.0)
    assert len(flying_pixels(shallow, 1.0, rng)[0]) == 0  # not an edge


def test_pose_errors_have_the_configured_size():
    rng = np.random.default_rng(0)
    R, t = pose_errors(5, 0.0, 0.0, 0.0, 0.0, rng)
    np.testing.assert_allclose(R, np.tile(np.eye(3), (5, 1, 1)), atol=1e-15)
    np.testing.assert_allclose(t, 0.0, atol=1e-15)
    R, t = pose_errors(5, 0.02, 2.0, 0.0, 0.0, rng)
    np.testing.assert_allclose(np.linalg.norm(t, axis=1), 0.02)
    angle = np.degrees(np.arccos((np.trace(R, axis1=1, axis2=2) - 1) / 2))
    np.testing.assert_allclose(angle, 2.0, atol=1e-9)
    ends = np.array([pose_errors(10, 0.0, 0.0, 0.01, 1.0, rng)[1][[0, -1]] for _ in range(400)])
    np.testing.assert_allclose(ends[:, 0], 0.0, atol=1e-15)  # frame 0 is exact
    assert 0.008 < np.sqrt(np.mean(np.sum(ends[:, 1] ** 2, axis=1))) < 0.012


def test_nearest_surface_finds_the_closest_point_within_the_radius():
    m = trimesh.creation.icosphere(subdivisions=3, radius=0.3)
    rng = np.random.default_rng(0)
    d = rng.normal(size=(200, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    points = d * np.where(np.arange(200) < 100, 0.31, 0.40)[:, None]
    tri, bary, normals, found = nearest_surface(m.vertices, m.faces, points, 0.03)
    np.testing.assert_array_equal(found, np.arange(200) < 100)
    assert (tri[~found] == -1).all() and np.isnan(bary[~found]).all()
    on_mesh = np.einsum("nk,nkd->nd", bary[found], m.vertices[m.faces[tri[found]]])
    expected, _, _ = trimesh.proximity.closest_point(m, points[found])
    np.testing.assert_allclose(on_mesh, expected, atol=1e-5)
    assert (np.einsum("nd,nd->n", normals[found], d[found]) > 0.9).all()


def test_fuse_tsdf_recovers_a_sphere():
    m = trimesh.creation.icosphere(subdivisions=4, radius=0.3)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(m.vertices.astype(np.float32)), o3d.core.Tensor(m.faces.astype(np.uint32)))
    W, H, f = 160, 120, 150.0
    depths, extrinsics = [], []
    for a in np.linspace(0, 2 * np.pi, 8, endpoint=False):
        c = 1.5 * np.array([np.cos(a), np.sin(a), 0.0])
        fwd = -c / 1.5
        right = np.cross(fwd, [0.0, 0.0, 1.0])
        down = np.cross(fwd, right)
        R = np.stack([right, down, fwd])
        u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
        local = np.stack([(u - W / 2) / f, (v - H / 2) / f, np.ones_like(u)], axis=-1)
        dirs = local @ R
        dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
        rays = np.concatenate([np.broadcast_to(c, dirs.shape), dirs], axis=-1).reshape(-1, 6).astype(np.float32)
        t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().reshape(H, W)
        z = np.where(np.isfinite(t), t / np.linalg.norm(local, axis=-1), 0.0)
        E = np.eye(4)
        E[:3, :3], E[:3, 3] = R, -R @ c
        depths.append(z)
        extrinsics.append(E)
    vertices, normals = fuse_tsdf(np.array(depths), np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1]]), np.array(extrinsics), 0.01, 0.04)
    radius = np.linalg.norm(vertices, axis=1)
    assert len(vertices) > 1000 and np.abs(radius - 0.3).max() < 0.01
    assert (np.einsum("nd,nd->n", normals, vertices / radius[:, None]) > 0.8).all()
    np.testing.assert_array_equal(np.lexsort(vertices.T[::-1]), np.arange(len(vertices)))


# --- validation --------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "name, field, value",
    [
        ("kinect_view", "kind", "lidar"),
        ("kinect_view", "noise_depth", -0.001),
        ("kinect_view", "noise_grazing", float("nan")),
        ("kinect_view", "depth_step", -0.001),
        ("kinect_view", "flying_pixels", 1.5),
        ("kinect_view", "background_distance", 0.0),
        ("multi_camera", "calibration_shift", -0.01),
        ("multi_camera", "calibration_angle_deg", 180.0),
        ("kinect_fusion", "drift_shift", -0.01),
        ("kinect_fusion", "drift_angle_deg", "1"),
        ("kinect_fusion", "truth_radius", 0.0),
        ("kinect_fusion", "voxel_size", 0.0),
        ("kinect_fusion", "tsdf_trunc", 0.005),  # below the voxel size
        ("body_scanner", "garment_offset", -0.01),
        ("body_scanner", "flying_pixels", 0.1),  # not used by kind rays
        ("body_scanner", "drift_shift", 0.01),
        ("kinect_view", "voxel_size", 0.01),  # fusion only
    ],
)
def test_bad_capture_values_name_the_field(name, field, value):
    with pytest.raises(ConfigError, match=field):
        dataclasses.replace(PROFILES[name], **{field: value})


def test_changing_kind_needs_the_unused_fields_at_their_defaults():
    with pytest.raises(ConfigError, match="not used by kind 'depth'"):
        dataclasses.replace(PROFILES["kinect_fusion"], kind="depth")
    p = dataclasses.replace(PROFILES["kinect_fusion"], kind="depth", voxel_size=0.006, tsdf_trunc=0.024)
    assert p.kind == "depth"


# --- an Anny body ------------------------------------------------------------------------------


def test_noise_figures_on_an_anny_body_order_the_profiles(anny_body):
    """Clean body scanner < Kinect view < multi-camera, as on real captures of those kinds."""
    from fusereg.body import random_body

    mesh = anny_body.forward(anny_body.params_of(*random_body(0, anny_body))).mesh("anny_0")
    figures = {name: capture_noise(scan_mesh(mesh, dataclasses.replace(PROFILES[name], distance=3.2), seed=0).points) for name in ("body_scanner", "kinect_view", "multi_camera")}
    clean, view, multi = figures["body_scanner"], figures["kinect_view"], figures["multi_camera"]
    assert clean.plane_rms_median < 0.0015 and clean.thickness_median < 0.003
    assert view.plane_rms_median > clean.plane_rms_median and view.isolated_share > clean.isolated_share
    assert multi.thickness_median > 0.015 and multi.thickness_median > 5 * clean.thickness_median
