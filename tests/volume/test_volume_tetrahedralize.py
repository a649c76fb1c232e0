"""Filling closed surfaces with tets (fTetWild): orientation, fidelity, and refused surfaces."""

from __future__ import annotations

import logging

import numpy as np
import pytest
import trimesh

from fusereg.errors import ConfigError, ShapeError
from fusereg.shapes import TriangleMesh
from fusereg.volume.tetmesh import signed_volumes
from fusereg.volume.tetrahedralize import TetrahedralizeConfig, tetrahedralize


def _sphere(subdivisions=2) -> TriangleMesh:
    s = trimesh.creation.icosphere(subdivisions=subdivisions)
    return TriangleMesh(s.vertices, s.faces, name="sphere")


def test_fTetWild_tets_come_out_positively_oriented(caplog):
    with caplog.at_level(logging.WARNING, logger="fusereg.volume.tetmesh"):
        mesh = tetrahedralize(_sphere(), TetrahedralizeConfig(edge_length_fac=0.1))
    # Positive as fTetWild returned them (vtk_ordering): TetMesh had nothing to flip.
    assert "re-oriented" not in caplog.text
    assert (signed_volumes(mesh.vertices, mesh.tets) > 0).all()


def test_the_filled_ball_keeps_the_volume_and_surface_of_the_sphere(ball):
    sphere = trimesh.creation.icosphere(subdivisions=3)
    assert ball.tet_volumes().sum() == pytest.approx(sphere.volume, rel=0.005)
    assert len(np.unique(ball.tets)) == len(ball.vertices)  # no loose vertices
    surface, ids = ball.boundary_mesh()
    closed = trimesh.Trimesh(surface.vertices, surface.faces, process=False)
    assert closed.is_watertight and closed.volume == pytest.approx(ball.tet_volumes().sum())
    # The boundary stays inside fTetWild's envelope (epsilon of the bounding-box diagonal, 2 sqrt 3).
    gap = np.abs(np.linalg.norm(surface.vertices, axis=1) - 1)
    assert gap.max() < 2 * TetrahedralizeConfig().epsilon * 2 * np.sqrt(3)
    assert np.linalg.norm(ball.vertices, axis=1).max() < 1.01


def test_an_open_surface_is_refused_naming_its_open_edges():
    s = _sphere()
    far_apart = [0, len(s.faces) // 2]  # two triangles that share no edge: 6 open edges
    holed = TriangleMesh(s.vertices, np.delete(s.faces, far_apart, axis=0), name="holed")
    with pytest.raises(ShapeError, match=r"holed: cannot fill with tetrahedra, the surface is not closed: 6 open edge"):
        tetrahedralize(holed)


def test_non_manifold_surfaces_are_refused():
    s = _sphere(1)
    # A second sphere touching the first at one vertex: closed, but pinched there.
    top = int(np.argmax(s.vertices[:, 2]))
    bottom = int(np.argmin(s.vertices[:, 2]))
    other = s.vertices + (s.vertices[top] - s.vertices[bottom])
    index = np.arange(len(s.vertices)) + len(s.vertices)
    index[bottom] = top
    pinched = TriangleMesh(np.vstack([s.vertices, other]), np.vstack([s.faces, index[s.faces]]), name="pinched")
    with pytest.raises(ShapeError, match=r"not manifold: 1 vertex\(es\) where surface sheets meet"):
        tetrahedralize(pinched)
    # Two tets' surfaces sharing an edge: four triangles on it.
    v = np.array([[0.0, 0, 0], [0, 0, 1], [1, 0, 0.5], [0, 1, 0.5], [-1, 0, 0.5], [0, -1, 0.5]])
    tet_faces = lambda a, b, c, d: [[a, c, b], [a, b, d], [a, d, c], [b, c, d]]  # noqa: E731
    finned = TriangleMesh(v, tet_faces(0, 1, 2, 3) + tet_faces(0, 1, 4, 5), name="finned")
    with pytest.raises(ShapeError, match=r"not manifold: 1 edge\(s\) shared by more than two triangles"):
        tetrahedralize(finned)


@pytest.mark.parametrize("field, value", [("edge_length_fac", 0.0), ("edge_length_fac", 2.0), ("epsilon", 0.0), ("num_threads", -1), ("stop_energy", 3.0), ("num_opt_iter", 0)])
def test_bad_settings_are_refused_naming_the_field(field, value):
    with pytest.raises(ConfigError, match=field):
        TetrahedralizeConfig(**{field: value})
