"""fusereg.stages: the built-in stage functions, called directly on capsules written to disk."""

import io
import json
from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image

from fusereg import stages
from fusereg.correspondence.maps import Correspondence
from fusereg.correspondence.metrics import euclidean_errors
from fusereg.embedding import EmbeddingSpec, GeodesicEmbedding, compute_gfe
from fusereg.errors import ConfigError, FuseregError
from fusereg.flow import ODEConfig
from fusereg.flow.shape_flow import ShapeFlow
from fusereg.landmarks.format import Landmarks
from fusereg.shapes import PointCloud, TriangleMesh
from fusereg.viz import Picture

REPO = Path(__file__).resolve().parents[2]

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
TRUTH_KEYS = {"euclidean_mean", "euclidean_median", "share_within", "within", "truth_points"}


@pytest.fixture(scope="module")
def files(tmp_path_factory, make_capsule, capsule_landmarks) -> dict:
    """capsule_0.off, capsule_1.off (same faces) and one landmarks.json for both."""
    root = tmp_path_factory.mktemp("stage_capsules")
    out = {}
    for seed in (0, 1):
        mesh = make_capsule(seed)
        out[seed] = root / f"capsule_{seed}.off"
        trimesh.Trimesh(mesh.vertices, mesh.faces, process=False).export(out[seed])
    out["landmarks"] = root / "landmarks.json"
    out["landmarks"].write_text(json.dumps(capsule_landmarks.to_json()))
    return out


@pytest.fixture(scope="module")
def shapes(files) -> dict:
    return {seed: stages.load_shape(files[seed]) for seed in (0, 1)}


@pytest.fixture(scope="module")
def gfes(files, shapes) -> dict:
    return {seed: stages.geodesic_embedding(s, stages.load_landmarks(files["landmarks"], s)) for seed, s in shapes.items()}


@pytest.fixture(scope="module")
def flows(shapes, gfes, tiny_arch, tiny_train) -> dict:
    return {seed: stages.train_flow(shapes[seed], gfes[seed], arch=tiny_arch, train=tiny_train) for seed in (0, 1)}


@pytest.fixture(scope="module")
def self_knn(gfes) -> Correspondence:
    return stages.match(gfes[0], gfes[0], method="knn")


def _png_size(picture: Picture) -> tuple[int, int]:
    return Image.open(io.BytesIO(picture.png)).size


# --- loading -----------------------------------------------------------------------------------------


def test_load_shape(files, shapes, make_capsule):
    mesh = shapes[0]
    assert isinstance(mesh, TriangleMesh) and mesh.name == "capsule_0"
    ref = make_capsule(0)
    np.testing.assert_allclose(mesh.vertices, ref.vertices, atol=1e-6)
    np.testing.assert_array_equal(mesh.faces, ref.faces)
    cloud = stages.load_shape(files[0], kind="cloud")
    assert isinstance(cloud, PointCloud) and len(cloud.points) == len(mesh.vertices)


def test_load_shape_of_a_point_cloud(tmp_path, make_capsule):
    path = tmp_path / "scan.npy"
    np.save(path, make_capsule(2).vertices[:200])
    cloud = stages.load_shape(path)
    assert isinstance(cloud, PointCloud) and cloud.points.shape == (200, 3) and cloud.name == "scan"


def test_load_landmarks(files, shapes, capsule_landmarks):
    lm = stages.load_landmarks(files["landmarks"], shapes[0])
    assert isinstance(lm, Landmarks) and lm.names == capsule_landmarks.names
    np.testing.assert_array_equal(lm.indices, capsule_landmarks.indices)


def test_load_landmarks_picks_the_shapes_table(tmp_path, shapes, capsule_landmarks):
    other = Landmarks(capsule_landmarks.names, capsule_landmarks.indices + 1)
    path = tmp_path / "landmarks.json"
    path.write_text(json.dumps({"shapes": {"capsule_0": capsule_landmarks.to_json(), "capsule_1": other.to_json()}}))
    np.testing.assert_array_equal(stages.load_landmarks(path, shapes[0]).indices, capsule_landmarks.indices)
    np.testing.assert_array_equal(stages.load_landmarks(path, shapes[1]).indices, other.indices)


