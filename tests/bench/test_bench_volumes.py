"""The volume benchmark: known truth from skinned bodies, its folder, its loader and its scores.

Anny bodies take fTetWild half a minute each even coarse, so the data here is a skinned capsule
(two bones, of the same construction as Anny's bodies): an affine one, whose truth is known in
closed form, and a bent one. fTetWild seeds itself from the system, so the determinism test
holds the tetrahedralization fixed (memoized) and checks everything else is a function of the seed.
"""

from __future__ import annotations

import math
import shutil

import numpy as np
import pytest
import trimesh

from fusereg.bench import volumes
from fusereg.bench.volumes import (
    SUMMARY_KEYS,
    SkinnedBody,
    build_volume_dataset,
    format_volume_table,
    harmonic_extension,
    load_volume_dataset,
    run_volume_benchmark,
)
from fusereg.errors import FuseregError
from fusereg.flow.cache import FlowCache
from fusereg.landmarks.format import HUMAN_LANDMARKS
from fusereg.shapes import TriangleMesh
from fusereg.volume.tetmesh import TetMesh
from fusereg.volume.tetrahedralize import TetrahedralizeConfig

COARSE = TetrahedralizeConfig(edge_length_fac=0.08, epsilon=3e-3)


def _capsule() -> tuple[TriangleMesh, np.ndarray, np.ndarray]:
    """(rest surface (z up, 2.2 tall), (N, 2) weights of a lower and an upper bone, (5,) landmark vertices)."""
    base = trimesh.creation.capsule(height=1.6, radius=0.3, count=[16, 16])
    v = np.array(base.vertices)
    upper = np.clip((v[:, 2] + 0.3) / 0.6, 0.0, 1.0)
    weights = np.column_stack([1.0 - upper, upper])
    targets = {"head_top": [0, 0, 1.1], "right_hand": [-0.3, 0, 0.6], "right_foot": [-0.3, 0, -0.8], "left_foot": [0.3, 0, -0.8], "left_hand": [0.3, 0, 0.6]}
    lm = np.array([np.argmin(np.linalg.norm(v - targets[n], axis=1)) for n in HUMAN_LANDMARKS])
    return TriangleMesh(v, np.array(base.faces), name="capsule"), weights, lm


