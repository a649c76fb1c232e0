"""Off-screen pictures of shapes and maps (PyVista / VTK, headless through EGL).

- :func:`correspondence_colors`: a smooth colour per point from its normalized coordinates; a map
  is shown by painting the target with them and pulling them back to the source.
- :func:`render_correspondence`: source and target side by side, from the front and from behind.
- :func:`render_error`: a per-point heat map on one shape, with a colour bar.

Shapes are plain arrays: points (N, 3) and faces (M, 3), or faces None for a point cloud (drawn
as small spheres). The view is chosen from the shapes' extent: the longest axis points up and
the camera looks along the thinnest (for an Anny body, z up, seen from -y: the front); both can
be given instead. PNGs are
written atomically. PyVista is imported inside the functions, so importing this module is cheap.
"""

from __future__ import annotations

import dataclasses
import os
import tempfile
from pathlib import Path

import numpy as np

from fusereg.tolerances import DIRECTION, TINY

__all__ = ["Picture", "picture_of", "body_view", "fitted_view", "correspondence_colors", "pulled_back_colors", "render_correspondence", "render_error", "render_volumes", "LANDMARK_COLORS"]

# VTK's default X11 window fails without a display; EGL renders on the GPU or Mesa headless.
os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")

#: Colour of the i-th landmark on every shape (so the same landmark looks the same on both).
LANDMARK_COLORS = ("#e6194b", "#3cb44b", "#4363d8", "#f58231", "#911eb4", "#42d4f4", "#f032e6", "#bfef45")

_WINDOW = (1600, 900)


@dataclasses.dataclass(frozen=True)
class Picture:
    """A rendered image held in memory: ``png`` is the bytes of a PNG file."""

    png: bytes

    def save(self, path: str | Path) -> Path:
        """Write the PNG atomically."""
        from fusereg.io import atomic_path

        with atomic_path(path) as tmp:
            Path(tmp).write_bytes(self.png)
        return Path(path)


_GUESS = np.array([0.15, 0.4, 1.0])  # a fitted surface no scan point supports
_SUPPORTED = np.array([0.8, 0.8, 0.8])


def picture_of(render, *args, **kwargs) -> Picture:
    """Call a ``render_*`` function of this module into a temporary PNG and return the image."""
    with tempfile.TemporaryDirectory(prefix="fusereg-render-") as tmp:
        path = render(*args, path=Path(tmp) / "picture.png", **kwargs)
        return Picture(Path(path).read_bytes())


_BACKGROUND = "white"


def correspondence_colors(points: np.ndarray) -> np.ndarray:
    """(N, 3) RGB in [0, 1] varying smoothly over ``points`` (N, 3).

    Each coordinate is normalized to [0, 1] over the shape's 1st-99th percentile range (robust to
    stray points), then mapped through a smooth ramp so the colours stay saturated.
    """
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"expected points of shape (N, 3), got {points.shape}")
    lo, hi = np.percentile(points, [1, 99], axis=0)
    u = np.clip((points - lo) / np.maximum(hi - lo, TINY), 0.0, 1.0)
    return 0.1 + 0.85 * (3 * u**2 - 2 * u**3)  # smoothstep: keeps the ends apart and the middle vivid


def pulled_back_colors(target_points: np.ndarray, target_index: np.ndarray) -> np.ndarray:
    """(N_source, 3) colours of the matched target points: the source as the map sees it."""
    return correspondence_colors(target_points)[np.asarray(target_index)]


def _indices(landmarks) -> np.ndarray | None:
    if landmarks is None:
        return None
    return np.asarray(getattr(landmarks, "indices", landmarks), dtype=np.int64).ravel()