# --- embedding and flows ---------------------------------------------------------------------------------


def test_geodesic_embedding(shapes, gfes, capsule_landmarks):
    gfe = gfes[0]
    assert isinstance(gfe, GeodesicEmbedding) and gfe.spec == EmbeddingSpec()
    assert gfe.values.shape == (len(shapes[0].points), EmbeddingSpec().dim) and gfe.values.dtype == np.float64
    # Each landmark's own geodesic column is about zero at the landmark.
    own = gfe.values[capsule_landmarks.indices, np.arange(len(capsule_landmarks.names))]
    assert np.all(own < 0.05) and gfe.scale > 0
    same = compute_gfe(shapes[0], capsule_landmarks, EmbeddingSpec())
    np.testing.assert_array_equal(gfe.values, same.values)
    pure = stages.geodesic_embedding(shapes[0], capsule_landmarks, embedding=EmbeddingSpec(orientation_weight=0.0))
    assert pure.values.shape == (len(shapes[0].points), 5)
    np.testing.assert_array_equal(pure.values, gfe.values[:, :5])


def test_train_flow(flows, gfes, tiny_arch, tiny_train):
    flow = flows[0]
    assert isinstance(flow, ShapeFlow)
    assert flow.dim == len(gfes[0].spec.landmarks)  # geodesic coordinates only
    assert flow.meta["shape"] == "capsule_0" and flow.meta["embedding"] == gfes[0].spec.to_dict()
    assert flow.model.arch == tiny_arch
    assert np.all(np.isfinite(flow.inverse(gfes[0].values[:50, : flow.dim])))


def test_train_flow_shares_the_flow_cache_with_fusereg_match(files, shapes, flows, tiny_fuse_config):
    # One key from what the flow is trained on: embed_shape (fusereg match, bench match) finds
    # the flow the graph's train_flow stage stored, and the other way round.
    from fusereg.flow.cache import FlowCache
    from fusereg.fuse import embed_shape

    lm = stages.load_landmarks(files["landmarks"], shapes[0])
    prepared = embed_shape(shapes[0], lm, tiny_fuse_config, FlowCache(), show_progress=False)
    assert prepared.cached
    z = np.random.default_rng(0).normal(size=(64, flows[0].dim))
    np.testing.assert_array_equal(prepared.flow.forward(z), flows[0].forward(z))


# --- match -------------------------------------------------------------------------------------------------


def test_knn_needs_no_flows(gfes, self_knn):
    n = len(gfes[0].values)
    assert self_knn.method == "knn"
    np.testing.assert_array_equal(self_knn.target_index, np.arange(n))
    assert np.all(self_knn.distance == 0)
    across = stages.match(gfes[0], gfes[1], method="knn")
    assert across.target_index.shape == (n,) and across.target_index.max() < len(gfes[1].values)


def test_fuse_needs_flows(gfes, flows):
    with pytest.raises(ConfigError, match="no trained flow"):
        stages.match(gfes[0], gfes[1])  # method "fuse" by default
    with pytest.raises(ConfigError, match="no trained flow"):
        stages.match(gfes[0], gfes[1], flows[0], None)


def test_fuse_with_flows(shapes, gfes, flows):
    corr = stages.match(gfes[0], gfes[1], flows[0], flows[1], ode=ODEConfig(method="midpoint", forward_steps=2, inverse_steps=2))
    assert isinstance(corr, Correspondence) and corr.method == "fuse"
    assert corr.target_index.shape == (len(shapes[0].points),)
    assert corr.target_index.min() >= 0 and corr.target_index.max() < len(shapes[1].points)
    assert np.all(np.isfinite(corr.distance)) and corr.seconds >= 0
    anchor = stages.match(gfes[0], gfes[1], flows[0], flows[1], method="fuse_anchor")
    assert anchor.method == "fuse_anchor" and anchor.target_index.shape == corr.target_index.shape


