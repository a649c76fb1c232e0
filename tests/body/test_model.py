"""fusereg.body: Anny bodies as meshes of one topology, their landmarks, poses and validation."""

import numpy as np
import pytest

from fusereg.body import BODY_MODELS, PHENOTYPE_RANGES, AnnyBody, create_body, random_body
from fusereg.errors import ConfigError
from fusereg.geodesics import HeatGeodesicSolver
from fusereg.geometry.topology import components
from fusereg.landmarks.format import HUMAN_LANDMARKS
from fusereg.shapes import TriangleMesh


@pytest.fixture(scope="module")
def neutral(anny_body):
    return anny_body.generate(phenotype={}, pose={}, name="neutral")


@pytest.fixture(scope="module")
def neutral_landmarks(anny_body, neutral):
    return neutral.vertices[anny_body.landmarks(neutral).indices]  # (5, 3) in HUMAN_LANDMARKS order


def test_generate_gives_a_mesh_of_the_shared_topology(anny_body, neutral):
    assert isinstance(neutral, TriangleMesh) and neutral.name == "neutral"
    assert anny_body.n_vertices == 13348 == len(neutral.vertices)  # as documented
    np.testing.assert_array_equal(neutral.faces, anny_body.faces)
    assert len(anny_body.vertex_ids) == 13348 and (np.diff(anny_body.vertex_ids) > 0).all()
    other = anny_body.generate(seed=4)
    assert other.name == "anny_4"
    np.testing.assert_array_equal(other.faces, neutral.faces)
    assert np.abs(other.vertices - neutral.vertices).max() > 0.01


def test_bodies_are_in_metres_z_up_facing_minus_y(neutral, neutral_landmarks):
    extent = np.ptp(neutral.vertices, axis=0)
    assert 1.4 < extent[2] < 2.1  # standing height in metres
    assert extent[2] == extent.max()
    head, r_hand, r_foot, l_foot, l_hand = neutral_landmarks
    assert head[2] == pytest.approx(neutral.vertices[:, 2].max(), abs=0.01)
    assert max(r_foot[2], l_foot[2]) < neutral.vertices[:, 2].min() + 0.05
    # x points to the body's left
    assert r_hand[0] < 0 < l_hand[0] and r_foot[0] < 0 < l_foot[0]
    # toes point forward, towards -y
    assert r_foot[1] < neutral.vertices[:, 1].mean() and l_foot[1] < neutral.vertices[:, 1].mean()


def test_landmarks_are_the_same_vertices_on_every_body(anny_body):
    a, b = anny_body.generate(seed=1), anny_body.generate(seed=2)
    la, lb = anny_body.landmarks(a), anny_body.landmarks(b)
    assert la.names == HUMAN_LANDMARKS
    np.testing.assert_array_equal(la.indices, lb.indices)
    np.testing.assert_array_equal(la.indices, anny_body.landmarks().indices)
    la.check(anny_body.n_vertices)


def test_landmarks_refuse_a_foreign_mesh(anny_body, sphere):
    with pytest.raises(ValueError, match="sphere: has 642 vertices.*13348"):
        anny_body.landmarks(sphere)


def test_the_skin_is_one_piece(anny_body, neutral):
    f = neutral.faces
    assert components(f, anny_body.n_vertices).max() == 0
    assert len(np.unique(f)) == anny_body.n_vertices  # no stray vertices
    solver = HeatGeodesicSolver(neutral)
    lm = anny_body.landmarks(neutral)
    d = solver.distance(int(lm.indices[0]))  # from the head top
    assert np.isfinite(d).all()
    # head to foot over the surface: longer than the straight drop, shorter than twice the height
    height = np.ptp(neutral.vertices[:, 2])
    for foot in (2, 3):
        assert height < d[lm.indices[foot]] < 2 * height


def test_generation_is_seeded(anny_body):
    np.testing.assert_array_equal(anny_body.generate(seed=3).vertices, anny_body.generate(seed=3).vertices)
    p1, q1 = random_body(3, anny_body)
    p2, q2 = random_body(3, anny_body)
    assert p1 == p2 and q1.keys() == q2.keys()
    for k in q1:
        np.testing.assert_array_equal(q1[k], q2[k])
    assert random_body(4, anny_body)[0] != p1


