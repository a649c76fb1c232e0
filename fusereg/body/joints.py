"""Skeleton joints given by a capture, mapped to a body model, and a body posed to them.

A depth camera or a pose estimator writes a skeleton beside its scan: Kinect v2's 25 joints,
OpenPose's BODY_25 or COCO's 17 keypoints, lifted to 3D. :func:`load_joints` reads such a file
into :class:`CaptureJoints`, named in one canonical vocabulary (:data:`CANONICAL_JOINTS`; left and
right are always the person's own sides), in the file's units and frame. Each body model has a
table (:data:`MODEL_JOINTS`) of where every canonical joint lies on its posed skeleton, and
:func:`pose_from_joints` poses the model to a capture's joints by inverse kinematics.

File formats (``format=`` of :func:`load_joints`; ``"auto"`` picks by suffix and content):

``kinect_csv``
    Kinect v2 as BodyScanner-Kinect writes it: an optional header ``Joints,X,Y,Z``, an optional
    ``Degree,a,a,a`` line (the sensor's tilt, not a joint: skipped), then ``Name,x,y,z`` rows
    with Kinect v2 joint names (``SpineBase``, ``ShoulderLeft``, ...; a fifth column, when
    present, is a confidence in [0, 1] or a tracking state). ``HandTip*`` and ``Thumb*`` have no
    canonical joint and are left out.
``kinect_json``
    The same joints as JSON: ``{name: [x, y, z]}``, ``{name: {"x": .., "y": .., "z": ..}}``, or
    a list of ``{"name" | "JointType": .., "x": .., "y": .., "z": ..}`` records (the coordinates
    may sit under ``"Position"``; ``JointType`` may be Kinect's enum number), any of these
    optionally under a ``"joints"`` key. Keys are matched case-insensitively. A record's
    ``"confidence"`` (0-1) or ``"TrackingState"`` (``Tracked`` 1, ``Inferred`` 0.5,
    ``NotTracked`` 0) becomes its confidence.
``openpose_body25``
    ``{"people": [{"pose_keypoints_3d": [x, y, z, c] * 25}]}`` in BODY_25 order; keypoints of
    confidence 0 are missing; with several people, the one of highest total confidence. The two
    toe tips of a foot average into its ``foot``; heels are left out.
``coco17``
    ``{"keypoints_3d": [[x, y, z(, c)] * 17]}``, that list alone, or a flat list of 51 or 68
    numbers, in COCO order (nose, eyes, ears, shoulders, elbows, wrists, hips, knees, ankles).
``fusereg``
    ``{"format": "fusereg", "joints": {canonical name: [x, y, z]}, "confidence": {name: c}}``
    (``confidence`` optional): what :meth:`CaptureJoints.to_dict` writes.

Inverse kinematics (:func:`pose_from_joints`), on the joints the capture and the model share:

1. closed form: the similarity from the model's canonical joints (mean body, rest pose) to the
   captured ones (:func:`fusereg.geometry.alignment.umeyama`), on the trunk joints when there are
   enough (limbs are where the poses differ), weighted by confidence;
2. L-BFGS (as :mod:`fusereg.body.fit`) on the global motion, then also on the model's
   ``fit_joints`` pose (and, by ``size``, the shape or a global scale), minimizing

       sum_c w_c rho(|p_c - x_c|^2) / sum_c w_c / (1 cm)^2  +  prior sum_j |pose_j / spread_j|^2
       (+ shape_prior |(shape - mean) / range|^2)

   with w_c the capture's confidence times the table's weight, rho the Geman-McClure kernel
   r2 / (1 + r2 / sigma^2), sigma shrinking from 0.5 m to ``sigma`` over the pose stage's
   restarts (a wide kernel first, so raised arms far from the rest pose's still pull), and the
   spreads :meth:`~fusereg.body.model.ParametricBody.pose_spread`;
3. the same fit with the capture's left and right swapped: a much lower residual that way says
   the file's sides are mislabelled (or its frame mirrored), reported in :class:`JointsFit`.
   Without feet or a face (COCO's 12 limb joints alone) both ways fit about equally and nothing
   is flagged.

Measured on one CPU thread (Anny, 21 Kinect joints of seeded ``random_body`` bodies in any frame):
joints within 2-4 mm (at most 1 cm), vertices 4-7 mm off on average (at most about 2 cm, at the
fingers), 2-3 s a fit, twice that with the mirror check; swapped sides leave 3-5 cm. On
:data:`~fusereg.body.poses.HARD_POSES` the hands stay up to 12 cm off where the wrists bend
60-90 degrees (the prior's 15-degree wrist spread holds them). On the real Kinect v2 skeleton
beside a Kinect Fusion scan, 2.6 cm on average (Kinect's hips are narrower and its neck and head
higher than Anny's), 5 cm with the sides swapped.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import time
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Literal

import numpy as np

from fusereg.body.model import BodyOutput, BodyParams, ParametricBody
from fusereg.errors import LandmarkError

__all__ = [
    "CANONICAL_JOINTS",
    "JOINT_FORMATS",
    "KINECT_V2_NAMES",
    "BODY25_NAMES",
    "COCO17_NAMES",
    "MIN_JOINTS",
    "CaptureJoints",
    "load_joints",
    "ModelJoint",
    "MODEL_JOINTS",
    "ANNY_JOINTS",
    "SMPLX_JOINTS",
    "JointMap",
    "joint_map",
    "model_joints",
    "JointsFit",
    "pose_from_joints",
]

log = logging.getLogger(__name__)

_SIDES = ("left", "right")

#: The canonical joints, left and right the person's own sides. ``spine_top``: between the
#: shoulders, at the base of the neck; ``neck``: mid-neck; ``head``: the centre of the head;
#: ``foot``: the front of the foot (the toes' bases); ``hand``: the knuckles (the fingers' bases).
CANONICAL_JOINTS: tuple[str, ...] = ("pelvis", "spine_mid", "spine_top", "neck", "head", "nose") + tuple(
    f"{s}_{j}" for s in _SIDES for j in ("eye", "ear", "shoulder", "elbow", "wrist", "hand", "hip", "knee", "ankle", "foot")
)

#: Fewest usable joints (confidence > 0, known to the body model) a capture must give.
MIN_JOINTS = 6

# Left/right joints closer than this share of the skeleton's extent are one point: a tracker
# that lost a limb piles its joints up (Kinect puts untracked ones on top of each other).
_COINCIDE = 1e-4

_SIGMA_REF = 0.01  # metres: the data term reads in cm^2, as fusereg.body.fit's
_SIGMA_START = 0.5  # metres: the kernel the global stage uses and the pose stage starts from
_LBFGS_ITER = 20  # iterations per L-BFGS restart (the shape is clamped between restarts)

# A fit with the sides swapped whose mean residual is below this share of the fit as given, and
# lower by more than _MIRROR_GAP metres, marks the file as mirrored (measured: module tests).
_MIRROR_RATIO = 0.6
_MIRROR_GAP = 0.01

# The trunk joints the closed form aligns first: they move together; the limbs do not.
_TRUNK = ("pelvis", "spine_mid", "spine_top", "neck", "left_hip", "right_hip", "left_shoulder", "right_shoulder")


def _other_side(name: str) -> str:
    for a, b in (("left_", "right_"), ("right_", "left_")):
        if name.startswith(a):
            return b + name[len(a) :]
    return name


# -- captured joints ------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, eq=False)
class CaptureJoints:
    """Joints a capture gives, by canonical name (:data:`CANONICAL_JOINTS`).

    Attributes:
        names: (J,) canonical joint names, each at most once.
        positions: (J, 3) float64, in the file's units and frame.
        confidence: (J,) in [0, 1] (1 where the file gives none; higher: more trusted).
        format: the file format read (:data:`JOINT_FORMATS`), or where the joints came from.
        source: the file read (for messages).
    """

    names: tuple[str, ...]
    positions: np.ndarray
    confidence: np.ndarray
    format: str = "fusereg"
    source: str = ""

    def __post_init__(self):
        where = self.source or "joints"
        names = tuple(str(n) for n in self.names)
        unknown = [n for n in names if n not in CANONICAL_JOINTS]
        if unknown:
            raise LandmarkError(f"{where}: unknown joint name(s) {unknown}; canonical names: {list(CANONICAL_JOINTS)}")
        twice = sorted({n for n in names if names.count(n) > 1})
        if twice:
            raise LandmarkError(f"{where}: joint(s) {twice} given twice")
        x = np.asarray(self.positions, dtype=np.float64)
        if x.shape != (len(names), 3):
            raise LandmarkError(f"{where}: {len(names)} joint names but positions of shape {x.shape}, expected ({len(names)}, 3)")
        bad = [n for n, ok in zip(names, np.isfinite(x).all(axis=1)) if not ok]
        if bad:
            raise LandmarkError(f"{where}: joint(s) {bad} have NaN or Inf coordinates")
        c = np.asarray(self.confidence, dtype=np.float64).ravel()
        if c.shape != (len(names),) or not (np.isfinite(c).all() and (c >= 0).all() and (c <= 1).all()):
            raise LandmarkError(f"{where}: expected {len(names)} confidences in [0, 1], got {np.asarray(self.confidence).tolist()}")
        object.__setattr__(self, "names", names)
        object.__setattr__(self, "positions", x)
        object.__setattr__(self, "confidence", c)
        self._check_sides(where)

    def _check_sides(self, where: str) -> None:
        index = {n: i for i, n in enumerate(self.names)}
        extent = float(np.ptp(self.positions, axis=0).max()) if len(self.names) > 1 else 0.0
        for name in self.names:
            other = _other_side(name)
            if name.startswith("left_") and other in index:
                i, j = index[name], index[other]
                if np.linalg.norm(self.positions[i] - self.positions[j]) <= _COINCIDE * extent:
                    raise LandmarkError(f"{where}: {name} and {other} are the same point {self.positions[i].tolist()}: a lost track, or sides mixed up")

    def __len__(self) -> int:
        return len(self.names)

    def scaled(self, factor: float) -> CaptureJoints:
        """The joints with positions times ``factor`` (> 0): e.g. 0.001 from millimetres to metres,
        the factor by which the registration scales the scan."""
        f = float(factor)
        if not (math.isfinite(f) and f > 0):
            raise LandmarkError(f"{self.source or 'joints'}: a scale factor must be a positive number, got {factor!r}")
        return dataclasses.replace(self, positions=self.positions * f)

    def subset(self, names: Iterable[str]) -> CaptureJoints:
        """The joints among ``names`` that are present, in the order of ``names``."""
        names = list(names)
        unknown = [n for n in names if n not in CANONICAL_JOINTS]
        if unknown:
            raise LandmarkError(f"{self.source or 'joints'}: unknown joint name(s) {unknown}; canonical names: {list(CANONICAL_JOINTS)}")
        index = {n: i for i, n in enumerate(self.names)}
        keep = [index[n] for n in names if n in index]
        return dataclasses.replace(self, names=tuple(self.names[i] for i in keep), positions=self.positions[keep], confidence=self.confidence[keep])

    def swap_sides(self) -> CaptureJoints:
        """The same points with left and right exchanged (a mislabelled file, undone or made)."""
        return dataclasses.replace(self, names=tuple(_other_side(n) for n in self.names))

    def position(self, name: str) -> np.ndarray:
        """(3,) the position of joint ``name``; LandmarkError when absent."""
        if name not in self.names:
            raise LandmarkError(f"{self.source or 'joints'}: no joint {name!r}; has {list(self.names)}")
        return self.positions[self.names.index(name)]

    def to_dict(self) -> dict:
        """The ``fusereg`` JSON format (module doc)."""
        return {
            "format": "fusereg",
            "joints": {n: p.tolist() for n, p in zip(self.names, self.positions)},
            "confidence": dict(zip(self.names, self.confidence.tolist())),
        }


# -- file formats ---------------------------------------------------------------------------------

#: Kinect v2 JointType order (the SDK's enum values 0..24; the order BodyScanner-Kinect writes).
KINECT_V2_NAMES = (
    "SpineBase", "SpineMid", "Neck", "Head", "ShoulderLeft", "ElbowLeft", "WristLeft", "HandLeft",
    "ShoulderRight", "ElbowRight", "WristRight", "HandRight", "HipLeft", "KneeLeft", "AnkleLeft", "FootLeft",
    "HipRight", "KneeRight", "AnkleRight", "FootRight", "SpineShoulder", "HandTipLeft", "ThumbLeft", "HandTipRight", "ThumbRight",
)  # fmt: skip

#: OpenPose BODY_25 keypoint order.
BODY25_NAMES = (
    "Nose", "Neck", "RShoulder", "RElbow", "RWrist", "LShoulder", "LElbow", "LWrist", "MidHip", "RHip", "RKnee",
    "RAnkle", "LHip", "LKnee", "LAnkle", "REye", "LEye", "REar", "LEar", "LBigToe", "LSmallToe", "LHeel", "RBigToe", "RSmallToe", "RHeel",
)  # fmt: skip

#: COCO-17 keypoint order.
COCO17_NAMES = (
    "nose", "left_eye", "right_eye", "left_ear", "right_ear", "left_shoulder", "right_shoulder", "left_elbow", "right_elbow",
    "left_wrist", "right_wrist", "left_hip", "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle",
)  # fmt: skip


def _kinect_table() -> dict[str, tuple[str, ...]]:
    t = {"pelvis": ("SpineBase",), "spine_mid": ("SpineMid",), "spine_top": ("SpineShoulder",), "neck": ("Neck",), "head": ("Head",)}
    for side, word in (("left", "Left"), ("right", "Right")):
        for joint in ("shoulder", "elbow", "wrist", "hand", "hip", "knee", "ankle", "foot"):
            t[f"{side}_{joint}"] = (joint.capitalize() + word,)
    return t


def _body25_table() -> dict[str, tuple[str, ...]]:
    t = {"nose": ("Nose",), "spine_top": ("Neck",), "pelvis": ("MidHip",)}
    for side, s in (("left", "L"), ("right", "R")):
        for joint in ("eye", "ear", "shoulder", "elbow", "wrist", "hip", "knee", "ankle"):
            t[f"{side}_{joint}"] = (s + joint.capitalize(),)
        t[f"{side}_foot"] = (f"{s}BigToe", f"{s}SmallToe")  # toe tips: their mean, a little ahead of the toes' bases
    return t


@dataclasses.dataclass(frozen=True)
class _Format:
    """One file format: its reader (path, text -> source name -> (xyz, confidence) pairs, in
    file order), the canonical joint -> source name(s) table (several: their mean), and the
    source names it knows but leaves out."""

    reader: Callable
    table: dict[str, tuple[str, ...]]
    ignored: tuple[str, ...] = ()


def _fail(path, problem: str) -> LandmarkError:
    return LandmarkError(f"{path}: {problem}")


def _floats(path, name: str, values) -> list[float]:
    try:
        return [float(v) for v in values]
    except (TypeError, ValueError):
        raise _fail(path, f"joint {name!r}: expected numbers, got {list(values)!r}") from None


def _add(path, out: list, name: str, xyz, conf: float = 1.0) -> None:
    xyz = _floats(path, name, xyz)
    if len(xyz) != 3:
        raise _fail(path, f"joint {name!r}: expected 3 coordinates, got {len(xyz)}")
    if not all(math.isfinite(v) for v in xyz):
        raise _fail(path, f"joint {name!r} has NaN or Inf coordinates {xyz}")
    if not (math.isfinite(conf) and 0.0 <= conf <= 1.0):
        raise _fail(path, f"joint {name!r}: confidence {conf!r} outside [0, 1]")
    out.append((name, np.array(xyz), float(conf)))


_TRACKING = {"tracked": 1.0, "inferred": 0.5, "nottracked": 0.0}


def _tracking(path, name: str, value) -> float:
    """A confidence from a number in [0, 1] or a Kinect tracking state's name (``Tracked``,
    ``Inferred``, ``NotTracked``); the number 2 is Kinect's ``Tracked`` enum value."""
    key = str(value).strip().lower().replace("_", "").replace(" ", "")
    if key in _TRACKING:
        return _TRACKING[key]
    try:
        c = float(value)
    except (TypeError, ValueError):
        raise _fail(path, f"joint {name!r}: confidence or tracking state {value!r} not understood") from None
    return 1.0 if c == 2.0 else c


