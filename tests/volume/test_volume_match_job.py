"""fusereg match-volumes (fusereg.jobs.match_volumes) and the match_volumes graph, end to end on small tet meshes: a box and an
independently meshed copy of it (other cells, other vertices), with the truth known."""

import json
import subprocess
import sys

import numpy as np
import pytest

from fusereg.jobs.match_volumes import match_volumes
from fusereg.volume.tetmesh import read_tetmesh, save_tetmesh

# Tiny flows: the test checks the path, not FUSE's accuracy (see bench volumes for that).
TINY = [{"train": {"steps": 300, "batch_size": 256, "lr": 5e-3, "pool_size": 5000, "ema": 0.99, "device": "cpu"}, "arch": {"width": 32, "depth": 2, "n_freqs": 3, "time_freqs": 2}}]
SIZE = (1.0, 0.3, 0.2)


def _landmarks(volume) -> dict:
    # Five boundary points that break the box's symmetries: the top, two "hands" at the sides,
    # two "feet" at the bottom front and back.
    spots = {"head_top": (1.0, 0.15, 0.1), "right_hand": (0.7, 0.0, 0.1), "right_foot": (0.0, 0.05, 0.0), "left_foot": (0.0, 0.25, 0.2), "left_hand": (0.7, 0.3, 0.1)}
    bv = volume.boundary_vertices
    table = {n: int(bv[np.argmin(np.linalg.norm(volume.vertices[bv] - p, axis=1))]) for n, p in spots.items()}
    return {"landmarks": table, "order": list(spots)}


@pytest.fixture(scope="module")
def boxes(tmp_path_factory, make_grid):
    root = tmp_path_factory.mktemp("boxes")
    a = make_grid((10, 3, 2), size=SIZE, jitter=0.1, seed=1, name="box_a")
    b = make_grid((12, 4, 3), size=SIZE, jitter=0.1, seed=2, name="box_b")
    save_tetmesh(a, root / "box_a.vtu")
    save_tetmesh(b, root / "box_b.vtu", point_data={"temperature": b.vertices[:, 0] * 10.0}, cell_data={"material": np.arange(len(b.tets)) % 3})
    (root / "landmarks.json").write_text(json.dumps({"shapes": {"box_a": _landmarks(a), "box_b": _landmarks(b)}}))
    np.save(root / "truth.npy", a.vertices)  # the same box: each vertex's true position is its own
    return root, a, b


def test_match_volumes_writes_the_map_the_fields_and_the_errors(boxes, tmp_path):
    root, a, b = boxes
    result = match_volumes(root / "box_a.vtu", root / "box_b.vtu", root / "landmarks.json", tmp_path / "out", fields=root / "box_b.vtu", truth=root / "truth.npy", overrides=TINY)
    for name in ("map.npz", "source_mapped.vtu", "source.vtu", "target.vtu", "correspondence.png", "summary.json", "report.md"):
        assert (tmp_path / "out" / name).is_file(), name
    mapped = read_tetmesh(tmp_path / "out" / "source_mapped.vtu")
    assert len(mapped.mesh.vertices) == len(a.vertices)
    index = mapped.point_data["target_vertex"]
    np.testing.assert_array_equal(index, np.load(tmp_path / "out" / "map.npz")["target_vertex"])
    # The target's own fields arrive under their names, read at the matched points.
    np.testing.assert_allclose(mapped.point_data["temperature"], b.vertices[index, 0] * 10.0)
    assert mapped.cell_data["material"].shape[0] == len(a.tets)
    s = result.summary
    assert {"eucl", "interior_eucl", "boundary_eucl", "coverage"} <= set(s)
    assert result.ok and s["status"] == "ok" and s["reasons"] == [], s
    assert "Verdict: plausible" in (tmp_path / "out" / "report.md").read_text()
    # The map follows the box: far better than a map that ignores position (about 0.35 here).
    shuffled = np.random.default_rng(0).permutation(len(b.vertices))[: len(a.vertices)]
    chance = np.linalg.norm(b.vertices[shuffled] - a.vertices, axis=1).mean() / np.linalg.norm(SIZE)
    assert s["eucl"] < 0.3 * chance, (s["eucl"], chance)


