"""The SMPL-X adapter through the whole scan pipeline, on a CONNECTED stand-in model.

The real SMPL-X files may not be redistributed, and the box fixture of test_body_smplx.py is in
55 pieces (geodesics refuse it), so these tests write an SMPL-X-format file around Anny's neutral
body (tests/body/smplx_fixture.py::write_smplx_fixture_from_anny): SMPL-X's frame, joints and
kinematic tree, Anny's surface and skinning, Anny's A-pose as the rest pose.

One end-to-end run (about 25 s on one CPU thread; the whole module about 30 s), shared by the
module: a posed SMPL-X body (left elbow bent 50 degrees, right arm lifted 25) scanned by a
low-resolution scanner with a floor, then ``register_scan(..., body="smplx")`` with the fast
settings of test_registration.py; the CLI then reruns it from the cache.
"""

from __future__ import annotations

import dataclasses
import json
import time

import numpy as np
import pytest
import trimesh

smplx = pytest.importorskip("smplx")

from smplx_fixture import ANNY_BONES, JOINT_NAMES, write_smplx_fixture_from_anny

from fusereg.body import create_body
from fusereg.body.fit import closest_surface
from fusereg.body.repose import target_params
from fusereg.cli import main
from fusereg.geometry.topology import components
from fusereg.jobs.register import register_scan
from fusereg.landmarks.format import HUMAN_LANDMARKS
from fusereg.scan.scanner import PROFILES, save_scan, scan_mesh

FAST = ("train.steps=300", "cleaned.cleanup.target_points=3000", "fit.refine_rounds=1")
SCANNER = dataclasses.replace(PROFILES["body_scanner"], name="small_body_scanner", width=64, height=96, distance=3.2)


@pytest.fixture(scope="module")
def model_dir(anny_body, tmp_path_factory):
    root = tmp_path_factory.mktemp("smplx_from_anny")
    write_smplx_fixture_from_anny(root, anny_body)
    return root


@pytest.fixture(scope="module")
def body(model_dir):
    return create_body("smplx", model_path=model_dir)


def _axis(joints: np.ndarray, parent: str, child: str, towards) -> np.ndarray:
    """Unit axis: a positive angle about it turns the bone parent -> child towards ``towards``."""
    d = joints[JOINT_NAMES.index(child)] - joints[JOINT_NAMES.index(parent)]
    a = np.cross(d / np.linalg.norm(d), towards)
    return a / np.linalg.norm(a)


# -- the fixture model ------------------------------------------------------------------------------


def test_fixture_from_anny_is_a_connected_smplx_body(anny_body, model_dir, body):
    assert JOINT_NAMES == tuple(smplx.joint_names.JOINT_NAMES[:55]) == body.joint_names
    assert body.name == "smplx" and body.n_vertices == anny_body.n_vertices and body.n_joints == 55
    template = body.template()
    assert len(np.unique(components(body.faces, body.n_vertices))) == 1
    np.testing.assert_allclose(body.weights.sum(axis=1), 1.0, atol=1e-12)
    # Anny's rest body turned into SMPL-X's frame: (x, y, z) = (x, z, -y) of Anny; the pelvis at 0.
    a = anny_body.template().vertices
    np.testing.assert_allclose(template.vertices, np.column_stack([a[:, 0], a[:, 2], -a[:, 1]]), atol=1e-6)
    # The joints regress to the Anny bone heads they stand for (within 2 mm).
    _, heads = anny_body._forward({}, {})
    bone = {label: j for j, label in enumerate(anny_body.bone_labels)}
    want = np.array([heads[[bone[b] for b in ANNY_BONES[name]]].mean(axis=0) for name in JOINT_NAMES])
    want = np.column_stack([want[:, 0], want[:, 2], -want[:, 1]])
    joints = body.forward(body.params()).joints
    assert np.linalg.norm(joints - want, axis=1).max() < 0.002  # measured 1.7 mm (a fingertip), most < 1 mm
    assert np.linalg.norm(joints[0]) < 1e-3
    up = {n: joints[JOINT_NAMES.index(n), 1] for n in ("left_knee", "pelvis", "spine1", "spine2", "spine3", "neck", "head")}
    assert list(up.values()) == sorted(up.values())  # the spine climbs, +y up
    assert joints[JOINT_NAMES.index("left_shoulder"), 0] > 0.1 > -0.1 > joints[JOINT_NAMES.index("right_shoulder"), 0]


def test_fixture_landmarks_and_named_poses(body):
    lm = body.landmarks()
    assert lm.names == HUMAN_LANDMARKS
    v = body.template().vertices
    p = dict(zip(HUMAN_LANDMARKS, v[lm.indices]))
    assert p["head_top"][1] >= v[:, 1].max() - 1e-9  # the highest point, +y up
    assert p["left_hand"][0] > 0.4 and p["right_hand"][0] < -0.4  # +x: the body's left
    for side in ("left", "right"):
        assert p[f"{side}_foot"][1] < v[:, 1].min() + 0.03  # the feet lowest
        assert p[f"{side}_foot"][2] > 0.1  # the toe tips, in front (the body faces +z)
        assert p[f"{side}_hand"][1] < 0.1  # A-pose rest: hands at hip height
    assert p["left_foot"][0] > 0 > p["right_foot"][0]
    # The T-pose lifts the hands to shoulder height (they sit 0.42 m below it at rest).
    out = body.forward(body.params(pose=body.named_pose("T")))
    for side in ("left", "right"):
        shoulder = out.joints[JOINT_NAMES.index(f"{side}_shoulder"), 1]
        assert out.vertices[body.landmark_indices[f"{side}_hand"], 1] == pytest.approx(shoulder, abs=0.05)  # measured 2.7 cm below


