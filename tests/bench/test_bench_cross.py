"""fusereg.bench.cross: every shape as mesh, cloud and SDF, all nine pairings scored on the mesh vertices."""

import dataclasses
import json

import numpy as np
import pytest

from fusereg.bench.cross import DEFAULT_REPRESENTATIONS, REPRESENTATIONS, CrossOptions, format_cross_table, remesh, represent, run_cross_benchmark
from fusereg.dataset import load_dataset
from fusereg.errors import ConfigError
from fusereg.flow.cache import FlowCache

#: The capsules are 2.8 units tall: a 6 cm grid gives a few thousand level-set samples in a second.
OPTS = CrossOptions(max_shapes=2, cloud_points=1500, sdf_spacing=0.06)


@pytest.fixture(scope="module")
def result(capsule_dataset, tiny_fuse_config, tmp_path_factory):
    config = dataclasses.replace(tiny_fuse_config, train=dataclasses.replace(tiny_fuse_config.train, steps=150))
    return run_cross_benchmark(load_dataset(capsule_dataset), config, OPTS, FlowCache(tmp_path_factory.mktemp("cross_flows")), show_progress=False)


def test_every_cell_and_method_is_scored(result):
    s = result["summary"]
    cells = [f"{a}->{b}" for a in DEFAULT_REPRESENTATIONS for b in DEFAULT_REPRESENTATIONS]
    assert [r["cell"] for r in result["rows"]] == cells  # one pair, nine cells
    for cell in cells:
        for m in OPTS.methods:
            # Gently deformed capsules sharing their vertex order: every map is near the truth.
            assert 0 <= s[cell][m] < 0.12, (cell, m)
        assert s[cell]["best_fuse"] == min(s[cell]["fuse"], s[cell]["fuse_shells"])
        assert s[cell]["fuse_over_knn"] == pytest.approx(s[cell]["best_fuse"] / s[cell]["knn"])
        assert ("over_mesh" in s[cell]) == ("sdf" in cell) and "over_remesh" not in s[cell]
    assert s["pairs"] == 1 and s["maps"] == 9
    assert s["sdf_build_s"] > 0 and s["sdf_embed_s"] >= s["sdf_build_s"]
    assert set(s["pair_s"]) == set(OPTS.methods)
    # Every map carries its truth-free verdict; each cell and the whole the share that passed.
    assert all(r[f"{m}_verdict"]["status"] in ("ok", "failed") for r in result["rows"] for m in OPTS.methods)
    assert set(s["pass_share"]) == set(OPTS.methods) and all(0 <= s[c][f"{m}_pass_share"] <= 1 for c in cells for m in OPTS.methods)
    assert {k.split(":")[1] for k in result["shapes"]} == set(DEFAULT_REPRESENTATIONS)
    json.dumps(result)  # plain data throughout
    table = format_cross_table(result)
    assert "-> sdf" in table and "fuse_shells" in table


def test_the_mesh_cell_scores_the_vertices_themselves(result, capsule_dataset):
    # On mesh -> mesh nothing is carried: the error is the map's own on the dataset's vertices,
    # and a wrong carry on the other cells would show as errors far above it.
    s = result["summary"]
    assert s["mesh->mesh"]["fuse"] < 0.08
    assert max(s[c]["fuse"] for c in s if "->" in c) < 3 * s["mesh->mesh"]["fuse"] + 0.03


def test_vertices_and_landmarks_are_carried_onto_each_representation(capsule_dataset):
    mesh, lm = load_dataset(capsule_dataset).load("capsule_0")
    for kind in REPRESENTATIONS:
        rep = represent(mesh, lm, kind, OPTS)
        gap = np.linalg.norm(rep.shape.points[rep.carry] - mesh.vertices, axis=1)
        # Each vertex lands on a nearby point: itself, the cloud's nearest sample (1500 over
        # 8.6 square units: ~8 cm apart), the SDF's nearest level-set sample (~a spacing apart).
        assert gap.max() < {"mesh": 1e-12, "remesh": 0.1, "pcd": 0.15, "sdf": 0.1}[kind], kind
        assert list(rep.landmarks.names) == list(lm.names)
        assert np.array_equal(rep.landmarks.indices, rep.carry[lm.indices])
    cloud = represent(mesh, lm, "pcd", OPTS).shape
    assert len(cloud.points) == 1500 and cloud.normals is not None
    assert not np.allclose(cloud.points[:10], represent(mesh, lm, "pcd", dataclasses.replace(OPTS, seed=1)).shape.points[:10])


def test_a_remesh_is_the_same_surface_with_other_triangles(capsule_dataset):
    import trimesh

    mesh, _ = load_dataset(capsule_dataset).load("capsule_0")
    other = remesh(mesh)
    assert len(other.faces) == len(mesh.faces) and not np.array_equal(other.faces, mesh.faces)
    assert trimesh.Trimesh(other.vertices, other.faces, process=False).is_watertight
    # On the surface: every new vertex within a small fraction of an edge of the old surface.
    _, d, _ = trimesh.proximity.closest_point(trimesh.Trimesh(mesh.vertices, mesh.faces, process=False), other.vertices)
    edge = np.linalg.norm(mesh.vertices[mesh.faces[:, 0]] - mesh.vertices[mesh.faces[:, 1]], axis=1).mean()
    assert d.max() < 0.2 * edge
    assert np.array_equal(remesh(mesh).faces, other.faces)  # deterministic


def test_with_remesh_the_sdf_cells_are_also_compared_with_remesh_to_remesh(capsule_dataset, tiny_fuse_config, tmp_path):
    config = dataclasses.replace(tiny_fuse_config, train=dataclasses.replace(tiny_fuse_config.train, steps=150))
    opts = dataclasses.replace(OPTS, representations=("remesh", "sdf"), methods=("fuse", "knn"))
    s = run_cross_benchmark(load_dataset(capsule_dataset), config, opts, FlowCache(tmp_path), show_progress=False)["summary"]
    assert s["sdf->sdf"]["over_remesh"] == pytest.approx(s["sdf->sdf"]["best_fuse"] / s["remesh->remesh"]["best_fuse"])
    assert "over_mesh" not in s["sdf->sdf"] and s["remesh->remesh"]["fuse"] < 0.12


@pytest.mark.parametrize(
    "change, message",
    [({"representations": ("mesh", "voxels")}, "representations"), ({"methods": ("fuse", "magic")}, "unknown methods"), ({"cloud_points": 10}, "cloud_points")],
)
def test_bad_options_are_refused(change, message):
    with pytest.raises(ConfigError, match=message):
        CrossOptions(**change)


def test_a_dataset_of_clouds_is_refused(tmp_path, capsule_dataset):
    import shutil

    import trimesh

    shutil.copy(capsule_dataset / "landmarks.json", tmp_path / "landmarks.json")
    for name in ("capsule_0", "capsule_1"):
        mesh, _ = load_dataset(capsule_dataset).load(name)
        trimesh.PointCloud(mesh.vertices).export(tmp_path / f"{name}.ply")  # the vertices, no faces
    with pytest.raises(ConfigError, match="not a mesh"):
        run_cross_benchmark(load_dataset(tmp_path), opts=OPTS, show_progress=False)
