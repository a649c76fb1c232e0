"""fusereg bench captures: every capture of a folder registered as a user would, with and without
the joints file beside it, and the fitted body compared with those joints."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from fusereg.bench.captures import CapturesBenchOptions, format_captures_table, run_captures_benchmark
from fusereg.body import random_body
from fusereg.body.joints import model_joints
from fusereg.errors import ConfigError
from fusereg.scan.scanner import PROFILES, save_scan, scan_mesh

FAST = ("train.steps=300", "cleaned.cleanup.target_points=3000", "fit.refine_rounds=1", "start.max_coarse=2", "start.sample_points=1500")


@pytest.fixture(scope="module")
def captures(anny_body, tmp_path_factory):
    """A folder with one small virtual capture of a known body and its joints (the body's own)."""
    folder = tmp_path_factory.mktemp("captures")
    truth = anny_body.params_of(*random_body(2, anny_body))
    out = anny_body.forward(truth)
    scanner = dataclasses.replace(PROFILES["body_scanner"], width=64, height=96, distance=3.2)
    save_scan(scan_mesh(out.mesh("person"), scanner, seed=2), folder / "person.ply")
    joints = model_joints(anny_body, out)
    (folder / "person_joints.json").write_text(json.dumps(joints.to_dict()))
    (folder / "notes.txt").write_text("not a capture")
    return folder


@pytest.mark.slow
def test_each_capture_registers_with_and_without_its_joints(captures, tmp_path):
    result = run_captures_benchmark(captures, work_dir=tmp_path, overrides=FAST)
    cases = result["cases"]
    assert [(c["name"], c["with_joints"]) for c in cases] == [("person", False), ("person", True)]
    for c in cases:
        assert c["status"] == "ok" and c["route"] in ("fuse", "canonical", "joints") and c["seconds"] > 0, c
        # The fitted body's hands and feet where the body's own joints are (fast settings).
        assert c["joints"]["within"] and max(c["joints"]["distance_mm"].values()) < 100, c["joints"]
    s = result["summary"]
    assert s["captures"] == 1 and s["registered"] == 2 and s["errors"] == 0 and s["joints_within"] == s["joints_cases"] == 2
    assert "person" in format_captures_table(result)


def test_the_captures_bench_refuses_an_empty_or_missing_folder(tmp_path):
    with pytest.raises(FileNotFoundError, match="no such folder"):
        run_captures_benchmark(tmp_path / "nowhere")
    with pytest.raises(Exception, match="no capture files"):
        run_captures_benchmark(tmp_path)
    with pytest.raises(ConfigError, match="time_budget"):
        CapturesBenchOptions(time_budget=0)


def test_joint_distances_read_the_issue_limits(anny_body, tmp_path):
    from fusereg.bench.captures import joint_distances

    truth = anny_body.params_of(*random_body(4, anny_body))
    out = anny_body.forward(truth)
    joints = model_joints(anny_body, out)
    path = tmp_path / "j.json"
    path.write_text(json.dumps(joints.to_dict()))

    class Fit:  # what the bench reads of a fit: its parameters and vertices
        params, vertices = truth, out.vertices

    same = joint_distances(Fit, anny_body, path, 1.0)
    assert same["within"] and same["distance_mm"]["left_hand"] == 0.0 and same["distance_mm"]["head_top"] > 0
    moved = joints.to_dict()
    moved["joints"]["left_foot"] = (np.asarray(moved["joints"]["left_foot"]) + [0.2, 0, 0]).tolist()
    path.write_text(json.dumps(moved))
    assert not joint_distances(Fit, anny_body, path, 1.0)["within"]
