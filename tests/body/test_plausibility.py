"""fusereg.body.plausibility: each documented test passes a fit that explains its scan and fails one that does not."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import trimesh

from fusereg.body.fit import closest_surface
from fusereg.body.plausibility import BodyRegions, PlausibilityConfig, Verdict, assess_fit, body_regions, noise_limits, one_side_share, penetration
from fusereg.errors import ConfigError
from fusereg.landmarks.format import HUMAN_LANDMARKS, Landmarks
from fusereg.shapes import TriangleMesh


@pytest.fixture(scope="module")
def body():
    """An ellipsoid 1.7 m tall as the fitted body, five 'extremities' on it, and their regions."""
    m = trimesh.creation.icosphere(subdivisions=4)
    mesh = TriangleMesh(m.vertices * [0.3, 0.2, 0.85], m.faces, name="body")
    dirs = np.array([[0, 0, 1.0], [-1, 0, 0.3], [-0.3, 0, -1], [0.3, 0, -1], [1, 0, 0.3]])
    unit = m.vertices / np.linalg.norm(m.vertices, axis=1, keepdims=True)
    lm = Landmarks(HUMAN_LANDMARKS, np.argmax(unit @ (dirs / np.linalg.norm(dirs, axis=1, keepdims=True)).T, axis=0))
    return mesh, lm, body_regions(mesh, lm, 0.15)


def _scan(mesh, n=6000, noise=0.002, seed=0):
    rng = np.random.default_rng(seed)
    s = mesh.sample(n, rng)
    return s.points + rng.normal(0, noise, s.points.shape)


def _nearest(mesh, points) -> np.ndarray:
    from scipy.spatial import cKDTree

    return cKDTree(mesh.vertices).query(points)[1]


def _judge(mesh, regions, points, boundary=None, config=None) -> Verdict:
    config = config or PlausibilityConfig()
    dist = closest_surface(mesh.vertices, mesh.faces, points)[2]
    return assess_fit(points, mesh.vertices, mesh.faces, dist, regions, boundary, config)


def test_regions_surround_each_landmark(body):
    _, lm, regions = body
    assert isinstance(regions, BodyRegions) and list(regions.extremities) == list(HUMAN_LANDMARKS)
    for name, i in zip(lm.names, lm.indices):
        assert regions.extremities[name][i] and 0.005 < regions.extremities[name].mean() < 0.2
    assert sorted(regions.limbs) == ["left_foot", "left_hand", "right_foot", "right_hand"]
    for name, mask in regions.limbs.items():
        assert mask[lm.indices[lm.names.index(name)]] and not mask[lm.indices[0]]


def test_a_fit_that_explains_its_scan_is_ok(body):
    mesh, _, regions = body
    verdict = _judge(mesh, regions, _scan(mesh))
    assert verdict.ok and verdict.reasons == () and verdict.status == "ok"
    f = verdict.figures
    assert f["mean_distance_mm"] < 3 and f["far_share"] == 0 and f["uncovered_share"] < 0.01
    assert all(v is not None and v < 5 for v in f["part_distance_mm"].values())
    d = verdict.to_dict()
    assert d["status"] == "ok" and d["score"] == pytest.approx(verdict.score, abs=1e-3)


def test_a_scan_far_from_the_fit_fails_with_its_reasons(body):
    mesh, _, regions = body
    verdict = _judge(mesh, regions, _scan(mesh) * 1.1)  # 8 cm taller, 3 cm wider: a wrong shape
    assert not verdict.ok
    assert any("on average" in r for r in verdict.reasons) and any("more than 30 mm" in r for r in verdict.reasons)


def test_a_misfit_extremity_fails_though_the_mean_is_fine(body):
    mesh, _, regions = body
    points = _scan(mesh)
    # The 'right foot' of the scan points the other way: its points 5 cm off the fit.
    points[regions.extremities["right_foot"][_nearest(mesh, points)]] += [0.0, 0.05, 0.0]
    verdict = _judge(mesh, regions, points)
    assert verdict.figures["mean_distance_mm"] < 15
    assert not verdict.ok and any("right_foot" in r for r in verdict.reasons)
    assert verdict.score > _judge(mesh, regions, _scan(mesh)).score


def _lift_near(mesh, lm, points, name, share, offset):
    """The ``share`` of scan points nearest a landmark moved ``offset`` metres off the surface, along its normal."""
    from scipy.spatial import cKDTree

    tip = mesh.vertices[lm.indices[lm.names.index(name)]]
    normal = tip / np.array([0.3, 0.2, 0.85]) ** 2  # the ellipsoid's
    _, near = cKDTree(points).query(tip, k=int(share * len(points)))
    moved = points.copy()
    moved[near] += offset * normal / np.linalg.norm(normal)
    return moved


def test_a_small_piece_of_scan_the_fit_put_elsewhere_fails(body):
    mesh, lm, regions = body
    # 0.5 % of the scan (a forearm the scan saw raised) 12 cm from the fit: too few points for the
    # far share, the mean or the extremity's mean, but more than a limb's thickness away.
    raised = _judge(mesh, regions, _lift_near(mesh, lm, _scan(mesh), "right_hand", 0.005, 0.12))
    assert raised.figures["misplaced_share"] == pytest.approx(0.005, abs=0.001)
    assert raised.figures["far_share"] < 0.08 and raised.figures["mean_distance_mm"] < 15
    assert not raised.ok and len(raised.reasons) == 1 and "more than 100 mm from the fitted surface" in raised.reasons[0]
    # The same piece 6 cm off (a bent wrist, a hand the model shapes otherwise) is not misplaced.
    bent = _judge(mesh, regions, _lift_near(mesh, lm, _scan(mesh), "right_hand", 0.005, 0.06))
    assert bent.figures["misplaced_share"] == 0 and bent.ok


def test_a_body_part_with_no_scan_fails_unless_unseen(body):
    mesh, _, regions = body
    points = _scan(mesh)
    keep = points[:, 2] < 0.5  # the scan lacks the top of the body
    verdict = _judge(mesh, regions, points[keep])
    assert not verdict.ok and any("of the fitted body" in r for r in verdict.reasons)
    assert verdict.figures["part_distance_mm"]["head_top"] is None  # no scan points there: not judged
    # The same cut marked as a hole's rim: the top is unseen, not missing.
    rim = points[keep][:, 2] > 0.47
    unseen = _judge(mesh, regions, points[keep], boundary=rim)
    assert unseen.figures["uncovered_share"] < verdict.figures["uncovered_share"] / 4


def _front(mesh, seed=0):
    """What a camera on -y sees of the ellipsoid: points and their outward normals."""
    rng = np.random.default_rng(seed)
    s = mesh.sample(6000, rng)
    normals = s.points / np.array([0.3, 0.2, 0.85]) ** 2  # the ellipsoid's outward normals
    return s.points, normals, normals[:, 1] < 0


def test_a_scan_seen_from_one_side_is_judged_on_the_side_the_camera_saw(body):
    # A depth camera sees the front: its outward normals all face it. The far side of the fit has
    # no scan points and is reported unseen, not failed; the side facing the camera is checked.
    mesh, _, regions = body
    points, normals, front = _front(mesh)
    everywhere = _judge_with_normals(mesh, regions, points, normals)
    assert everywhere.ok and 0.4 < everywhere.figures["one_side_share"] < 0.65 and not everywhere.figures["one_view"]
    assert everywhere.figures["unseen_share"] < 0.01
    one_view = _judge_with_normals(mesh, regions, points[front], normals[front])
    f = one_view.figures
    assert one_view.ok, one_view.reasons
    assert f["one_side_share"] > 0.95 and f["one_view"] and f["view"][1] < -0.9  # towards the camera
    assert 0.3 < f["visible_share"] < 0.6 and f["free_space_share"] == 0.0 and f["uncovered_share"] < 0.01
    assert 0.35 < f["unseen_share"] < 0.65  # the far side: the model's guess
    assert one_side_share(np.zeros((3, 3))) == 0.5  # no direction: not one-sided


def test_a_one_view_fit_with_body_where_the_camera_saw_nothing_fails(body):
    # A wrong labelling raised an arm into empty space: every scan point still lies on the fit.
    mesh, _, regions = body
    points, normals, front = _front(mesh)
    keep = front & (points[:, 0] > 0.05)  # the scan lacks the fit's side at x < 0.05
    verdict = _judge_with_normals(mesh, regions, points[keep], normals[keep], PlausibilityConfig(max_uncovered_share=1.0))
    assert verdict.figures["mean_distance_mm"] < 3 and verdict.figures["free_space_share"] > 0.05
    assert not verdict.ok and any("where the camera saw nothing" in r for r in verdict.reasons)


def _judge_with_normals(mesh, regions, points, normals, config=None) -> Verdict:
    dist = closest_surface(mesh.vertices, mesh.faces, points)[2]
    return assess_fit(points, mesh.vertices, mesh.faces, dist, regions, None, config or PlausibilityConfig(), normals)


def test_an_extremity_without_scan_points_is_not_judged(body):
    mesh, _, regions = body
    points = _scan(mesh)
    verdict = _judge(mesh, regions, points[~regions.extremities["left_hand"][_nearest(mesh, points)]], config=PlausibilityConfig(max_uncovered_share=1.0))
    assert verdict.figures["part_distance_mm"]["left_hand"] is None and verdict.ok


def _two_balls(gap: float) -> tuple[TriangleMesh, np.ndarray, np.ndarray]:
    """One mesh of two 10 cm balls whose centres are 0.2 + gap apart (gap < 0: they overlap)."""
    ball = trimesh.creation.icosphere(subdivisions=3, radius=0.1)
    n = len(ball.vertices)
    v = np.vstack([ball.vertices, ball.vertices + [0.2 + gap, 0, 0]])
    a = np.arange(2 * n) < n
    return TriangleMesh(v, np.vstack([ball.faces, ball.faces + n]), name="balls"), a, ~a


def test_penetration_counts_limbs_deep_in_each_other_not_touching_ones():
    deep, a, b = _two_balls(-0.08)  # 8 cm of one inside the other
    assert penetration(deep.vertices, deep.faces, a, b, 0.02) > 0.05
    pressed, a, b = _two_balls(-0.005)  # pressed 5 mm together, as a hand on a hip
    assert penetration(pressed.vertices, pressed.faces, a, b, 0.02) == 0.0
    apart, a, b = _two_balls(0.1)
    assert penetration(apart.vertices, apart.faces, a, b, 0.02) == 0.0


def test_a_hand_or_foot_pressed_on_a_limb_is_contact_not_penetration():
    # A foot (the part of one ball within 12 cm of its side facing the other) pressed 5 cm into a knee.
    pressed, a, b = _two_balls(-0.05)
    assert penetration(pressed.vertices, pressed.faces, a, b, 0.02) > 0.02
    foot = a & (np.linalg.norm(pressed.vertices - [0.1, 0, 0], axis=1) < 0.12)
    assert foot.any() and not foot.all()
    assert penetration(pressed.vertices, pressed.faces, a, b, 0.02, ends=foot) == 0.0
    assert penetration(pressed.vertices, pressed.faces, b, a, 0.02, ends=foot) == 0.0  # the knee in the foot too
    deep, a, b = _two_balls(-0.08)  # shafts through each other still count
    ends = a & (deep.vertices[:, 0] < -0.09)  # the far end of one limb only
    assert penetration(deep.vertices, deep.faces, a, b, 0.02, ends=ends) > 0.05


def test_knees_and_elbows_bent_as_no_joint_bends_fail_the_fit(body):
    mesh, _, regions = body
    points = _scan(mesh)
    dist = closest_surface(mesh.vertices, mesh.faces, points)[2]
    calm = {"knee.L": (10.0, 3.0), "knee.R": (40.0, -5.0), "elbow.L": (90.0, 44.0), "elbow.R": (20.0, 0.0)}
    ok = assess_fit(points, mesh.vertices, mesh.faces, dist, regions, bends=calm)
    assert ok.ok and ok.figures["bend_deg"]["elbow.L"] == [90.0, 44.0]
    side = assess_fit(points, mesh.vertices, mesh.faces, dist, regions, bends=calm | {"elbow.R": (146.0, 55.0)})
    assert not side.ok and any("right elbow 55 degrees" in r and "turned about its own bone" in r for r in side.reasons)
    knee = assess_fit(points, mesh.vertices, mesh.faces, dist, regions, bends=calm | {"knee.R": (131.0, 36.0)})
    assert not knee.ok and any("right knee 36 degrees, limit 35" in r for r in knee.reasons)  # at 131 degrees of bend
    squat = assess_fit(points, mesh.vertices, mesh.faces, dist, regions, bends=calm | {"knee.R": (136.0, 30.0)})
    assert squat.ok  # a deeply bent knee reads its thigh's twist loosely
    backwards = assess_fit(points, mesh.vertices, mesh.faces, dist, regions, bends=calm | {"knee.L": (-149.0, 10.0)})
    assert not backwards.ok and any("left knee -149 degrees" in r and "backwards" in r for r in backwards.reasons)


def _crossed_legs(regions, **kwargs) -> Verdict:
    """The verdict on two balls 8 cm inside each other taken for the legs (``kwargs`` to assess_fit)."""
    balls, a, b = _two_balls(-0.08)
    crossed = BodyRegions({name: np.zeros(len(balls.vertices), bool) for name in regions.extremities}, {"right_foot": a, "left_foot": b})
    points = _scan(balls, 4000, 0.0)
    dist = closest_surface(balls.vertices, balls.faces, points)[2]
    return assess_fit(points, balls.vertices, balls.faces, dist, crossed, config=PlausibilityConfig(max_uncovered_share=1.0, max_part_distance=1.0), **kwargs)


def test_limbs_through_each_other_fail_the_fit(body):
    verdict = _crossed_legs(body[2])
    assert verdict.figures["penetration"]["legs"] > 0.05 and "arms" not in verdict.figures["penetration"]
    assert not verdict.ok and any("pass through each other" in r for r in verdict.reasons)


@pytest.mark.parametrize(
    "key, value",
    [
        ("max_mean_distance", 0.0),
        ("far", -1.0),
        ("max_far_share", 1.5),
        ("misplaced_distance", 0.0),
        ("max_misplaced_share", 1.1),
        ("max_uncovered_share", -0.1),
        ("part_radius", 0.0),
        ("min_part_points", 0),
        ("penetration_depth", 0.0),
        ("max_elbow_side", 0.0),
        ("min_bend", 170.0),
        ("knee_side_per_bend", -1.0),
        ("max_penetration", 2.0),
        ("one_view_share", 1.5),
        ("free_space_gap", 0.0),
        ("max_free_space_share", -0.5),
    ],
)
def test_limits_are_validated(key, value):
    with pytest.raises(ConfigError, match=f"checks.{key}"):
        PlausibilityConfig(**{key: value})


# --- limits that know the capture's noise ------------------------------------------------------


def test_the_distance_limits_grow_with_the_captures_thickness_and_the_shape_tests_stay():
    base = PlausibilityConfig()
    assert noise_limits(base, None) == base and noise_limits(base, 0.005) == base  # up to noise_reference: as documented
    thick = noise_limits(base, 0.040)  # a surface doubled 4 cm apart by misaligned cameras
    extra = 0.040 - base.noise_reference
    assert thick.max_mean_distance == pytest.approx(base.max_mean_distance + base.mean_noise_gain * extra)
    assert thick.far == pytest.approx(base.far + base.far_noise_gain * extra)
    assert thick.misplaced_distance == pytest.approx(base.misplaced_distance + base.misplaced_noise_gain * extra)
    assert thick.max_part_distance == pytest.approx(base.max_part_distance + base.part_noise_gain * extra)
    for name in ("max_far_share", "max_misplaced_share", "max_uncovered_share", "penetration_depth", "max_penetration", "free_space_gap"):
        assert getattr(thick, name) == getattr(base, name), name


def test_a_right_fit_of_a_doubled_surface_passes_only_when_the_thickness_is_known(body):
    # Two copies of the surface 3.5 cm apart (two cameras calibrated apart): the fit lies in
    # between, 1.75 cm from every scan point.
    mesh, _, regions = body
    rng = np.random.default_rng(5)
    s = mesh.sample(6000, rng)
    from fusereg.geometry.differential import vertex_normals

    n = vertex_normals(mesh.vertices, mesh.faces)[_nearest(mesh, s.points)]
    side = np.where(rng.random(len(s.points)) < 0.5, 1.0, -1.0)[:, None]
    points = s.points + 0.0175 * side * n + rng.normal(0, 0.003, s.points.shape)
    dist = closest_surface(mesh.vertices, mesh.faces, points)[2]
    plain = assess_fit(points, mesh.vertices, mesh.faces, dist, regions)
    known = assess_fit(points, mesh.vertices, mesh.faces, dist, regions, thickness=0.04)
    assert not plain.ok and known.ok, (plain.reasons, known.reasons)
    assert known.figures["limits_mm"]["mean_distance"] > plain.figures["limits_mm"]["mean_distance"] == 15.0
    assert known.figures["thickness_mm"] == 40.0 and plain.figures["thickness_mm"] is None


def test_a_thick_capture_does_not_excuse_limbs_through_each_other(body):
    verdict = _crossed_legs(body[2], thickness=0.06)
    assert not verdict.ok and any("pass through each other" in r for r in verdict.reasons)


def test_legs_turned_about_their_bones_fail_the_fit_and_arms_do_not(body):
    mesh, _, regions = body
    points = _scan(mesh)
    dist = closest_surface(mesh.vertices, mesh.faces, points)[2]
    calm = {"hip.L": 5.0, "knee.L": -3.0, "shoulder.L": 99.0, "elbow.L": 75.0, "hip.R": -2.0, "knee.R": 1.0, "shoulder.R": -80.0, "elbow.R": 0.0}
    ok = assess_fit(points, mesh.vertices, mesh.faces, dist, regions, twists=calm)
    assert ok.ok and ok.figures["twist_deg"]["shoulder.L"] == 99.0  # a hand on the head turns the upper arm that far
    twisted = assess_fit(points, mesh.vertices, mesh.faces, dist, regions, twists=calm | {"hip.R": 105.0})
    assert not twisted.ok and any("thigh right 105 degrees" in r for r in twisted.reasons)