def _read_kinect_csv(path, text: str) -> list:
    out: list = []
    for k, line in enumerate(text.splitlines(), start=1):
        cells = [c.strip() for c in line.replace(";", ",").replace("\t", ",").split(",")]
        if not any(cells):
            continue
        head = cells[0].lower()
        if head in ("joints", "joint", "name") and k <= 2:
            continue  # the header
        if head in ("degree", "degrees", "tilt"):
            continue  # the sensor's tilt angle, not a joint
        if len(cells) not in (4, 5):
            raise _fail(path, f"line {k}: expected Name,x,y,z, got {line.strip()[:80]!r}")
        conf = _tracking(path, cells[0], cells[4]) if len(cells) == 5 else 1.0
        _add(path, out, cells[0], cells[1:4], conf)
    return out


def _xyz_of(path, name: str, value):
    """[x, y, z] from a list or an {"x", "y", "z"} object (any case, optionally under "position")."""
    if isinstance(value, dict):
        low = {str(k).lower(): v for k, v in value.items()}
        if "position" in low and isinstance(low["position"], dict):
            return _xyz_of(path, name, low["position"])
        if not all(a in low for a in "xyz"):
            raise _fail(path, f"joint {name!r}: expected x, y and z, got keys {sorted(value)}")
        return [low["x"], low["y"], low["z"]]
    if isinstance(value, (list, tuple)):
        return value
    raise _fail(path, f"joint {name!r}: expected [x, y, z] or {{x, y, z}}, got {value!r}")


