"""fusereg.jobs.match: FUSE between shapes in memory and between files, across representations."""

import dataclasses
import json

import numpy as np
import pytest

from fusereg.correspondence.metrics import euclidean_errors
from fusereg.correspondence.refine import RefineSpec
from fusereg.flow.cache import FlowCache
from fusereg.jobs.match import MatchResult, match_files, match_shapes, software_versions


def test_match_shapes(make_capsule, capsule_landmarks, tiny_fuse_config, tmp_path):
    src, tgt = make_capsule(0), make_capsule(1)
    cache = FlowCache(tmp_path)
    result = match_shapes(src, capsule_landmarks, tgt, capsule_landmarks, tiny_fuse_config, cache, show_progress=False)
    assert isinstance(result, MatchResult)
    # By default the FUSE map is refined (ZoomOut held by the embedding, then shell steps), and better for it.
    assert result.initial.method == "fuse" and result.correspondence.method == "fuse_shells"
    assert result.correspondence.target_index.shape == (578,)
    assert result.source.shape is src and result.target.shape is tgt
    refined = euclidean_errors(result.correspondence.target_index, np.arange(578), tgt.points).mean()
    initial = euclidean_errors(result.initial.target_index, np.arange(578), tgt.points).mean()
    assert refined < 0.1 and refined < initial
    assert result.refinement["method"] == "shells" and result.refinement["refine_s"] > 0
    again = match_shapes(src, capsule_landmarks, tgt, capsule_landmarks, tiny_fuse_config, cache, show_progress=False)
    assert again.source.cached and again.target.cached and again.refinement["basis_source_cached"]
    np.testing.assert_array_equal(again.correspondence.target_index, result.correspondence.target_index)
    plain = dataclasses.replace(tiny_fuse_config, refine=RefineSpec(method="none"))
    unrefined = match_shapes(src, capsule_landmarks, tgt, capsule_landmarks, plain, cache, show_progress=False)
    assert unrefined.correspondence is unrefined.initial and unrefined.correspondence.method == "fuse"
    np.testing.assert_array_equal(unrefined.correspondence.target_index, result.initial.target_index)


def test_match_a_point_cloud_file_to_a_mesh_file(ellipsoid, tiny_fuse_config, tmp_path):
    from fusereg.shapes import save_shape

    mesh, lm = ellipsoid
    cloud_path = tmp_path / "scan.npy"
    np.save(cloud_path, mesh.vertices)  # the mesh's vertices as a scan, same point order
    mesh_path = save_shape(mesh, tmp_path / "template.ply")
    out = tmp_path / "out"
    summary = match_files(cloud_path, mesh_path, out, tiny_fuse_config, source_landmarks=lm, render=False, show_progress=False)
    assert summary["source_kind"] == "PointCloud" and summary["target_kind"] == "TriangleMesh"
    assert summary["n_source"] == summary["n_target"] == 642
    assert summary["flows_cached"] == {"source": False, "target": False}
    assert json.loads((out / "summary.json").read_text()) == json.loads(json.dumps(summary))
    assert sorted(p.name for p in out.iterdir()) == ["correspondence.npz", "report.md", "source_colored.ply", "summary.json"]
    assert summary["status"] == "ok" and summary["reasons"] == []
    assert (out / "report.md").read_text().splitlines()[2].startswith("**Verdict: plausible**")
    with np.load(out / "correspondence.npz") as z:
        idx = z["target_index"]
    assert euclidean_errors(idx, np.arange(642), mesh.vertices).mean() < 0.05


def test_match_a_mesh_file_to_a_signed_distance_field_file_of_itself(ellipsoid, tiny_fuse_config, tmp_path):
    from fusereg.landmarks.format import Landmarks
    from fusereg.sdf import save_sdf, sdf_from_mesh
    from fusereg.shapes import load_shape, save_shape

    mesh, lm = ellipsoid
    mesh_path = save_shape(mesh, tmp_path / "ellipsoid.ply")
    sdf_path = save_sdf(sdf_from_mesh(mesh, spacing=0.06), tmp_path / "ellipsoid_sdf.npz")
    field = load_shape(sdf_path)
    on_field = Landmarks(lm.names, field.nearest_samples(mesh.vertices[lm.indices]))  # positions snapped onto the level set
    out = tmp_path / "out"
    summary = match_files(mesh_path, sdf_path, out, tiny_fuse_config, source_landmarks=lm, target_landmarks=on_field, render=False, show_progress=False)
    assert summary["source_kind"] == "TriangleMesh" and summary["target_kind"] == "SignedDistanceField"
    assert summary["n_target"] == len(field.points)
    with np.load(out / "correspondence.npz") as z:
        idx = z["target_index"]
    # The same ellipsoid on both sides: each vertex maps to level-set samples near itself.
    err = np.linalg.norm(field.points[idx] - mesh.vertices, axis=1) / np.ptp(mesh.vertices, axis=0).max()
    assert err.mean() < 0.05


def test_landmarks_are_required(capsule_dataset, tmp_path):
    with pytest.raises(ValueError, match="source_landmarks is required"):
        match_files(capsule_dataset / "capsule_0.off", capsule_dataset / "capsule_1.off", tmp_path)