def test_random_phenotypes_stay_in_their_ranges(anny_body):
    for seed in range(10):
        phenotype, pose = random_body(seed, anny_body)
        assert set(phenotype) == set(PHENOTYPE_RANGES)
        for k, v in phenotype.items():
            lo, hi = PHENOTYPE_RANGES[k]
            assert lo <= v <= hi
        assert set(pose) <= set(anny_body.bone_labels)
        for bone, rotvec in pose.items():
            assert rotvec.shape == (3,) and np.linalg.norm(rotvec) < np.deg2rad(75), bone


def test_height_phenotype(anny_body):
    short = anny_body.generate(phenotype={"height": 0.0}, pose={})
    tall = anny_body.generate(phenotype={"height": 1.0}, pose={})
    assert np.ptp(tall.vertices[:, 2]) > np.ptp(short.vertices[:, 2]) + 0.3


def test_explicit_phenotype_with_a_drawn_pose(anny_body):
    # phenotype given, pose None: the pose comes from the seed
    a = anny_body.generate(phenotype={}, seed=5)
    b = anny_body.generate(phenotype={}, pose=random_body(5, anny_body)[1])
    np.testing.assert_allclose(a.vertices, b.vertices)


def _moved(anny_body, neutral_landmarks, pose):
    mesh = anny_body.generate(phenotype={}, pose=pose)
    return mesh.vertices[anny_body.landmarks(mesh).indices] - neutral_landmarks  # (5, 3)


def test_elbow_flexion_raises_the_hand_forwards(anny_body, neutral_landmarks):
    d = _moved(anny_body, neutral_landmarks, {"lowerarm01.L": 0.8 * anny_body.flexion_axes["lowerarm01.L"]})
    left_hand = HUMAN_LANDMARKS.index("left_hand")
    assert d[left_hand, 2] > 0.1 and d[left_hand, 1] < -0.05
    others = np.delete(d, left_hand, axis=0)
    assert np.abs(others).max() < 1e-3  # nothing else moves


def test_arm_abduction_lifts_the_arm_sideways(anny_body, neutral_landmarks):
    for side, word, outward in (("L", "left_hand", 1.0), ("R", "right_hand", -1.0)):
        d = _moved(anny_body, neutral_landmarks, {f"upperarm01.{side}": 0.8 * anny_body.abduction_axes[f"upperarm01.{side}"]})
        hand = d[HUMAN_LANDMARKS.index(word)]
        assert hand[2] > 0.1 and outward * hand[0] > 0.1, side


def test_knee_flexion_moves_the_foot_back(anny_body, neutral_landmarks):
    d = _moved(anny_body, neutral_landmarks, {"lowerleg01.R": 0.8 * anny_body.flexion_axes["lowerleg01.R"]})
    assert d[HUMAN_LANDMARKS.index("right_foot"), 1] > 0.1
    d = _moved(anny_body, neutral_landmarks, {"upperleg01.R": 0.5 * anny_body.flexion_axes["upperleg01.R"]})
    assert d[HUMAN_LANDMARKS.index("right_foot"), 1] < -0.1  # thigh swings forwards


def test_axes_are_unit_vectors(anny_body):
    assert set(anny_body.flexion_axes) == {f"{b}.{s}" for b in ("upperarm01", "lowerarm01", "upperleg01", "lowerleg01") for s in "LR"}
    assert set(anny_body.abduction_axes) == {f"{b}.{s}" for b in ("upperarm01", "upperleg01") for s in "LR"}
    for axis in (*anny_body.flexion_axes.values(), *anny_body.abduction_axes.values()):
        assert np.linalg.norm(axis) == pytest.approx(1.0)


# --- validation --------------------------------------------------------------------------------


def test_phenotype_validation(anny_body):
    with pytest.raises(ConfigError, match=r"unknown phenotype key\(s\) \['wingspan'\].*'height'"):
        anny_body.generate(phenotype={"wingspan": 0.5}, pose={})
    with pytest.raises(ConfigError, match=r"phenotype 'age' = 1.5 must lie in \[0, 1\]"):
        anny_body.generate(phenotype={"age": 1.5}, pose={})
    with pytest.raises(ConfigError, match="'weight'"):
        anny_body.generate(phenotype={"weight": -0.01}, pose={})


def test_pose_validation(anny_body):
    with pytest.raises(ConfigError, match=r"unknown bone label\(s\) \['elbow.L'\]"):
        anny_body.generate(phenotype={}, pose={"elbow.L": np.zeros(3)})
    with pytest.raises(ConfigError, match=r"pose\['lowerarm01.L'\].*\(3,\).*\(4,\)"):
        anny_body.generate(phenotype={}, pose={"lowerarm01.L": np.zeros(4)})
    with pytest.raises(ConfigError, match="finite"):
        anny_body.generate(phenotype={}, pose={"lowerarm01.L": [np.nan, 0.0, 0.0]})


