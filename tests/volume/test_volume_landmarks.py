"""Landmarks of a volume (fusereg.volume.landmarks): a FAUST body filled with tets, its landmarks
read from the surface's own file (the surface's vertex indices) or detected on its boundary."""

import json

import numpy as np
import pytest

from fusereg.landmarks.format import HUMAN_LANDMARKS, load_landmarks
from fusereg.shapes import load_shape
from fusereg.volume.landmarks import detect_boundary_landmarks, read_boundary_landmarks

SIDES = {"right_hand": "left_hand", "left_hand": "right_hand", "right_foot": "left_foot", "left_foot": "right_foot"}


@pytest.fixture(scope="module")
def faust_volume(faust_dir):
    """tr_reg_000 filled coarsely (about 2k vertices), with the surface and its true landmarks."""
    from fusereg.volume.tetrahedralize import TetrahedralizeConfig, tetrahedralize

    surface = load_shape(faust_dir / "tr_reg_000.off", "mesh")
    volume = tetrahedralize(surface, TetrahedralizeConfig(edge_length_fac=0.03, epsilon=3e-3))
    truth = load_landmarks(faust_dir / "landmarks.json", surface.points, shape_name="tr_reg_000")
    return volume, surface, {n: surface.points[i] for n, i in zip(truth.names, truth.indices)}


def test_a_surface_landmarks_file_lands_on_the_filled_volumes_boundary(faust_dir, faust_volume):
    volume, surface, true = faust_volume
    lm = read_boundary_landmarks(faust_dir / "landmarks.json", volume, surface)
    assert set(lm.indices.tolist()) <= set(volume.boundary_vertices.tolist())
    for name, i in zip(lm.names, lm.indices):
        # The fill stays within its epsilon of the surface, and its boundary vertices are a few cm apart.
        assert np.linalg.norm(volume.vertices[i] - true[name]) < 0.04, name


def _check_detected(volume, lm, true, within):
    assert tuple(lm.names) == HUMAN_LANDMARKS
    assert set(lm.indices.tolist()) <= set(volume.boundary_vertices.tolist())
    for name, i in zip(lm.names, lm.indices):
        d = np.linalg.norm(volume.vertices[i] - true[name])
        assert d < within, (name, d)
        if name in SIDES:  # on its own side, not the mirror's
            assert d < np.linalg.norm(volume.vertices[i] - true[SIDES[name]]), name


def test_landmarks_detected_on_the_boundary_against_a_template(faust_dir, faust_volume):
    volume, _, true = faust_volume
    template = load_shape(faust_dir / "tr_reg_003.off", "mesh")
    template_lm = load_landmarks(faust_dir / "landmarks.json", template.points, shape_name="tr_reg_003")
    lm, detection = detect_boundary_landmarks(volume, template, template_lm)
    # As good as the surface detector on the surface itself (there: 6-10 cm for this pair; the
    # detection tests allow 10 cm for hands and feet).
    _check_detected(volume, lm, true, within=0.12)
    assert 0 <= detection.confidence <= 1
    json.dumps(detection.to_dict())


def test_the_stage_detects_against_anny_without_a_file(faust_volume, anny_body):
    from fusereg.embedding import EmbeddingSpec
    from fusereg.landmarks import detection as ld
    from fusereg.stages import body_template, load_volume_landmarks

    volume, surface, true = faust_volume
    lm = load_volume_landmarks(volume)
    # Anny's landmark definitions are not FAUST's (its foot landmark is not FAUST's toe): the
    # volume's landmarks must be what the surface detector finds on the surface itself, within
    # two of the fill's edges (about 5 cm each here; fTetWild's fills vary run to run).
    template, template_lm = body_template()
    info = ld.template_landmarks(template, template_lm, EmbeddingSpec().solver(template))
    on_surface = ld.detect_landmarks(surface, EmbeddingSpec().solver(surface), info).landmarks
    _check_detected(volume, lm, dict(zip(on_surface.names, surface.points[on_surface.indices])), within=0.10)
