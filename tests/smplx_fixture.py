"""A small file in the SMPL-X .npz FORMAT, for tests: not a body model.

The real SMPL-X files may not be redistributed, so the tests build a stand-in with the same keys,
shapes and kinematic tree (55 joints, SMPL-X's parents): a crude humanoid of boxes, one per joint,
each running from its joint to its main child (or to a tip), metres, y up, facing +z, +x the
body's left, about 1.74 m tall and in SMPL-X's T-pose. Each joint's regressor row averages the
first ring of its own box, so joints regress exactly to where they were placed; skinning weights
stay mostly (0.8 or more) on the box's joint.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["JOINTS", "SMPLX_PARENTS", "write_smplx_fixture"]

#: SMPL-X's kinematic tree: parent of each of the 55 joints (root: -1).
SMPLX_PARENTS = np.array(
    [-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 15, 15, 15]
    + [20, 25, 26, 20, 28, 29, 20, 31, 32, 20, 34, 35, 20, 37, 38]
    + [21, 40, 41, 21, 43, 44, 21, 46, 47, 21, 49, 50, 21, 52, 53]
)

_RINGS = 5  # cross-sections per box


def _joints() -> tuple[np.ndarray, dict[int, np.ndarray], np.ndarray]:
    """(55, 3) joint positions, joint -> tip of its box (leaves), (55, 2) box half-widths."""
    p = np.zeros((55, 3))
    tip: dict[int, np.ndarray] = {}
    w = np.zeros((55, 2))

    def put(j, pos, width, end=None, mirror=None):
        p[j], w[j] = pos, width
        if end is not None:
            tip[j] = np.array(end, dtype=float)
        if mirror is not None:
            flip = np.array([-1.0, 1.0, 1.0])
            p[mirror], w[mirror] = np.array(pos) * flip, width
            if end is not None:
                tip[mirror] = np.array(end) * flip

    put(0, (0, 0.95, 0), (0.15, 0.10))  # pelvis
    put(3, (0, 1.05, 0), (0.14, 0.09))  # spine1
    put(6, (0, 1.18, 0), (0.15, 0.10))  # spine2
    put(9, (0, 1.30, 0), (0.16, 0.10))  # spine3
    put(12, (0, 1.50, 0), (0.05, 0.05))  # neck
    put(15, (0, 1.58, 0), (0.08, 0.09), end=(0, 1.74, 0))  # head
    put(22, (0, 1.56, 0.04), (0.04, 0.02), end=(0, 1.54, 0.10))  # jaw
    put(23, (0.03, 1.65, 0.07), (0.012, 0.012), end=(0.03, 1.65, 0.095), mirror=24)  # eyes
    put(1, (0.09, 0.88, 0), (0.07, 0.07), mirror=2)  # hips
    put(4, (0.10, 0.50, 0), (0.05, 0.05), mirror=5)  # knees
    put(7, (0.10, 0.08, -0.02), (0.04, 0.04), mirror=8)  # ankles
    put(10, (0.10, 0.03, 0.10), (0.025, 0.04), end=(0.10, 0.02, 0.20), mirror=11)  # feet (toe base)
    put(13, (0.07, 1.44, 0), (0.04, 0.05), mirror=14)  # collars
    put(16, (0.18, 1.44, 0), (0.045, 0.045), mirror=17)  # shoulders
    put(18, (0.45, 1.44, 0), (0.04, 0.04), mirror=19)  # elbows
    put(20, (0.70, 1.44, 0), (0.02, 0.045), mirror=21)  # wrists
    # Left fingers (right: mirrored, 15 joints later): index, middle, pinky, ring, then thumb.
    for k, z in enumerate((0.025, 0.008, -0.03, -0.012)):
        for i, x in enumerate((0.78, 0.815, 0.845)):
            put(25 + 3 * k + i, (x, 1.44, z), (0.008, 0.008), end=(0.87, 1.44, z) if i == 2 else None, mirror=40 + 3 * k + i)
    for i, pos in enumerate(((0.72, 1.43, 0.04), (0.75, 1.43, 0.06), (0.775, 1.43, 0.075))):
        put(37 + i, pos, (0.008, 0.008), end=(0.80, 1.43, 0.085) if i == 2 else None, mirror=52 + i)
    return p, tip, w


#: (55, 3) where the fixture's joints are (rest pose).
JOINTS = _joints()[0]

# The child each non-leaf joint's box runs to.
_MAIN_CHILD = {0: 3, 3: 6, 6: 9, 9: 12, 12: 15, 1: 4, 2: 5, 4: 7, 5: 8, 7: 10, 8: 11, 13: 16, 14: 17, 16: 18, 17: 19, 18: 20, 19: 21, 20: 28, 21: 43}
_MAIN_CHILD.update({j: j + 1 for j in range(25, 55) if (j - 25) % 3 != 2})


def _frame(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    ref = np.array([0.0, 0.0, 1.0]) if abs(d[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    u = np.cross(d, ref)
    u /= np.linalg.norm(u)
    return u, np.cross(d, u)


def _mesh():
    """Vertices, faces, (55, N) regressor and (N, 55) weights of the boxes."""
    p, tip, w = _joints()
    verts, faces, starts, weights = [], [], [], []
    corners = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], dtype=float)
    for j in range(55):
        child = _MAIN_CHILD.get(j)
        end = p[child] if child is not None else tip[j]
        d = (end - p[j]) / np.linalg.norm(end - p[j])
        u, v = _frame(d)
        base = sum(len(x) for x in verts)
        starts.append(base)
        box = []
        for t in np.linspace(0.0, 1.0, _RINGS):
            centre = p[j] + t * (end - p[j])
            for a, b in corners:
                box.append(centre + a * w[j, 0] * u + b * w[j, 1] * v)
                row = np.zeros(55)
                parent, share = SMPLX_PARENTS[j], 0.2
                row[parent if parent >= 0 else j] += share * (1 - t)
                row[child if child is not None else j] += share * t
                row[j] += 1 - share
                weights.append(row)
        verts.append(np.array(box))
        # Side quads between rings (corners counter-clockwise about d: outward normals), caps.
        for r in range(_RINGS - 1):
            for c in range(4):
                a0, a1 = base + 4 * r + c, base + 4 * r + (c + 1) % 4
                b0, b1 = a0 + 4, a1 + 4
                faces += [(a0, a1, b1), (a0, b1, b0)]
        last = base + 4 * (_RINGS - 1)
        faces += [(base, base + 2, base + 1), (base, base + 3, base + 2), (last, last + 1, last + 2), (last, last + 2, last + 3)]
    v = np.concatenate(verts)
    regressor = np.zeros((55, len(v)))
    for j, base in enumerate(starts):
        regressor[j, base : base + 4] = 0.25  # the box's first ring, centred on the joint
    return v, np.array(faces), regressor, np.array(weights)


def _smooth(v: np.ndarray, rng) -> np.ndarray:
    """(N, 3) a small smooth displacement field (low-frequency sines)."""
    k = rng.normal(size=(3, 3)) * 2.0
    phase = rng.uniform(0, 2 * np.pi, size=3)
    return 0.003 * np.sin(v @ k + phase)


def write_smplx_fixture(path, gender: str = "neutral", n_shape: int = 20, omit=(), pickled=(), seed: int = 0) -> Path:
    """Write an SMPL-X-format .npz; returns its path.

    Args:
        path: a folder (the file is ``SMPLX_<GENDER>.npz`` in it) or a file path.
        gender: names the file in a folder.
        n_shape: shape components stored (SMPL-X v1.0: 20 = 10 betas + 10 expressions).
        omit: keys to leave out.
        pickled: keys stored as object arrays (readable only by unpickling).
        seed: for the shape and pose-corrective directions.
    """
    path = Path(path)
    if path.suffix != ".npz":
        path.mkdir(parents=True, exist_ok=True)
        path = path / f"SMPLX_{gender.upper()}.npz"
    rng = np.random.default_rng(seed)
    v, f, regressor, weights = _mesh()
    n = len(v)
    shapedirs = np.stack([_smooth(v, rng) for _ in range(n_shape)], axis=-1)
    shapedirs[:, 1, 0] = 0.04 * v[:, 1]  # beta0: height
    shapedirs[:, :, 1] = 0.02 * v * [1.0, 0.0, 1.0]  # beta1: girth
    kintree = np.stack([SMPLX_PARENTS, np.arange(55)]).astype(np.int64)
    kintree[0, 0] = 2**32 - 1  # as in the real files
    lmk_faces = np.arange(5) * 7
    data = {
        "v_template": v,
        "f": f.astype(np.uint32),
        "shapedirs": shapedirs,
        "posedirs": (rng.normal(size=(n, 3, 486)) * 2e-4).astype(np.float32),
        "J_regressor": regressor,
        "kintree_table": kintree,
        "weights": weights,
        "hands_componentsl": np.eye(45),
        "hands_componentsr": np.eye(45),
        "hands_meanl": np.zeros(45),
        "hands_meanr": np.zeros(45),
        "lmk_faces_idx": lmk_faces.astype(np.int64),
        "lmk_bary_coords": np.full((len(lmk_faces), 3), 1.0 / 3.0),
        "dynamic_lmk_faces_idx": np.zeros((79, 17), dtype=np.int64),
        "dynamic_lmk_bary_coords": np.full((79, 17, 3), 1.0 / 3.0),
        # As in the real files: dicts saved as object arrays (only a pickle load reads them).
        "joint2num": np.array({"pelvis": 0, "head": 15}, dtype=object),
        "part2num": np.array({"global": 0}, dtype=object),
    }
    for key in pickled:
        data[key] = np.array({"array": data[key]}, dtype=object)
    np.savez(path, **{k: a for k, a in data.items() if k not in omit})
    return path