def test_registry(anny_body):
    assert set(BODY_MODELS) == {"anny", "smplx"}
    body = create_body("anny")
    assert isinstance(body, AnnyBody) and body.n_vertices == anny_body.n_vertices
    assert create_body("anny") is body  # built once per process and arguments
    with pytest.raises(ConfigError, match=r"body model 'smpl' unknown; allowed: \['anny', 'smplx'\]"):
        create_body("smpl")


def test_pose_prior_scales_follow_the_joints_range(anny_body):
    # Short spine segments and clavicles barely turn; elbows and knees swing far.
    spread = dict(zip(anny_body.fit_joints, np.rad2deg(anny_body.pose_spread())))
    assert set(spread) == set(anny_body.fit_joints) and all(v > 0 for v in spread.values())
    assert spread["spine03"] < spread["head"] < spread["lowerarm01.L"] == spread["lowerleg01.R"]
    assert spread["clavicle.L"] == spread["clavicle.R"] < spread["upperarm01.L"]


def test_random_bodies_turn_the_small_joints_a_little(anny_body):
    # As a person standing in a scanner: every spine segment, the neck, head, clavicles, wrists
    # and feet turned by a few degrees, so a fit's pose prior cannot count on them being at rest.
    small = ["spine01", "spine05", "neck01", "head", "clavicle.L", "wrist.R", "foot.L"]
    angles = np.array([[np.rad2deg(np.linalg.norm(random_body(seed, anny_body)[1][j])) for j in small] for seed in range(10)])
    assert (angles > 0).all() and (angles.max(axis=0) <= [3, 3, 5, 10, 5, 15, 10]).all()
    assert angles[:, small.index("wrist.R")].max() > 5


def test_limb_twists_read_a_turn_about_the_bone_and_not_a_swing(anny_body):
    body = anny_body
    rest = body.forward(body.params()).joints
    hip, knee = body.joint_index(["upperleg01.L", "lowerleg01.L"])
    axis = (rest[knee] - rest[hip]) / np.linalg.norm(rest[knee] - rest[hip])
    pose = np.zeros((body.n_joints, 3))
    pose[hip] = np.radians(70.0) * axis  # the thigh turned about itself: its knee stays put
    assert body.limb_twists(pose)["hip.L"] == pytest.approx(70.0, abs=0.5)
    pose[hip] = np.radians(40.0) * body.flexion_axes["upperleg01.L"]  # swung forwards
    assert abs(body.limb_twists(pose)["hip.L"]) < 5.0
    assert set(body.limb_twists(np.zeros((body.n_joints, 3)))) == {f"{j}.{s}" for j in ("hip", "knee", "shoulder", "elbow") for s in "LR"}


def test_joint_bends_read_flexion_backwards_and_sideways_bends(anny_body):
    body = anny_body
    rest = body.forward(body.params()).joints
    zero = body.joint_bends(np.zeros((body.n_joints, 3)))
    assert set(zero) == {f"{j}.{s}" for j in ("knee", "elbow") for s in "LR"}
    assert all(abs(side) < 1.0 for _, side in zero.values())
    knee = body.joint_index(["lowerleg01.L"])[0]
    flex = body.flexion_axes["lowerleg01.L"]
    pose = np.zeros((body.n_joints, 3))
    pose[knee] = np.radians(60.0) * flex  # the shin swung back: a bent knee
    bend, side = body.joint_bends(pose)["knee.L"]
    assert bend == pytest.approx(zero["knee.L"][0] + 60.0, abs=1.0) and abs(side) < 1.0
    pose[knee] = np.radians(-50.0) * flex  # forwards: a knee bent backwards
    assert body.joint_bends(pose)["knee.L"][0] < -40.0
    ankle = body.joint_index(["foot.L"])[0]
    shin = (rest[ankle] - rest[knee]) / np.linalg.norm(rest[ankle] - rest[knee])
    sideways = np.cross(flex, shin)  # about the axis across the hinge: out of its plane
    pose[knee] = np.radians(35.0) * sideways / np.linalg.norm(sideways)
    assert abs(body.joint_bends(pose)["knee.L"][1]) == pytest.approx(35.0, abs=1.0)
    pose[knee] = np.radians(80.0) * shin  # a turn about the shin itself moves nothing
    assert abs(body.joint_bends(pose)["knee.L"][1]) < 1.0
