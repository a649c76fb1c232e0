"""What every parametric body model gives a fit and a re-posing: one base class over torch.

A model maps a shape vector and a pose (one axis-angle per joint) to a skinned mesh of a fixed
topology:

    vertices = scale * R(rotation) @ LBS(rest_vertices(shape, pose), weights, transforms) + translation

``rest_vertices`` is the shaped body in the model's rest pose (SMPL-X adds its pose correctives
there), ``transforms[j]`` carries rest-pose points skinned to joint j to the posed body (the global
similarity included), and ``weights`` (N, J) are the per-vertex skinning weights (LBS is
:func:`fusereg.body.lbs.skin`). The global similarity (rotation, translation, scale) is kept
outside the model, so every model has the same one and a fit can start from a closed-form
alignment (:mod:`fusereg.geometry.alignment`).

A subclass sets the attributes documented on :class:`ParametricBody` and implements
:meth:`ParametricBody._forward_model`; the rest (numpy forward, template, named poses, pose
files) is shared.

Pose file format (JSON; ``load_pose``)::

    {"model": "anny", "pose": {"upperarm01.L": [0.0, 0.3, 0.0], ...}}

``pose`` maps the model's joint names (``joint_names``) to axis-angle rotations in radians, in the
model's own convention (Anny: world-aligned axes at the bone's head; SMPL-X: the parent's frame);
joints left out keep the rest pose. ``model`` is optional and checked when given. A ``(J, 3)``
list under ``pose`` is accepted too.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from fusereg.body.lbs import skin
from fusereg.errors import ConfigError, FuseregError
from fusereg.landmarks.format import HUMAN_LANDMARKS, Landmarks
from fusereg.shapes import TriangleMesh
from fusereg.tolerances import DIRECTION

__all__ = ["BodyParams", "BodyOutput", "ParametricBody", "NAMED_POSES"]

#: Poses every model names: its rest pose, a T-pose (arms out, horizontal) and an A-pose (arms
#: 45 degrees below horizontal); legs stay as in the rest pose.
NAMED_POSES = ("rest", "T", "A")


@dataclasses.dataclass(frozen=True, eq=False)
class BodyParams:
    """The parameters of one body.

    Attributes:
        model: the model's name (``"anny"``, ``"smplx"``).
        shape: (S,) shape vector (Anny: phenotype values in [0, 1]; SMPL-X: betas).
        pose: (J, 3) axis-angle per joint, in the model's ``joint_names`` order.
        rotation: (3,) global axis-angle.
        translation: (3,) global translation (metres).
        scale: global scale (1 for bodies in metres).
    """

    model: str
    shape: np.ndarray
    pose: np.ndarray
    rotation: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))
    translation: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))
    scale: float = 1.0

    def __post_init__(self):
        for name, shape in (("shape", (-1,)), ("pose", (-1, 3)), ("rotation", (3,)), ("translation", (3,))):
            a = np.asarray(getattr(self, name), dtype=np.float64)
            if a.ndim != len(shape) or any(want not in (-1, got) for want, got in zip(shape, a.shape)):
                raise ConfigError(f"body parameters: {name} has shape {a.shape}, expected {shape}")
            if not np.isfinite(a).all():
                raise ConfigError(f"body parameters: {name} holds NaN or Inf")
            object.__setattr__(self, name, a)
        if not (np.isfinite(self.scale) and self.scale > 0):
            raise ConfigError(f"body parameters: scale must be a positive number, got {self.scale!r}")
        object.__setattr__(self, "scale", float(self.scale))

    def replace(self, **changes) -> BodyParams:
        return dataclasses.replace(self, **changes)

    def to_dict(self, body: ParametricBody | None = None) -> dict:
        """JSON data; with ``body``, shape and pose are also given by name (easier to read)."""
        out = {
            "model": self.model,
            "shape": self.shape.tolist(),
            "pose": self.pose.tolist(),
            "rotation": self.rotation.tolist(),
            "translation": self.translation.tolist(),
            "scale": self.scale,
        }
        if body is not None:
            out["shape_by_name"] = dict(zip(body.shape_labels, self.shape.tolist()))
            out["pose_by_name"] = {j: r for j, r in zip(body.joint_names, self.pose.tolist()) if any(r)}
        return out

    @classmethod
    def from_dict(cls, data: dict, what: str = "body parameters") -> BodyParams:
        missing = [k for k in ("model", "shape", "pose") if k not in data]
        if missing:
            raise ConfigError(f"{what}: missing key(s) {missing}")
        keys = ("model", "shape", "pose", "rotation", "translation", "scale")
        return cls(**{k: data[k] for k in keys if k in data})


@dataclasses.dataclass(frozen=True, eq=False)
class BodyOutput:
    """One forward pass.

    Attributes:
        vertices: (N, 3) the posed body.
        rest_vertices: (N, 3) the shaped body in the rest pose, model frame (before skinning).
        transforms: (J, 4, 4) rest-pose point of joint j -> posed point (global similarity included).
        joints: (J, 3) posed joint positions.
        faces: (M, 3) the model's triangles.
    """

    vertices: np.ndarray
    rest_vertices: np.ndarray
    transforms: np.ndarray
    joints: np.ndarray
    faces: np.ndarray

    def mesh(self, name: str = "body") -> TriangleMesh:
        return TriangleMesh(self.vertices, self.faces, name=name)


def _turn(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(3,) the axis-angle of the smallest rotation taking direction ``a`` to direction ``b``."""
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    axis = np.cross(a, b)
    sine = np.linalg.norm(axis)
    return np.zeros(3) if sine < DIRECTION else axis / sine * np.arctan2(sine, a @ b)


