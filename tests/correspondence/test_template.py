"""fusereg.correspondence.template: landing embedding points on the template surface, and scan -> template maps.

Most tests use the ellipsoid's own vertex coordinates as its "embedding" (D = 3): smooth and
injective, and its flat triangles in embedding space are the mesh's triangles, so every answer
is known exactly.
"""

import numpy as np
import pytest

from fusereg.correspondence.maps import EmbeddingIndex
from fusereg.correspondence.template import METHODS, TemplateCorrespondence, land_on_surface, match_to_template
from fusereg.embedding import compute_gfe
from fusereg.errors import ConfigError


@pytest.fixture(scope="module")
def mesh(ellipsoid):
    return ellipsoid[0]


@pytest.fixture(scope="module")
def coords(mesh) -> np.ndarray:
    """(V, 3) the identity embedding."""
    return mesh.vertices.copy()


@pytest.fixture(scope="module")
def gfe(ellipsoid) -> np.ndarray:
    """(V, 6) the ellipsoid's GFE with the orientation channel."""
    mesh, landmarks = ellipsoid
    return compute_gfe(mesh, landmarks).values


def _blend(rng, mesh, emb, faces, concentration=4.0):
    """Barycentric weights (n, 3) and the embedding points they give inside ``faces``."""
    w = rng.dirichlet([concentration] * 3, len(faces))
    return w, np.einsum("nk,nkd->nd", w, emb[mesh.faces[faces]])


def _check_landing(mesh, triangle, bary, distance, n):
    assert triangle.shape == (n,) and bary.shape == (n, 3) and distance.shape == (n,)
    assert triangle.min() >= 0 and triangle.max() < len(mesh.faces)
    assert (bary >= -1e-12).all()
    np.testing.assert_allclose(bary.sum(axis=1), 1.0, atol=1e-12)
    assert (distance >= 0).all()


# --- land_on_surface ---------------------------------------------------------------------------


@pytest.mark.parametrize("embedding", ["coords", "gfe"])
def test_vertex_embeddings_land_on_their_vertices(request, mesh, embedding):
    emb = request.getfixturevalue(embedding)
    triangle, bary, distance = land_on_surface(emb, mesh, emb)
    _check_landing(mesh, triangle, bary, distance, len(emb))
    corner = np.argmax(bary, axis=1)
    np.testing.assert_array_equal(mesh.faces[triangle, corner], np.arange(len(emb)))
    np.testing.assert_allclose(bary.max(axis=1), 1.0, atol=1e-12)  # one-hot
    np.testing.assert_allclose(distance, 0.0, atol=1e-12)


def test_points_inside_triangles_land_there_with_their_weights(mesh, coords):
    rng = np.random.default_rng(0)
    faces = np.arange(len(mesh.faces))
    w, q = _blend(rng, mesh, coords, faces)
    triangle, bary, distance = land_on_surface(q, mesh, coords)
    _check_landing(mesh, triangle, bary, distance, len(q))
    np.testing.assert_array_equal(triangle, faces)
    np.testing.assert_allclose(bary, w, atol=1e-9)
    np.testing.assert_allclose(distance, 0.0, atol=1e-12)


def test_gfe_blends_land_on_their_triangles(mesh, gfe):
    # In GFE space the flat triangles around a vertex are no longer the mesh's own, and the
    # candidates are only those around the nearest vertex, so a rare blend lands next door;
    # it still lands close by.
    rng = np.random.default_rng(1)
    faces = np.arange(len(mesh.faces))
    w, q = _blend(rng, mesh, gfe, faces)
    triangle, bary, distance = land_on_surface(q, mesh, gfe)
    _check_landing(mesh, triangle, bary, distance, len(q))
    hit = triangle == faces
    assert hit.mean() > 0.99
    np.testing.assert_allclose(bary[hit], w[hit], atol=1e-9)
    np.testing.assert_allclose(distance[hit], 0.0, atol=1e-12)
    landed = np.einsum("nk,nkd->nd", bary, mesh.vertices[mesh.faces[triangle]])
    true = np.einsum("nk,nkd->nd", w, mesh.vertices[mesh.faces[faces]])
    assert np.linalg.norm(landed - true, axis=1).max() < 0.1  # mean edge is about 0.15


