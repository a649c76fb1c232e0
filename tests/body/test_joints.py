"""fusereg.landmarks.joints and fusereg.body.joints: capture joint files in every format, their
errors, the model tables, and an Anny body posed to the joints of a known Anny body (inverse
kinematics round trip)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fusereg.body import random_body
from fusereg.body.joints import ANNY_JOINTS, joint_map, model_joints, pose_from_joints
from fusereg.errors import ConfigError, LandmarkError
from fusereg.landmarks.joints import CANONICAL_JOINTS, JOINT_FORMATS, KINECT_V2_NAMES, CaptureJoints, load_joints

# Real captures live outside the repository, beside it (as FAUST: tests/conftest.py).
REAL_DIR = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "real"

# Kinect v2's name of each canonical joint (the inverse of the format's table).
KINECT_NAME = {canonical: sources[0] for canonical, sources in JOINT_FORMATS["kinect_csv"].table.items()}
FACE = ("nose", "left_eye", "right_eye", "left_ear", "right_ear")


def write_kinect_csv(path, joints: CaptureJoints, tilt: float = 13.5):
    """A Kinect v2 CSV as BodyScanner-Kinect writes it (header, tilt line, Name,x,y,z rows)."""
    rows = ["Joints,X,Y,Z", f"Degree,{tilt},{tilt},{tilt}"]
    rows += [f"{KINECT_NAME[n]},{x:.7f},{y:.7f},{z:.7f}" for n, (x, y, z) in zip(joints.names, joints.positions)]
    rows += ["HandTipLeft,0.1,0.2,-2.0", "ThumbLeft,0.1,0.1,-2.0"]  # no canonical joint: left out
    path.write_text("\n".join(rows) + "\n")
    return path


def _skeleton() -> dict[str, list[float]]:
    """A standing person in Kinect's frame (metres, y up, facing +z): canonical name -> xyz."""
    return {
        "pelvis": [0.0, -0.24, -2.3], "spine_mid": [0.0, 0.09, -2.37], "spine_top": [0.0, 0.32, -2.42],
        "neck": [0.0, 0.40, -2.44], "head": [0.0, 0.54, -2.45],
        "left_shoulder": [0.18, 0.29, -2.38], "left_elbow": [0.30, 0.08, -2.34], "left_wrist": [0.38, -0.07, -2.24],
        "left_hand": [0.40, -0.15, -2.19], "left_hip": [0.08, -0.23, -2.26], "left_knee": [0.11, -0.65, -2.19],
        "left_ankle": [0.13, -1.0, -2.11], "left_foot": [0.16, -1.04, -1.96],
        "right_shoulder": [-0.19, 0.26, -2.38], "right_elbow": [-0.25, 0.03, -2.36], "right_wrist": [-0.22, -0.18, -2.19],
        "right_hand": [-0.2, -0.21, -2.16], "right_hip": [-0.08, -0.24, -2.26], "right_knee": [-0.12, -0.66, -2.18],
        "right_ankle": [-0.12, -1.0, -2.1], "right_foot": [-0.11, -1.03, -1.94],
    }  # fmt: skip


# -- formats ----------------------------------------------------------------------------------------


def test_kinect_csv(tmp_path):
    skel = _skeleton()
    joints = CaptureJoints(tuple(skel), np.array(list(skel.values())), np.ones(len(skel)), "test", "test")
    got = load_joints(write_kinect_csv(tmp_path / "skeleton.csv", joints))
    assert got.format == "kinect_csv" and got.source == str(tmp_path / "skeleton.csv")
    assert set(got.names) == set(skel) and len(got) == 21  # hand tips and thumbs left out, tilt skipped
    for name in skel:
        np.testing.assert_allclose(got.position(name), skel[name], atol=1e-7)
    assert (got.confidence == 1).all() and got.positions.dtype == np.float64


