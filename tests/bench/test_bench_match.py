"""fusereg.bench.match: FUSE and the baselines on every pair of a small dataset."""

import dataclasses
import json
import shutil

import numpy as np
import pytest

from fusereg.bench.match import METHODS, BenchOptions, format_table, run_match_benchmark
from fusereg.dataset import load_dataset
from fusereg.flow.cache import FlowCache

METRICS = ("eucl", "geod", "coverage", "dirichlet", "map_s")


@pytest.fixture(scope="module")
def bench_config(tiny_fuse_config):
    return dataclasses.replace(tiny_fuse_config, train=dataclasses.replace(tiny_fuse_config.train, steps=100))


@pytest.fixture(scope="module")
def bench_cache(tmp_path_factory):
    return FlowCache(tmp_path_factory.mktemp("bench_flows"))


@pytest.fixture(scope="module")
def result(capsule_dataset, bench_config, bench_cache):
    return run_match_benchmark(load_dataset(capsule_dataset), bench_config, BenchOptions(), bench_cache, show_progress=False)


def test_result_layout(result, capsule_dataset, bench_config):
    assert result["dataset"] == str(capsule_dataset)
    assert result["config"] == bench_config.to_dict()
    assert tuple(result["options"]["methods"]) == METHODS
    assert {"fusereg", "torch", "numpy", "scipy", "python"} <= set(result["versions"])
    assert set(result["shapes"]) == {"capsule_0", "capsule_1", "capsule_2"}
    for info in result["shapes"].values():
        assert info["points"] == 578 and info["gfe_scale"] > 0 and not info["cached"]
    json.dumps(result)  # plain data throughout


def test_every_pair_and_method_is_scored(result):
    rows = result["pairs"]
    expected = [("capsule_0", "capsule_1"), ("capsule_0", "capsule_2"), ("capsule_1", "capsule_2")]
    assert [(r["source"], r["target"]) for r in rows] == expected
    for row in rows:
        for m in METHODS:
            for k in METRICS:
                assert f"{m}_{k}" in row, (m, k)
            assert 0 <= row[f"{m}_eucl"] < 0.1  # same-index ground truth on gently deformed capsules
            assert 0 <= row[f"{m}_geod"] < 0.1
            assert 0 < row[f"{m}_coverage"] <= 1
            assert 0 < row[f"{m}_dirichlet"] < 10 and row[f"{m}_map_s"] >= 0


def test_scores_are_the_metrics_of_the_maps(result, capsule_dataset, bench_config, bench_cache):
    from fusereg.correspondence.maps import match_knn
    from fusereg.correspondence.metrics import coverage, dirichlet_energy, euclidean_errors
    from fusereg.fuse import embed_shape

    ds = load_dataset(capsule_dataset)
    (src, src_lm), (tgt, tgt_lm) = ds.load("capsule_0"), ds.load("capsule_2")
    a = embed_shape(src, src_lm, bench_config, bench_cache, show_progress=False)
    b = embed_shape(tgt, tgt_lm, bench_config, bench_cache, show_progress=False)
    pred = match_knn(a.embedded, b.embedded).target_index
    row = result["pairs"][1]
    assert (row["source"], row["target"]) == ("capsule_0", "capsule_2")
    assert row["knn_eucl"] == pytest.approx(euclidean_errors(pred, np.arange(578), tgt.points).mean())
    assert row["knn_coverage"] == pytest.approx(coverage(pred, 578))
    assert row["knn_dirichlet"] == pytest.approx(dirichlet_energy(pred, src, tgt.points))


def test_summary_is_the_mean_over_pairs(result):
    s, rows = result["summary"], result["pairs"]
    for m in METHODS:
        for k in ("eucl", "geod", "coverage", "dirichlet"):
            assert s[f"{m}_{k}"] == pytest.approx(np.mean([r[f"{m}_{k}"] for r in rows]))
    assert s["pairs"] == 3 and s["shapes"] == 3 and s["flows_cached"] == 0
    assert s["train_s_per_shape"] > 0 and s["geodesics_s_per_shape"] > 0
    assert s["map_s_per_pair"] == pytest.approx(np.median([r["fuse_map_s"] for r in rows]))
    assert s["fuse_over_knn"] == pytest.approx(s["fuse_eucl"] / s["knn_eucl"])


def test_second_run_reuses_the_cached_flows(result, capsule_dataset, bench_config, bench_cache):
    opts = BenchOptions(methods=("fuse",))
    again = run_match_benchmark(load_dataset(capsule_dataset), bench_config, opts, bench_cache, show_progress=False)
    assert again["summary"]["flows_cached"] == 3
    assert again["summary"]["train_s_per_shape"] is None
    assert all(info["cached"] and info["train_s"] == 0 for info in again["shapes"].values())
    # same flows, same maps
    for a, b in zip(result["pairs"], again["pairs"]):
        assert a["fuse_eucl"] == b["fuse_eucl"]


