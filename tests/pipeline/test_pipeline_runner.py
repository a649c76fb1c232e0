"""Running graphs: caching, invalidation, atomic node folders, resume after a kill, the report."""

from __future__ import annotations

import fcntl
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from fusereg.errors import ConfigError, FuseregError
from fusereg.flow.shape_flow import ShapeFlow
from fusereg.pipeline import (
    NodeError,
    load_graph,
    parse_graph,
    register_stage,
    run_graph,
)
from fusereg.shapes import PointCloud, TriangleMesh, load_shape

REPO = Path(__file__).resolve().parents[2]
MATCH = REPO / "pipelines" / "match_meshes.yaml"
TINY = {
    "arch": {"width": 32, "depth": 2, "n_freqs": 3, "time_freqs": 2},
    "train": {"steps": 200, "batch_size": 256, "lr": 5e-3, "pool_size": 4000, "ema": 0.99},
}

def _graph(overrides=(), pictures: bool = False):
    """match_meshes with tiny flows; without its two pictures unless asked (seconds faster)."""
    graph = load_graph(MATCH, dict(TINY), list(overrides))
    if not pictures:
        graph = graph.subgraph([n for n in graph.nodes if n not in ("picture", "error_map")])
    return graph


@pytest.fixture()
def inputs(capsule_dataset):
    return {
        "source": capsule_dataset / "capsule_0.off",
        "target": capsule_dataset / "capsule_1.off",
        "landmarks": capsule_dataset / "landmarks.json",
    }


def test_first_run_computes_every_node_and_writes_manifests(tmp_path, inputs):
    result = run_graph(_graph(), inputs, tmp_path)
    assert result.executed == list(_graph().nodes)
    for name, node in result.nodes.items():
        manifest = json.loads((tmp_path / "nodes" / name / "manifest.json").read_text())
        assert manifest["key"] == node.key and manifest["stage"] == node.stage
        assert set(manifest["outputs"]) == set(node.outputs)
        assert manifest["fusereg"] and manifest["seconds"] >= 0
    # Graph inputs are recorded by content hash.
    assert len(result.nodes["source_shape"].key) == 64
    run = json.loads((tmp_path / "run.json").read_text())
    assert run["executed"] == result.executed and "versions" in run
    metrics = json.loads(result.output("metrics").read_text())
    assert metrics["method"] == "fuse_shells" and 0 < metrics["coverage"] <= 1  # the graph refines its map
    assert metrics["euclidean_mean"] < 0.2  # same connectivity: truth is the shared index


def test_rerun_unchanged_reuses_everything_quickly(tmp_path, inputs):
    graph = _graph()
    run_graph(graph, inputs, tmp_path)
    t0 = time.perf_counter()
    again = run_graph(graph, inputs, tmp_path)
    assert again.executed == []
    assert {r.status for r in again.nodes.values()} == {"cached"}
    assert time.perf_counter() - t0 < 2.0


def test_changing_a_metric_parameter_reruns_only_that_node(tmp_path, inputs):
    run_graph(_graph(), inputs, tmp_path)
    changed = run_graph(_graph(["metrics.within=0.1"]), inputs, tmp_path)
    assert changed.executed == ["metrics"]
    assert json.loads(changed.output("metrics").read_text())["within"] == 0.1


def test_changing_a_flow_parameter_reruns_it_and_its_dependents(tmp_path, inputs):
    run_graph(_graph(), inputs, tmp_path)
    changed = run_graph(_graph(["target_flow.train.steps=150"]), inputs, tmp_path)
    assert changed.executed == ["target_flow", "map", "verdict", "metrics"]


def test_changing_an_input_file_reruns_what_reads_it(tmp_path, inputs, capsule_dataset):
    run_graph(_graph(), inputs, tmp_path)
    other = dict(inputs, source=capsule_dataset / "capsule_2.off")
    changed = run_graph(_graph(), other, tmp_path)
    assert "target_flow" not in changed.executed and "target_gfe" not in changed.executed
    assert {"source_shape", "source_gfe", "source_flow", "map", "metrics"} <= set(changed.executed)


