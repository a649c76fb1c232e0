"""fusereg installed as a user installs it (``pip install .``, not editable) runs its shipped graphs
from any working directory: the graphs are package data, not files of the checkout.

The install goes to a folder of its own (``pip install --no-deps --target``, the dependencies are
this environment's) and runs with that folder first on the path, from a directory outside the
checkout, so that nothing of the checkout can be found.
"""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import tomllib

from fusereg.body import random_body
from fusereg.scan.scanner import PROFILES, save_scan, scan_mesh

REPO = Path(__file__).resolve().parents[1]


def test_the_package_list_matches_the_tree():
    # pyproject.toml lists the packages (the graphs are mapped in): a new subpackage must be added.
    listed = set(tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {".".join(p.parent.relative_to(REPO).parts) for p in (REPO / "fusereg").rglob("__init__.py")}
    assert listed == found | {"fusereg.graphs"}


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> Path:
    target = tmp_path_factory.mktemp("site")
    build = tmp_path_factory.mktemp("build")
    cmd = [sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-build-isolation", "--target", str(target), str(REPO)]
    # A copy of the tree is built (pip may write build/ and *.egg-info into a source folder).
    subprocess.run(cmd, check=True, cwd=build, capture_output=True, env=os.environ | {"PIP_NO_INPUT": "1"})
    return target


def _run(installed: Path, cwd: Path, *args: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"} | {"PYTHONPATH": str(installed)}
    return subprocess.run([sys.executable, "-m", "fusereg.cli", *args], cwd=cwd, env=env, capture_output=True, text=True)


@pytest.mark.slow
def test_an_installed_fusereg_finds_its_graphs_outside_the_checkout(installed, tmp_path, capsule_dataset):
    code = "import fusereg, fusereg.jobs.register as r; print(fusereg.__file__); print(r.GRAPH)"
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"} | {"PYTHONPATH": str(installed)}
    where = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True, check=True).stdout.split()
    assert all(Path(p).is_relative_to(installed) for p in where), where
    assert (installed / "fusereg" / "graphs" / "scan_to_body.yaml").is_file()

    graph = _run(installed, tmp_path, "graph", "scan_to_body")
    assert graph.returncode == 0 and "raw_scan = load_scan" in graph.stdout, graph.stderr

    ds = capsule_dataset
    tiny = ["--set", "train.steps=50", "--set", "train.pool_size=2000", "--set", "arch.width=32", "--set", "arch.depth=2"]
    inputs = ["--input", f"source={ds / 'capsule_0.off'}", "--input", f"target={ds / 'capsule_1.off'}", "--input", f"landmarks={ds / 'landmarks.json'}"]
    run = _run(installed, tmp_path, "run", "match_meshes", *inputs, *tiny, "--out", "out", "--threads", "1", "-q")
    assert run.returncode == 0, run.stderr
    assert (tmp_path / "out" / "nodes" / "map" / "correspondence.npz").is_file()


@pytest.mark.slow
def test_an_installed_fusereg_registers_a_scan_outside_the_checkout(installed, tmp_path, anny_body):
    # The body, scan and fast settings of tests/jobs/test_register.py (registers "ok" there).
    FAST = ("train.steps=300", "cleaned.cleanup.target_points=3000", "fit.refine_rounds=1")
    SCANNER = dataclasses.replace(PROFILES["body_scanner"], name="small_body_scanner", width=64, height=96, distance=3.2)
    phenotype, pose_dict = random_body(1, anny_body)
    pose = np.zeros((anny_body.n_joints, 3))
    pose[anny_body.joint_index(list(pose_dict))] = np.array(list(pose_dict.values()))
    params = anny_body.params(shape=[phenotype[k] for k in anny_body.shape_labels], pose=pose)
    scan = scan_mesh(anny_body.forward(params).mesh("anny_1"), SCANNER, seed=1, floor=True, outliers=0.02)
    path = save_scan(scan, tmp_path / "anny_1_scan.ply")
    sets = [a for o in FAST for a in ("--set", o)]
    reg = _run(installed, tmp_path, "register", str(path), "--out", "me", "-q", *sets)
    assert reg.returncode == 0, reg.stderr
    assert (tmp_path / "me" / "fitted_body.ply").is_file() and (tmp_path / "me" / "correspondence.npz").is_file()
