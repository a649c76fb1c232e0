"""fusereg.viz: colours of a map and off-screen pictures."""

import numpy as np
import pytest
import trimesh
from PIL import Image

from fusereg.landmarks.format import Landmarks
from fusereg.viz import correspondence_colors, pulled_back_colors, render_correspondence, render_error

BACKGROUND = np.array([255, 255, 255])


def _painted(img: np.ndarray) -> np.ndarray:
    """(H, W) mask of pixels that are neither background nor grey text."""
    rgb = img[..., :3].astype(int)
    return (np.abs(rgb - BACKGROUND).sum(-1) > 30) & (rgb.max(-1) - rgb.min(-1) > 25)


@pytest.fixture(scope="module")
def ellipsoid_mesh():
    m = trimesh.creation.icosphere(subdivisions=3)
    return m.vertices * [0.4, 0.3, 1.0], m.faces


# --- colours -----------------------------------------------------------------------------------


def test_correspondence_colors_are_smooth_and_in_range(ellipsoid_mesh):
    pts, faces = ellipsoid_mesh
    c = correspondence_colors(pts)
    assert c.shape == pts.shape and c.min() >= 0.1 - 1e-12 and c.max() <= 0.95 + 1e-12
    # each channel follows its coordinate (monotone), so neighbours get similar colours
    for k in range(3):
        order = np.argsort(pts[:, k])
        assert (np.diff(c[order, k]) >= -1e-12).all()
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]]])
    assert np.abs(c[edges[:, 0]] - c[edges[:, 1]]).max() < 0.2


def test_correspondence_colors_ignore_a_stray_point(ellipsoid_mesh):
    pts, _ = ellipsoid_mesh
    with_outlier = np.vstack([pts, [[100.0, 0.0, 0.0]]])
    np.testing.assert_allclose(correspondence_colors(with_outlier)[:-1, 0], correspondence_colors(pts)[:, 0], atol=0.1)


def test_pulled_back_colors(ellipsoid_mesh):
    pts, _ = ellipsoid_mesh
    idx = np.random.default_rng(0).integers(0, len(pts), size=50)
    np.testing.assert_array_equal(pulled_back_colors(pts, idx), correspondence_colors(pts)[idx])
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        correspondence_colors(pts[:, :2])


# --- pictures ----------------------------------------------------------------------------------


def test_render_correspondence_png(ellipsoid_mesh, tmp_path):
    pts, faces = ellipsoid_mesh
    lm = Landmarks(("a", "b"), [0, 10])
    path = render_correspondence(pts, faces, pts + 5.0, faces, np.arange(len(pts)), tmp_path / "map.png", lm, lm, title="identity")
    assert path == tmp_path / "map.png" and path.stat().st_size > 10_000
    img = np.asarray(Image.open(path))
    assert img.shape[:2] == (900, 1600)
    painted = _painted(img)
    # two panels (front, back), each with the source on the left and the target on the right
    for quarter in range(4):
        assert painted[:, quarter * 400 : (quarter + 1) * 400].mean() > 0.01, quarter
    assert [p.name for p in tmp_path.iterdir()] == ["map.png"]


def test_render_correspondence_of_point_clouds(ellipsoid_mesh, tmp_path):
    pts, _ = ellipsoid_mesh
    rng = np.random.default_rng(0)
    index = rng.integers(0, len(pts[::2]), len(pts))
    path = render_correspondence(pts, None, pts[::2], None, index, tmp_path / "clouds.png", up=(0, 0, 1), front=(0, -1, 0))
    img = np.asarray(Image.open(path))
    assert img.shape[:2] == (900, 1600) and _painted(img).mean() > 0.01