def test_points_off_the_surface_land_on_the_closest_point(mesh, coords):
    # Out along the normal of a triangle's centre: the projection is that centre.
    f = 100
    corners = coords[mesh.faces[f]]
    centre = corners.mean(axis=0)
    normal = np.cross(corners[1] - corners[0], corners[2] - corners[0])
    normal /= np.linalg.norm(normal)
    triangle, bary, distance = land_on_surface((centre + 0.01 * normal)[None], mesh, coords)
    assert triangle[0] == f
    np.testing.assert_allclose(bary[0], 1 / 3, atol=1e-9)
    assert distance[0] == pytest.approx(0.01, rel=1e-9)


def test_a_prebuilt_index_gives_the_same_landing(mesh, coords):
    _, q = _blend(np.random.default_rng(2), mesh, coords, np.arange(50))
    a = land_on_surface(q, mesh, coords)
    b = land_on_surface(q, mesh, coords, index=EmbeddingIndex(coords))
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)


# --- match_to_template -------------------------------------------------------------------------


def test_knn_self_match_recovers_every_vertex(mesh, coords):
    result = match_to_template(coords, coords, mesh, method="knn")
    assert isinstance(result, TemplateCorrespondence)
    n = len(coords)
    assert result.points.shape == (n, 3) and result.vertex.shape == result.confidence.shape == (n,)
    np.testing.assert_array_equal(result.vertex, np.arange(n))
    np.testing.assert_allclose(result.points, mesh.vertices, atol=1e-12)
    np.testing.assert_allclose(result.distance, 0.0, atol=1e-12)
    assert result.method == "knn" and result.seconds >= 0
    assert ((result.confidence > 0) & (result.confidence <= 1)).all()


def test_knn_self_match_on_the_gfe_recovers_every_vertex(mesh, gfe):
    result = match_to_template(gfe, gfe, mesh, method="knn")
    np.testing.assert_array_equal(result.vertex, np.arange(len(gfe)))


def test_match_fields_are_consistent(mesh, coords):
    rng = np.random.default_rng(3)
    faces = rng.integers(0, len(mesh.faces), 400)
    _, q = _blend(rng, mesh, coords, faces)
    q += rng.normal(scale=0.005, size=q.shape)
    result = match_to_template(q, coords, mesh, method="knn")
    corners = mesh.faces[result.triangle]
    np.testing.assert_allclose(result.points, np.einsum("nk,nkd->nd", result.barycentric, mesh.vertices[corners]), atol=1e-12)
    # vertex: the corner of the landing triangle nearest the landing point.
    gaps = np.linalg.norm(mesh.vertices[corners] - result.points[:, None], axis=2)
    np.testing.assert_array_equal(result.vertex, corners[np.arange(len(q)), np.argmin(gaps, axis=1)])


def test_points_far_from_the_template_get_low_confidence(mesh, coords):
    rng = np.random.default_rng(4)
    faces = rng.integers(0, len(mesh.faces), 500)
    _, q = _blend(rng, mesh, coords, faces)
    near = q + rng.normal(scale=0.005, size=q.shape)  # about as far off as a noisy map lands
    far = 2.5 * q[:20]  # well outside the ellipsoid
    result = match_to_template(np.vstack([near, far]), coords, mesh, method="knn")
    conf = result.confidence
    assert ((conf >= 0) & (conf <= 1)).all()  # far points may underflow to 0
    assert (conf[:500] > 0).all() and np.median(conf[:500]) > 0.8
    assert conf[500:].max() < 0.01
    assert result.distance[500:].min() > 10 * np.median(result.distance[:500])


