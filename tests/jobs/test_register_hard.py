"""fusereg register on the poses that break extremity detection: each registers right or fails loudly.

Every hard pose of :mod:`fusereg.body.poses` (one seeded Anny body each) is registered as its
mesh, as a user with a clean mesh would, with shorter training and fewer refine rounds than the
defaults (about 15 s each). Whatever the outcome, it must not be a silent failure: a
registration that says "ok" is within 25 mm of the true body (these fast settings: 5-12 mm where
measured), one that fails says why, writes no result files, and ``fusereg register`` exits 3.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from fusereg.body.poses import HARD_POSES, hard_body
from fusereg.cli import main
from fusereg.jobs.register import FAILED_EXIT_CODE, register_scan
from fusereg.scan.scanner import PROFILES, save_scan, scan_mesh
from fusereg.shapes import save_shape

QUICK = ("train.steps=300", "fit.refine_rounds=8")


def _loud_or_right(reg, truth_vertices: np.ndarray, limit_mm: float = 25.0) -> None:
    out = reg.out_dir
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] in ("ok", "failed")
    if summary["status"] == "ok":
        fit = reg.run.value("body_fit")
        v2v = 1000 * np.linalg.norm(fit.vertices - truth_vertices, axis=1).mean()
        assert v2v < limit_mm, f"status ok but {v2v:.0f} mm from the true body: a silent failure"
        assert (out / "params.json").is_file()
    else:
        assert summary["reasons"] and not (out / "params.json").exists() and not (out / "correspondence.npz").exists()
        assert "**Status: failed**" in (out / "report.md").read_text()


@pytest.mark.slow
@pytest.mark.parametrize("pose", HARD_POSES)
def test_each_hard_pose_registers_or_fails_loudly(anny_body, tmp_path, pose):
    seed = HARD_POSES.index(pose)
    name, params = hard_body(seed, body=anny_body)
    assert name == pose
    mesh = anny_body.forward(params).mesh(pose)
    path = save_shape(mesh, tmp_path / f"{pose}.ply")
    _loud_or_right(register_scan(path, tmp_path / "out", overrides=QUICK), mesh.vertices)


@pytest.mark.slow
def test_a_scan_with_hands_on_the_hips_registers_or_fails_loudly(anny_body, tmp_path, capsys):
    """On a scan the hands touch the hips and the cloud's geodesics join them: the detector may
    not find five extremities, or a fit may be wrong; neither may pass as a result."""
    _, params = hard_body(0, "hands_on_hips", body=anny_body)
    mesh = anny_body.forward(params).mesh("hips")
    path = save_scan(scan_mesh(mesh, PROFILES["body_scanner"], seed=0), tmp_path / "hips.ply")
    out = tmp_path / "out"
    code = main(["register", str(path), "--out", str(out), "-q", *[a for o in QUICK for a in ("--set", o)]])
    assert code in (0, FAILED_EXIT_CODE)
    if code == FAILED_EXIT_CODE:
        assert "FAILED" in capsys.readouterr().err
    summary = json.loads((out / "summary.json").read_text())
    assert (summary["status"] == "ok") == (code == 0)
    reg = register_scan(path, out, overrides=QUICK)  # cached: the same verdict, for the truth check
    _loud_or_right(reg, mesh.vertices)
