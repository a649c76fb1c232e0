"""fusereg.embedding: the GFE, its normalizations and invariances, the orientation channel, specs."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fusereg.embedding import NORMALIZATIONS, EmbeddingSpec, GeodesicEmbedding, compute_gfe
from fusereg.errors import ConfigError, LandmarkError
from fusereg.geodesics import HeatGeodesicSolver
from fusereg.landmarks.format import HUMAN_LANDMARKS, Landmarks
from fusereg.shapes import TriangleMesh

PURE = EmbeddingSpec(orientation_weight=0.0)


@pytest.fixture(scope="module")
def ellipsoid_gfe(ellipsoid):
    mesh, lm = ellipsoid
    return compute_gfe(mesh, lm, EmbeddingSpec(orientation_weight=0.5))


def test_values_are_distances_over_the_scale(ellipsoid):
    mesh, lm = ellipsoid
    gfe = compute_gfe(mesh, lm, PURE)
    assert isinstance(gfe, GeodesicEmbedding) and gfe.spec == PURE
    assert gfe.values.shape == (len(mesh.vertices), 5) and gfe.values.dtype == np.float64
    raw = HeatGeodesicSolver(mesh).distances(lm.indices)
    np.testing.assert_allclose(gfe.values * gfe.scale, raw, rtol=1e-12)
    # column k vanishes at landmark k
    np.testing.assert_allclose(gfe.values[lm.indices, np.arange(5)], 0.0, atol=1e-6)


def test_landmarks_normalization_makes_the_mean_landmark_distance_one(ellipsoid):
    mesh, lm = ellipsoid
    gfe = compute_gfe(mesh, lm, PURE)
    sub = gfe.values[lm.indices]  # (L, L)
    iu = np.triu_indices(5, k=1)
    assert (0.5 * (sub + sub.T))[iu].mean() == pytest.approx(1.0, rel=1e-12)


def test_max_and_none_normalizations(ellipsoid):
    mesh, lm = ellipsoid
    raw = HeatGeodesicSolver(mesh).distances(lm.indices)
    gmax = compute_gfe(mesh, lm, EmbeddingSpec(normalization="max", orientation_weight=0.0))
    assert gmax.values.max() == pytest.approx(1.0) and gmax.scale == pytest.approx(raw.max())
    gnone = compute_gfe(mesh, lm, EmbeddingSpec(normalization="none", orientation_weight=0.0))
    assert gnone.scale == 1.0
    np.testing.assert_allclose(gnone.values, raw)
    assert set(NORMALIZATIONS) == {"landmarks", "max", "none"}


@pytest.mark.parametrize("normalization", ["landmarks", "max"])
def test_gfe_is_scale_invariant(ellipsoid, normalization):
    mesh, lm = ellipsoid
    spec = EmbeddingSpec(normalization=normalization, orientation_weight=0.3)
    a = compute_gfe(mesh, lm, spec)
    b = compute_gfe(TriangleMesh(mesh.vertices * 10.0, mesh.faces), lm, spec)
    np.testing.assert_allclose(b.values, a.values, atol=1e-6)
    assert b.scale == pytest.approx(10.0 * a.scale, rel=1e-9)


def test_raw_gfe_scales_with_the_shape(ellipsoid):
    mesh, lm = ellipsoid
    spec = EmbeddingSpec(normalization="none", orientation_weight=0.0)
    a = compute_gfe(mesh, lm, spec)
    b = compute_gfe(TriangleMesh(mesh.vertices * 10.0, mesh.faces), lm, spec)
    np.testing.assert_allclose(b.values, 10.0 * a.values, rtol=1e-6, atol=1e-6)


def test_gfe_is_invariant_to_rigid_motion(ellipsoid, ellipsoid_gfe):
    mesh, lm = ellipsoid
    rot = Rotation.from_rotvec([0.3, -1.1, 0.7]).as_matrix()
    moved = TriangleMesh(mesh.vertices @ rot.T + [3.0, -2.0, 5.0], mesh.faces)
    np.testing.assert_allclose(compute_gfe(moved, lm, ellipsoid_gfe.spec).values, ellipsoid_gfe.values, atol=1e-6)


def test_columns_follow_the_spec_order(ellipsoid):
    mesh, lm = ellipsoid
    shuffled = lm.reorder(list(reversed(lm.names)))
    np.testing.assert_allclose(compute_gfe(mesh, shuffled, PURE).values, compute_gfe(mesh, lm, PURE).values)


def test_a_shared_solver_gives_the_same_embedding(ellipsoid):
    mesh, lm = ellipsoid
    solver = HeatGeodesicSolver(mesh)
    np.testing.assert_array_equal(compute_gfe(mesh, lm, PURE, solver).values, compute_gfe(mesh, lm, PURE).values)


def test_gfe_at_surface_samples(ellipsoid, ellipsoid_gfe):
    mesh, _ = ellipsoid
    s = mesh.sample(100, np.random.default_rng(0))
    np.testing.assert_allclose(ellipsoid_gfe.at(s), s.interpolate(ellipsoid_gfe.values))
    assert ellipsoid_gfe.at(s).shape == (100, 6)


def test_missing_or_bad_landmarks(ellipsoid):
    mesh, lm = ellipsoid
    four = Landmarks(lm.names[:4], lm.indices[:4])
    with pytest.raises(LandmarkError, match="left_hand"):
        compute_gfe(mesh, four, PURE)
    far = Landmarks(lm.names, [0, 1, 2, 3, 10_000])
    with pytest.raises(LandmarkError, match="out of range"):
        compute_gfe(mesh, far, PURE)


def test_default_spec_works_for_any_landmark_names(ellipsoid):
    mesh, lm = ellipsoid
    gfe = compute_gfe(mesh, Landmarks(("a", "b", "c"), lm.indices[:3]))
    assert gfe.values.shape[0] == len(mesh.vertices)


def test_default_spec_takes_the_landmarks_names(ellipsoid):
    mesh, lm = ellipsoid
    gfe = compute_gfe(mesh, lm)
    assert gfe.spec.landmarks == HUMAN_LANDMARKS
    assert gfe.values.shape == (len(mesh.vertices), 6)


# --- orientation channel -----------------------------------------------------------------------


def test_orientation_channel_is_bounded_by_its_weight(ellipsoid_gfe):
    o = ellipsoid_gfe.values[:, -1]
    assert np.abs(o).max() <= 0.5 + 1e-9
    assert o.min() < -0.1 and o.max() > 0.1  # both sides present


@pytest.mark.parametrize("flip_faces", [False, True])
def test_orientation_channel_flips_on_the_mirror_image(ellipsoid, ellipsoid_gfe, flip_faces):
    # A reflection keeps every geodesic distance but turns u x (r - l) around, so with the same
    # landmark names the channel changes sign at every point, whichever way the faces wind.
    mesh, lm = ellipsoid
    faces = mesh.faces[:, ::-1] if flip_faces else mesh.faces
    mirrored = compute_gfe(TriangleMesh(mesh.vertices * [-1.0, 1.0, 1.0], faces), lm, ellipsoid_gfe.spec)
    np.testing.assert_allclose(mirrored.values[:, :5], ellipsoid_gfe.values[:, :5], atol=1e-9)
    np.testing.assert_allclose(mirrored.values[:, 5], -ellipsoid_gfe.values[:, 5], atol=1e-9)


def test_orientation_channel_is_positive_on_the_front_of_a_body(anny_body):
    from fusereg.geometry.differential import outward_normals

    mesh = anny_body.generate(phenotype={}, pose={}, name="neutral")
    gfe = compute_gfe(mesh, anny_body.landmarks(mesh), EmbeddingSpec(orientation_weight=1.0))
    o, n, v = gfe.values[:, -1], outward_normals(mesh), mesh.vertices
    height = (v[:, 2] - v[:, 2].min()) / np.ptp(v[:, 2])
    torso = (height > 0.5) & (height < 0.75) & (np.abs(v[:, 0]) < 0.15)
    front, back = torso & (n[:, 1] < -0.7), torso & (n[:, 1] > 0.7)  # Anny faces -y
    assert front.sum() > 100 and back.sum() > 100
    assert (o[front] > 0).mean() > 0.95 and o[front].mean() > 0.5
    assert (o[back] < 0).mean() > 0.95 and o[back].mean() < -0.5


def test_orientation_channel_tells_front_from_back(make_capsule, capsule_landmarks):
    # All five landmarks lie in the plane y = 0 of a capsule that is mirror-symmetric in y, so the
    # pure GFE cannot tell y > 0 from y < 0 and nearest neighbours land on either side; the
    # orientation channel separates the two.
    from fusereg.correspondence.maps import Embedded, match_knn

    a, b = make_capsule(0), make_capsule(1)
    off_plane = np.abs(a.vertices[:, 1]) > 0.15
    flipped = {}
    for w in (0.0, 0.2):
        spec = EmbeddingSpec(orientation_weight=w)
        ga, gb = compute_gfe(a, capsule_landmarks, spec), compute_gfe(b, capsule_landmarks, spec)
        idx = match_knn(Embedded(ga.values), Embedded(gb.values)).target_index
        flipped[w] = (np.sign(a.vertices[off_plane, 1]) != np.sign(b.vertices[idx[off_plane], 1])).mean()
    assert flipped[0.0] > 0.2 and flipped[0.2] < 0.05, flipped


# --- the spec ----------------------------------------------------------------------------------


def test_spec_dim():
    assert EmbeddingSpec().dim == 6
    assert PURE.dim == 5
    assert EmbeddingSpec(landmarks=("a", "b"), orientation_weight=0.0).dim == 2


@pytest.mark.parametrize(
    "kwargs, words",
    [
        ({"normalization": "diameter"}, ["normalization", "'diameter'", "landmarks", "max", "none"]),
        ({"landmarks": ("a",), "orientation_weight": 0.0}, ["at least 2 landmarks"]),
        ({"landmarks": (), "orientation_weight": 0.0, "normalization": "none"}, ["landmarks"]),
        ({"t_coef": 0.0}, ["t_coef", "0.0"]),
        ({"t_coef": -1.0}, ["t_coef"]),
        ({"orientation_weight": -0.1}, ["orientation_weight", "-0.1"]),
        ({"orientation_landmarks": ("head_top", "right_hand", "nose")}, ["orientation_landmarks", "nose"]),
        ({"orientation_landmarks": ("head_top", "right_hand")}, ["orientation_landmarks"]),
    ],
)
def test_spec_validation(kwargs, words):
    with pytest.raises(ConfigError) as exc:
        EmbeddingSpec(**kwargs)
    for w in words:
        assert w in str(exc.value)


def test_spec_allows_one_landmark_without_landmark_normalization():
    assert EmbeddingSpec(landmarks=("a",), normalization="max", orientation_weight=0.0).dim == 1
    # with the channel off, its landmarks need not exist
    EmbeddingSpec(landmarks=("a", "b"), orientation_weight=0.0)


def test_spec_dict_round_trip():
    abc = ("a", "b", "c")
    spec = EmbeddingSpec(landmarks=abc, normalization="max", t_coef=2.0, orientation_weight=0.1, orientation_landmarks=abc)
    assert EmbeddingSpec.from_dict(spec.to_dict()) == spec
    assert EmbeddingSpec.from_dict({}) == EmbeddingSpec()
    with pytest.raises(ConfigError, match="embedding.*'weight'"):
        EmbeddingSpec.from_dict({"weight": 1.0})
    with pytest.raises(ConfigError, match="embedding.landmarks"):
        EmbeddingSpec.from_dict({"landmarks": "head_top"})


def test_an_embedding_on_the_landmarks_a_scan_has():
    # A one-view scan's hidden hand: the GFE on the other four, its orientation from the feet.
    from fusereg.embedding import EmbeddingSpec, spec_for

    spec = EmbeddingSpec()
    assert spec_for(spec, spec.landmarks) is spec
    no_hand = spec_for(spec, ("head_top", "right_foot", "left_foot", "left_hand"))
    assert no_hand.landmarks == ("head_top", "right_foot", "left_foot", "left_hand")
    assert no_hand.orientation_landmarks == ("head_top", "right_foot", "left_foot") and no_hand.orientation_weight == spec.orientation_weight
    no_foot = spec_for(spec, ("head_top", "right_hand", "left_foot", "left_hand"))
    assert no_foot.orientation_landmarks == spec.orientation_landmarks
    assert spec_for(spec, ("head_top", "right_hand", "left_foot")).orientation_weight == 0.0
