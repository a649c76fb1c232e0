"""fusereg.correspondence.maps: FUSE maps and the KNN / OT baselines."""

import numpy as np
import pytest
from scipy.spatial.distance import cdist

from fusereg.correspondence.maps import (
    FLOW_MATCHERS,
    MATCHERS,
    TRANSPORTS,
    Correspondence,
    Embedded,
    EmbeddingIndex,
    fuse_transport,
    match,
    match_anchor,
    match_knn,
    match_ot,
    matcher,
    needs_flows,
)
from fusereg.correspondence.metrics import euclidean_errors
from fusereg.errors import ConfigError
from fusereg.flow import ODEConfig, ShapeFlow, TrainConfig
from fusereg.fuse import embed_shape


@pytest.fixture(scope="module")
def random_gfe():
    return np.random.default_rng(0).uniform(size=(300, 5))


@pytest.fixture(scope="module")
def prepared_ellipsoid(ellipsoid, tiny_fuse_config):
    mesh, lm = ellipsoid
    return embed_shape(mesh, lm, tiny_fuse_config, show_progress=False)


@pytest.fixture(scope="module")
def prepared_capsules(make_capsule, capsule_landmarks, tiny_fuse_config):
    return [embed_shape(make_capsule(s), capsule_landmarks, tiny_fuse_config, show_progress=False) for s in (0, 1)]


def test_registry():
    assert MATCHERS == {"fuse": match, "fuse_anchor": match_anchor, "knn": match_knn, "ot": match_ot}
    assert FLOW_MATCHERS <= set(MATCHERS) and set(TRANSPORTS) <= set(MATCHERS)
    assert needs_flows(["knn", "fuse_anchor"]) and not needs_flows(["knn", "ot"])


def test_every_matcher_takes_one_signature(random_gfe):
    # (source, target, ode, index), positionally, whatever the matcher uses of them
    e = Embedded(random_gfe)
    for name in ("knn", "ot"):
        corr = MATCHERS[name](e, e, ODEConfig(), EmbeddingIndex(random_gfe))
        assert corr.method == name and corr.target_index.shape == (300,)


def test_matcher_by_name():
    assert matcher("knn") is match_knn
    with pytest.raises(ConfigError) as exc:
        matcher("nearest", "map.method")
    assert str(exc.value) == "map.method = 'nearest'; allowed: fuse, fuse_anchor, knn, ot"


# --- KNN ---------------------------------------------------------------------------------------


def test_knn_on_identical_embeddings_is_the_identity(random_gfe):
    e = Embedded(random_gfe, name="a")
    corr = match_knn(e, Embedded(random_gfe.copy(), name="b"))
    assert isinstance(corr, Correspondence) and corr.method == "knn"
    np.testing.assert_array_equal(corr.target_index, np.arange(300))
    np.testing.assert_allclose(corr.distance, 0.0)
    assert corr.target_index.dtype == np.int64 and corr.seconds >= 0


def test_knn_finds_the_nearest_target_point(random_gfe):
    rng = np.random.default_rng(1)
    src = rng.uniform(size=(200, 5))
    corr = match_knn(Embedded(src), Embedded(random_gfe))
    d = cdist(src, random_gfe)
    np.testing.assert_array_equal(corr.target_index, d.argmin(axis=1))
    np.testing.assert_allclose(corr.distance, d.min(axis=1))


def test_knn_with_a_prebuilt_index(random_gfe):
    src = Embedded(np.random.default_rng(2).uniform(size=(50, 5)))
    tgt = Embedded(random_gfe)
    a, b = match_knn(src, tgt), match_knn(src, tgt, index=EmbeddingIndex(random_gfe))
    np.testing.assert_array_equal(a.target_index, b.target_index)


def test_dimension_mismatch_names_both_shapes(random_gfe):
    with pytest.raises(ConfigError, match="'left' has 5, 'right' has 4"):
        match_knn(Embedded(random_gfe, name="left"), Embedded(random_gfe[:, :4], name="right"))
    with pytest.raises(ConfigError, match="differ in dimension"):
        match_ot(Embedded(random_gfe), Embedded(random_gfe[:, :4]))


# --- OT ----------------------------------------------------------------------------------------


def test_ot_on_identical_embeddings_is_nearly_the_identity(random_gfe):
    corr = match_ot(Embedded(random_gfe), Embedded(random_gfe), reg=0.01)
    assert corr.method == "ot" and corr.target_index.shape == (300,)
    assert (corr.target_index == np.arange(300)).mean() > 0.9
    np.testing.assert_allclose(corr.distance, np.linalg.norm(random_gfe - random_gfe[corr.target_index], axis=1))


def test_ot_recovers_a_permutation(random_gfe):
    perm = np.random.default_rng(3).permutation(300)
    corr = match_ot(Embedded(random_gfe), Embedded(random_gfe[perm]), reg=0.01)
    # target point j is source point perm[j], so source i should go to argsort(perm)[i]
    assert (corr.target_index == np.argsort(perm)).mean() > 0.9


def test_ot_spreads_mass_where_knn_collapses():
    # Every source point lies left of all targets, so KNN sends them all to target 0; uniform
    # marginals make OT use every target, in order (1-D optimal transport is monotone).
    src = np.column_stack([np.linspace(-0.6, -0.1, 50), np.zeros(50)])
    tgt = np.column_stack([np.linspace(0.0, 1.0, 50), np.zeros(50)])
    assert set(match_knn(Embedded(src), Embedded(tgt)).target_index) == {0}
    ot_index = match_ot(Embedded(src), Embedded(tgt), reg=0.01).target_index
    assert len(np.unique(ot_index)) > 40 and (np.diff(ot_index) >= 0).all()


