"""The truth-free verdict on volume maps (fusereg.correspondence.verdict): a right map keeps its
neighbourhoods' orientation, a mirrored or left/right-swapped one does not, and landmarks must
land near their namesakes."""

import numpy as np
import pytest

from fusereg.correspondence.verdict import (
    VerdictConfig,
    embedding_residual,
    judge_map,
    judge_volume_map,
    orientation_flips,
    tangent_orientation_flips,
)
from fusereg.embedding import EmbeddingSpec, GeodesicEmbedding, compute_gfe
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


@pytest.mark.parametrize(
    "bad",
    [{"max_flipped": 0}, {"max_flipped": 1.5}, {"max_landmark_error": 0}, {"neighbours": 2}, {"samples": 0}, {"max_far_residual": 1}, {"residual_far": 0}, {"max_residual": 0}, {"chirality_margin": 1}],
)
def test_bad_thresholds_are_refused(bad):
    with pytest.raises(ConfigError, match="verdict"):
        VerdictConfig(**bad)


# --- surface maps --------------------------------------------------------------------------


def _ellipsoid_surface(n=3000, seed=0):
    # Points on an ellipsoid with outward normals: a closed surface, mirror-symmetric in x.
    rng = np.random.default_rng(seed)
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    axes = np.array([0.5, 0.3, 0.2])
    points = u * axes
    normals = points / axes**2
    return points, normals / np.linalg.norm(normals, axis=1, keepdims=True)


def test_surface_orientation_kept_by_a_rigid_motion_and_reversed_by_a_mirror():
    p, n = _ellipsoid_surface()
    c, s = np.cos(0.7), np.sin(0.7)
    r = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    assert tangent_orientation_flips(p, n, p @ r.T + 1.0, n @ r.T) == 0.0
    # The mirror image of each point on the same surface, with that point's outward normal: a
    # left/right swap, which keeps every normal outward and reverses every tangent plane.
    mirrored, mirrored_n = p * [-1, 1, 1], n * [-1, 1, 1]
    assert tangent_orientation_flips(p, n, mirrored, mirrored_n) > 0.95


def test_surface_orientation_is_not_fooled_by_a_collapsed_or_noisy_map():
    p, n = _ellipsoid_surface()
    rng = np.random.default_rng(2)
    assert tangent_orientation_flips(p, n, np.zeros_like(p), n) == 0.0
    noisy = p + rng.normal(scale=0.005, size=p.shape)
    assert tangent_orientation_flips(p, n, noisy, n) < 0.05


def test_embedding_residual_is_the_mean_of_the_worst_channel():
    s = np.array([[0.0, 0.0], [1.0, 1.0]])
    t = np.array([[0.0, 0.5], [1.0, 0.0]])
    assert embedding_residual(s, t, np.array([0, 0])) == pytest.approx((0.5 + 1.0) / 2)
    assert embedding_residual(s, s, np.array([0, 1])) == 0.0


def test_judge_map_fails_a_mirrored_surface_map_and_a_map_far_in_the_embedding():
    from fusereg.shapes import PointCloud

    p, n = _ellipsoid_surface()
    cloud = PointCloud(p, n, name="ellipsoid")
    ids = np.arange(len(p))
    spec = EmbeddingSpec(landmarks=("a", "b"), orientation_weight=0.0)
    values = np.column_stack([np.linalg.norm(p - p[0], axis=1), np.linalg.norm(p - p[1], axis=1)])
    gfe = GeodesicEmbedding(values, 1.0, spec)
    ok = judge_map(cloud, cloud, ids, gfe, gfe)
    assert ok.plausible and ok.residual == 0.0 and ok.coverage == 1.0 and ok.chirality == {}  # not a person
    mirror = np.argmin(np.linalg.norm(p[:, None] * [-1, 1, 1] - p[None], axis=2), axis=1)
    bad = judge_map(cloud, cloud, mirror)
    assert not bad.plausible and "left and right" in bad.reasons[0]
    # A residual everywhere below the far one is the noise of a right map; beyond it on a few
    # percent of the points, the geodesics disagree there.
    near = judge_map(cloud, cloud, ids, gfe, GeodesicEmbedding(values + 0.2, 1.0, spec))
    assert near.plausible and near.to_dict()["residual"] == 0.2 and near.far_residual_share == 0.0
    off = judge_map(cloud, cloud, ids, gfe, GeodesicEmbedding(values + 0.3, 1.0, spec))  # everywhere a little: labels on other parts
    assert not off.plausible and "on average" in off.reasons[0]
    shifted = values.copy()
    shifted[:300] += 0.7  # 10 % of the points
    far = judge_map(cloud, cloud, ids, gfe, GeodesicEmbedding(shifted, 1.0, spec))
    assert not far.plausible and "10.0% of the source's points" in far.reasons[0] and far.far_residual_share == 0.1


def test_judge_map_refuses_a_collapsed_map_when_asked_for_coverage():
    from fusereg.shapes import PointCloud

    p, n = _ellipsoid_surface()
    cloud = PointCloud(p, n)
    found = judge_map(cloud, cloud, np.zeros(len(p), dtype=int), config=VerdictConfig(min_coverage=0.1))
    assert not found.plausible and "collapsed" in found.reasons[-1]


def _relabelled(lm, swap):
    where = dict(zip(lm.names, lm.indices))
    return Landmarks(lm.names, [where[swap.get(n, n)] for n in lm.names])


@pytest.mark.parametrize("seed", [6, 8])  # sitting; standing on one leg, a foot at the other knee
def test_a_persons_labelling_has_a_handedness_and_a_mirrored_one_the_other(anny_body, seed):
    from fusereg.body.poses import hard_body
    from fusereg.geometry.differential import outward_normals

    name, params = hard_body(seed, body=anny_body)
    mesh = anny_body.forward(params).mesh(name)
    lm = anny_body.landmarks(mesh)
    normals = outward_normals(mesh)
    spec = EmbeddingSpec()
    right = judge_map(mesh, mesh, np.arange(len(mesh.points)), *(compute_gfe(mesh, lm, spec),) * 2, lm, lm)
    assert right.plausible and right.chirality["source"] > 0.3, right.reasons
    hands = {"left_hand": "right_hand", "right_hand": "left_hand"}
    for swap in (hands, {**hands, "left_foot": "right_foot", "right_foot": "left_foot"}):
        wrong = _relabelled(lm, swap)
        found = judge_map(mesh, mesh, np.arange(len(mesh.points)), compute_gfe(mesh, lm, spec), compute_gfe(mesh, wrong, spec), lm, wrong, source_normals=normals, target_normals=normals)
        assert not found.plausible and found.chirality["target"] < -0.3
        assert any("opposite handedness" in r and "check the target's landmark file" in r for r in found.reasons)
        # Both mirrored alike: the map between them is right.
        both = compute_gfe(mesh, wrong, spec)
        assert judge_map(mesh, mesh, np.arange(len(mesh.points)), both, both, wrong, wrong, source_normals=normals, target_normals=normals).plausible
