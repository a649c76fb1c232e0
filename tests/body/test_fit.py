"""fusereg.body.fit: an Anny body fitted to a virtual scan of a known Anny body, by its true correspondences.

The scan's truth (triangle, barycentric per body point) is the exact correspondence a perfect
template map would give, so what is left is the fit itself: it should find the body the scan was
taken of, in any frame, and shrug off a share of wrong correspondences.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fusereg.body import random_body
from fusereg.body.fit import BodyFit, FitConfig, closest_surface, fit_body
from fusereg.errors import ConfigError, FuseregError
from fusereg.pipeline.kinds import KINDS, file_hash
from fusereg.scan.scanner import scan_mesh
from fusereg.shapes import surface_points

# No nearest-surface rounds: on exact correspondences they add seconds, not accuracy (measured:
# 2.4 mm mean vertex error without, 2.2-3.5 mm with 1-4 rounds). About 7 s a fit on one CPU thread.
FAST = FitConfig(refine_rounds=0)
N_POINTS = 3000


@pytest.fixture(scope="module")
def known(anny_body):
    """A seeded Anny body, its virtual body-scanner scan and 3000 of its body points with their truth."""
    phenotype, pose_dict = random_body(3, anny_body)
    pose = np.zeros((anny_body.n_joints, 3))
    pose[anny_body.joint_index(list(pose_dict))] = np.array(list(pose_dict.values()))
    params = anny_body.params(shape=[phenotype[k] for k in anny_body.shape_labels], pose=pose)
    truth = anny_body.forward(params)
    scan = scan_mesh(truth.mesh(), "body_scanner", seed=3)
    pick = np.random.default_rng(0).choice(np.flatnonzero(scan.is_body), N_POINTS, replace=False)
    return {
        "params": params,
        "vertices": truth.vertices,
        "points": scan.points[pick],
        "triangle": scan.triangle[pick],
        "barycentric": scan.barycentric[pick],
    }


@pytest.fixture(scope="module")
def fitted(anny_body, known) -> BodyFit:
    return fit_body(anny_body, known["points"], known["triangle"], known["barycentric"], config=FAST, progress=False)


def _v2v_mm(a, b) -> float:
    return float(1000 * np.linalg.norm(a - b, axis=1).mean())


def test_fit_recovers_the_scanned_body(anny_body, known, fitted):
    # Measured: 2.4 mm mean vertex error, 1.4 mm scan to surface (the scan's own noise is 0.6 mm).
    assert _v2v_mm(fitted.vertices, known["vertices"]) < 10.0
    assert 1000 * fitted.surface_distance.mean() < 3.0
    assert 1000 * fitted.residual.mean() < 6.0
    # The fit is a body of the model: its vertices are the forward pass of its parameters.
    assert fitted.params.model == "anny" and fitted.params.scale == 1.0
    np.testing.assert_allclose(fitted.vertices, anny_body.forward(fitted.params).vertices, atol=1e-12)
    np.testing.assert_array_equal(fitted.faces, anny_body.faces)
    assert fitted.mesh().vertices.shape == (anny_body.n_vertices, 3)
    # Per-point figures agree with the fitted body.
    m = surface_points(fitted.vertices, fitted.faces, known["triangle"], known["barycentric"])
    np.testing.assert_allclose(fitted.residual, np.linalg.norm(known["points"] - m, axis=1), atol=1e-12)
    assert fitted.residual.shape == fitted.surface_distance.shape == fitted.weight.shape == (N_POINTS,)
    assert (fitted.surface_distance <= fitted.residual + 1e-6).all()  # the nearest surface point is nearer
    # ... and is kept: exactly what closest_surface gives for the fitted body and the scan points.
    tri, bary, dist = closest_surface(fitted.vertices, fitted.faces, known["points"])
    np.testing.assert_array_equal(fitted.surface_triangle, tri)
    np.testing.assert_array_equal(fitted.surface_barycentric, bary)
    np.testing.assert_array_equal(fitted.surface_distance, dist)
    assert fitted.surface_triangle.dtype == np.int64 and fitted.surface_barycentric.shape == (N_POINTS, 3)
    assert ((fitted.weight >= 0) & (fitted.weight <= 1)).all()
    # Only the large joints move; each stage lowers the loss.
    assert not fitted.params.pose[~np.isin(np.arange(anny_body.n_joints), anny_body.joint_index(anny_body.fit_joints))].any()
    assert fitted.losses["global"] > fitted.losses["pose"] > fitted.losses["shape"]
    assert fitted.seconds > 0


def test_fit_finds_the_body_in_a_rotated_and_moved_frame(anny_body, known):
    # 118 degrees about a skew axis and 2.6 m away: an optimizer started at identity would not
    # get there; the closed-form (Umeyama) start does.
    motion = Rotation.from_rotvec([0.4, -1.9, 0.7])
    shift = np.array([0.8, -1.5, 2.0])
    points = motion.apply(known["points"]) + shift
    fit = fit_body(anny_body, points, known["triangle"], known["barycentric"], config=FAST, progress=False)
    # Measured: 2.3 mm.
    assert _v2v_mm(fit.vertices, motion.apply(known["vertices"]) + shift) < 10.0
    assert 1000 * fit.surface_distance.mean() < 3.0


def test_wrong_correspondences_are_down_weighted(anny_body, known):
    rng = np.random.default_rng(1)
    bad = rng.choice(N_POINTS, N_POINTS // 10, replace=False)
    good = np.setdiff1d(np.arange(N_POINTS), bad)
    triangle, barycentric = known["triangle"].copy(), known["barycentric"].copy()
    triangle[bad] = rng.integers(0, len(anny_body.faces), len(bad))
    barycentric[bad] = rng.dirichlet(np.ones(3), len(bad))
    fit = fit_body(anny_body, known["points"], triangle, barycentric, config=FAST, progress=False)
    # Measured: 2.4 mm (as without the bad 10 %); weights 0.005 (bad) against 0.99 (good).
    assert _v2v_mm(fit.vertices, known["vertices"]) < 15.0
    assert fit.weight[bad].mean() < 0.2
    assert fit.weight[good].mean() > 0.8
    assert np.median(fit.residual[good]) < 0.01 < np.median(fit.residual[bad])


def test_shape_stays_within_the_model_bounds(anny_body, known):
    # A scan 1.6 times as wide and deep as the body: no Anny phenotype is that broad, so the fit
    # pushes shape values against their bounds (measured: muscle at 0, weight near 1).
    centre = known["points"].mean(axis=0)
    wide = centre + (known["points"] - centre) * [1.6, 1.6, 1.0]
    config = FitConfig(pose_steps=20, shape_steps=40, refine_rounds=0)
    fit = fit_body(anny_body, wide, known["triangle"], known["barycentric"], config=config, progress=False)
    lo, hi = anny_body.shape_bounds
    shape = fit.params.shape
    assert ((shape >= lo) & (shape <= hi)).all(), dict(zip(anny_body.shape_labels, shape))
    assert (np.isclose(shape, lo) | np.isclose(shape, hi)).any()  # the bounds were reached, and held


def test_stages_of_zero_steps_are_skipped(anny_body, known):
    config = FitConfig(global_steps=0, pose_steps=0, shape_steps=0, refine_rounds=0)
    fit = fit_body(anny_body, known["points"][:500], known["triangle"][:500], known["barycentric"][:500], config=config, progress=False)
    np.testing.assert_array_equal(fit.params.shape, anny_body.shape_default)
    assert not fit.params.pose.any()


@pytest.mark.parametrize(
    "changes, field",
    [
        ({"global_steps": -1}, "global_steps"),
        ({"pose_steps": -5}, "pose_steps"),
        ({"refine_rounds": -1}, "refine_rounds"),
        ({"optimizer": "sgd"}, "optimizer"),
        ({"lbfgs_iter": 0}, "lbfgs_iter"),
        ({"lr": 0.0}, "lr"),
        ({"sigma": -0.01}, "sigma"),
        ({"pose_prior": -1.0}, "pose_prior"),
        ({"min_confidence": 1.0}, "min_confidence"),
        ({"hinge_prior": -1.0}, "hinge_prior"),
        ({"hinge_free_deg": 90.0}, "hinge_free_deg"),
        ({"refine_min_gain": 1.0}, "refine_min_gain"),
    ],
)
def test_fit_config_refuses_bad_settings(changes, field):
    with pytest.raises(ConfigError, match=rf"fit\.{field}"):
        FitConfig(**changes)


def test_fit_refuses_bad_inputs(anny_body, known):
    x, tri, bary = known["points"][:100], known["triangle"][:100], known["barycentric"][:100]

    def fails(match, points=x, triangle=tri, barycentric=bary, **kwargs):
        with pytest.raises(FuseregError, match=match):
            fit_body(anny_body, points, triangle, barycentric, progress=False, **kwargs)

    nan = x.copy()
    nan[7, 1] = np.nan
    fails("NaN or Inf", points=nan)
    fails(r"100 scan points but triangle \(99,\)", triangle=tri[:99])
    fails(r"barycentric \(100, 2\)", barycentric=bary[:, :2])
    fails(r"expected \(P, 3\) scan points", points=x[:, :2])
    fails(r"expected \(P, 3\) scan points", points=np.zeros((0, 3)), triangle=tri[:0], barycentric=bary[:0])
    out_of_range = tri.copy()
    out_of_range[3] = len(anny_body.faces)
    fails(rf"triangle indices outside \[0, {len(anny_body.faces)}\).*anny template", triangle=out_of_range)
    floor = tri.copy()
    floor[0] = -1  # a scanner's floor / outlier points: not body correspondences
    fails("triangle indices outside", triangle=floor)
    fails(r"100 scan points but \(3,\) confidences", confidence=np.ones(3))
    fails("only 5 correspondences above confidence 0.5", confidence=np.r_[np.ones(5), np.zeros(95)], config=FitConfig(min_confidence=0.5))


def test_body_fit_kind_round_trips_exactly(tmp_path, fitted):
    kind = KINDS["body_fit"]
    assert isinstance(fitted, kind.types)
    path = tmp_path / f"fit{kind.suffix}"
    kind.save(fitted, path)
    back = kind.load(path)
    assert isinstance(back, BodyFit)
    for field in ("vertices", "faces", "residual", "surface_distance", "surface_triangle", "surface_barycentric", "weight"):
        a, b = getattr(fitted, field), getattr(back, field)
        assert a.dtype == b.dtype, field
        np.testing.assert_array_equal(a, b, err_msg=field)
    for field in ("shape", "pose", "rotation", "translation"):
        np.testing.assert_array_equal(getattr(fitted.params, field), getattr(back.params, field), err_msg=field)
    assert (back.params.model, back.params.scale) == (fitted.params.model, fitted.params.scale)
    assert back.losses == fitted.losses and back.seconds == fitted.seconds
    # Equal values give equal files (the pipeline's cache relies on it).
    again = tmp_path / f"again{kind.suffix}"
    kind.save(back, again)
    assert file_hash(again) == file_hash(path)


@pytest.mark.slow
def test_refine_rounds_stop_once_a_round_gains_too_little(anny_body, known):
    args = (anny_body, known["points"], known["triangle"], known["barycentric"])
    every = fit_body(*args, config=FitConfig(pose_steps=20, shape_steps=20, refine_rounds=6, refine_steps=5), progress=False)
    early = fit_body(*args, config=FitConfig(pose_steps=20, shape_steps=20, refine_rounds=6, refine_steps=5, refine_min_gain=0.5), progress=False)
    rounds = lambda fit: [k for k in fit.losses if k.startswith("refine")]
    assert rounds(every) == [f"refine{k}" for k in range(1, 7)]
    assert 2 <= len(rounds(early)) < 6 and rounds(early) == rounds(every)[: len(rounds(early))]
    last, before = (early.losses[k] for k in rounds(early)[-1:-3:-1])
    assert before - last < 0.5 * abs(before)  # it stopped at the first round that gained little


def test_point_to_plane_rounds_undo_a_slide_along_the_surface(anny_body, known):
    # Correspondences all slid 4 cm up the template's surface: the correspondence stages land the
    # body on the scan's surface but slid along it. Point-to-plane refine rounds let it slide
    # back; point-to-point rounds hold it near each round's points and creep.
    from fusereg.body.fit import closest_surface
    from fusereg.geometry.differential import outward_normals
    from fusereg.shapes import PointCloud

    template = anny_body.template()
    true_points = surface_points(template.vertices, anny_body.faces, known["triangle"], known["barycentric"])
    slid_tri, slid_bary, _ = closest_surface(template.vertices, anny_body.faces, true_points + [0.0, 0.0, 0.04])
    normals = outward_normals(PointCloud(known["points"]))
    rounds = FitConfig(refine_rounds=8)
    mm = {}
    for weight in (1.0, rounds.tangential_weight):
        config = dataclasses.replace(rounds, tangential_weight=weight)
        fit = fit_body(anny_body, known["points"], slid_tri, slid_bary, config=config, progress=False, normals=normals)
        mm[weight] = _v2v_mm(fit.vertices, known["vertices"])
    # Measured: 17.7 mm point-to-point, 4.1 mm point-to-plane.
    assert mm[rounds.tangential_weight] < 10.0 and mm[rounds.tangential_weight] < 0.7 * mm[1.0], mm


def test_scan_boundary_finds_the_rim_of_a_hole():
    from fusereg.body.fit import scan_boundary

    # A unit sphere sampled evenly, its top cap (z > 0.8) cut away: the points at the cut are the rim.
    n = 6000
    k = np.arange(n) + 0.5
    z = 1 - 2 * k / n
    r = np.sqrt(1 - z**2)
    points = np.c_[r * np.cos(np.pi * (1 + 5**0.5) * k), r * np.sin(np.pi * (1 + 5**0.5) * k), z]
    points = points[points[:, 2] < 0.8]
    rim = scan_boundary(points, points, radius=0.1)
    assert rim[points[:, 2] > 0.77].mean() > 0.8
    assert not rim[points[:, 2] < 0.6].any()


@pytest.mark.slow
def test_fit_ignores_body_parts_over_a_hole(anny_body, known):
    # The top 5 cm of the head cut from the scan, as a scanner that cannot see it: without the
    # rim mask, the model -> scan term pulls the head's top down to the rim of the hole.
    from fusereg.body.fit import scan_boundary
    from fusereg.geometry.differential import outward_normals
    from fusereg.shapes import PointCloud

    up = anny_body.up
    keep = known["points"] @ up < (known["vertices"] @ up).max() - 0.05
    points, tri, bary = known["points"][keep], known["triangle"][keep], known["barycentric"][keep]
    normals = outward_normals(PointCloud(points))
    config = FitConfig(refine_rounds=8)
    top = known["vertices"] @ up > (known["vertices"] @ up).max() - 0.05
    mm = {}
    for masked in (False, True):
        boundary = scan_boundary(points, normals) if masked else None
        fit = fit_body(anny_body, points, tri, bary, config=config, progress=False, normals=normals, boundary=boundary)
        mm[masked] = _v2v_mm(fit.vertices[top], known["vertices"][top])
    # Measured: 5.3 mm without the mask, 3.5 mm with it.
    assert mm[True] < 0.8 * mm[False], mm


def test_tangential_weight_is_checked():
    for bad in (-0.1, 1.5):
        with pytest.raises(ConfigError, match="tangential_weight"):
            FitConfig(tangential_weight=bad)


def test_orient_stage_turns_the_limbs_the_way_their_points_lie(anny_body):
    """A deep squat (thighs 105-120 degrees forward, knees 130-145): the orient stage alone, from
    the parts' closed-form rotations, points each thigh and shin the way the true body does; a
    pose stage from the rest pose fell into kneeling on such correspondences."""
    from fusereg.body.poses import hard_body

    _, params = hard_body(7, "squatting", body=anny_body)
    truth = anny_body.forward(params)
    scan = scan_mesh(truth.mesh(), "body_scanner", seed=7)
    pick = np.random.default_rng(0).choice(np.flatnonzero(scan.is_body), N_POINTS, replace=False)
    only_orient = FitConfig(global_steps=0, pose_steps=0, shape_steps=0, refine_rounds=0)
    fit = fit_body(anny_body, scan.points[pick], scan.triangle[pick], scan.barycentric[pick], config=only_orient, progress=False)
    rest = anny_body.forward(anny_body.params(pose=np.zeros((anny_body.n_joints, 3)))).joints
    fitted = anny_body.forward(fit.params).joints
    for side in ("L", "R"):
        for bone, child in (("upperleg01", "lowerleg01"), ("lowerleg01", "foot")):
            a, b = anny_body.joint_index([f"{bone}.{side}", f"{child}.{side}"])
            want = truth.joints[b] - truth.joints[a]
            got, start = fitted[b] - fitted[a], rest[b] - rest[a]
            angle = lambda u, v: np.degrees(np.arccos(u @ v / np.linalg.norm(u) / np.linalg.norm(v)))
            if bone == "upperleg01":
                assert angle(start, want) > 60  # the thighs are far from the rest pose
            assert angle(got, want) < 20, f"{bone}.{side}: {angle(got, want):.0f} degrees off"
    assert fit.losses["orient"] < fit.losses.get("global", np.inf)


@pytest.mark.slow
@pytest.mark.parametrize("seen_from", ["front", "back"])
def test_a_one_view_fit_holds_only_the_side_the_camera_saw_to_the_scan(anny_body, known, seen_from):
    # One side of the body only, as a depth camera sees it. Without the view, the model -> scan
    # term pulls every hidden vertex whose nearest scan point is no rim towards the seen side;
    # with it, only the vertices facing the camera are held to the scan.
    from fusereg.body.fit import scan_boundary
    from fusereg.geometry.differential import outward_normals
    from fusereg.geometry.visibility import one_view_direction
    from fusereg.shapes import PointCloud

    front = np.cross(anny_body.left, anny_body.up)
    toward = front if seen_from == "front" else -front
    all_normals = outward_normals(PointCloud(known["points"]))
    keep = all_normals @ toward > 0.3
    points, tri, bary, normals = known["points"][keep], known["triangle"][keep], known["barycentric"][keep], all_normals[keep]
    view = one_view_direction(normals)
    assert view is not None and view @ toward > 0.8
    config = FitConfig(refine_rounds=8)
    boundary = scan_boundary(points, normals)
    hidden = known["vertices"] @ toward < np.median(known["vertices"] @ toward)
    mm = {}
    for seen in (None, view):
        fit = fit_body(anny_body, points, tri, bary, config=config, progress=False, normals=normals, boundary=boundary, view=seen)
        mm[seen is not None] = _v2v_mm(fit.vertices[hidden], known["vertices"][hidden])
    # Measured, the hidden half's vertex error without and with the view: seen from the back
    # (the face and chest hidden) 40.7 and 23.5 mm; from the front, 3.2 and 4.0 mm.
    if seen_from == "back":
        assert mm[True] < 0.8 * mm[False], mm
    else:
        assert mm[True] < mm[False] + 1.5, mm


def test_the_hinge_prior_keeps_an_elbow_in_its_plane(anny_body):
    # Correspondences of a body whose left elbow is bent 60 degrees sideways (a pose no arm takes):
    # without the prior the fit follows them part way; with it the forearm stays near its plane.
    key, joint, _, lower, axis = next(h for h in anny_body.hinges() if h[0] == "elbow.L")
    pose = np.zeros((anny_body.n_joints, 3))
    pose[joint] = np.radians(-60.0) * np.cross(lower, axis)  # a turn carrying the forearm along the axis
    truth = anny_body.forward(anny_body.params(pose=pose))
    rng = np.random.default_rng(0)
    tri = rng.integers(0, len(anny_body.faces), 4000)
    bary = rng.dirichlet(np.ones(3), len(tri))
    points = surface_points(truth.vertices, anny_body.faces, tri, bary)
    assert abs(anny_body.joint_bends(pose)[key][1]) == pytest.approx(60.0, abs=1.0)
    side = {}
    for weight in (0.0, 1.0):
        fit = fit_body(anny_body, points, tri, bary, config=dataclasses.replace(FAST, shape_steps=0, hinge_prior=weight), progress=False)
        side[weight] = abs(anny_body.joint_bends(fit.params.pose)[key][1])
    # Measured: 28 degrees without (the pose prior trades part of it for a turned upper arm), 15 with.
    assert side[0.0] > 24.0 and side[1.0] < 18.0
