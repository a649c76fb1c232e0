"""Anny bodies as plain triangle meshes with fixed, named extremity landmarks.

A thin layer over the ``anny`` package (NAVER Labs' parametric human model):

- :class:`AnnyBody` poses and shapes the model and returns its skin as a
  :class:`~fusereg.shapes.TriangleMesh`: the largest connected piece only (Anny's eyes, teeth and
  tongue are separate pieces, which would leave geodesic distances undefined), so every body has
  the same N = 13,348 vertices, the same faces, and vertex i is the same point of the body on
  every phenotype and pose. ``vertex_ids`` maps them back to Anny's template vertices.
- :meth:`AnnyBody.landmarks` gives :data:`~fusereg.landmarks.format.HUMAN_LANDMARKS` as fixed vertex
  indices, chosen once on the neutral body.
- :func:`random_body` draws a seeded phenotype and a mild pose.

Conventions (Anny's): metres, z up, the body faces -y, and x points to the body's left; Anny's
``.L`` bones are on the body's left side. Anny's model data is built once (about 1-3 minutes)
and cached under ``$ANNY_CACHE_DIR`` (default ``~/.cache/anny``); later loads take seconds.

Pose: a dict mapping Anny bone labels (``AnnyBody.bone_labels``, e.g. ``"lowerarm01.L"``) to an
axis-angle rotation (3,) in radians. Anny's default "local-ref" parameterization applies it about
the bone's head, in world-aligned axes of the neutral pose, after the parent's rotation; bones
left out keep the neutral pose. :attr:`AnnyBody.flexion_axes` and
:attr:`AnnyBody.abduction_axes` give the axes that bend elbows and knees and swing the limbs.
"""

from __future__ import annotations

import functools
import logging
import time
from collections.abc import Mapping
from typing import ClassVar

import numpy as np

from fusereg.body.model import BodyParams, ParametricBody
from fusereg.errors import ConfigError
from fusereg.geometry.topology import largest_component
from fusereg.landmarks.format import HUMAN_LANDMARKS
from fusereg.shapes import TriangleMesh

__all__ = ["AnnyBody", "random_body", "standing_body", "PHENOTYPE_RANGES"]

log = logging.getLogger(__name__)

#: Range of each phenotype value drawn by :func:`random_body` (all of Anny's lie in [0, 1]; on
#: ``age``, 0.33 is a child, 0.67 a young adult and 1 an old one).
PHENOTYPE_RANGES: dict[str, tuple[float, float]] = {
    "gender": (0.0, 1.0),
    "age": (0.55, 0.9),
    "muscle": (0.2, 0.8),
    "weight": (0.2, 0.8),
    "height": (0.2, 0.8),
    "proportions": (0.3, 0.7),
}

# Bone groups that make up each landmark's body part, and the bones whose direction points
# along it (from the first bone's head towards the mean of the others' heads).
_HAND_BONES = ("wrist", "finger", "metacarpal")
_FOOT_BONES = ("foot", "toe")
_FORWARD = np.array([0.0, -1.0, 0.0])  # Anny bodies face -y
_SIDE = {"L": np.array([1.0, 0.0, 0.0]), "R": np.array([-1.0, 0.0, 0.0])}  # outwards, per side

# The joints a body fit poses: spine, neck, head and limbs down to wrists and feet. Fingers, toes,
# eyes and twist bones are left in the rest pose: a scan rarely shows them well enough.
_FIT_JOINTS = ("spine05", "spine04", "spine03", "spine02", "spine01", "neck01", "neck02", "head") + tuple(
    f"{bone}.{s}" for s in ("L", "R") for bone in ("clavicle", "shoulder01", "upperarm01", "lowerarm01", "wrist", "upperleg01", "lowerleg01", "foot")
)

# Typical rotations (degrees) for the pose prior: each of the five spine segments and the
# clavicles turn a few degrees in a standing pose; without these spreads the fit bent the spine
# in a zig-zag and shrugged the clavicles to trade for correspondence error (Anny bench: vertex
# error 15 -> 11 mm). Unlisted fit joints (upper arms, elbows, thighs, knees) get 1 radian.
_SPREAD = {"spine05": 6, "spine04": 6, "spine03": 6, "spine02": 6, "spine01": 6, "neck01": 10, "neck02": 10, "head": 15} | {
    f"{bone}.{s}": deg for s in ("L", "R") for bone, deg in (("clavicle", 6), ("shoulder01", 6), ("wrist", 15), ("foot", 12))
}


