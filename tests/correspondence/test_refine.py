"""Spectral refinement: fixed points, improvement on real pairs, the mirror map, the registry."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from fusereg.correspondence.maps import Correspondence, EmbeddingIndex
from fusereg.correspondence.metrics import coverage, dirichlet_energy, euclidean_errors
from fusereg.correspondence.refine import (
    DEFAULT_SCHEDULE,
    REFINERS,
    GFEZoomOutConfig,
    ZoomOutConfig,
    functional_map,
    nearest_rows,
    pointwise_map,
    refine_correspondence,
    refiner,
    zoomout,
    zoomout_gfe,
)
from fusereg.correspondence.spectral import SpectralBasis, spectral_basis
from fusereg.embedding import compute_gfe
from fusereg.errors import ConfigError
from fusereg.landmarks.format import load_landmarks
from fusereg.shapes import load_shape

SMALL = ZoomOutConfig.linear(6, 40, 2)  # for the shapes of a few hundred points made here


@pytest.fixture(scope="module")
def capsules(make_capsule, capsule_landmarks):
    """Two deformed capsules (vertex i <-> vertex i), their bases and GFEs, and the left/right
    mirror map of the capsule topology."""
    src, tgt = make_capsule(0), make_capsule(1)
    base = np.array(trimesh.creation.capsule(height=2.0, radius=0.4, count=[24, 24]).vertices)
    mirror = cKDTree(base).query(base * [-1.0, 1.0, 1.0])[1]
    return {
        "source": src,
        "target": tgt,
        "source_basis": spectral_basis(src, 61),
        "target_basis": spectral_basis(tgt, 61),
        "source_gfe": compute_gfe(src, capsule_landmarks).values,
        "target_gfe": compute_gfe(tgt, capsule_landmarks).values,
        "mirror": mirror,
        "z": base[:, 2],
    }


def _mean_distance(shape, a, b) -> float:
    return float(np.linalg.norm(shape.points[a] - shape.points[b], axis=1).mean())


# --- fixed points and improvement ---------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(REFINERS))
def test_refining_a_shape_to_itself_keeps_the_identity(capsules, name):
    basis, gfe = capsules["source_basis"], capsules["source_gfe"]
    identity = np.arange(basis.n)
    for config in (SMALL, dataclasses.replace(SMALL, neighbors=0), dataclasses.replace(SMALL, global_until=0)):
        cfg = refiner(name).config_type(ks=config.ks, global_until=config.global_until, neighbors=config.neighbors)
        points = capsules["source"].points  # used by the refiners that need them (shells)
        out = refiner(name)(basis, basis, identity, source_gfe=gfe, target_gfe=gfe, source_points=points, target_points=points, config=cfg)
        assert out.dtype == np.int64 and np.array_equal(out, identity)


def test_a_noisy_map_gets_better(capsules):
    src, tgt = capsules["source"], capsules["target"]
    n = len(src.points)
    truth = np.arange(n)
    rng = np.random.default_rng(0)
    noisy = truth.copy()
    hit = rng.random(n) < 0.4  # 40% of the points sent to a random point nearby
    near = capsules["target_basis"].neighbors[:, :30]
    noisy[hit] = near[truth[hit], rng.integers(0, 30, hit.sum())]
    before = _mean_distance(tgt, noisy, truth)
    configs = {"zoomout": SMALL, "zoomout_gfe": GFEZoomOutConfig(ks=SMALL.ks)}
    for name, config in configs.items():
        out = REFINERS[name](
            capsules["source_basis"], capsules["target_basis"], noisy, source_gfe=capsules["source_gfe"], target_gfe=capsules["target_gfe"], config=config
        )
        after = _mean_distance(tgt, out, truth)
        assert after < 0.5 * before, (name, before, after)
        assert dirichlet_energy(out, src, tgt.points) < dirichlet_energy(noisy, src, tgt.points)


def test_the_embedding_keeps_a_good_map_off_the_mirror(capsules):
    """A near-symmetric pair, started from a good map with a third of it mirrored: the embedding
    refiner ends at the true map, far from the mirror map."""
    tgt, mirror, z = capsules["target"], capsules["mirror"], capsules["z"]
    truth = np.arange(len(tgt.points))
    start = truth.copy()
    top = z > np.quantile(z, 0.7)
    start[top] = mirror[top]
    out = zoomout_gfe(
        capsules["source_basis"],
        capsules["target_basis"],
        start,
        source_gfe=capsules["source_gfe"],
        target_gfe=capsules["target_gfe"],
        config=GFEZoomOutConfig(ks=SMALL.ks),
    )
    to_truth, to_mirror = _mean_distance(tgt, out, truth), _mean_distance(tgt, out, mirror)
    assert to_truth < 0.03 and to_mirror > 10 * to_truth


def test_a_strong_embedding_pulls_even_the_mirror_map_back(capsules):
    """Spectral coordinates cannot tell left from right: from the mirror map plain ZoomOut stays
    mirrored; the embedding (left and right hands are different landmarks) brings it back."""
    tgt, mirror = capsules["target"], capsules["mirror"]
    truth = np.arange(len(tgt.points))
    args = (capsules["source_basis"], capsules["target_basis"], mirror)
    plain = zoomout(*args, config=ZoomOutConfig.linear(4, 60, 2))
    held = zoomout_gfe(
        *args, source_gfe=capsules["source_gfe"], target_gfe=capsules["target_gfe"], config=GFEZoomOutConfig(ks=ZoomOutConfig.linear(4, 60, 2).ks, weight=2.0)
    )
    assert _mean_distance(tgt, plain, mirror) < _mean_distance(tgt, plain, truth)
    assert _mean_distance(tgt, held, truth) < 0.03


# --- FAUST --------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def faust_pairs(faust_dir):
    """Three FAUST registrations (vertex i <-> vertex i): shapes, GFEs, 121-function bases."""
    out = {}
    for name in ("tr_reg_000", "tr_reg_003", "tr_reg_011"):
        mesh = load_shape(faust_dir / f"{name}.off", kind="mesh")
        lm = load_landmarks(faust_dir / "landmarks.json", mesh.points)
        out[name] = (mesh, compute_gfe(mesh, lm).values, spectral_basis(mesh, 121))
    return out


def _knn_start(faust_pairs, a, b) -> Correspondence:
    (_, gs, _), (_, gt, _) = faust_pairs[a], faust_pairs[b]
    d, i = EmbeddingIndex(gt).query(gs)
    return Correspondence(i, d, "knn", 0.0)


def test_refinement_beats_the_unrefined_faust_map(faust_pairs):
    a, b = "tr_reg_000", "tr_reg_003"
    (src, gs, bs), (tgt, gt, bt) = faust_pairs[a], faust_pairs[b]
    truth = np.arange(len(src.points))
    start = _knn_start(faust_pairs, a, b)
    e0 = euclidean_errors(start.target_index, truth, tgt.points).mean()
    for name, config in (("zoomout", ZoomOutConfig.linear(20, 120, 5)), ("zoomout_gfe", GFEZoomOutConfig(ks=ZoomOutConfig.linear(20, 120, 5).ks))):
        corr = refine_correspondence(start, bs, bt, name, source_gfe=gs, target_gfe=gt, config=config)
        pred = corr.target_index
        e1 = euclidean_errors(pred, truth, tgt.points).mean()
        assert e1 < 0.4 * e0, (name, e0, e1)  # measured: 0.0325 -> 0.0064
        assert dirichlet_energy(pred, src, tgt.points) < dirichlet_energy(start.target_index, src, tgt.points)
        assert coverage(pred, len(tgt.points)) > coverage(start.target_index, len(tgt.points))
        assert corr.method == f"knn_{name}" and corr.seconds > 0


def test_the_embedding_saves_a_faust_map_from_a_too_coarse_start(faust_pairs):
    """Starting at k = 6, plain ZoomOut slides part of the body to its mirror image; with the
    embedding it does not (measured: 0.0231 against 0.0096)."""
    a, b = "tr_reg_000", "tr_reg_011"
    (src, gs, bs), (tgt, gt, bt) = faust_pairs[a], faust_pairs[b]
    truth = np.arange(len(src.points))
    start = _knn_start(faust_pairs, a, b).target_index
    coarse = (6, 8, 10, 12, 14, 16, 18, *range(20, 121, 5))
    plain = euclidean_errors(zoomout(bs, bt, start, config=ZoomOutConfig(ks=coarse)), truth, tgt.points).mean()
    held = euclidean_errors(zoomout_gfe(bs, bt, start, source_gfe=gs, target_gfe=gt, config=GFEZoomOutConfig(ks=coarse)), truth, tgt.points).mean()
    assert held < 0.6 * plain and held < 0.012, (plain, held)


# --- the steps ----------------------------------------------------------------------------------


def test_nearest_rows_is_exact_globally_and_among_candidates():
    rng = np.random.default_rng(1)
    points, queries = rng.standard_normal((700, 12)), rng.standard_normal((300, 12))
    _, truth = cKDTree(points).query(queries)
    assert np.array_equal(nearest_rows(points, queries), truth)
    candidates = rng.integers(0, 700, (300, 20))
    candidates[:, 7] = truth
    assert np.array_equal(nearest_rows(points, queries, candidates), truth)


def test_nearest_rows_separates_nearly_equal_rows():
    """Rows 1e-5 apart on top of a large common offset: float32 alone cannot tell them apart."""
    rng = np.random.default_rng(2)
    offset = 10.0 * rng.standard_normal(40)
    points = offset + 1e-5 * rng.standard_normal((500, 40))
    assert np.array_equal(nearest_rows(points, points), np.arange(500))


def test_the_functional_map_of_the_identity_is_the_identity(capsules):
    basis = capsules["source_basis"]
    identity = np.arange(basis.n)
    np.testing.assert_allclose(functional_map(basis, basis, identity, 30), np.eye(30), atol=1e-10)
    assert np.array_equal(pointwise_map(basis, basis, np.eye(30)), identity)


def test_refine_correspondence_names_the_method_and_adds_the_time(capsules):
    n = capsules["source_basis"].n
    corr = Correspondence(np.arange(n), np.zeros(n), "fuse", 1.5)
    out = refine_correspondence(corr, capsules["source_basis"], capsules["target_basis"], "zoomout", config=SMALL)
    assert out.method == "fuse_zoomout" and out.seconds > 1.5
    assert out.target_index.shape == (n,) and out.distance.shape == (n,) and np.all(out.distance >= 0)


# --- the registry and the configs ---------------------------------------------------------------


def test_unknown_refiners_are_refused_with_the_allowed_names():
    with pytest.raises(ConfigError) as exc:
        refiner("nam")
    assert str(exc.value) == "refine = 'nam'; allowed: zoomout, zoomout_gfe, shells"
    with pytest.raises(ConfigError, match="allowed: zoomout, zoomout_gfe, shells"):
        refine_correspondence(Correspondence(np.zeros(3, dtype=np.int64), np.zeros(3), "knn", 0.0), None, None, "icp")


def test_the_registry_knows_each_refiner_and_its_config():
    from fusereg.correspondence.refine import ShellsConfig

    assert set(REFINERS) == {"zoomout", "zoomout_gfe", "shells"}
    assert REFINERS["zoomout"].config_type is ZoomOutConfig and not REFINERS["zoomout"].uses_gfe
    assert REFINERS["zoomout_gfe"].config_type is GFEZoomOutConfig and REFINERS["zoomout_gfe"].uses_gfe
    assert REFINERS["shells"].config_type is ShellsConfig and REFINERS["shells"].uses_points
    assert not REFINERS["zoomout_gfe"].uses_points
    assert ZoomOutConfig().ks == DEFAULT_SCHEDULE and ZoomOutConfig().k_final == 200


def test_a_config_of_the_wrong_kind_is_refused(capsules):
    b = capsules["source_basis"]
    with pytest.raises(ConfigError, match="must be a GFEZoomOutConfig"):
        REFINERS["zoomout_gfe"](b, b, np.arange(b.n), source_gfe=capsules["source_gfe"], target_gfe=capsules["source_gfe"], config=SMALL)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"ks": ()}, "non-empty"),
        ({"ks": (20, 20)}, "strictly increasing"),
        ({"ks": (0, 10)}, ">= 1"),
        ({"ks": (10, 20.5)}, "integers"),
        ({"ks": "20,40"}, "list of spectral sizes"),
        ({"global_until": -1}, "global_until"),
        ({"neighbors": -2}, "neighbors"),
        ({"neighbors": True}, "neighbors"),
    ],
)
def test_bad_zoomout_settings_are_refused(kwargs, message):
    with pytest.raises(ConfigError, match=message):
        ZoomOutConfig(**kwargs)


@pytest.mark.parametrize(
    "kwargs, message", [({"weight": 0}, "weight"), ({"weight": float("nan")}, "weight"), ({"final_weight": -1.0}, "final_weight"), ({"weight": "1"}, "weight")]
)
def test_bad_embedding_weights_are_refused(kwargs, message):
    with pytest.raises(ConfigError, match=message):
        GFEZoomOutConfig(**kwargs)


def test_linear_schedules_and_weights():
    assert ZoomOutConfig.linear(20, 40, 7).ks == (20, 27, 34, 40)
    with pytest.raises(ConfigError, match="linear schedule"):
        ZoomOutConfig.linear(30, 20, 5)
    cfg = GFEZoomOutConfig(ks=(10, 20, 30), weight=2.0, final_weight=0.0)
    assert cfg.weights() == [2.0, 1.0, 0.0]
    assert GFEZoomOutConfig(ks=(10, 20)).weights() == [1.0, 1.0]


def test_bad_inputs_are_refused(capsules):
    b = capsules["source_basis"]
    n = b.n
    with pytest.raises(ConfigError, match="eigenfunctions needed"):
        zoomout(b, b, np.arange(n), config=ZoomOutConfig(ks=(10, 80)))
    with pytest.raises(ConfigError, match="one per source point"):
        zoomout(b, b, np.arange(n - 1), config=SMALL)
    with pytest.raises(ConfigError, match="must lie in"):
        zoomout(b, b, np.full(n, n), config=SMALL)
    with pytest.raises(ConfigError, match="needs the source's and the target's embeddings"):
        zoomout_gfe(b, b, np.arange(n), config=GFEZoomOutConfig(ks=SMALL.ks))
    with pytest.raises(ConfigError, match="embeddings: expected"):
        zoomout_gfe(b, b, np.arange(n), source_gfe=np.zeros((n, 3)), target_gfe=np.zeros((n, 4)), config=GFEZoomOutConfig(ks=SMALL.ks))


def test_a_basis_without_neighbors_searches_every_point(capsules):
    b = capsules["target_basis"]
    bare = SpectralBasis(b.evals, b.evecs, b.mass)
    start = np.arange(b.n)
    src = capsules["source_basis"]
    assert np.array_equal(zoomout(src, bare, start, config=SMALL), zoomout(src, b, start, config=dataclasses.replace(SMALL, neighbors=0)))


# --- refinement between shapes, by spec ----------------------------------------------------------


def test_refine_spec_is_validated_and_names_its_refiner_settings():
    from fusereg.correspondence.refine import REFINE_CHOICES, RefineSpec

    assert RefineSpec().method == "shells" and RefineSpec().enabled
    assert not RefineSpec(method="none").enabled and RefineSpec(method="none").refiner_config() is None
    from fusereg.correspondence.refine import ShellsConfig

    assert RefineSpec(weight=2.0).refiner_config() == ShellsConfig(weight=2.0)
    assert RefineSpec(weight=2.0).refiner_config("zoomout_gfe") == GFEZoomOutConfig(weight=2.0)
    assert RefineSpec(weight=2.0).refiner_config("zoomout") == ZoomOutConfig()
    assert REFINE_CHOICES == ("none", *REFINERS)
    for kw, words in (({"method": "nam"}, "allowed: none, zoomout, zoomout_gfe, shells"), ({"laplacian": "fem"}, "allowed: auto"), ({"weight": 0.0}, "> 0")):
        with pytest.raises(ConfigError, match=words):
            RefineSpec(**kw)


def test_method_names_split_into_the_initial_map_and_the_refiner():
    from fusereg.correspondence.refine import split_method

    matchers = ("fuse", "fuse_anchor", "knn")
    assert split_method("knn", matchers) == ("knn", None)
    assert split_method("fuse_zoomout", matchers) == ("fuse", "zoomout")
    assert split_method("fuse_zoomout_gfe", matchers) == ("fuse", "zoomout_gfe")
    assert split_method("fuse_anchor_zoomout_gfe", matchers) == ("fuse_anchor", "zoomout_gfe")
    with pytest.raises(ConfigError) as exc:
        split_method("fuse_icp", matchers)
    assert "fuse_icp" in str(exc.value) and "knn_zoomout_gfe" in str(exc.value)


def test_refine_between_shapes_uses_the_cache_and_returns_the_same_map(capsules, tmp_path):
    from fusereg.correspondence.refine import RefineSpec, refine_between
    from fusereg.correspondence.spectral import SpectralCache

    src, tgt = capsules["source"], capsules["target"]
    start = Correspondence(cKDTree(tgt.points).query(src.points)[1], np.zeros(len(src.points)), "knn", 0.5)
    cache = SpectralCache(tmp_path)
    kw = {"source_gfe": capsules["source_gfe"], "target_gfe": capsules["target_gfe"], "cache": cache}
    first, info = refine_between(start, src, tgt, RefineSpec(), **kw)
    again, info_again = refine_between(start, src, tgt, RefineSpec(), **kw)
    assert first.method == "knn_shells" and first.seconds > start.seconds
    assert not info["basis_source_cached"] and info_again["basis_source_cached"] and info_again["basis_target_cached"]
    assert info_again["basis_source_s"] == 0.0 and len(list(tmp_path.iterdir())) == 2
    np.testing.assert_array_equal(first.target_index, again.target_index)
    np.testing.assert_array_equal(first.distance, again.distance)
    same, none_info = refine_between(start, src, tgt, RefineSpec(method="none"), **kw)
    assert same is start and none_info == {"method": "none"}
    from fusereg.shapes import PointCloud

    tiny = PointCloud(src.points[:150], name="tiny")
    with pytest.raises(ConfigError, match=r"tiny: 150 points are too few .* \(--refine none\)"):
        refine_between(Correspondence(start.target_index[:150], np.zeros(150), "knn", 0.0), tiny, tgt, RefineSpec(), cache=cache)


def test_shells_through_the_registry_needs_the_points_and_beats_zoomout_from_a_noisy_map(capsules):
    from fusereg.correspondence.refine import ShellsConfig

    src, tgt = capsules["source"], capsules["target"]
    rng = np.random.default_rng(0)
    start = cKDTree(tgt.points).query(src.points + rng.normal(0, 0.05, src.points.shape))[1]
    corr = Correspondence(start, np.zeros(len(start)), "noisy", 0.0)
    kw = {"source_gfe": capsules["source_gfe"], "target_gfe": capsules["target_gfe"]}
    with pytest.raises(ConfigError, match="needs the shapes' 3D points"):
        refine_correspondence(corr, capsules["source_basis"], capsules["target_basis"], "shells", **kw, config=ShellsConfig(ks=SMALL.ks))
    shells = refine_correspondence(
        corr, capsules["source_basis"], capsules["target_basis"], "shells", **kw, source_points=src.points, target_points=tgt.points, config=ShellsConfig(ks=SMALL.ks)
    )
    plain = refine_correspondence(corr, capsules["source_basis"], capsules["target_basis"], "zoomout_gfe", **kw, config=GFEZoomOutConfig(ks=SMALL.ks))
    assert shells.method == "noisy_shells"
    truth = np.arange(len(src.points))
    assert _mean_distance(tgt, shells.target_index, truth) <= _mean_distance(tgt, plain.target_index, truth)
    assert _mean_distance(tgt, shells.target_index, truth) < _mean_distance(tgt, start, truth)
