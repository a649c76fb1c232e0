"""fusereg.dataset: scanning a dataset folder, its landmarks and its ground truth."""

import json
import shutil

import numpy as np
import pytest
import trimesh

from fusereg.dataset import Dataset, load_dataset
from fusereg.errors import FuseregError, LandmarkError
from fusereg.landmarks.format import HUMAN_LANDMARKS
from fusereg.shapes import TriangleMesh


@pytest.fixture
def dataset_copy(capsule_dataset, tmp_path):
    root = tmp_path / "ds"
    shutil.copytree(capsule_dataset, root)
    return root


def test_scan_finds_the_meshes_in_name_order(capsule_dataset):
    ds = load_dataset(capsule_dataset)
    assert isinstance(ds, Dataset) and ds.root == capsule_dataset
    assert ds.names == ("capsule_0", "capsule_1", "capsule_2")
    assert [p.name for p in ds.paths] == ["capsule_0.off", "capsule_1.off", "capsule_2.off"]


def test_only_mesh_files_count(dataset_copy):
    (dataset_copy / "notes.txt").write_text("hello")
    np.save(dataset_copy / "cloud.npy", np.zeros((4, 3)))
    (dataset_copy / "sub.ply").mkdir()  # a folder named like a mesh
    trimesh.creation.icosphere(1).export(dataset_copy / "a_ball.PLY")
    ds = load_dataset(dataset_copy)
    assert ds.names == ("a_ball", "capsule_0", "capsule_1", "capsule_2")


def test_pairs_are_all_unordered_pairs(capsule_dataset):
    assert load_dataset(capsule_dataset).pairs() == [("capsule_0", "capsule_1"), ("capsule_0", "capsule_2"), ("capsule_1", "capsule_2")]


def test_load_gives_the_shape_and_its_landmarks(capsule_dataset, capsule_landmarks, make_capsule):
    shape, lm = load_dataset(capsule_dataset).load("capsule_1")
    assert isinstance(shape, TriangleMesh) and shape.name == "capsule_1"
    np.testing.assert_allclose(shape.vertices, make_capsule(1).vertices, atol=1e-6)
    assert lm.names == HUMAN_LANDMARKS
    np.testing.assert_array_equal(lm.indices, capsule_landmarks.indices)


def test_per_shape_landmark_tables(dataset_copy, capsule_landmarks):
    table = capsule_landmarks.to_json()
    shifted = {"landmarks": {k: v + 1 for k, v in table["landmarks"].items()}}
    (dataset_copy / "landmarks.json").write_text(json.dumps({"shapes": {"capsule_0": table, "capsule_1": shifted}}))
    ds = load_dataset(dataset_copy)
    np.testing.assert_array_equal(ds.load("capsule_1")[1].indices, capsule_landmarks.indices + 1)
    with pytest.raises(LandmarkError, match="'capsule_2'"):
        ds.load("capsule_2")


# --- ground truth ------------------------------------------------------------------------------


def test_default_ground_truth_is_the_shared_index(capsule_dataset):
    np.testing.assert_array_equal(load_dataset(capsule_dataset).ground_truth("capsule_0", "capsule_1", 578, 578), np.arange(578))


def test_ground_truth_needs_equal_sizes_without_a_file(capsule_dataset):
    with pytest.raises(FuseregError, match=r"gt/capsule_0__capsule_1\.npy.*578 vs 600"):
        load_dataset(capsule_dataset).ground_truth("capsule_0", "capsule_1", 578, 600)


@pytest.mark.parametrize("suffix", [".npy", ".txt"])
def test_ground_truth_files(dataset_copy, suffix):
    gt = np.random.default_rng(0).integers(-1, 600, size=578)
    (dataset_copy / "gt").mkdir()
    path = dataset_copy / "gt" / f"capsule_0__capsule_2{suffix}"
    if suffix == ".npy":
        np.save(path, gt)
    else:
        np.savetxt(path, gt, fmt="%d")
    ds = load_dataset(dataset_copy)
    got = ds.ground_truth("capsule_0", "capsule_2", 578, 600)
    assert got.dtype == np.int64
    np.testing.assert_array_equal(got, gt)
    # the file is for that ordered pair only
    with pytest.raises(FuseregError):
        ds.ground_truth("capsule_2", "capsule_0", 600, 578)


def test_npy_ground_truth_wins_over_txt(dataset_copy):
    (dataset_copy / "gt").mkdir()
    np.save(dataset_copy / "gt" / "capsule_0__capsule_1.npy", np.zeros(578, dtype=np.int64))
    np.savetxt(dataset_copy / "gt" / "capsule_0__capsule_1.txt", np.ones(578, dtype=np.int64), fmt="%d")
    np.testing.assert_array_equal(load_dataset(dataset_copy).ground_truth("capsule_0", "capsule_1", 578, 578), 0)


@pytest.mark.parametrize(
    "values, words",
    [
        (np.arange(500), ["expected 578 indices", "got 500"]),
        (np.full(578, 578), ["[-1, 578)", "578"]),
        (np.full(578, -2), ["[-2, -2]"]),
    ],
)
def test_bad_ground_truth_files_name_the_file(dataset_copy, values, words):
    (dataset_copy / "gt").mkdir()
    path = dataset_copy / "gt" / "capsule_0__capsule_1.txt"
    np.savetxt(path, values, fmt="%d")
    with pytest.raises(FuseregError) as exc:
        load_dataset(dataset_copy).ground_truth("capsule_0", "capsule_1", 578, 578)
    assert str(path) in str(exc.value)
    for w in words:
        assert w in str(exc.value)


def test_empty_ground_truth_file(dataset_copy):
    (dataset_copy / "gt").mkdir()
    np.save(dataset_copy / "gt" / "capsule_0__capsule_1.npy", np.zeros(0, dtype=np.int64))
    with pytest.raises(FuseregError, match="capsule_0__capsule_1.npy"):
        load_dataset(dataset_copy).ground_truth("capsule_0", "capsule_1", 578, 578)


# --- folder errors -----------------------------------------------------------------------------


def test_missing_folder(tmp_path):
    with pytest.raises(FileNotFoundError, match="no such dataset folder") as exc:
        load_dataset(tmp_path / "absent")
    assert str(tmp_path / "absent") in str(exc.value)


def test_missing_landmarks_file(dataset_copy):
    (dataset_copy / "landmarks.json").unlink()
    with pytest.raises(FileNotFoundError, match="landmarks.json: missing") as exc:
        load_dataset(dataset_copy)
    assert str(dataset_copy) in str(exc.value)


def test_too_few_meshes(tmp_path):
    root = tmp_path / "one"
    root.mkdir()
    trimesh.creation.icosphere(1).export(root / "only.off")
    (root / "landmarks.json").write_text("{}")
    with pytest.raises(FuseregError, match="at least 2 meshes.*found 1"):
        load_dataset(root)


def test_faust(faust_dir):
    ds = load_dataset(faust_dir)
    assert len(ds.names) >= 2 and "tr_reg_000" in ds.names
    assert len(ds.pairs()) == len(ds.names) * (len(ds.names) - 1) // 2
    shape, lm = ds.load("tr_reg_000")
    assert len(shape.points) == 6890 and lm.names == HUMAN_LANDMARKS
    np.testing.assert_array_equal(ds.ground_truth("tr_reg_000", ds.names[1], 6890, 6890), np.arange(6890))
