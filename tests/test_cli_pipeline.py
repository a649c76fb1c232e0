"""The pipeline commands end to end: run, batch, stages, graph."""

from __future__ import annotations

import json
import logging
import subprocess
import sys
import time
from pathlib import Path

import pytest

from fusereg.cli import main
from fusereg.shapes import PointCloud, TriangleMesh

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture()
def tiny_config(tmp_path) -> Path:
    path = tmp_path / "tiny.yaml"
    path.write_text(
        "arch: {width: 32, depth: 2, n_freqs: 3, time_freqs: 2}\n"
        "train: {steps: 150, batch_size: 256, lr: 5.0e-3, pool_size: 3000, ema: 0.99}\n"
    )
    return path


def _inputs(ds: Path, source="capsule_0.off") -> list[str]:
    return ["--input", f"source={ds / source}", "--input", f"target={ds / 'capsule_1.off'}", "--input", f"landmarks={ds / 'landmarks.json'}"]


def test_run_end_to_end_then_rerun_reuses_all(tmp_path, capsule_dataset, tiny_config, capsys, caplog):
    caplog.set_level(logging.INFO, logger="fusereg")
    out = tmp_path / "out"
    argv = ["run", "match_meshes", "--config", str(tiny_config), *_inputs(capsule_dataset), "--out", str(out), "--threads", "1"]
    assert main(argv) == 0
    first = capsys.readouterr()
    assert "13 nodes, 13 computed, 0 reused" in first.out
    assert "[13/13] error_map" in caplog.text  # one line per finished node
    for name in ("report.md", "run.json", "nodes/picture/picture.png", "nodes/map/correspondence.npz", "nodes/source_flow/flow.safetensors"):
        assert (out / name).is_file(), name
    assert json.loads((out / "nodes" / "verdict" / "verdict.json").read_text())["status"] == "ok"  # the map judged without truth

    assert main(argv + ["--set", "metrics.within=0.02"]) == 0
    second = capsys.readouterr()
    assert "1 computed, 12 reused" in second.out
    assert json.loads((out / "run.json").read_text())["executed"] == ["metrics"]


def test_quiet_rerun_prints_only_the_summary_and_is_fast(tmp_path, capsule_dataset, tiny_config):
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "fusereg.cli", "run", str(REPO / "pipelines" / "match_meshes.yaml"), "--config", str(tiny_config)]
    cmd += _inputs(capsule_dataset) + ["--out", str(out), "--threads", "1", "--set", "picture.title=x"]
    subprocess.run(cmd, check=True, capture_output=True)
    t0 = time.perf_counter()
    proc = subprocess.run(cmd + ["--quiet"], check=True, capture_output=True, text=True)
    elapsed = time.perf_counter() - t0
    assert "0 computed, 13 reused" in proc.stdout
    assert proc.stderr == ""
    assert elapsed < 2.0, f"unchanged rerun took {elapsed:.2f} s (process start included)"


