"""Shell refinement: fixed points, improvement on shapes made here and on FAUST, bad input refused."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from fusereg.correspondence.metrics import coverage, dirichlet_energy, euclidean_errors
from fusereg.correspondence.refine import GFEZoomOutConfig, ZoomOutConfig, zoomout_gfe
from fusereg.correspondence.shells import ShellsConfig, shell_step, smooth_shells
from fusereg.correspondence.spectral import SpectralBasis, spectral_basis
from fusereg.embedding import compute_gfe
from fusereg.errors import ConfigError
from fusereg.landmarks.format import load_landmarks
from fusereg.shapes import load_shape

SMALL = ShellsConfig(ks=ZoomOutConfig.linear(6, 40, 2).ks)  # for the shapes of a few hundred points made here


@pytest.fixture(scope="module")
def capsules(make_capsule, capsule_landmarks):
    """Two deformed capsules (vertex i <-> vertex i): shapes, 61-function bases, GFEs."""
    src, tgt = make_capsule(0), make_capsule(1)
    return {
        "source": src,
        "target": tgt,
        "source_basis": spectral_basis(src, 61),
        "target_basis": spectral_basis(tgt, 61),
        "source_gfe": compute_gfe(src, capsule_landmarks).values,
        "target_gfe": compute_gfe(tgt, capsule_landmarks).values,
    }


def _refine(c, start, config=SMALL, gfe=True, source="source", target="target"):
    return smooth_shells(
        c[f"{source}_basis"],
        c[f"{target}_basis"],
        start,
        source_gfe=c[f"{source}_gfe"] if gfe else None,
        target_gfe=c[f"{target}_gfe"] if gfe else None,
        source_points=c[source].points,
        target_points=c[target].points,
        config=config,
    )


def _mean_distance(shape, a, b) -> float:
    return float(np.linalg.norm(shape.points[a] - shape.points[b], axis=1).mean())


# --- fixed points and improvement ---------------------------------------------------------------


@pytest.mark.parametrize("gfe", [True, False])
def test_refining_a_shape_to_itself_keeps_the_identity(capsules, gfe):
    identity = np.arange(capsules["source_basis"].n)
    for config in (SMALL, dataclasses.replace(SMALL, neighbors=0), dataclasses.replace(SMALL, shell_k=20, shell_neighbors=8)):
        out = _refine(capsules, identity, config, gfe, target="source")
        assert out.dtype == np.int64 and np.array_equal(out, identity)


def test_the_truth_is_a_fixed_point_of_the_shell_step(capsules):
    """Between two different capsules, the true map barely moves under a shell step (the step
    compares the shapes' own smoothed coordinates, so the truth is where it settles)."""
    bs, bt, tgt = capsules["source_basis"], capsules["target_basis"], capsules["target"]
    k = 40
    truth = np.arange(bs.n)
    phi_t = bt.evecs[:, :k]
    shell = phi_t @ ((phi_t * bt.mass[:, None]).T @ tgt.points)
    ps = bs.evecs[:, :k]
    out = shell_step(ps, ps * bs.mass[:, None], shell, truth, bt.neighbors[:, :16])
    assert out.shape == truth.shape and out.dtype == np.int64
    assert _mean_distance(tgt, out, truth) < 0.02 and np.mean(out == truth) > 0.5


def test_a_noisy_map_gets_better(capsules):
    src, tgt = capsules["source"], capsules["target"]
    n = len(src.points)
    truth = np.arange(n)
    rng = np.random.default_rng(0)
    noisy = truth.copy()
    hit = rng.random(n) < 0.4  # 40% of the points sent to a random point nearby
    near = capsules["target_basis"].neighbors[:, :30]
    noisy[hit] = near[truth[hit], rng.integers(0, 30, hit.sum())]
    before = _mean_distance(tgt, noisy, truth)
    for gfe in (True, False):
        out = _refine(capsules, noisy, gfe=gfe)
        assert _mean_distance(tgt, out, truth) < 0.5 * before, gfe
        assert dirichlet_energy(out, src, tgt.points) < dirichlet_energy(noisy, src, tgt.points)


def test_the_shell_steps_improve_on_zoomout_between_two_capsules(capsules):
    """The same ZoomOut stage with and without the shell steps: they bring the map closer."""
    tgt = capsules["target"]
    truth = np.arange(len(tgt.points))
    rng = np.random.default_rng(1)
    start = capsules["target_basis"].neighbors[truth, rng.integers(0, 20, len(truth))]
    plain = _refine(capsules, start, dataclasses.replace(SMALL, shell_iters=0))
    shells = _refine(capsules, start)
    assert _mean_distance(tgt, shells, truth) < _mean_distance(tgt, plain, truth)


def test_a_basis_without_neighbors_searches_every_point(capsules):
    b = capsules["target_basis"]
    bare = {**capsules, "target_basis": SpectralBasis(b.evals, b.evecs, b.mass)}
    truth = np.arange(b.n)
    out = _refine(bare, truth)
    assert out.shape == truth.shape and _mean_distance(capsules["target"], out, truth) < 0.03


# --- FAUST --------------------------------------------------------------------------------------


def test_a_faust_pair_of_two_subjects_beats_zoomout(faust_dir):
    """tr_reg_000 -> tr_reg_011 (two subjects), from the nearest neighbour on the GFE, bases of
    121 functions: the shell steps remove part of ZoomOut's sliding (measured 0.0084 -> 0.0076)."""
    shapes, gfes, bases = [], [], []
    for name in ("tr_reg_000", "tr_reg_011"):
        mesh = load_shape(faust_dir / f"{name}.off", kind="mesh")
        shapes.append(mesh)
        gfes.append(compute_gfe(mesh, load_landmarks(faust_dir / "landmarks.json", mesh.points)).values)
        bases.append(spectral_basis(mesh, 121))
    (src, tgt), (gs, gt), (bs, bt) = shapes, gfes, bases
    from fusereg.correspondence.maps import EmbeddingIndex

    start = EmbeddingIndex(gt).query(gs)[1]
    truth = np.arange(len(src.points))
    ks = ZoomOutConfig.linear(20, 120, 5).ks
    zo = zoomout_gfe(bs, bt, start, source_gfe=gs, target_gfe=gt, config=GFEZoomOutConfig(ks=ks))
    sh = smooth_shells(bs, bt, start, source_gfe=gs, target_gfe=gt, source_points=src.points, target_points=tgt.points, config=ShellsConfig(ks=ks))
    e_zo, e_sh = (euclidean_errors(t, truth, tgt.points).mean() for t in (zo, sh))
    assert e_sh < 0.95 * e_zo, (e_zo, e_sh)
    assert coverage(sh, len(tgt.points)) > coverage(zo, len(tgt.points))
    assert dirichlet_energy(sh, src, tgt.points) < dirichlet_energy(zo, src, tgt.points)


# --- bad input ----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"ks": (20, 10)}, "strictly increasing"),
        ({"weight": 0}, "weight"),
        ({"shell_k": 300}, "shell_k"),
        ({"shell_k": 0}, "shell_k"),
        ({"shell_k": 20.0}, "shell_k"),
        ({"shell_iters": -1}, "shell_iters"),
        ({"shell_iters": True}, "shell_iters"),
        ({"shell_neighbors": 0}, "shell_neighbors"),
        ({"gfe_weight": -0.1}, "gfe_weight"),
        ({"gfe_weight": float("inf")}, "gfe_weight"),
    ],
)
def test_bad_settings_are_refused(kwargs, message):
    with pytest.raises(ConfigError, match=message):
        ShellsConfig(**kwargs)


def test_bad_inputs_are_refused(capsules):
    b, x, g = capsules["source_basis"], capsules["source"].points, capsules["source_gfe"]
    n = b.n
    ident = np.arange(n)
    with pytest.raises(ConfigError, match=r"3D points \(target_points\)"):
        smooth_shells(b, b, ident, source_points=x, config=SMALL)
    with pytest.raises(ConfigError, match="source_points: expected"):
        smooth_shells(b, b, ident, source_points=x[:-1], target_points=x, config=SMALL)
    with pytest.raises(ConfigError, match="target_points: expected"):
        smooth_shells(b, b, ident, source_points=x, target_points=np.full_like(x, np.nan), config=SMALL)
    with pytest.raises(ConfigError, match="embeddings: expected"):
        smooth_shells(b, b, ident, source_gfe=g, target_gfe=g[:, :2], source_points=x, target_points=x, config=SMALL)
    with pytest.raises(ConfigError, match="one per source point"):
        smooth_shells(b, b, ident[:-1], source_points=x, target_points=x, config=SMALL)
    with pytest.raises(ConfigError, match="eigenfunctions needed"):
        smooth_shells(b, b, ident, source_points=x, target_points=x, config=ShellsConfig(ks=(10, 80)))