def test_format_table(result):
    text = format_table(result)
    lines = text.splitlines()
    assert lines[0].split() == ["method", "eucl", "geod", "coverage", "dirichlet", "map_s", "pass_share"]
    for m, line in zip(METHODS, lines[1:]):
        cells = line.split()
        assert cells[0] == m
        assert float(cells[1]) == pytest.approx(result["summary"][f"{m}_eucl"], abs=1e-4)
        # Every row carries the map's verdict; the summary the share that passed.
        shares = [r[f"{m}_verdict"]["status"] == "ok" for r in result["pairs"]]
        assert float(cells[6]) == pytest.approx(np.mean(shares), abs=1e-4) == result["summary"][f"{m}_pass_share"]
    assert "pairs 3, shapes 3 (0 flows cached)" in text
    assert "fuse / knn Euclidean error" in text and "fuse_zoomout_gfe / knn_zoomout_gfe Euclidean error" in text


def test_pair_subset_methods_and_no_geodesics(capsule_dataset, bench_config, bench_cache):
    opts = BenchOptions(pairs=2, seed=5, methods=("knn",), geodesic=False)
    a = run_match_benchmark(load_dataset(capsule_dataset), bench_config, opts, bench_cache, show_progress=False)
    b = run_match_benchmark(load_dataset(capsule_dataset), bench_config, opts, bench_cache, show_progress=False)
    pairs = [(r["source"], r["target"]) for r in a["pairs"]]
    assert len(pairs) == 2 and pairs == [(r["source"], r["target"]) for r in b["pairs"]]
    assert all("knn_geod" not in r and "fuse_eucl" not in r for r in a["pairs"])
    s = a["summary"]
    assert s["knn_geod"] is None and s["map_s_per_pair"] is None and "fuse_over_knn" not in s
    assert "fuse_eucl" not in s
    table = format_table(a)
    assert table.splitlines()[1].split()[:3] == ["knn", f"{s['knn_eucl']:.4f}", "-"]


def test_ground_truth_files_and_unknown_points(capsule_dataset, bench_config, bench_cache, tmp_path):
    root = tmp_path / "ds"
    shutil.copytree(capsule_dataset, root)
    (root / "gt").mkdir()
    gt = np.arange(578)
    gt[::2] = -1  # half unknown
    np.save(root / "gt" / "capsule_0__capsule_1.npy", gt)
    opts = BenchOptions(methods=("knn",), geodesic=False)
    out = run_match_benchmark(load_dataset(root), bench_config, opts, bench_cache, show_progress=False)
    assert out["pairs"][0]["knn_eucl"] < 0.1
    # a wrong ground truth shows up as a large error
    np.save(root / "gt" / "capsule_0__capsule_1.npy", np.roll(np.arange(578), 289))
    wrong = run_match_benchmark(load_dataset(root), bench_config, opts, bench_cache, show_progress=False)
    assert wrong["pairs"][0]["knn_eucl"] > 3 * out["pairs"][0]["knn_eucl"]


def test_refined_methods_beat_their_start_and_are_reported_against_refined_knn(result):
    s = result["summary"]
    assert {"fuse_zoomout", "fuse_zoomout_gfe", "knn_zoomout", "knn_zoomout_gfe", "ot_zoomout"} <= set(result["options"]["methods"])
    for start in ("fuse", "knn"):
        for ref in ("zoomout", "zoomout_gfe"):
            assert s[f"{start}_{ref}_eucl"] < s[f"{start}_eucl"]
            assert s[f"{start}_{ref}_map_s"] > s[f"{start}_map_s"]  # the start's time plus the refinement's
    assert s["fuse_zoomout_over_knn_zoomout"] == pytest.approx(s["fuse_zoomout_eucl"] / s["knn_zoomout_eucl"])
    # Bases are per shape, cached beside the flows (another test may have computed these).
    computed = [info["basis_s"] for info in result["shapes"].values() if info["basis_s"] > 0]
    assert s["bases_cached"] + len(computed) == 3
    assert s["basis_s_per_shape"] == (pytest.approx(float(np.median(computed))) if computed else None)


def test_default_methods_are_those_that_fit_the_data():
    from fusereg.bench.match import resolve_methods
    from fusereg.correspondence.maps import OT_MAX_POINTS

    assert resolve_methods(None, 100) == METHODS
    big = resolve_methods(None, OT_MAX_POINTS + 1)
    assert "ot" not in big and "ot_zoomout" not in big and "fuse_zoomout_gfe" in big
    with pytest.raises(ValueError, match="dense OT limit"):
        resolve_methods(("fuse", "ot_zoomout"), OT_MAX_POINTS + 1)
    assert resolve_methods(("knn", "knn", "fuse_zoomout"), 100) == ("knn", "fuse_zoomout")


def test_unknown_methods(capsule_dataset, bench_config):
    with pytest.raises(ValueError, match=r"unknown methods \['fmap'\]; allowed: fuse, fuse_anchor, knn, ot, fuse_zoomout, "):
        run_match_benchmark(load_dataset(capsule_dataset), bench_config, BenchOptions(methods=("knn", "fmap")), show_progress=False)
