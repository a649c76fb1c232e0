"""The scan benchmark end to end on a FAUST subset (tiny flows), and its summary keys."""

from __future__ import annotations

import json

import pytest

from fusereg.bench.scans import ScanBenchOptions, format_scan_table, run_scan_benchmark
from fusereg.dataset import load_dataset
from fusereg.errors import ConfigError
from fusereg.flow import ArchConfig, TrainConfig
from fusereg.fuse import FuseConfig

SUMMARY_KEYS = (
    "scanner_fuse_eucl",
    "scanner_knn_eucl",
    "depth0_fuse_eucl",
    "depth0_knn_eucl",
    "depth90_fuse_eucl",
    "depth90_fuse_over_knn",
    "depth90_landmarks_failed",
    "landmarks_within_5cm",
    "left_right_correct",
    "scan_total_s",
)


@pytest.fixture(scope="module")
def small_result(faust_dir):
    config = FuseConfig(arch=ArchConfig(width=32, depth=2, n_freqs=3, time_freqs=2), train=TrainConfig(steps=150, batch_size=256, pool_size=5000))
    opts = ScanBenchOptions(max_shapes=2, large_scan=False, finetune_steps=50, angles=(0.0, 90.0))
    return run_scan_benchmark(load_dataset(faust_dir), faust_dir / "tr_reg_000.off", config, opts=opts, show_progress=False)


@pytest.mark.slow
def test_summary_has_every_figure(small_result):
    s = small_result["summary"]
    for key in SUMMARY_KEYS:
        assert key in s
    assert s["scans"] == 6  # 2 shapes x (the body scanner, the depth camera from the front and the side)
    assert {r["tag"] for r in small_result["scans"]} == {"scanner", "depth0", "depth90"}
    assert 0 <= s["fuse_pass_share"] <= 1 and 0 <= s["knn_pass_share"] <= 1
    ok = [r for r in small_result["scans"] if r["status"] == "ok"]
    assert ok, "no scan got through landmark detection"
    for r in ok:
        assert r["fuse"]["eucl"] > 0 and r["knn"]["eucl"] > 0
        assert r["fuse"]["verdict"]["status"] in ("ok", "failed")  # every map judged without truth
        assert len(r["landmarks"]["errors_m"]) == 5
        assert r["timings_s"]["total"] > 0
    json.dumps(small_result)  # the results file is plain JSON
    table = format_scan_table(small_result)
    assert "scanner" in table and "depth90" in table


@pytest.mark.slow
def test_the_template_scanned_maps_close_to_itself(small_result):
    """The template's own body-scanner scan: every point should land near its true place."""
    (rec,) = [r for r in small_result["scans"] if r["shape"] == "tr_reg_000" and r["profile"] == "body_scanner"]
    assert rec["status"] == "ok"
    assert rec["knn"]["eucl"] < 0.06
    assert rec["landmarks"]["left_right_correct"]


def test_options_are_checked():
    with pytest.raises(ConfigError, match="profiles"):
        ScanBenchOptions(profiles=("lidar",))
    with pytest.raises(ConfigError, match="methods"):
        ScanBenchOptions(methods=("ot",))
    with pytest.raises(ConfigError, match="angles"):
        ScanBenchOptions(angles=())


def test_meshes_of_another_connectivity_are_refused(tmp_path, faust_dir, capsule_dataset):
    with pytest.raises(ConfigError, match="connectivity"):
        run_scan_benchmark(load_dataset(capsule_dataset), faust_dir / "tr_reg_000.off", opts=ScanBenchOptions(max_shapes=1, large_scan=False))


def test_finetune_options_are_checked():
    with pytest.raises(ConfigError, match="finetune"):
        ScanBenchOptions(finetune_steps=-1)