def _record_confidence(path, name: str, value) -> float:
    if not isinstance(value, dict):
        return 1.0
    low = {str(k).lower(): v for k, v in value.items()}
    for key in ("confidence", "trackingstate", "tracking_state", "state"):
        if key in low:
            return _tracking(path, name, low[key])
    return 1.0


def _read_kinect_json(path, data) -> list:
    if isinstance(data, dict):
        low = {str(k).lower(): v for k, v in data.items()}
        if "joints" in low:
            data = low["joints"]
    out: list = []
    if isinstance(data, dict):
        for name, value in data.items():
            _add(path, out, str(name), _xyz_of(path, str(name), value), _record_confidence(path, str(name), value))
        return out
    if not isinstance(data, list):
        raise _fail(path, "Kinect JSON: expected {name: [x, y, z]} or a list of joint records")
    for k, rec in enumerate(data):
        if not isinstance(rec, dict):
            raise _fail(path, f"Kinect JSON: record {k} is not an object")
        low = {str(key).lower(): v for key, v in rec.items()}
        name = next((low[key] for key in ("name", "jointtype", "joint", "type") if key in low), None)
        if isinstance(name, int) and not isinstance(name, bool) and 0 <= name < len(KINECT_V2_NAMES):
            name = KINECT_V2_NAMES[name]
        if not isinstance(name, str):
            raise _fail(path, f"Kinect JSON: record {k} has no joint name ('name' or 'JointType')")
        _add(path, out, name, _xyz_of(path, name, rec), _record_confidence(path, name, rec))
    return out


