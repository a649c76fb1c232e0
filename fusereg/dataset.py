"""Correspondence datasets: a folder of meshes with landmarks and ground truth.

Layout::

    DIR/
      *.off | *.ply | *.obj | *.stl    the shapes (sorted by name)
      landmarks.json                   one table for all shapes (indices shared), or
                                       {"shapes": {stem: table}} per shape; see fusereg.landmarks.format
      gt/SRC__TGT.npy                  optional: (N_src,) int target point index per source
                                       point, -1 where unknown; also read as gt/SRC__TGT.txt
                                       (one integer per line)

Without a ``gt/`` file for a pair, the ground truth is the shared vertex index, which requires all
shapes to have the same number of points (registrations with one connectivity, e.g. FAUST).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from fusereg.errors import FuseregError
from fusereg.landmarks.format import load_landmarks
from fusereg.shapes import MESH_SUFFIXES, load_shape

__all__ = ["Dataset", "load_dataset", "load_ground_truth"]


@dataclasses.dataclass(frozen=True, eq=False)
class Dataset:
    """Shapes, their landmarks and where their ground truth comes from.

    Attributes:
        root: the folder.
        names: shape names (file stems), sorted.
        paths: the files, in the order of ``names``.
    """

    root: Path
    names: tuple[str, ...]
    paths: tuple[Path, ...]

    def load(self, name: str):
        """(shape, landmarks) for one shape."""
        shape = load_shape(self.paths[self.names.index(name)])
        lm = load_landmarks(self.root / "landmarks.json", shape.points, shape_name=name)
        return shape, lm

    def pairs(self) -> list[tuple[str, str]]:
        """All unordered pairs (a, b), a before b in name order."""
        return [(a, b) for i, a in enumerate(self.names) for b in self.names[i + 1 :]]

    def ground_truth(self, source: str, target: str, n_source: int, n_target: int) -> np.ndarray:
        """(n_source,) true target index per source point, -1 where unknown."""
        for suffix in (".npy", ".txt"):
            path = self.root / "gt" / f"{source}__{target}{suffix}"
            if path.is_file():
                return load_ground_truth(path, n_source, n_target)
        if n_source != n_target:
            raise FuseregError(
                f"{self.root}: no gt/{source}__{target}.npy and the shapes differ in size ({n_source} vs {n_target} points), "
                "so the shared vertex index cannot serve as ground truth"
            )
        return np.arange(n_source)


def load_ground_truth(path: str | Path, n_source: int, n_target: int) -> np.ndarray:
    """(n_source,) int64 target index per source point (-1: unknown) from a ``.npy`` or ``.txt`` file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such ground-truth file")
    try:
        if path.suffix.lower() == ".npy":
            gt = np.load(path, allow_pickle=False)
        else:
            gt = np.loadtxt(path, dtype=np.int64, ndmin=1)
    except ValueError as exc:
        raise FuseregError(f"{path}: not a list of integer point indices ({exc})") from None
    gt = np.asarray(gt, dtype=np.int64).ravel()
    if len(gt) != n_source or gt.max(initial=-1) >= n_target or gt.min(initial=0) < -1:
        span = f" in [{gt.min()}, {gt.max()}]" if len(gt) else ""
        raise FuseregError(f"{path}: expected {n_source} indices in [-1, {n_target}), got {len(gt)}{span}")
    return gt


def load_dataset(root: str | Path) -> Dataset:
    """Scan ``root`` for meshes and check that ``landmarks.json`` is there."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: no such dataset folder")
    paths = sorted(p for p in root.iterdir() if p.suffix.lower() in MESH_SUFFIXES and p.is_file())
    if len(paths) < 2:
        raise FuseregError(f"{root}: a dataset needs at least 2 meshes ({', '.join(MESH_SUFFIXES)}), found {len(paths)}")
    if not (root / "landmarks.json").is_file():
        raise FileNotFoundError(f"{root}/landmarks.json: missing; it names each shape's landmarks (see fusereg.landmarks.format)")
    return Dataset(root, tuple(p.stem for p in paths), tuple(paths))
