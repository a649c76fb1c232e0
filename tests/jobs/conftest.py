"""Fixtures of the job tests: small virtual body-scanner scans of seeded Anny bodies."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from fusereg.body import random_body
from fusereg.scan.scanner import PROFILES, save_scan, scan_mesh

#: A low-resolution body scanner: about 18k raw points with floor and outliers.
SMALL_SCANNER = dataclasses.replace(PROFILES["body_scanner"], name="small_body_scanner", width=64, height=96, distance=3.2)


@pytest.fixture(scope="session")
def fast() -> tuple[str, ...]:
    """Settings that make a registration quick (about 25 s on one thread) for tests of behaviour,
    not accuracy: flows of 300 steps, 3000 cleaned points, one nearest-surface round."""
    return ("train.steps=300", "cleaned.cleanup.target_points=3000", "fit.refine_rounds=1")


@pytest.fixture(scope="session")
def anny_scan(anny_body, tmp_path_factory):
    """``anny_scan(seed)``: a seeded Anny body and its saved virtual scan (floor and 2 % outliers,
    as a real booth gives): ``{"params", "vertices", "scan"}``; made once per seed."""
    made = {}

    def make(seed: int) -> dict:
        if seed not in made:
            phenotype, pose_dict = random_body(seed, anny_body)
            pose = np.zeros((anny_body.n_joints, 3))
            pose[anny_body.joint_index(list(pose_dict))] = np.array(list(pose_dict.values()))
            params = anny_body.params(shape=[phenotype[k] for k in anny_body.shape_labels], pose=pose)
            mesh = anny_body.forward(params).mesh(f"anny_{seed}")
            scan = scan_mesh(mesh, SMALL_SCANNER, seed=seed, floor=True, outliers=0.02)
            path = save_scan(scan, tmp_path_factory.mktemp("scan") / f"anny_{seed}_scan.ply")
            made[seed] = {"params": params, "vertices": mesh.vertices, "scan": path}
        return made[seed]

    return make