def test_kinect_json_forms(tmp_path):
    skel = _skeleton()
    as_lists = {KINECT_NAME[n]: p for n, p in skel.items()}
    as_dicts = {"joints": {k: {"X": x, "Y": y, "Z": z} for k, (x, y, z) in as_lists.items()}}
    records = [{"JointType": KINECT_V2_NAMES.index(k), "Position": {"x": x, "y": y, "z": z}, "TrackingState": "Tracked"} for k, (x, y, z) in as_lists.items()]
    records[0]["TrackingState"] = "Inferred"
    records[1] = {"name": KINECT_V2_NAMES[1], "x": 0.0, "y": 0.0, "z": 0.0, "TrackingState": "NotTracked"}
    for k, data in enumerate((as_lists, as_dicts, records)):
        path = tmp_path / f"kinect{k}.json"
        path.write_text(json.dumps(data))
        got = load_joints(path)
        assert got.format == "kinect_json"
        np.testing.assert_allclose(got.position("left_knee"), skel["left_knee"])
        if data is records:  # SpineBase inferred, SpineMid not tracked (missing)
            assert "spine_mid" not in got.names and got.confidence[got.names.index("pelvis")] == 0.5
        else:
            assert set(got.names) == set(skel)


def test_openpose_body25(tmp_path):
    rng = np.random.default_rng(0)
    best = rng.normal(size=(25, 4))
    best[:, 3] = 0.9
    best[17, 3] = 0.0  # REar missing
    faint = rng.normal(size=(25, 4))
    faint[:, 3] = 0.1
    path = tmp_path / "pose_3d.json"
    path.write_text(json.dumps({"version": 1.3, "people": [{"pose_keypoints_3d": faint.ravel().tolist()}, {"pose_keypoints_3d": best.ravel().tolist()}]}))
    got = load_joints(path)
    assert got.format == "openpose_body25"
    assert "right_ear" not in got.names and "left_ear" in got.names and len(got) == 20
    np.testing.assert_allclose(got.position("spine_top"), best[1, :3])  # BODY_25's Neck: between the shoulders
    np.testing.assert_allclose(got.position("pelvis"), best[8, :3])
    np.testing.assert_allclose(got.position("left_shoulder"), best[5, :3])
    np.testing.assert_allclose(got.position("right_knee"), best[10, :3])
    np.testing.assert_allclose(got.position("left_foot"), best[[19, 20], :3].mean(axis=0))  # the two toe tips
    np.testing.assert_allclose(got.confidence, 0.9)


def test_coco17_forms(tmp_path):
    rng = np.random.default_rng(1)
    kp = rng.normal(size=(17, 4))
    kp[:, 3] = 1.0
    kp[0, 3] = 0.0  # nose missing
    forms = {"nested": {"keypoints_3d": kp.tolist()}, "flat": {"keypoints_3d": kp.ravel().tolist()}, "bare": kp[:, :3].tolist()}
    for form, data in forms.items():
        path = tmp_path / f"{form}.json"
        path.write_text(json.dumps(data))
        got = load_joints(path)
        assert got.format == "coco17"
        assert ("nose" in got.names) == (form == "bare")
        np.testing.assert_allclose(got.position("left_hip"), kp[11, :3])
        np.testing.assert_allclose(got.position("right_ankle"), kp[16, :3])


def test_fusereg_round_trip(tmp_path):
    skel = _skeleton()
    joints = CaptureJoints(tuple(skel), np.array(list(skel.values())), np.linspace(0.2, 1.0, len(skel)), "kinect_csv", "x")
    path = tmp_path / "joints.json"
    path.write_text(json.dumps(joints.to_dict()))
    got = load_joints(path)
    assert got.format == "fusereg" and got.names == joints.names
    np.testing.assert_allclose(got.positions, joints.positions)
    np.testing.assert_allclose(got.confidence, joints.confidence)
    assert load_joints(path, format="fusereg").names == joints.names


