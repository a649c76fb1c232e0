"""fusereg.geometry.topology: connected pieces, the largest one, boundary, non-manifold edges and vertices."""

import numpy as np
import trimesh

from fusereg.geometry.topology import (
    boundary_vertices,
    components,
    edge_face_counts,
    largest_component,
    nonmanifold_share,
    nonmanifold_vertex_count,
)


def _sphere_faces() -> np.ndarray:
    return np.asarray(trimesh.creation.icosphere(subdivisions=1).faces)  # 42 vertices, 80 faces


def _two_pieces() -> tuple[np.ndarray, int]:
    """A sphere (42 vertices), a tetrahedron after it (4) and one isolated vertex: (faces, 47)."""
    tet = np.array([[0, 1, 2], [0, 3, 1], [0, 2, 3], [1, 3, 2]]) + 42
    return np.vstack([_sphere_faces(), tet]), 47


def test_components_label_each_piece_and_each_isolated_vertex():
    faces, n = _two_pieces()
    labels = components(faces, n)
    assert labels.shape == (n,)
    assert len(np.unique(labels[:42])) == 1 and len(np.unique(labels[42:46])) == 1
    assert len({labels[0], labels[42], labels[46]}) == 3


def test_largest_component_is_the_piece_with_most_vertices():
    faces, n = _two_pieces()
    main = largest_component(faces, n)
    assert main.dtype == bool and main.shape == (n,)
    np.testing.assert_array_equal(np.flatnonzero(main), np.arange(42))
    # Faces listed in another order (the tetrahedron first) find the same piece.
    np.testing.assert_array_equal(largest_component(faces[::-1], n), main)


def test_boundary_and_nonmanifold_edges():
    sphere = _sphere_faces()
    assert not boundary_vertices(sphere, 42).any() and nonmanifold_share(sphere) == 0.0
    open_sphere = sphere[1:]
    assert set(np.flatnonzero(boundary_vertices(open_sphere, 42))) == set(sphere[0])
    # A fin: a third triangle on one of the sphere's edges.
    a, b = sphere[0, 0], sphere[0, 1]
    fin = np.vstack([sphere, [[a, b, 42]]])
    edges, counts = edge_face_counts(fin)
    assert counts.max() == 3 and tuple(edges[counts == 3][0]) == tuple(sorted((a, b)))
    assert 0.0 < nonmanifold_share(fin) < 0.02


def test_nonmanifold_vertices_are_where_two_fans_meet():
    sphere = _sphere_faces()
    assert nonmanifold_vertex_count(sphere) == 0
    # A second sphere touching the first at vertex 0 only (a bowtie of two surfaces).
    other = sphere + 42
    other[other == 42] = 0
    assert nonmanifold_vertex_count(np.vstack([sphere, other])) == 1
    # Two separate pieces are not non-manifold.
    assert nonmanifold_vertex_count(np.vstack([sphere, sphere + 42])) == 0