def _read_body25(path, data) -> list:
    people = data.get("people") if isinstance(data, dict) else None
    if not isinstance(people, list) or not people:
        raise _fail(path, "OpenPose JSON: no 'people'")
    rows = []
    for k, person in enumerate(people):
        flat = person.get("pose_keypoints_3d") if isinstance(person, dict) else None
        if not isinstance(flat, list) or len(flat) not in (75, 100):
            got = len(flat) if isinstance(flat, list) else flat
            raise _fail(path, f"OpenPose JSON: person {k}: 'pose_keypoints_3d' must hold 25 x (x, y, z, c) numbers, got {got!r}")
        a = np.array(_floats(path, f"person {k}", flat)).reshape(25, -1)
        rows.append(np.column_stack([a, np.ones(25)]) if a.shape[1] == 3 else a)
    best = max(range(len(rows)), key=lambda k: rows[k][:, 3].sum())
    if len(rows) > 1:
        log.info("%s: %d people, using person %d (highest total confidence)", path, len(rows), best)
    out: list = []
    for name, (x, y, z, c) in zip(BODY25_NAMES, rows[best]):
        if c > 0:  # OpenPose's missing keypoints: confidence 0 (and usually zeros)
            _add(path, out, name, (x, y, z), min(float(c), 1.0))
    return out


def _read_coco17(path, data) -> list:
    if isinstance(data, dict):
        data = data.get("keypoints_3d")
    if isinstance(data, list) and len(data) in (51, 68) and all(not isinstance(v, (list, dict)) for v in data):
        data = np.array(_floats(path, "keypoints_3d", data)).reshape(17, -1).tolist()
    if not isinstance(data, list) or len(data) != 17:
        got = len(data) if isinstance(data, list) else type(data).__name__
        raise _fail(path, f"COCO-17 JSON: 'keypoints_3d' must hold 17 keypoints [x, y, z(, c)], got {got}")
    out: list = []
    for name, kp in zip(COCO17_NAMES, data):
        v = _floats(path, name, kp) if isinstance(kp, (list, tuple)) else None
        if v is None or len(v) not in (3, 4):
            raise _fail(path, f"keypoint {name!r}: expected [x, y, z] or [x, y, z, c], got {kp!r}")
        if len(v) == 3 or v[3] > 0:
            _add(path, out, name, v[:3], min(v[3], 1.0) if len(v) == 4 else 1.0)
    return out


def _read_fusereg(path, data) -> list:
    joints = data.get("joints") if isinstance(data, dict) else None
    conf = data.get("confidence", {}) if isinstance(data, dict) else {}
    if not isinstance(joints, dict) or not isinstance(conf, dict):
        raise _fail(path, 'fusereg joints JSON: expected {"format": "fusereg", "joints": {name: [x, y, z]}, "confidence": {name: c}}')
    out: list = []
    for name, xyz in joints.items():
        _add(path, out, str(name), _xyz_of(path, str(name), xyz), _tracking(path, str(name), conf.get(name, 1.0)))
    return out


#: Format name -> its reader and name table (module doc).
JOINT_FORMATS: dict[str, _Format] = {
    "kinect_csv": _Format(_read_kinect_csv, _kinect_table(), ("HandTipLeft", "ThumbLeft", "HandTipRight", "ThumbRight")),
    "kinect_json": _Format(_read_kinect_json, _kinect_table(), ("HandTipLeft", "ThumbLeft", "HandTipRight", "ThumbRight")),
    "openpose_body25": _Format(_read_body25, _body25_table(), ("LHeel", "RHeel")),
    "coco17": _Format(_read_coco17, {n: (n,) for n in COCO17_NAMES}),
    "fusereg": _Format(_read_fusereg, {n: (n,) for n in CANONICAL_JOINTS}),
}


def _unique_keys(path):
    def hook(pairs):
        seen: dict = {}
        for key, value in pairs:
            if key in seen:
                raise _fail(path, f"joint or key {key!r} given twice in one JSON object")
            seen[key] = value
        return seen

    return hook


def _json_format(data) -> str | None:
    """The JSON format a parsed file looks like, or None."""
    if isinstance(data, dict):
        declared = data.get("format")
        if isinstance(declared, str) and declared in JOINT_FORMATS:
            return declared
        if "people" in data:
            return "openpose_body25"
        if "keypoints_3d" in data:
            return "coco17"
        low = {str(k).lower() for k in data}
        if "joints" in low or low & {n.lower() for n in KINECT_V2_NAMES}:
            return "kinect_json"
    if isinstance(data, list):
        if (len(data) == 17 and all(isinstance(v, list) for v in data)) or (len(data) in (51, 68) and all(isinstance(v, (int, float)) for v in data)):
            return "coco17"
        if data and all(isinstance(v, dict) for v in data):
            return "kinect_json"
    return None


def _canonical(path, fmt: str, records: list) -> tuple[list[str], np.ndarray, np.ndarray]:
    """Map source-named records to canonical joints (module doc); unknown names are errors."""
    spec = JOINT_FORMATS[fmt]
    by_key = {src.lower(): src for sources in spec.table.values() for src in sources} | {n.lower(): n for n in spec.ignored}
    found: dict[str, tuple[np.ndarray, float]] = {}
    for name, xyz, conf in records:
        src = by_key.get(name.lower())
        if src is None:
            known = [s for sources in spec.table.values() for s in sources] + list(spec.ignored)
            raise _fail(path, f"unknown {fmt} joint name {name!r}; known: {known}")
        if src in found:
            raise _fail(path, f"joint {src!r} given twice")
        found[src] = (xyz, conf)
    names, positions, confidence = [], [], []
    for canonical, sources in spec.table.items():
        got = [found[s] for s in sources if s in found and found[s][1] > 0]
        if got:
            names.append(canonical)
            positions.append(np.mean([g[0] for g in got], axis=0))
            confidence.append(float(np.mean([g[1] for g in got])))
    return names, np.array(positions).reshape(-1, 3), np.array(confidence)


