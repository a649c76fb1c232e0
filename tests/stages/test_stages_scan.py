"""fusereg.stages, scan side: load, clean, landmarks, scan -> template maps, the flow cache, and
pipelines/scan_to_template.yaml end to end.

The small cases need no data: the template is a human-sized capsule, the scan a virtual scan of
a deformed one (same topology, so the scanner's truth holds on the template too). The end-to-end
run scans FAUST and skips without it.
"""

import dataclasses
import json
import logging
from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from fusereg import stages
from fusereg.correspondence.template import TemplateCorrespondence
from fusereg.errors import LandmarkError, ShapeError
from fusereg.flow import ArchConfig, TrainConfig
from fusereg.flow.cache import FlowCache, flow_key
from fusereg.landmarks.format import Landmarks
from fusereg.scan.cleanup import CleanupConfig
from fusereg.scan.scanner import PROFILES, save_scan, scan_mesh
from fusereg.shapes import ColoredShape, PointCloud, TriangleMesh

REPO = Path(__file__).resolve().parents[2]
GRAPH = REPO / "pipelines" / "scan_to_template.yaml"

ARCH = ArchConfig(width=32, depth=2, n_freqs=3, time_freqs=2)
TRAIN = TrainConfig(steps=150, batch_size=256, pool_size=3000)
TINY = {"arch": dataclasses.asdict(ARCH), "train": dataclasses.asdict(TRAIN)}

# A low-resolution body scanner: a few thousand points, enough for a capsule.
SMALL_SCANNER = dataclasses.replace(PROFILES["body_scanner"], name="small", width=64, height=96, max_points=3000)


def _human(mesh: TriangleMesh) -> TriangleMesh:
    """conftest's capsules are 2.8 units tall; at 0.6 m a unit they stand 1.7 m, like a person."""
    return TriangleMesh(mesh.vertices * 0.6, mesh.faces, name=mesh.name)


@pytest.fixture(scope="module")
def template(make_capsule) -> TriangleMesh:
    return _human(make_capsule(0))


@pytest.fixture(scope="module")
def target(make_capsule) -> TriangleMesh:
    return _human(make_capsule(1))


@pytest.fixture(scope="module")
def virtual_scan(target):
    return scan_mesh(target, SMALL_SCANNER, seed=0)


@pytest.fixture(scope="module")
def scan(virtual_scan) -> PointCloud:
    return virtual_scan.to_point_cloud("scan")


@pytest.fixture(scope="module")
def landmarks_file(tmp_path_factory, target, capsule_landmarks) -> Path:
    """The scan's landmarks as positions: the scanned capsule's landmark vertices."""
    path = tmp_path_factory.mktemp("scan_landmarks") / "scan_landmarks.json"
    table = {n: target.vertices[i].tolist() for n, i in zip(capsule_landmarks.names, capsule_landmarks.indices)}
    path.write_text(json.dumps({"landmarks": table}))
    return path


@pytest.fixture(scope="module")
def scan_landmarks(scan, template, capsule_landmarks, landmarks_file) -> tuple[Landmarks, dict]:
    lm, scan_emb, template_emb, report = stages.detect_landmarks(scan, template, capsule_landmarks, landmarks_file)
    # From a file, both embeddings use the given landmarks: the scan's and the template's own.
    assert scan_emb is lm and template_emb is capsule_landmarks
    return lm, report


@pytest.fixture(scope="module")
def embedded(scan, template, capsule_landmarks, scan_landmarks) -> dict:
    """GFEs and tiny flows of the scan and the template (not cached)."""
    out = {"scan_gfe": stages.geodesic_embedding(scan, scan_landmarks[0]), "template_gfe": stages.geodesic_embedding(template, capsule_landmarks)}
    out["scan_flow"] = stages.train_flow(scan, out["scan_gfe"], arch=ARCH, train=TRAIN, cache=False)
    out["template_flow"] = stages.train_flow(template, out["template_gfe"], arch=ARCH, train=TRAIN, cache=False)
    return out


@pytest.fixture(scope="module")
def fuse_map(embedded, template) -> TemplateCorrespondence:
    return stages.template_correspondence(embedded["scan_gfe"], embedded["template_gfe"], template, embedded["scan_flow"], embedded["template_flow"])


# --- load_scan, clean_scan ---------------------------------------------------------------------


