"""``fusereg register`` with several views: depth-camera views of one turning Anny body, aligned
and fitted as one (fast settings, as tests/jobs/test_register.py)."""

from __future__ import annotations

import numpy as np
import pytest

from fusereg.bench.body import turning_views
from fusereg.body import random_body
from fusereg.cli import main
from fusereg.jobs.register import register_scan

FAST = ("train.steps=300", "cleaned.cleanup.target_points=4000", "fit.refine_rounds=4")


@pytest.fixture(scope="module")
def truth(anny_body, tmp_path_factory):
    params = anny_body.params_of(*random_body(1, anny_body))
    mesh = anny_body.forward(params).mesh("anny_1")
    folder = tmp_path_factory.mktemp("views")
    return {"vertices": mesh.vertices, "mesh": mesh, "views": turning_views(mesh, 1, 3.2, (0.0, 60.0, 120.0), folder)}


@pytest.mark.slow
def test_views_of_a_turning_person_give_one_body(truth, tmp_path):
    # No time limit: on a busy machine the default budget would end the attempts early, and the
    # result would depend on the machine's load rather than on the views.
    reg = register_scan(truth["views"], tmp_path / "out", overrides=FAST, time_budget=3600.0)
    views = reg.summary["views"]
    assert len(views["files"]) == 3 and min(views["fitness"][1:]) > 0.35 and max(views["free_space_violation"]) < 0.05
    assert (tmp_path / "out" / "views" / "merged.ply").is_file()
    assert reg.ok, reg.reasons
    v2v = 1000 * np.linalg.norm(reg.run.value("body_fit").vertices - truth["vertices"], axis=1).mean()
    print(f"three views, fast settings: fitted vertices {v2v:.1f} mm from the true ones")
    # Measured with these fast settings: 24.7 mm with OMP_NUM_THREADS=2, 46.2 mm with it unset (the
    # fit ends in another basin when the sums run in another order: a fragility to fix, noted in
    # issue 28's stop note); a wrong labelling or alignment is 100 mm and more.
    assert v2v < 60.0
    assert "3 views" in (tmp_path / "out" / "report.md").read_text()


def test_views_that_cannot_be_aligned_are_refused(truth, tmp_path, capsys):
    opposite = turning_views(truth["mesh"], 2, 3.2, (0.0, 180.0), tmp_path / "opposite")
    code = main(["register", *map(str, opposite), "--out", str(tmp_path / "out"), *sum((["--set", s] for s in FAST), [])])
    assert code == 2  # bad input, before any fit
    err = capsys.readouterr().err
    assert "share too little surface" in err and "view1" in err
    assert not (tmp_path / "out" / "summary.json").exists()