def body_view(points: np.ndarray, landmarks) -> tuple[np.ndarray | None, np.ndarray | None]:
    """(up, front) of a human body from its landmarks, or (None, None) when they are not there.

    up runs from the feet to the head top; front is (left hand - right hand) x up, the side the
    body faces (true for any body whose hands are not crossed). Better than the extent guess of
    :func:`_frame`, which cannot tell front from back.
    """
    names = tuple(getattr(landmarks, "names", ()))
    if not {"head_top", "left_hand", "right_hand"} <= set(names):
        return None, None
    p = {n: np.asarray(points, dtype=np.float64)[i] for n, i in zip(names, landmarks.indices)}
    feet = [p[n] for n in ("left_foot", "right_foot") if n in p]
    up = p["head_top"] - (np.mean(feet, axis=0) if feet else np.asarray(points).mean(axis=0))
    up = up / np.linalg.norm(up)
    front = np.cross(p["left_hand"] - p["right_hand"], up)
    front = front - (front @ up) * up
    if np.linalg.norm(front) < DIRECTION:
        return up, None
    return up, front / np.linalg.norm(front)


def fitted_view(vertices: np.ndarray, template, template_landmarks) -> tuple[np.ndarray | None, np.ndarray | None]:
    """(up, front) of a fitted body (``vertices`` (N, 3), the template's topology): the template's
    :func:`body_view` turned by the rotation that best takes the template onto the fit (Kabsch
    over every vertex). Unlike the fit's own landmarks, it holds with hands crossed or on the
    head, and unlike a scan's extents, it knows front from back and any file's up axis."""
    from fusereg.geometry.alignment import umeyama

    up, front = body_view(template.vertices, template_landmarks)
    if up is None or front is None:
        return None, None
    rotation = umeyama(template.vertices, vertices, with_scale=False).rotation
    return rotation @ up, rotation @ front


def _turned(points: np.ndarray, view: tuple, up: np.ndarray, front: np.ndarray) -> np.ndarray:
    """``points`` turned so that their own ``view`` (up, front) lies along ``up``, ``front``."""

    def basis(u, f):
        u = np.asarray(u, dtype=np.float64) / np.linalg.norm(u)
        f = np.asarray(f, dtype=np.float64) - (np.asarray(f) @ u) * u
        f = f / np.linalg.norm(f)
        return np.column_stack([u, f, np.cross(u, f)])

    rotation = basis(up, front) @ basis(*view).T
    return points @ rotation.T


def _frame(points: np.ndarray, up=None, front=None) -> tuple[np.ndarray, np.ndarray]:
    """(up, front) unit vectors of the view; the first panel's camera sits on the front side.

    Unless given, up is the coordinate axis of largest spread (standard deviation, which a limb
    sticking out barely moves), and front the negative axis of least spread among the other two.
    """
    spread = np.asarray(points, dtype=np.float64).std(axis=0)
    eye = np.eye(3)
    up = eye[int(np.argmax(spread))] if up is None else np.asarray(up, dtype=np.float64)
    up = up / np.linalg.norm(up)
    if front is None:
        others = [a for a in range(3) if a != int(np.argmax(np.abs(up)))]
        front = -eye[min(others, key=lambda a: spread[a])]
    front = np.asarray(front, dtype=np.float64)
    front = front - (front @ up) * up
    if np.linalg.norm(front) < DIRECTION:
        raise ValueError("the view's front direction must not be parallel to its up direction")
    return up, front / np.linalg.norm(front)


def _polydata(points: np.ndarray, faces: np.ndarray | None):
    import pyvista as pv

    if faces is None:
        return pv.PolyData(np.asarray(points, dtype=np.float64))
    return pv.PolyData.from_regular_faces(np.asarray(points, dtype=np.float64), np.asarray(faces, dtype=np.int64))


def _add_shape(plotter, points, faces, offset, colors=None, scalars=None, **kw) -> None:
    mesh = _polydata(points + offset, faces)
    style = {"smooth_shading": True} if faces is not None else {"render_points_as_spheres": True, "point_size": 5}
    if colors is not None:
        mesh.point_data["rgb"] = (np.clip(colors, 0, 1) * 255).astype(np.uint8)
        plotter.add_mesh(mesh, scalars="rgb", rgb=True, **style, **kw)
    else:
        mesh.point_data["value"] = scalars
        plotter.add_mesh(mesh, scalars="value", **style, **kw)