def test_real_kinect_csv():
    path = REAL_DIR / "kinect_fusion_joints.csv"
    if not path.is_file():
        pytest.skip(f"real Kinect joints not found at {path.resolve()}")
    got = load_joints(path)
    assert got.format == "kinect_csv" and len(got) == 21 and set(got.names) == set(CANONICAL_JOINTS) - set(FACE)
    # Metres, +y up, facing +z: the person's left is +x, the head above the feet.
    assert got.position("left_shoulder")[0] > got.position("right_shoulder")[0]
    assert got.position("head")[1] - got.position("left_ankle")[1] > 1.2
    assert np.all(np.abs(got.positions[:, 2] + 2.3) < 0.4)


def test_real_kinect_fit(anny_body):
    path = REAL_DIR / "kinect_fusion_joints.csv"
    if not path.is_file():
        pytest.skip(f"real Kinect joints not found at {path.resolve()}")
    params, fit = pose_from_joints(anny_body, load_joints(path))
    # Kinect's skeleton and Anny's differ by convention (Kinect's hips narrower, its neck and head
    # higher), so a few centimetres remain; the sides are as labelled.
    assert fit.mean_residual < 0.04 and not fit.mirrored and params.scale == 1.0


# -- bad input ----------------------------------------------------------------------------------------


def _kinect_rows(**changes) -> str:
    skel = _skeleton() | changes
    return "Joints,X,Y,Z\n" + "".join(f"{KINECT_NAME[n]},{x},{y},{z}\n" for n, (x, y, z) in skel.items())