def _read_text(path: Path) -> str:
    if not path.exists():
        raise _fail(path, "joints file not found")
    if path.is_dir():
        raise _fail(path, "is a directory, not a joints file")
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise _fail(path, f"cannot read the joints file ({e.strerror or e})") from None
    if b"\x00" in raw:
        raise _fail(path, "binary content, not a joints text file (CSV or JSON)")
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError:
        raise _fail(path, "not UTF-8 text, not a joints file (CSV or JSON)") from None
    if not text.strip():
        raise _fail(path, "the joints file is empty")
    return text


def load_joints(path: str | Path, format: str = "auto") -> CaptureJoints:
    """Read a capture's joints file (formats: module doc) into canonical joints.

    Args:
        path: the file.
        format: a name of :data:`JOINT_FORMATS`, or ``"auto"``: ``.csv`` / ``.txt`` files are
            ``kinect_csv``, JSON files are told apart by their keys (``"format"``, ``"people"``,
            ``"keypoints_3d"``, Kinect joint names).

    Returns:
        :class:`CaptureJoints` of the joints with confidence > 0, in the file's units and frame.

    Raises:
        LandmarkError naming the file: missing, a directory, binary or unreadable, an unknown
        format or joint name, NaN or Inf coordinates, a joint given twice, a left and a right
        joint at the same point, or fewer than :data:`MIN_JOINTS` usable joints.
    """
    path = Path(path)
    if format != "auto" and format not in JOINT_FORMATS:
        raise LandmarkError(f"{path}: unknown joints format {format!r}; allowed: auto, {', '.join(JOINT_FORMATS)}")
    text = _read_text(path)
    fmt, data = format, None
    looks_json = text.lstrip()[:1] in ("{", "[")
    if fmt == "auto" and not looks_json:
        first = text.lstrip().split(",", 1)[0].strip().lower()
        if path.suffix.lower() not in (".csv", ".txt", "") and first not in {"joints"} | {n.lower() for n in KINECT_V2_NAMES}:
            raise _fail(path, f"unknown joints format (neither JSON nor a Kinect CSV); expected one of {', '.join(JOINT_FORMATS)} (see fusereg.body.joints)")
        fmt = "kinect_csv"
    if fmt != "kinect_csv":
        try:
            data = json.loads(text, object_pairs_hook=_unique_keys(path))
        except json.JSONDecodeError as e:
            raise _fail(path, f"not valid JSON ({e}), nor a Kinect CSV") from None
        if fmt == "auto":
            fmt = _json_format(data)
            if fmt is None:
                raise _fail(path, f"unknown joints format; expected one of {', '.join(JOINT_FORMATS)} (see fusereg.body.joints)")
    records = JOINT_FORMATS[fmt].reader(path, text if fmt == "kinect_csv" else data)
    names, positions, confidence = _canonical(path, fmt, records)
    if len(names) < MIN_JOINTS:
        raise _fail(path, f"only {len(names)} usable joints ({', '.join(names) or 'none'}); a body needs at least {MIN_JOINTS}")
    return CaptureJoints(tuple(names), positions, confidence, fmt, str(path))


# -- where the canonical joints lie on a body model -----------------------------------------------


@dataclasses.dataclass(frozen=True)
class ModelJoint:
    """Where a canonical joint lies on a model's posed skeleton.

    Attributes:
        joints: model joint name -> weight (summing to 1): the joint is the weighted mean of
            their posed positions (a bone's head on Anny, SMPL-X's joints).
        offset: (left, up, forward) metres in the body's rest frame (``body.left``,
            ``body.up``, their cross product), turned with ``carrier``'s rotation: for points
            no model joint marks (the head's centre, the nose, the ears).
        carrier: the model joint whose rotation carries the offset (default: the first of
            ``joints``).
        weight: trust in [0, 1] (the fit's per-joint weight): lower where a capture's joint and
            the model's are defined differently (a Kinect head is its centre, an OpenPose foot
            the toe tips) or drift with the shape.
    """

    joints: Mapping[str, float]
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    carrier: str | None = None
    weight: float = 1.0

    def mirrored(self) -> ModelJoint:
        """The other side's joint (``.L`` <-> ``.R`` on Anny, ``left_`` <-> ``right_`` on SMPL-X)."""

        def flip(n: str) -> str:
            for a, b in ((".L", ".R"), (".R", ".L")):
                if n.endswith(a):
                    return n[: -len(a)] + b
            return _other_side(n)

        left, up, forward = self.offset
        return ModelJoint({flip(n): w for n, w in self.joints.items()}, (-left, up, forward), self.carrier and flip(self.carrier), self.weight)


def _both_sides(left: dict[str, ModelJoint]) -> dict[str, ModelJoint]:
    out = {}
    for name, joint in left.items():
        out[name] = joint
        if name.startswith("left_"):
            out[_other_side(name)] = joint.mirrored()
    return out


def _mean(*names: str) -> dict[str, float]:
    return {n: 1.0 / len(names) for n in names}


# Face points from the midpoint of the eyes (eyeball centres), turned with the head; measured on
# Anny's neutral body (its head vertices: bounding-box centre, nose tip, most lateral point at the
# ears), in metres (left, up, forward).
_HEAD_CENTRE = (0.0, 0.005, -0.062)
_NOSE = (0.0, -0.039, 0.042)
_EAR = (0.086, -0.006, -0.087)

