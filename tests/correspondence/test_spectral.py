"""Laplace–Beltrami eigenbases: orthonormality, known spectra, determinism and the cache."""

from __future__ import annotations

import logging
import shutil

import numpy as np
import pytest
import trimesh

from fusereg.correspondence.spectral import (
    LAPLACIANS,
    NEIGHBORS,
    SpectralBasis,
    SpectralCache,
    laplacian_and_mass,
    load_or_compute_basis,
    spectral_basis,
    spectral_key,
)
from fusereg.errors import ConfigError
from fusereg.shapes import PointCloud, TriangleMesh


@pytest.fixture(scope="module")
def sphere4() -> TriangleMesh:
    m = trimesh.creation.icosphere(subdivisions=4)  # 2562 vertices
    return TriangleMesh(m.vertices, m.faces, name="sphere4")


@pytest.mark.parametrize("laplacian", ["cotan", "robust", "cloud"])
def test_basis_is_mass_orthonormal_and_starts_at_zero(ellipsoid, laplacian):
    mesh, _ = ellipsoid
    b = spectral_basis(mesh, 30, laplacian=laplacian)
    assert b.evecs.shape == (len(mesh.points), 30) and b.evals.shape == (30,) and b.mass.shape == (len(mesh.points),)
    gram = b.evecs.T @ (b.mass[:, None] * b.evecs)
    np.testing.assert_allclose(gram, np.eye(30), atol=1e-8)
    assert abs(b.evals[0]) < 1e-8 and np.all(np.diff(b.evals) >= -1e-10) and b.evals[1] > 0.1
    # the first eigenvector is constant (connected shape)
    assert np.ptp(b.evecs[:, 0]) < 1e-6 * np.abs(b.evecs[:, 0]).max()
    assert b.mass.min() > 0 and b.mass.sum() == pytest.approx(mesh.face_areas().sum(), rel=0.1)


def test_the_unit_sphere_has_the_spectrum_l_times_l_plus_1(sphere4):
    b = spectral_basis(sphere4, 16)
    # eigenvalues l (l + 1) with multiplicity 2 l + 1: 0, 2 (x3), 6 (x5), 12 (x7)
    expected = np.repeat([0.0, 2.0, 6.0, 12.0], [1, 3, 5, 7])
    np.testing.assert_allclose(b.evals, expected, atol=0.03 * 12)
    np.testing.assert_allclose(b.evals[1:4], 2.0, rtol=0.01)


def test_a_point_cloud_gets_the_cloud_laplacian_and_a_similar_spectrum(ellipsoid):
    mesh, _ = ellipsoid
    cloud = PointCloud(mesh.points, name="cloud")
    bm, bc = spectral_basis(mesh, 10), spectral_basis(cloud, 10)
    assert bc.neighbors is not None and bc.neighbors.shape == (len(cloud.points), NEIGHBORS)
    np.testing.assert_allclose(bc.evals[1:], bm.evals[1:], rtol=0.15)


