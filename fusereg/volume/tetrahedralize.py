"""Filling a closed triangle surface with tetrahedra: fTetWild through pytetwild.

fTetWild meshes the volume inside an envelope around the input surface (``epsilon``, relative to
the bounding-box diagonal), so its boundary lies near the input but its vertices are new ones.
It needs a surface that encloses a volume: open surfaces (hole rims) and non-manifold ones are
refused before it runs, since it would otherwise fill or drop them without a word.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
import tempfile
import time

import numpy as np

from fusereg.errors import ConfigError, ShapeError
from fusereg.shapes import TriangleMesh
from fusereg.volume.tetmesh import TetMesh

__all__ = ["TetrahedralizeConfig", "tetrahedralize", "check_closed"]

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class TetrahedralizeConfig:
    """How fTetWild fills a surface.

    Attributes:
        edge_length_fac: target tet edge length as a fraction of the bounding-box diagonal;
            smaller gives more tets. The default, 0.015 (3 cm on a 2 m body), gives a FAUST body
            about 5k vertices and 21k tets; 0.01 about 16k vertices and 76k tets, 0.02 about 2.7k
            (the surface's detail sets a floor). fTetWild's time grows faster than the count.
        epsilon: how far the tet boundary may stray from the input surface, as a fraction of
            the bounding-box diagonal; larger is faster (on that body, 3e-3 instead of fTetWild's
            1e-3 halves the time) and smoother, smaller follows the input more closely.
        num_threads: threads fTetWild uses (0: fusereg's thread count, :mod:`fusereg.threads`).
        stop_energy: fTetWild stops improving tets once their worst AMIPS energy is below this
            (fTetWild's own default is 10; 3 is a perfect tet). With ``num_opt_iter``, the speed
            knob. Measured on FAUST tr_reg_000, one thread: at edge_length_fac 0.015, 100 and 20
            rounds take 15.5 s against 33 s for fTetWild's 10 and 80 (4.9k vertices instead of
            5.8k), and the FUSE map tr_reg_000 -> tr_reg_003 through these volumes is as good
            (0.0254 of the body's extent, against 0.0255 through fTetWild's defaults at 0.01).
        num_opt_iter: most rounds of tet improvement (fTetWild's default 80).
    """

    edge_length_fac: float = 0.015
    epsilon: float = 3e-3
    num_threads: int = 0
    stop_energy: float = 100.0
    num_opt_iter: int = 20

    def __post_init__(self):
        if not 0 < self.edge_length_fac <= 1:
            raise ConfigError(f"edge_length_fac must lie in (0, 1], got {self.edge_length_fac}")
        if not 0 < self.epsilon < 1:
            raise ConfigError(f"epsilon must lie in (0, 1), got {self.epsilon}")
        if self.num_threads < 0:
            raise ConfigError(f"num_threads must be >= 0 (0: fusereg's thread count), got {self.num_threads}")
        if not self.stop_energy > 3:
            raise ConfigError(f"stop_energy must be > 3 (the energy of a perfect tet), got {self.stop_energy}")
        if self.num_opt_iter < 1:
            raise ConfigError(f"num_opt_iter must be >= 1, got {self.num_opt_iter}")


@contextlib.contextmanager
def _inside(folder: str):
    """Run the block with ``folder`` as the current directory (contextlib.chdir needs Python 3.11)."""
    here = os.getcwd()
    os.chdir(folder)
    try:
        yield
    finally:
        os.chdir(here)


def check_closed(mesh: TriangleMesh) -> None:
    """ShapeError unless ``mesh`` is a closed manifold surface: every edge in exactly two
    triangles and one fan of triangles round each vertex."""
    from fusereg.geometry.topology import edge_face_counts, nonmanifold_vertex_count

    _, counts = edge_face_counts(mesh.faces)
    open_edges, shared = int((counts == 1).sum()), int((counts > 2).sum())
    pinched = nonmanifold_vertex_count(mesh.faces)
    problems = []
    if open_edges:
        problems.append(f"not closed: {open_edges} open edge(s) (in only one triangle) rim its holes")
    if shared:
        problems.append(f"not manifold: {shared} edge(s) shared by more than two triangles")
    if pinched:
        problems.append(f"not manifold: {pinched} vertex(es) where surface sheets meet at a point")
    if problems:
        raise ShapeError(
            f"{mesh.name}: cannot fill with tetrahedra, the surface is {'; '.join(problems)}; "
            "close or repair it first (e.g. trimesh's fill_holes, or a watertight remesh)"
        )


def tetrahedralize(mesh: TriangleMesh, config: TetrahedralizeConfig = TetrahedralizeConfig()) -> TetMesh:
    """The solid bounded by the closed surface ``mesh`` as a :class:`TetMesh` (same units, new
    vertices; positively oriented tets)."""
    import pytetwild  # lazy: compiled extension

    from fusereg.threads import current as current_threads

    check_closed(mesh)
    start = time.perf_counter()
    # fTetWild writes a working file (__tracked_surface.stl) into the current folder: keep it
    # out of the user's.
    with tempfile.TemporaryDirectory(prefix="fusereg-tetwild-") as scratch, _inside(scratch):
        vertices, tets = pytetwild.tetrahedralize(
            mesh.vertices,
            mesh.faces.astype(np.int32),
            edge_length_fac=config.edge_length_fac,
            epsilon=config.epsilon,
            num_threads=config.num_threads or current_threads(),
            stop_energy=config.stop_energy,
            num_opt_iter=config.num_opt_iter,
            # fTetWild's own corner order is inverted (negative volumes) for VTK and for TetMesh.
            vtk_ordering=True,
            quiet=True,
        )
    if len(tets) == 0:
        raise ShapeError(f"{mesh.name}: fTetWild produced no tetrahedra (is the surface too thin for edge_length_fac={config.edge_length_fac}?)")
    out = TetMesh(np.asarray(vertices, dtype=np.float64), np.asarray(tets, dtype=np.int64), name=mesh.name)
    log.info("%s: %d tets over %d vertices in %.1f s", mesh.name, len(out.tets), len(out.vertices), time.perf_counter() - start)
    return out