def test_a_mesh_scan_stays_a_mesh_and_becomes_a_cloud_only_when_asked(tmp_path, template, caplog):
    path = tmp_path / "body.ply"
    trimesh.Trimesh(template.vertices, template.faces, process=False).export(path)
    mesh, loaded = stages.load_scan(path)
    assert isinstance(mesh, TriangleMesh) and mesh.name == "body" and loaded == {"dropped_non_finite": 0}
    cleaned, report = stages.clean_scan(mesh)
    assert isinstance(cleaned, TriangleMesh) and report["representation"] == "mesh"
    np.testing.assert_allclose(cleaned.vertices, template.vertices, atol=1e-6)  # PLY keeps float32
    with caplog.at_level(logging.INFO, logger="fusereg.scan.cleanup"):
        only_normals = CleanupConfig(keep_mesh=False, downsample="none", keep_largest_cluster=False, statistical_outliers=False, radius_outliers=False)
        cloud, report = stages.clean_scan(mesh, cleanup=only_normals)
    assert isinstance(cloud, PointCloud) and report["representation"] == "cloud" and "keep_mesh" in report["note"]
    assert cloud.normals is not None and cloud.normals.shape == (len(template.vertices), 3)
    np.testing.assert_allclose(np.linalg.norm(cloud.normals, axis=1), 1.0, atol=1e-6)
    # Outward (the capsule is convex): normals point away from the centre.
    assert (np.einsum("ij,ij->i", cloud.normals, cloud.points - cloud.points.mean(axis=0)) > 0).mean() > 0.99
    assert "cleaned as a point cloud of its vertices" in caplog.text


def test_load_scan_returns_a_cloud_as_it_is(tmp_path, scan, caplog):
    path = tmp_path / "scan.npy"
    np.save(path, scan.points)
    with caplog.at_level(logging.INFO, logger="fusereg.stages"):
        cloud, _ = stages.load_scan(path)
    assert isinstance(cloud, PointCloud) and cloud.name == "scan"
    np.testing.assert_array_equal(cloud.points, scan.points)


def test_points_a_scanner_missed_are_dropped_and_counted(tmp_path, scan):
    # Scanners write NaN for pixels without a return: cleanup drops them, the report counts them.
    points = scan.points.copy()
    points[::50] = np.nan
    path = tmp_path / "holes.npy"
    np.save(path, points)
    cloud, loaded = stages.load_scan(path)
    n_bad = len(points[::50])
    assert loaded == {"dropped_non_finite": n_bad} and len(cloud.points) == len(points) - n_bad
    _, report = stages.clean_scan(cloud, loaded, cleanup=CleanupConfig(target_points=1500))
    assert report["dropped_non_finite"] == n_bad and report["input_points"] == len(points)
    assert report["steps"][0] == {"name": "non_finite", "removed": n_bad, "remaining": len(points) - n_bad, "seconds": 0.0}
    assert report["input_points"] - sum(s["removed"] for s in report["steps"]) == report["final_points"]


def test_a_mesh_scan_with_nan_vertices_loses_them_and_their_faces(tmp_path, template):
    vertices = template.vertices.copy()
    vertices[7] = np.nan
    path = tmp_path / "holes.obj"
    trimesh.Trimesh(vertices, template.faces, process=False).export(path)
    mesh, loaded = stages.load_scan(path)
    assert loaded["dropped_non_finite"] == 1 and len(mesh.vertices) == len(vertices) - 1
    assert len(mesh.faces) == len(template.faces) - int((template.faces == 7).any(axis=1).sum())
    assert np.isfinite(mesh.vertices).all()


def test_a_scan_that_is_all_nan_is_refused(tmp_path, scan):
    path = tmp_path / "blank.npy"
    np.save(path, np.full_like(scan.points, np.nan))
    with pytest.raises(ShapeError, match="blank.npy"):
        stages.load_scan(path)


def test_load_scan_of_a_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.ply"):
        stages.load_scan(tmp_path / "nope.ply")


