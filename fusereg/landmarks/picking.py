"""Pick a scan's landmarks by clicking them in a PyVista window (for users at a screen).

The clicks are stored as 3D positions in the landmarks JSON format of :mod:`fusereg.landmarks.format`
(positions are snapped to the nearest point when the file is used), so the file works for the
cleaned scan as well as for the raw one.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fusereg.errors import LandmarkError
from fusereg.landmarks.format import HUMAN_LANDMARKS

__all__ = ["picks_to_table", "pick_landmarks"]


def picks_to_table(positions, names=HUMAN_LANDMARKS) -> dict:
    """The landmarks JSON table for clicked ``positions`` (one (3,) per name, in order)."""
    positions = [np.asarray(p, dtype=np.float64).ravel() for p in positions]
    if len(positions) != len(names):
        raise LandmarkError(f"picked {len(positions)} points, need {len(names)}: {', '.join(names)}")
    if any(p.shape != (3,) or not np.isfinite(p).all() for p in positions):
        raise LandmarkError("every picked landmark must be a finite 3D position")
    return {"landmarks": {n: [float(c) for c in p] for n, p in zip(names, positions)}, "order": list(names)}


def pick_landmarks(scan_path: str | Path, out_path: str | Path, names=HUMAN_LANDMARKS) -> Path:
    """Open the scan, let the user click ``names`` in order (the window says which), write JSON."""
    import pyvista as pv

    from fusereg.io import write_json
    from fusereg.shapes import load_shape

    shape = load_shape(scan_path)
    faces = getattr(shape, "faces", None)
    cloud = pv.PolyData(shape.points) if faces is None else pv.PolyData(shape.points, np.hstack([np.full((len(faces), 1), 3), faces]).ravel())
    picked: list[np.ndarray] = []
    plotter = pv.Plotter(title=f"fusereg: pick landmarks on {Path(scan_path).name}")
    plotter.add_mesh(cloud, color="lightgray", point_size=3, render_points_as_spheres=faces is None)

    def prompt() -> str:
        return f"click: {names[len(picked)]}  ({len(picked) + 1}/{len(names)}); close the window when done" if len(picked) < len(names) else "done: close the window"

    text = plotter.add_text(prompt(), position="upper_left", font_size=12)

    def on_pick(point, *_):
        if len(picked) < len(names):
            picked.append(np.asarray(point))
            plotter.add_point_labels([point], [names[len(picked) - 1]], point_size=12, font_size=12)
            text.SetText(2, prompt())

    plotter.enable_point_picking(callback=on_pick, use_picker=True, show_message=False)
    plotter.show()
    return write_json(out_path, picks_to_table(picked, names))
