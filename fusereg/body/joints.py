"""A capture's joints (:mod:`fusereg.landmarks.joints`) on a body model, and a body posed to them.

Each body model has a table (:data:`MODEL_JOINTS`) of where every canonical joint
(:data:`~fusereg.landmarks.joints.CANONICAL_JOINTS`) lies on its posed skeleton, and
:func:`pose_from_joints` poses the model to a capture's joints by inverse kinematics.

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
import logging
import math
import time
from collections.abc import Iterable, Mapping
from typing import Literal

import numpy as np

from fusereg.body.fit import anneal
from fusereg.body.model import BodyOutput, BodyParams, ParametricBody
from fusereg.errors import LandmarkError
from fusereg.landmarks.joints import MIN_JOINTS, CaptureJoints, other_side

__all__ = [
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

_SIGMA_REF = 0.01  # metres: the data term reads in cm^2, as fusereg.body.fit's
_SIGMA_START = 0.5  # metres: the kernel the global stage uses and the pose stage starts from
_LBFGS_ITER = 20  # iterations per L-BFGS restart (the shape is clamped between restarts)

# A fit with the sides swapped whose mean residual is below this share of the fit as given, and
# lower by more than _MIRROR_GAP metres, marks the file as mirrored (measured: module tests).
_MIRROR_RATIO = 0.6
_MIRROR_GAP = 0.01

# The trunk joints the closed form aligns first: they move together; the limbs do not.
_TRUNK = ("pelvis", "spine_mid", "spine_top", "neck", "left_hip", "right_hip", "left_shoulder", "right_shoulder")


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
            return other_side(n)

        left, up, forward = self.offset
        return ModelJoint({flip(n): w for n, w in self.joints.items()}, (-left, up, forward), self.carrier and flip(self.carrier), self.weight)


def _both_sides(left: dict[str, ModelJoint]) -> dict[str, ModelJoint]:
    out = {}
    for name, joint in left.items():
        out[name] = joint
        if name.startswith("left_"):
            out[other_side(name)] = joint.mirrored()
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
    runs += [(posing, anneal(_SIGMA_START, sigma, k, len(starts)), min(_LBFGS_ITER, steps - b)) for k, b in enumerate(starts)]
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
