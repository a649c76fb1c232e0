"""Closed-form similarity alignment: exact recovery, weights, no reflections, clear errors."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fusereg.errors import FuseregError
from fusereg.geometry.alignment import Similarity, umeyama


@pytest.fixture()
def cloud():
    return np.random.default_rng(0).normal(size=(200, 3)) * [0.3, 0.9, 0.2]


def _known(seed=1, scale=1.7):
    r = Rotation.random(random_state=seed).as_matrix()
    return Similarity(r, np.array([0.4, -1.2, 2.0]), scale)


def test_recovers_a_known_similarity(cloud):
    truth = _known()
    fit = umeyama(cloud, truth.apply(cloud))
    np.testing.assert_allclose(fit.rotation, truth.rotation, atol=1e-10)
    np.testing.assert_allclose(fit.translation, truth.translation, atol=1e-10)
    assert fit.scale == pytest.approx(1.7, rel=1e-10)
    assert fit.rms < 1e-10
    assert np.linalg.det(fit.rotation) == pytest.approx(1.0)


def test_without_scale_is_the_best_rigid_motion(cloud):
    truth = _known(scale=1.0)
    fit = umeyama(cloud, truth.apply(cloud), with_scale=False)
    assert fit.scale == 1.0
    np.testing.assert_allclose(fit.apply(cloud), truth.apply(cloud), atol=1e-10)


def test_zero_weights_ignore_bad_pairs(cloud):
    truth = _known()
    target = truth.apply(cloud)
    target[:40] += np.random.default_rng(2).normal(size=(40, 3))  # wrong correspondences
    w = np.ones(len(cloud))
    w[:40] = 0
    fit = umeyama(cloud, target, w)
    np.testing.assert_allclose(fit.apply(cloud[40:]), target[40:], atol=1e-9)
    assert umeyama(cloud, target).rms > 0.1  # unweighted, the outliers pull it off


def test_a_mirrored_target_still_gets_a_rotation(cloud):
    mirrored = cloud * [-1, 1, 1]
    fit = umeyama(cloud, mirrored)
    assert np.linalg.det(fit.rotation) == pytest.approx(1.0)
    assert fit.rms > 0.05  # a rotation cannot fit a reflection


def test_inverse_undoes_the_map(cloud):
    s = _known()
    np.testing.assert_allclose(s.inverse().apply(s.apply(cloud)), cloud, atol=1e-10)


def test_bad_inputs_raise(cloud):
    with pytest.raises(FuseregError, match="equal shape"):
        umeyama(cloud, cloud[:-1])
    with pytest.raises(FuseregError, match="at least 3"):
        umeyama(cloud[:2], cloud[:2])
    with pytest.raises(FuseregError, match="collinear"):
        line = np.outer(np.arange(10.0), [1, 2, 3])
        umeyama(line, line)
    bad = cloud.copy()
    bad[0, 0] = np.nan
    with pytest.raises(FuseregError, match="finite"):
        umeyama(bad, cloud)
    with pytest.raises(FuseregError, match="non-negative"):
        umeyama(cloud, cloud, -np.ones(len(cloud)))
