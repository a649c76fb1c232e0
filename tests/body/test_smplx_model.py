"""fusereg.body.smplx_model: SMPL-X bodies from a FORMAT fixture (tests/body/smplx_fixture.py), checked
against smplx's own forward pass; loading without unpickling; the errors a user meets."""

import json
import pickle

import numpy as np
import pytest

smplx = pytest.importorskip("smplx")
torch = pytest.importorskip("torch")

from smplx_fixture import JOINTS, write_smplx_fixture

from fusereg.body import create_body
from fusereg.body.model import BodyParams
from fusereg.body.smplx_model import SMPLXBody
from fusereg.errors import ConfigError
from fusereg.landmarks.format import HUMAN_LANDMARKS


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("smplx_models")
    write_smplx_fixture(root)
    return root


@pytest.fixture(scope="module")
def body(model_dir):
    return create_body("smplx", model_path=model_dir)


def _random_params(body, seed=0):
    rng = np.random.default_rng(seed)
    return body.params(shape=rng.uniform(-2, 2, body.shape_default.shape), pose=rng.normal(scale=0.3, size=(body.n_joints, 3)))


def _smplx_reference(file, monkeypatch):
    """smplx.SMPLX itself on the fixture. Its forward picks extra keypoints by fixed vertex ids of
    the real 10,475-vertex mesh; point them at vertex 0 so a small fixture can run."""
    import smplx.body_models as bm

    ids = {k: dict.fromkeys(v, 0) for k, v in bm.VERTEX_IDS.items()}
    monkeypatch.setattr(bm, "VERTEX_IDS", ids)
    return smplx.SMPLX(str(file), use_pca=False, flat_hand_mean=True, num_betas=10, dtype=torch.float64)


def test_loads_from_folder_and_file(tmp_path, model_dir, body):
    from_file = SMPLXBody(model_dir / "SMPLX_NEUTRAL.npz")
    n = len(np.load(model_dir / "SMPLX_NEUTRAL.npz")["v_template"])
    for b in (body, from_file):
        assert b.name == "smplx" and b.n_vertices == n and b.n_joints == 55
        assert b.joint_names == tuple(smplx.joint_names.JOINT_NAMES[:55]) and b.joint_names[0] == "pelvis"
        assert b.faces.dtype == np.int64 and b.faces.shape[1] == 3 and b.faces.max() < n
        assert b.weights.shape == (n, 55)
        np.testing.assert_allclose(b.weights.sum(axis=1), 1.0, atol=1e-12)
        assert b.shape_labels == tuple(f"beta{i}" for i in range(10)) and (b.shape_default == 0).all()
        assert set(b.fit_joints) <= set(b.joint_names) and "pelvis" not in b.fit_joints and "jaw" not in b.fit_joints
    np.testing.assert_array_equal(body.faces, from_file.faces)
    # Other genders, and the layout smplx.create expects (a smplx/ subfolder).
    write_smplx_fixture(tmp_path / "smplx", gender="female")
    assert SMPLXBody(tmp_path, gender="FEMALE").model_file == tmp_path / "smplx" / "SMPLX_FEMALE.npz"


def test_rest_body_is_the_template_and_joints_regress(model_dir, body):
    out = body.forward(body.params())
    np.testing.assert_allclose(out.vertices, np.load(model_dir / "SMPLX_NEUTRAL.npz")["v_template"], atol=1e-6)
    np.testing.assert_allclose(out.joints, JOINTS, atol=1e-6)
    np.testing.assert_allclose(out.transforms, np.broadcast_to(np.eye(4), (55, 4, 4)), atol=1e-12)


def test_forward_matches_smplx(model_dir, body, monkeypatch):
    params = _random_params(body)
    ours = body.forward(params)
    ref = _smplx_reference(model_dir / "SMPLX_NEUTRAL.npz", monkeypatch)
    pose = torch.as_tensor(params.pose, dtype=torch.float64)
    with torch.no_grad():
        theirs = ref(
            betas=torch.as_tensor(params.shape, dtype=torch.float64)[None],
            global_orient=pose[0][None],
            body_pose=pose[1:22].reshape(1, -1),
            jaw_pose=pose[22][None],
            leye_pose=pose[23][None],
            reye_pose=pose[24][None],
            left_hand_pose=pose[25:40].reshape(1, -1),
            right_hand_pose=pose[40:55].reshape(1, -1),
        )
    assert np.abs(ours.vertices - ours.rest_vertices).max() > 0.05  # really posed
    np.testing.assert_allclose(ours.vertices, theirs.vertices[0].numpy(), atol=1e-6)
    np.testing.assert_allclose(ours.joints, theirs.joints[0, :55].numpy(), atol=1e-6)


def test_global_similarity_and_skinning_agree(body):
    params = _random_params(body, seed=1).replace(rotation=np.array([0.3, -1.2, 0.5]), translation=np.array([0.1, 2.0, -0.4]), scale=1.3)
    out = body.forward(params)
    blend = np.einsum("nj,jab->nab", body.weights, out.transforms)
    np.testing.assert_allclose(np.einsum("nab,nb->na", blend[:, :3, :3], out.rest_vertices) + blend[:, :3, 3], out.vertices, atol=1e-10)
    # The similarity is applied after the model: same body, moved.
    local = body.forward(params.replace(rotation=np.zeros(3), translation=np.zeros(3), scale=1.0))
    from scipy.spatial.transform import Rotation

    moved = 1.3 * Rotation.from_rotvec(params.rotation).apply(local.vertices) + params.translation
    np.testing.assert_allclose(out.vertices, moved, atol=1e-10)


