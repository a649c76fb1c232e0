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
    # The map follows the box: far better than a map that ignores position (about 0.35 here).
    shuffled = np.random.default_rng(0).permutation(len(b.vertices))[: len(a.vertices)]
    chance = np.linalg.norm(b.vertices[shuffled] - a.vertices, axis=1).mean() / np.linalg.norm(SIZE)
    assert s["eucl"] < 0.3 * chance, (s["eucl"], chance)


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
        load_volume_landmarks(tmp_path / "lm.json", a)
    # A position inside snaps to the boundary instead.
    top = int(a.boundary_vertices[np.argmax(a.vertices[a.boundary_vertices, 2])])
    table["landmarks"]["head_top"] = (a.vertices[top] - [0, 0, 0.01]).tolist()  # 1 cm under the top face
    (tmp_path / "lm.json").write_text(json.dumps(table))
    lm = load_volume_landmarks(tmp_path / "lm.json", a)
    assert lm.indices[0] in set(a.boundary_vertices.tolist())
    assert np.linalg.norm(a.vertices[lm.indices[0]] - a.vertices[top]) < 0.02
