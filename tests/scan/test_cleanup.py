"""Scan cleanup on synthetic scenes: a body standing on a floor, with outliers and clutter."""

from __future__ import annotations

import dataclasses
import json
import logging

import numpy as np
import pytest
from scipy.spatial import cKDTree

from fusereg.errors import ConfigError, ShapeError
from fusereg.scan.cleanup import CleanupConfig, clean_point_cloud, clean_scan
from fusereg.shapes import PointCloud

# The body: an ellipsoid 1.7 m tall standing on z = 0.
BODY_AXES = np.array([0.25, 0.15, 0.85])
BODY_CENTRE = np.array([0.0, 0.0, 0.85])
BLOB_CENTRE = np.array([1.2, 1.2, 0.3])

#: Every step off: the output is the input in metres.
ONLY_UNITS = {
    "remove_floor": False,
    "keep_largest_cluster": False,
    "statistical_outliers": False,
    "radius_outliers": False,
    "downsample": "none",
    "normals": False,
}


def ellipsoid_points(n: int, axes, centre, rng) -> np.ndarray:
    """n points area-uniform on an ellipsoid (rejection on the sphere-to-ellipsoid area factor)."""
    axes = np.asarray(axes, dtype=float)
    out = []
    while sum(len(o) for o in out) < n:
        u = rng.normal(size=(2 * n, 3))
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        stretch = np.linalg.norm(u / axes, axis=1) / (1 / axes).max()
        out.append(u[rng.random(2 * n) < stretch])
    return np.concatenate(out)[:n] * axes + centre


def ellipsoid_outward(points: np.ndarray, axes, centre) -> np.ndarray:
    """(N, 3) outward normals (gradient of the implicit function), not normalized."""
    return (points - centre) / np.asarray(axes) ** 2


@pytest.fixture(scope="module")
def scene() -> dict:
    """8000 body points, 6000 floor points over 3 x 3 m (2 mm noise), 2% uniform outliers in a
    4 x 4 x 2.5 m box, and a 200-point blob 1.7 m from the body."""
    rng = np.random.default_rng(0)
    body = ellipsoid_points(8000, BODY_AXES, BODY_CENTRE, rng)
    floor = np.column_stack([rng.uniform(-1.5, 1.5, (6000, 2)), rng.normal(0, 0.002, 6000)])
    outliers = rng.uniform([-2, -2, -0.3], [2, 2, 2.2], (280, 3))
    blob = rng.normal(BLOB_CENTRE, 0.03, (200, 3))
    return {"body": body, "points": np.concatenate([body, floor, outliers, blob])}


def survivors(cleaned: np.ndarray, original: np.ndarray) -> np.ndarray:
    """Mask of the original points found unchanged among the cleaned ones."""
    return cKDTree(cleaned).query(original)[0] < 1e-9


# --- the whole cleanup -------------------------------------------------------------------------


def test_floor_outliers_and_clutter_go_and_the_body_stays(scene):
    config = CleanupConfig(units="m", downsample="none", normals=False)
    cloud, report = clean_scan(scene["points"], config=config, name="standing")
    assert survivors(cloud.points, scene["body"]).mean() >= 0.95
    p = cloud.points
    far_from_feet = np.hypot(p[:, 0], p[:, 1]) > 0.3
    assert not np.any(far_from_feet & (np.abs(p[:, 2]) < 0.01))
    assert p[:, 2].min() > 0  # nothing below the floor
    assert not np.any(np.linalg.norm(p - BLOB_CENTRE, axis=1) < 0.3)
    # Nothing outside the body (outliers inside it cannot be told apart, but none far off).
    radial = np.linalg.norm((p - BODY_CENTRE) / BODY_AXES, axis=1)
    assert np.all(np.abs(radial - 1) < 0.2)
    *_, c, d = report.floor_plane
    assert c > 0.999 and abs(d) < 0.003
    assert report.up_how == "floor normal" and report.up[2] > 0.999
    assert cloud.name == "standing" and cloud.normals is None