def test_differentiable_in_float32_and_float64(body):
    for dtype in (torch.float32, torch.float64):
        shape = torch.zeros(10, dtype=dtype, requires_grad=True)
        pose = torch.zeros(55, 3, dtype=dtype, requires_grad=True)
        v, *_ = body.torch_forward(shape, pose, torch.zeros(3, dtype=dtype), torch.zeros(3, dtype=dtype), torch.tensor(1.0, dtype=dtype))
        assert v.dtype == dtype
        v[:, 1].sum().backward()
        assert shape.grad.abs().sum() > 0 and torch.isfinite(pose.grad).all()


def test_landmarks(body):
    lm = body.landmarks()
    assert lm.names == HUMAN_LANDMARKS
    v = body.template().vertices
    p = dict(zip(HUMAN_LANDMARKS, v[lm.indices]))
    assert p["head_top"][1] >= v[:, 1].max() - 1e-9
    assert p["left_hand"][0] > 0.8 and p["right_hand"][0] < -0.8  # the fingertips (+x: the body's left)
    for side in ("left", "right"):
        assert p[f"{side}_foot"][1] < 0.05 and p[f"{side}_foot"][2] > 0.15  # the toe tips
    assert p["left_foot"][0] > 0 > p["right_foot"][0]


def test_named_poses(body):
    assert (body.named_pose("rest") == 0).all()
    shoulder = JOINTS[16, 1]  # arms horizontal in the rest pose; 0.69 m shoulder to fingertip
    for name, drop in (("T", 0.0), ("A", np.sin(np.deg2rad(45)) * 0.69)):
        pose = body.named_pose(name)
        assert set(np.flatnonzero(np.abs(pose).sum(axis=1))) <= {16, 17}  # only the shoulders turn
        out = body.forward(body.params(pose=pose))
        for side in ("left_hand", "right_hand"):
            assert out.vertices[body.landmark_indices[side], 1] == pytest.approx(shoulder - drop, abs=0.03)


def test_load_pose(tmp_path, body):
    pose = {"left_elbow": [0.0, -1.0, 0.0], "jaw": [0.2, 0.0, 0.0], "right_thumb2": [0.0, 0.1, 0.3]}
    path = tmp_path / "pose.json"
    path.write_text(json.dumps({"model": "smplx", "pose": pose}))
    loaded = body.load_pose(path)
    assert loaded.shape == (55, 3)
    for name, rotvec in pose.items():
        np.testing.assert_array_equal(loaded[body.joint_names.index(name)], rotvec)
    assert np.count_nonzero(np.abs(loaded).sum(axis=1)) == 3
    assert (body.pose(path) == loaded).all()
    saved = body.params(pose=loaded).to_dict(body)
    assert set(saved["pose_by_name"]) == set(pose)
    assert (BodyParams.from_dict(saved).pose == loaded).all()


# -- errors ---------------------------------------------------------------------------------------


def test_missing_files_name_the_file_and_the_download(tmp_path):
    for path, expected in ((tmp_path / "nowhere", "nowhere/SMPLX_NEUTRAL.npz"), (tmp_path, "SMPLX_NEUTRAL.npz"), (tmp_path / "x.npz", "x.npz")):
        with pytest.raises(ConfigError, match="smpl-x.is.tue.mpg.de") as err:
            SMPLXBody(path)
        assert expected in str(err.value) and "--body anny" in str(err.value)
    with pytest.raises(ConfigError, match="SMPLX_MALE.npz"):
        SMPLXBody(tmp_path, gender="male")
    with pytest.raises(ConfigError, match="model path"):
        create_body("smplx")


def test_bad_gender_and_betas(model_dir):
    with pytest.raises(ConfigError, match="gender 'alien'.*neutral"):
        SMPLXBody(model_dir, gender="alien")
    with pytest.raises(ConfigError, match="num_betas"):
        SMPLXBody(model_dir, num_betas="many")


def test_pickles_are_refused(tmp_path):
    pkl = tmp_path / "SMPLX_NEUTRAL.pkl"
    pkl.write_bytes(pickle.dumps({"v_template": np.zeros((3, 3))}))
    with pytest.raises(ConfigError, match="pickle.*npz"):
        SMPLXBody(pkl)
    with pytest.raises(ConfigError, match="pickles are not loaded"):
        SMPLXBody(tmp_path)  # the folder holds only the .pkl
    disguised = tmp_path / "disguised.npz"
    disguised.write_bytes(pkl.read_bytes())
    with pytest.raises(ConfigError, match="not a readable"):
        SMPLXBody(disguised)


def test_incomplete_or_pickled_arrays_are_named(tmp_path):
    with pytest.raises(ConfigError, match="'shapedirs'") as err:
        SMPLXBody(write_smplx_fixture(tmp_path / "a.npz", omit=("shapedirs",)))
    assert "a.npz" in str(err.value)
    with pytest.raises(ConfigError, match="'weights'.*unpickling"):
        SMPLXBody(write_smplx_fixture(tmp_path / "b.npz", pickled=("weights",)))
    np.savez(tmp_path / "c.npz", **{**dict(np.load(tmp_path / "a.npz", allow_pickle=True)), "shapedirs": np.zeros((7, 3, 20))})
    with pytest.raises(ConfigError, match="'shapedirs' has shape"):
        SMPLXBody(tmp_path / "c.npz")


def test_object_arrays_in_the_file_are_never_unpickled(model_dir, monkeypatch):
    assert "joint2num" in np.load(model_dir / "SMPLX_NEUTRAL.npz").files  # the fixture has one

    def refuse(*args, **kwargs):
        raise AssertionError("unpickled")

    monkeypatch.setattr(pickle, "load", refuse)
    monkeypatch.setattr(pickle, "loads", refuse)
    assert SMPLXBody(model_dir).n_joints == 55