#: Anny: canonical joint -> bone head(s). Checked on the neutral body (z up, facing -y, left +x;
#: hips at z = -0.007, knees -0.40, ankles -0.80, sole -0.87, shoulders 0.43, elbows 0.24,
#: wrists 0.12, skull base 0.61, top 0.76): ``upperleg01`` is the hip joint, ``lowerleg01`` the
#: knee, ``foot`` the ankle, the ``toe*-1`` heads the toes' bases (14 cm ahead of the ankle, as a
#: Kinect foot), ``upperarm01`` the shoulder, ``lowerarm01`` the elbow, ``wrist`` the wrist, the
#: ``finger2..5-1`` heads the knuckles (10 cm past the wrist, as a Kinect hand). ``spine_top``: the
#: clavicles' heads (top of the sternum, 2 cm above the shoulders: OpenPose's neck is at their
#: height, Kinect's spine-shoulder 4 cm above); ``neck``: ``neck02`` (Kinect's neck, 11 cm above
#: the shoulders); ``spine_mid``: a third of the way from ``spine02`` to ``spine01`` (Kinect's spine
#: mid, 57 % of the way up from the hips to the spine-shoulder). ``head`` is the skull's centre,
#: 5 cm above the ``head`` bone's head (which sits at the skull's base).
ANNY_JOINTS: dict[str, ModelJoint] = _both_sides(
    {
        "pelvis": ModelJoint(_mean("upperleg01.L", "upperleg01.R")),
        "spine_mid": ModelJoint({"spine02": 2 / 3, "spine01": 1 / 3}, weight=0.5),
        "spine_top": ModelJoint(_mean("clavicle.L", "clavicle.R")),
        "neck": ModelJoint({"neck02": 1.0}, weight=0.5),
        "head": ModelJoint(_mean("eye.L", "eye.R"), _HEAD_CENTRE, "head", weight=0.5),
        "nose": ModelJoint(_mean("eye.L", "eye.R"), _NOSE, "head", weight=0.5),
        "left_eye": ModelJoint({"eye.L": 1.0}, weight=0.5),
        "left_ear": ModelJoint(_mean("eye.L", "eye.R"), _EAR, "head", weight=0.5),
        "left_shoulder": ModelJoint({"upperarm01.L": 1.0}),
        "left_elbow": ModelJoint({"lowerarm01.L": 1.0}),
        "left_wrist": ModelJoint({"wrist.L": 1.0}),
        "left_hand": ModelJoint(_mean(*(f"finger{k}-1.L" for k in range(2, 6))), weight=0.5),
        "left_hip": ModelJoint({"upperleg01.L": 1.0}),
        "left_knee": ModelJoint({"lowerleg01.L": 1.0}),
        "left_ankle": ModelJoint({"foot.L": 1.0}),
        "left_foot": ModelJoint(_mean(*(f"toe{k}-1.L" for k in range(1, 6))), weight=0.5),
    }
)

#: SMPL-X: canonical joint -> its joints (y up, facing +z, left +x). Its named joints stand for
#: themselves; ``pelvis`` is the hips' midpoint (SMPL-X's own pelvis joint sits higher, a capture's
#: at the hips); ``spine_top`` between the collars' and the neck joint (the neck joint is at the
#: neck's base, the collars below the shoulders); ``neck`` most of the way to SMPL-X's ``head``
#: joint (at the top of the neck); ``hand`` the four fingers' first joints; head centre, nose and
#: ears from the eyes as on Anny. Not checked against the licensed SMPL-X files (fusereg's tests
#: have only a stand-in): the heights follow SMPL-X's published joint layout.
SMPLX_JOINTS: dict[str, ModelJoint] = _both_sides(
    {
        "pelvis": ModelJoint(_mean("left_hip", "right_hip")),
        "spine_mid": ModelJoint({"spine2": 1.0}, weight=0.5),
        "spine_top": ModelJoint({"left_collar": 0.25, "right_collar": 0.25, "neck": 0.5}),
        "neck": ModelJoint({"neck": 0.3, "head": 0.7}, weight=0.5),
        "head": ModelJoint(_mean("left_eye_smplhf", "right_eye_smplhf"), _HEAD_CENTRE, "head", weight=0.5),
        "nose": ModelJoint(_mean("left_eye_smplhf", "right_eye_smplhf"), _NOSE, "head", weight=0.5),
        "left_eye": ModelJoint({"left_eye_smplhf": 1.0}, weight=0.5),
        "left_ear": ModelJoint(_mean("left_eye_smplhf", "right_eye_smplhf"), _EAR, "head", weight=0.5),
        "left_shoulder": ModelJoint({"left_shoulder": 1.0}),
        "left_elbow": ModelJoint({"left_elbow": 1.0}),
        "left_wrist": ModelJoint({"left_wrist": 1.0}),
        "left_hand": ModelJoint(_mean(*(f"left_{f}1" for f in ("index", "middle", "ring", "pinky"))), weight=0.5),
        "left_hip": ModelJoint({"left_hip": 1.0}),
        "left_knee": ModelJoint({"left_knee": 1.0}),
        "left_ankle": ModelJoint({"left_ankle": 1.0}),
        "left_foot": ModelJoint({"left_foot": 1.0}, weight=0.5),
    }
)

#: Body model name -> its canonical joint table.
MODEL_JOINTS: dict[str, dict[str, ModelJoint]] = {"anny": ANNY_JOINTS, "smplx": SMPLX_JOINTS}


@dataclasses.dataclass(frozen=True, eq=False)
class JointMap:
    """A model's joint table resolved against one body: canonical joints as linear maps of the
    posed joints and transforms (:func:`joint_map`).

    Attributes:
        names: (C,) canonical names.
        matrix: (C, J) weights of the model's joints (rows sum to 1).
        carrier: (C,) the model joint whose rotation turns each offset.
        offset: (C, 3) offsets in the model's rest frame (metres).
        weight: (C,) the table's trust in each joint.
    """

    names: tuple[str, ...]
    matrix: np.ndarray
    carrier: np.ndarray
    offset: np.ndarray
    weight: np.ndarray

    def positions(self, joints, transforms):
        """(C, 3) canonical joints of a posed body from its (J, 3) joints and (J, 4, 4)
        transforms (a forward pass's, global similarity included); numpy in, numpy out, or torch
        in, torch out (differentiable)."""
        if isinstance(joints, np.ndarray):
            return self.matrix @ joints + np.einsum("cab,cb->ca", transforms[self.carrier, :3, :3], self.offset)
        import torch

        m = torch.as_tensor(self.matrix, dtype=joints.dtype, device=joints.device)
        off = torch.as_tensor(self.offset, dtype=joints.dtype, device=joints.device)
        return m @ joints + torch.einsum("cab,cb->ca", transforms[torch.as_tensor(self.carrier, device=joints.device), :3, :3], off)

    def subset(self, names: Iterable[str]) -> JointMap:
        """The rows of ``names`` (each must be in ``self.names``), in that order."""
        idx = [self.names.index(n) for n in names]
        return JointMap(tuple(self.names[i] for i in idx), self.matrix[idx], self.carrier[idx], self.offset[idx], self.weight[idx])