def _add_landmarks(plotter, points, offset, landmarks, radius) -> None:
    import pyvista as pv

    for k, i in enumerate(_indices(landmarks)):
        plotter.add_mesh(pv.Sphere(radius=radius, center=points[i] + offset), color=LANDMARK_COLORS[k % len(LANDMARK_COLORS)])


def _centered(points: np.ndarray) -> np.ndarray:
    points = np.asarray(points, dtype=np.float64)
    return points - 0.5 * (points.min(axis=0) + points.max(axis=0))


def _finish_panel(plotter, col: int, look: np.ndarray, up: np.ndarray, title: str | None) -> None:
    """Label a front (col 0) or back panel, put the title on the first, and aim its camera."""
    plotter.add_text("front" if col == 0 else "back", position="lower_edge", font_size=10, color="black")
    if title and col == 0:
        plotter.add_text(title, position="upper_left", font_size=12, color="black")
    plotter.view_vector(-look, viewup=up)
    plotter.reset_camera()


def _screenshot(plotter, path: str | Path) -> Path:
    from fusereg.io import atomic_path

    path = Path(path)
    try:
        with atomic_path(path) as tmp:
            plotter.screenshot(tmp)
    finally:
        plotter.close()
    return path


def render_correspondence(
    source_points: np.ndarray,
    source_faces: np.ndarray | None,
    target_points: np.ndarray,
    target_faces: np.ndarray | None,
    target_index: np.ndarray,
    path: str | Path,
    landmarks_src=None,
    landmarks_tgt=None,
    title: str | None = None,
    *,
    up=None,
    front=None,
    source_view=None,
) -> Path:
    """PNG of a map: target coloured by :func:`correspondence_colors`, source by the pulled-back colours.

    Two panels (front and back), each with the source on the left and the target on the right.

    Args:
        source_points, target_points: (N, 3) and (M, 3) positions.
        source_faces, target_faces: (F, 3) triangles, or None for a point cloud.
        target_index: (N,) matched target point of each source point.
        path: the PNG to write.
        landmarks_src, landmarks_tgt: optional :class:`~fusereg.landmarks.format.Landmarks` or index
            arrays, drawn as spheres (the k-th landmark in the same colour on both).
        title: text at the top.
        up, front: optional (3,) view directions (see module doc; for Anny bodies z up and -y front).
        source_view: optional (up, front) of the source in its own frame: it is turned into the
            view's, so a scan in its file's frame (y up, a camera's y down) stands beside the target.
    """
    import pyvista as pv

    src, tgt = _centered(source_points), _centered(target_points)
    target_index = np.asarray(target_index, dtype=np.int64).ravel()
    if len(target_index) != len(src):
        raise ValueError(f"target_index has {len(target_index)} entries, the source has {len(src)} points")
    if len(target_index) and (target_index.min() < 0 or target_index.max() >= len(tgt)):
        raise ValueError(f"target_index must lie in [0, {len(tgt)})")
    tgt_colors = correspondence_colors(tgt)
    src_colors = tgt_colors[target_index]
    if source_view is not None and source_view[0] is not None and source_view[1] is not None:
        up, front = _frame(tgt, up, front)
        src = _centered(_turned(src, source_view, up, front))
    up, front = _frame(np.concatenate([src, tgt]), up, front)
    size = max(np.ptp(src, axis=0).max(), np.ptp(tgt, axis=0).max())
    radius = 0.018 * size

    plotter = pv.Plotter(off_screen=True, window_size=_WINDOW, shape=(1, 2), border=False)
    plotter.set_background(_BACKGROUND)
    for col, look in enumerate((-front, front)):  # camera in front, then behind
        plotter.subplot(0, col)
        right = np.cross(look, up)  # screen right
        # Half-widths on screen; the gap keeps the two apart by 10% of the larger shape.
        half_gap = 0.5 * (np.abs(src @ right).max() + np.abs(tgt @ right).max()) + 0.05 * size
        off_src, off_tgt = -half_gap * right, half_gap * right
        _add_shape(plotter, src, source_faces, off_src, colors=src_colors)
        _add_shape(plotter, tgt, target_faces, off_tgt, colors=tgt_colors)
        if landmarks_src is not None:
            _add_landmarks(plotter, src, off_src, landmarks_src, radius)
        if landmarks_tgt is not None:
            _add_landmarks(plotter, tgt, off_tgt, landmarks_tgt, radius)
        plotter.add_text(("front" if col == 0 else "back") + ":  source (pulled-back colours)  |  target", position="lower_edge", font_size=10, color="black")
        if title and col == 0:
            plotter.add_text(title, position="upper_left", font_size=12, color="black")
        plotter.view_vector(-look, viewup=up)
        plotter.reset_camera()
        plotter.camera.zoom(1.15)
    return _screenshot(plotter, path)


