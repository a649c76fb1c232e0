"""Batches: shared nodes once, one folder per input, failures isolated; local pool and Dask."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

from fusereg.errors import ConfigError
from fusereg.pipeline import load_graph, parse_graph, register_stage, run_batch, run_graph
from fusereg.shapes import PointCloud, TriangleMesh

REPO = Path(__file__).resolve().parents[2]
MATCH = REPO / "pipelines" / "match_meshes.yaml"
TINY = {
    "arch": {"width": 32, "depth": 2, "n_freqs": 3, "time_freqs": 2},
    "train": {"steps": 150, "batch_size": 256, "lr": 5e-3, "pool_size": 3000, "ema": 0.99},
}


def _graph():
    graph = load_graph(MATCH, dict(TINY))
    return graph.subgraph([n for n in graph.nodes if n not in ("picture", "error_map")])


@pytest.fixture(scope="module")
def scans(tmp_path_factory, make_capsule, capsule_landmarks):
    """Eight deformed capsules (the varying sources), a target and the landmarks."""
    root = tmp_path_factory.mktemp("batch_inputs")
    for seed in range(10, 19):
        m = make_capsule(seed)
        trimesh.Trimesh(m.vertices, m.faces, process=False).export(root / f"capsule_{seed}.off")
    (root / "landmarks.json").write_text(json.dumps(capsule_landmarks.to_json()))
    sources = sorted(root.glob("capsule_1[0-7].off"))
    return sources, {"target": root / "capsule_18.off", "landmarks": root / "landmarks.json"}


def _outputs(run_dir: Path) -> dict:
    """What a user reads of one run: the map and its metrics (timings aside)."""
    corr = np.load(run_dir / "nodes" / "map" / "correspondence.npz")
    metrics = json.loads((run_dir / "nodes" / "metrics" / "metrics.json").read_text())
    return {"target_index": corr["target_index"].tolist(), "metrics": metrics}


def _assert_same(got: dict, expected: dict) -> None:
    """The same map exactly, and the same metrics to rounding: Dask's workers run BLAS on one
    thread, this process on several, and a refined map's spectral distances are sums whose order
    follows the thread count (the last bits differ; the matches do not)."""
    assert got["target_index"] == expected["target_index"]
    assert got["metrics"].keys() == expected["metrics"].keys()
    for key, value in expected["metrics"].items():
        assert got["metrics"][key] == (pytest.approx(value, rel=1e-9) if isinstance(value, float) else value), key


@pytest.fixture(scope="module")
def sequential(tmp_path_factory, scans):
    """The reference: eight plain runs, one after the other, in this process (1 torch thread)."""
    sources, fixed = scans
    root = tmp_path_factory.mktemp("sequential")
    out = {}
    for src in sources:
        run_graph(_graph(), {**fixed, "source": src}, root / src.stem, threads=1)
        out[src.stem] = _outputs(root / src.stem)
    return out


def test_shared_nodes_run_once_and_inputs_reuse_them(tmp_path, scans):
    sources, fixed = scans
    result = run_batch(_graph(), sources[:3], tmp_path, fixed=fixed, workers=1)
    assert not result.failed
    shared = json.loads(result.summary.read_text())["shared_nodes"]
    assert set(shared) == {"target_shape", "target_landmarks", "target_gfe", "target_flow"}
    for item in result.items:
        assert not set(item.executed) & set(shared)
        run = json.loads((item.out_dir / "run.json").read_text())
        assert run["nodes"]["target_flow"]["status"] == "reused"
        assert Path(run["nodes"]["target_flow"]["directory"]) == result.shared_dir / "nodes" / "target_flow"
    # A second batch over the same inputs computes nothing.
    again = run_batch(_graph(), sources[:3], tmp_path, fixed=fixed, workers=1)
    assert all(item.executed == () for item in again.items)


def test_local_processes_match_sequential_runs(tmp_path, scans, sequential):
    sources, fixed = scans
    result = run_batch(_graph(), sources, tmp_path, fixed=fixed, workers=2)
    assert not result.failed
    for item in result.items:
        assert _outputs(item.out_dir) == sequential[item.input.stem]


def test_dask_local_cluster_matches_sequential_runs(tmp_path, scans, sequential):
    distributed = pytest.importorskip("distributed")
    sources, fixed = scans
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        result = run_batch(_graph(), sources, tmp_path, fixed=fixed, scheduler=cluster.scheduler_address)
    assert len(result.items) == 8 and not result.failed
    for item in result.items:
        _assert_same(_outputs(item.out_dir), sequential[item.input.stem])


def test_one_failing_input_does_not_stop_the_others(tmp_path, scans):
    sources, fixed = scans
    broken = tmp_path / "broken.off"
    broken.write_text("OFF\n3 1 0\n0 0 0\n")  # truncated
    result = run_batch(_graph(), [sources[0], broken, sources[1]], tmp_path / "out", fixed=fixed, workers=1)
    status = {i.input.name: i.status for i in result.items}
    assert status == {sources[0].name: "ok", "broken.off": "failed", sources[1].name: "ok"}
    (failed,) = result.failed
    assert "broken.off" in failed.error
    summary = json.loads(result.summary.read_text())
    assert summary["ok"] == 2 and summary["failed"] == 1


def test_batch_argument_errors(tmp_path, scans):
    sources, fixed = scans
    with pytest.raises(ConfigError, match="no input files"):
        run_batch(_graph(), [], tmp_path, fixed=fixed)
    with pytest.raises(ConfigError, match="no graph input 'scan'"):
        run_batch(_graph(), sources, tmp_path, vary="scan", fixed=fixed)
    with pytest.raises(ConfigError, match="varies over the batch"):
        run_batch(_graph(), sources, tmp_path, fixed={**fixed, "source": sources[0]})


def test_a_bug_in_one_input_is_reported_with_its_traceback(tmp_path, scans, monkeypatch):
    from fusereg.pipeline import registry, stage_names

    stage_names()  # the built-ins first: the toy stage leaves with the copy (the registry is process-wide)
    monkeypatch.setattr(registry, "_STAGES", dict(registry._STAGES))

    def test_batch_bug(shape: TriangleMesh | PointCloud) -> TriangleMesh:
        return 1 / 0

    register_stage("test_batch_bug", test_batch_bug, "shape")
    data = {
        "inputs": {"source": {}},
        "nodes": {"load": {"stage": "load_shape", "inputs": {"path": "inputs.source"}}, "bad": {"stage": "test_batch_bug", "inputs": {"shape": "load"}}},
    }
    result = run_batch(parse_graph(data, "t.yaml"), scans[0][:1], tmp_path, workers=1)
    (item,) = result.items
    assert item.status == "failed" and "node 'bad' (stage test_batch_bug) raised ZeroDivisionError" in item.error
    assert "a bug in fusereg" in item.error and "Traceback" in item.error and "return 1 / 0" in item.error
