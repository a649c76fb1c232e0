"""fusereg.scan.noise: capture-noise figures read small on clean surfaces and grow with noise,
doubled surfaces and stray points."""

import dataclasses

import numpy as np
import pytest

from fusereg.errors import ConfigError, ShapeError
from fusereg.scan.noise import CaptureNoise, capture_noise, surface_noise

RADIUS = 0.3  # a sphere about a torso's size


def sphere_points(n: int, seed: int = 0, radius: float = RADIUS) -> tuple[np.ndarray, np.ndarray]:
    """(n, 3) uniform points on a sphere and their unit normals."""
    d = np.random.default_rng(seed).normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return radius * d, d


@pytest.fixture(scope="module")
def clean() -> CaptureNoise:
    return capture_noise(sphere_points(20_000)[0])


def test_clean_sphere_reads_small(clean):
    assert clean.plane_rms_median < 0.0005 and clean.plane_rms_p90 < 0.0006  # curvature only
    assert clean.thickness_median < 0.0005
    assert clean.isolated_share < 0.005
    assert clean.n_points == 20_000 and clean.n_samples > 1900
    assert 0.001 < clean.spacing < 0.005


def test_noise_reads_as_its_sigma(clean):
    sigma = 0.003
    p, n = sphere_points(20_000)
    noisy = capture_noise(p + sigma * np.random.default_rng(1).normal(size=len(p))[:, None] * n)
    assert noisy.plane_rms_median == pytest.approx(sigma, rel=0.2)
    # p90 - p10 of a Gaussian is 2.56 sigma (a little less: the quadric fits some noise away).
    assert noisy.thickness_median == pytest.approx(2.56 * sigma, rel=0.2)
    assert noisy.thickness_median > 10 * clean.thickness_median


@pytest.mark.parametrize("gap", [0.01, 0.025])
def test_a_doubled_surface_reads_its_gap(clean, gap):
    p, _ = sphere_points(20_000)
    doubled = p.copy()
    doubled[::2] *= (RADIUS + gap) / RADIUS  # every other point on a second layer
    noise = capture_noise(doubled)
    # A little more than the gap: the quadric tilts towards whichever layer has more points.
    assert gap <= noise.thickness_median < 1.35 * gap
    assert noise.thickness_median > 20 * clean.thickness_median


def sheets(gap: float, facing_each_other: bool, n: int = 10_000) -> tuple[np.ndarray, np.ndarray]:
    """Two 0.5 m square sheets ``gap`` apart, and their normals: both +z (one surface seen twice,
    as misaligned cameras give it) or towards each other (two parts of a body that near)."""
    rng = np.random.default_rng(5)
    xy = rng.uniform(0, 0.5, size=(2 * n, 2))
    points = np.column_stack([xy, np.r_[np.zeros(n), np.full(n, gap)]])
    normals = np.zeros_like(points)
    normals[:, 2] = 1.0
    if facing_each_other:
        normals[n:, 2] = -1.0
    return points, normals


def test_a_part_facing_this_one_is_not_thickness():
    gap = 0.015
    same = capture_noise(*sheets(gap, facing_each_other=False))
    facing = capture_noise(*sheets(gap, facing_each_other=True))
    assert gap <= same.thickness_median < 1.35 * gap  # one surface twice: its spread
    assert facing.thickness_p90 < 0.001  # a thigh under the belly: each surface on its own
    everything = capture_noise(*sheets(gap, facing_each_other=True), facing=-1.0)
    assert everything.thickness_median >= gap
    with pytest.raises(ConfigError, match="facing"):
        capture_noise(*sheets(gap, False, 100), facing=1.5)


def test_a_clean_mesh_reads_thin_however_its_vertices_crowd(anny_body):
    """A body model's vertices crowd at the face and the fingers; at the vertices that detail
    reads as a thick surface, over the area the mesh reads as clean as it is."""
    from fusereg.body.poses import hard_body
    from fusereg.geometry.differential import outward_normals

    mesh = anny_body.forward(hard_body(6, "sitting", body=anny_body)[1]).mesh("sitting")
    normals = outward_normals(mesh)
    assert capture_noise(mesh.vertices, normals).thickness_p90 > 0.02
    noise = surface_noise(mesh, normals)
    assert noise.thickness_p90 < 0.01 and noise.n_points == 30_000
    assert noise == surface_noise(mesh, normals)  # seeded


def test_stray_points_are_isolated(clean):
    p, _ = sphere_points(19_000)
    stray = np.random.default_rng(2).uniform(-0.5, 0.5, size=(1000, 3))
    noise = capture_noise(np.vstack([p, stray]))
    assert 0.03 < noise.isolated_share <= 0.06
    assert noise.thickness_median < 0.001  # the surface itself is still thin


def test_given_normals_agree_with_fitted_ones():
    p, n = sphere_points(20_000)
    noisy = p + 0.002 * np.random.default_rng(3).normal(size=len(p))[:, None] * n
    fitted, given = capture_noise(noisy), capture_noise(noisy, n)
    assert given.thickness_median == pytest.approx(fitted.thickness_median, rel=0.1)
    assert given.plane_rms_median == fitted.plane_rms_median  # the plane fit needs no normals


def test_deterministic_under_a_seed():
    p, _ = sphere_points(5000)
    p = p + 0.002 * np.random.default_rng(4).normal(size=p.shape)
    assert capture_noise(p, seed=7) == capture_noise(p, seed=7)
    assert capture_noise(p, seed=7) != capture_noise(p, seed=8)
    assert dataclasses.is_dataclass(CaptureNoise) and "mm" in str(capture_noise(p))


def test_too_sparse_a_cloud_gives_nan_figures():
    p, _ = sphere_points(40)  # points ~8 cm apart: no neighbourhood holds enough
    noise = capture_noise(p)
    assert noise.n_samples == 0 and np.isnan(noise.plane_rms_median) and np.isnan(noise.thickness_median)


def test_bad_inputs():
    with pytest.raises(ShapeError, match=r"\(N, 3\)"):
        capture_noise(np.zeros((100, 2)))
    with pytest.raises(ShapeError, match="non-finite"):
        capture_noise(np.full((100, 3), np.nan))
    with pytest.raises(ShapeError, match="normals"):
        capture_noise(np.zeros((100, 3)), np.zeros((99, 3)))
    for key, value in (("plane_radius", 0.0), ("n_samples", 10.5), ("thickness_depth", -1.0), ("isolation_k", True)):
        with pytest.raises(ConfigError, match=key):
            capture_noise(sphere_points(100)[0], **{key: value})