def test_clean_scan_returns_the_cloud_and_a_plain_report(scan):
    cloud, report = stages.clean_scan(scan, cleanup=CleanupConfig(target_points=1500))
    assert isinstance(cloud, PointCloud) and isinstance(report, dict)
    assert cloud.normals is not None and cloud.normals.shape == cloud.points.shape
    assert 1000 < len(cloud.points) <= len(scan.points)
    assert report["input_points"] == len(scan.points) and report["final_points"] == len(cloud.points)
    names = [s["name"] for s in report["steps"]]
    assert "downsample" in names
    assert report["input_points"] - sum(s["removed"] for s in report["steps"]) == report["final_points"]
    json.dumps(report)  # JSON-ready, as the pipeline stores it


# --- detect_landmarks --------------------------------------------------------------------------


def test_detect_landmarks_uses_a_given_file(scan, scan_landmarks, landmarks_file, target, capsule_landmarks):
    lm, report = scan_landmarks
    assert report == {"source": str(landmarks_file), "confidence": 1.0, "alternatives": 0}
    assert lm.names == capsule_landmarks.names
    # Positions snap to the nearest scan point.
    _, nearest = cKDTree(scan.points).query(target.vertices[capsule_landmarks.indices])
    np.testing.assert_array_equal(lm.indices, nearest)


def test_detect_landmarks_without_a_file_runs_the_detector(scan, template, capsule_landmarks):
    # A capsule is no body: the detector is asked, and refuses with its own message.
    with pytest.raises(LandmarkError, match="fusereg landmarks pick"):
        stages.detect_landmarks(scan, template, capsule_landmarks)


# --- template_correspondence, color_by_template, summarize -------------------------------------


def test_template_correspondence_maps_every_scan_point_onto_the_template(scan, template, virtual_scan, fuse_map):
    c = fuse_map
    n = len(scan.points)
    assert isinstance(c, TemplateCorrespondence) and c.method == "fuse"
    assert c.triangle.shape == c.vertex.shape == c.distance.shape == c.confidence.shape == (n,)
    assert c.barycentric.shape == c.points.shape == (n, 3)
    np.testing.assert_allclose(c.barycentric.sum(axis=1), 1.0, atol=1e-9)
    np.testing.assert_allclose(c.points, np.einsum("nk,nkd->nd", c.barycentric, template.vertices[template.faces[c.triangle]]), atol=1e-12)
    # The scanned capsule has the template's topology, so the scanner's truth holds on it.
    truth = virtual_scan.truth_points(template.vertices, template.faces)
    error = np.linalg.norm(c.points - truth, axis=1)
    assert np.median(error) < 0.2  # tiny flows on a 1.7 m, nearly symmetric capsule


def test_template_correspondence_knn(embedded, template, scan):
    c = stages.template_correspondence(embedded["scan_gfe"], embedded["template_gfe"], template, method="knn")
    assert c.method == "knn" and len(c.points) == len(scan.points)


def test_a_landmarks_file_missing_one_is_refused_with_its_name(scan, template, capsule_landmarks, landmarks_file, tmp_path):
    # Only a detection leaves a hidden hand out; a user's file must name every landmark.
    from fusereg.errors import LandmarkError

    table = json.loads(landmarks_file.read_text())
    gone = next(iter(table["landmarks"]))
    del table["landmarks"][gone]
    short = tmp_path / "short.json"
    short.write_text(json.dumps(table))
    with pytest.raises(LandmarkError, match=f"missing landmarks \\['{gone}'\\]"):
        stages.detect_landmarks(scan, template, capsule_landmarks, short)


def test_template_correspondence_auto_takes_nearest_neighbours_for_a_scan_seen_from_one_side(embedded, template, scan):
    from fusereg.embedding import GeodesicEmbedding

    args = (embedded["scan_gfe"], embedded["template_gfe"], template, embedded["scan_flow"], embedded["template_flow"])
    assert stages.template_correspondence(*args, scan=scan).method == "fuse"  # seen all round
    front = scan.normals @ scan.normals.mean(axis=0) > 0  # what one camera would have seen
    front &= scan.normals @ (scan.normals[front].mean(axis=0)) > 0.2
    one_side = PointCloud(scan.points[front], scan.normals[front], name="front")
    gfe = embedded["scan_gfe"]
    c = stages.template_correspondence(GeodesicEmbedding(gfe.values[front], gfe.scale, gfe.spec), *args[1:], scan=one_side)
    assert c.method == "knn" and len(c.points) == len(one_side.points)