BAD = {
    "missing": (None, "not found"),
    "directory": ("<dir>", "directory"),
    "binary": (b"\x00\x01\x02PCD binary", "binary"),
    "utf16": ("SpineBase,1,2,3\n".encode("utf-16"), "binary"),
    "not_utf8": (b"SpineBase,1,2,3\xff\xfe\n", "not UTF-8"),
    "empty": ("  \n", "empty"),
    "unknown_json": ('{"frames": [1, 2, 3]}', "unknown joints format"),
    "invalid_json": ('{"people": [', "not valid JSON"),
    "nan": (_kinect_rows(left_knee=[0.1, float("nan"), -2.2]), "NaN"),
    "inf_json": ('{"format": "fusereg", "joints": {"head": [0, Infinity, 0]}}', "NaN or Inf"),
    "few": ("Joints,X,Y,Z\nSpineBase,0,0,0\nHead,0,0.8,0\nKneeLeft,0.1,-0.4,0\n", "only 3 usable joints"),
    "twice_csv": (_kinect_rows() + "KneeLeft,0.1,-0.6,-2.2\n", "'KneeLeft' given twice"),
    "twice_json": ('{"format": "fusereg", "joints": {"head": [0, 1, 0], "head": [0, 1.1, 0]}}', "given twice"),
    "coinciding": (_kinect_rows(right_hip=_skeleton()["left_hip"]), "left_hip and right_hip are the same point"),
    "unknown_joint": (_kinect_rows() + "Tail,0,0,0\n", "unknown kinect_csv joint name 'Tail'"),
    "bad_row": (_kinect_rows() + "KneeLeft,0.1\n", "expected Name,x,y,z"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_files_name_the_file(tmp_path, case):
    content, problem = BAD[case]
    path = tmp_path / f"{case}.json" if case.endswith("json") or case.startswith("inf") else tmp_path / f"{case}.csv"
    if content == "<dir>":
        path.mkdir()
    elif isinstance(content, bytes):
        path.write_bytes(content)
    elif content is not None:
        path.write_text(content)
    with pytest.raises(LandmarkError) as info:
        load_joints(path)
    message = str(info.value)
    assert str(path) in message and problem in message and "\n" not in message


def test_bad_format_name_and_suffix(tmp_path):
    path = tmp_path / "joints.dat"
    path.write_text("x y z\n1 2 3\n")
    with pytest.raises(LandmarkError, match="unknown joints format"):
        load_joints(path)
    with pytest.raises(LandmarkError, match=r"joints\.dat: unknown joints format 'bvh'"):
        load_joints(path, format="bvh")


def test_capture_joints_validation():
    with pytest.raises(LandmarkError, match="unknown joint name"):
        CaptureJoints(("hip",), np.zeros((1, 3)), np.ones(1))
    with pytest.raises(LandmarkError, match="given twice"):
        CaptureJoints(("head", "head"), np.zeros((2, 3)), np.ones(2))
    with pytest.raises(LandmarkError, match="positions of shape"):
        CaptureJoints(("head",), np.zeros((2, 3)), np.ones(1))
    with pytest.raises(LandmarkError, match=r"in \[0, 1\]"):
        CaptureJoints(("head",), np.zeros((1, 3)), [1.5])


# -- scaling, subsets, sides --------------------------------------------------------------------------


def test_scaled_subset_swap(tmp_path):
    skel = _skeleton()
    metres = CaptureJoints(tuple(skel), np.array(list(skel.values())), np.ones(len(skel)), "kinect_csv", "m")
    mm = write_kinect_csv(tmp_path / "mm.csv", metres.scaled(1000.0))
    back = load_joints(mm).scaled(0.001)
    np.testing.assert_allclose(back.subset(metres.names).positions, metres.positions, atol=1e-9)
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(LandmarkError, match="positive"):
            metres.scaled(bad)
    sub = metres.subset(["head", "nose", "left_knee"])  # absent joints (the nose) are skipped
    assert sub.names == ("head", "left_knee")
    np.testing.assert_allclose(sub.positions[1], skel["left_knee"])
    with pytest.raises(LandmarkError, match="unknown joint name"):
        metres.subset(["knee"])
    swapped = metres.swap_sides()
    np.testing.assert_allclose(swapped.position("right_knee"), skel["left_knee"])
    np.testing.assert_allclose(swapped.position("head"), skel["head"])


# -- model tables ---------------------------------------------------------------------------------------


def test_anny_table_lies_where_the_joints_are(anny_body):
    """On the neutral Anny body (metres, z up, facing -y, left +x): heights and sides."""
    j = model_joints(anny_body, anny_body.forward(anny_body.params()))
    assert set(j.names) == set(CANONICAL_JOINTS) == set(ANNY_JOINTS)
    z = {n: j.position(n)[2] for n in j.names}
    for side, sign in (("left", 1), ("right", -1)):
        chain = [z[f"{side}_{k}"] for k in ("foot", "ankle", "knee", "hip")]
        assert chain == sorted(chain) and z[f"{side}_hip"] > z[f"{side}_ankle"] + 0.7
        assert z[f"{side}_hip"] < z[f"{side}_wrist"] < z[f"{side}_elbow"] < z[f"{side}_shoulder"] < z["spine_top"]
        for k in ("shoulder", "elbow", "wrist", "hip", "knee", "ankle", "ear", "eye"):
            assert sign * j.position(f"{side}_{k}")[0] > 0.02
        assert j.position(f"{side}_foot")[1] < j.position(f"{side}_ankle")[1] - 0.1  # toes ahead (-y)
    assert z["pelvis"] < z["spine_mid"] < z["spine_top"] < z["neck"] < z["head"]
    assert j.position("nose")[1] < j.position("head")[1] - 0.08 and abs(j.position("head")[0]) < 1e-3


def test_joint_map_torch_matches_numpy(anny_body):
    torch = pytest.importorskip("torch")
    params = anny_body.params_of(*random_body(4, anny_body)).replace(rotation=np.array([0.4, -0.2, 1.0]), translation=np.array([1.0, 0.0, -2.0]), scale=1.1)
    out = anny_body.forward(params)
    jmap = joint_map(anny_body)
    t = {k: torch.tensor(getattr(params, k), dtype=torch.float64, requires_grad=True) for k in ("shape", "pose", "rotation", "translation")}
    _, transforms, _, joints = anny_body.torch_forward(t["shape"], t["pose"], t["rotation"], t["translation"], torch.tensor(params.scale, dtype=torch.float64))
    p = jmap.positions(joints, transforms)
    np.testing.assert_allclose(p.detach().numpy(), jmap.positions(out.joints, out.transforms), atol=1e-10)
    p.sum().backward()
    assert t["pose"].grad.abs().sum() > 0 and t["shape"].grad.abs().sum() > 0


def test_smplx_table_and_fit(tmp_path):
    pytest.importorskip("smplx")
    from smplx_fixture import write_smplx_fixture

    from fusereg.body import create_body

    body = create_body("smplx", model_path=write_smplx_fixture(tmp_path / "smplx"))
    rest = model_joints(body, body.forward(body.params()))  # y up, facing +z, left +x
    assert set(rest.names) == set(CANONICAL_JOINTS)
    assert rest.position("left_hip")[0] > 0 > rest.position("right_hip")[0] and rest.position("nose")[2] > rest.position("head")[2]
    pose = np.zeros((body.n_joints, 3))
    pose[body.joint_index(["left_elbow", "right_knee"])] = [[0.0, 0.8, 0.0], [0.6, 0.0, 0.0]]
    truth = body.forward(body.params(pose=pose, rotation=np.array([0.0, 2.5, 0.0]), translation=np.array([0.3, 0.0, 2.0])))
    _, fit = pose_from_joints(body, model_joints(body, truth))
    assert fit.mean_residual < 0.01 and not fit.mirrored


# -- inverse kinematics ---------------------------------------------------------------------------------

# A Kinect-like frame: Anny's z-up body turned to +y up and facing the camera, 2.3 m away.
FRAME = (Rotation.from_euler("x", -90.0, degrees=True) * Rotation.from_euler("z", 20.0, degrees=True)).as_rotvec()


@pytest.fixture(scope="module")
def truth(anny_body):
    """A seeded Anny body (random_body(3)) moved into a Kinect-like frame, and its Kinect joints."""
    params = anny_body.params_of(*random_body(3, anny_body)).replace(rotation=FRAME, translation=np.array([0.2, -0.1, -2.3]))
    out = anny_body.forward(params)
    return params, out, model_joints(anny_body, out, [n for n in CANONICAL_JOINTS if n not in FACE])


def test_pose_from_kinect_joints_round_trip(anny_body, truth, tmp_path):
    params, out, joints = truth
    assert out.joints[anny_body.joint_index(["head"])[0], 1] > 0.4  # the frame: +y up
    captured = load_joints(write_kinect_csv(tmp_path / "skeleton.csv", joints))
    fitted, fit = pose_from_joints(anny_body, captured)
    assert set(fit.names) == set(joints.names) and fit.residual.shape == (21,)
    assert fit.residual.max() < 0.02 and fit.mean_residual < 0.008  # measured: 9 and 3 mm
    assert not fit.mirrored and fit.mirror_residual > 3 * fit.mean_residual
    err = np.linalg.norm(anny_body.forward(fitted).vertices - out.vertices, axis=1)
    assert err.mean() < 0.012 and np.percentile(err, 99) < 0.03  # measured: 6 mm mean, 99 % within 2 cm
    assert fitted.scale == 1.0 and fit.seconds < 30


def test_mirrored_file_is_flagged(anny_body, truth, tmp_path):
    _, _, joints = truth
    mirrored = load_joints(write_kinect_csv(tmp_path / "mirrored.csv", joints.swap_sides()))
    _, fit = pose_from_joints(anny_body, mirrored)
    assert fit.mirrored and fit.mirror_residual < 0.5 * fit.mean_residual


def test_pose_from_joints_refuses(anny_body, truth):
    _, _, joints = truth
    with pytest.raises(LandmarkError, match="only 3 joints"):
        pose_from_joints(anny_body, joints.subset(["head", "left_knee", "right_knee"]))
    with pytest.raises(ConfigError, match="size"):
        pose_from_joints(anny_body, joints, size="height")