def render_error(
    points: np.ndarray,
    faces: np.ndarray | None,
    errors: np.ndarray,
    path: str | Path,
    title: str | None = None,
    label: str = "error",
    clim: tuple[float, float] | None = None,
    *,
    up=None,
    front=None,
    guess: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
) -> Path:
    """PNG heat map of a per-point value (e.g. a map's error at each source point), front and back.

    Args:
        points: (N, 3) positions; faces: (F, 3) triangles or None for a point cloud.
        errors: (N,) values; low is pale, high is dark red.
        path: the PNG to write.
        title: text at the top; label: the colour bar's title.
        clim: colour range (default: 0 to the 99th percentile, so a few outliers do not wash
            out the rest).
        up, front: optional (3,) view directions, as in :func:`render_correspondence`.
        guess: optional (vertices (V, 3), faces, unseen (V,) bool) of a fitted surface in the
            points' frame, drawn translucent behind them: grey where the points support it,
            blue where they do not (the fit's guess).
    """
    import pyvista as pv

    points = np.asarray(points, dtype=np.float64)
    centre = 0.5 * (points.min(axis=0) + points.max(axis=0))
    pts = points - centre
    errors = np.asarray(errors, dtype=np.float64).ravel()
    if len(errors) != len(pts):
        raise ValueError(f"errors has {len(errors)} entries, the shape has {len(pts)} points")
    if clim is None:
        finite = errors[np.isfinite(errors)]
        top = float(np.percentile(finite, 99)) if len(finite) else 1.0
        clim = (0.0, top if top > 0 else 1.0)
    up, front = _frame(pts, up, front)

    plotter = pv.Plotter(off_screen=True, window_size=_WINDOW, shape=(1, 2), border=False)
    plotter.set_background(_BACKGROUND)
    for col, look in enumerate((-front, front)):
        plotter.subplot(0, col)
        _add_shape(
            plotter,
            pts,
            faces,
            np.zeros(3),
            scalars=errors,
            cmap="YlOrRd",
            clim=clim,
            show_scalar_bar=col == 1,
            scalar_bar_args={"title": label, "color": "black", "vertical": True, "fmt": "%.3f"},
        )
        if guess is not None:
            vertices, mesh_faces, unseen = guess
            rgb = np.where(np.asarray(unseen, bool)[:, None], _GUESS, _SUPPORTED)
            _add_shape(plotter, np.asarray(vertices, dtype=np.float64) - centre, mesh_faces, np.zeros(3), colors=rgb, opacity=0.4)
        _finish_panel(plotter, col, look, up, title)
    return _screenshot(plotter, path)


