"""fusereg.body.lbs: linear blend skinning both ways, in numpy and torch, and weights at surface points."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from fusereg.body import random_body
from fusereg.body.lbs import blend_transforms, skin, transfer_weights, unskin
from fusereg.errors import FuseregError


def _transforms(rng, j: int) -> np.ndarray:
    """(j, 4, 4) random rigid transforms."""
    t = np.tile(np.eye(4), (j, 1, 1))
    t[:, :3, :3] = Rotation.from_rotvec(0.5 * rng.normal(size=(j, 3))).as_matrix()
    t[:, :3, 3] = rng.normal(size=(j, 3))
    return t


def test_one_bone_moves_a_point_by_its_transform():
    t = _transforms(np.random.default_rng(0), 1)
    x = np.array([[0.1, -0.2, 0.3]])
    np.testing.assert_allclose(skin(x, np.ones((1, 1)), t), x @ t[0, :3, :3].T + t[0, :3, 3], atol=1e-15)


def test_blended_transforms_are_the_weighted_sum():
    rng = np.random.default_rng(1)
    t, w = _transforms(rng, 4), rng.dirichlet(np.ones(4), 10)
    np.testing.assert_allclose(blend_transforms(w, t), (w[:, :, None, None] * t[None]).sum(axis=1), atol=1e-15)


def test_torch_and_numpy_skin_agree():
    rng = np.random.default_rng(2)
    t, w, x = _transforms(rng, 6), rng.dirichlet(np.ones(6), 50), rng.normal(size=(50, 3))
    out = skin(torch.as_tensor(x), torch.as_tensor(w), torch.as_tensor(t))
    assert isinstance(out, torch.Tensor) and out.dtype == torch.float64
    np.testing.assert_allclose(out.numpy(), skin(x, w, t), atol=1e-14)


def test_torch_skin_is_differentiable():
    rng = np.random.default_rng(3)
    x = torch.tensor(rng.normal(size=(5, 3)), requires_grad=True)
    skin(x, torch.as_tensor(rng.dirichlet(np.ones(2), 5)), torch.as_tensor(_transforms(rng, 2))).sum().backward()
    assert x.grad is not None and torch.isfinite(x.grad).all()


def test_transfer_weights_blend_the_corner_weights():
    faces = np.array([[0, 1, 2], [2, 1, 3]])
    weights = np.array([[1.0, 0.0], [0.0, 1.0], [0.5, 0.5], [0.2, 0.8]])
    out = transfer_weights(weights, faces, np.array([0, 1]), np.array([[0.2, 0.3, 0.5], [1.0, 0.0, 0.0]]))
    np.testing.assert_allclose(out, [[0.2 + 0.25, 0.3 + 0.25], [0.5, 0.5]], atol=1e-15)


# -- on an Anny body ------------------------------------------------------------------------------


def _pose_array(body, pose_dict) -> np.ndarray:
    pose = np.zeros((body.n_joints, 3))
    pose[body.joint_index(list(pose_dict))] = np.array(list(pose_dict.values()))
    return pose


def _random_setup(body, seed):
    """Random surface points' skinning weights and the transforms of a random pose with global motion."""
    rng = np.random.default_rng(seed)
    triangle = rng.integers(0, len(body.faces), 500)
    weights = transfer_weights(body.weights, body.faces, triangle, rng.dirichlet(np.ones(3), 500))
    _, pose_dict = random_body(seed, body)
    params = body.params(pose=_pose_array(body, pose_dict), rotation=rng.normal(size=3), translation=rng.normal(size=3), scale=1.3)
    return rng, weights, body.forward(params)


def test_transferred_weights_are_convex_blends(anny_body):
    _, weights, _ = _random_setup(anny_body, 0)
    assert weights.shape == (500, anny_body.n_joints)
    np.testing.assert_allclose(weights.sum(axis=1), 1.0, atol=1e-9)
    assert (weights >= -1e-12).all()
    # At a corner (barycentric (1, 0, 0)), a surface point has that vertex's weights.
    v = anny_body.faces[10, 0]
    np.testing.assert_allclose(transfer_weights(anny_body.weights, anny_body.faces, np.array([10]), np.array([[1.0, 0, 0]]))[0], anny_body.weights[v])


def test_unskin_then_skin_returns_the_points(anny_body):
    rng, weights, posed = _random_setup(anny_body, 1)
    points = rng.normal(size=(500, 3))
    np.testing.assert_allclose(skin(unskin(points, weights, posed.transforms), weights, posed.transforms), points, atol=1e-9)
    np.testing.assert_allclose(unskin(skin(points, weights, posed.transforms), weights, posed.transforms), points, atol=1e-9)
    # ... and the pose did move them (the test would pass trivially for identity transforms).
    assert np.linalg.norm(skin(points, weights, posed.transforms) - points, axis=1).min() > 0.01


def test_skin_reproduces_the_model_forward_pass(anny_body):
    # numpy LBS of the rest vertices with the forward pass's transforms is the posed body.
    _, _, posed = _random_setup(anny_body, 2)
    np.testing.assert_allclose(skin(posed.rest_vertices, anny_body.weights, posed.transforms), posed.vertices, atol=1e-9)


def test_unskin_refuses_a_singular_blend():
    flip = np.eye(4)
    flip[:3, :3] = Rotation.from_rotvec([0, 0, np.pi]).as_matrix()  # half-and-half with identity: rank 1 in x, y
    with pytest.raises(FuseregError, match="singular"):
        unskin(np.zeros((1, 3)), np.array([[0.5, 0.5]]), np.stack([np.eye(4), flip]))