def test_report_counts_add_up_and_serialize(scene):
    cloud, report = clean_scan(scene["points"], config=CleanupConfig(units="m", target_points=3000), name="standing")
    names = [s.name for s in report.steps]
    assert names == ["floor", "largest_cluster", "statistical_outliers", "radius_outliers", "downsample"]
    remaining = report.input_points
    for step in report.steps:
        remaining -= step.removed
        assert step.remaining == remaining and step.removed >= 0
    assert remaining == report.final_points == len(cloud.points)
    assert report.input_points == len(scene["points"])
    assert report.removed["floor"] >= 6000 and report.removed["largest_cluster"] > 200
    d = json.loads(json.dumps(report.to_dict()))
    assert d["final_points"] == report.final_points and len(d["floor_plane"]) == 4 and d["steps"][0]["name"] == "floor"
    text = report.summary()
    assert "standing" in text and "floor" in text and "downsample" in text and "+z" in text
    assert report.seconds > 0 and cloud.normals is not None


def test_deterministic_under_seed(scene):
    config = CleanupConfig(units="m", target_points=2000, downsample="farthest")
    a, ra = clean_scan(scene["points"], config=config)
    b, rb = clean_scan(scene["points"], config=config)
    assert np.array_equal(a.points, b.points) and np.array_equal(a.normals, b.normals)
    assert ra.removed == rb.removed
    # Open3D fits the plane with threaded sums: the same inliers, coefficients equal to a few
    # microns (3.3e-6 m seen in CI), far below the 1 cm floor band.
    np.testing.assert_allclose(ra.floor_plane, rb.floor_plane, rtol=0, atol=1e-4)


def test_clean_point_cloud_takes_name_and_normals():
    rng = np.random.default_rng(3)
    pts = ellipsoid_points(3000, BODY_AXES, BODY_CENTRE, rng)
    normals = ellipsoid_outward(pts, BODY_AXES, BODY_CENTRE)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    config = CleanupConfig(units="m", normals=False, downsample="random", target_points=1000)
    cloud, report = clean_point_cloud(PointCloud(pts, normals, name="given"), config)
    assert cloud.name == "given" == report.name
    expected = ellipsoid_outward(cloud.points, BODY_AXES, BODY_CENTRE)
    expected /= np.linalg.norm(expected, axis=1, keepdims=True)
    np.testing.assert_allclose(cloud.normals, expected, atol=1e-12)


# --- units -------------------------------------------------------------------------------------


@pytest.mark.parametrize("units, factor", [("mm", 1000.0), ("cm", 100.0), ("m", 1.0)])
def test_units_detected_and_converted_to_metres(scene, caplog, units, factor):
    with caplog.at_level(logging.INFO, logger="fusereg.scan.cleanup"):
        cloud, report = clean_scan(scene["points"] * factor, config=CleanupConfig(**ONLY_UNITS), name="scaled")
    assert (report.units, report.units_how) == (units, "auto")
    assert report.scale == pytest.approx(1 / factor)
    np.testing.assert_allclose(cloud.points, scene["points"], atol=1e-9)
    assert any("scaled" in r.getMessage() and f"units detected as {units}" in r.getMessage() for r in caplog.records)


def test_given_units_are_used(scene):
    cloud, report = clean_scan(scene["points"] * 100, config=CleanupConfig(units="cm", **ONLY_UNITS))
    assert (report.units, report.units_how, report.scale) == ("cm", "given", 0.01)
    np.testing.assert_allclose(cloud.points, scene["points"], atol=1e-9)


# --- up axis -----------------------------------------------------------------------------------


def test_up_axis_from_the_principal_axis_without_floor():
    rng = np.random.default_rng(4)
    lying = ellipsoid_points(4000, [0.25, 0.85, 0.15], [0.3, -0.2, 0.1], rng)  # long along y
    _, report = clean_scan(lying, config=CleanupConfig(units="m", downsample="none", normals=False))
    assert report.floor_plane is None and "floor" in report.removed and report.removed["floor"] == 0
    assert report.up_how == "principal axis" and report.up == (0.0, 1.0, 0.0)