def test_fuse_self_match_is_close_to_the_identity(shapes, gfes, flows):
    # One flow both ways: inverse then forward is about the identity, whatever the flow learnt.
    corr = stages.match(gfes[0], gfes[0], flows[0], flows[0])
    metrics = stages.evaluate(corr, shapes[0], shapes[0])
    assert metrics["euclidean_mean"] < 0.01 and metrics["share_within"] > 0.95


def test_a_refined_map_needs_the_shapes_and_is_named_for_its_refiner(shapes, gfes):
    from fusereg.correspondence.refine import RefineSpec

    with pytest.raises(ConfigError, match="needs the source and target shapes"):
        stages.match(gfes[0], gfes[1], method="knn", refine=RefineSpec(method="zoomout"))
    plain = stages.match(gfes[0], gfes[1], method="knn")
    refined = stages.match(gfes[0], gfes[1], source=shapes[0], target=shapes[1], method="knn", refine=RefineSpec(method="zoomout_gfe"))
    assert refined.method == "knn_zoomout_gfe" and refined.target_index.shape == plain.target_index.shape
    errors = [stages.evaluate(c, shapes[0], shapes[1])["euclidean_mean"] for c in (plain, refined)]
    assert errors[1] < errors[0]  # same connectivity: the truth is the shared index


def test_unknown_method(gfes):
    with pytest.raises(ConfigError) as exc:
        stages.match(gfes[0], gfes[1], method="nearest")
    assert str(exc.value) == "match.method = 'nearest'; allowed: fuse, fuse_anchor, knn, ot"


# --- evaluate ------------------------------------------------------------------------------------------------


def test_evaluate_with_the_shared_index(shapes, gfes, self_knn):
    m = stages.evaluate(self_knn, shapes[0], shapes[0])
    assert m["method"] == "knn" and m["n_source"] == m["n_target"] == len(shapes[0].points)
    assert m["coverage"] == 1.0 and m["dirichlet"] == pytest.approx(1.0) and m["mean_match_distance"] == 0.0
    assert TRUTH_KEYS <= set(m)
    assert m["euclidean_mean"] == pytest.approx(0.0, abs=1e-12) and m["share_within"] == 1.0
    assert m["truth_points"] == len(shapes[0].points) and m["within"] == 0.05
    json.dumps(m)  # plain JSON data
    # Two capsules with identical faces: the truth is the shared index.
    corr = stages.match(gfes[0], gfes[1], method="knn")
    m = stages.evaluate(corr, shapes[0], shapes[1], within=0.1)
    expected = euclidean_errors(corr.target_index, np.arange(len(shapes[0].points)), shapes[1].points)
    assert m["euclidean_mean"] == pytest.approx(expected.mean()) and m["within"] == 0.1
    assert m["share_within"] == pytest.approx(np.mean(expected <= 0.1))


def test_evaluate_without_truth(shapes, self_knn):
    m = stages.evaluate(self_knn, shapes[0], shapes[0], truth="none")
    assert not TRUTH_KEYS & set(m)
    assert {"method", "n_source", "n_target", "coverage", "dirichlet", "mean_match_distance"} <= set(m)
    # Same size but other faces: not a registration, so no truth either.
    mesh = shapes[0]
    rewired = TriangleMesh(mesh.vertices, mesh.faces[:, [1, 2, 0]], name="rewired")
    assert not TRUTH_KEYS & set(stages.evaluate(self_knn, mesh, rewired))


