"""fusereg.volume.transfer and fusereg.volume.truth: points and fields carried through a vertex
map, truth files in both forms, errors over interior and boundary vertices."""

import numpy as np
import pytest

from fusereg.errors import ShapeError
from fusereg.volume.transfer import map_points, pull_back, pull_back_fields
from fusereg.volume.truth import load_truth, volume_errors


def test_a_linear_field_crosses_the_identity_map_exactly(cube):
    identity = np.arange(len(cube.vertices))
    field = cube.vertices @ np.array([2.0, -1.0, 0.5]) + 3.0
    points = np.random.default_rng(0).uniform(0.05, 0.95, (200, 3))
    mapped = map_points(cube, cube, identity, points)
    np.testing.assert_allclose(mapped.positions, points, atol=1e-12)
    np.testing.assert_allclose(mapped.location.interpolate(field), points @ np.array([2.0, -1.0, 0.5]) + 3.0, atol=1e-10)
    np.testing.assert_array_equal(pull_back(cube, cube, identity, field), field)


def test_per_tet_fields_land_in_the_tet_holding_the_image(cube):
    identity = np.arange(len(cube.vertices))
    tet_field = np.arange(len(cube.tets), dtype=float)
    np.testing.assert_array_equal(pull_back(cube, cube, identity, tet_field, on="tets"), tet_field)


def test_fields_follow_a_shifted_map(make_grid):
    # B is A moved by one cell along x, meshed the same: A's vertex i maps to B's vertex i, so a
    # field of B pulled back reads B at the same index, vectors included.
    a = make_grid((3, 3, 3), name="a")
    b = make_grid((3, 3, 3), name="b")
    index = np.arange(len(a.vertices))
    points, cells = pull_back_fields(a, b, index, {"pos": b.vertices + [1.0, 0, 0]}, {"id": np.arange(len(b.tets))})
    np.testing.assert_allclose(points["pos"], a.vertices + [1.0, 0, 0])
    assert cells["id"].shape == (len(a.tets),)


def test_bad_maps_and_fields_are_refused(cube):
    with pytest.raises(ShapeError, match="entries"):
        pull_back(cube, cube, np.arange(3), cube.vertices)
    with pytest.raises(ShapeError, match="out of range"):
        pull_back(cube, cube, np.full(len(cube.vertices), len(cube.vertices)), cube.vertices)
    with pytest.raises(ShapeError, match="per-vertex field"):
        pull_back(cube, cube, np.arange(len(cube.vertices)), cube.vertices[:-1])


def test_truth_files_of_both_forms(cube, tmp_path):
    n = len(cube.vertices)
    np.save(tmp_path / "index.npy", np.arange(n)[::-1].copy())
    np.save(tmp_path / "positions.npy", cube.vertices + 0.01)
    np.testing.assert_array_equal(load_truth(tmp_path / "index.npy", cube, cube), cube.vertices[::-1])
    np.testing.assert_allclose(load_truth(tmp_path / "positions.npy", cube, cube), cube.vertices + 0.01)
    np.save(tmp_path / "short.npy", np.zeros((n - 1, 3)))
    with pytest.raises(ShapeError, match="short.npy"):
        load_truth(tmp_path / "short.npy", cube, cube)
    with pytest.raises(FileNotFoundError, match="missing.npy"):
        load_truth(tmp_path / "missing.npy", cube, cube)


def test_errors_split_interior_and_boundary(cube):
    identity = np.arange(len(cube.vertices))
    exact = volume_errors(cube, cube, identity, cube.vertices)
    assert exact["eucl"] == 0 and exact["interior_eucl"] == 0 and exact["boundary_eucl"] == 0
    # Move the truth of the interior vertices only: the error shows there and not on the boundary.
    truth = cube.vertices.copy()
    interior = np.setdiff1d(identity, cube.boundary_vertices)
    truth[interior] += [0.1, 0, 0]
    errs = volume_errors(cube, cube, identity, truth, extent=1.0)
    assert errs["boundary_eucl"] == 0
    assert errs["interior_eucl"] == pytest.approx(0.1)
    assert errs["eucl"] == pytest.approx(0.1 * len(interior) / len(identity))