def test_an_independently_meshed_copy_is_matched_better_than_by_nearest_neighbour(boxes, tmp_path):
    """box_b is box_a meshed again (other cells, other vertices): FUSE must beat nearest neighbour
    on the same embedding (measured with these flows: 0.039 against 0.046)."""
    root, _, _ = boxes
    errors = {}
    for method in ("fuse", "knn"):
        run = match_volumes(root / "box_a.vtu", root / "box_b.vtu", root / "landmarks.json", tmp_path / method, truth=root / "truth.npy", method=method, overrides=TINY, render=False)
        errors[method] = run.summary["eucl"]
    assert errors["fuse"] < 0.95 * errors["knn"], errors


def test_the_cli_refuses_an_open_surface_before_any_flow(boxes, tmp_path):
    import trimesh

    root, _, _ = boxes
    sphere = trimesh.creation.icosphere(subdivisions=2)
    trimesh.Trimesh(sphere.vertices, sphere.faces[:-3], process=False).export(tmp_path / "open.ply")  # a hole
    cmd = [sys.executable, "-m", "fusereg.cli", "match-volumes", str(tmp_path / "open.ply"), str(root / "box_b.vtu"), "--landmarks", str(root / "landmarks.json"), "--out", str(tmp_path / "o")]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert done.returncode == 2, done.stderr
    assert "open.ply" in done.stderr and "not closed" in done.stderr
    assert not (tmp_path / "o" / "map.npz").exists()


def test_landmarks_off_the_boundary_are_refused(boxes, tmp_path):
    from fusereg.errors import LandmarkError
    from fusereg.stages import load_volume_landmarks

    root, a, _ = boxes
    inner = int(np.setdiff1d(np.arange(len(a.vertices)), a.boundary_vertices)[0])
    table = _landmarks(a)
    table["landmarks"]["head_top"] = inner
    (tmp_path / "lm.json").write_text(json.dumps(table))
    with pytest.raises(LandmarkError, match="not on the shape's boundary"):
        load_volume_landmarks(a, tmp_path / "lm.json")
    # A position inside snaps to the boundary instead.
    top = int(a.boundary_vertices[np.argmax(a.vertices[a.boundary_vertices, 2])])
    table["landmarks"]["head_top"] = (a.vertices[top] - [0, 0, 0.01]).tolist()  # 1 cm under the top face
    (tmp_path / "lm.json").write_text(json.dumps(table))
    lm = load_volume_landmarks(a, tmp_path / "lm.json")
    assert lm.indices[0] in set(a.boundary_vertices.tolist())
    assert np.linalg.norm(a.vertices[lm.indices[0]] - a.vertices[top]) < 0.02


