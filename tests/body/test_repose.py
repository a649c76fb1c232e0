"""fusereg.body.repose and the pose side of fusereg.body.model: re-posing a scan, named poses, pose
files and body parameters (the skinning itself: test_body_lbs.py)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fusereg.body import NAMED_POSES, BodyParams, random_body
from fusereg.body.fit import closest_surface
from fusereg.body.repose import repose_scan, target_params
from fusereg.errors import ConfigError, FuseregError
from fusereg.scan.scanner import scan_mesh


def _pose_array(body, pose_dict) -> np.ndarray:
    pose = np.zeros((body.n_joints, 3))
    pose[body.joint_index(list(pose_dict))] = np.array(list(pose_dict.values()))
    return pose


@pytest.fixture(scope="module")
def known(anny_body):
    """A seeded Anny body (no global motion) and the body points of its virtual scan, with their truth."""
    phenotype, pose_dict = random_body(3, anny_body)
    params = anny_body.params(shape=[phenotype[k] for k in anny_body.shape_labels], pose=_pose_array(anny_body, pose_dict))
    scan = scan_mesh(anny_body.forward(params).mesh(), "body_scanner", seed=3)
    body = np.flatnonzero(scan.is_body)
    return {"params": params, "points": scan.points[body], "triangle": scan.triangle[body], "barycentric": scan.barycentric[body]}


@pytest.fixture(scope="module")
def arms(anny_body):
    """Named pose -> (hand heights (R, L), shoulder heights, upper-arm angle below horizontal (deg), hands' x) on the mean body."""
    out = {}
    for name in NAMED_POSES:
        posed = anny_body.forward(anny_body.params(pose=anny_body.named_pose(name)))
        hands = posed.vertices[anny_body.landmarks().indices[[1, 4]]]  # right_hand, left_hand
        shoulder = posed.joints[anny_body.joint_index(["upperarm01.R", "upperarm01.L"])]
        elbow = posed.joints[anny_body.joint_index(["lowerarm01.R", "lowerarm01.L"])]
        d = elbow - shoulder
        below = np.degrees(np.arctan2(-d[:, 2], np.linalg.norm(d[:, :2], axis=1)))
        out[name] = {"hand_z": hands[:, 2], "shoulder_z": shoulder[:, 2], "below_deg": below, "hand_x": hands[:, 0]}
    return out


# -- re-posing a scan ---------------------------------------------------------------------------


@pytest.mark.parametrize("method", ["lbs", "offsets"])
def test_repose_to_the_fitted_pose_changes_nothing(anny_body, known, method):
    x = known["points"][:5000]
    out = repose_scan(anny_body, known["params"], x, known["triangle"][:5000], known["barycentric"][:5000], known["params"].pose, method)
    np.testing.assert_allclose(out.points, x, atol=1e-9)
    assert out.method == method


@pytest.mark.parametrize("method", ["lbs", "offsets"])
def test_reposed_scan_sits_in_the_model_frame(anny_body, known, method):
    # A scan of a body turned and moved: re-posed to its own pose, it comes back to the model's
    # frame, R^T (x - t), its points off the surface (noise, clothes) included.
    rng = np.random.default_rng(4)
    motion, shift = Rotation.from_rotvec([0.0, 0.0, 1.2]), np.array([0.3, 0.1, -0.2])
    n = 5000
    x = known["points"][:n] + rng.normal(scale=0.01, size=(n, 3))
    fitted = known["params"].replace(rotation=motion.as_rotvec(), translation=shift)
    out = repose_scan(anny_body, fitted, motion.apply(x) + shift, known["triangle"][:n], known["barycentric"][:n], fitted.pose, method)
    np.testing.assert_allclose(out.points, x, atol=1e-6)
    np.testing.assert_array_equal(out.target.rotation, 0.0)
    np.testing.assert_array_equal(out.target.translation, 0.0)


@pytest.mark.parametrize("method", ["lbs", "offsets"])
def test_repose_with_the_true_body_puts_the_scan_on_the_true_t_pose_body(anny_body, known, method):
    t_pose = anny_body.named_pose("T")
    out = repose_scan(anny_body, known["params"], known["points"], known["triangle"], known["barycentric"], t_pose, method)
    truth = anny_body.forward(target_params(known["params"], t_pose))
    np.testing.assert_allclose(out.body.vertices, truth.vertices)
    distance = closest_surface(truth.vertices, anny_body.faces, out.points)[2]
    # Measured: 0.6 mm mean for both, the scan's own noise (0.6 mm from the scanned body).
    assert 1000 * distance.mean() < 2.0
    assert 1000 * np.percentile(distance, 99) < 5.0
    # The arms did move: raising them to a T moves hand points by tens of centimetres.
    assert np.linalg.norm(out.points - known["points"], axis=1).max() > 0.3


def test_target_params_keep_shape_and_scale_and_drop_the_global_motion(anny_body):
    fitted = anny_body.params(shape=np.linspace(0.1, 0.9, 6), rotation=[0.1, 0.2, 0.3], translation=[1, 2, 3], scale=1.1)
    t = target_params(fitted, anny_body.named_pose("A"))
    np.testing.assert_array_equal(t.shape, fitted.shape)
    assert t.scale == 1.1 and t.model == "anny"
    np.testing.assert_array_equal(t.pose, anny_body.named_pose("A"))
    assert not t.rotation.any() and not t.translation.any()


def test_repose_refuses_bad_inputs(anny_body, known):
    p, x, tri, bary = known["params"], known["points"][:10], known["triangle"][:10], known["barycentric"][:10]
    with pytest.raises(FuseregError, match="unknown re-posing method 'dqs'"):
        repose_scan(anny_body, p, x, tri, bary, p.pose, "dqs")
    with pytest.raises(FuseregError, match="do not match"):
        repose_scan(anny_body, p, x[:9], tri, bary, p.pose)
    with pytest.raises(ConfigError, match="'smplx' model"):
        repose_scan(anny_body, p.replace(model="smplx"), x, tri, bary, p.pose)


# -- named poses and pose files -------------------------------------------------------------------


def test_rest_pose_is_zeros(anny_body):
    np.testing.assert_array_equal(anny_body.named_pose("rest"), np.zeros((anny_body.n_joints, 3)))


def test_t_pose_holds_the_arms_out_at_shoulder_height(anny_body, arms):
    t = arms["T"]
    np.testing.assert_allclose(t["below_deg"], 0.0, atol=0.5)  # upper arms horizontal (Anny is z up)
    assert np.abs(t["hand_z"] - t["shoulder_z"]).max() < 0.05  # measured: hands 2.7 cm below the shoulders
    assert t["hand_x"][0] < arms["rest"]["hand_x"][0] - 0.1 and t["hand_x"][1] > arms["rest"]["hand_x"][1] + 0.1  # out sideways
    assert t["hand_x"][0] == pytest.approx(-t["hand_x"][1])  # symmetric


def test_a_pose_lies_between_t_and_rest(anny_body, arms):
    np.testing.assert_allclose(arms["A"]["below_deg"], 45.0, atol=0.5)
    assert arms["rest"]["below_deg"].min() > 45.0  # Anny's rest arms hang lower (about 48 degrees)
    assert (arms["rest"]["hand_z"] < arms["A"]["hand_z"]).all() and (arms["A"]["hand_z"] < arms["T"]["hand_z"]).all()


def test_named_poses_turn_only_the_shoulders(anny_body):
    for name in ("T", "A"):
        moved = np.flatnonzero(anny_body.named_pose(name).any(axis=1))
        assert sorted(anny_body.joint_names[j] for j in moved) == ["upperarm01.L", "upperarm01.R"], name
    with pytest.raises(ConfigError, match="unknown pose 'X'"):
        anny_body.named_pose("X")


def _write(tmp_path, data, name="pose.json"):
    path = tmp_path / name
    path.write_text(data if isinstance(data, str) else json.dumps(data))
    return path


def test_load_pose_reads_joint_rotations(anny_body, tmp_path):
    path = _write(tmp_path, {"model": "anny", "pose": {"lowerarm01.L": [0.0, 0.3, 0.0], "head": [0.1, 0.0, -0.2]}})
    pose = anny_body.load_pose(path)
    assert pose.shape == (anny_body.n_joints, 3)
    [elbow, head] = anny_body.joint_index(["lowerarm01.L", "head"])
    np.testing.assert_array_equal(pose[elbow], [0.0, 0.3, 0.0])
    np.testing.assert_array_equal(pose[head], [0.1, 0.0, -0.2])
    assert np.count_nonzero(pose.any(axis=1)) == 2  # joints left out keep the rest pose
    np.testing.assert_array_equal(anny_body.pose(path), pose)
    np.testing.assert_array_equal(anny_body.pose("T"), anny_body.named_pose("T"))
    # A full (J, 3) list, without "model", works too.
    full = _write(tmp_path, {"pose": anny_body.named_pose("A").tolist()}, "full.json")
    np.testing.assert_array_equal(anny_body.load_pose(full), anny_body.named_pose("A"))


@pytest.mark.parametrize(
    "content, match",
    [
        ({"pose": {"elbow_l": [0, 0, 0]}}, "unknown joint.*elbow_l"),
        ({"model": "smplx", "pose": {}}, "a pose for the 'smplx' model, not 'anny'"),
        ('{"pose": {"head": [NaN, 0, 0]}}', "NaN or Inf"),
        ({"pose": {"head": [0, 0]}}, "bad pose"),
        ({"pose": [[0, 0, 0]]}, "bad pose"),
        ({"head": [0, 0, 0]}, "a pose file holds"),
        ("{not json", "not a readable pose JSON file"),
    ],
)
def test_load_pose_refuses_bad_files_naming_them(anny_body, tmp_path, content, match):
    path = _write(tmp_path, content, "my_pose.json")
    with pytest.raises(FuseregError, match=match) as info:
        anny_body.load_pose(path)
    assert str(path) in str(info.value)


def test_load_pose_names_a_missing_file(anny_body, tmp_path):
    with pytest.raises(FuseregError, match="pose file not found") as info:
        anny_body.load_pose(tmp_path / "nowhere.json")
    assert "nowhere.json" in str(info.value)


# -- body parameters ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "changes, match",
    [
        ({"pose": np.zeros((4, 2))}, "pose has shape"),
        ({"rotation": np.zeros(2)}, "rotation has shape"),
        ({"translation": np.zeros(4)}, "translation has shape"),
        ({"shape": [0.5, np.nan]}, "shape holds NaN"),
        ({"pose": np.full((2, 3), np.inf)}, "pose holds NaN or Inf"),
        ({"scale": 0.0}, "scale must be a positive number"),
        ({"scale": -1.0}, "scale must be a positive number"),
        ({"scale": float("nan")}, "scale must be a positive number"),
    ],
)
def test_body_params_refuse_bad_values(changes, match):
    good = {"model": "anny", "shape": np.full(6, 0.5), "pose": np.zeros((2, 3))}
    with pytest.raises(ConfigError, match=match):
        BodyParams(**{**good, **changes})