def test_same_shape_same_arrays_with_fixed_signs(ellipsoid):
    mesh, _ = ellipsoid
    a, b = spectral_basis(mesh, 20), spectral_basis(mesh, 20)
    for name in ("evals", "evecs", "mass", "neighbors"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    peak = a.evecs[np.argmax(np.abs(a.evecs), axis=0), np.arange(20)]
    assert np.all(peak > 0)


def test_neighbors_start_with_the_point_itself(ellipsoid):
    mesh, _ = ellipsoid
    b = spectral_basis(mesh, 5)
    assert b.neighbors.shape == (len(mesh.points), NEIGHBORS)
    assert np.array_equal(b.neighbors[:, 0], np.arange(len(mesh.points)))
    d = np.linalg.norm(mesh.points[b.neighbors] - mesh.points[:, None], axis=2)
    assert np.all(np.diff(d[:, 1:], axis=1) >= -1e-12)  # nearest first


def test_truncate_keeps_the_leading_pairs(ellipsoid):
    mesh, _ = ellipsoid
    b = spectral_basis(mesh, 20)
    t = b.truncate(5)
    assert t.k == 5 and np.array_equal(t.evecs, b.evecs[:, :5]) and t.neighbors is b.neighbors
    with pytest.raises(ConfigError, match="truncate"):
        b.truncate(21)


def test_cache_returns_identical_arrays(ellipsoid, tmp_path):
    mesh, _ = ellipsoid
    cache = SpectralCache(tmp_path)
    fresh, cached, seconds = load_or_compute_basis(mesh, 20, cache)
    assert not cached and seconds > 0
    again, cached, seconds = load_or_compute_basis(mesh, 20, cache)
    assert cached and seconds == 0.0
    for name in ("evals", "evecs", "mass", "neighbors"):
        assert np.array_equal(getattr(fresh, name), getattr(again, name)), name
    assert np.array_equal(again.evecs, spectral_basis(mesh, 20).evecs)
    files = list(tmp_path.iterdir())
    assert [f.name for f in files] == [f"{spectral_key(mesh, 20)}.safetensors"]  # no temporary left behind


def test_the_default_cache_lives_under_the_cache_dir(tmp_path, monkeypatch):
    monkeypatch.setenv("FUSEREG_CACHE_DIR", str(tmp_path))
    assert SpectralCache().root == tmp_path / "spectral"


def test_key_changes_with_the_shape_k_and_laplacian(ellipsoid):
    mesh, _ = ellipsoid
    key = spectral_key(mesh, 20)
    assert key == spectral_key(TriangleMesh(mesh.vertices.copy(), mesh.faces.copy(), name="renamed"), 20)  # names do not count
    moved = mesh.vertices.copy()
    moved[0] += 1e-6
    assert spectral_key(TriangleMesh(moved, mesh.faces), 20) != key
    flipped = mesh.faces[:, ::-1].copy()
    assert spectral_key(TriangleMesh(mesh.vertices, flipped), 20) != key
    assert spectral_key(mesh, 21) != key
    assert spectral_key(mesh, 20, "robust") != key and spectral_key(mesh, 20, "cloud") != key
    assert spectral_key(mesh, 20, "auto") == spectral_key(mesh, 20, "cotan")


def test_a_file_under_the_wrong_key_is_ignored(ellipsoid, tmp_path, caplog):
    mesh, _ = ellipsoid
    cache = SpectralCache(tmp_path)
    load_or_compute_basis(mesh, 10, cache)
    other = spectral_key(mesh, 11)
    shutil.copy(cache.path(spectral_key(mesh, 10)), cache.path(other))
    with caplog.at_level(logging.WARNING):
        assert cache.load(other) is None
    assert "stored for key" in caplog.text


def test_an_unreadable_file_is_ignored(tmp_path, caplog):
    cache = SpectralCache(tmp_path)
    cache.path("abc").write_bytes(b"not a safetensors file")
    with caplog.at_level(logging.WARNING):
        assert cache.load("abc") is None
    assert "unreadable" in caplog.text
    assert cache.load("missing") is None


def test_bad_requests_are_refused(ellipsoid):
    mesh, _ = ellipsoid
    with pytest.raises(ConfigError, match="allowed: " + ", ".join(LAPLACIANS)):
        spectral_basis(mesh, 10, laplacian="belkin")
    with pytest.raises(ConfigError, match="k = 0"):
        spectral_basis(mesh, 0)
    with pytest.raises(ConfigError, match="integer in"):
        spectral_basis(mesh, len(mesh.points))
    with pytest.raises(ConfigError, match="needs a mesh"):
        spectral_basis(PointCloud(mesh.points), 10, laplacian="cotan")


def test_unreferenced_vertices_keep_a_positive_mass(ellipsoid):
    mesh, _ = ellipsoid
    extra = TriangleMesh(np.vstack([mesh.vertices, [[5.0, 5.0, 5.0]]]), mesh.faces)
    _, mass = laplacian_and_mass(extra)
    assert mass[-1] > 0


def test_mismatched_arrays_are_refused():
    with pytest.raises(ValueError, match="do not agree"):
        SpectralBasis(np.zeros(3), np.zeros((5, 3)), np.ones(4))
    with pytest.raises(ValueError, match="neighbors"):
        SpectralBasis(np.zeros(3), np.zeros((5, 3)), np.ones(5), np.zeros((4, 2), dtype=np.int64))
