"""Named landmarks: loading the JSON format, snapping 3D positions to points, validation.

File format (the one of FAUST's ``landmarks.json``)::

    {"landmarks": {"head_top": 412, "right_hand": [0.1, 0.9, 0.0], ...},
     "order": ["head_top", "right_hand", ...]}

A value is a point index or a 3D position (snapped to the nearest point). ``order`` is optional
(default: the keys' order). A dataset file may instead hold ``{"shapes": {stem: {...}}}`` with
per-shape landmark tables, each in the form above.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from fusereg.errors import LandmarkError

__all__ = ["Landmarks", "HUMAN_LANDMARKS", "load_landmarks", "parse_landmarks"]

#: The five extremities FUSE uses on human bodies, in the canonical order.
HUMAN_LANDMARKS = ("head_top", "right_hand", "right_foot", "left_foot", "left_hand")


@dataclasses.dataclass(frozen=True)
class Landmarks:
    """Named point indices on one shape.

    Attributes:
        names: landmark names, in embedding order.
        indices: (L,) point indices into the shape's points.
    """

    names: tuple[str, ...]
    indices: np.ndarray

    def __post_init__(self):
        idx = np.asarray(self.indices, dtype=np.int64).ravel()
        if len(idx) != len(self.names):
            raise LandmarkError(f"{len(self.names)} names but {len(idx)} indices")
        if len(set(self.names)) != len(self.names):
            raise LandmarkError(f"duplicate landmark names in {self.names}")
        object.__setattr__(self, "names", tuple(self.names))
        object.__setattr__(self, "indices", idx)

    def check(self, n_points: int, what: str = "shape") -> Landmarks:
        """Raise LandmarkError unless every index lies in [0, n_points) and all are distinct."""
        bad = [(n, int(i)) for n, i in zip(self.names, self.indices) if not 0 <= i < n_points]
        if bad:
            raise LandmarkError(f"{what}: landmark indices out of range [0, {n_points}): {bad}")
        if len(np.unique(self.indices)) != len(self.indices):
            raise LandmarkError(f"{what}: two landmarks fall on the same point: {dict(zip(self.names, self.indices.tolist()))}")
        return self

    def reorder(self, names) -> Landmarks:
        """The same landmarks in the order ``names``; raises if one is missing."""
        missing = [n for n in names if n not in self.names]
        if missing:
            raise LandmarkError(f"missing landmarks {missing}; have {list(self.names)}")
        pos = [self.names.index(n) for n in names]
        return Landmarks(tuple(names), self.indices[pos])

    def to_json(self) -> dict:
        return {"landmarks": dict(zip(self.names, self.indices.tolist())), "order": list(self.names)}


def parse_landmarks(table: dict, points: np.ndarray | None = None, what: str = "landmarks") -> Landmarks:
    """Landmarks from a parsed JSON table (see module doc); positions need ``points`` (N, 3)."""
    if "landmarks" not in table or not isinstance(table["landmarks"], dict):
        raise LandmarkError(f"{what}: expected a 'landmarks' object mapping names to indices or positions")
    entries = table["landmarks"]
    order = table.get("order", list(entries))
    missing = [n for n in order if n not in entries]
    if missing:
        raise LandmarkError(f"{what}: 'order' names {missing} that 'landmarks' lacks")
    indices = []
    tree = None
    for name in order:
        value = entries[name]
        if isinstance(value, (int, np.integer)) and not isinstance(value, bool):
            indices.append(int(value))
        elif isinstance(value, (list, tuple)) and len(value) == 3 and all(isinstance(c, (int, float)) for c in value):
            if points is None:
                raise LandmarkError(f"{what}: landmark {name!r} is a position; the shape's points are needed to snap it")
            if tree is None:
                from scipy.spatial import cKDTree

                tree = cKDTree(points)
            indices.append(int(tree.query(np.asarray(value, dtype=float))[1]))
        else:
            raise LandmarkError(f"{what}: landmark {name!r} must be a point index or [x, y, z], got {value!r}")
    lm = Landmarks(tuple(order), np.array(indices, dtype=np.int64))
    return lm.check(len(points), what) if points is not None else lm


def load_landmarks(path: str | Path, points: np.ndarray | None = None, shape_name: str | None = None) -> Landmarks:
    """Read a landmarks JSON file; with a per-shape table, pick ``shape_name``'s entry."""
    from fusereg.io import read_json

    path = Path(path)
    table = read_json(path)
    if not isinstance(table, dict):
        raise LandmarkError(f"{path}: expected a JSON object")
    if "shapes" in table:
        if shape_name not in table["shapes"]:
            raise LandmarkError(f"{path}: no landmarks for shape {shape_name!r}; has {sorted(table['shapes'])}")
        table = table["shapes"][shape_name]
    return parse_landmarks(table, points, what=str(path))
