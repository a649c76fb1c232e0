"""A small file in the SMPL-X .npz FORMAT, for tests: not a body model.

The real SMPL-X files may not be redistributed, so the tests build a stand-in with the same keys,
shapes and kinematic tree (55 joints, SMPL-X's parents): a crude humanoid of boxes, one per joint,
each running from its joint to its main child (or to a tip), metres, y up, facing +z, +x the
body's left, about 1.74 m tall and in SMPL-X's T-pose. Each joint's regressor row averages the
first ring of its own box, so joints regress exactly to where they were placed; skinning weights
stay mostly (0.8 or more) on the box's joint.

:func:`write_smplx_fixture_from_anny` writes the same format around a CONNECTED humanoid (the
scan pipeline needs one: geodesics refuse a mesh in 55 pieces): Anny's neutral rest body turned
into SMPL-X's frame, its 55 joints placed at the matching Anny bone heads, its skinning weights
Anny's, summed onto those joints. Its rest pose is Anny's A-pose (arms about 48 degrees below
horizontal, elbows a little bent, hands a little forward), not SMPL-X's T-pose.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["ANNY_BONES", "JOINTS", "JOINT_NAMES", "SMPLX_PARENTS", "write_smplx_fixture", "write_smplx_fixture_from_anny"]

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


def _folder_or_file(path, gender: str) -> Path:
    path = Path(path)
    if path.suffix != ".npz":
        path.mkdir(parents=True, exist_ok=True)
        path = path / f"SMPLX_{gender.upper()}.npz"
    return path


def _save(path: Path, v, f, shapedirs, posedirs, regressor, weights, omit=(), pickled=(), compressed=False) -> Path:
    """Write the SMPL-X .npz keys around a mesh, its directions, regressor and weights."""
    kintree = np.stack([SMPLX_PARENTS, np.arange(55)]).astype(np.int64)
    kintree[0, 0] = 2**32 - 1  # as in the real files
    lmk_faces = np.arange(5) * 7
    data = {
        "v_template": v,
        "f": f.astype(np.uint32),
        "shapedirs": shapedirs,
        "posedirs": posedirs,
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
    (np.savez_compressed if compressed else np.savez)(path, **{k: a for k, a in data.items() if k not in omit})
    return path


def write_smplx_fixture(path, gender: str = "neutral", n_shape: int = 20, omit=(), pickled=(), seed: int = 0) -> Path:
    """Write an SMPL-X-format .npz of boxes; returns its path.

    Args:
        path: a folder (the file is ``SMPLX_<GENDER>.npz`` in it) or a file path.
        gender: names the file in a folder.
        n_shape: shape components stored (SMPL-X v1.0: 20 = 10 betas + 10 expressions).
        omit: keys to leave out.
        pickled: keys stored as object arrays (readable only by unpickling).
        seed: for the shape and pose-corrective directions.
    """
    path = _folder_or_file(path, gender)
    rng = np.random.default_rng(seed)
    v, f, regressor, weights = _mesh()
    n = len(v)
    shapedirs = np.stack([_smooth(v, rng) for _ in range(n_shape)], axis=-1)
    shapedirs[:, 1, 0] = 0.04 * v[:, 1]  # beta0: height
    shapedirs[:, :, 1] = 0.02 * v * [1.0, 0.0, 1.0]  # beta1: girth
    posedirs = (rng.normal(size=(n, 3, 486)) * 2e-4).astype(np.float32)
    return _save(path, v, f, shapedirs, posedirs, regressor, weights, omit, pickled)


# --- a connected humanoid from Anny --------------------------------------------------------------

#: SMPL-X's 55 joint names (``smplx.joint_names.JOINT_NAMES[:55]``).
_BODY_JOINTS = ("pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2", "left_ankle", "right_ankle", "spine3")
_BODY_JOINTS += ("left_foot", "right_foot", "neck", "left_collar", "right_collar", "head", "left_shoulder", "right_shoulder")
_BODY_JOINTS += ("left_elbow", "right_elbow", "left_wrist", "right_wrist", "jaw", "left_eye_smplhf", "right_eye_smplhf")
JOINT_NAMES = _BODY_JOINTS + tuple(
    f"{side}_{finger}{i}" for side in ("left", "right") for finger in ("index", "middle", "pinky", "ring", "thumb") for i in (1, 2, 3)
)

_ANNY_FINGER = {"thumb": 1, "index": 2, "middle": 3, "ring": 4, "pinky": 5}  # Anny's finger1..5
_FINGER_OF = {k: name for name, k in _ANNY_FINGER.items()}


def _anny_bones() -> dict[str, tuple[str, ...]]:
    """SMPL-X joint -> the Anny bone(s) whose head (or mean head) is the joint's position."""
    m = {"pelvis": ("root",), "spine1": ("spine03",), "spine2": ("spine02",), "spine3": ("spine01",)}
    m.update({"neck": ("neck01",), "head": ("head",), "jaw": ("head",), "left_eye_smplhf": ("eye.L",), "right_eye_smplhf": ("eye.R",)})
    for side, s in (("left", "L"), ("right", "R")):
        m[f"{side}_hip"] = (f"upperleg01.{s}",)
        m[f"{side}_knee"] = (f"lowerleg01.{s}",)
        m[f"{side}_ankle"] = (f"foot.{s}",)
        m[f"{side}_foot"] = tuple(f"toe{t}-1.{s}" for t in range(1, 6))  # the toe base
        m[f"{side}_collar"] = (f"clavicle.{s}",)
        m[f"{side}_shoulder"] = (f"upperarm01.{s}",)
        m[f"{side}_elbow"] = (f"lowerarm01.{s}",)
        m[f"{side}_wrist"] = (f"wrist.{s}",)
        for finger, k in _ANNY_FINGER.items():
            for i in (1, 2, 3):
                m[f"{side}_{finger}{i}"] = (f"finger{k}-{i}.{s}",)
    return {name: m[name] for name in JOINT_NAMES}