def test_same_settings_same_outputs(tmp_path, inputs):
    a = run_graph(_graph(), inputs, tmp_path / "a")
    b = run_graph(_graph(), inputs, tmp_path / "b")
    for node in ("source_shape", "source_gfe", "metrics"):
        assert a.nodes[node].hashes == b.nodes[node].hashes
    ia = np.load(a.output("map"))["target_index"]
    ib = np.load(b.output("map"))["target_index"]
    np.testing.assert_array_equal(ia, ib)


def test_corrupted_output_is_detected_and_recomputed(tmp_path, inputs):
    first = run_graph(_graph(), inputs, tmp_path)
    flow_file = first.output("target_flow")
    flow_file.write_bytes(flow_file.read_bytes()[:100])  # truncated behind our back
    again = run_graph(_graph(), inputs, tmp_path)
    assert "target_flow" in again.executed
    assert isinstance(again.value("target_flow"), ShapeFlow)  # readable again


def test_leftover_partial_folders_are_removed(tmp_path, inputs):
    run_graph(_graph(), inputs, tmp_path)
    junk = tmp_path / "nodes" / ".tmp-map-99999"
    junk.mkdir()
    (junk / "correspondence.npz").write_bytes(b"half")
    shutil.rmtree(tmp_path / "nodes" / "metrics")
    again = run_graph(_graph(), inputs, tmp_path)
    assert again.executed == ["metrics"]
    assert not junk.exists()


def test_failing_stage_names_the_node_and_keeps_finished_ones(tmp_path, inputs, capsule_dataset):
    bad = tmp_path / "bad_landmarks.json"
    bad.write_text(json.dumps({"landmarks": {"head_top": 0}}))  # four landmarks missing
    with pytest.raises(NodeError, match="source_gfe"):
        run_graph(_graph(), dict(inputs, landmarks=bad), tmp_path / "out")
    assert (tmp_path / "out" / "nodes" / "source_shape" / "manifest.json").is_file()
    assert not (tmp_path / "out" / "nodes" / "source_gfe").exists()


def test_bad_inputs_fail_before_any_work(tmp_path, inputs):
    with pytest.raises(ConfigError, match="missing input"):
        run_graph(_graph(), {k: v for k, v in inputs.items() if k != "target"}, tmp_path)
    with pytest.raises(ConfigError, match="unknown input"):
        run_graph(_graph(), dict(inputs, nonsense=inputs["source"]), tmp_path)
    with pytest.raises(FileNotFoundError, match="input target"):
        run_graph(_graph(), dict(inputs, target=tmp_path / "nope.off"), tmp_path)
    assert not (tmp_path / "nodes").exists()


def test_a_folder_in_use_is_refused(tmp_path, inputs):
    tmp_path.mkdir(exist_ok=True)
    with open(tmp_path / ".lock", "w") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        code = "import sys; from fusereg.pipeline.runner import _locked\nwith _locked(__import__('pathlib').Path(sys.argv[1])): pass"
        proc = subprocess.run([sys.executable, "-c", code, str(tmp_path)], capture_output=True, text=True)
    assert proc.returncode != 0 and "another fusereg run" in proc.stderr


def test_reuse_reads_valid_nodes_from_another_folder(tmp_path, inputs):
    shared = run_graph(_graph(), inputs, tmp_path / "shared")
    other = run_graph(_graph(), inputs, tmp_path / "mine", reuse=(tmp_path / "shared",))
    assert other.executed == []
    assert {r.status for r in other.nodes.values()} == {"reused"}
    assert other.nodes["target_flow"].directory == shared.nodes["target_flow"].directory


def test_report_shows_metrics_and_pictures(tmp_path, inputs):
    result = run_graph(_graph(pictures=True), inputs, tmp_path)
    report = (tmp_path / "report.md").read_text()
    assert "| coverage |" in report and "euclidean_mean" in report
    for node in ("picture", "error_map"):
        png = result.output(node)
        assert png.read_bytes().startswith(b"\x89PNG")
        assert f"]({png.relative_to(tmp_path).as_posix()})" in report


def test_outputs_are_only_what_a_stage_declares(tmp_path, inputs):
    def test_wrong_output(shape: TriangleMesh | PointCloud) -> TriangleMesh:
        return "not a mesh"  # type: ignore[return-value]

    register_stage("test_wrong_output", test_wrong_output, "shape")
    data = {
        "inputs": {"source": {}},
        "nodes": {"load": {"stage": "load_shape", "inputs": {"path": "inputs.source"}}, "bad": {"stage": "test_wrong_output", "inputs": {"shape": "load"}}},
    }
    with pytest.raises(NodeError, match="output 'shape' is a str"):
        run_graph(parse_graph(data, "t.yaml"), {"source": inputs["source"]}, tmp_path)
    assert not (tmp_path / "nodes" / "bad").exists()