def test_evaluate_with_a_truth_file(tmp_path, shapes, self_knn):
    n = len(shapes[0].points)
    gt = np.roll(np.arange(n), 7)
    gt[:10] = -1  # unknown
    path = tmp_path / "truth.npy"
    np.save(path, gt)
    m = stages.evaluate(self_knn, shapes[0], shapes[0], path)
    known = gt >= 0
    expected = euclidean_errors(self_knn.target_index[known], gt[known], shapes[0].points)
    assert m["truth_points"] == n - 10
    assert m["euclidean_mean"] == pytest.approx(expected.mean()) and m["euclidean_mean"] > 0.01
    # 'index' insists on the shared index, file or not; 'none' ignores the file.
    assert stages.evaluate(self_knn, shapes[0], shapes[0], path, truth="index")["euclidean_mean"] == 0.0
    assert not TRUTH_KEYS & set(stages.evaluate(self_knn, shapes[0], shapes[0], path, truth="none"))
    short = tmp_path / "short.npy"
    np.save(short, gt[:100])
    with pytest.raises(FuseregError, match="short.npy: expected 578 indices"):
        stages.evaluate(self_knn, shapes[0], shapes[0], short)


def test_evaluate_shapes_of_different_sizes(shapes):
    mesh = shapes[0]
    cloud = PointCloud(mesh.points[:300], name="part")
    corr = Correspondence(np.arange(len(mesh.points)) % 300, np.zeros(len(mesh.points)), "knn", 0.0)
    with pytest.raises(FuseregError) as exc:
        stages.evaluate(corr, mesh, cloud, truth="index")
    assert "capsule_0" in str(exc.value) and "part" in str(exc.value)
    m = stages.evaluate(corr, mesh, cloud)  # auto: no faces on the target, so no truth
    assert not TRUTH_KEYS & set(m) and m["n_target"] == 300 and m["coverage"] == 1.0
    back = Correspondence(np.arange(300), np.zeros(300), "knn", 0.0)
    assert stages.evaluate(back, cloud, mesh)["n_source"] == 300  # a cloud as the source works too


def test_unknown_truth_mode(shapes, self_knn):
    with pytest.raises(ConfigError) as exc:
        stages.evaluate(self_knn, shapes[0], shapes[0], truth="shared")
    assert str(exc.value) == "truth = 'shared'; allowed: auto, index, none"


# --- pictures -------------------------------------------------------------------------------------------------


def test_render_correspondence(files, shapes, self_knn, capsule_landmarks):
    pic = stages.render_correspondence(shapes[0], shapes[1], self_knn, capsule_landmarks, capsule_landmarks)
    assert isinstance(pic, Picture) and pic.png.startswith(PNG_SIGNATURE)
    width, height = _png_size(pic)
    assert width > 0 and height > 0


def test_render_error_map(tmp_path, shapes, self_knn, capsule_landmarks):
    with_truth = stages.render_error_map(self_knn, shapes[0], shapes[1])
    without = stages.render_error_map(self_knn, shapes[0], shapes[1], truth="none")
    oriented = stages.render_error_map(self_knn, shapes[0], shapes[1], landmarks=capsule_landmarks)
    for pic in (with_truth, without, oriented):
        assert isinstance(pic, Picture) and pic.png.startswith(PNG_SIGNATURE)
    assert with_truth.png != without.png  # error heat map vs match distances
    with pytest.raises(FuseregError):
        stages.render_error_map(self_knn, shapes[0], PointCloud(shapes[0].points[:100]), truth="index")


def test_match_methods_are_exactly_the_matchers():
    import typing

    from fusereg.correspondence.maps import MATCHERS
    from fusereg.correspondence.template import METHODS
    from fusereg.stages.fuse import Method
    from fusereg.stages.scan import TemplateMethod

    assert typing.get_args(Method) == tuple(MATCHERS)
    assert typing.get_args(TemplateMethod) == ("auto", *METHODS) and METHODS == ("fuse", "knn")  # auto: knn for one view


def test_unknown_method_is_refused_when_the_graph_loads():
    from fusereg.errors import ConfigError
    from fusereg.pipeline import load_graph

    with pytest.raises(ConfigError, match=r"--set: map.method: 'bogus' is not allowed; allowed: 'fuse'"):
        load_graph(REPO / "pipelines" / "match_meshes.yaml", overrides=["map.method=bogus"])
