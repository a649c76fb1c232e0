"""fusereg.fuse and fusereg.flow.cache: embedding a shape end to end, and the on-disk flow cache."""

import dataclasses
import logging

import numpy as np
import pytest

from fusereg.embedding import EmbeddingSpec, compute_gfe
from fusereg.flow import ODEConfig, ShapeFlow
from fusereg.flow.cache import FlowCache, default_cache_dir, flow_key, load_or_train_flow
from fusereg.fuse import FuseConfig, PreparedShape, embed_shape
from fusereg.landmarks.format import Landmarks
from fusereg.shapes import PointCloud, TriangleMesh


@pytest.fixture
def small_config(tiny_fuse_config):
    return dataclasses.replace(tiny_fuse_config, train=dataclasses.replace(tiny_fuse_config.train, steps=30))


def _key(shape, landmarks: Landmarks, config: FuseConfig) -> str:
    """The cache key of the flow embed_shape makes for ``shape``."""
    return flow_key(shape, compute_gfe(shape, landmarks, config.embedding), config.arch, config.train)


def test_default_cache_dir_follows_the_environment(tmp_path, monkeypatch):
    monkeypatch.setenv("FUSEREG_CACHE_DIR", str(tmp_path / "c"))
    assert default_cache_dir() == tmp_path / "c"
    assert FlowCache().root == tmp_path / "c" / "flows"
    monkeypatch.delenv("FUSEREG_CACHE_DIR")
    assert default_cache_dir().parts[-2:] == (".cache", "fusereg")


def test_cache_key_depends_on_what_changes_the_flow(ellipsoid, small_config):
    mesh, lm = ellipsoid
    key = _key(mesh, lm, small_config)
    assert key == _key(TriangleMesh(mesh.vertices.copy(), mesh.faces.copy()), lm, small_config)
    assert len(key) == 24
    changed = {
        "points": _key(TriangleMesh(mesh.vertices * 1.001, mesh.faces), lm, small_config),
        "faces": _key(TriangleMesh(mesh.vertices, mesh.faces[:, [1, 2, 0]]), lm, small_config),
        "cloud": _key(PointCloud(mesh.vertices), lm, small_config),
        "landmarks": _key(mesh, Landmarks(lm.names, np.roll(lm.indices, 1)), small_config),
        "train": _key(mesh, lm, dataclasses.replace(small_config, train=dataclasses.replace(small_config.train, seed=1))),
        "arch": _key(mesh, lm, dataclasses.replace(small_config, arch=dataclasses.replace(small_config.arch, width=33))),
        "embedding": _key(mesh, lm, dataclasses.replace(small_config, embedding=EmbeddingSpec(normalization="max"))),
    }
    for what, other in changed.items():
        assert other != key, what
    # integration and the training device do not change the trained flow
    same = [
        dataclasses.replace(small_config, ode=ODEConfig(method="euler", forward_steps=9)),
        dataclasses.replace(small_config, train=dataclasses.replace(small_config.train, device="auto")),
    ]
    for config in same:
        assert _key(mesh, lm, config) == key
    # the flow sees the geodesic coordinates only: the orientation channel's weight is not in it
    pure = dataclasses.replace(small_config, embedding=EmbeddingSpec(orientation_weight=0.0))
    assert _key(mesh, lm, pure) == key


def test_cache_key_follows_the_flow_it_fine_tunes(ellipsoid, small_config):
    mesh, lm = ellipsoid
    gfe = compute_gfe(mesh, lm, small_config.embedding)
    init = embed_shape(mesh, lm, small_config, show_progress=False).flow
    plain = flow_key(mesh, gfe, small_config.arch, small_config.train)
    tuned = flow_key(mesh, gfe, small_config.arch, small_config.train, init)
    assert tuned != plain and tuned == flow_key(mesh, gfe, small_config.arch, small_config.train, init)


def test_load_or_train_flow(ellipsoid, small_config, tmp_path):
    mesh, lm = ellipsoid
    gfe = compute_gfe(mesh, lm, small_config.embedding)
    arch, train = small_config.arch, small_config.train
    flow, cached, train_s = load_or_train_flow(mesh, gfe, arch, train, show_progress=False)
    assert not cached and train_s > 0
    cache = FlowCache(tmp_path / "flows")
    first = load_or_train_flow(mesh, gfe, arch, train, cache, show_progress=False)
    again, cached, train_s = load_or_train_flow(mesh, gfe, arch, train, cache, show_progress=False)
    assert not first[1] and cached and train_s == 0.0
    assert [p.stem for p in cache.root.iterdir()] == [flow_key(mesh, gfe, arch, train)]
    z = np.random.default_rng(0).normal(size=(50, 5))
    np.testing.assert_array_equal(again.forward(z), first[0].forward(z))
    np.testing.assert_array_equal(flow.forward(z), first[0].forward(z))  # seeded: the same flow either way


