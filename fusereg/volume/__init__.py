"""Tetrahedral volumes: solid shapes as tetrahedra, so that geodesics and embeddings can run
through a body's interior. :mod:`~fusereg.volume.tetmesh` holds :class:`TetMesh` (validation,
orientation, boundary surface, volume-uniform sampling, point location) and its file input and
output through meshio; :mod:`~fusereg.volume.tetrahedralize` fills a closed triangle surface with
tetrahedra (fTetWild through pytetwild); :mod:`~fusereg.volume.geodesics` computes heat-method
distances inside a tet mesh, from points, from sets and from the boundary (depth).

Nothing is imported here, so ``import fusereg.volume`` stays cheap; import the modules.
"""