def test_color_by_template(scan, template, fuse_map):
    from fusereg.viz import correspondence_colors

    colored = stages.color_by_template(scan, template, fuse_map)
    assert isinstance(colored, ColoredShape) and colored.shape is scan
    assert colored.colors.shape == (len(scan.points), 3)
    assert colored.colors.min() >= 0 and colored.colors.max() <= 1
    # The template's colouring, read at each scan point's template point.
    both = correspondence_colors(np.vstack([template.vertices, fuse_map.points]))
    np.testing.assert_allclose(colored.colors, both[len(template.vertices) :])
    # Scan points that land on a template vertex take that vertex's colour.
    on_vertex = fuse_map.barycentric.max(axis=1) > 1 - 1e-9
    if on_vertex.any():
        np.testing.assert_allclose(colored.colors[on_vertex], both[fuse_map.vertex[on_vertex]], atol=1e-9)


def test_summarize_template_correspondence(scan, template, fuse_map):
    summary = stages.summarize_template_correspondence(fuse_map, template)
    json.dumps(summary)
    assert summary["method"] == "fuse" and summary["points"] == len(scan.points)
    assert 0 < summary["mean_confidence"] <= 1
    assert summary["mean_confidence"] == pytest.approx(float(fuse_map.confidence.mean()))
    assert 0 <= summary["share_low_confidence"] <= 1 and summary["low"] == 0.5
    assert 0 < summary["template_vertices_hit"] <= 1
    assert summary["template_vertices_hit"] == len(np.unique(fuse_map.vertex)) / len(template.vertices)
    strict = stages.summarize_template_correspondence(fuse_map, template, low=1.0)
    assert strict["share_low_confidence"] >= summary["share_low_confidence"]


def test_fit_correspondence_carries_the_fits_closest_points_to_the_template(scan, template, target):
    """The fitted body shares the template's triangles: the fit's closest surface points (found
    once, in the fit) are placed on the template at the same triangle and weights."""
    from fusereg.body.fit import BodyFit, closest_surface
    from fusereg.body.model import BodyParams
    from fusereg.errors import FuseregError
    from fusereg.shapes import surface_points

    tri, bary, dist = closest_surface(target.vertices, target.faces, scan.points)
    n = len(scan.points)
    params = BodyParams("anny", np.zeros(6), np.zeros((104, 3)), np.zeros(3), np.zeros(3), 1.0)
    fit = BodyFit(params, target.vertices, target.faces, dist, dist, tri, bary, np.ones(n), {}, 0.0)
    c = stages.fit_correspondence(scan, fit, template, scale=0.02)
    np.testing.assert_array_equal(c.triangle, tri)
    np.testing.assert_array_equal(c.barycentric, bary)
    np.testing.assert_array_equal(c.distance, dist)
    np.testing.assert_array_equal(c.points, surface_points(template.vertices, template.faces, tri, bary))
    assert (c.vertex == template.faces[tri, np.argmax(bary, axis=1)]).all() and c.method == "fit"
    np.testing.assert_allclose(c.confidence, np.exp(-0.5 * (dist / 0.02) ** 2))
    with pytest.raises(FuseregError, match=f"a fit of {n} scan points"):
        stages.fit_correspondence(PointCloud(scan.points[:-1], name="fewer"), fit, template)


# --- train_flow and the flow cache -------------------------------------------------------------


@pytest.fixture()
def cache_dir(tmp_path, monkeypatch) -> Path:
    """A flow cache of this test's own, so counts are exact."""
    monkeypatch.setenv("FUSEREG_CACHE_DIR", str(tmp_path / "cache"))
    return tmp_path / "cache" / "flows"


def _count_training(monkeypatch) -> list:
    from fusereg.flow.shape_flow import ShapeFlow

    calls, real = [], ShapeFlow.train.__func__

    def counting(cls, *args, **kwargs):
        calls.append(1)
        return real(cls, *args, **kwargs)

    monkeypatch.setattr(ShapeFlow, "train", classmethod(counting))
    return calls