def test_a_flat_patch_of_the_body_is_not_a_floor():
    rng = np.random.default_rng(12)
    lying = ellipsoid_points(4000, [0.25, 0.85, 0.15], [0, 0, 0.15], rng)  # its flat bottom holds ~10%
    loose = CleanupConfig(units="m", floor_min_area_ratio=0.01, downsample="none", normals=False)
    assert clean_scan(lying, config=loose)[1].floor_plane is not None
    assert clean_scan(lying, config=dataclasses.replace(loose, floor_min_area_ratio=0.5))[1].floor_plane is None


def test_a_plane_through_the_body_is_not_a_floor():
    rng = np.random.default_rng(13)
    body = ellipsoid_points(4000, BODY_AXES, BODY_CENTRE, rng)
    waist = np.column_stack([rng.uniform(-1.5, 1.5, (3000, 2)), np.full(3000, 0.85)])
    _, report = clean_scan(np.concatenate([body, waist]), config=CleanupConfig(units="m", keep_largest_cluster=False, downsample="none", normals=False))
    assert report.floor_plane is None and report.removed["floor"] == 0


def test_given_up_axis_wins_over_the_floor(scene):
    config = CleanupConfig(units="m", up_axis="-y", downsample="none", normals=False)
    _, report = clean_scan(scene["points"], config=config)
    assert report.up_how == "given" and report.up == (0.0, -1.0, 0.0)
    assert report.floor_plane is not None  # the floor is still removed


# --- downsampling and normals ------------------------------------------------------------------


@pytest.mark.parametrize("method", ["voxel", "farthest", "random"])
def test_downsample_hits_the_target(method):
    rng = np.random.default_rng(5)
    pts = ellipsoid_points(6000, BODY_AXES, BODY_CENTRE, rng)
    config = CleanupConfig(units="m", downsample=method, target_points=1500, normals=False)
    cloud, report = clean_scan(pts, config=config)
    assert abs(len(cloud.points) - 1500) <= 150
    assert report.steps[-1].name == "downsample" and report.final_points == len(cloud.points)


def test_downsample_leaves_a_small_cloud_alone():
    rng = np.random.default_rng(6)
    pts = ellipsoid_points(3000, BODY_AXES, BODY_CENTRE, rng)
    cloud, report = clean_scan(pts, config=CleanupConfig(units="m", target_points=5000, normals=False))
    assert report.removed["downsample"] == 0 and len(cloud.points) == report.steps[-2].remaining


def test_normals_point_outwards_on_an_ellipsoid():
    rng = np.random.default_rng(7)
    axes, centre = np.array([0.2, 0.3, 0.8]), np.array([0.1, 0.0, 1.0])
    pts = ellipsoid_points(4000, axes, centre, rng)
    cloud, _ = clean_scan(pts, config=CleanupConfig(units="m", target_points=2000))
    outward = np.einsum("ij,ij->i", cloud.normals, ellipsoid_outward(cloud.points, axes, centre)) > 0
    assert outward.mean() > 0.95
    np.testing.assert_allclose(np.linalg.norm(cloud.normals, axis=1), 1, atol=1e-6)


# --- refusals ----------------------------------------------------------------------------------


def test_refuses_nan_coordinates(scene):
    pts = scene["points"].copy()
    pts[[3, 10]] = np.nan
    with pytest.raises(ShapeError, match=r"broken: 2 of \d+ points have NaN or Inf"):
        clean_scan(pts, name="broken")


@pytest.mark.parametrize(
    "points, message",
    [
        (np.zeros((0, 3)), "no points"),
        (np.ones((800, 3)), "zero extent"),
        (np.ones((10, 2)), r"shape \(N, 3\)"),
    ],
)
def test_refuses_degenerate_input(points, message):
    with pytest.raises(ShapeError, match=f"bad: .*{message}"):
        clean_scan(points, name="bad")


