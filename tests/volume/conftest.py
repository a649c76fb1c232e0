"""Tet meshes the volume tests build themselves: structured grids of cubes (each split into six
tets round its main diagonal, which meshes neighbouring cubes consistently), an L-shaped block cut
from such a grid, and a ball filled by fTetWild."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import trimesh

from fusereg.shapes import TriangleMesh
from fusereg.volume.tetmesh import TetMesh, signed_volumes

# The six tets of the cube [0, 1]^3 that share its diagonal (0, 0, 0) -> (1, 1, 1): one per order
# of stepping along the three axes.
_KUHN = [np.cumsum(np.vstack([np.zeros(3, int), np.eye(3, dtype=int)[list(p)]]), axis=0) for p in itertools.permutations(range(3))]


def grid_tetmesh(shape=(4, 4, 4), size=(1.0, 1.0, 1.0), keep=None, jitter=0.0, seed=0, name="grid") -> TetMesh:
    """Tets filling the box [0, size] cut into ``shape`` cells; ``keep(centres) -> bool`` picks
    cells; ``jitter`` moves interior vertices by up to that fraction of a cell, at random."""
    n = np.array(shape)
    h = np.array(size, dtype=float) / n
    cells = np.array(list(itertools.product(*(range(k) for k in shape))))
    if keep is not None:
        cells = cells[keep((cells + 0.5) * h)]
    index = lambda ijk: np.ravel_multi_index(ijk.T, n + 1)  # noqa: E731
    tets = np.concatenate([np.column_stack([index(cells + corner) for corner in kuhn]) for kuhn in _KUHN])
    grid = np.array(list(itertools.product(*(range(k + 1) for k in shape)))) * h
    used, tets = np.unique(tets, return_inverse=True)
    tets = tets.reshape(-1, 4)
    vertices = grid[used]
    if jitter:
        rng = np.random.default_rng(seed)
        interior = np.all((vertices > 1e-9) & (vertices < np.array(size) - 1e-9), axis=1)
        vertices[interior] += rng.uniform(-jitter, jitter, (interior.sum(), 3)) * h
    flip = signed_volumes(vertices, tets) < 0
    tets[flip] = tets[flip][:, [0, 1, 3, 2]]  # orient here so TetMesh has nothing to report
    return TetMesh(vertices, tets, name=name)


@pytest.fixture(scope="session")
def cube() -> TetMesh:
    """The unit cube in 4 x 4 x 4 cells (384 tets), interior vertices jittered by 20% of a cell."""
    return grid_tetmesh((4, 4, 4), jitter=0.2, name="cube")


@pytest.fixture(scope="session")
def ball():
    """The unit ball: a 642-vertex icosphere filled by fTetWild (about 1400 vertices, 6000 tets),
    with fTetWild's own tet quality (the solver's accuracy is measured on it, not the fill's)."""
    from fusereg.volume.tetrahedralize import TetrahedralizeConfig, tetrahedralize

    sphere = trimesh.creation.icosphere(subdivisions=3)
    return tetrahedralize(TriangleMesh(sphere.vertices, sphere.faces, name="ball"), TetrahedralizeConfig(edge_length_fac=0.05, stop_energy=10, num_opt_iter=80))


#: The L block: [0, 2] x [0, 2] x [0, 0.5] without the quarter [1, 2] x [1, 2]; its inner corner
#: edge is x = y = 1.
L_CELLS = 10  # cells per unit length


@pytest.fixture(scope="session")
def l_block() -> TetMesh:
    not_quarter = lambda c: ~((c[:, 0] > 1) & (c[:, 1] > 1))  # noqa: E731
    return grid_tetmesh((2 * L_CELLS, 2 * L_CELLS, L_CELLS // 2), size=(2.0, 2.0, 0.5), keep=not_quarter, name="l_block")


@pytest.fixture(scope="session")
def make_grid():
    """:func:`grid_tetmesh`, for tests that build grids of their own."""
    return grid_tetmesh