def _anny_cache_exists() -> bool:
    from anny.models.model_data import CURRENT_DATA_VERSION
    from anny.paths import get_anny_cache_path

    root = get_anny_cache_path()
    return root is not None and any((root / f"v{CURRENT_DATA_VERSION}").glob("build_compact_model_data_*.safetensors"))


@functools.cache
def _anny_model(device: str = "cpu"):
    """The Anny model, built once per process (and once per machine by Anny's own cache)."""
    import anny  # lazy: heavy import (torch, roma)

    if not _anny_cache_exists():
        # A warning, not info: a first build takes minutes and should be said even under --quiet.
        log.warning("building the Anny body model once (a few minutes; cached in ~/.cache/anny or $ANNY_CACHE_DIR)")
    t0 = time.perf_counter()
    # Dense linear blend skinning: plain torch, no NVIDIA Warp kernels to compile on CPU.
    model = anny.Anny(skinning_method="lbs").to(device)
    log.debug("Anny model ready in %.1fs", time.perf_counter() - t0)
    return model


class AnnyBody(ParametricBody):
    """Anny bodies of any phenotype and pose as :class:`TriangleMesh`, one shared topology.

    A :class:`~fusereg.body.model.ParametricBody`: the shape vector is the phenotype (values in
    [0, 1], in ``phenotype_labels`` order) and the pose one axis-angle per bone (``bone_labels``
    order, the convention of the module doc). The rest pose is Anny's: arms about 48 degrees
    below horizontal.

    Args:
        device: torch device of the model ("cpu" or "cuda").

    Attributes:
        bone_labels: Anny's bone names, the keys a pose may use.
        phenotype_labels: Anny's phenotype names, the keys a phenotype may use (values in [0, 1],
            0.5 by default).
        vertex_ids: (N,) Anny template vertex of each mesh vertex.
        faces: (M, 3) triangles of every generated mesh, indexing its N vertices.
        flexion_axes: bone label -> (3,) unit axis; a positive angle about it bends the elbow
            (``lowerarm01.*``) or knee (``lowerleg01.*``), or swings the arm (``upperarm01.*``)
            or thigh (``upperleg01.*``) forwards.
        abduction_axes: bone label -> (3,) unit axis; a positive angle about it lifts the arm
            (``upperarm01.*``) or thigh (``upperleg01.*``) sideways, away from the body.
    """

    name = "anny"
    up = np.array([0.0, 0.0, 1.0])
    left = np.array([1.0, 0.0, 0.0])
    arm_joints: ClassVar[dict[str, tuple[str, str, str]]] = {"L": ("upperarm01.L", "lowerarm01.L", "wrist.L"), "R": ("upperarm01.R", "lowerarm01.R", "wrist.R")}
    leg_joints: ClassVar[dict[str, tuple[str, str, str]]] = {"L": ("upperleg01.L", "lowerleg01.L", "foot.L"), "R": ("upperleg01.R", "lowerleg01.R", "foot.R")}
    fit_joints = _FIT_JOINTS
    fit_joint_spread = _SPREAD

    def __init__(self, device: str = "cpu"):
        self.device = device
        self._model = _anny_model(device)
        self.bone_labels: tuple[str, ...] = tuple(self._model.bone_labels)
        self.phenotype_labels: tuple[str, ...] = tuple(self._model.phenotype_labels)
        self.joint_names = self.bone_labels
        self.shape_labels = self.phenotype_labels
        self.shape_default = np.full(len(self.shape_labels), 0.5)
        self.shape_bounds = (np.zeros(len(self.shape_labels)), np.ones(len(self.shape_labels)))
        faces = self._model.faces.detach().cpu().numpy().astype(np.int64)
        n_template = int(self._model.template_vertices.shape[0])
        self.vertex_ids = np.flatnonzero(largest_component(faces, n_template))
        remap = np.full(n_template, -1, dtype=np.int64)
        remap[self.vertex_ids] = np.arange(len(self.vertex_ids))
        keep = (remap[faces] >= 0).all(axis=1)
        self.faces = remap[faces[keep]]
        self.weights = self._model.dense_vertex_bone_weights.detach().cpu().numpy().astype(np.float64)[self.vertex_ids]
        neutral, heads = self._forward({}, {})
        self._choose_landmarks(neutral, heads)
        self._choose_axes(heads)

    def _forward_model(self, shape, pose):
        import roma
        import torch

        model = self._model
        deltas = torch.zeros(1, len(self.bone_labels), 4, 4, dtype=model.dtype, device=model.device)
        deltas[0, :, :3, :3] = roma.rotvec_to_rotmat(pose.to(model.dtype))
        deltas[0, :, 3, 3] = 1.0
        # Anny's forward() in parts, without its skinning of every vertex (the caller skins the
        # kept ones): about half the time of a fit's forward and backward pass.
        pose_in, phenotype, local, facial = model.get_tensor_inputs(deltas, shape.to(model.dtype)[None], None, None)
        rest = self._rest(shape, lambda: model.get_rest_model(model._get_phenotype_blendshape_coefficients(phenotype, local, facial)))
        transforms, posed = model.get_bone_transforms(pose_in, rest["rest_bone_poses"])
        ids = torch.as_tensor(self.vertex_ids, device=model.device)
        return rest["rest_vertices"][0][ids], transforms[0], posed[0, :, :3, 3]

    def _rest(self, shape, build):
        """The shaped body at rest, built by ``build()``; kept while the shape stays the same and
        needs no gradient (a fit's pose stages: a third of each forward pass, and its backward)."""
        if shape.requires_grad:
            return build()
        key = getattr(self, "_rest_key", None)
        if key is None or key.shape != shape.shape or key.dtype != shape.dtype or not bool((key == shape).all()):
            self._rest_key, self._rest_value = shape.detach().clone(), build()
        return self._rest_value

    # -- forward --------------------------------------------------------------------------------

    def _forward(self, phenotype: Mapping[str, float], pose: Mapping[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """(N, 3) mesh vertices and (J, 3) posed bone heads, in metres."""
        import torch
        from scipy.spatial.transform import Rotation

        model = self._model
        deltas = {}
        for label, rotvec in pose.items():
            m = np.eye(4)
            m[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
            deltas[label] = torch.as_tensor(m[None], dtype=model.dtype, device=model.device)
        with torch.no_grad():
            out = model(pose_parameters=deltas or None, phenotype_kwargs=dict(phenotype))
        verts = out["vertices"][0].detach().cpu().numpy().astype(np.float64)
        heads = out["bone_poses"][0, :, :3, 3].detach().cpu().numpy().astype(np.float64)
        return verts[self.vertex_ids], heads

    def _check_phenotype(self, phenotype: Mapping[str, float]) -> dict[str, float]:
        unknown = sorted(set(phenotype) - set(self.phenotype_labels))
        if unknown:
            raise ConfigError(f"unknown phenotype key(s) {unknown}; allowed: {list(self.phenotype_labels)}")
        out = {}
        for key, value in phenotype.items():
            v = float(value)
            if not 0.0 <= v <= 1.0:
                raise ConfigError(f"phenotype {key!r} = {value!r} must lie in [0, 1]")
            out[key] = v
        return out

    def _check_pose(self, pose: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        unknown = sorted(set(pose) - set(self.bone_labels))
        if unknown:
            raise ConfigError(f"unknown bone label(s) {unknown} in pose; see AnnyBody.bone_labels, e.g. 'lowerarm01.L'")
        out = {}
        for label, rotvec in pose.items():
            r = np.asarray(rotvec, dtype=np.float64)
            if r.shape != (3,) or not np.isfinite(r).all():
                raise ConfigError(f"pose[{label!r}]: expected a finite axis-angle vector of shape (3,), got {r.shape}")
            out[label] = r
        return out

    def generate(
        self,
        phenotype: Mapping[str, float] | None = None,
        pose: Mapping[str, np.ndarray] | None = None,
        seed: int = 0,
        name: str | None = None,
    ) -> TriangleMesh:
        """One body as a mesh of N vertices in metres (z up, facing -y).

        Args:
            phenotype: values in [0, 1] for some of ``phenotype_labels`` (others: 0.5).
            pose: bone label -> (3,) axis-angle in radians (see module doc); others: neutral.
            seed: when ``phenotype`` or ``pose`` is None, it is drawn by :func:`random_body`
                with this seed; otherwise unused.
            name: the mesh's name (default ``"anny_<seed>"``).
        """
        if phenotype is None or pose is None:
            drawn_phenotype, drawn_pose = random_body(seed, self)
            phenotype = drawn_phenotype if phenotype is None else phenotype
            pose = drawn_pose if pose is None else pose
        verts, _ = self._forward(self._check_phenotype(phenotype), self._check_pose(pose))
        return TriangleMesh(verts, self.faces, name=name or f"anny_{seed}")

    def params_of(self, phenotype: Mapping[str, float], pose: Mapping[str, np.ndarray]) -> BodyParams:
        """The :class:`BodyParams` of a (phenotype, pose) as :meth:`generate` takes them (e.g. from
        :func:`random_body`): phenotype keys left out are 0.5, bones left out keep the rest pose."""
        phenotype, pose = self._check_phenotype(phenotype), self._check_pose(pose)
        full_pose = np.zeros((self.n_joints, 3))
        if pose:
            full_pose[self.joint_index(list(pose))] = np.array(list(pose.values()))
        return self.params(shape=[phenotype.get(k, 0.5) for k in self.shape_labels], pose=full_pose)

    # -- landmarks ------------------------------------------------------------------------------

    def _part(self, prefixes: tuple[str, ...], side: str | None) -> np.ndarray:
        """Mesh vertices whose heaviest skinning bone starts with one of ``prefixes`` (on ``side``)."""
        weights = self._model.vertex_bone_weights.detach().cpu().numpy()[self.vertex_ids]
        bones = self._model.vertex_bone_indices.detach().cpu().numpy()[self.vertex_ids]
        dominant = bones[np.arange(len(bones)), weights.argmax(axis=1)]
        wanted = [
            j
            for j, label in enumerate(self.bone_labels)
            if label.split(".")[0].rstrip("0123456789-").startswith(prefixes) and (side is None or label.endswith(f".{side}"))
        ]
        return np.flatnonzero(np.isin(dominant, wanted))

    def _choose_landmarks(self, neutral: np.ndarray, heads: np.ndarray) -> None:
        """Fix one vertex per landmark on the neutral body (0.5 phenotype, neutral pose)."""
        head_part = self._part(("head",), None)
        picks = {"head_top": int(head_part[np.argmax(neutral[head_part, 2])])}
        bone = {label: j for j, label in enumerate(self.bone_labels)}
        for side, word in (("R", "right"), ("L", "left")):
            # Hand: the fingertip farthest along the forearm (elbow -> wrist).
            axis = heads[bone[f"wrist.{side}"]] - heads[bone[f"lowerarm01.{side}"]]
            part = self._part(_HAND_BONES, side)
            picks[f"{word}_hand"] = int(part[np.argmax(neutral[part] @ axis)])
            # Foot: the toe tip farthest along the foot (ankle -> toe joints).
            toes = [j for label, j in bone.items() if label.startswith("toe") and label.endswith(f".{side}")]
            axis = heads[toes].mean(axis=0) - heads[bone[f"foot.{side}"]]
            part = self._part(_FOOT_BONES, side)
            picks[f"{word}_foot"] = int(part[np.argmax(neutral[part] @ axis)])
        self.landmark_indices: dict[str, int] = {name: picks[name] for name in HUMAN_LANDMARKS}

    # -- joint axes -----------------------------------------------------------------------------

    def _choose_axes(self, heads: np.ndarray) -> None:
        bone = {label: j for j, label in enumerate(self.bone_labels)}

        def axis(parent: str, child: str, towards: np.ndarray) -> np.ndarray:
            # A rotation about d x w by a positive angle turns the bone direction d towards w.
            d = heads[bone[child]] - heads[bone[parent]]
            a = np.cross(d / np.linalg.norm(d), towards)
            return a / np.linalg.norm(a)

        self.flexion_axes: dict[str, np.ndarray] = {}
        self.abduction_axes: dict[str, np.ndarray] = {}
        for s in ("L", "R"):
            self.flexion_axes[f"upperarm01.{s}"] = axis(f"upperarm01.{s}", f"lowerarm01.{s}", _FORWARD)
            self.flexion_axes[f"lowerarm01.{s}"] = axis(f"lowerarm01.{s}", f"wrist.{s}", _FORWARD)
            self.flexion_axes[f"upperleg01.{s}"] = axis(f"upperleg01.{s}", f"lowerleg01.{s}", _FORWARD)
            self.flexion_axes[f"lowerleg01.{s}"] = axis(f"lowerleg01.{s}", f"foot.{s}", -_FORWARD)  # knees bend back
            self.abduction_axes[f"upperarm01.{s}"] = axis(f"upperarm01.{s}", f"lowerarm01.{s}", _SIDE[s])
            self.abduction_axes[f"upperleg01.{s}"] = axis(f"upperleg01.{s}", f"lowerleg01.{s}", _SIDE[s])


def random_body(seed: int, body: AnnyBody | None = None) -> tuple[dict[str, float], dict[str, np.ndarray]]:
    """A seeded (phenotype, pose) for :meth:`AnnyBody.generate`.

    Phenotype values are uniform in :data:`PHENOTYPE_RANGES`. The pose bends each elbow by
    5-60 degrees and each knee by 0-40, swings each arm -15..35 degrees forwards and lifts it
    -15..20 sideways, and swings each thigh -10..25 forwards and 0..10 sideways: varied, but
    far from self-contact. The other fit joints turn a little, as a person standing in a scanner
    does, each about a random axis by up to: 3 degrees per spine segment, 5 per neck joint and
    clavicle, 10 at the head and the feet, 15 at the wrists (a fit's pose prior expects such
    small turns, so a benchmark whose bodies held these joints at rest would flatter it).
    ``body`` supplies the joint axes (default: a shared :class:`AnnyBody`).
    """
    from scipy.spatial.transform import Rotation

    body = body or AnnyBody()
    rng = np.random.default_rng(seed)
    phenotype = {k: float(rng.uniform(lo, hi)) for k, (lo, hi) in PHENOTYPE_RANGES.items()}
    deg = np.deg2rad
    pose: dict[str, np.ndarray] = {}
    for s in ("L", "R"):
        pose[f"lowerarm01.{s}"] = body.flexion_axes[f"lowerarm01.{s}"] * deg(rng.uniform(5, 60))
        pose[f"lowerleg01.{s}"] = body.flexion_axes[f"lowerleg01.{s}"] * deg(rng.uniform(0, 40))
        for limb, flex, lift in (("upperarm01", (-15, 35), (-15, 20)), ("upperleg01", (-10, 25), (0, 10))):
            # Sideways lift first, then the forward swing, composed into one rotation.
            r = Rotation.from_rotvec(body.abduction_axes[f"{limb}.{s}"] * deg(rng.uniform(*lift)))
            r = Rotation.from_rotvec(body.flexion_axes[f"{limb}.{s}"] * deg(rng.uniform(*flex))) * r
            pose[f"{limb}.{s}"] = r.as_rotvec()
    small = {f"spine0{k}": 3 for k in range(1, 6)} | {"neck01": 5, "neck02": 5, "head": 10}
    small |= {f"{bone}.{s}": deg for s in ("L", "R") for bone, deg in (("clavicle", 5), ("wrist", 15), ("foot", 10))}
    for joint, most in small.items():
        axis = rng.normal(size=3)
        pose[joint] = axis / np.linalg.norm(axis) * deg(rng.uniform(0, most))
    return phenotype, pose


def standing_body(seed: int, body: AnnyBody | None = None) -> tuple[dict[str, float], dict[str, np.ndarray]]:
    """A seeded (phenotype, pose) of a person standing for a scan in an A-pose, as
    :func:`random_body` gives one: the phenotype drawn as there; the arms 35-55 degrees below
    horizontal and swung -5..15 degrees forwards, the elbows nearly straight (0-15 degrees), the
    legs close together (each thigh 0-6 degrees in from Anny's rest, the knees 0-8 degrees bent), and the small
    turns of :func:`random_body` elsewhere. Thighs this close touch on heavy bodies, and a
    fusion or loose clothes join them, as they do on real captures."""
    from scipy.spatial.transform import Rotation

    body = body or AnnyBody()
    phenotype, pose = random_body(seed, body)
    rng = np.random.default_rng(10_000 + seed)
    deg = np.deg2rad
    rest = body.arms_pose(0.0, straighten=False)  # arms out to the sides: the lift below is from there
    for s in ("L", "R"):
        shoulder = body.joint_index([f"upperarm01.{s}"])[0]
        down = Rotation.from_rotvec(-body.abduction_axes[f"upperarm01.{s}"] * deg(rng.uniform(35, 55)))
        forward = Rotation.from_rotvec(body.flexion_axes[f"upperarm01.{s}"] * deg(rng.uniform(-5, 15)))
        pose[f"upperarm01.{s}"] = (forward * down * Rotation.from_rotvec(rest[shoulder])).as_rotvec()
        pose[f"lowerarm01.{s}"] = body.flexion_axes[f"lowerarm01.{s}"] * deg(rng.uniform(0, 15))
        pose[f"upperleg01.{s}"] = body.abduction_axes[f"upperleg01.{s}"] * deg(rng.uniform(-6, 0))  # Anny's rest stands wider
        pose[f"lowerleg01.{s}"] = body.flexion_axes[f"lowerleg01.{s}"] * deg(rng.uniform(0, 8))
    return phenotype, pose