def test_refuses_mismatched_normals(scene):
    with pytest.raises(ShapeError, match="scan: normals"):
        clean_scan(scene["points"], normals=np.ones((5, 3)))


def test_refuses_too_few_points():
    pts = ellipsoid_points(300, BODY_AXES, BODY_CENTRE, np.random.default_rng(8))
    with pytest.raises(ShapeError, match="sparse: only 300 points given.*min_points = 500"):
        clean_scan(pts, config=CleanupConfig(units="m"), name="sparse")


def test_refuses_when_a_step_leaves_too_few_points():
    pts = ellipsoid_points(2000, BODY_AXES, BODY_CENTRE, np.random.default_rng(9))
    config = CleanupConfig(units="m", keep_largest_cluster=False, min_neighbors=500)
    with pytest.raises(ShapeError, match="thin: only 0 points left after radius_outliers.*relax radius .*min_neighbors"):
        clean_scan(pts, config=config, name="thin")


def test_refuses_two_equally_large_bodies():
    rng = np.random.default_rng(10)
    one = ellipsoid_points(3000, BODY_AXES, BODY_CENTRE, rng)
    two = ellipsoid_points(3000, BODY_AXES, BODY_CENTRE + [1.0, 0, 0], rng)
    with pytest.raises(ShapeError, match=r"pair: several large disconnected pieces \(largest clusters: \d+, \d+ of 6000 points"):
        clean_scan(np.concatenate([one, two]), config=CleanupConfig(units="m"), name="pair")


def test_refuses_when_dbscan_finds_no_cluster():
    pts = np.random.default_rng(11).uniform(0, 2, (600, 3))
    config = CleanupConfig(units="m", remove_floor=False, cluster_eps=0.001)
    with pytest.raises(ShapeError, match="dust: DBSCAN found no cluster.*raise cluster_eps"):
        clean_scan(pts, config=config, name="dust")


@pytest.mark.parametrize("factor", [10.0, 1e5, 0.01])
def test_refuses_absurd_extent_with_auto_units(scene, factor):
    with pytest.raises(ShapeError, match="giant: cannot detect units.*pass units"):
        clean_scan(scene["points"] * factor, name="giant")


# --- config ------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "key, value",
    [
        ("units", "ft"),
        ("up_axis", "up"),
        ("downsample", "poisson"),
        ("remove_floor", 1),
        ("normals", "yes"),
        ("floor_distance", 0.0),
        ("floor_distance", float("nan")),
        ("floor_min_share", 0.0),
        ("floor_min_share", 1.5),
        ("floor_max_below", -0.1),
        ("floor_min_area_ratio", 0),
        ("cluster_eps", -1.0),
        ("cluster_min_points", 0),
        ("cluster_min_points", 2.5),
        ("max_piece_share", 0.0),
        ("max_piece_share", 2.0),
        ("nb_neighbors", 0),
        ("std_ratio", 0.0),
        ("radius", 0.0),
        ("min_neighbors", 0),
        ("target_points", 0),
        ("normal_neighbors", 2),
        ("min_points", 0),
        ("seed", -1),
        ("seed", True),
        ("auto_extent", (0.5,)),
        ("auto_extent", (1.0, 0.5)),
        ("auto_extent", (0.1, 5.0)),
    ],
)
def test_config_rejects_bad_values(key, value):
    with pytest.raises(ConfigError, match=f"cleanup.{key}"):
        CleanupConfig(**{key: value})


