"""Skeleton joints a capture gives: its joint files read into one canonical vocabulary.

A depth camera or a pose estimator writes a skeleton beside its scan: Kinect v2's 25 joints,
OpenPose's BODY_25 or COCO's 17 keypoints, lifted to 3D. :func:`load_joints` reads such a file
into :class:`CaptureJoints`, named in one canonical vocabulary (:data:`CANONICAL_JOINTS`; left and
right are always the person's own sides), in the file's units and frame. Where each canonical
joint lies on a body model, and a body posed to a capture's joints: :mod:`fusereg.body.joints`.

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
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np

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
    "other_side",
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

def other_side(name: str) -> str:
    """``name`` of the other side (``left_hand`` -> ``right_hand``); unsided names unchanged."""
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
            other = other_side(name)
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
        return dataclasses.replace(self, names=tuple(other_side(n) for n in self.names))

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
            raise _fail(path, f"unknown joints format (neither JSON nor a Kinect CSV); expected one of {', '.join(JOINT_FORMATS)} (see fusereg.landmarks.joints)")
        fmt = "kinect_csv"
    if fmt != "kinect_csv":
        try:
            data = json.loads(text, object_pairs_hook=_unique_keys(path))
        except json.JSONDecodeError as e:
            raise _fail(path, f"not valid JSON ({e}), nor a Kinect CSV") from None
        if fmt == "auto":
            fmt = _json_format(data)
            if fmt is None:
                raise _fail(path, f"unknown joints format; expected one of {', '.join(JOINT_FORMATS)} (see fusereg.landmarks.joints)")
    records = JOINT_FORMATS[fmt].reader(path, text if fmt == "kinect_csv" else data)
    names, positions, confidence = _canonical(path, fmt, records)
    if len(names) < MIN_JOINTS:
        raise _fail(path, f"only {len(names)} usable joints ({', '.join(names) or 'none'}); a body needs at least {MIN_JOINTS}")
    return CaptureJoints(tuple(names), positions, confidence, fmt, str(path))