def joint_map(body: ParametricBody, table: Mapping[str, ModelJoint] | None = None) -> JointMap:
    """:data:`MODEL_JOINTS` ``[body.name]`` (or ``table``) resolved against ``body``'s joints.

    Raises LandmarkError when the model has no table or the table names a joint it lacks.
    """
    if table is None:
        if body.name not in MODEL_JOINTS:
            raise LandmarkError(f"no canonical joint table for body model {body.name!r}; have {sorted(MODEL_JOINTS)}")
        table = MODEL_JOINTS[body.name]
    index = {n: i for i, n in enumerate(body.joint_names)}
    missing = sorted({n for mj in table.values() for n in (*mj.joints, mj.carrier or "") if n and n not in index})
    if missing:
        raise LandmarkError(f"{body.name}: the joint table names joint(s) {missing} the model lacks")
    up, left = (np.asarray(v, dtype=np.float64) / np.linalg.norm(v) for v in (body.up, body.left))
    frame = np.stack([left, up, np.cross(left, up)], axis=1)  # (left, up, forward) -> model frame
    names = tuple(table)
    matrix = np.zeros((len(names), body.n_joints))
    carrier = np.zeros(len(names), dtype=np.int64)
    offset = np.zeros((len(names), 3))
    for c, name in enumerate(names):
        mj = table[name]
        for joint, w in mj.joints.items():
            matrix[c, index[joint]] += w
        matrix[c] /= matrix[c].sum()
        carrier[c] = index[mj.carrier or next(iter(mj.joints))]
        offset[c] = frame @ np.asarray(mj.offset, dtype=np.float64)
    return JointMap(names, matrix, carrier, offset, np.array([table[n].weight for n in names]))


def model_joints(body: ParametricBody, output: BodyOutput, names: Iterable[str] | None = None) -> CaptureJoints:
    """The canonical joints of a body (a :meth:`~fusereg.body.model.ParametricBody.forward`
    output) as :class:`CaptureJoints` of confidence 1, in the body's frame and units.

    ``names``: the joints wanted (default: all the model's table gives)."""
    jmap = joint_map(body)
    if names is not None:
        names = [n for n in names if n in jmap.names]
        jmap = jmap.subset(names)
    return CaptureJoints(jmap.names, jmap.positions(output.joints, output.transforms), np.ones(len(jmap.names)), f"model:{body.name}", body.name)


# -- inverse kinematics -----------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, eq=False)
class JointsFit:
    """How well a body posed by :func:`pose_from_joints` meets the capture's joints.

    Attributes:
        names: (C,) the canonical joints fitted (in the capture and the model's table).
        residual: (C,) distance of each fitted joint to the captured one (the capture's units,
            metres for a body of scale 1; lower is better).
        weight: (C,) each joint's weight in the fit (confidence times the table's trust).
        mean_residual: mean of ``residual`` (lower is better).
        mirrored: True when the fit with the capture's left and right swapped meets the joints
            much better (mean residual below 60 % and 1 cm lower): the file's sides are
            probably mislabelled, or its frame mirrored; the fit kept the sides as given.
        mirror_residual: that swapped fit's mean residual (NaN when not checked).
        loss: the final objective (module doc; lower is better).
        seconds: wall time of the whole call.
    """

    names: tuple[str, ...]
    residual: np.ndarray
    weight: np.ndarray
    mean_residual: float
    mirrored: bool
    mirror_residual: float
    loss: float
    seconds: float


def _anneal(start: float, end: float, k: int, n: int) -> float:
    return start if n <= 1 else start * (end / start) ** (k / (n - 1))


def _initial_motion(rest: np.ndarray, target: np.ndarray, w: np.ndarray, names: tuple[str, ...], with_scale: bool):
    """(rotation (3, 3), translation (3,), scale) of the closed form (module doc, step 1)."""
    from fusereg.geometry.alignment import umeyama

    trunk = np.array([n in _TRUNK for n in names]) & (w > 0)
    use = trunk if trunk.sum() >= 4 else w > 0
    sim = umeyama(rest[use], target[use], w[use], with_scale=True)
    if with_scale:
        return sim.rotation, sim.translation, sim.scale
    if not 0.5 < sim.scale < 2.0:
        log.warning("the capture's joints are %.3g times the size of the mean body: are they in metres? (CaptureJoints.scaled)", sim.scale)
    ww = w[use] / w[use].sum()
    return sim.rotation, ww @ target[use] - sim.rotation @ (ww @ rest[use]), 1.0


def _posed_skeleton(body: ParametricBody, shape, pose, rotation, translation, scale):
    """Torch: (J, 4, 4) transforms and (J, 3) joints of ``torch_forward`` without skinning the
    mesh, which the joints do not need (a third of an Anny forward and backward pass)."""
    import roma

    _, transforms, joints = body._forward_model(shape, pose)
    r = scale * roma.rotvec_to_rotmat(rotation)
    g = transforms.new_zeros(4, 4)
    g[:3, :3], g[:3, 3], g[3, 3] = r, translation, 1.0
    return g @ transforms, joints @ r.T + translation