def test_ot_refuses_large_inputs(random_gfe):
    with pytest.raises(ConfigError, match="max_points=100"):
        match_ot(Embedded(random_gfe), Embedded(random_gfe), max_points=100)


# --- FUSE --------------------------------------------------------------------------------------


@pytest.mark.parametrize("matcher", [match, match_anchor])
def test_fuse_on_a_shape_and_itself_is_mostly_the_identity(prepared_ellipsoid, matcher):
    e = prepared_ellipsoid.embedded
    assert e.gfe.shape[1] == 6 and e.flow.dim == 5  # the orientation channel rides along
    corr = matcher(e, e)
    assert corr.method == matcher.__name__.replace("match_", "fuse_").replace("match", "fuse")
    n = len(e.gfe)
    assert (corr.target_index == np.arange(n)).mean() > 0.95
    assert corr.distance.shape == (n,) and (corr.distance >= 0).all()


def test_fuse_is_its_transport_then_the_nearest_target_point(prepared_capsules):
    a, b = (p.embedded for p in prepared_capsules)
    y = fuse_transport(a, b)
    assert y.shape == a.gfe.shape
    np.testing.assert_array_equal(y[:, 5:], a.gfe[:, 5:])  # the orientation channel rides along
    d = cdist(y, b.gfe)
    corr = match(a, b)
    np.testing.assert_array_equal(corr.target_index, d.argmin(axis=1))
    np.testing.assert_allclose(corr.distance, d.min(axis=1))
    assert TRANSPORTS["knn"](a, b, ODEConfig()) is a.gfe


def test_fuse_with_a_prebuilt_index(prepared_capsules):
    a, b = (p.embedded for p in prepared_capsules)
    np.testing.assert_array_equal(match(a, b).target_index, match(a, b, index=EmbeddingIndex(b.gfe)).target_index)


@pytest.mark.parametrize("method", sorted(MATCHERS))
def test_every_method_maps_two_deformed_capsules_well(prepared_capsules, method):
    src, tgt = prepared_capsules
    corr = MATCHERS[method](src.embedded, tgt.embedded)
    err = euclidean_errors(corr.target_index, np.arange(len(src.shape.points)), tgt.shape.points)
    # The same vertex is the right answer; a random map scores about 0.35 on these shapes.
    assert err.mean() < 0.08, (method, err.mean())


def test_fuse_needs_flows(prepared_ellipsoid):
    e = prepared_ellipsoid.embedded
    bare = Embedded(e.gfe, None, name="bare")
    for name in FLOW_MATCHERS:
        with pytest.raises(ConfigError, match=f"{name}: shape 'bare' has no trained flow"):
            MATCHERS[name](bare, e)
        with pytest.raises(ConfigError, match="'bare' has no trained flow"):
            MATCHERS[name](e, bare)


def test_fuse_flow_wider_than_the_embedding(prepared_ellipsoid):
    e = prepared_ellipsoid.embedded
    narrow = Embedded(e.gfe[:, :4], e.flow, name="narrow")
    with pytest.raises(ConfigError, match="'narrow' has dimension 5, embedding only 4"):
        match(narrow, Embedded(e.gfe[:, :4], e.flow))


def test_fuse_flows_of_different_dimension(prepared_ellipsoid):
    e = prepared_ellipsoid.embedded
    # same embedding width (6), but this flow covers all 6 dimensions and the source's only 5
    cfg = TrainConfig(steps=2, batch_size=16, device="cpu")
    wide_flow = ShapeFlow.train(e.gfe, prepared_ellipsoid.flow.model.arch, cfg, show_progress=False)
    with pytest.raises(ConfigError, match="flows of 'ellipsoid' and 'wide' differ in dimension"):
        match(e, Embedded(e.gfe, wide_flow, name="wide"))


@pytest.mark.slow
def test_fuse_beats_knn_on_a_faust_pair(faust_dir):
    """The paper's claim on real data: with the pure GFE, FUSE's composed map is more accurate
    than nearest neighbours in the embedding (tr_reg_000 -> tr_reg_047, default training)."""
    from fusereg.embedding import EmbeddingSpec
    from fusereg.fuse import FuseConfig
    from fusereg.landmarks.format import load_landmarks
    from fusereg.shapes import load_shape

    config = FuseConfig(embedding=EmbeddingSpec(orientation_weight=0.0))
    prepared = []
    for name in ("tr_reg_000", "tr_reg_047"):
        shape = load_shape(faust_dir / f"{name}.off")
        lm = load_landmarks(faust_dir / "landmarks.json", shape.points)
        prepared.append(embed_shape(shape, lm, config, show_progress=False))
    src, tgt = prepared
    assert src.embedded.gfe.shape == (6890, 5)
    gt = np.arange(6890)  # one connectivity: vertex i <-> vertex i
    fuse = euclidean_errors(match(src.embedded, tgt.embedded, config.ode).target_index, gt, tgt.shape.points).mean()
    knn = euclidean_errors(match_knn(src.embedded, tgt.embedded).target_index, gt, tgt.shape.points).mean()
    assert fuse < 0.9 * knn, (fuse, knn)
    assert fuse < 0.05
