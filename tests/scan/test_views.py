"""fusereg.scan.views: depth-camera views of one turning Anny body, aligned back into one frame."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fusereg.errors import ConfigError, ShapeError
from fusereg.scan.cleanup import CleanupConfig, clean_point_cloud
from fusereg.scan.scanner import PROFILES, scan_mesh
from fusereg.scan.views import ViewAlignConfig, align_views, merge_views
from fusereg.shapes import PointCloud


@pytest.fixture(scope="module")
def body(anny_body):
    from fusereg.body import random_body

    return anny_body.forward(anny_body.params_of(*random_body(2, anny_body))).mesh("anny_2")


def _views(mesh, angles):
    """Each view as a camera fixed in front of a person who turned by its azimuth: (cleaned
    views, the true transform of each into the first view's frame)."""
    centre = 0.5 * (mesh.vertices.min(axis=0) + mesh.vertices.max(axis=0))
    views, truth = [], []
    for k, angle in enumerate(angles):
        scan = scan_mesh(mesh, dataclasses.replace(PROFILES["depth_camera"], azimuths_deg=(angle,), distance=3.2), seed=k)
        R = Rotation.from_rotvec(np.radians(angles[0] - angle) * scan.up).as_matrix()
        shift = np.zeros(3) if k == 0 else np.array([0.04, -0.03, 0.02]) * k
        points = (scan.points - centre) @ R.T + centre + shift
        views.append(clean_point_cloud(PointCloud(points, name=f"view{k}"), CleanupConfig(units="m"))[0])
        back = np.eye(4)
        back[:3, :3] = R.T
        back[:3, 3] = centre - R.T @ (centre + shift)
        truth.append(back)
    return views, truth


def test_views_of_a_turning_person_are_aligned_into_the_first_ones_frame(body):
    views, truth = _views(body, (0.0, 60.0, 120.0))
    alignment = align_views(views)
    assert alignment.transforms.shape == (3, 4, 4) and np.allclose(alignment.transforms[0], np.eye(4))
    for view, T, true in zip(views, alignment.transforms, truth):
        placed = view.points @ T[:3, :3].T + T[:3, 3]
        right = view.points @ true[:3, :3].T + true[:3, 3]
        assert np.linalg.norm(placed - right, axis=1).mean() < 0.015
    assert (alignment.fitness[1:] > 0.35).all() and (alignment.violation < 0.05).all()
    merged = merge_views(views, alignment)
    assert len(merged.points) == sum(len(v.points) for v in views) and merged.normals is not None
    assert set(alignment.to_dict()) == {"transforms", "fitness", "rmse_mm", "turns_deg", "free_space_violation"}


def test_views_that_share_no_surface_are_refused_not_guessed(body):
    views, _ = _views(body, (0.0, 180.0))  # front and back: nothing both cameras saw
    with pytest.raises(ShapeError, match="share too little surface"):
        align_views(views)


def test_views_already_in_one_frame_are_merged_as_they_are(body):
    views, _ = _views(body, (0.0, 0.0))
    alignment = align_views(views, aligned=True)
    assert np.allclose(alignment.transforms, np.eye(4)) and (alignment.fitness == 1).all()


@pytest.mark.parametrize("field, value", [("angle_step", 0.0), ("fine_distance", -1.0), ("min_fitness", 1.5), ("coarse_iterations", 0)])
def test_alignment_settings_are_checked(field, value):
    with pytest.raises(ConfigError, match=f"views.{field}" if field != "coarse_iterations" else "iterations"):
        ViewAlignConfig(**{field: value})