def test_landmark_objects_are_checked_against_the_shape(capsule_dataset, capsule_landmarks, tmp_path):
    from fusereg.errors import LandmarkError
    from fusereg.landmarks.format import Landmarks

    far = Landmarks(capsule_landmarks.names, capsule_landmarks.indices + 1000)
    with pytest.raises(LandmarkError, match="capsule_0"):
        match_files(capsule_dataset / "capsule_0.off", capsule_dataset / "capsule_1.off", tmp_path / "o", source_landmarks=far)


def test_software_versions():
    v = software_versions()
    assert {"fusereg", "python", "platform", "numpy", "torch"} <= set(v)


def test_match_files_checks_its_folder_first(capsule_dataset, tmp_path, monkeypatch):
    from fusereg.errors import FuseregError
    from fusereg.jobs import match

    monkeypatch.setattr(match, "match_shapes", lambda *a, **k: pytest.fail("computed before checking the output folder"))
    file = tmp_path / "f"
    file.write_text("")
    with pytest.raises(FuseregError, match=f"output folder {file} is an existing file, not a folder"):
        match.match_files(capsule_dataset / "capsule_0.off", capsule_dataset / "capsule_1.off", file, source_landmarks=capsule_dataset / "landmarks.json")


def _mirrored(lm):
    """The labelling a user makes who reads left and right from the shape's own point of view."""
    from fusereg.landmarks.format import Landmarks

    swap = {"left_hand": "right_hand", "right_hand": "left_hand", "left_foot": "right_foot", "right_foot": "left_foot"}
    where = dict(zip(lm.names, lm.indices))
    return Landmarks(lm.names, [where[swap.get(n, n)] for n in lm.names])


def test_a_map_from_a_mirrored_labelling_fails_writes_no_map_and_exits_3(anny_body, tiny_fuse_config, tmp_path):
    from fusereg.body.poses import hard_body
    from fusereg.cli import main
    from fusereg.shapes import save_shape

    files = []
    for seed in (0, 4):  # hands on hips, arms up
        name, params = hard_body(seed, body=anny_body)
        files.append(save_shape(anny_body.forward(params).mesh(name), tmp_path / f"{name}.ply"))
    src, tgt = files
    lm = anny_body.landmarks()
    (tmp_path / "right.json").write_text(json.dumps(lm.to_json()))
    (tmp_path / "mirrored.json").write_text(json.dumps(_mirrored(lm).to_json()))
    # Unrefined maps: the verdict is the point, and the refinement's bases on two bodies are slow.
    config = dataclasses.replace(tiny_fuse_config, refine=RefineSpec(method="none"))
    cache = FlowCache(tmp_path / "flows")
    run = lambda out, target_lm: match_files(src, tgt, tmp_path / out, config, lm, target_lm, cache, render=False, show_progress=False)
    summary = run("bad", _mirrored(lm))
    assert summary["status"] == "failed" and any("check the target's landmark file" in r for r in summary["reasons"])
    assert summary["verdict"]["chirality"]["target"] < 0 < summary["verdict"]["chirality"]["source"]
    assert sorted(p.name for p in (tmp_path / "bad").iterdir()) == ["report.md", "summary.json"]
    assert "**Verdict: FAILED** (no correspondence.npz written" in (tmp_path / "bad" / "report.md").read_text()
    assert run("right", lm)["status"] == "ok"
    # The command says so and exits with 3; --keep-failed writes the map all the same.
    sets = ["train.steps=300", "train.batch_size=256", "train.lr=5e-3", "train.pool_size=5000", "train.ema=0.99", "refine.method=none"]
    sets += [f"arch.{k}={v}" for k, v in dataclasses.asdict(config.arch).items()]
    argv = ["match", str(src), str(tgt), "--landmarks", str(tmp_path / "right.json"), "--target-landmarks", str(tmp_path / "mirrored.json")]
    argv += ["--no-render", "--cache", str(tmp_path / "flows"), "-q", *(a for s in sets for a in ("--set", s))]
    assert main([*argv, "--out", str(tmp_path / "cli")]) == 3 and not (tmp_path / "cli" / "correspondence.npz").exists()
    assert main([*argv, "--out", str(tmp_path / "kept"), "--keep-failed"]) == 3 and (tmp_path / "kept" / "correspondence.npz").is_file()


def test_shapes_in_different_units_are_refused_before_any_work(capsule_dataset, capsule_landmarks, tmp_path, monkeypatch):
    import trimesh

    from fusereg.errors import ShapeError
    from fusereg.jobs import match

    mesh = trimesh.load(capsule_dataset / "capsule_1.off", process=False)
    mesh.vertices *= 1000.0  # the same kind of shape in millimetres
    mm = tmp_path / "capsule_mm.off"
    mesh.export(mm)
    monkeypatch.setattr(match, "match_shapes", lambda *a, **k: pytest.fail("computed before checking the units"))
    with pytest.raises(ShapeError, match=r"capsule_0.off is 2.5\d* units across and \S*capsule_mm.off 3\d{3} \(1.\d+e\+03 times the size\).*different units"):
        match.match_files(capsule_dataset / "capsule_0.off", mm, tmp_path / "o", source_landmarks=capsule_landmarks)