#: SMPL-X joint -> the Anny bone(s) placing it (spine1..3 at spine03..01: at about the heights of
#: SMPL-X's, and spine01 is the parent of Anny's clavicles and neck as spine3 is in SMPL-X).
ANNY_BONES = _anny_bones()


def _skinning_joint(bone: str) -> str:
    """The SMPL-X joint an Anny bone's skinning weight goes to (by the bone's name)."""
    if bone in ("root", "spine05", "spine04") or bone.startswith("pelvis."):
        return "pelvis"
    if bone.startswith("neck"):
        return "neck"
    if bone in ("head", "eye.L", "eye.R"):
        return {"head": "head", "eye.L": "left_eye_smplhf", "eye.R": "right_eye_smplhf"}[bone]
    if bone.startswith("spine"):
        return {"spine03": "spine1", "spine02": "spine2", "spine01": "spine3"}[bone]
    stem, s = bone.split(".")
    side = {"L": "left", "R": "right"}[s]
    if stem.startswith("finger"):
        k, i = stem[len("finger") :].split("-")
        return f"{side}_{_FINGER_OF[int(k)]}{i}"
    for prefix, joint in (
        ("clavicle", "collar"),
        ("shoulder", "collar"),
        ("upperarm", "shoulder"),
        ("lowerarm", "elbow"),
        ("wrist", "wrist"),
        ("metacarpal", "wrist"),
        ("upperleg", "hip"),
        ("lowerleg", "knee"),
        ("foot", "ankle"),
        ("toe", "foot"),
    ):
        if stem.startswith(prefix):
            return f"{side}_{joint}"
    raise KeyError(f"no SMPL-X joint for Anny bone {bone!r}")


def _anny_to_smplx(x: np.ndarray) -> np.ndarray:
    """Anny's frame (z up, facing -y) -> SMPL-X's (y up, facing +z); x (the body's left) kept."""
    x = np.asarray(x, dtype=np.float64)
    return np.stack([x[..., 0], x[..., 2], -x[..., 1]], axis=-1)