def test_render_error_png(ellipsoid_mesh, tmp_path):
    pts, faces = ellipsoid_mesh
    err = np.abs(pts[:, 2])
    path = render_error(pts, faces, err, tmp_path / "err.png", title="error", label="height")
    img = np.asarray(Image.open(path))
    assert img.shape[:2] == (900, 1600) and _painted(img).mean() > 0.01
    # high values (the ends) dark red, low values (the waist) pale: compare the green channel
    # along the painted part of the front panel's middle column
    mid = int(np.median(np.nonzero(_painted(img)[:, :800].any(axis=0))[0]))
    rows = np.nonzero(_painted(img)[:, mid])[0]
    green = img[rows, mid, 1].astype(float)
    top, waist = green[: len(rows) // 10].mean(), green[len(rows) * 9 // 20 : len(rows) * 11 // 20].mean()
    assert waist > top + 80, (top, waist)


def test_render_error_shows_the_unsupported_part_of_a_fit_in_blue(ellipsoid_mesh, tmp_path):
    # One side's points over the whole fitted surface: the other side drawn blue (the guess).
    pts, faces = ellipsoid_mesh
    half = pts[:, 0] > 0
    unseen = pts[:, 0] < -0.05
    plain = np.asarray(Image.open(render_error(pts[half], None, np.ones(half.sum()), tmp_path / "a.png")))
    shown = np.asarray(Image.open(render_error(pts[half], None, np.ones(half.sum()), tmp_path / "b.png", guess=(pts, faces, unseen))))
    blue = lambda img: ((img[..., 2].astype(int) - img[..., 0].astype(int)) > 25).mean()
    assert blue(shown) > blue(plain) + 0.005


def test_render_argument_errors(ellipsoid_mesh, tmp_path):
    pts, faces = ellipsoid_mesh
    n = len(pts)
    with pytest.raises(ValueError, match=f"target_index has 3 entries, the source has {n}"):
        render_correspondence(pts, faces, pts, faces, np.arange(3), tmp_path / "a.png")
    with pytest.raises(ValueError, match=r"must lie in \[0,"):
        render_correspondence(pts, faces, pts, faces, np.full(n, n), tmp_path / "b.png")
    with pytest.raises(ValueError, match="errors has 2 entries"):
        render_error(pts, faces, np.zeros(2), tmp_path / "c.png")
    with pytest.raises(ValueError, match="parallel"):
        render_error(pts, faces, np.zeros(n), tmp_path / "d.png", up=(0, 0, 1), front=(0, 0, 2))
    assert list(tmp_path.iterdir()) == []


def test_body_view_faces_the_way_the_body_does():
    from fusereg.landmarks.format import HUMAN_LANDMARKS, Landmarks
    from fusereg.viz import body_view

    # A FAUST-like body: y up, facing +z, so its left hand is at +x.
    pts = {"head_top": (0, 1.7, 0.05), "right_hand": (-0.8, 1.0, 0.1), "left_hand": (0.8, 1.0, 0.1), "right_foot": (-0.1, 0, 0.1), "left_foot": (0.1, 0, 0.1)}
    points = np.array([pts[n] for n in HUMAN_LANDMARKS], dtype=float)
    lm = Landmarks(HUMAN_LANDMARKS, np.arange(5))
    up, front = body_view(points, lm)
    np.testing.assert_allclose(up, [0, 1, 0], atol=0.05)
    np.testing.assert_allclose(front, [0, 0, 1], atol=0.05)
    assert abs(up @ front) < 1e-9
    # Swapping the hands turns the body around.
    swapped = points.copy()
    swapped[[1, 4]] = swapped[[4, 1]]
    assert body_view(swapped, lm)[1] @ [0, 0, 1] < -0.99
    assert body_view(points, Landmarks(("a", "b"), [0, 1])) == (None, None)


def test_a_fitted_body_shows_its_own_up_and_front_whatever_the_files_axes():
    from scipy.spatial.transform import Rotation

    from fusereg.landmarks.format import HUMAN_LANDMARKS, Landmarks
    from fusereg.shapes import TriangleMesh
    from fusereg.viz import _turned, body_view, fitted_view

    # A template body: z up, facing -y (Anny's frame), its five landmarks and a few more points.
    rng = np.random.default_rng(0)
    marks = np.array([(0, 0, 1.7), (-0.7, -0.05, 1.0), (-0.1, -0.1, 0), (0.1, -0.1, 0), (0.7, -0.05, 1.0)], dtype=float)
    points = np.vstack([marks, rng.normal(0, 0.2, (50, 3)) + [0, 0, 0.9]])
    template = TriangleMesh(points, np.array([[5, 6, 7]]))
    lm = Landmarks(HUMAN_LANDMARKS, np.arange(5))
    camera = Rotation.from_euler("x", 90, degrees=True).as_matrix()  # a camera's frame: up along -y
    fitted = points @ camera.T + [0.3, 1.0, 2.0]
    up, front = fitted_view(fitted, template, lm)
    np.testing.assert_allclose(up, camera @ body_view(points, lm)[0], atol=1e-6)
    np.testing.assert_allclose(front, camera @ body_view(points, lm)[1], atol=1e-6)
    # Turned by its own view into the template's, the fitted body stands like the template.
    back = _turned(fitted - fitted.mean(axis=0), (up, front), *body_view(points, lm))
    np.testing.assert_allclose(back, points - points.mean(axis=0), atol=1e-6)