# -- a scan registered to it --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def truth(body, tmp_path_factory):
    """A posed fixture body (left elbow bent, right arm lifted) and its saved virtual scan (with a floor)."""
    joints = body.forward(body.params()).joints
    pose = np.zeros((55, 3))
    pose[JOINT_NAMES.index("left_elbow")] = _axis(joints, "left_elbow", "left_wrist", [0.0, 0.0, 1.0]) * np.deg2rad(50)  # forearm forwards
    pose[JOINT_NAMES.index("right_shoulder")] = _axis(joints, "right_shoulder", "right_elbow", [-1.0, 0.0, 0.0]) * np.deg2rad(25)  # arm out
    params = body.params(pose=pose)
    mesh = body.forward(params).mesh("smplx_posed")
    scan = scan_mesh(mesh, SCANNER, seed=1, floor=True)
    path = save_scan(scan, tmp_path_factory.mktemp("scan") / "smplx_posed_scan.ply")
    return {"params": params, "vertices": mesh.vertices, "scan": path}


@pytest.fixture(scope="module")
def registered(model_dir, truth, tmp_path_factory):
    out = tmp_path_factory.mktemp("registered_smplx")
    return register_scan(truth["scan"], out, body="smplx", model_path=model_dir, overrides=FAST)


def test_truth_is_posed(body, truth):
    rest = body.template().vertices
    hand = body.landmark_indices["left_hand"]
    assert truth["vertices"][hand, 2] - rest[hand, 2] > 0.1  # the bent elbow brings the hand forwards
    hand = body.landmark_indices["right_hand"]
    assert truth["vertices"][hand, 1] - rest[hand, 1] > 0.1  # the lifted arm raises it


@pytest.mark.slow
def test_register_smplx_scan(body, truth, registered):
    out = registered.out_dir
    params = json.loads((out / "params.json").read_text())
    assert params["model"] == "smplx"
    fitted = body.check_params(registered.run.value("body_fit").params)
    np.testing.assert_array_equal(np.array(params["pose"]), fitted.pose)
    mesh = trimesh.load(out / "fitted_body.ply", process=False)
    assert mesh.vertices.shape == (body.n_vertices, 3)
    np.testing.assert_array_equal(mesh.faces, body.faces)
    np.testing.assert_allclose(mesh.vertices, body.forward(fitted).vertices, atol=1e-5)

    summary = json.loads((out / "summary.json").read_text())
    assert summary["model"] == "smplx" and summary == registered.summary
    assert summary["scan_to_surface_mm"]["mean"] < 15.0  # measured 6.8
    v2v = 1000 * np.linalg.norm(mesh.vertices - truth["vertices"], axis=1).mean()
    to_true_surface = 1000 * closest_surface(truth["vertices"], body.faces, mesh.vertices)[2].mean()
    # Measured with these settings (scan seeds 0-3, elbow 30-70 degrees, arm 10-40): 6.0-7.0 mm scan
    # to fitted surface, 31-39 mm mean vertex error, 6.5-8.0 mm to the true surface.
    assert v2v < 60.0  # measured 35.5
    assert to_true_surface < 15.0  # measured 7.6
    # The re-posed scan lies on the true body in SMPL-X's T-pose (measured 7.2 mm both ways; 6.3-8.1).
    t_body = body.forward(target_params(truth["params"], body.named_pose("T")))
    for method in ("lbs", "offsets"):
        points = registered.run.value(f"reposed_{method}").shape.points
        assert 1000 * closest_surface(t_body.vertices, body.faces, points)[2].mean() < 20.0, method


@pytest.mark.slow
def test_cli_register_smplx_reuses_the_run(model_dir, truth, registered, capsys):
    """``fusereg register --body smplx`` on the same scan and folder: every node comes from the cache.
    The folder was written through the Python API, which records no command's outputs, so the
    command is told it may replace them (``--overwrite``); its caches stay either way."""
    out = registered.out_dir
    before = (out / "params.json").read_bytes()
    argv = ["register", str(truth["scan"]), "--body", "smplx", "--model-path", str(model_dir), "--out", str(out), "-q", "--overwrite"]
    t0 = time.perf_counter()
    assert main(argv + [a for s in FAST for a in ("--set", s)]) == 0
    assert time.perf_counter() - t0 < 10.0  # every node cached: measured 0.1 s
    assert "register: smplx fitted" in capsys.readouterr().out
    assert (out / "params.json").read_bytes() == before
