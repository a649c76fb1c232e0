"""TetMesh: validation and orientation, boundary surface, volume-uniform sampling, point location,
and meshio file input and output."""

from __future__ import annotations

import logging

import numpy as np
import pytest
import trimesh

from fusereg.errors import ShapeError
from fusereg.volume.tetmesh import TetMesh, load_tetmesh, read_tetmesh, save_tetmesh

CORNER_TET = (np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]]), np.array([[0, 1, 2, 3]]))


# --- validation and orientation ----------------------------------------------------------------


def test_a_tet_has_its_volume_and_four_outward_boundary_faces():
    mesh = TetMesh(*CORNER_TET)
    assert mesh.tet_volumes() == pytest.approx([1 / 6])
    faces = mesh.boundary_faces
    assert len(faces) == 4
    a, b, c = (mesh.vertices[faces[:, k]] for k in range(3))
    outward = np.einsum("ij,ij->i", np.cross(b - a, c - a), (a + b + c) / 3 - mesh.vertices.mean(axis=0))
    assert (outward > 0).all()


def test_inverted_tets_are_reoriented_and_logged(make_grid, caplog):
    grid = make_grid((2, 2, 2))
    tets = grid.tets.copy()
    tets[[1, 5, 7]] = tets[[1, 5, 7]][:, [1, 0, 2, 3]]
    with caplog.at_level(logging.WARNING, logger="fusereg.volume.tetmesh"):
        mesh = TetMesh(grid.vertices, tets)
    assert "re-oriented 3 of 48 inverted tets" in caplog.text
    assert (mesh.tet_volumes() > 0).all() and mesh.tet_volumes().sum() == pytest.approx(1.0)
    assert (np.sort(mesh.tets, axis=1) == np.sort(tets, axis=1)).all()  # same corners, same order of tets


def test_flat_tets_are_refused_with_their_count_and_indices():
    v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0]])
    with pytest.raises(ShapeError, match=r"2 of 3 tets have zero volume \(first: \[1, 2\]\)"):
        TetMesh(v, [[0, 1, 2, 3], [0, 1, 2, 4], [0, 0, 2, 3]])


@pytest.mark.parametrize(
    "tets, message",
    [([[0, 1, 2, 4]], "out of range"), ([[0, 1, 2]], r"shape \(T, 4\)"), (np.zeros((0, 4)), r"shape \(T, 4\)")],
)
def test_bad_tet_arrays_are_refused(tets, message):
    with pytest.raises(ShapeError, match=message):
        TetMesh(CORNER_TET[0], tets)


def test_the_boundary_mesh_is_the_closed_outward_surface(cube):
    surface, ids = cube.boundary_mesh()
    assert (surface.vertices == cube.vertices[ids]).all() and (np.diff(ids) > 0).all()
    closed = trimesh.Trimesh(surface.vertices, surface.faces, process=False)
    assert closed.is_watertight
    assert closed.volume == pytest.approx(1.0)  # positive: normals point out
    on_box = np.any((cube.vertices < 1e-9) | (cube.vertices > 1 - 1e-9), axis=1)
    assert set(ids) == set(np.flatnonzero(on_box))


# --- volume-uniform samples --------------------------------------------------------------------


def test_samples_of_a_cube_are_uniform_and_blend_like_surface_samples(cube):
    s = cube.sample(40_000, np.random.default_rng(0))
    assert s.vertex_ids.shape == s.weights.shape == (40_000, 4)
    assert (s.vertex_ids == cube.tets[s.face_ids]).all()
    assert np.allclose(s.weights.sum(axis=1), 1) and (s.weights >= 0).all()
    assert np.allclose(s.interpolate(cube.vertices), s.points)
    # The cube's tets differ in volume (jittered vertices): picking tets evenly would move this.
    assert np.allclose(s.points.mean(axis=0), 0.5, atol=0.005)  # std of the mean: 0.0014
    assert np.allclose(s.points.var(axis=0), 1 / 12, rtol=0.02)


def test_tets_are_drawn_in_proportion_to_their_volume():
    v = np.vstack([CORNER_TET[0], CORNER_TET[0] * [3, 1, 1] + 5])
    mesh = TetMesh(v, [[0, 1, 2, 3], [4, 5, 6, 7]])  # volumes 1/6 and 1/2
    s = mesh.sample(40_000, np.random.default_rng(1))
    assert np.mean(s.face_ids == 0) == pytest.approx(0.25, abs=0.01)  # std 0.002