def test_swapped_hands_on_one_volume_fail_the_map_with_exit_code_3_and_no_map(boxes, tmp_path):
    """The target's hands labelled the wrong way round: the map mirrors the box across its sides,
    the embedding cannot tell, the verdict must."""
    root, a, b = boxes
    table = json.loads((root / "landmarks.json").read_text())
    hands = table["shapes"]["box_b"]["landmarks"]
    hands["right_hand"], hands["left_hand"] = hands["left_hand"], hands["right_hand"]
    (tmp_path / "swapped.json").write_text(json.dumps(table))
    result = match_volumes(root / "box_a.vtu", root / "box_b.vtu", tmp_path / "swapped.json", tmp_path / "out", overrides=TINY, render=False)
    assert not result.ok
    assert result.summary["flipped_share"] > 0.25 and "mislabelled" in result.reasons[0]
    assert not (tmp_path / "out" / "map.npz").exists() and not (tmp_path / "out" / "source_mapped.vtu").exists()
    assert "Verdict: FAILED" in (tmp_path / "out" / "report.md").read_text()
    # The command line says so and exits 3 (the flows are cached by now).
    cmd = [sys.executable, "-m", "fusereg.cli", "match-volumes", str(root / "box_a.vtu"), str(root / "box_b.vtu"), "--landmarks", str(tmp_path / "swapped.json"), "--out", str(tmp_path / "cli"), "--no-render"]
    cmd += ["--set", "train.steps=300", "--set", "train.batch_size=256", "--set", "train.lr=0.005", "--set", "train.pool_size=5000", "--set", "train.ema=0.99"]
    cmd += ["--set", "arch.width=32", "--set", "arch.depth=2", "--set", "arch.n_freqs=3", "--set", "arch.time_freqs=2"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert done.returncode == 3, done.stderr[-2000:]
    assert "FAILED" in done.stderr and "inside out" in done.stderr
    assert not (tmp_path / "cli" / "map.npz").exists()


def test_landmarks_of_a_surface_input_count_the_surfaces_own_vertices(boxes, tmp_path):
    """A volume filled from a surface has new vertices: a landmarks file written for the surface
    (its vertex indices) is carried onto the volume's boundary by position."""
    from fusereg.shapes import TriangleMesh
    from fusereg.volume.landmarks import read_boundary_landmarks

    _, a, _ = boxes
    boundary, ids = a.boundary_mesh()
    order = np.random.default_rng(0).permutation(len(boundary.vertices))  # the surface numbers its vertices its own way
    rank = np.argsort(order)
    surface = TriangleMesh(boundary.vertices[order], rank[boundary.faces], name="box_a")
    spots = _landmarks(a)["landmarks"]
    on_surface = {n: int(rank[np.searchsorted(ids, i)]) for n, i in spots.items()}
    (tmp_path / "surface_lm.json").write_text(json.dumps({"landmarks": on_surface}))
    lm = read_boundary_landmarks(tmp_path / "surface_lm.json", a, surface)
    assert dict(zip(lm.names, lm.indices.tolist())) == spots
    # Read as the volume's own indices, the same numbers would name other points (or none on the boundary).
    assert any(on_surface[n] != spots[n] for n in spots)


def test_a_bad_target_landmarks_file_is_named_and_nothing_is_left_behind(boxes, tmp_path, capsys):
    # The two files were merged into OUT/landmarks_both.json, which the error named and which stayed.
    from fusereg.cli import main

    root, a, b = boxes
    (tmp_path / "a_lm.json").write_text(json.dumps(_landmarks(a)))
    table = _landmarks(b)
    table["landmarks"]["head_top"] = int(np.setdiff1d(np.arange(len(b.vertices)), b.boundary_vertices)[0])
    (tmp_path / "b_lm.json").write_text(json.dumps(table))
    argv = ["match-volumes", str(root / "box_a.vtu"), str(root / "box_b.vtu"), "--landmarks", str(tmp_path / "a_lm.json"), "--target-landmarks", str(tmp_path / "b_lm.json")]
    assert main([*argv, "--out", str(tmp_path / "o"), "--no-render", "-q"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("fusereg: error: ") and err.count("\n") == 1
    assert f"{tmp_path / 'b_lm.json'}: landmark 'head_top' is point {table['landmarks']['head_top']}, which is not on the shape's boundary" in err
    assert "landmarks_both" not in err and not (tmp_path / "o" / "landmarks_both.json").exists()


def test_a_failed_rerun_into_the_same_folder_leaves_no_earlier_map(boxes, tmp_path, capsys):
    # The rerun wrote no map.npz (as a failed map must not), but the first run's stayed beside it.
    from fusereg.cli import main

    root, _, _ = boxes
    table = json.loads((root / "landmarks.json").read_text())
    hands = table["shapes"]["box_b"]["landmarks"]
    hands["right_hand"], hands["left_hand"] = hands["left_hand"], hands["right_hand"]
    (tmp_path / "swapped.json").write_text(json.dumps(table))
    sets = [a for k, v in {**{f"train.{k}": v for k, v in TINY[0]["train"].items()}, **{f"arch.{k}": v for k, v in TINY[0]["arch"].items()}}.items() for a in ("--set", f"{k}={v}")]
    argv = ["match-volumes", str(root / "box_a.vtu"), str(root / "box_b.vtu"), "--out", str(tmp_path / "o"), "--no-render", "-q", *sets]
    assert main([*argv, "--landmarks", str(root / "landmarks.json")]) == 0
    assert (tmp_path / "o" / "map.npz").is_file() and (tmp_path / "o" / "source_mapped.vtu").is_file()
    assert main([*argv, "--landmarks", str(tmp_path / "swapped.json")]) == 3
    assert not (tmp_path / "o" / "map.npz").exists() and not (tmp_path / "o" / "source_mapped.vtu").exists()
    assert json.loads((tmp_path / "o" / "summary.json").read_text())["status"] == "failed"