def render_overlay(
    mesh_points: np.ndarray | None,
    mesh_faces: np.ndarray | None,
    points: np.ndarray,
    path: str | Path,
    title: str | None = None,
    colors: np.ndarray | None = None,
    *,
    up=None,
    front=None,
) -> Path:
    """PNG of points over a grey mesh (e.g. a scan over its fitted body), front and back.

    Args:
        mesh_points, mesh_faces: the mesh (None: points only).
        points: (N, 3) the points, drawn small; ``colors`` (N, 3) in [0, 1] (default: blue).
        path: the PNG to write; title: text at the top.
        up, front: optional (3,) view directions, as in :func:`render_correspondence`.
    """
    import pyvista as pv

    pts = np.asarray(points, dtype=np.float64)
    both = pts if mesh_points is None else np.vstack([pts, mesh_points])
    centre = 0.5 * (both.min(axis=0) + both.max(axis=0))
    up, front = _frame(both - centre, up, front)
    plotter = pv.Plotter(off_screen=True, window_size=_WINDOW, shape=(1, 2), border=False)
    plotter.set_background(_BACKGROUND)
    for col, look in enumerate((-front, front)):
        plotter.subplot(0, col)
        if mesh_points is not None:
            plotter.add_mesh(_polydata(np.asarray(mesh_points) - centre, mesh_faces), color="lightgrey", smooth_shading=True)
        cloud = _polydata(pts - centre, None)
        if colors is not None:
            cloud.point_data["rgb"] = (np.clip(colors, 0, 1) * 255).astype(np.uint8)
            plotter.add_mesh(cloud, scalars="rgb", rgb=True, render_points_as_spheres=True, point_size=3)
        else:
            plotter.add_mesh(cloud, color="royalblue", render_points_as_spheres=True, point_size=3)
        _finish_panel(plotter, col, look, up, title)
    return _screenshot(plotter, path)


def render_volumes(source, target, target_index: np.ndarray, path: str | Path, title: str | None = None, *, up=None, front=None) -> Path:
    """PNG of a map between two tet meshes (:class:`~fusereg.volume.tetmesh.TetMesh`): each cut
    by the plane through its middle that faces the camera, the target's tets coloured by
    position, the source's by the colours the map pulls back, each inside its faint surface."""
    import pyvista as pv

    target_index = np.asarray(target_index, dtype=np.int64).ravel()
    if len(target_index) != len(source.vertices) or (len(target_index) and not 0 <= target_index.min() <= target_index.max() < len(target.vertices)):
        raise ValueError(f"target_index must hold one target vertex in [0, {len(target.vertices)}) per source vertex ({len(source.vertices)})")
    src, tgt = _centered(source.vertices), _centered(target.vertices)
    tgt_colors = correspondence_colors(tgt)
    up, front = _frame(np.concatenate([src, tgt]), up, front)
    right = np.cross(-front, up)  # screen right, the camera on the front side
    size = max(np.ptp(src, axis=0).max(), np.ptp(tgt, axis=0).max())
    half_gap = 0.5 * (np.abs(src @ right).max() + np.abs(tgt @ right).max()) + 0.05 * size
    plotter = pv.Plotter(off_screen=True, window_size=_WINDOW, border=False)
    plotter.set_background(_BACKGROUND)
    for volume, points, colors, offset in ((source, src, tgt_colors[target_index], -half_gap * right), (target, tgt, tgt_colors, half_gap * right)):
        cells = np.column_stack([np.full(len(volume.tets), 4), volume.tets]).ravel()
        grid = pv.UnstructuredGrid(cells, np.full(len(volume.tets), pv.CellType.TETRA, dtype=np.uint8), points + offset)
        grid.point_data["rgb"] = (np.clip(colors, 0, 1) * 255).astype(np.uint8)
        # Drop the half between the camera (on the front side) and the plane: the cut shows the inside.
        cut = grid.clip(normal=front, origin=offset)
        plotter.add_mesh(cut, scalars="rgb", rgb=True)
        _add_shape(plotter, points, volume.boundary_faces, offset, colors=np.full((len(points), 3), 0.6), opacity=0.12)
    plotter.add_text("cut through the middle:  source (pulled-back colours)  |  target", position="lower_edge", font_size=10, color="black")
    if title:
        plotter.add_text(title, position="upper_left", font_size=12, color="black")
    plotter.view_vector(front, viewup=up)
    plotter.reset_camera()
    return _screenshot(plotter, path)