def _regressor_row(v: np.ndarray, target: np.ndarray, ks=(16, 32, 64, 128, 256, 512), tol: float = 0.002) -> np.ndarray:
    """(N,) nonnegative weights summing to 1 over vertices near ``target`` whose mean (the
    weighted one) lands on it: a non-negative least-squares fit over the k nearest vertices (k
    grown until within ``tol`` metres), slightly regularised towards spreading the weight."""
    from scipy.optimize import nnls

    d = np.linalg.norm(v - target, axis=1)
    order = np.argsort(d)
    best = None
    for k in ks:
        idx = order[:k]
        ridge = 0.05 * d[idx] / max(d[idx].mean(), 1e-6)  # near vertices cost less
        a = np.vstack([v[idx].T, 10.0 * np.ones(k), np.diag(ridge) * 0.01])
        b = np.concatenate([target, [10.0], np.zeros(k)])
        w, _ = nnls(a, b, maxiter=50 * k)
        w /= w.sum()
        err = np.linalg.norm(w @ v[idx] - target)
        if best is None or err < best[0]:
            best = (err, idx, w)
        if err < tol:
            break
    row = np.zeros(len(v))
    row[best[1]] = best[2]
    return row


def write_smplx_fixture_from_anny(path, anny_body, gender: str = "neutral", n_shape: int = 20, seed: int = 0) -> Path:
    """Write an SMPL-X-format .npz around Anny's neutral rest body (module doc); returns its path.

    Mesh: Anny's neutral rest body (``anny_body.template()``, the largest connected piece: one
    piece), in SMPL-X's frame ((x, y, z)_smplx = (x, z, -y)_anny), moved so the pelvis joint is at
    the origin. Joints: at the Anny bone heads of :data:`ANNY_BONES`; each ``J_regressor`` row is
    a nonnegative weighting (summing to 1) of nearby vertices that reproduces its joint within a
    few millimetres. Skinning weights: each Anny bone's weight summed onto one SMPL-X joint (its
    own, or the joint of the part it moves: twist bones to their limb, toes to the foot,
    metacarpals to the wrist; rows sum to 1). Shape: beta0 scales the height about the pelvis
    (4 % a unit), beta1 the width and depth (2 %), the rest are small smooth fields; no pose
    correctives (posedirs are zero); hand components the identity. The rest pose is Anny's
    A-pose, not SMPL-X's T-pose.

    Args:
        path: a folder (the file is ``SMPLX_<GENDER>.npz`` in it) or a file path.
        anny_body: a :class:`fusereg.body.AnnyBody`.
        gender: names the file in a folder.
        n_shape: shape components stored.
        seed: for the small shape directions.
    """
    path = _folder_or_file(path, gender)
    template = anny_body.template()
    _, heads = anny_body._forward({}, {})
    bone = {label: j for j, label in enumerate(anny_body.bone_labels)}
    joints = _anny_to_smplx(np.array([heads[[bone[b] for b in ANNY_BONES[name]]].mean(axis=0) for name in JOINT_NAMES]))
    origin = joints[0].copy()
    joints -= origin
    v = _anny_to_smplx(template.vertices) - origin
    f = np.asarray(template.faces)
    regressor = np.stack([_regressor_row(v, p) for p in joints])
    index = {name: j for j, name in enumerate(JOINT_NAMES)}
    to_joint = np.zeros((len(anny_body.bone_labels), 55))
    for b, label in enumerate(anny_body.bone_labels):
        to_joint[b, index[_skinning_joint(label)]] = 1.0
    weights = np.asarray(anny_body.weights, dtype=np.float64) @ to_joint
    weights /= weights.sum(axis=1, keepdims=True)
    rng = np.random.default_rng(seed)
    shapedirs = np.stack([_smooth(v, rng) for _ in range(n_shape)], axis=-1)
    shapedirs[:, :, 0] = 0.0
    shapedirs[:, 1, 0] = 0.04 * v[:, 1]  # beta0: height, about the pelvis
    shapedirs[:, :, 1] = 0.02 * v * [1.0, 0.0, 1.0]  # beta1: width and depth
    posedirs = np.zeros((len(v), 3, 9 * 54), dtype=np.float32)
    return _save(path, v, f, shapedirs, posedirs, regressor, weights, compressed=True)
