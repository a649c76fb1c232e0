"""Named landmarks: loading the JSON format, snapping 3D positions to points, validation.

File format (the one of FAUST's ``landmarks.json``)::

    {"landmarks": {"head_top": 412, "right_hand": [0.1, 0.9, 0.0], ...},
     "order": ["head_top", "right_hand", ...]}

A value is a point index or a 3D position, snapped to the nearest point; a position farther than
``max_snap`` (default :data:`MAX_SNAP`, 5 %) of the shape's bounding-box diagonal from every point
is refused (wrong units or frame, or another shape's landmarks), not snapped. ``order`` is
optional (default: the keys' order). A dataset file may instead hold ``{"shapes": {stem: {...}}}``
with per-shape landmark tables, each in the form above. A key given twice is refused.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from fusereg.errors import ConfigError, LandmarkError

__all__ = ["Landmarks", "HUMAN_LANDMARKS", "MAX_SNAP", "load_landmarks", "parse_landmarks"]

#: The five extremities FUSE uses on human bodies, in the canonical order.
HUMAN_LANDMARKS = ("head_top", "right_hand", "right_foot", "left_foot", "left_hand")

#: Farthest a landmark position may lie from the shape's nearest point, as a share of the shape's
#: bounding-box diagonal (about 10 cm on a standing adult). Hand-placed or fitted landmarks sit
#: within millimetres to a few centimetres (over a scanner's hole at the crown); 0.5 m off made a
#: map six times worse without a word.
MAX_SNAP = 0.05


@dataclasses.dataclass(frozen=True)
class Landmarks:
    """Named point indices on one shape.

    Attributes:
        names: landmark names, in embedding order.
        indices: (L,) point indices into the shape's points.
        source: where they were read from (a file), for messages; no part of equality or JSON.
    """

    names: tuple[str, ...]
    indices: np.ndarray
    source: str = dataclasses.field(default="", compare=False)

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
            where = f"{self.source}: " if self.source else ""
            raise LandmarkError(f"{where}missing landmarks {missing}; have {list(self.names)}")
        pos = [self.names.index(n) for n in names]
        return Landmarks(tuple(names), self.indices[pos], self.source)

    def to_json(self) -> dict:
        return {"landmarks": dict(zip(self.names, self.indices.tolist())), "order": list(self.names)}


def parse_landmarks(
    table: dict, points: np.ndarray | None = None, what: str = "landmarks", max_snap: float | None = MAX_SNAP, allowed: np.ndarray | None = None
) -> Landmarks:
    """Landmarks from a parsed JSON table (see module doc); positions need ``points`` (N, 3).

    ``what`` names the table in messages (the file) and becomes the result's ``source``.
    ``max_snap``: the farthest a position may be from its nearest point, as a share of the
    bounding-box diagonal of ``points`` (default :data:`MAX_SNAP` = 0.05); None: any distance.
    ``allowed``: the point indices landmarks may take (a volume's boundary vertices: landmarks
    live on the surface); positions snap among them and an index outside them is refused.
    Raises LandmarkError naming the landmark, its distance (in the points' units) and ``what``.
    """
    if max_snap is not None and not (isinstance(max_snap, (int, float)) and max_snap >= 0):
        raise ConfigError(f"max_snap must be a share >= 0 of the shape's diagonal, or None; got {max_snap!r}")
    if "landmarks" not in table or not isinstance(table["landmarks"], dict):
        raise LandmarkError(f"{what}: expected a 'landmarks' object mapping names to indices or positions")
    entries = table["landmarks"]
    order = table.get("order", list(entries))
    missing = [n for n in order if n not in entries]
    if missing:
        raise LandmarkError(f"{what}: 'order' names {missing} that 'landmarks' lacks")
    indices = []
    tree = None
    candidates = None if allowed is None or points is None else np.asarray(allowed, dtype=np.int64)
    for name in order:
        value = entries[name]
        if isinstance(value, (int, np.integer)) and not isinstance(value, bool):
            if candidates is not None and int(value) not in set(candidates.tolist()):
                raise LandmarkError(f"{what}: landmark {name!r} is point {int(value)}, which is not on the shape's boundary surface; landmarks live on the boundary")
            indices.append(int(value))
        elif isinstance(value, (list, tuple)) and len(value) == 3 and all(isinstance(c, (int, float)) for c in value):
            if not np.isfinite(np.asarray(value, dtype=float)).all():
                # json reads NaN, Infinity and 1e999; no point is nearest to them.
                raise LandmarkError(f"{what}: landmark {name!r} is not a position of three finite numbers: {value!r}")
            if points is None:
                raise LandmarkError(f"{what}: landmark {name!r} is a position; the shape's points are needed to snap it")
            if tree is None:
                from scipy.spatial import cKDTree

                tree = cKDTree(points if candidates is None else points[candidates])
            distance, index = tree.query(np.asarray(value, dtype=float))
            _check_snap(name, float(distance), points, max_snap, what)
            indices.append(int(index) if candidates is None else int(candidates[index]))
        else:
            raise LandmarkError(f"{what}: landmark {name!r} must be a point index or [x, y, z], got {value!r}")
    lm = Landmarks(tuple(order), np.array(indices, dtype=np.int64), what)
    return lm.check(len(points), what) if points is not None else lm


def _check_snap(name: str, distance: float, points: np.ndarray, max_snap: float | None, what: str) -> None:
    # Snapping silently moves a position by any distance; far off, it lands on an arbitrary point.
    if max_snap is None:
        return
    diagonal = float(np.linalg.norm(np.ptp(points, axis=0)))
    if distance > max_snap * diagonal:
        raise LandmarkError(
            f"{what}: landmark {name!r} is {distance:.3g} from the nearest point of the shape (in the shape's units), "
            f"more than max_snap = {100 * max_snap:g}% of the shape's size (bounding-box diagonal {diagonal:.3g}); "
            "a position must lie on the surface: check the file's units and frame (a larger max_snap in "
            "fusereg.landmarks.format.load_landmarks accepts it)"
        )


def load_landmarks(
    path: str | Path, points: np.ndarray | None = None, shape_name: str | None = None, max_snap: float | None = MAX_SNAP, allowed: np.ndarray | None = None
) -> Landmarks:
    """Read a landmarks JSON file; with a per-shape table, pick ``shape_name``'s entry.

    Positions are snapped to the nearest of ``points`` (N, 3) (of the ``allowed`` ones, when
    given) when within ``max_snap`` of the bounding-box diagonal (see :func:`parse_landmarks`). Raises FileNotFoundError, or
    FuseregError / LandmarkError naming the file (invalid JSON, a key given twice, ...).
    """
    from fusereg.io import read_json

    path = Path(path)
    table = read_json(path)
    if not isinstance(table, dict):
        raise LandmarkError(f"{path}: expected a JSON object")
    if "shapes" in table:
        if shape_name not in table["shapes"]:
            raise LandmarkError(f"{path}: no landmarks for shape {shape_name!r}; has {sorted(table['shapes'])}")
        table = table["shapes"][shape_name]
    return parse_landmarks(table, points, what=str(path), max_snap=max_snap, allowed=allowed)