def test_train_flow_cache_trains_once(cache_dir, monkeypatch, template, embedded):
    calls = _count_training(monkeypatch)
    gfe = embedded["template_gfe"]
    first = stages.train_flow(template, gfe, arch=ARCH, train=TRAIN)
    files = sorted(cache_dir.glob("*.safetensors"))
    assert calls == [1] and len(files) == 1
    assert files[0] == FlowCache(cache_dir).path(flow_key(template, gfe, ARCH, TRAIN))
    second = stages.train_flow(template, gfe, arch=ARCH, train=TRAIN)
    assert calls == [1]  # read back, not retrained
    assert sorted(cache_dir.glob("*.safetensors")) == files
    z = np.random.default_rng(0).normal(size=(64, first.dim))
    np.testing.assert_array_equal(first.forward(z), second.forward(z))
    np.testing.assert_array_equal(first.inverse(z), second.inverse(z))
    assert first.meta == second.meta
    # Other settings are another flow.
    stages.train_flow(template, gfe, arch=ARCH, train=dataclasses.replace(TRAIN, steps=100))
    assert calls == [1, 1] and len(list(cache_dir.glob("*.safetensors"))) == 2


def test_train_flow_without_cache_writes_nothing(cache_dir, monkeypatch, template, embedded):
    calls = _count_training(monkeypatch)
    gfe = embedded["template_gfe"]
    stages.train_flow(template, gfe, arch=ARCH, train=TRAIN, cache=False)
    stages.train_flow(template, gfe, arch=ARCH, train=TRAIN, cache=False)
    assert calls == [1, 1]
    assert not cache_dir.exists() or not any(cache_dir.iterdir())


def test_flow_key_ignores_the_device_and_follows_the_shape(template, target, embedded):
    gfe = embedded["template_gfe"]
    key = flow_key(template, gfe, ARCH, TRAIN)
    assert key == flow_key(template, gfe, ARCH, dataclasses.replace(TRAIN, device="cpu"))
    assert key != flow_key(target, gfe, ARCH, TRAIN)
    assert key != flow_key(template, gfe, dataclasses.replace(ARCH, width=16), TRAIN)


# --- pipelines/scan_to_template.yaml -----------------------------------------------------------


@pytest.fixture(scope="module")
def faust_scan_inputs(tmp_path_factory, faust_dir) -> dict:
    """Graph inputs: a virtual scan of tr_reg_040 (PLY), tr_reg_000 and its landmarks."""
    from fusereg.shapes import load_shape

    root = tmp_path_factory.mktemp("faust_scan")
    body = load_shape(faust_dir / "tr_reg_040.off", kind="mesh")
    scanner = dataclasses.replace(PROFILES["body_scanner"], name="faust_small", width=96, height=144)
    path = save_scan(scan_mesh(body, scanner, seed=0), root / "tr_reg_040_scan.ply")
    return {"scan": path, "template": faust_dir / "tr_reg_000.off", "template_landmarks": faust_dir / "landmarks.json"}


def test_scan_to_template_pipeline_end_to_end(tmp_path, faust_scan_inputs):
    from fusereg.pipeline import load_graph, run_graph

    config = {**TINY, "cleanup": {"target_points": 8000}}
    graph = load_graph(GRAPH, config)
    assert graph.nodes["scan_flow"].params["train"] == TRAIN
    assert graph.nodes["template_flow"].params["arch"] == ARCH

    result = run_graph(graph, faust_scan_inputs, tmp_path)
    assert sorted(result.executed) == sorted(graph.nodes)
    assert (tmp_path / "report.md").is_file() and (tmp_path / "run.json").is_file()

    summary = result.value("summary")
    assert 0 < summary["mean_confidence"] <= 1
    cleaned = result.value("cleaned", "scan")
    assert isinstance(cleaned, PointCloud) and 1000 < len(cleaned.points) <= 8000 * 1.2
    corr = result.value("correspondence")
    for field in ("triangle", "barycentric", "points", "vertex", "distance", "confidence"):
        assert len(getattr(corr, field)) == len(cleaned.points), field
    assert summary["points"] == len(cleaned.points)
    report = result.value("scan_landmarks", "report")
    assert report["source"] == "detected" and 0 <= report["confidence"] <= 1
    assert result.output("colored_scan").suffix == ".ply" and result.output("picture").suffix == ".png"
    # The template's flow went to the flow cache, for the next scan's run.
    template = result.value("template")
    template_gfe = result.value("template_gfe")
    assert FlowCache().path(flow_key(template, template_gfe, ARCH, TRAIN)).is_file()

    again = run_graph(graph, faust_scan_inputs, tmp_path)
    assert again.executed == []
    assert {r.status for r in again.nodes.values()} == {"cached"}