def _solve(body, jmap: JointMap, target: np.ndarray, w: np.ndarray, steps: int, prior: float, shape_prior: float, sigma: float, size: str):
    """One IK fit (module doc, steps 1-2): (BodyParams, final loss)."""
    import torch
    from scipy.spatial.transform import Rotation

    dt = torch.float64
    rest = body.forward(body.params())
    rot0, trans0, scale0 = _initial_motion(jmap.positions(rest.joints, rest.transforms), target, w, jmap.names, size == "scale")
    rotation = torch.tensor(Rotation.from_matrix(rot0).as_rotvec(), dtype=dt, requires_grad=True)
    translation = torch.tensor(trans0, dtype=dt, requires_grad=True)
    log_scale = torch.tensor(math.log(scale0), dtype=dt, requires_grad=True)
    fit_idx = torch.as_tensor(body.joint_index(body.fit_joints))
    pose = torch.zeros(len(fit_idx), 3, dtype=dt, requires_grad=True)
    shape = torch.tensor(body.shape_default, dtype=dt, requires_grad=True)
    lo, hi = (torch.as_tensor(b, dtype=dt) for b in body.shape_bounds)
    span = torch.clamp(hi - lo, min=1e-6)
    mean_shape = torch.as_tensor(body.shape_default, dtype=dt)
    pose_weight = torch.as_tensor(1.0 / body.pose_spread() ** 2, dtype=dt)[:, None]
    x = torch.as_tensor(target, dtype=dt)
    wt = torch.as_tensor(w / w.sum(), dtype=dt)

    def objective(sig: float):
        full = torch.zeros(body.n_joints, 3, dtype=dt).index_put((fit_idx,), pose)
        transforms, joints = _posed_skeleton(body, shape, full, rotation, translation, torch.exp(log_scale))
        r2 = ((jmap.positions(joints, transforms) - x) ** 2).sum(dim=1)
        loss = (wt * r2 / (1.0 + r2 / sig**2)).sum() / _SIGMA_REF**2 + prior * (pose_weight * pose**2).sum()
        if size == "shape":
            loss = loss + shape_prior * (((shape - mean_shape) / span) ** 2).sum()
        return loss

    motion = [rotation, translation] + ([log_scale] if size == "scale" else [])
    posing = motion + [pose] + ([shape] if size == "shape" else [])
    value = float("nan")
    # (variables, kernel scale, iterations) of each L-BFGS restart: the global stage, then the
    # pose stage's restarts with the kernel shrinking (graduated non-convexity, as in fit.py).
    starts = list(range(0, steps, _LBFGS_ITER))
    runs = [(motion, _SIGMA_START, _LBFGS_ITER)]
    runs += [(posing, _anneal(_SIGMA_START, sigma, k, len(starts)), min(_LBFGS_ITER, steps - b)) for k, b in enumerate(starts)]
    for variables, sig, n_iter in runs:
        opt = torch.optim.LBFGS(variables, lr=1.0, max_iter=n_iter, history_size=20, line_search_fn="strong_wolfe")

        def closure(opt=opt, sig=sig):
            opt.zero_grad()
            loss = objective(sig)
            loss.backward()
            return loss

        value = float(opt.step(closure).detach())
        with torch.no_grad():
            shape.clamp_(lo, hi)
    with torch.no_grad():
        full = np.zeros((body.n_joints, 3))
        full[fit_idx.numpy()] = pose.numpy()
        params = BodyParams(body.name, shape.numpy().copy(), full, rotation.numpy().copy(), translation.numpy().copy(), float(torch.exp(log_scale)))
    return params, value


def _residual(body, jmap: JointMap, params: BodyParams, target: np.ndarray) -> np.ndarray:
    out = body.forward(params)
    return np.linalg.norm(jmap.positions(out.joints, out.transforms) - target, axis=1)


def pose_from_joints(
    body: ParametricBody,
    joints: CaptureJoints,
    *,
    steps: int = 100,
    prior: float = 0.05,
    shape_prior: float = 0.01,
    sigma: float = 0.05,
    size: Literal["shape", "scale", "fixed"] = "shape",
    check_mirror: bool = True,
    seed: int = 0,
) -> tuple[BodyParams, JointsFit]:
    """Pose ``body`` to a capture's joints by inverse kinematics (module doc).

    Args:
        body: the body model (it needs a table in :data:`MODEL_JOINTS`).
        joints: the capture's joints, in metres (:meth:`CaptureJoints.scaled`) in any frame.
        steps: L-BFGS iterations of the pose stage (the global stage takes 20 more).
        prior: weight of the pose prior (per-joint spreads: ``body.pose_spread()``).
        shape_prior: weight of the shape prior (``size="shape"``).
        sigma: the Geman-McClure kernel's final scale, metres: a joint farther off pulls less.
        size: how the body takes the capture's size: ``"shape"`` fits the shape vector (scale
            1: a body in metres), ``"scale"`` a global scale (the mean shape), ``"fixed"``
            neither (the mean body).
        check_mirror: also fit with the sides swapped, to tell a mirrored file (about doubles
            the time).
        seed: seeds torch (the fit has no randomness; this keeps it so).

    Returns:
        (the fitted :class:`~fusereg.body.model.BodyParams`, :class:`JointsFit`).

    Raises:
        LandmarkError when fewer than :data:`MIN_JOINTS` joints have confidence > 0 and a place
        in the model's table; ConfigError for bad settings.
    """
    import torch

    from fusereg.errors import ConfigError

    if size not in ("shape", "scale", "fixed"):
        raise ConfigError(f"pose_from_joints: size must be 'shape', 'scale' or 'fixed', got {size!r}")
    for name, value in (("steps", steps), ("prior", prior), ("shape_prior", shape_prior)):
        if not value >= 0:
            raise ConfigError(f"pose_from_joints: {name} must be >= 0, got {value!r}")
    if not sigma > 0:
        raise ConfigError(f"pose_from_joints: sigma must be > 0, got {sigma!r}")
    t0 = time.perf_counter()
    torch.manual_seed(seed)
    table = joint_map(body)
    given = joints.subset([n for n in table.names if n in joints.names])
    given = given.subset([n for n, c in zip(given.names, given.confidence) if c > 0])
    if len(given) < MIN_JOINTS:
        have = ", ".join(given.names) or "none"
        raise LandmarkError(f"{joints.source or 'joints'}: only {len(given)} joints ({have}) are usable on a {body.name} body; it needs at least {MIN_JOINTS}")

    def fit(capture: CaptureJoints):
        jmap = table.subset(capture.names)
        w = capture.confidence * jmap.weight
        params, loss = _solve(body, jmap, capture.positions, w, steps, prior, shape_prior, sigma, size)
        return params, loss, jmap, w, _residual(body, jmap, params, capture.positions)

    params, loss, jmap, w, residual = fit(given)
    mean = float(residual.mean())
    mirror, mirrored = float("nan"), False
    if check_mirror:
        mirror = float(fit(given.swap_sides())[4].mean())
        mirrored = mirror < _MIRROR_RATIO * mean and mean - mirror > _MIRROR_GAP
        if mirrored:
            log.warning(
                "%s: the joints fit %.1f cm better with left and right swapped (%.1f vs %.1f cm): mislabelled sides or a mirrored frame?",
                joints.source or "joints", 100 * (mean - mirror), 100 * mirror, 100 * mean,
            )  # fmt: skip
    fit_result = JointsFit(jmap.names, residual, w, mean, mirrored, mirror, loss, time.perf_counter() - t0)
    log.debug("joints fit: mean residual %.1f mm over %d joints in %.1fs", 1000 * mean, len(residual), fit_result.seconds)
    return params, fit_result
