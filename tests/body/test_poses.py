"""fusereg.body.poses: seeded Anny bodies in hard poses (contacts, folded limbs, lying)."""

from __future__ import annotations

import numpy as np
import pytest

from fusereg.body.poses import HARD_POSES, hard_body, hard_pose
from fusereg.errors import ConfigError

_HAND_BONES = ("wrist", "finger", "metacarpal")
_HIP_BONES = ("root", "pelvis", "spine05", "spine04", "upperleg01", "upperleg02")


@pytest.fixture(scope="module")
def bodies(anny_body):
    """pose name -> (seed, BodyParams, BodyOutput) for seeds 0..9 (the default pose of each)."""
    out = {}
    for seed in range(len(HARD_POSES)):
        name, params = hard_body(seed, body=anny_body)
        out[name] = (seed, params, anny_body.forward(params))
    return out


def _part(body, prefixes, side=None) -> np.ndarray:
    """Vertex ids whose heaviest bone starts with one of ``prefixes`` (on ``side``)."""
    labels = np.array(body.bone_labels)[body.weights.argmax(axis=1)]
    keep = [label.startswith(prefixes) and (side is None or label.endswith(f".{side}")) for label in labels]
    return np.flatnonzero(keep)


def _nearest(a: np.ndarray, b: np.ndarray) -> float:
    """Metres: the smallest distance between a point of ``a`` (n, 3) and one of ``b`` (m, 3)."""
    from scipy.spatial import cKDTree

    return float(cKDTree(b).query(a)[0].min())


def _landmark(body, out, name: str) -> np.ndarray:
    return out.vertices[body.landmark_indices[name]]


def _joint(body, out, name: str) -> np.ndarray:
    return out.joints[body.bone_labels.index(name)]


def _knee_bend(body, out, side: str) -> float:
    """Degrees the knee is bent from straight (hip, knee and ankle joints)."""
    hip, knee, ankle = (_joint(body, out, f"{b}.{side}") for b in ("upperleg01", "lowerleg01", "foot"))
    u, v = knee - hip, ankle - knee
    return float(np.rad2deg(np.arccos(u @ v / np.linalg.norm(u) / np.linalg.norm(v))))


def test_every_pose_builds(anny_body, bodies):
    assert set(bodies) == set(HARD_POSES)  # seed k gives HARD_POSES[k]
    for name, (seed, params, out) in bodies.items():
        assert HARD_POSES[seed] == name
        assert params.model == "anny" and params.pose.shape == (anny_body.n_joints, 3)
        lo, hi = anny_body.shape_bounds
        assert np.all(params.shape >= lo) and np.all(params.shape <= hi)
        assert np.isfinite(out.vertices).all()
        # Feet (or back, or side) on the floor of the same body standing at zero pose.
        standing = anny_body.forward(anny_body.params(shape=params.shape)).vertices[:, 2].min()
        assert out.vertices[:, 2].min() == pytest.approx(standing, abs=1e-9), name
        assert np.any(params.rotation) == (name == "lying"), name


def test_deterministic_under_the_seed(anny_body, bodies):
    for name in ("hands_on_hips", "arms_up"):  # one solved for, one aimed
        seed, params, _ = bodies[name]
        again = hard_body(seed, name, body=anny_body)[1]
        for field in ("shape", "pose", "rotation", "translation"):
            np.testing.assert_array_equal(getattr(again, field), getattr(params, field))
    pose = hard_pose("arms_up", bodies["arms_up"][0], anny_body)
    np.testing.assert_allclose(anny_body.params_of({}, pose).pose, bodies["arms_up"][1].pose)


def test_seeds_differ(anny_body, bodies):
    seed, params, _ = bodies["arms_up"]
    other = hard_body(seed + len(HARD_POSES), body=anny_body)
    assert other[0] == "arms_up"
    assert not np.allclose(other[1].shape, params.shape)
    # The pose varies by itself too, not only through the phenotype.
    i = anny_body.bone_labels.index("upperarm01.L")
    assert np.linalg.norm(other[1].pose[i] - params.pose[i]) > np.deg2rad(1.0)