def test_samples_are_uniform_inside_a_tet():
    s = TetMesh(*CORNER_TET).sample(40_000, np.random.default_rng(2))
    # The corner tet scaled by 1/2 towards a corner holds 1/8 of the volume.
    assert np.mean(s.weights > 0.5, axis=0) == pytest.approx([1 / 8] * 4, abs=0.006)
    assert s.weights.mean(axis=0) == pytest.approx([0.25] * 4, abs=0.005)


# --- point location ----------------------------------------------------------------------------


def test_located_interior_points_are_reproduced_by_their_weights(cube):
    points = np.random.default_rng(3).uniform(0.001, 0.999, (2000, 3))
    loc = cube.locate(points)
    assert loc.inside.all()
    assert (loc.weights >= 0).all() and np.allclose(loc.weights.sum(axis=1), 1)
    assert (loc.vertex_ids == cube.tets[loc.tet_ids]).all()
    assert np.allclose(loc.interpolate(cube.vertices), points, atol=1e-12)


def test_a_linear_field_interpolates_exactly_at_located_points(cube):
    points = np.random.default_rng(4).uniform(0, 1, (20_000, 3))  # more than one chunk of locate
    field = lambda x: x @ [2.0, -1.0, 0.5] + 3.0  # noqa: E731
    assert np.allclose(cube.locate(points).interpolate(field(cube.vertices)), field(points), atol=1e-12)


def test_points_outside_are_snapped_to_a_nearby_tet_and_flagged(cube):
    points = np.array([[1.3, 0.5, 0.5], [0.5, -0.2, 0.5], [0.5, 0.5, 0.5]])
    loc = cube.locate(points)
    assert loc.inside.tolist() == [False, False, True]
    assert (loc.weights >= 0).all() and np.allclose(loc.weights.sum(axis=1), 1)
    snapped = loc.interpolate(cube.vertices)
    assert np.linalg.norm(snapped[:2] - [[1, 0.5, 0.5], [0.5, 0, 0.5]], axis=1).max() < 0.25  # a cell


# --- files -------------------------------------------------------------------------------------


@pytest.mark.parametrize("suffix", [".vtu", ".msh"])
def test_files_round_trip_vertices_tets_and_named_arrays(cube, tmp_path, suffix):
    depth = np.linalg.norm(cube.vertices - 0.5, axis=1)
    label = np.arange(len(cube.tets)) % 7
    flow = np.random.default_rng(5).normal(size=(len(cube.vertices), 3))
    path = save_tetmesh(cube, tmp_path / f"cube{suffix}", point_data={"depth": depth, "flow": flow}, cell_data={"label": label})
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]  # no temporary file left
    back = read_tetmesh(path)
    assert np.array_equal(back.mesh.vertices, cube.vertices) and np.array_equal(back.mesh.tets, cube.tets)
    assert np.array_equal(back.point_data["depth"], depth) and np.array_equal(back.point_data["flow"], flow)
    assert np.array_equal(back.cell_data["label"], label)
    assert back.mesh.name == "cube"


def test_saving_refuses_arrays_of_the_wrong_length_or_width(cube, tmp_path):
    with pytest.raises(ShapeError, match=r"point_data\['depth'\].*one per vertex"):
        save_tetmesh(cube, tmp_path / "c.vtu", point_data={"depth": np.zeros(3)})
    with pytest.raises(ShapeError, match=r"cell_data\['uv'\] has 2 components.*gmsh stores 1, 3 or 9"):
        save_tetmesh(cube, tmp_path / "c.msh", cell_data={"uv": np.zeros((len(cube.tets), 2))})
    with pytest.raises(ShapeError, match="saved as .vtu or .msh"):
        save_tetmesh(cube, tmp_path / "c.ply")
    assert not list(tmp_path.iterdir())


def _write_tetgen(folder, vertices, tets, stem="solid"):
    """A TetGen pair as TetGen writes it (1-based, with comments)."""
    node = [f"{len(vertices)} 3 0 0"] + [f"{i + 1} {x:.17g} {y:.17g} {z:.17g}" for i, (x, y, z) in enumerate(vertices)]
    ele = [f"{len(tets)} 4 0"] + [f"{i + 1} " + " ".join(str(j + 1) for j in t) for i, t in enumerate(tets)]
    (folder / f"{stem}.node").write_text("# nodes\n" + "\n".join(node) + "\n")
    (folder / f"{stem}.ele").write_text("# tets\n" + "\n".join(ele) + "\n")
    return folder / f"{stem}.ele"


