"""The truth-free verdict on volume maps (fusereg.correspondence.verdict): a right map keeps its
neighbourhoods' orientation, a mirrored or left/right-swapped one does not, and landmarks must
land near their namesakes."""

import numpy as np
import pytest

from fusereg.correspondence.verdict import VerdictConfig, judge_volume_map, orientation_flips
from fusereg.errors import ConfigError
from fusereg.landmarks.format import Landmarks


def _solid(n=4000, seed=0):
    # An elongated blob of points, like a limb: no symmetry the test relies on.
    return np.random.default_rng(seed).normal(size=(n, 3)) * [0.5, 0.2, 0.1]


def test_a_rigid_motion_keeps_every_neighbourhood_and_a_mirror_reverses_them():
    x = _solid()
    c, s = np.cos(0.7), np.sin(0.7)
    rotated = x @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T + [1.0, 2.0, 3.0]
    assert orientation_flips(x, rotated) == 0.0
    assert orientation_flips(x, x * [-1, 1, 1]) == 1.0


def test_noise_on_the_map_costs_little_and_a_shuffled_map_about_half():
    x = _solid()
    rng = np.random.default_rng(1)
    noisy = x + rng.normal(scale=0.01, size=x.shape)  # about a tenth of a neighbourhood's size
    assert orientation_flips(x, noisy) < 0.1
    assert 0.35 < orientation_flips(x, x[rng.permutation(len(x))]) < 0.65


def test_a_map_onto_one_point_counts_as_kept():
    x = _solid(500)
    assert orientation_flips(x, np.zeros_like(x)) == 0.0


class _Volume:
    def __init__(self, vertices):
        self.vertices = vertices


def test_judge_fails_a_mirrored_map_and_says_why():
    x = _solid()
    v = _Volume(x)
    ids = np.arange(len(x))
    ok = judge_volume_map(v, v, ids)
    assert ok.plausible and ok.flipped_share == 0 and ok.reasons == ()
    bad = judge_volume_map(v, _Volume(x * [1, -1, 1]), ids)
    assert not bad.plausible
    assert "inside out" in bad.reasons[0] and "mislabelled" in bad.reasons[0]
    assert bad.to_dict()["status"] == "failed"


def test_judge_checks_that_landmarks_land_on_their_namesakes():
    x = _solid()
    v = _Volume(x)
    far = int(np.argmax(x[:, 0]))
    near = int(np.argmin(x[:, 0]))
    lm = Landmarks(("head_top", "left_hand"), np.array([far, near]))
    assert judge_volume_map(v, v, np.arange(len(x)), lm, lm).plausible
    # The target names its head where the source's hand is: the map (the identity) cannot carry it.
    other = Landmarks(("left_hand", "head_top"), np.array([far, near]))
    found = judge_volume_map(v, v, np.arange(len(x)), lm, other)
    assert not found.plausible
    assert "head_top" in found.reasons[0] and found.landmark_errors["head_top"] > 0.5


@pytest.mark.parametrize("bad", [{"max_flipped": 0}, {"max_flipped": 1.5}, {"max_landmark_error": 0}, {"neighbours": 2}, {"samples": 0}])
def test_bad_thresholds_are_refused(bad):
    with pytest.raises(ConfigError, match="verdict"):
        VerdictConfig(**bad)