def test_embed_shape_trains_then_reuses_the_cache(ellipsoid, small_config, tmp_path):
    mesh, lm = ellipsoid
    cache = FlowCache(tmp_path / "flows")
    first = embed_shape(mesh, lm, small_config, cache, show_progress=False)
    assert isinstance(first, PreparedShape)
    assert not first.cached and first.train_s > 0 and first.geodesics_s > 0
    key = _key(mesh, lm, small_config)
    assert [p.name for p in cache.root.iterdir()] == [f"{key}.safetensors"]

    second = embed_shape(mesh, lm, small_config, cache, show_progress=False)
    assert second.cached and second.train_s == 0.0
    z = np.random.default_rng(0).normal(size=(100, 5))
    np.testing.assert_array_equal(second.flow.forward(z), first.flow.forward(z))
    np.testing.assert_array_equal(second.gfe.values, first.gfe.values)


def test_prepared_shape(ellipsoid, small_config):
    mesh, lm = ellipsoid
    p = embed_shape(mesh, lm, small_config, show_progress=False)
    assert p.gfe.values.shape == (642, 6)
    assert p.flow.dim == 5  # the flow carries the geodesic coordinates only
    assert p.flow.meta["shape"] == "ellipsoid" and p.flow.meta["gfe_scale"] == p.gfe.scale
    assert EmbeddingSpec.from_dict(p.flow.meta["embedding"]) == small_config.embedding
    e = p.embedded
    assert e.name == "ellipsoid" and e.flow is p.flow and e.gfe is p.gfe.values
    assert p.solver.n == 642


def test_an_unreadable_cached_flow_is_retrained(ellipsoid, small_config, tmp_path, caplog):
    mesh, lm = ellipsoid
    cache = FlowCache(tmp_path / "flows")
    path = cache.path(_key(mesh, lm, small_config))
    path.parent.mkdir(parents=True)
    path.write_bytes(b"\x00garbage" * 10)
    with caplog.at_level(logging.WARNING, logger="fusereg.flow.cache"):
        p = embed_shape(mesh, lm, small_config, cache, show_progress=False)
    assert not p.cached
    assert any("unreadable cached flow" in r.getMessage() and str(path) in r.getMessage() for r in caplog.records)
    assert isinstance(ShapeFlow.load(path), ShapeFlow)  # replaced by a good one


def test_cache_load_of_an_absent_key(tmp_path):
    assert FlowCache(tmp_path).load("0" * 24) is None


def test_point_clouds_embed_too(ellipsoid, small_config):
    mesh, lm = ellipsoid
    p = embed_shape(PointCloud(mesh.vertices, name="dots"), lm, small_config, show_progress=False)
    assert p.gfe.values.shape == (642, 6) and np.isfinite(p.gfe.values).all()
    assert p.embedded.name == "dots"


def test_fuse_config_default_sections():
    config = FuseConfig()
    assert set(config.to_dict()) == {"embedding", "arch", "train", "ode", "refine", "verdict"}
    assert FuseConfig.from_dict({"verdict": {"residual_far": 0.5}}).verdict.residual_far == 0.5


def test_a_cached_flow_of_another_key_is_retrained(ellipsoid, small_config, tmp_path, caplog):
    mesh, lm = ellipsoid
    cache = FlowCache(tmp_path / "flows")
    embed_shape(mesh, lm, small_config, cache, show_progress=False)
    other = PointCloud(mesh.vertices, name="dots")  # another shape: another key
    a_path, b_path = cache.path(_key(mesh, lm, small_config)), cache.path(_key(other, lm, small_config))
    b_path.write_bytes(a_path.read_bytes())  # a valid flow, of the wrong shape
    with caplog.at_level(logging.WARNING, logger="fusereg.flow.cache"):
        p = embed_shape(other, lm, small_config, cache, show_progress=False)
    assert not p.cached and p.train_s > 0
    (record,) = [r for r in caplog.records if r.levelno == logging.WARNING]
    message = record.getMessage()
    assert str(b_path) in message and "was stored for key" in message and "'ellipsoid'" in message and "retrain" in message
    assert ShapeFlow.load(b_path).meta["cache_key"] == b_path.stem  # replaced by its own flow
    assert embed_shape(other, lm, small_config, cache, show_progress=False).cached


def test_a_cached_flow_without_a_recorded_key_is_retrained(ellipsoid, small_config, tmp_path, caplog):
    mesh, lm = ellipsoid
    cache = FlowCache(tmp_path / "flows")
    flow = embed_shape(mesh, lm, small_config, cache, show_progress=False).flow
    key = _key(mesh, lm, small_config)
    del flow.meta["cache_key"]
    flow.save(cache.path(key))  # as written before keys were recorded
    with caplog.at_level(logging.WARNING, logger="fusereg.flow.cache"):
        assert cache.load(key) is None
    assert "records no key" in caplog.text
