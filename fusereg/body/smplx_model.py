"""SMPL-X bodies from the user's own model files, behind the :class:`ParametricBody` interface.

SMPL-X may not be redistributed, so fusereg ships no model: the user registers at
https://smpl-x.is.tue.mpg.de, downloads "SMPL-X npz" and passes its folder (or one of its
``SMPLX_{NEUTRAL,MALE,FEMALE}.npz`` files) as ``model_path``. The ``smplx`` package reads the
data; the forward pass is written here with its ``smplx.lbs`` helpers, stopping before skinning,
so the base class applies the skinning and the global similarity the same way for every model.

Model files are never unpickled (a pickle can run code): the .npz is read with
``allow_pickle=False`` and only the arrays smplx needs are handed to it, through a temporary
copy, so smplx's own ``allow_pickle=True`` load never meets an object array. ``.pkl`` models are
refused.

Conventions (SMPL-X's): metres, y up, the body faces +z, +x is the body's left. The rest pose is
SMPL-X's T-pose with flat hands. A pose is 55 axis-angles in the parent joint's frame, in
``smplx.joint_names.JOINT_NAMES[:55]`` order: the root (pelvis) first, 21 body joints, jaw, two
eyes, then 15 joints per hand (full axis-angle, no PCA, relative to the flat hand).
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import tempfile
import zipfile
from pathlib import Path
from typing import ClassVar

import numpy as np

from fusereg.body.model import ParametricBody
from fusereg.errors import ConfigError
from fusereg.landmarks.format import HUMAN_LANDMARKS

__all__ = ["GENDERS", "SMPLXBody", "model_file"]

GENDERS = ("neutral", "male", "female")
N_JOINTS = 55

_DOWNLOAD = (
    "SMPL-X model files are not distributed with fusereg: register (free, non-commercial licence) at "
    "https://smpl-x.is.tue.mpg.de and download 'SMPL-X npz', which holds SMPLX_NEUTRAL.npz, "
    "SMPLX_MALE.npz and SMPLX_FEMALE.npz; pass that folder or file as the model path. "
    "`--body anny` needs no download."
)

# The arrays smplx.SMPLX reads from a model file, with their shapes (N vertices, M faces, K shape
# components; None: any).
_NEEDED = {
    "v_template": ("N", 3),
    "f": (None, 3),
    "shapedirs": ("N", 3, None),
    "posedirs": ("N", 3, 9 * (N_JOINTS - 1)),
    "J_regressor": (N_JOINTS, "N"),
    "kintree_table": (2, N_JOINTS),
    "weights": ("N", N_JOINTS),
    "hands_componentsl": (None, 45),
    "hands_componentsr": (None, 45),
    "hands_meanl": (45,),
    "hands_meanr": (45,),
    "lmk_faces_idx": (None,),
    "lmk_bary_coords": (None, 3),
}

# The joints a body fit poses: spine, neck, head and limbs down to wrists and ankles. The root is
# left to the global rotation; fingers, toes, eyes and jaw stay in the rest pose.
_FIT_JOINTS = ("spine1", "spine2", "spine3", "neck", "head") + tuple(
    f"{s}_{j}" for s in ("left", "right") for j in ("collar", "shoulder", "elbow", "wrist", "hip", "knee", "ankle")
)
# Typical rotations (degrees) for the pose prior, as Anny's (fusereg.body.anny_model): SMPL-X has
# three spine joints where Anny has five, so each may turn a little more.
_SPREAD = {"spine1": 8, "spine2": 8, "spine3": 8, "neck": 10, "head": 15} | {
    f"{s}_{j}": deg for s in ("left", "right") for j, deg in (("collar", 6), ("wrist", 15), ("ankle", 12))
}
_FINGERS = ("index", "middle", "pinky", "ring", "thumb")


def _import_smplx():
    try:
        import smplx
        import smplx.joint_names
        import smplx.lbs
    except ImportError as e:
        raise ConfigError(f"the SMPL-X body model needs the smplx package (pip install smplx): {e}") from None
    return smplx


def model_file(model_path, gender: str) -> Path:
    """The .npz to read: ``model_path`` itself, or ``SMPLX_<GENDER>.npz`` in that folder (or its
    ``smplx/`` subfolder, the layout ``smplx.create`` expects)."""
    if model_path is None or str(model_path) in ("", "None"):
        raise ConfigError(f"the SMPL-X body model needs a model path (a folder holding SMPLX_{gender.upper()}.npz). {_DOWNLOAD}")
    path = Path(model_path).expanduser()
    if path.suffix.lower() == ".pkl":
        raise ConfigError(
            f"{path}: .pkl model files are pickles, which fusereg does not load (unpickling can run code); use the npz version of the model. {_DOWNLOAD}"
        )
    if path.is_file():
        if path.suffix.lower() != ".npz":
            raise ConfigError(f"{path}: not an .npz file; expected an SMPL-X model such as SMPLX_{gender.upper()}.npz. {_DOWNLOAD}")
        return path
    if path.suffix.lower() == ".npz":
        raise ConfigError(f"SMPL-X model file not found: {path}. {_DOWNLOAD}")
    name = f"SMPLX_{gender.upper()}.npz"
    for candidate in (path / name, path / "smplx" / name):
        if candidate.is_file():
            return candidate
    pkl = path / f"SMPLX_{gender.upper()}.pkl"
    hint = f" (found {pkl}: pickles are not loaded, use the npz version)" if pkl.is_file() else ""
    raise ConfigError(f"SMPL-X model file not found: {path / name}{hint}. {_DOWNLOAD}")


def _read_npz(file: Path) -> dict[str, np.ndarray]:
    """The arrays smplx needs, read without unpickling; ConfigError names the file and the key."""
    try:
        archive = np.load(file, allow_pickle=False)
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
        raise ConfigError(f"{file}: not a readable SMPL-X .npz file ({e})") from None
    if not isinstance(archive, np.lib.npyio.NpzFile):
        raise ConfigError(f"{file}: a single array, not an SMPL-X .npz model file")
    data: dict[str, np.ndarray] = {}
    with archive:
        for key in _NEEDED:
            if key not in archive.files:
                raise ConfigError(f"{file}: no {key!r} array; not a complete SMPL-X model file. {_DOWNLOAD}")
            try:
                a = archive[key]
            except (ValueError, OSError, EOFError, zipfile.BadZipFile) as e:
                # ValueError: an object array, which only a pickle load would read.
                raise ConfigError(f"{file}: array {key!r} cannot be read without unpickling, which fusereg does not do ({e})") from None
            if not (np.issubdtype(a.dtype, np.number) or a.dtype == bool):
                raise ConfigError(f"{file}: array {key!r} has dtype {a.dtype}, expected numbers")
            data[key] = a
    _check_shapes(file, data)
    return data


def _check_shapes(file: Path, data: dict[str, np.ndarray]) -> None:
    n = data["v_template"].shape[0] if data["v_template"].ndim else -1
    for key, want in _NEEDED.items():
        got = data[key].shape
        expected = tuple(n if w == "N" else w for w in want)
        if len(got) != len(expected) or any(w is not None and g != w for g, w in zip(got, expected)):
            shown = tuple("N" if w == "N" else ("*" if w is None else w) for w in want)
            raise ConfigError(f"{file}: array {key!r} has shape {got}, expected {shown} (N = {n} vertices, {N_JOINTS} joints)")
    if not (data["weights"].sum(axis=1) > 0.5).all():
        raise ConfigError(f"{file}: skinning 'weights' rows must sum to 1")
    f = data["f"]
    if f.size and (f.min() < 0 or f.max() >= n):
        raise ConfigError(f"{file}: faces 'f' index vertices outside 0..{n - 1}")


def _build_smplx(file: Path, data: dict[str, np.ndarray], gender: str, num_betas: int):
    """smplx.SMPLX (float64) built from a temporary copy that holds only ``data``."""
    import torch

    smplx = _import_smplx()
    with tempfile.TemporaryDirectory(prefix="fusereg_smplx_") as tmp:
        safe = Path(tmp) / f"SMPLX_{gender.upper()}.npz"
        np.savez(safe, **data)
        try:
            # smplx prints a warning for files with fewer shape components than SMPL-X v1.1's 400.
            with contextlib.redirect_stdout(io.StringIO()):
                return smplx.SMPLX(
                    str(safe), gender=gender, ext="npz", num_betas=num_betas, use_pca=False, flat_hand_mean=True, dtype=torch.float64, batch_size=1
                )
        except (AssertionError, AttributeError, IndexError, KeyError, RuntimeError, TypeError, ValueError) as e:
            # smplx asserts and indexes without checks of its own: name the user's file.
            raise ConfigError(f"{file}: smplx could not build the model ({type(e).__name__}: {e})") from None


@dataclasses.dataclass(frozen=True)
class _Tensors:
    """The model arrays the forward pass uses, in one dtype and device."""

    v_template: object  # (N, 3)
    shapedirs: object  # (N, 3, S)
    posedirs: object  # (9 * (J - 1), 3N)
    J_regressor: object  # (J, N)
    parents: object  # (J,) long, root -1

    def to(self, dtype, device) -> _Tensors:
        cast = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        return _Tensors(**{k: v.to(device) if k == "parents" else v.to(device=device, dtype=dtype) for k, v in cast.items()})


class SMPLXBody(ParametricBody):
    """SMPL-X bodies (shape: ``num_betas`` betas; pose: 55 axis-angles, see the module doc).

    Args:
        model_path: folder holding ``SMPLX_<GENDER>.npz`` (or its ``smplx/`` subfolder), or the
            .npz file itself (then ``gender`` only names the copy handed to smplx).
        gender: ``"neutral"``, ``"male"`` or ``"female"``.
        device: torch device.
        num_betas: shape components to use (at most what the file holds; SMPL-X v1.0 files
            give 10).

    Attributes:
        model_file: the .npz read.
        gender: the gender loaded.
    """

    name = "smplx"
    up = np.array([0.0, 1.0, 0.0])
    left = np.array([1.0, 0.0, 0.0])
    arm_joints: ClassVar[dict[str, tuple[str, str, str]]] = {"L": ("left_shoulder", "left_elbow", "left_wrist"), "R": ("right_shoulder", "right_elbow", "right_wrist")}
    leg_joints: ClassVar[dict[str, tuple[str, str, str]]] = {"L": ("left_hip", "left_knee", "left_ankle"), "R": ("right_hip", "right_knee", "right_ankle")}
    fit_joints = _FIT_JOINTS
    fit_joint_spread = _SPREAD

    def __init__(self, model_path=None, gender: str = "neutral", device: str = "cpu", num_betas: int = 10):
        import torch

        gender = str(gender).lower()
        if gender not in GENDERS:
            raise ConfigError(f"SMPL-X gender {gender!r} unknown; allowed: {list(GENDERS)}")
        try:
            num_betas = int(num_betas)  # create_body passes its arguments as strings
        except ValueError:
            raise ConfigError(f"SMPL-X num_betas must be an integer, got {num_betas!r}") from None
        if num_betas < 1:
            raise ConfigError(f"SMPL-X num_betas must be at least 1, got {num_betas}")
        self.device = str(device)
        self.gender = gender
        self.model_file = model_file(model_path, gender)
        model = _build_smplx(self.model_file, _read_npz(self.model_file), gender, num_betas)

        smplx = _import_smplx()
        self.joint_names = tuple(smplx.joint_names.JOINT_NAMES[:N_JOINTS])
        n_betas = int(model.num_betas)
        self.shape_labels = tuple(f"beta{i}" for i in range(n_betas))
        self.shape_default = np.zeros(n_betas)
        self.shape_bounds = (np.full(n_betas, -5.0), np.full(n_betas, 5.0))
        self.faces = np.asarray(model.faces, dtype=np.int64)
        # smplx rounds the weights to float32. Rows that sum to 1 exactly keep the global
        # translation exact when the base class skins with it folded into the transforms.
        weights = model.lbs_weights.detach().cpu().numpy().astype(np.float64)
        self.weights = weights / weights.sum(axis=1, keepdims=True)
        self._t64 = _Tensors(model.v_template, model.shapedirs, model.posedirs, model.J_regressor, model.parents).to(torch.float64, self.device)
        self._cache: dict = {}

        rest = model.v_template.detach().cpu().numpy().astype(np.float64)
        joints = model.J_regressor.detach().cpu().numpy().astype(np.float64) @ rest
        self._choose_landmarks(rest, joints)

    def _tensors(self, dtype, device) -> _Tensors:
        key = (dtype, str(device))
        if key not in self._cache:
            self._cache[key] = self._t64.to(dtype, device)
        return self._cache[key]

    def _forward_model(self, shape, pose):
        # smplx.lbs.lbs up to (not including) skinning: shaped template, pose correctives from the
        # non-root rotations, and the relative joint transforms A (rest point -> posed point).
        import torch
        from smplx.lbs import batch_rigid_transform, batch_rodrigues, blend_shapes, vertices2joints

        t = self._tensors(pose.dtype, pose.device)
        v_shaped = t.v_template + blend_shapes(shape.to(pose.dtype)[None], t.shapedirs)
        rest_joints = vertices2joints(t.J_regressor, v_shaped)
        rot = batch_rodrigues(pose.reshape(-1, 3)).reshape(1, -1, 3, 3)
        eye = torch.eye(3, dtype=pose.dtype, device=pose.device)
        v_posed = v_shaped + ((rot[:, 1:] - eye).reshape(1, -1) @ t.posedirs).reshape(1, -1, 3)
        joints, transforms = batch_rigid_transform(rot, rest_joints, t.parents, dtype=pose.dtype)
        return v_posed[0], transforms[0], joints[0]

    # -- landmarks ------------------------------------------------------------------------------

    def _part(self, names) -> np.ndarray:
        """Vertices whose heaviest skinning joint is one of ``names``."""
        dominant = self.weights.argmax(axis=1)
        part = np.flatnonzero(np.isin(dominant, self.joint_index(names)))
        if not len(part):
            raise ConfigError(f"{self.model_file}: no vertex is skinned mainly to {list(names)}; cannot place the landmarks")
        return part

    def _choose_landmarks(self, rest: np.ndarray, joints: np.ndarray) -> None:
        """One vertex per landmark on the mean body in the rest pose, from the skinning weights."""
        j = {n: i for i, n in enumerate(self.joint_names)}

        def farthest(names, direction) -> int:
            part = self._part(names)
            return int(part[np.argmax(rest[part] @ direction)])

        picks = {"head_top": farthest(("head",), self.up)}
        for side in ("left", "right"):
            # Hand: the fingertip farthest along the forearm (elbow -> wrist).
            fingers = tuple(f"{side}_{f}{k}" for f in _FINGERS for k in (1, 2, 3))
            picks[f"{side}_hand"] = farthest((f"{side}_wrist",) + fingers, joints[j[f"{side}_wrist"]] - joints[j[f"{side}_elbow"]])
            # Foot: the toe tip farthest along the foot (ankle -> toe-base joint).
            picks[f"{side}_foot"] = farthest((f"{side}_ankle", f"{side}_foot"), joints[j[f"{side}_foot"]] - joints[j[f"{side}_ankle"]])
        self.landmark_indices: dict[str, int] = {name: picks[name] for name in HUMAN_LANDMARKS}
