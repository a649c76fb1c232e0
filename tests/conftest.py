"""Shared fixtures: data locations, shapes the tests make themselves, tiny training settings.

Shapes built here (spheres, ellipsoids, deformed capsules) need no data on disk. FAUST lives
outside the repository (``../shared/data/faust`` beside the repo root) and Anny bodies need the
``anny`` package with its model data; tests that use them skip cleanly when either is missing.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

from fusereg.embedding import EmbeddingSpec
from fusereg.flow import ArchConfig, ODEConfig, TrainConfig
from fusereg.fuse import FuseConfig
from fusereg.landmarks.format import HUMAN_LANDMARKS, Landmarks
from fusereg.shapes import TriangleMesh

REPO_ROOT = Path(__file__).resolve().parents[1]
FAUST_DIR = REPO_ROOT / ".." / "shared" / "data" / "faust"

# The flows trained here are small: extra CPU threads buy little and, on a shared or busy
# machine, make every tiny op wait for a descheduled thread (a run went from 1.5 to 6 minutes).
# One thread unless the caller chose a number (OMP_NUM_THREADS).
if "OMP_NUM_THREADS" not in os.environ:
    torch.set_num_threads(1)


# --- isolation ---------------------------------------------------------------------------------


@pytest.fixture(scope="session", autouse=True)
def _private_flow_cache(tmp_path_factory):
    """No test reads or writes the user's ~/.cache/fusereg: the default cache is a temp folder."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("FUSEREG_CACHE_DIR", str(tmp_path_factory.mktemp("fusereg_cache")))
        yield


# --- external data -----------------------------------------------------------------------------


@pytest.fixture(scope="session")
def faust_dir() -> Path:
    """The FAUST registrations folder (tr_reg_*.off, landmarks.json); skips when absent."""
    if not (FAUST_DIR / "landmarks.json").is_file() or not (FAUST_DIR / "tr_reg_000.off").is_file():
        pytest.skip(f"FAUST data not found at {FAUST_DIR.resolve()}")
    return FAUST_DIR.resolve()


@pytest.fixture(scope="session")
def anny_body():
    """One :class:`fusereg.body.AnnyBody` for the session; skips when Anny cannot be built."""
    try:
        from fusereg.body import AnnyBody

        return AnnyBody()
    except Exception as exc:  # ImportError, missing model data, ...
        pytest.skip(f"Anny body model unavailable: {type(exc).__name__}: {exc}")


# --- shapes made here --------------------------------------------------------------------------


@pytest.fixture(scope="session")
def sphere() -> TriangleMesh:
    """Unit icosphere, 642 vertices."""
    m = trimesh.creation.icosphere(subdivisions=3)
    return TriangleMesh(m.vertices, m.faces, name="sphere")


def _generic_landmarks(points: np.ndarray) -> Landmarks:
    # Five well-spread, non-symmetric directions: on an ellipsoid the distances to them pin down
    # every point, so the GFE is injective and a self-map has one right answer per point.
    dirs = np.array([[0.1, 0.2, 1.0], [0.9, -0.3, 0.2], [-0.2, 0.95, -0.1], [-0.8, -0.5, -0.3], [0.3, 0.1, -1.0]])
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    unit = points / np.linalg.norm(points, axis=1, keepdims=True)
    return Landmarks(HUMAN_LANDMARKS, np.argmax(unit @ dirs.T, axis=0))


@pytest.fixture(scope="session")
def ellipsoid() -> tuple[TriangleMesh, Landmarks]:
    """An ellipsoid (semi-axes 0.6, 0.8, 1.4; 642 vertices) with five generic landmarks."""
    m = trimesh.creation.icosphere(subdivisions=3)
    v = m.vertices * [0.6, 0.8, 1.4]
    return TriangleMesh(v, m.faces, name="ellipsoid"), _generic_landmarks(m.vertices)


def _capsule_landmarks(v: np.ndarray) -> Landmarks:
    targets = {
        "head_top": [0.0, 0.0, 1.4],
        "right_hand": [-0.4, 0.0, 0.6],
        "right_foot": [-0.25, 0.0, -1.3],
        "left_foot": [0.25, 0.0, -1.3],
        "left_hand": [0.4, 0.0, 0.6],
    }
    idx = [int(np.argmin(np.linalg.norm(v - targets[n], axis=1))) for n in HUMAN_LANDMARKS]
    return Landmarks(HUMAN_LANDMARKS, idx)


def deformed_capsule(seed: int) -> TriangleMesh:
    """A capsule (578 vertices, z up) bent and bulged by a seeded smooth map; same topology for
    every seed, so vertex i corresponds to vertex i."""
    base = trimesh.creation.capsule(height=2.0, radius=0.4, count=[24, 24])
    v = np.array(base.vertices)
    rng = np.random.default_rng(seed)
    bend, bulge, flat, stretch = rng.uniform([-0.15, -0.2, 0.8, 0.9], [0.15, 0.2, 1.2, 1.1])
    x, y, z = v.T
    out = np.column_stack([x * (1 + bulge * z / 1.4) + bend * z**2, y * flat, z * stretch])
    return TriangleMesh(out, base.faces, name=f"capsule_{seed}")


@pytest.fixture(scope="session")
def capsule_landmarks() -> Landmarks:
    """HUMAN_LANDMARKS on the capsule topology of :func:`deformed_capsule` (vertex indices)."""
    base = trimesh.creation.capsule(height=2.0, radius=0.4, count=[24, 24])
    return _capsule_landmarks(np.array(base.vertices))


@pytest.fixture(scope="session")
def make_capsule():
    """seed -> deformed capsule mesh (see :func:`deformed_capsule`)."""
    return deformed_capsule


@pytest.fixture(scope="session")
def capsule_dataset(tmp_path_factory, capsule_landmarks) -> Path:
    """A dataset folder: three deformed capsules (.off) sharing one landmarks.json."""
    root = tmp_path_factory.mktemp("capsules")
    for seed in range(3):
        mesh = deformed_capsule(seed)
        trimesh.Trimesh(mesh.vertices, mesh.faces, process=False).export(root / f"capsule_{seed}.off")
    (root / "landmarks.json").write_text(json.dumps(capsule_landmarks.to_json()))
    return root


# --- small training settings -------------------------------------------------------------------


@pytest.fixture(scope="session")
def tiny_arch() -> ArchConfig:
    return ArchConfig(width=32, depth=2, n_freqs=3, time_freqs=2)


@pytest.fixture(scope="session")
def tiny_train() -> TrainConfig:
    """A few hundred CPU steps: a usable flow on toy data in about a second."""
    return TrainConfig(steps=300, batch_size=256, lr=5e-3, pool_size=5000, ema=0.99, device="cpu")


@pytest.fixture(scope="session")
def tiny_fuse_config(tiny_arch, tiny_train) -> FuseConfig:
    """FUSE with the tiny flow settings (default embedding: GFE plus orientation channel)."""
    return FuseConfig(embedding=EmbeddingSpec(), arch=tiny_arch, train=tiny_train, ode=ODEConfig())