def test_a_run_hands_back_typed_values_and_exports_files(tmp_path, inputs):
    def test_split(shape: TriangleMesh | PointCloud) -> tuple[TriangleMesh | PointCloud, dict]:
        return shape, {"points": len(shape.points)}

    register_stage("test_split", test_split, ("shape", "info"))
    data = {
        "inputs": {"source": {}},
        "nodes": {"load": {"stage": "load_shape", "inputs": {"path": "inputs.source"}}, "split": {"stage": "test_split", "inputs": {"shape": "load"}}},
    }
    graph = parse_graph(data, "t.yaml")
    result = run_graph(graph, {"source": inputs["source"]}, tmp_path / "run")
    mesh = result.value("load")  # one output: no name needed
    assert isinstance(mesh, TriangleMesh) and result.value("load") is mesh  # read once per result
    np.testing.assert_array_equal(mesh.vertices, load_shape(inputs["source"]).vertices)
    assert result.value("split", "info") == {"points": len(mesh.points)}
    for node, output, message in (("split", None, r"outputs \['shape', 'info'\]; name one"), ("nope", None, "no node 'nope'"), ("split", "x", "no output 'x'")):
        with pytest.raises(ValueError, match=message):
            result.value(node, output)
    # A cached rerun gives the very same values, read from the same files.
    again = run_graph(graph, {"source": inputs["source"]}, tmp_path / "run")
    assert again.executed == [] and again.value("split", "info") == result.value("split", "info")
    np.testing.assert_array_equal(again.value("split", "shape").vertices, mesh.vertices)
    # export copies a node's file under a name of the caller's choosing.
    path = result.export("split", tmp_path / "out" / "info.json", "info")
    assert path == tmp_path / "out" / "info.json" and path.read_bytes() == result.output("split", "info").read_bytes()
    with pytest.raises(ValueError, match="name one"):
        result.export("split", tmp_path / "out" / "x")


def test_input_types_are_checked_when_the_node_runs(tmp_path, inputs):
    def test_mesh_only(shape: TriangleMesh) -> TriangleMesh:
        return shape

    register_stage("test_mesh_only", test_mesh_only, "shape")
    cloud = tmp_path / "cloud.npy"
    np.save(cloud, np.random.default_rng(0).normal(size=(50, 3)))
    data = {
        "inputs": {"source": {}},
        "nodes": {"load": {"stage": "load_shape", "inputs": {"path": "inputs.source"}}, "mesh": {"stage": "test_mesh_only", "inputs": {"shape": "load"}}},
    }
    graph = parse_graph(data, "t.yaml")  # mesh-or-cloud into mesh-only: fine until a cloud arrives
    assert run_graph(graph, {"source": inputs["source"]}, tmp_path / "a").executed == ["load", "mesh"]
    with pytest.raises(NodeError, match="input 'shape' is a PointCloud"):
        run_graph(graph, {"source": cloud}, tmp_path / "b")


