"""fusereg.jobs.match_demo through ``fusereg demo``: two Anny bodies, tiny training, every output written."""

import json

import numpy as np
import pytest

from fusereg.cli import main
from fusereg.shapes import load_shape

TINY = ["--set", "train.steps=50", "--set", "train.pool_size=20000"]


@pytest.mark.slow
def test_demo_writes_its_report(anny_body, tmp_path, capsys):
    out = tmp_path / "demo"
    code = main(["demo", "--match", "--out", str(out), "--seed", "1", "--cache", str(tmp_path / "cache"), "-q", *TINY])
    assert code == 0
    names = {p.name for p in out.iterdir()} - {".fusereg-outputs.json"}  # the run's claim on its folder
    bodies = {"source.ply", "target.ply", "landmarks.json"}
    assert names == bodies | {"correspondence.npz", "correspondence.png", "error.png", "summary.json", "report.md"}
    summary = json.loads((out / "summary.json").read_text())
    for key in ("fuse_mean_error", "knn_mean_error", "fuse_coverage", "knn_coverage"):
        assert 0 < summary[key] < 1, key
    assert summary["n_vertices"] == anny_body.n_vertices and summary["seed"] == 1
    assert summary["status"] == "ok" and summary["verdict"]["chirality"]["source"] > 0.5  # judged without truth
    assert summary["config"]["train"]["steps"] == 50
    assert summary["source"]["phenotype"]["gender"] < 0.3 < 0.7 < summary["target"]["phenotype"]["gender"]
    # the written bodies share Anny's topology and reload as the shapes that were matched
    src, tgt = load_shape(out / "source.ply"), load_shape(out / "target.ply")
    np.testing.assert_array_equal(src.faces, anny_body.faces)
    np.testing.assert_array_equal(tgt.faces, anny_body.faces)
    with np.load(out / "correspondence.npz") as z:
        assert z["target_index"].shape == z["knn_target_index"].shape == (anny_body.n_vertices,)
    report = (out / "report.md").read_text()
    assert "![correspondence](correspondence.png)" in report and "| fuse |" in report and "| knn |" in report
    assert "| fuse_shells |" in report and "| knn_shells |" in report
    printed = capsys.readouterr().out
    assert "fuse_mean_error:" in printed
    # as the report says, `fusereg match` on the written files finds the flows the demo cached
    args = ["match", str(out / "source.ply"), str(out / "target.ply"), "--landmarks", str(out / "landmarks.json")]
    code = main([*args, "--out", str(tmp_path / "rerun"), "--cache", str(tmp_path / "cache"), "--no-render", "-q", *TINY])
    assert code == 0
    rerun = json.loads((tmp_path / "rerun" / "summary.json").read_text())
    assert rerun["flows_cached"] == {"source": True, "target": True}
    with np.load(out / "correspondence.npz") as a, np.load(tmp_path / "rerun" / "correspondence.npz") as b:
        np.testing.assert_array_equal(a["target_index"], b["target_index"])
