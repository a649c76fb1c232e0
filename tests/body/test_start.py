"""fusereg.body.start: canonical poses, placements of the standing body in a scan's own frame, and
coarse-fitted starts that need no landmarks."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fusereg.body.plausibility import Verdict, body_regions
from fusereg.body.start import CANONICAL_POSES, SAME_BODY, BodyStart, StartConfig, body_starts, canonical_pose, coarse_sample, place_canonical, up_candidates
from fusereg.errors import ConfigError

#: A camera's frame: the model's z up becomes -y (image rows run down), its front (-y) becomes -z.
CAMERA = Rotation.from_matrix(np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])).as_matrix()


def _arm_angles(body, pose):
    """Each upper arm's angle below horizontal (degrees) and its elbow's bend (degrees)."""
    joints = body.forward(body.params(pose=pose)).joints
    out = {}
    for side, names in body.arm_joints.items():
        s, e, w = joints[body.joint_index(names)]
        upper, fore = (e - s) / np.linalg.norm(e - s), (w - e) / np.linalg.norm(w - e)
        out[side] = (np.degrees(np.arcsin(-upper @ body.up)), np.degrees(np.arccos(np.clip(upper @ fore, -1, 1))))
    return out


@pytest.mark.parametrize("name", list(CANONICAL_POSES))
def test_canonical_poses_hold_the_arms_out_straight_at_their_angle(anny_body, name):
    for side, (below, bend) in _arm_angles(anny_body, canonical_pose(anny_body, name)).items():
        assert below == pytest.approx(CANONICAL_POSES[name], abs=1.0), side
        assert bend < 2.0, side  # Anny's rest pose bends the elbows; a scanned person holds them straight


def test_up_candidates_start_with_the_long_axis():
    rng = np.random.default_rng(0)
    points = rng.normal(size=(2000, 3)) * [0.2, 0.9, 0.1]
    first = up_candidates(points)[0]
    assert abs(first[1]) > 0.99 and len(up_candidates(points)) == 4


def _camera_scan(body, pose_name, seed, n=8000):
    """A body in a canonical pose with a seeded phenotype, as ``n`` area-uniform points of its
    surface (and their outward normals) in a camera's frame (y down), and its true up and front there."""
    from fusereg.body import random_body
    from fusereg.geometry.differential import face_normals

    phenotype, _ = random_body(seed, body)
    params = body.params(shape=[phenotype[k] for k in body.shape_labels], pose=canonical_pose(body, pose_name))
    out = body.forward(params)
    samples = out.mesh().sample(n, np.random.default_rng(seed))
    points = samples.points @ CAMERA.T + [0.1, -0.2, 2.5]
    normals = face_normals(out.vertices, out.faces[samples.face_ids]) @ CAMERA.T
    return points, normals, CAMERA @ body.up, CAMERA @ np.cross(body.left, body.up)


def test_the_best_placement_finds_up_and_front_in_a_camera_frame(anny_body):
    points, _, up, front = _camera_scan(anny_body, "T", seed=3, n=3000)
    best = place_canonical(anny_body, points)[0]
    assert best.up @ up > np.cos(np.radians(15))
    assert best.front @ front > np.cos(np.radians(45))
    assert best.pose == "T"


def test_body_starts_fit_a_body_in_a_camera_frame_without_landmarks(anny_body):
    from fusereg.body.fit import closest_surface

    points, normals, _, _ = _camera_scan(anny_body, "A", seed=5)
    template = anny_body.template()
    regions = body_regions(template, anny_body.landmarks(template))
    starts = body_starts(anny_body, points, normals, regions, StartConfig(sample_points=1500, max_coarse=2))
    best = starts[0]
    assert best.route == "canonical" and best.verdict.ok
    fitted = anny_body.forward(best.params)
    assert closest_surface(fitted.vertices, fitted.faces, points)[2].mean() < 0.015  # a coarse fit: millimetres, not decimetres
    assert [s.score for s in starts if s.verdict.ok] == sorted(s.score for s in starts if s.verdict.ok)
    # A start whose coarse body a better one already holds is not offered for a second full fit.
    bodies = [anny_body.forward(s.params).vertices for s in starts]
    for i in range(len(bodies)):
        for j in range(i):
            assert np.linalg.norm(bodies[i] - bodies[j], axis=1).mean() > SAME_BODY


def test_a_start_round_trips_through_plain_data(anny_body):
    verdict = Verdict("failed", ("too far",), {"mean_distance_mm": 20.0, "part_distance_mm": {"head_top": 30.0}})
    start = BodyStart("canonical", anny_body.params(pose=canonical_pose(anny_body, "T")), verdict, {"pose": "T"})
    again = BodyStart.from_dict(start.to_dict())
    assert again.route == "canonical" and again.info == {"pose": "T"} and again.score == start.score == 50.0
    np.testing.assert_array_equal(again.params.pose, start.params.pose)


def test_the_coarse_cloud_is_seeded_and_shared():
    a, b = coarse_sample(10_000), coarse_sample(10_000)
    np.testing.assert_array_equal(a, b)
    assert len(a) == StartConfig().sample_points and np.all(np.diff(a) > 0)
    np.testing.assert_array_equal(coarse_sample(500), np.arange(500))


@pytest.mark.parametrize(
    "changes, message",
    [({"poses": ("A", "lotus")}, "start.poses"), ({"sample_points": 10}, "sample_points"), ({"azimuth_step": 0}, "azimuth_step"), ({"max_coarse": 0}, "max_coarse")],
)
def test_bad_start_settings_are_refused(changes, message):
    with pytest.raises(ConfigError, match=message):
        StartConfig(**changes)


def test_a_start_posed_to_a_captures_joints_is_coarse_fitted_and_kept(anny_body):
    from fusereg.geometry.alignment import umeyama

    points, normals, _, _ = _camera_scan(anny_body, "A", seed=6)
    template = anny_body.template()
    regions = body_regions(template, anny_body.landmarks(template))
    # The body posed to the joints, in the scan's frame: the truth's own pose, placed there.
    from fusereg.body import random_body

    posed = anny_body.params_of(*random_body(6, anny_body)).replace(pose=canonical_pose(anny_body, "A"))
    fit = umeyama(anny_body.forward(posed).vertices, anny_body.forward(posed).vertices @ CAMERA.T + [0.1, -0.2, 2.5], with_scale=False)
    placed = posed.replace(rotation=Rotation.from_matrix(fit.rotation).as_rotvec(), translation=fit.translation)
    starts = body_starts(anny_body, points, normals, regions, StartConfig(sample_points=1500, max_coarse=1), extra=(("joints", placed, {"joints": "file"}),))
    joints = [s for s in starts if s.route == "joints"]
    assert len(joints) == 1 and joints[0].info["joints"] == "file" and joints[0].verdict.ok
    # The canonical start is kept only where its coarse body is another one than the joints'.
    assert starts[0].route == "joints" and {s.route for s in starts} <= {"joints", "canonical"}