def test_killed_run_resumes_from_the_last_finished_node(tmp_path, inputs):
    """A run killed (SIGKILL) inside a long node resumes with every finished node reused."""
    out = tmp_path / "out"
    config = tmp_path / "tiny.json"
    config.write_text(json.dumps(TINY))
    cmd = [sys.executable, "-m", "fusereg.cli", "run", str(MATCH), "--config", str(config), "-q"]
    cmd += [f"--input={k}={v}" for k, v in inputs.items()] + ["--out", str(out), "--threads", "1"]
    # target_flow trains long enough to be killed midway.
    proc = subprocess.Popen(cmd + ["--set", "target_flow.train.steps=100000"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.time() + 120
        while not (out / "nodes" / "source_flow" / "manifest.json").is_file():
            assert proc.poll() is None, proc.stderr.read().decode()
            assert time.time() < deadline, "source_flow never finished"
            time.sleep(0.2)
        time.sleep(1.0)  # inside target_flow by now
        assert proc.poll() is None
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert not (out / "nodes" / "target_flow").exists()
    finished = sorted(p.name for p in (out / "nodes").iterdir() if (p / "manifest.json").is_file())
    assert "source_flow" in finished and "map" not in finished

    # Resume with the same settings, but stop target_flow sooner (only its key changes).
    resumed = run_graph(_graph(), inputs, out)
    assert not set(finished) & set(resumed.executed)  # everything finished before the kill is reused
    assert resumed.executed[:2] == ["target_flow", "map"]
    assert not [p for p in (out / "nodes").iterdir() if p.name.startswith(".")]


def test_nothing_half_written_when_a_stage_raises(tmp_path, inputs):
    def test_raises(shape: TriangleMesh | PointCloud) -> TriangleMesh:
        raise FuseregError(f"{shape.name}: refused")

    register_stage("test_raises", test_raises, "shape")
    data = {
        "inputs": {"source": {}},
        "nodes": {"load": {"stage": "load_shape", "inputs": {"path": "inputs.source"}}, "bad": {"stage": "test_raises", "inputs": {"shape": "load"}}},
    }
    with pytest.raises(NodeError, match=r"node 'bad' \(stage test_raises\): capsule_0: refused"):
        run_graph(parse_graph(data, "t.yaml"), {"source": inputs["source"]}, tmp_path)
    assert (tmp_path / "nodes" / "load" / "manifest.json").is_file()
    assert not (tmp_path / "nodes" / "bad").exists()
    assert not [p for p in (tmp_path / "nodes").iterdir() if p.name.startswith(".")]


def test_a_bug_in_a_stage_is_not_reported_as_bad_input(tmp_path, inputs):
    from fusereg.pipeline import NodeBug

    def test_buggy(shape: TriangleMesh | PointCloud) -> TriangleMesh:
        return {}["missing"]

    register_stage("test_buggy", test_buggy, "shape")
    data = {
        "inputs": {"source": {}},
        "nodes": {"load": {"stage": "load_shape", "inputs": {"path": "inputs.source"}}, "bad": {"stage": "test_buggy", "inputs": {"shape": "load"}}},
    }
    with pytest.raises(NodeBug, match=r"node 'bad' \(stage test_buggy\) raised KeyError: 'missing'") as exc:
        run_graph(parse_graph(data, "t.yaml"), {"source": inputs["source"]}, tmp_path)
    assert not isinstance(exc.value, FuseregError) and isinstance(exc.value.__cause__, KeyError)
    assert not (tmp_path / "nodes" / "bad").exists()


def test_an_out_dir_that_is_a_file_is_refused_before_any_work(tmp_path, inputs):
    out = tmp_path / "out"
    out.write_text("")
    with pytest.raises(FuseregError, match=f"output folder {out} is an existing file, not a folder"):
        run_graph(_graph(), inputs, out)
    with pytest.raises(FuseregError, match=f"output folder {out / 'sub'}: {out} is an existing file"):
        run_graph(_graph(), inputs, out / "sub")


def test_branches_run_in_worker_processes_with_the_same_results(tmp_path, inputs):
    one = run_graph(_graph(), inputs, tmp_path / "one")
    two = run_graph(_graph(), inputs, tmp_path / "two", branches=2)
    assert list(two.nodes) == list(one.nodes) and two.executed == list(one.nodes)
    for node in ("source_shape", "target_shape", "source_gfe", "target_gfe"):
        assert two.nodes[node].hashes == one.nodes[node].hashes
    assert two.nodes["source_flow"].key == one.nodes["source_flow"].key  # same inputs, same settings
    a, b = np.load(one.output("map"))["target_index"], np.load(two.output("map"))["target_index"]
    assert (a == b).mean() > 0.95  # flows trained with other thread counts round differently
    assert run_graph(_graph(), inputs, tmp_path / "two", branches=2).executed == []


def test_a_failing_branch_names_its_node(tmp_path, inputs, capsule_dataset):
    bad = tmp_path / "bad_landmarks.json"
    bad.write_text(json.dumps({"landmarks": {"head_top": 0}}))
    with pytest.raises(NodeError, match="source_gfe|target_gfe"):
        run_graph(_graph(), dict(inputs, landmarks=bad), tmp_path / "out", branches=2)
    assert (tmp_path / "out" / "nodes" / "source_shape" / "manifest.json").is_file()