def test_config_from_dict_round_trip_and_unknown_key():
    config = CleanupConfig.from_dict({"units": "mm", "auto_extent": [0.4, 4], "target_points": 5000})
    assert config.auto_extent == (0.4, 4.0) and config.units == "mm"
    assert CleanupConfig.from_dict(config.to_dict()) == config
    assert dataclasses.replace(config, seed=3).seed == 3
    with pytest.raises(ConfigError, match="unknown key"):
        CleanupConfig.from_dict({"floor": True})
    with pytest.raises(ConfigError, match="allowed: auto, m, cm, mm"):
        CleanupConfig.from_dict({"units": "inch"})


def test_a_body_part_beyond_a_gap_stays_and_clutter_does_not(scene):
    # A one-view scan's lower leg 15 cm from the rest (its thigh hidden): a part of the body; the
    # blob 1.7 m away is not.
    rng = np.random.default_rng(1)
    leg = np.column_stack([rng.normal(0.1, 0.03, 600), rng.normal(0.0, 0.03, 600), rng.uniform(-0.45, -0.15, 600)])
    points = np.concatenate([scene["body"], leg, rng.normal(BLOB_CENTRE, 0.03, (200, 3))])
    config = CleanupConfig(units="m", downsample="none", normals=False, remove_floor=False, statistical_outliers=False, radius_outliers=False)
    kept, _ = clean_scan(points, config=config)
    assert survivors(kept.points, leg).mean() > 0.95 and survivors(kept.points, scene["body"]).mean() > 0.95
    assert np.linalg.norm(kept.points - BLOB_CENTRE, axis=1).min() > 1.0
    alone, _ = clean_scan(points, config=dataclasses.replace(config, join_gap=0.0))
    assert survivors(alone.points, leg).mean() < 0.05
    # A hand held out to the camera, its forearm hidden: 150 points 35 cm in front of the chest.
    chest = BODY_CENTRE + [0.0, -BODY_AXES[1], 0.3]
    hand = rng.normal(chest + [0.0, -0.4, 0.0], 0.025, (150, 3))
    with_hand, _ = clean_scan(np.concatenate([scene["body"], hand]), config=config)
    assert survivors(with_hand.points, hand).mean() > 0.95


def test_a_floor_layer_seen_by_misaligned_cameras_goes_and_the_feet_stay():
    # Four cameras, each seeing the floor 1-2.5 cm off and tilted a degree: a layer 4 cm thick
    # around any one plane, which a 1 cm band left mostly in place (and called body below it).
    rng = np.random.default_rng(14)
    body = ellipsoid_points(8000, BODY_AXES, BODY_CENTRE, rng)
    layers = []
    for k, (shift, tilt) in enumerate([(-0.015, 0.01), (0.0, -0.012), (0.012, 0.008), (0.025, -0.015)]):
        xy = rng.uniform(-1.5, 1.5, (2500, 2))
        layers.append(np.column_stack([xy, shift + tilt * xy[:, k % 2] + rng.normal(0, 0.002, 2500)]))
    points = np.concatenate([body, *layers])
    cleaned, report = clean_scan(points, config=CleanupConfig(units="m", downsample="none", normals=False))
    assert report.floor_plane is not None
    floorish = np.abs(cleaned.points[:, 2]) < 0.05
    assert floorish.sum() < 0.02 * len(cleaned.points)  # nearly all of the layer went
    assert survivors(cleaned.points, body).mean() > 0.97  # the body (its bottom 5 cm above) stays


def test_a_dense_merged_cloud_is_thinned_before_clustering():
    rng = np.random.default_rng(15)
    body = ellipsoid_points(70_000, BODY_AXES, BODY_CENTRE, rng)
    cleaned, report = clean_scan(body, config=CleanupConfig(units="m", remove_floor=False, target_points=20_000, normals=False))
    assert report.steps[0].name == "thin" and report.steps[0].remaining < 45_000
    assert abs(len(cleaned.points) - 20_000) < 0.05 * 20_000
    _, small = clean_scan(body[:30_000], config=CleanupConfig(units="m", remove_floor=False, target_points=20_000, normals=False))
    assert "thin" not in small.removed  # up to three times the target, the steps see every point