class _Identity:
    """A stand-in flow of ``dim`` dimensions that maps every point to itself."""

    def __init__(self, dim: int):
        self.dim = dim
        self.calls = []

    def forward(self, x, ode=None):
        self.calls.append(("forward", x.shape))
        return np.asarray(x, dtype=np.float64)

    def inverse(self, x, ode=None):
        self.calls.append(("inverse", x.shape))
        return np.asarray(x, dtype=np.float64)


def test_fuse_transports_the_flow_dimensions_and_keeps_the_rest(mesh, gfe):
    # Identity flows make FUSE the KNN map; the flows see only their dims (the GFE without
    # the orientation channel, which is carried over as it is).
    scan_flow, template_flow = _Identity(5), _Identity(5)
    fuse = match_to_template(gfe, gfe, mesh, scan_flow, template_flow, method="fuse")
    knn = match_to_template(gfe, gfe, mesh, method="knn")
    assert fuse.method == "fuse"
    np.testing.assert_array_equal(fuse.vertex, knn.vertex)
    np.testing.assert_allclose(fuse.barycentric, knn.barycentric, atol=1e-12)
    assert scan_flow.calls == [("inverse", (len(gfe), 5))]
    assert template_flow.calls == [("forward", (len(gfe), 5))]


def test_fuse_needs_both_flows(mesh, coords):
    with pytest.raises(ConfigError, match="needs the scan's and the template's flows"):
        match_to_template(coords, coords, mesh, method="fuse")
    with pytest.raises(ConfigError, match="flows"):
        match_to_template(coords, coords, mesh, scan_flow=_Identity(3), method="fuse")
    with pytest.raises(ConfigError, match="flows"):
        match_to_template(coords, coords, mesh, template_flow=_Identity(3))  # fuse is the default


def test_unknown_method(mesh, coords):
    assert METHODS == ("fuse", "knn")
    with pytest.raises(ConfigError, match="'nearest'.*fuse, knn"):
        match_to_template(coords, coords, mesh, method="nearest")


def test_dimension_mismatch(mesh, coords, gfe):
    with pytest.raises(ConfigError, match=r"differ in dimension \(3 vs 6\)"):
        match_to_template(coords, gfe, mesh, method="knn")


def test_template_embedding_must_cover_the_template(mesh, coords):
    with pytest.raises(ConfigError, match=f"{len(coords) - 1} rows.*{len(coords)} vertices"):
        match_to_template(coords, coords[:-1], mesh, method="knn")


def test_a_refined_template_map_lands_on_vertices_and_beats_the_unrefined_one(make_capsule, capsule_landmarks):
    """One capsule (a mesh scan) onto another (vertex i <-> vertex i): refined on their
    eigenfunctions, each point lands on a template vertex, closer to the truth."""
    from fusereg.correspondence.refine import RefineSpec
    from fusereg.correspondence.template import refine_template_map

    scan, template = make_capsule(0), make_capsule(1)
    scan_gfe, tpl_gfe = compute_gfe(scan, capsule_landmarks).values, compute_gfe(template, capsule_landmarks).values
    start = match_to_template(scan_gfe, tpl_gfe, template, method="knn")
    refined = refine_template_map(start, scan, template, scan_gfe, tpl_gfe, RefineSpec(method="zoomout_gfe"))
    assert refined.method == "knn_zoomout_gfe" and refined.seconds >= start.seconds
    np.testing.assert_array_equal(template.faces[refined.triangle, np.argmax(refined.barycentric, axis=1)], refined.vertex)
    assert np.all(refined.barycentric.max(axis=1) == 1.0)
    np.testing.assert_array_equal(refined.points, template.vertices[refined.vertex])
    assert np.all((refined.confidence > 0) & (refined.confidence <= 1))

    def error(corr):
        return np.linalg.norm(corr.points - template.vertices, axis=1).mean()

    assert error(refined) < error(start)
    assert refine_template_map(start, scan, template, scan_gfe, tpl_gfe, RefineSpec(method="none")) is start