def test_arms_up_hands_above_the_head(anny_body, bodies):
    _, _, out = bodies["arms_up"]
    top = _landmark(anny_body, out, "head_top")[2]
    for hand in ("left_hand", "right_hand"):
        assert _landmark(anny_body, out, hand)[2] > top - 0.02


def test_hands_on_hips_touch_the_hips(anny_body, bodies):
    _, _, out = bodies["hands_on_hips"]
    hips = out.vertices[_part(anny_body, _HIP_BONES)]
    for side, hand in (("L", "left_hand"), ("R", "right_hand")):
        assert _nearest(out.vertices[_part(anny_body, _HAND_BONES, side)], hips) < 0.01  # the palm lies on them
        assert _nearest(_landmark(anny_body, out, hand)[None], hips) < 0.04  # the fingertips curl round


def test_hand_on_head_touches_the_head_top(anny_body, bodies):
    _, _, out = bodies["hand_on_head"]
    top = _landmark(anny_body, out, "head_top")[None]
    near = sorted(_nearest(out.vertices[_part(anny_body, _HAND_BONES, s)], top) for s in ("L", "R"))
    assert near[0] < 0.03 and near[1] > 0.3  # one hand on top, the other one down


def test_contact_poses_touch(anny_body, bodies):
    _, _, out = bodies["hands_clasped"]
    hands = {s: out.vertices[_part(anny_body, _HAND_BONES, s)] for s in ("L", "R")}
    assert _nearest(hands["L"], hands["R"]) < 0.01
    _, _, out = bodies["arms_crossed"]
    for side, other in (("L", "R"), ("R", "L")):
        hand = out.vertices[_part(anny_body, _HAND_BONES, side)]
        assert _nearest(hand, out.vertices[_part(anny_body, ("upperarm",), other)]) < 0.02


def test_lying_is_horizontal(anny_body, bodies):
    _, _, out = bodies["lying"]
    feet = 0.5 * (_landmark(anny_body, out, "left_foot") + _landmark(anny_body, out, "right_foot"))
    along = _landmark(anny_body, out, "head_top") - feet
    assert np.rad2deg(np.arcsin(abs(along[2]) / np.linalg.norm(along))) < 20
    extent = np.ptp(out.vertices, axis=0)
    assert extent[2] < 0.4 * extent[:2].max()  # flat on the floor, whatever way it lies


def test_sitting_and_squatting_bend_the_knees(anny_body, bodies):
    for name, least in (("sitting", 70), ("squatting", 110)):
        _, _, out = bodies[name]
        for side in ("L", "R"):
            assert _knee_bend(anny_body, out, side) > least, (name, side)
    _, _, out = bodies["sitting"]
    for side in ("L", "R"):
        thigh = _joint(anny_body, out, f"lowerleg01.{side}") - _joint(anny_body, out, f"upperleg01.{side}")
        assert abs(thigh[2]) / np.linalg.norm(thigh) < np.sin(np.deg2rad(25))  # about horizontal


def test_legs_crossed_swap_the_feet(anny_body, bodies):
    _, _, out = bodies["legs_crossed"]
    left, right = (_landmark(anny_body, out, f"{s}_foot") for s in ("left", "right"))
    assert right[0] > left[0]  # the right foot stands left of the left one (x is the body's left)
    assert np.linalg.norm(left[:2] - right[:2]) < 0.25


def test_unknown_pose_names_the_allowed_ones(anny_body):
    for call in (lambda: hard_body(0, "cartwheel", body=anny_body), lambda: hard_pose("cartwheel", 0, anny_body)):
        with pytest.raises(ConfigError, match="cartwheel") as info:
            call()
        assert all(name in str(info.value) for name in HARD_POSES)