def test_run_errors_exit_2_with_the_file_and_key(tmp_path, capsule_dataset, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("train: {steps: lots}\n")
    assert main(["run", "match_meshes", "--config", str(bad), *_inputs(capsule_dataset), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and "train.steps" in err
    assert not (tmp_path / "o").exists()

    assert main(["run", "match_meshes", "--set", "no_such_node_or_param=1", *_inputs(capsule_dataset), "--out", str(tmp_path / "o")]) == 2
    assert "no_such_node_or_param" in capsys.readouterr().err
    assert main(["run", "match_meshes", "--input", "source", "--out", str(tmp_path / "o")]) == 2
    assert "NAME=PATH" in capsys.readouterr().err


def test_batch_reports_each_input(tmp_path, capsule_dataset, tiny_config, capsys):
    scans = tmp_path / "scans"
    scans.mkdir()
    for name in ("capsule_0.off", "capsule_2.off"):
        (scans / name).write_bytes((capsule_dataset / name).read_bytes())
    (scans / "empty.off").write_text("")
    argv = ["batch", "match_meshes", "--config", str(tiny_config), "--set", "picture.title=x", "--inputs", str(scans / "*.off")]
    argv += ["--input", f"target={capsule_dataset / 'capsule_1.off'}", "--input", f"landmarks={capsule_dataset / 'landmarks.json'}"]
    argv += ["--out", str(tmp_path / "out"), "--workers", "1"]
    assert main(argv) == 1  # one input failed
    captured = capsys.readouterr()
    assert "3 inputs, 2 ok, 1 failed" in captured.out
    assert "FAILED" in captured.err and "empty.off" in captured.err and "empty" in captured.err
    summary = json.loads((tmp_path / "out" / "batch.json").read_text())
    assert [i["status"] for i in summary["items"]] == ["ok", "ok", "failed"]
    assert (tmp_path / "out" / "capsule_0" / "report.md").is_file()


def test_stages_lists_parameters(capsys):
    assert main(["stages"]) == 0
    out = capsys.readouterr().out
    for text in ("train_flow:", "param train: TrainConfig(steps=2000", "in   gfe: GeodesicEmbedding", "match:", "param method: one of fuse|fuse_anchor|knn|ot = 'fuse'"):
        assert text in out


def test_graph_prints_the_wiring(capsys):
    assert main(["graph", "match_meshes", "--set", "map.method=knn", "--verbose"]) == 0
    out = capsys.readouterr().out
    assert "map = match(source_gfe <- source_gfe.gfe" in out
    assert "method = 'knn'" in out
    assert "input truth (optional)" in out


def test_picked_positions_become_a_landmarks_file(tmp_path):
    import numpy as np

    from fusereg.errors import LandmarkError
    from fusereg.landmarks.format import load_landmarks
    from fusereg.landmarks.picking import picks_to_table

    pts = np.random.default_rng(0).normal(size=(100, 3))
    table = picks_to_table(pts[[3, 10, 20, 30, 40]] + 1e-3)
    path = tmp_path / "lm.json"
    path.write_text(json.dumps(table))
    lm = load_landmarks(path, pts)
    assert lm.indices.tolist() == [3, 10, 20, 30, 40]  # snapped to the nearest points
    with pytest.raises(LandmarkError, match="picked 2 points, need 5"):
        picks_to_table(pts[:2])


# --- errors: what a user sees ---------------------------------------------------------------------


def test_unknown_graph_name_lists_the_shipped_graphs(tmp_path, capsys):
    for argv in (["run", "nonexistent_graph", "--out", str(tmp_path / "o")], ["graph", "nonexistent_graph"]):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert "nonexistent_graph: no such graph file" in err
        for shipped in ("match_meshes", "scan_to_body", "scan_to_template"):
            assert shipped in err
    assert not (tmp_path / "o").exists()


def test_bad_node_name_names_the_graph_file(tmp_path, capsys):
    path = tmp_path / "escape.yaml"
    path.write_text("inputs: {source: {}}\nnodes:\n  ../up: {stage: load_shape, inputs: {path: inputs.source}}\n")
    assert main(["graph", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"fusereg: error: {path}: nodes: node name '../up' is not allowed") and "Traceback" not in err


@pytest.fixture()
def failing_graph(tmp_path, monkeypatch, capsule_dataset):
    """A two-node graph whose second node raises what the test asks for; its --input and file."""
    from fusereg.errors import LandmarkError
    from fusereg.pipeline import register_stage, registry, stage_names

    stage_names()  # the built-ins first, so the copy holds them
    monkeypatch.setattr(registry, "_STAGES", dict(registry._STAGES))
    raised = {"bug": ZeroDivisionError("division by zero"), "bad_input": LandmarkError("lm.json: no head_top")}

    def make(kind):
        def test_fails(shape: TriangleMesh | PointCloud) -> TriangleMesh:
            raise raised[kind]

        register_stage(f"test_fails_{kind}", test_fails, "shape")
        path = tmp_path / f"{kind}.yaml"
        path.write_text(
            "inputs: {source: {}}\nnodes:\n  load: {stage: load_shape, inputs: {path: inputs.source}}\n"
            f"  broken: {{stage: test_fails_{kind}, inputs: {{shape: load}}}}\n"
        )
        return ["run", str(path), "--input", f"source={capsule_dataset / 'capsule_0.off'}", "--out", str(tmp_path / kind)]

    return make


def test_a_bug_in_a_stage_shows_its_traceback(failing_graph, capsys):
    assert main(failing_graph("bug")) == 1
    err = capsys.readouterr().err
    assert "Traceback" in err and "raise raised[kind]" in err  # the stage's own frame
    assert "fusereg: internal error: node 'broken' (stage test_fails_bug) raised ZeroDivisionError: division by zero" in err
    assert "a bug in fusereg" in err


def test_bad_input_in_a_stage_is_one_line_and_its_traceback_with_verbose(failing_graph, capsys):
    argv = failing_graph("bad_input")
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.strip() == "fusereg: error: node 'broken' (stage test_fails_bad_input): lm.json: no head_top"
    assert main([*argv, "-v"]) == 2
    err = capsys.readouterr().err
    assert "Traceback" in err and err.rstrip().endswith("fusereg: error: node 'broken' (stage test_fails_bad_input): lm.json: no head_top")


def test_a_missing_landmark_in_run_names_the_users_file(tmp_path, capsule_dataset, tiny_config, capsys):
    table = json.loads((capsule_dataset / "landmarks.json").read_text())
    name = table["order"][-1] if "order" in table else list(table["landmarks"])[-1]
    del table["landmarks"][name]
    table.pop("order", None)
    short = tmp_path / "short.json"
    short.write_text(json.dumps(table))
    argv = ["run", "match_meshes", "--config", str(tiny_config), *_inputs(capsule_dataset)[:4], "--input", f"landmarks={short}"]
    assert main(argv + ["--out", str(tmp_path / "o"), "--threads", "1"]) == 2
    err = capsys.readouterr().err
    assert f"{short}: missing landmarks ['{name}']" in err, err