def test_body_params_round_trip_through_json(anny_body):
    rng = np.random.default_rng(0)
    p = anny_body.params(
        shape=rng.random(6), pose=rng.normal(size=(anny_body.n_joints, 3)), rotation=rng.normal(size=3), translation=rng.normal(size=3), scale=1.05
    )
    for body in (None, anny_body):
        data = json.loads(json.dumps(p.to_dict(body)))
        back = BodyParams.from_dict(data)
        assert back.model == p.model and back.scale == p.scale
        for field in ("shape", "pose", "rotation", "translation"):
            np.testing.assert_array_equal(getattr(back, field), getattr(p, field), err_msg=field)
    named = p.to_dict(anny_body)
    assert list(named["shape_by_name"]) == list(anny_body.shape_labels)
    assert named["shape_by_name"]["height"] == p.shape[anny_body.shape_labels.index("height")]
    # pose_by_name lists the joints that are not at rest.
    sparse = anny_body.params(pose=anny_body.named_pose("T")).to_dict(anny_body)
    assert sorted(sparse["pose_by_name"]) == ["upperarm01.L", "upperarm01.R"]
    # Defaults: no global motion, scale 1.
    minimal = BodyParams.from_dict({"model": "anny", "shape": [0.5] * 6, "pose": [[0, 0, 0]] * anny_body.n_joints})
    assert minimal.scale == 1.0 and not minimal.rotation.any() and not minimal.translation.any()
    anny_body.check_params(minimal)


def test_body_params_from_bad_dicts_and_foreign_models(anny_body):
    with pytest.raises(ConfigError, match=r"params.json: missing key\(s\) \['pose'\]"):
        BodyParams.from_dict({"model": "anny", "shape": [0.5] * 6}, what="params.json")
    with pytest.raises(ConfigError, match="'smplx' model, not 'anny'"):
        anny_body.check_params(anny_body.params().replace(model="smplx"))
    with pytest.raises(ConfigError, match=r"expected \(6,\) and \(\d+, 3\)"):
        anny_body.check_params(anny_body.params().replace(pose=np.zeros((3, 3))))