def test_a_tetgen_pair_with_an_inverted_tet_loads_reoriented(tmp_path, caplog):
    v, t = CORNER_TET[0], [[0, 2, 1, 3]]
    with caplog.at_level(logging.WARNING, logger="fusereg.volume.tetmesh"):
        mesh = load_tetmesh(_write_tetgen(tmp_path, v, t))
    assert "re-oriented 1 of 1" in caplog.text
    assert mesh.tet_volumes() == pytest.approx([1 / 6]) and np.allclose(mesh.vertices, v)
    assert np.array_equal(load_tetmesh(tmp_path / "solid.node").tets, mesh.tets)  # either name of the pair


def test_a_file_with_a_flat_tet_is_refused_naming_the_file_and_count(tmp_path):
    v = np.vstack([CORNER_TET[0], [[1.0, 1, 0]]])
    path = _write_tetgen(tmp_path, v, [[0, 1, 2, 3], [0, 1, 2, 4]])
    with pytest.raises(ShapeError, match=r"solid\.ele: .*1 of 2 tets have zero volume \(first: \[1\]\)"):
        load_tetmesh(path)


def test_a_file_with_nan_coordinates_is_refused(tmp_path):
    v = CORNER_TET[0].copy()
    v[2, 1] = np.nan
    with pytest.raises(ShapeError, match=r"solid\.ele: .*1 point\(s\) have NaN"):
        load_tetmesh(_write_tetgen(tmp_path, v, CORNER_TET[1]))


def test_missing_empty_and_tet_free_files_are_refused(tmp_path):
    with pytest.raises(FileNotFoundError, match="nowhere.vtu: no such file"):
        load_tetmesh(tmp_path / "nowhere.vtu")
    (tmp_path / "empty.msh").write_bytes(b"")
    with pytest.raises(ShapeError, match="empty.msh: file is empty"):
        load_tetmesh(tmp_path / "empty.msh")
    (tmp_path / "half.node").write_text("4 3 0 0\n1 0 0 0\n2 1 0 0\n3 0 1 0\n4 0 0 1\n")
    with pytest.raises(FileNotFoundError, match=r"half\.ele: no such file \(TetGen's"):
        load_tetmesh(tmp_path / "half.node")
    (tmp_path / "junk.vtk").write_text("not a mesh\n")
    with pytest.raises(ShapeError, match="junk.vtk: cannot read"):
        load_tetmesh(tmp_path / "junk.vtk")
    import meshio

    meshio.write(tmp_path / "skin.vtu", meshio.Mesh(CORNER_TET[0], [("triangle", np.array([[0, 1, 2]]))]))
    with pytest.raises(ShapeError, match=r"skin.vtu: no tetrahedra in the file \(cell types: triangle\)"):
        load_tetmesh(tmp_path / "skin.vtu")
    with pytest.raises(ShapeError, match="unsupported tet-mesh format '.ply'"):
        load_tetmesh(tmp_path / "x.ply")


@pytest.mark.parametrize("fmt, suffix", [("vtk", ".vtk"), ("medit", ".mesh"), ("gmsh22", ".msh")])
def test_other_formats_meshio_writes_load_too(cube, tmp_path, fmt, suffix):
    import meshio

    path = tmp_path / f"cube{suffix}"
    meshio.write(path, meshio.Mesh(cube.vertices, [("triangle", cube.boundary_faces), ("tetra", cube.tets)]), file_format=fmt)
    back = load_tetmesh(path)  # the boundary triangles are skipped
    assert np.allclose(back.vertices, cube.vertices) and np.array_equal(back.tets, cube.tets)


def test_tetgen_pairs_numbered_from_zero_with_attributes_load(tmp_path):
    (tmp_path / "z.node").write_text("4 3 1 1  # points, dim, attributes, marker\n0 0 0 0 5.5 1\n1 1 0 0 6.5 1\n2 0 1 0 7.5 0\n3 0 0 1 8.5 1\n")
    (tmp_path / "z.ele").write_text("1 4 1\n0 0 1 2 3 42\n")
    back = read_tetmesh(tmp_path / "z.ele")
    assert np.array_equal(back.mesh.tets, [[0, 1, 2, 3]])
    assert back.point_data["attr1"].tolist() == [5.5, 6.5, 7.5, 8.5] and back.point_data["marker"].tolist() == [1, 1, 0, 1]
    assert back.cell_data["attr1"].tolist() == [42]
    (tmp_path / "z.ele").write_text("2 4 0\n0 0 1 2 3\n")
    with pytest.raises(ShapeError, match=r"z\.ele: truncated: the header promises 2 rows of 5 numbers, the file holds 1"):
        load_tetmesh(tmp_path / "z.node")