def _rotation(axis: int, angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    i, j = [k for k in range(3) if k != axis]
    r = np.eye(4)
    r[i, i], r[i, j], r[j, i], r[j, j] = c, -s, s, c
    return r


def _bodies(seed: int, rest: TriangleMesh, weights: np.ndarray, bend: bool) -> list[SkinnedBody]:
    """Two seeded bodies: a global affine map each, and (``bend``) the upper bone bent about x
    and the rest shape widened."""
    from fusereg.body.lbs import skin

    out = []
    for k in range(2):
        rng = np.random.default_rng(seed + k)
        g = _rotation(2, rng.uniform(-0.5, 0.5)) @ np.diag([*rng.uniform(0.9, 1.1, 3), 1.0])
        g[:3, 3] = rng.uniform(-0.2, 0.2, 3)
        upper = g @ _rotation(0, rng.uniform(0.3, 0.6)) if bend else g
        transforms = np.stack([g, upper])
        shaped = rest.vertices * ([rng.uniform(0.9, 1.1)] * 2 + [1.0]) if bend else rest.vertices
        out.append(SkinnedBody(f"body_{k}", shaped, skin(shaped, weights, transforms), transforms, {"seed": seed + k}))
    return out


@pytest.fixture(scope="module")
def affine_dataset(tmp_path_factory):
    """(root, bodies) of two affinely moved capsules: the truth is A_j A_i^-1 inside."""
    rest, weights, lm = _capsule()
    bodies = _bodies(0, rest, weights, bend=False)
    root = build_volume_dataset(tmp_path_factory.mktemp("affine"), rest, weights, bodies, lm, config=COARSE, show_progress=False)
    return root, bodies


def test_harmonic_extension_reproduces_linear_fields():
    rest, _, _ = _capsule()
    from fusereg.volume.tetrahedralize import tetrahedralize

    mesh = tetrahedralize(rest, COARSE)
    field = mesh.vertices @ np.array([[1.0, 2.0], [-1.0, 0.5], [0.3, 0.0]]) + [0.1, -2.0]
    b = mesh.boundary_vertices
    assert len(b) < len(mesh.vertices)  # there is an interior to solve for
    np.testing.assert_allclose(harmonic_extension(mesh, b, field[b]), field, atol=1e-9)


def test_truth_files_have_documented_shape(affine_dataset):
    root, _ = affine_dataset
    data = load_volume_dataset(root)
    assert data.names == ("body_0", "body_1")
    for a in data.names:
        for b in data.names:
            gt = np.load(root / "gt" / f"{a}__{b}.npy")
            assert gt.shape == (len(data.load(a).vertices), 3) and gt.dtype == np.float64
            idx = data.truth_index(a, b)
            assert idx.shape == (len(data.load(a).vertices),) and idx.dtype == np.int64
            assert idx.min() >= 0 and idx.max() < len(data.load(b).vertices)
    lm = data.landmarks("body_0")
    assert lm.names == HUMAN_LANDMARKS and set(lm.indices) <= set(data.load("body_0").boundary_vertices.tolist())
    assert (root / "reference" / "reference.vtu").is_file()


def test_identity_truth_is_own_position(affine_dataset):
    import meshio

    root, _ = affine_dataset
    data = load_volume_dataset(root)
    for name in data.names:
        mesh = data.load(name)
        stored = meshio.read(root / f"{name}.vtu").point_data
        inside, snap = stored["inside_reference"].astype(bool), stored["snap_distance"]
        err = np.linalg.norm(data.truth(name, name) - mesh.vertices, axis=1)
        # Inside R_k a vertex comes back exactly; outside it moves by its clamp, which is small.
        assert inside.any() and np.all(err[inside] < 1e-9)
        np.testing.assert_allclose(err[~inside], snap[~inside], atol=1e-9)
        assert snap.max() == pytest.approx(data.meta["shapes"][name]["outside_max_m"]) and snap.max() < 0.05
        assert (~inside).sum() == data.meta["shapes"][name]["outside"]


def test_affine_truth_is_exact_inside(affine_dataset):
    import meshio

    root, bodies = affine_dataset
    data = load_volume_dataset(root)
    a_i, a_j = (b.transforms[0] for b in bodies)
    inside = meshio.read(root / "body_0.vtu").point_data["inside_reference"].astype(bool)
    assert inside.sum() > 0.3 * len(inside)
    y = data.load("body_0").vertices
    expected = (np.c_[y, np.ones(len(y))] @ (a_j @ np.linalg.inv(a_i)).T)[:, :3]
    np.testing.assert_allclose(data.truth("body_0", "body_1")[inside], expected[inside], atol=1e-8)


def test_generator_is_deterministic_under_a_seed(tmp_path, monkeypatch):
    # fTetWild is not reproducible (it seeds from the system): hold its meshes fixed, so the
    # test covers the rest (bodies, extension, skinning, location, files).
    real, seen = volumes.tetrahedralize, {}

    def memo(mesh, config):
        key = (mesh.vertices.tobytes(), mesh.faces.tobytes())
        if key not in seen:
            seen[key] = real(mesh, config)
        t = seen[key]
        return TetMesh(t.vertices, t.tets, name=mesh.name)

    monkeypatch.setattr(volumes, "tetrahedralize", memo)
    rest, weights, lm = _capsule()
    roots = [
        build_volume_dataset(tmp_path / f"run{r}", rest, weights, _bodies(7, rest, weights, bend=True), lm, config=COARSE, show_progress=False) for r in (0, 1)
    ]
    one, two = (load_volume_dataset(r) for r in roots)
    assert one.names == two.names
    for a in one.names:
        np.testing.assert_array_equal(one.load(a).vertices, two.load(a).vertices)
        for b in one.names:
            np.testing.assert_array_equal(one.truth(a, b), two.truth(a, b))
    assert one.meta["shapes"]["body_0"]["reference_inverted_tets"] == 0
    # A bent body's truth is no affine map of the source: the bones moved apart.
    gt = one.truth("body_0", "body_1")
    assert np.isfinite(gt).all() and gt.shape == (len(one.load("body_0").vertices), 3)


def test_anny_bodies_follow_the_seed(anny_body):
    _, first = volumes.anny_bodies(2, seed=3, body=anny_body)
    _, again = volumes.anny_bodies(2, seed=3, body=anny_body)
    assert [b.name for b in first] == ["anny_0003", "anny_0004"]
    for b, c in zip(first, again):
        np.testing.assert_array_equal(b.vertices, c.vertices)
        assert b.info == c.info
    assert not np.allclose(first[0].vertices, first[1].vertices)


def test_benchmark_summary(affine_dataset, tiny_fuse_config, tmp_path):
    root, _ = affine_dataset
    result = run_volume_benchmark(root, tiny_fuse_config, cache=FlowCache(tmp_path / "flows"), show_progress=False, out=tmp_path / "bench.json")
    summary = result["summary"]
    for key in SUMMARY_KEYS + ("fuse_over_knn", "oracle_eucl"):
        assert key in summary and np.isfinite(summary[key]), key
    assert summary["pairs"] == 1 and summary["maps"] == 2
    assert 0 <= summary["oracle_eucl"] <= summary["knn_eucl"]
    assert [(r["source"], r["target"]) for r in result["pairs"]] == [("body_0", "body_1"), ("body_1", "body_0")]
    assert (tmp_path / "bench.json").is_file()
    # The affine pair's maps are right: the verdict passes them, and the table says so.
    assert summary["fuse_plausible_share"] == 1.0 and summary["knn_plausible_share"] == 1.0
    assert "plausible: fuse 100%" in format_volume_table(result)


@pytest.fixture
def copy_of(affine_dataset, tmp_path):
    root = tmp_path / "copy"
    shutil.copytree(affine_dataset[0], root)
    return root


def test_missing_truth_file_is_named(copy_of):
    (copy_of / "gt" / "body_0__body_1.npy").unlink()
    with pytest.raises(FileNotFoundError, match="body_0__body_1.npy"):
        load_volume_dataset(copy_of)


def test_truth_of_wrong_shape_is_named(copy_of):
    path = copy_of / "gt" / "body_1__body_0.npy"
    np.save(path, np.load(path)[:, :2])
    with pytest.raises(FuseregError, match=r"body_1__body_0\.npy.*shape"):
        load_volume_dataset(copy_of)


def test_index_truth_is_accepted(copy_of):
    data = load_volume_dataset(copy_of)
    idx = data.truth_index("body_0", "body_1")
    np.save(copy_of / "gt" / "body_0__body_1.npy", idx)
    again = load_volume_dataset(copy_of)
    np.testing.assert_array_equal(again.truth("body_0", "body_1"), again.load("body_1").vertices[idx])
    np.save(copy_of / "gt" / "body_0__body_1.npy", idx + 10**6)
    with pytest.raises(FuseregError, match=r"body_0__body_1\.npy.*indices"):
        load_volume_dataset(copy_of)


def test_missing_shape_or_meta_is_named(copy_of):
    (copy_of / "body_1.vtu").unlink()
    with pytest.raises(FileNotFoundError, match="body_1.vtu"):
        load_volume_dataset(copy_of)
    (copy_of / "meta.json").unlink()
    with pytest.raises(FileNotFoundError, match="meta.json"):
        load_volume_dataset(copy_of)
