"""``fusereg demo`` (fusereg.jobs.demo): the main job on a known Anny body, scored against the truth.

Fast settings (flows of 300 steps, the scan cleaned down to 3000 points, one refine round): the
demo's own files, its truth figures in range, and the report that shows them.
"""

from __future__ import annotations

import json

import pytest

from fusereg.body import BodyParams
from fusereg.cli import main
from fusereg.shapes import load_shape

# A whole registration, about 100 s: run by .ci/run, left out of make test.
pytestmark = pytest.mark.slow

FAST = ["--set", "train.steps=300", "--set", "cleaned.cleanup.target_points=3000", "--set", "fit.refine_rounds=1"]


@pytest.fixture(scope="module")
def demo(anny_body, tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    code = main(["demo", "--out", str(out), "--seed", "2", "-q", *FAST])
    assert code == 0
    return out


def test_demo_writes_the_truth_beside_the_registration(demo, anny_body):
    for name in ("params.json", "fitted_body.ply", "reposed_lbs.ply", "reposed_offsets.ply", "fit.png", "report.md", "demo_summary.json"):
        assert (demo / name).is_file() and (demo / name).stat().st_size > 0, name
    true_body = load_shape(demo / "truth" / "true_body.ply")
    assert len(true_body.points) == anny_body.n_vertices
    true = BodyParams.from_dict(json.loads((demo / "truth" / "true_params.json").read_text()))
    assert true.model == "anny" and (true.shape >= 0).all() and (true.shape <= 1).all()
    assert (demo / "truth" / "scan.ply").is_file() and (demo / "truth" / "scan.truth.npz").is_file()


def test_demo_scores_the_fit_and_the_reposed_scan_against_the_truth(demo):
    summary = json.loads((demo / "demo_summary.json").read_text())
    e = summary["truth_errors"]
    # Loose bounds for the fast settings (full settings: see the README's body benchmark).
    assert 0 < e["v2v_mm"] < 80
    assert 0 < e["fit_to_true_surface_mm"] < 25
    assert 0 < e["repose_lbs_mm"] < 30 and 0 < e["repose_offsets_mm"] < 30
    assert set(e["landmark_error_mm"]) == {"head_top", "right_hand", "right_foot", "left_foot", "left_hand"}
    assert summary["seed"] == 2 and summary["pose"] == "T"


def test_demo_report_shows_truth_figures_and_pictures(demo):
    report = (demo / "report.md").read_text()
    summary = json.loads((demo / "demo_summary.json").read_text())
    assert f"{summary['truth_errors']['v2v_mm']:.1f}" in report
    assert "fitted vs true body" in report and "re-posed scan (offsets)" in report
    for picture in ("fit.png", "residuals.png", "reposed.png", "correspondence.png"):
        assert f"({picture})" in report