def _similarity_torch(rotation, translation, scale):
    """4x4 matrix of x -> scale * R(rotation) x + translation (torch, differentiable)."""
    import roma
    import torch

    m = torch.zeros(4, 4, dtype=rotation.dtype, device=rotation.device)
    m[:3, :3] = scale * roma.rotvec_to_rotmat(rotation)
    m[:3, 3] = translation
    m[3, 3] = 1.0
    return m


class ParametricBody:
    """Base of the body models (see the module doc).

    Subclasses set:
        name: the model's name, as in :data:`fusereg.body.BODY_MODELS`.
        joint_names: (J,) joint (bone) names; a pose is one axis-angle per joint, in this order.
        shape_labels: (S,) names of the shape coefficients.
        shape_default: (S,) the mean body's shape vector (the template's).
        shape_bounds: ((S,), (S,)) lowest and highest allowed shape values.
        faces: (M, 3) triangles.
        weights: (N, J) skinning weights (rows sum to 1).
        fit_joints: names of the joints a body fit poses (the body's large joints: no fingers,
            toes, eyes or jaw).
        fit_joint_spread: fit joint name -> its typical rotation away from the rest pose, in
            degrees (the pose prior's scale; joints not named get 1 radian). Short spine
            segments and clavicles barely turn, elbows and knees swing far.
        landmark_indices: :data:`HUMAN_LANDMARKS` name -> vertex index.
        up, left: (3,) unit vectors of the model frame: up, and towards the body's left.
        arm_joints: side "L"/"R" -> (shoulder, elbow, wrist) joint names, for the named poses.
        leg_joints: side "L"/"R" -> (hip, knee, ankle) joint names, for :meth:`limb_twists`.
        device: torch device.
    and implement :meth:`_forward_model`.
    """

    name: str
    joint_names: tuple[str, ...]
    shape_labels: tuple[str, ...]
    shape_default: np.ndarray
    shape_bounds: tuple[np.ndarray, np.ndarray]
    faces: np.ndarray
    weights: np.ndarray
    fit_joints: tuple[str, ...]
    fit_joint_spread: dict[str, float]
    landmark_indices: dict[str, int]
    up: np.ndarray
    left: np.ndarray
    arm_joints: dict[str, tuple[str, str, str]]
    leg_joints: dict[str, tuple[str, str, str]]
    device: str = "cpu"

    # -- to implement ---------------------------------------------------------------------------

    def _forward_model(self, shape, pose):
        """Torch, differentiable: (S,) shape, (J, 3) pose -> (rest_vertices (N, 3), transforms
        (J, 4, 4), joints (J, 3)), all in the model frame (no global similarity)."""
        raise NotImplementedError

    # -- shared ---------------------------------------------------------------------------------

    @property
    def n_vertices(self) -> int:
        return len(self.weights)

    @property
    def n_joints(self) -> int:
        return len(self.joint_names)

    def params(self, shape=None, pose=None, rotation=None, translation=None, scale: float = 1.0) -> BodyParams:
        """Parameters with defaults: the mean shape, the rest pose, no global motion."""
        return BodyParams(
            self.name,
            self.shape_default if shape is None else shape,
            np.zeros((self.n_joints, 3)) if pose is None else pose,
            np.zeros(3) if rotation is None else rotation,
            np.zeros(3) if translation is None else translation,
            scale,
        )

    def check_params(self, params: BodyParams) -> BodyParams:
        """``params`` if it belongs to this model; raises ConfigError naming the mismatch."""
        if params.model != self.name:
            raise ConfigError(f"body parameters are for the {params.model!r} model, not {self.name!r}")
        if params.shape.shape != (len(self.shape_labels),) or params.pose.shape != (self.n_joints, 3):
            raise ConfigError(
                f"{self.name} body parameters: shape {params.shape.shape} and pose {params.pose.shape}, "
                f"expected ({len(self.shape_labels)},) and ({self.n_joints}, 3)"
            )
        return params

    def torch_forward(self, shape, pose, rotation, translation, scale):
        """Torch, differentiable: posed vertices (N, 3), transforms (J, 4, 4), rest vertices (N, 3), joints (J, 3)."""
        rest, transforms, joints = self._forward_model(shape, pose)
        g = _similarity_torch(rotation, translation, scale)
        transforms = g @ transforms
        weights = self.weights_torch(rest.dtype)
        vertices = skin(rest, weights, transforms)
        joints = joints @ g[:3, :3].T + g[:3, 3]
        return vertices, transforms, rest, joints

    def weights_torch(self, dtype):
        import torch

        cached = getattr(self, "_weights_t", None)
        if cached is None or cached.dtype != dtype:
            import warnings

            # Sparse: a vertex has a handful of bones (at most 9 of Anny's 104), see lbs.skin.
            with warnings.catch_warnings():
                warnings.filterwarnings("ignore", message="Sparse CSR tensor support is in beta")
                cached = torch.as_tensor(self.weights, dtype=dtype, device=self.device).to_sparse_csr()
            self._weights_t = cached
        return cached

    def forward(self, params: BodyParams) -> BodyOutput:
        """The body of ``params`` (numpy, float64)."""
        import torch

        p = self.check_params(params)
        t = {
            k: torch.as_tensor(v, dtype=torch.float64, device=self.device) for k, v in (("s", p.shape), ("p", p.pose), ("r", p.rotation), ("t", p.translation))
        }
        with torch.no_grad():
            v, tr, rest, joints = self.torch_forward(t["s"], t["p"], t["r"], t["t"], torch.tensor(p.scale, dtype=torch.float64))
        as_np = lambda x: x.detach().cpu().numpy().astype(np.float64)
        return BodyOutput(as_np(v), as_np(rest), as_np(tr), as_np(joints), self.faces)

    def template(self, name: str | None = None) -> TriangleMesh:
        """The mean body in the rest pose: the template scans are matched to."""
        return self.forward(self.params()).mesh(name or f"{self.name}_template")

    def landmarks(self, mesh: TriangleMesh | None = None) -> Landmarks:
        """:data:`HUMAN_LANDMARKS` as vertex indices (the same on every body of this model)."""
        if mesh is not None and len(mesh.points) != self.n_vertices:
            raise ValueError(f"{getattr(mesh, 'name', 'mesh')}: has {len(mesh.points)} vertices, a {self.name} body has {self.n_vertices}")
        return Landmarks(HUMAN_LANDMARKS, np.array([self.landmark_indices[n] for n in HUMAN_LANDMARKS]))

    def pose_spread(self) -> np.ndarray:
        """(len(fit_joints),) each fit joint's typical rotation, radians (see ``fit_joint_spread``)."""
        return np.array([np.deg2rad(self.fit_joint_spread.get(j, np.rad2deg(1.0))) for j in self.fit_joints])

    def joint_index(self, names) -> np.ndarray:
        index = {n: i for i, n in enumerate(self.joint_names)}
        unknown = [n for n in names if n not in index]
        if unknown:
            raise ConfigError(f"{self.name}: unknown joint(s) {unknown}; see joint_names")
        return np.array([index[n] for n in names], dtype=np.int64)

    # -- poses ----------------------------------------------------------------------------------

    def named_pose(self, name: str) -> np.ndarray:
        """(J, 3) pose ``"rest"``, ``"T"`` or ``"A"`` (see :data:`NAMED_POSES`)."""
        if name not in NAMED_POSES:
            raise ConfigError(f"unknown pose {name!r}; named poses: {list(NAMED_POSES)}, or a pose JSON file")
        if name == "rest":
            return np.zeros((self.n_joints, 3))
        return self.arms_pose({"T": 0.0, "A": 45.0}[name], straighten=False)

    def arms_pose(self, below_deg: float, straighten: bool = True) -> np.ndarray:
        """(J, 3) the rest pose with both upper arms turned out to the sides, ``below_deg``
        degrees below horizontal (0: a T-pose). ``straighten`` first turns each forearm onto its
        upper arm's line: people hold their elbows straight to be scanned, while the rest pose
        of some models bends them (Anny's hands then sit 10 cm in front of the hips)."""
        pose = np.zeros((self.n_joints, 3))
        joints = self.forward(self.params()).joints
        up, left = self.up / np.linalg.norm(self.up), self.left / np.linalg.norm(self.left)
        below = np.deg2rad(below_deg)
        for side, names in self.arm_joints.items():
            s, e, w = self.joint_index(names)
            upper = joints[e] - joints[s]
            if straighten:
                # Applied before the shoulder's turn in the rest frame (both models compose
                # a child's rotation inside its parent's), so the forearm then follows it.
                pose[e] = _turn(joints[w] - joints[e], upper)
            out = left if side == "L" else -left
            pose[s] = _turn(upper, np.cos(below) * out - np.sin(below) * up)
        return pose

    def limb_twists(self, pose: np.ndarray) -> dict[str, float]:
        """Each limb joint's turn about its own bone, in degrees (signed, in (-180, 180]): the twist
        of the swing-twist split of its rotation about the rest direction to its child joint.
        Keys ``"hip.L"``, ``"knee.L"``, ``"shoulder.L"``, ``"elbow.L"`` and the same ``.R``. Both
        models turn a joint in axes aligned with the rest pose's (Anny's world axes at the bone,
        SMPL-X's parent frame, the world's at rest), so the rest direction is the axis."""
        from scipy.spatial.transform import Rotation

        pose = np.asarray(pose, dtype=np.float64).reshape(self.n_joints, 3)
        rest = self.forward(self.params()).joints
        out = {}
        for side in ("L", "R"):
            for names, labels in ((self.leg_joints[side], ("hip", "knee")), (self.arm_joints[side], ("shoulder", "elbow"))):
                ids = self.joint_index(names)
                for k, label in enumerate(labels):
                    axis = rest[ids[k + 1]] - rest[ids[k]]
                    q = Rotation.from_rotvec(pose[ids[k]]).as_quat()  # x, y, z, w
                    twist = 2.0 * np.degrees(np.arctan2(q[:3] @ axis / np.linalg.norm(axis), q[3]))
                    out[f"{label}.{side}"] = float((twist + 180.0) % 360.0 - 180.0)
        return out

    def hinges(self) -> list[tuple[str, int, np.ndarray, np.ndarray, np.ndarray]]:
        """The knees and elbows as hinges: ``(key, joint, upper, lower, axis)`` each, with the
        joint's index, the rest pose's unit upper and lower bones, and the unit axis about which
        a positive turn flexes it (a knee's shin back, an elbow's forearm forward). The flexion
        plane is the one of the rest bones and the body's front. Keys ``"knee.L"``, ``"elbow.L"``,
        ``.R``."""
        rest = self.forward(self.params()).joints
        front = np.cross(self.left, self.up)
        unit = lambda v: v / np.linalg.norm(v)
        out = []
        for side in ("L", "R"):
            for names, label, towards in ((self.leg_joints[side], "knee", -front), (self.arm_joints[side], "elbow", front)):
                i0, i1, i2 = self.joint_index(names)
                upper, lower = unit(rest[i1] - rest[i0]), unit(rest[i2] - rest[i1])
                out.append((f"{label}.{side}", int(i1), upper, lower, unit(np.cross(lower, towards))))
        return out

    def joint_bends(self, pose: np.ndarray) -> dict[str, tuple[float, float]]:
        """Each knee's and elbow's ``(bend, side)`` in degrees (:meth:`hinges`). ``bend``: the
        angle between the upper and the lower bone in the joint's flexion plane (0 straight,
        positive flexed; negative bent backwards); ``side``: the lower bone's angle out of that
        plane (a hinge barely leaves it). The plane turns with the upper bone, so a limb turned
        about its own bone shows here as a side bend."""
        from scipy.spatial.transform import Rotation

        pose = np.asarray(pose, dtype=np.float64).reshape(self.n_joints, 3)
        out = {}
        for key, joint, upper, lower, axis in self.hinges():
            v = Rotation.from_rotvec(pose[joint]).apply(lower)
            in_plane = v - (v @ axis) * axis
            bend = np.degrees(np.arctan2(np.cross(upper, in_plane) @ axis, upper @ in_plane))
            out[key] = (float(bend), float(np.degrees(np.arcsin(np.clip(v @ axis, -1.0, 1.0)))))
        return out

    def load_pose(self, path: str | Path) -> np.ndarray:
        """(J, 3) pose from a pose JSON file (module doc); errors name the file and the problem."""
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except FileNotFoundError:
            raise FuseregError(f"{path}: pose file not found") from None
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise FuseregError(f"{path}: not a readable pose JSON file ({e})") from None
        if not isinstance(data, dict) or "pose" not in data:
            raise FuseregError(f'{path}: a pose file holds {{"pose": {{joint: [rx, ry, rz], ...}}}}')
        if data.get("model", self.name) != self.name:
            raise FuseregError(f"{path}: a pose for the {data['model']!r} model, not {self.name!r}")
        pose = np.zeros((self.n_joints, 3))
        table = data["pose"]
        try:
            if isinstance(table, dict):
                idx = self.joint_index(list(table))
                pose[idx] = np.asarray(list(table.values()), dtype=np.float64).reshape(-1, 3)
            else:
                pose[:] = np.asarray(table, dtype=np.float64).reshape(self.n_joints, 3)
        except (ValueError, TypeError, ConfigError) as e:
            raise FuseregError(f"{path}: bad pose ({e}); expected {self.n_joints} joints of 3 numbers") from None
        if not np.isfinite(pose).all():
            raise FuseregError(f"{path}: the pose holds NaN or Inf")
        return pose

    def pose(self, spec: str | Path) -> np.ndarray:
        """A named pose (``rest``, ``T``, ``A``) or a pose file."""
        return self.named_pose(str(spec)) if str(spec) in NAMED_POSES else self.load_pose(spec)
