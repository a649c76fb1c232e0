"""The registration benchmarks: the truth rule of a FAUST fit, register-pairs on two FAUST meshes,
and the labelling benchmark on a few shapes. Figures themselves come from the full commands."""

from __future__ import annotations

import numpy as np
import pytest

from fusereg.bench.body import BodyBenchOptions, _summary, landmarks_agree
from fusereg.bench.landmarks import SCORERS, LandmarkBenchOptions, run_landmark_benchmark
from fusereg.bench.pairs import PairsBenchOptions, format_pairs_table, run_pairs_benchmark
from fusereg.errors import ConfigError

# head, right hand, right foot, left foot, left hand (metres): a body facing +z, y up
TRUE = np.array([[0, 1.7, 0], [-0.7, 1.4, 0], [-0.15, 0, 0.05], [0.15, 0, 0.05], [0.7, 1.4, 0]], dtype=float)


def test_landmarks_agree_tolerates_other_definitions_not_mirrors():
    shifted = TRUE + [0.0, 0.0, 0.2]  # every landmark 20 cm off (other definitions) but the head
    shifted[0] = TRUE[0] + [0.0, 0.05, 0.0]
    assert landmarks_agree(shifted, TRUE)
    mirrored = TRUE[[0, 4, 3, 2, 1]]
    assert not landmarks_agree(mirrored, TRUE)
    feet_swapped = TRUE[[0, 1, 3, 2, 4]]
    assert not landmarks_agree(feet_swapped, TRUE)
    head_low = TRUE.copy()
    head_low[0] -= [0.0, 0.2, 0.0]
    assert not landmarks_agree(head_low, TRUE)
    # Hands clasped (5 cm apart): their sides are not judged.
    clasped = TRUE.copy()
    clasped[1], clasped[4] = [-0.025, 1.2, 0.3], [0.025, 1.2, 0.3]
    assert landmarks_agree(clasped[[0, 4, 2, 3, 1]], clasped)


def test_body_summary_counts_successes_and_silent_failures():
    cases = [
        {"kind": "hard", "profile": "mesh", "status": "ok", "success": True, "silent_failure": False, "case_s": 30.0, "fit_s": 20.0, "v2v_mm": 8.0},
        {"kind": "hard", "profile": "body_scanner", "status": "failed", "success": False, "silent_failure": False, "case_s": 90.0},
        {"kind": "faust", "profile": "mesh", "status": "ok", "success": False, "silent_failure": True, "case_s": 40.0, "fit_s": 25.0, "scan_to_fit_mm": 5.0},
    ]
    s = _summary(cases)
    assert s["cases"] == 3 and s["ok"] == 2 and s["failed"] == 1 and s["silent_failures"] == 1
    assert s["succeeded"] == pytest.approx(1 / 3) and s["succeeded_hard_meshes"] == 1.0 and s["succeeded_hard_scans"] == 0.0
    assert s["hard_mesh_v2v_mm"] == 8.0 and s["faust_mesh_to_fit_mm"] == 5.0 and s["register_total_s_median"] == 35.0


def test_body_summary_reports_each_camera_angle_with_the_body_scanner_keys():
    def case(angle, v2v, ok=True, silent=False):
        rec = {"kind": "anny", "profile": f"depth_camera@{angle:g}", "angle": angle, "status": "ok" if ok else "failed", "case_s": 50.0}
        rec.update(success=ok and v2v <= 20 and not silent, silent_failure=silent)
        if ok:
            rec.update(v2v_mm=v2v, v2v_visible_mm=v2v / 2, repose_lbs_mm=3.0, repose_offsets_mm=2.0, unseen_share=0.4, fit_s=20.0)
        return rec

    s = _summary([case(0.0, 10.0), case(0.0, 14.0), case(0.0, 90.0, silent=True), case(45.0, 12.0), case(45.0, 0.0, ok=False)])
    assert s["depth0_anny_v2v_mm"] == 14.0 and s["depth0_anny_v2v_visible_mm"] == 7.0  # medians
    assert s["depth0_succeeded"] == pytest.approx(2 / 3) and s["depth0_silent_failures"] == 1
    assert s["depth45_succeeded"] == 0.5 and s["depth45_anny_v2v_mm"] == 12.0 and s["depth45_unseen_share"] == 0.4
    assert s["depth45_faust_scan_to_fit_mm"] is None and "depth90_succeeded" not in s


@pytest.mark.parametrize(
    "options",
    [
        lambda: BodyBenchOptions(angles=()),
        lambda: BodyBenchOptions(poses="weird"),
        lambda: BodyBenchOptions(hard_inputs=("cloud",)),
        lambda: PairsBenchOptions(profile="lidar"),
        lambda: PairsBenchOptions(max_shapes=1),
        lambda: LandmarkBenchOptions(inputs=()),
    ],
)
def test_bench_options_are_validated(options):
    with pytest.raises(ConfigError):
        options()


@pytest.mark.slow
def test_register_pairs_on_two_faust_meshes(faust_dir, tmp_path):
    # tr_reg_000 and tr_reg_040: tr_reg_003, the second in the folder, fails the pose verdict
    # (its fit's upper arms are turned about themselves, elbows 70 degrees out of plane: README).
    pair_dir = tmp_path / "faust"
    pair_dir.mkdir()
    for name in ("tr_reg_000.off", "tr_reg_040.off", "landmarks.json"):
        (pair_dir / name).symlink_to(faust_dir / name)
    result = run_pairs_benchmark(pair_dir, PairsBenchOptions(max_shapes=2), tmp_path / "work", ("train.steps=300", "fit.refine_rounds=8"), show_progress=False)
    s = result["summary"]
    assert s["pairs"] == 1 and s["pairs_without_fit"] == 0 and s["registered"] == 1.0 and s["silent_failures"] == 0
    pair = result["pairs"][0]
    # Two FAUST meshes through their fits: about 2 % of the extent with these fast settings.
    assert 0 < pair["via_fit_eucl"] < 0.05 and 0 < pair["fuse_eucl"] < 0.1 and pair["both_ok"]
    assert all(c["landmarks_agree"] for c in result["cases"])
    assert "via_fit_eucl" in format_pairs_table(result)


def test_landmark_benchmark_judges_each_scorer(faust_dir):
    result = run_landmark_benchmark(faust_dir, LandmarkBenchOptions(random_bodies=0, hard_bodies=1, inputs=("mesh",), max_shapes=2), show_progress=False)
    cases = result["cases"]
    assert [c["kind"] for c in cases] == ["dataset", "dataset", "hard"] and all(c["status"] == "ok" for c in cases)
    for c in cases:
        assert all(isinstance(c[k], bool) for k in (*SCORERS, "truth_among"))
    # Clean meshes: the detector's choice is right and sure.
    assert all(c["sliced_wasserstein"] and c["truth_among"] for c in cases)
    s = result["summary"]["all"]
    assert s["cases"] == 3 and s["sliced_wasserstein"] == 1.0 and s["sure_and_wrong"] == 0
