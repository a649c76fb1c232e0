"""Seeded Anny bodies in the poses that break automatic extremity (landmark) detection.

:func:`hard_body` draws a phenotype as :func:`~fusereg.body.anny_model.random_body` does and
puts the body in one of :data:`HARD_POSES`: hands touching the body or each other, arms above
the head, legs crossed or folded, or the whole body lying on the floor. Each pose varies with the
seed by a few degrees and centimetres, and gets the small turns of spine, neck, head,
clavicles, wrists and feet that :func:`random_body` gives its bodies.

How the poses are made (conventions of :mod:`fusereg.body.anny_model`: metres, z up, the body
faces -y, x is its left):

- limbs that only point somewhere are aimed: a bone is turned so that it points along a chosen
  world direction (:func:`_aim`), and elbows and knees bend about ``AnnyBody.flexion_axes``;
- limbs that touch something (a hand on the hip, the head, a thigh, a knee, the other arm or
  hand; a foot beside the other) are solved for by a small inverse kinematics (:func:`_solve`:
  torch L-BFGS over the chain's joint rotations, on the skeleton alone, milliseconds a step). A
  hand is placed in steps (:func:`_touch`): a two-bone start and a solve bring the wrist where
  the hand, turned to lie flat on the target, needs it (the elbow pointing the way the pose
  wants); the forearm's twist and the wrist turn the hand that way; the whole chain is refined
  on the palm's point and direction; the fingers curl until their tips touch. Elbows and knees
  are hinges within their range, a prior keeps the other turns small, and vertices of forearms
  and hands (or shins and feet) that sink more than 1 cm into what they approach are pushed out
  (limbs that cross are also kept apart as chains of spheres);
- ``lying`` turns the whole body 90 degrees about a horizontal axis (``BodyParams.rotation``):
  onto its back, or for some seeds onto one side (knees drawn up, the upper hand on the hip).

Measured on seeds 0-79 (8 bodies a pose): a resting hand lies within 4 mm of what it rests on
(hip, head, thigh, knee, the other hand) and within 7 mm of the other upper arm (arms crossed);
the hand on the head comes within 2.5 cm of the head-top landmark; forearms and hands sink at
most 1.8 cm into the torso or the other arm (the armpit's skin aside, which Anny's skinning
folds into the chest whenever an arm is down).

Every body is moved so that its lowest point lies on the floor of the same body standing at zero
pose (``BodyParams.translation``): a sitting body sits on an invisible chair with its feet on the
ground, a lying one lies on the ground.

A pose (:func:`hard_pose`) is a dict of Anny bone label -> (3,) axis-angle in radians, as
:meth:`AnnyBody.generate` and :meth:`AnnyBody.params_of` take it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np

from fusereg.body.anny_model import PHENOTYPE_RANGES, AnnyBody
from fusereg.body.model import BodyParams
from fusereg.errors import ConfigError
from fusereg.geometry.differential import vertex_normals
from fusereg.tolerances import TINY

__all__ = ["HARD_POSES", "hard_body", "hard_pose"]

#: The poses :func:`hard_body` makes; ``hard_body(seed)`` takes ``HARD_POSES[seed % 10]``.
HARD_POSES = (
    "hands_on_hips",
    "hand_on_head",
    "arms_crossed",
    "hands_clasped",
    "arms_up",
    "legs_crossed",
    "sitting",
    "squatting",
    "one_leg",
    "lying",
)

_SIDES = ("L", "R")
_OTHER = {"L": "R", "R": "L"}
_OUT = {"L": 1.0, "R": -1.0}  # sign of x on each side of the body

# Tolerances (metres): a palm is put this far out along the normal of the point it touches (skin
# on skin), and probe vertices may sink this deep into a surface before the solve pushes them out.
_PALM_GAP = 0.004
_DEPTH_TOL = 0.01

# The small turns random_body gives a standing body: joint -> largest angle, degrees.
_SMALL_TURNS = {f"spine0{k}": 3 for k in range(1, 6)} | {"neck01": 5, "neck02": 5, "head": 10}
_SMALL_TURNS |= {f"{bone}.{s}": deg for s in _SIDES for bone, deg in (("clavicle", 5), ("wrist", 15), ("foot", 10))}

# Bone name prefixes of the body parts.
_ARM_BONES = ("clavicle", "shoulder01", "upperarm", "lowerarm", "wrist", "finger", "metacarpal")
_HAND_BONES = ("wrist", "finger", "metacarpal")
_FOREARM_BONES = ("upperarm02", "lowerarm")  # the lower upper arm and the forearm
_LEG_BONES = ("upperleg", "lowerleg", "foot", "toe")
# Elbow and knee -> the bone above and the bone whose head ends the bone below.
_ABOVE = {"lowerarm01": "upperarm01", "lowerleg01": "upperleg01"}
_BELOW = {"lowerarm01": "wrist", "lowerleg01": "foot"}


# -- rotations ----------------------------------------------------------------------------------


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


def _matrix(axis, degrees: float) -> np.ndarray:
    """(3, 3) rotation by ``degrees`` about ``axis``."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(_unit(axis) * np.deg2rad(degrees)).as_matrix()


def _signed_angle(a, b, axis) -> float:
    """Radians from ``a`` to ``b`` about ``axis``, both projected onto the plane normal to it."""
    axis = _unit(axis)
    a, b = (np.asarray(v, dtype=np.float64) - (np.asarray(v) @ axis) * axis for v in (a, b))
    return float(np.arctan2(axis @ np.cross(a, b), a @ b))


def _between(a, b) -> np.ndarray:
    """(3, 3) the smallest rotation turning direction ``a`` into direction ``b``."""
    a, b = _unit(a), _unit(b)
    axis = np.cross(a, b)
    s, c = np.linalg.norm(axis), float(a @ b)
    if s < TINY:
        # Parallel: nothing to do; opposite: half a turn about any axis normal to a.
        return np.eye(3) if c > 0 else _matrix(np.cross(a, [1.0, 0, 0] if abs(a[0]) < 0.9 else [0, 1.0, 0]), 180.0)
    return _matrix(axis, np.rad2deg(np.arctan2(s, c)))


def _angle(m: np.ndarray) -> float:
    """Degrees turned by a (3, 3) rotation."""
    return float(np.rad2deg(np.arccos(np.clip((np.trace(m) - 1) / 2, -1, 1))))


def _tensor(a):
    """``a`` as a float64 torch tensor."""
    import torch

    return torch.as_tensor(np.asarray(a, dtype=np.float64))


def _frame_t(normal, along):
    """Torch (3, 3): columns ``normal``, ``along`` made normal to it, and their cross product."""
    import torch

    n = normal / torch.linalg.norm(normal)
    a = along - (along @ n) * n
    a = a / torch.linalg.norm(a)
    return torch.stack([n, a, torch.linalg.cross(n, a)], dim=1)


# -- the skeleton -------------------------------------------------------------------------------


class _Rig:
    """One phenotype's skeleton with fast kinematics in torch (float64), built once per body.

    Anny's "local-ref" pose composes, for bone c of parent p, the world rotation G_c = G_p D_c
    and moves c's head to w_c = w_p + G_p (h_c - h_p), h being the heads at zero pose; a vertex
    skinned to c goes to w_c + G_c (x0 - h_c) from its zero-pose place x0, i.e. by
    T_c = [G_c | w_c - G_c h_c] T0_c with T0_c the zero-pose transform (checked against
    :meth:`AnnyBody.forward` to 1e-15 m). Walking the skeleton alone, without the phenotype's
    blend shapes, makes a solve step cost milliseconds instead of Anny's full forward pass.

    Poses here are dicts of bone label -> (3, 3) rotation matrix D (bones left out: identity).
    """

    def __init__(self, body: AnnyBody, shape: np.ndarray):
        self.body = body
        zero = body.forward(body.params(shape=shape))
        self.heads0, self.vertices0 = zero.joints, zero.vertices
        self.floor = float(zero.vertices[:, 2].min())  # the soles, standing at zero pose
        self.index = {label: j for j, label in enumerate(body.bone_labels)}
        # Anny's kinematic tree (parents come before their children in bone order).
        self.parents = np.asarray(body._model.bone_parents)
        self.dominant = body.weights.argmax(axis=1)
        self._t0, self._rest, self._h0 = _tensor(zero.transforms), _tensor(zero.rest_vertices), _tensor(zero.joints)
        self._rest_normals = _tensor(vertex_normals(zero.rest_vertices, body.faces))
        self._weights = _tensor(body.weights)
        self._subsets: dict = {}
        #: elbow or knee label -> its bend at zero pose in the plane its hinge turns in, degrees
        #: (Anny's elbows are bent about 40 degrees, its knees barely)
        self.rest_bend = {
            joint: np.rad2deg(_signed_angle(self.upper_dir(joint), self.lower_dir(joint), body.flexion_axes[joint]))
            for joint in (f"{b}.{s}" for s in _SIDES for b in ("lowerarm01", "lowerleg01"))
        }
        #: side -> (palm centre vertex, zero-pose palm normal (3,), finger direction (3,))
        self.palm = {s: self._palm(s) for s in _SIDES}

    def head(self, label: str) -> np.ndarray:
        """(3,) the zero-pose head of a bone."""
        return self.heads0[self.index[label]]

    def upper_dir(self, joint: str) -> np.ndarray:
        """(3,) zero-pose unit direction of the bone above an elbow or knee, towards it."""
        bone, side = joint.split(".")
        return _unit(self.head(joint) - self.head(f"{_ABOVE[bone]}.{side}"))

    def lower_dir(self, joint: str) -> np.ndarray:
        """(3,) zero-pose unit direction of the bone below an elbow or knee, to the wrist or ankle."""
        bone, side = joint.split(".")
        return _unit(self.head(f"{_BELOW[bone]}.{side}") - self.head(joint))

    def part(self, prefixes: tuple[str, ...], side: str | None = None) -> np.ndarray:
        """Vertex ids whose heaviest bone's name starts with one of ``prefixes`` (on ``side``)."""
        bones = [j for j, label in enumerate(self.body.bone_labels) if label.startswith(prefixes) and (side is None or label.endswith(f".{side}"))]
        return np.flatnonzero(np.isin(self.dominant, bones))

    def _palm(self, side: str) -> tuple[int, np.ndarray, np.ndarray]:
        h = lambda name: self.head(f"{name}.{side}")
        fingers, across = h("finger3-1") - h("wrist"), h("finger2-1") - h("finger5-1")
        # The palm faces fingers x (index - little) on the left hand and the other way on the
        # right, its mirror image (checked on the rest pose: palms towards the thighs).
        normal = _unit(np.cross(fingers, across) * _OUT[side])
        centre = 0.5 * h("wrist") + 0.25 * (h("finger2-1") + h("finger5-1"))
        ids = self.part(_HAND_BONES, side)
        d = self.vertices0[ids] - centre
        along = d @ normal
        off_axis = np.linalg.norm(d - along[:, None] * normal, axis=1)
        # The palm's skin over its centre: far out along the normal, close to the normal line.
        return int(ids[np.argmax(along - 2.0 * off_axis)]), normal, _unit(fingers)

    # -- kinematics -----------------------------------------------------------------------------

    def matrices(self, rotations: dict[str, np.ndarray]):
        """(J, 3, 3) torch rotation per bone from label -> (3, 3) (others: identity)."""
        import torch

        d = np.tile(np.eye(3), (len(self.parents), 1, 1))
        for label, m in rotations.items():
            d[self.index[label]] = m
        return torch.as_tensor(d, dtype=torch.float64)

    def fk(self, d):
        """Torch: (J, 3, 3) bone rotations -> world rotations G (J, 3, 3) and heads (J, 3)."""
        import torch

        g, w = [None] * len(self.parents), [None] * len(self.parents)
        g[0], w[0] = d[0], self._h0[0]
        for c in range(1, len(self.parents)):
            p = self.parents[c]
            g[c] = g[p] @ d[c]
            w[c] = w[p] + g[p] @ (self._h0[c] - self._h0[p])
        return torch.stack(g), torch.stack(w)

    def skin(self, g, w, ids):
        """Torch: posed points (n, 3) and unit normals (n, 3) of the vertices ``ids``."""
        import torch

        bones, weights, rest, normals = self._subset(ids)
        g, h0 = g[bones], self._h0[bones]
        s = torch.zeros(len(bones), 4, 4, dtype=g.dtype)
        s[:, :3, :3] = g
        s[:, :3, 3] = w[bones] - torch.einsum("jab,jb->ja", g, h0)
        s[:, 3, 3] = 1.0
        blend = torch.einsum("nj,jab->nab", weights, s @ self._t0[bones])
        points = torch.einsum("nab,nb->na", blend[:, :3, :3], rest) + blend[:, :3, 3]
        normals = torch.einsum("nab,nb->na", blend[:, :3, :3], normals)
        return points, normals / torch.linalg.norm(normals, dim=1, keepdim=True)

    def _subset(self, ids):
        """(bones, weights (n, b), rest points, rest normals) of vertices ``ids``, with only the
        b bones that move them: a solve skins the same few sets hundreds of times."""
        ids = np.asarray(ids, dtype=np.int64)
        key = (len(ids), hash(ids.tobytes()))
        if key not in self._subsets:
            bones = np.flatnonzero(self.body.weights[ids].any(axis=0))
            self._subsets[key] = (bones, self._weights[ids][:, bones], self._rest[ids], self._rest_normals[ids])
        return self._subsets[key]

    def posed(self, rotations: dict[str, np.ndarray]) -> _Posed:
        """The posed skeleton of a pose, without gradients."""
        import torch

        with torch.no_grad():
            return _Posed(self, *self.fk(self.matrices(rotations)))

    def mesh(self, rotations: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """Numpy posed vertices (N, 3) and unit normals (N, 3) of a pose."""
        import torch

        with torch.no_grad():
            p, n = self.posed(rotations).skin(np.arange(len(self.vertices0)))
        return p.numpy(), n.numpy()


class _Posed:
    """A posed skeleton (torch world rotations G (J, 3, 3) and heads w (J, 3)): what costs see."""

    def __init__(self, rig: _Rig, g, w):
        self.rig, self.g, self.w = rig, g, w

    def head(self, label: str):
        return self.w[self.rig.index[label]]

    def turn(self, label: str):
        return self.g[self.rig.index[label]]

    def skin(self, ids):
        return self.rig.skin(self.g, self.w, ids)

    def palm(self, side: str):
        """Torch: palm centre point (3,), palm normal (3,) and finger direction (3,) of a hand."""
        vertex, normal, fingers = self.rig.palm[side]
        point, _ = self.skin([vertex])
        g = self.turn(f"wrist.{side}")
        return point[0], g @ _tensor(normal), g @ _tensor(fingers)


# -- aiming -------------------------------------------------------------------------------------


def _aim(rig: _Rig, rot: dict, bone: str, child: str, direction) -> None:
    """Turn ``bone`` (the smallest turn) so that its head -> ``child`` head points along world
    ``direction``; the ancestors' turns stay."""
    parent = rig.posed(rot).g[rig.parents[rig.index[bone]]].numpy()
    local = parent.T @ _unit(direction)  # the direction in the frame the bone's turn acts in
    rot[bone] = _between(rig.head(child) - rig.head(bone), local)


def _bend(rig: _Rig, rot: dict, joint: str, degrees: float) -> None:
    """Bend an elbow or knee to ``degrees`` from straight (after its turn so far)."""
    rot[joint] = _matrix(rig.body.flexion_axes[joint], degrees - rig.rest_bend[joint]) @ rot.get(joint, np.eye(3))


def _orient(rig: _Rig, rot: dict, bone: str, world: np.ndarray) -> None:
    """Turn ``bone`` so that its world rotation (from zero pose) is ``world`` (3, 3)."""
    rot[bone] = rig.posed(rot).g[rig.parents[rig.index[bone]]].numpy().T @ world


def _arm(rig: _Rig, rot: dict, side: str, out: float, forward: float, elbow: float, up: bool = False) -> None:
    """Aim an upper arm ``out`` degrees sideways and then ``forward`` degrees forwards of straight
    down (straight up with ``up``), and bend the elbow ``elbow`` degrees."""
    a, f = np.deg2rad(out), np.deg2rad(forward)
    direction = np.array([_OUT[side] * np.sin(a), -np.cos(a) * np.sin(f), -np.cos(a) * np.cos(f)])
    if up:
        direction[2] = -direction[2]
    _aim(rig, rot, f"upperarm01.{side}", f"lowerarm01.{side}", direction)
    _bend(rig, rot, f"lowerarm01.{side}", elbow)


def _leg(rig: _Rig, rot: dict, side: str, out: float, forward: float, knee: float, foot: np.ndarray | None) -> None:
    """Aim a thigh ``out`` degrees sideways and then ``forward`` degrees forwards of straight down,
    bend the knee ``knee`` degrees, and give the foot the world rotation ``foot`` (None: it
    follows the shin)."""
    a, f = np.deg2rad(out), np.deg2rad(forward)
    direction = np.array([_OUT[side] * np.sin(a), -np.cos(a) * np.sin(f), -np.cos(a) * np.cos(f)])
    _aim(rig, rot, f"upperleg01.{side}", f"lowerleg01.{side}", direction)
    _bend(rig, rot, f"lowerleg01.{side}", knee)
    if foot is not None:
        _orient(rig, rot, f"foot.{side}", foot)


def _hang_arm(rig: _Rig, rot: dict, rng, side: str, out=(8, 18), forward=(-5, 10), elbow=(10, 35)) -> None:
    """An arm hanging at the side, lifted further out 3 degrees at a time while its forearm or
    hand sinks into the hips or thighs (or its upper arm more than 1.5 cm into the chest)."""
    a, f, e = rng.uniform(*out), rng.uniform(*forward), rng.uniform(*elbow)
    sp, sn, _ = _surface(rig, rot, _ARM_BONES)
    lower, upper = rig.part(("lowerarm",) + _HAND_BONES, side), rig.part(("upperarm02",), side)
    # Not the armpit: its skin folds into the chest whenever the arm is down (skinning).
    upper = upper[np.linalg.norm(rig.vertices0[upper] - rig.head(f"upperarm01.{side}"), axis=1) > 0.1]
    for lift in range(0, 31, 3):
        trial = dict(rot)
        _arm(rig, trial, side, a + lift, f, e)
        points = rig.mesh(trial)[0]
        if _max_depth(points[lower], sp, sn) < 0.005 and _max_depth(points[upper], sp, sn) < 0.015:
            break
    rot.update(trial)


# -- contacts -----------------------------------------------------------------------------------


def _surface(rig: _Rig, rot: dict, exclude: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(points, normals, ids) of the posed body less the vertices of the bones named in
    ``exclude`` (prefixes): the fixed surface that moving limbs must stay out of."""
    points, normals = rig.mesh(rot)
    ids = np.setdiff1d(np.arange(len(points)), rig.part(exclude))
    return points[ids], normals[ids], ids


def _depth(points, surface_points, surface_normals, tol: float = _DEPTH_TOL, tree=None):
    """Torch: sum over ``points`` (n, 3) of (depth beyond ``tol`` inside a surface, in cm)^2.

    Depth is measured along the normal of the nearest surface vertex (within 6 cm; farther, the
    nearest vertex says little about inside and outside). The surface may be numpy (fixed; give
    its ``tree``, a ``scipy.spatial.cKDTree``, to build it once) or torch (a moving limb)."""
    import torch
    from scipy.spatial import cKDTree

    sp, sn = (torch.as_tensor(a, dtype=torch.float64) for a in (surface_points, surface_normals))
    tree = tree or cKDTree(sp.detach().numpy())
    dist, near = tree.query(points.detach().numpy(), distance_upper_bound=0.06)
    ok = np.flatnonzero(np.isfinite(dist))
    if len(ok) == 0:
        return points.sum() * 0.0
    depth = ((sp[near[ok]] - points[ok]) * sn[near[ok]]).sum(dim=1)
    return (torch.relu(depth - tol) / 0.01).pow(2).sum()


def _max_depth(points: np.ndarray, surface_points: np.ndarray, surface_normals: np.ndarray) -> float:
    """Metres: how deep the deepest of ``points`` lies inside the surface (0 if none does), as
    :func:`_depth` measures it."""
    from scipy.spatial import cKDTree

    dist, near = cKDTree(surface_points).query(points, distance_upper_bound=0.06)
    ok = np.isfinite(dist)
    if not ok.any():
        return 0.0
    depth = ((surface_points[near[ok]] - points[ok]) * surface_normals[near[ok]]).sum(axis=1)
    return float(max(depth.max(), 0.0))


def _arm_depth(rig: _Rig, rot: dict, sides, each_other: bool = False) -> Callable:
    """``depth(p, hands)``: the :func:`_depth` of the forearms (and hands, with ``hands``) of
    ``sides`` in the rest of the body as posed by ``rot``, and with ``each_other`` in the other
    arm as posed by p (arms crossed, hands clasped)."""
    import torch
    from scipy.spatial import cKDTree

    sp, sn, _ = _surface(rig, rot, _ARM_BONES)
    sp_t, sn_t, tree = torch.as_tensor(sp), torch.as_tensor(sn), cKDTree(sp)
    # Each arm's vertices in one array, the probes (forearm and hand, or forearm) first.
    forearm = {s: rig.part(_FOREARM_BONES, s) for s in _SIDES}
    hand = {s: rig.part(_HAND_BONES, s) for s in _SIDES}
    upper = {s: np.setdiff1d(rig.part(("upperarm",), s), forearm[s]) for s in _SIDES}
    whole = {s: np.concatenate([forearm[s], hand[s], upper[s]]) for s in _SIDES}

    def depth(p: _Posed, hands: bool = True):
        total = 0.0
        skins = {s: p.skin(whole[s]) for s in (_SIDES if each_other else sides)}
        for s in sides:
            points = skins[s][0][: len(forearm[s]) + (len(hand[s]) if hands else 0)]
            total = total + 3 * _depth(points, sp_t, sn_t, tree=tree)
            if each_other:
                # Weighed up: a limb is thin, and one pushed past the other's axis reads as outside.
                total = total + 10 * _depth(points, *skins[_OTHER[s]], tol=0.005)
        return total

    return depth


def _sq(x, scale: float):
    """Torch: squared norm of ``x`` in units of ``scale``."""
    return (x / scale).pow(2).sum()


@dataclasses.dataclass(frozen=True)
class _Spheres:
    """A limb as spheres along its bones' axes (zero pose): sphere k sits on bone ``bones[k]``
    at ``centres[k]`` (3,) with radius ``radii[k]`` (metres), the distance to the limb's
    nearest skin vertex. Limbs that pass close to each other (crossed legs or forearms) are kept
    apart by these: a vertex pushed past a thin limb's axis would read as outside its skin."""

    bones: np.ndarray
    centres: np.ndarray
    radii: np.ndarray

    @classmethod
    def along(cls, rig: _Rig, chain: list[tuple[str, str, float]], skin: np.ndarray, step: float = 0.03) -> _Spheres:
        """Spheres every ``step`` metres from bone head to child head, for each (bone, child,
        first fraction) of ``chain``; ``skin`` are the limb's vertex ids."""
        bones, centres = [], []
        for bone, child, start in chain:
            a, b = rig.head(bone), rig.head(child)
            for t in np.linspace(start, 1.0, max(2, int(np.linalg.norm(b - a) * (1 - start) / step) + 1)):
                bones.append(rig.index[bone])
                centres.append(a + t * (b - a))
        centres = np.array(centres)
        from scipy.spatial import cKDTree

        radii, _ = cKDTree(rig.vertices0[skin]).query(centres)
        return cls(np.array(bones), centres, radii)

    def posed(self, p: _Posed):
        """Torch (K, 3): the centres on the posed skeleton."""
        import torch

        h0 = torch.as_tensor(p.rig.heads0[self.bones])
        return p.w[self.bones] + torch.einsum("kab,kb->ka", p.g[self.bones], torch.as_tensor(self.centres) - h0)


def _apart(p: _Posed, a: _Spheres, b: _Spheres, slack: float = 0.0):
    """Torch: sum over sphere pairs of (overlap beyond ``slack`` / 5 mm)^2."""
    import torch

    d = torch.cdist(a.posed(p), b.posed(p))
    reach = torch.as_tensor(a.radii[:, None] + b.radii[None, :])
    return (torch.relu(reach - slack - d) / 0.005).pow(2).sum()


# -- inverse kinematics -------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class _Free:
    """A joint a solve may turn: by a rotation vector whose parts along the rows of ``axes``
    (world axes when None) have the typical sizes ``spread`` (radians), applied after its turn
    so far. ``limits`` (radians) bound the part along ``axes[0]`` (an elbow's or knee's bend)."""

    label: str
    spread: tuple[float, float, float]
    axes: np.ndarray | None = None
    limits: tuple[float, float] | None = None


def _ball(label: str, degrees: float) -> _Free:
    return _Free(label, (np.deg2rad(degrees),) * 3)


def _hinge(rig: _Rig, rot: dict, joint: str, most: float) -> _Free:
    """An elbow or knee: turns about its flexion axis between straight and ``most`` degrees of
    bend, twists a little about the lower bone, barely bends sideways."""
    flex = rig.body.flexion_axes[joint]
    lower = rot.get(joint, np.eye(3)) @ rig.lower_dir(joint)  # in the upper bone's frame
    now = np.rad2deg(_signed_angle(rig.upper_dir(joint), lower, flex))
    twist = _unit(lower - (lower @ flex) * flex)
    limits = (np.deg2rad(-now), np.deg2rad(most - now))
    return _Free(joint, (2.0, np.deg2rad(25.0), np.deg2rad(3.0)), np.stack([flex, twist, np.cross(flex, twist)]), limits)


def _arm_chain(rig: _Rig, rot: dict, side: str, wrist: bool = True) -> list[_Free]:
    """One arm's free joints: clavicle and shoulder a little (more shrugs them out of shape), the
    upper arm freely, the elbow as a hinge (to 150 degrees) and, with ``wrist``, the wrist within
    about 40 degrees."""
    chain = [_ball(f"clavicle.{side}", 5), _ball(f"shoulder01.{side}", 5), _ball(f"upperarm01.{side}", 60), _hinge(rig, rot, f"lowerarm01.{side}", 150)]
    return chain + [_ball(f"wrist.{side}", 40)] if wrist else chain


def _solve(rig: _Rig, rot: dict, free: list[_Free], cost: Callable[[_Posed], object], rounds: int = 3, iters: int = 30) -> dict:
    """``rot`` with the ``free`` joints turned to minimise ``cost`` (a torch scalar of the posed
    skeleton) plus the prior and the joint limits.

    L-BFGS in ``rounds`` restarts: the nearest-vertex pairs of the penetration terms change as
    the limbs move, which would stall a single line search.
    """
    import roma
    import torch

    base = rig.matrices(rot)
    idx = torch.as_tensor([rig.index[f.label] for f in free])
    axes = torch.as_tensor(np.stack([np.eye(3) if f.axes is None else f.axes for f in free]), dtype=torch.float64)
    spread = torch.as_tensor([f.spread for f in free], dtype=torch.float64)
    limited = [k for k, f in enumerate(free) if f.limits is not None]
    lo, hi = (torch.as_tensor([free[k].limits[i] for k in limited], dtype=torch.float64) for i in (0, 1))
    delta = torch.zeros(len(free), 3, dtype=torch.float64, requires_grad=True)

    def matrices():
        return base.index_put((idx,), roma.rotvec_to_rotmat(delta) @ base[idx])

    def total():
        local = torch.einsum("kab,kb->ka", axes, delta)
        bend = local[limited, 0]
        limits = (torch.relu(lo - bend) + torch.relu(bend - hi)).pow(2).sum() * 1e4
        return cost(_Posed(rig, *rig.fk(matrices()))) + (local / spread).pow(2).sum() + limits

    for _ in range(rounds):
        opt = torch.optim.LBFGS([delta], lr=1.0, max_iter=iters, history_size=20, line_search_fn="strong_wolfe")

        def closure():
            opt.zero_grad()
            value = total()
            value.backward()
            return value

        opt.step(closure)
    with torch.no_grad():
        solved = matrices().numpy()
    return rot | {f.label: solved[rig.index[f.label]] for f in free}


@dataclasses.dataclass(frozen=True)
class _Touch:
    """A palm laid on a point: ``target(p)`` gives, on the posed skeleton p, the point (3,), the
    surface's outward normal there (3,) and the direction the fingers should point (3,), numpy
    or torch (a target on a moving arm). ``elbow`` (3,) is the way the elbow should point."""

    side: str
    target: Callable[[_Posed], tuple]
    elbow: tuple[float, float, float]


def _touch(rig: _Rig, rot: dict, touches: list[_Touch], extra: Callable[[_Posed], object] | None = None, depth: Callable | None = None) -> dict:
    """``rot`` with the arms of ``touches`` turned so that each palm lies on its target.

    ``extra(p)`` adds terms of the pose's own (e.g. elbows out); ``depth(p, hands)`` is the
    penetration term (:func:`_arm_depth`). The steps of the module doc: the wrists put where the
    hands, lying flat on their targets, need them (:func:`_two_bone`, then a solve with the hands
    not yet turned); the forearm twists and wrists set to turn each hand flat on its target
    (:func:`_turn_hand`); a solve of the whole chains on the palms; the fingers curled
    (:func:`_curl_fingers`).
    """
    import torch

    extra = extra or (lambda p: 0.0)
    depth = depth or (lambda p, hands=True: 0.0)
    sides = [t.side for t in touches]
    zero = {s: (torch.as_tensor(rig.palm[s][1]), torch.as_tensor(rig.palm[s][2])) for s in sides}
    offset = {s: torch.as_tensor(rig.vertices0[rig.palm[s][0]] - rig.head(f"wrist.{s}")) for s in sides}

    def goals(p: _Posed):
        """side -> (palm point (3,), hand turn (3, 3), wrist point (3,)): the hand flat on its target."""
        out = {}
        for t in touches:
            point, normal, fingers = (torch.as_tensor(a, dtype=torch.float64) for a in t.target(p))
            n0, f0 = zero[t.side]
            palm, turn = point + _PALM_GAP * normal, _frame_t(-normal, fingers) @ _frame_t(n0, f0).T
            out[t.side] = (palm, turn, palm - turn @ offset[t.side])
        return out

    for _ in range(2 if len(touches) > 1 else 1):  # twice: a target may sit on the other arm
        for t in touches:
            with torch.no_grad():
                wrist = goals(rig.posed(rot))[t.side][2].numpy()
            _two_bone(rig, rot, t.side, wrist, np.asarray(t.elbow, dtype=np.float64))

    def reach(p: _Posed):
        c = extra(p)
        for s, (_, _, wrist) in goals(p).items():
            c = c + _sq(p.head(f"wrist.{s}") - wrist, 0.01)
        return c + depth(p, False)

    free = [j for s in sides for j in _arm_chain(rig, rot, s, wrist=False)]
    rot = _solve(rig, rot, free, reach, rounds=2)
    for s in sides:
        rot = _turn_hand(rig, rot, s, lambda p, s=s: goals(p)[s][1].numpy())

    def lay(p: _Posed):
        c = extra(p)
        for s, (palm, turn, _) in goals(p).items():
            point, normal, fingers = p.palm(s)
            n0, f0 = zero[s]
            c = c + _sq(point - palm, 0.005) + 20 * (1 - normal @ (turn @ n0)) + 5 * (1 - fingers @ (turn @ f0))
        return c + depth(p, True)

    free = [j for s in sides for j in _arm_chain(rig, rot, s)]
    rot = _solve(rig, rot, free, lay)
    for s in sides:
        _curl_fingers(rig, rot, s)
    return rot


def _curl_fingers(rig: _Rig, rot: dict, side: str, most: float = 40.0, step: float = 4.0) -> None:
    """Curl the four fingers of a hand that lies on something until their tips touch it.

    Anny's fingers are nearly straight: on a curved surface (a hip, the head, an arm) they
    would stick out from it. Each finger's three joints bend together, ``step`` degrees at a time
    up to ``most`` each, about the axis that turns the finger towards the palm's side, and stop
    when the tip is within 4 mm of the rest of the body (or inside it)."""
    from scipy.spatial import cKDTree

    _, n0, _ = rig.palm[side]
    fingers = [f"finger{k}" for k in (2, 3, 4, 5)]
    points, normals = rig.mesh(rot)
    own = rig.part(_HAND_BONES, side)
    others = np.setdiff1d(np.arange(len(points)), own)
    tree = cKDTree(points[others])
    axis, tips = {}, {}
    for f in fingers:
        base, end = rig.head(f"{f}-1.{side}"), rig.head(f"{f}-3.{side}")
        axis[f] = _unit(np.cross(end - base, n0))  # turns the finger towards the palm's side
        ids = rig.part((f"{f}-3",), side)
        tips[f] = int(ids[np.argmax((rig.vertices0[ids] - base) @ (end - base))])
    angle = dict.fromkeys(fingers, 0.0)
    moving = set(fingers)
    while moving:
        trial = dict(rot)
        for f in fingers:
            for j in (1, 2, 3):
                trial[f"{f}-{j}.{side}"] = _matrix(axis[f], angle[f] + step * (f in moving))
        tip_points = rig.posed(trial).skin([tips[f] for f in fingers])[0].numpy()
        for f, tip in zip(fingers, tip_points):
            if f not in moving:
                continue
            dist, k = tree.query(tip)
            near = others[k]
            touching = dist < 0.03 and (tip - points[near]) @ normals[near] < 0.004
            if touching or angle[f] + step > most:
                moving.discard(f)
            else:
                angle[f] += step
    for f in fingers:
        for j in (1, 2, 3):
            rot[f"{f}-{j}.{side}"] = _matrix(axis[f], angle[f])


def _two_bone(rig: _Rig, rot: dict, side: str, wrist, elbow) -> None:
    """Turn an upper arm and bend its elbow so that the wrist reaches ``wrist`` (3,) (or points
    at it, when out of reach), the elbow pointing along ``elbow`` (3,) as far as it can."""
    upper, lower, end = f"upperarm01.{side}", f"lowerarm01.{side}", f"wrist.{side}"
    l1 = np.linalg.norm(rig.head(lower) - rig.head(upper))
    l2 = np.linalg.norm(rig.head(end) - rig.head(lower))
    shoulder = rig.posed(rot).head(upper).numpy()
    d = np.asarray(wrist) - shoulder
    dist = float(np.clip(np.linalg.norm(d), abs(l1 - l2) + 1e-3, l1 + l2 - 1e-3))
    u = _unit(d)
    v = elbow - (elbow @ u) * u
    v = _unit(v) if np.linalg.norm(v) > 1e-6 else _unit(np.cross(u, [0.0, 1.0, 0.0]))
    a = np.arccos(np.clip((l1**2 + dist**2 - l2**2) / (2 * l1 * dist), -1, 1))  # at the shoulder
    inner = np.rad2deg(np.arccos(np.clip((l1**2 + l2**2 - dist**2) / (2 * l1 * l2), -1, 1)))
    rot.pop(lower, None)
    _aim(rig, rot, upper, lower, np.cos(a) * u + np.sin(a) * v)
    _bend(rig, rot, lower, 180.0 - inner)
    # The elbow's hinge need not bend the forearm towards the wrist's place: twist the upper arm
    # about itself until it does (a turn about a world axis, moved into the bone's frame).
    p = rig.posed(rot)
    at, now = p.head(lower).numpy(), p.head(end).numpy()
    axis = at - shoulder
    turn = _matrix(axis, np.rad2deg(_signed_angle(now - at, np.asarray(wrist) - at, axis)))
    parent = p.g[rig.parents[rig.index[upper]]].numpy()
    rot[upper] = parent.T @ turn @ parent @ rot[upper]


def _turn_hand(rig: _Rig, rot: dict, side: str, wanted: Callable[[_Posed], np.ndarray]) -> dict:
    """``rot`` with the forearm twisted (a grid of 10-degree steps) and the wrist turned so that
    the hand's world rotation is ``wanted(p)`` (3, 3), leaving the wrist the smallest turn."""
    lower, wrist = f"lowerarm01.{side}", f"wrist.{side}"
    along = rot.get(lower, np.eye(3)) @ rig.lower_dir(lower)
    best = None
    for a in range(-120, 121, 10):
        trial = rot | {lower: _matrix(along, a) @ rot.get(lower, np.eye(3))}
        p = rig.posed(trial)
        turn = p.g[rig.parents[rig.index[wrist]]].numpy().T @ wanted(p)
        score = _angle(turn) + 0.2 * abs(a)  # a forearm twists more easily than a wrist bends
        if best is None or score < best[0]:
            best = (score, trial | {wrist: turn})
    return best[1]


# -- the poses ----------------------------------------------------------------------------------
# Each builder takes the rig, the random generator, the pose so far (the small turns, feet left
# out) and the small turns themselves, and returns the pose (label -> (3, 3)) and the global
# rotation (3,) (axis-angle).


def _stand(rig: _Rig, rot: dict, rng, small: dict, out=(1, 5)) -> None:
    """Both legs standing near straight, feet flat."""
    for s in _SIDES:
        _leg(rig, rot, s, rng.uniform(*out), rng.uniform(-3, 3), rng.uniform(0, 6), small[f"foot.{s}"])


def _height(rig: _Rig, frac: float) -> float:
    """z of the point ``frac`` of the way from the hip joints up to the base of the neck."""
    hip, neck = rig.head("upperleg01.L")[2], rig.head("neck01")[2]
    return float(hip + frac * (neck - hip))


def _band_point(points: np.ndarray, normals: np.ndarray, z: float, towards: np.ndarray, width: float = 0.015):
    """The surface point at height ``z`` farthest along ``towards``, and its normal."""
    for widen in (1, 2, 4, 8):
        band = np.flatnonzero(np.abs(points[:, 2] - z) < width * widen)
        if len(band):
            k = band[np.argmax(points[band] @ towards)]
            return points[k], normals[k]
    raise RuntimeError("no body surface near the wanted height")  # cannot happen on an Anny body


def _hands_on_hips(rig: _Rig, rng, rot: dict, small: dict):
    _stand(rig, rot, rng, small, out=(2, 7))
    for s in _SIDES:
        _arm(rig, rot, s, 40, 0, 90)
    sp, sn, _ = _surface(rig, rot, _ARM_BONES)
    z = _height(rig, rng.uniform(0.2, 0.32))
    touches = []
    for s in _SIDES:
        point, normal = _band_point(sp, sn, z, np.array([_OUT[s], 0.0, 0.0]))
        down = np.deg2rad(rng.uniform(20, 60))  # fingers forwards and down, thumb behind
        fingers = np.array([0.0, -np.cos(down), -np.sin(down)])
        touches.append(_Touch(s, lambda p, t=(point, normal, fingers): t, (_OUT[s], 0.5, 0.0)))  # elbows out, a little back
    shoulder = {s: rig.head(f"upperarm01.{s}") for s in _SIDES}
    elbow_out = rng.uniform(0.14, 0.2)

    def extra(p: _Posed):
        import torch

        c = 0.0
        for s in _SIDES:
            e = p.head(f"lowerarm01.{s}")
            c = c + _sq(torch.relu(_OUT[s] * (shoulder[s][0] - e[0]) + elbow_out), 0.03)  # elbows out
            c = c + _sq(torch.relu(shoulder[s][1] - e[1]), 0.03)  # and not forwards
        return c

    return _touch(rig, rot, touches, extra, _arm_depth(rig, rot, _SIDES)), np.zeros(3)


def _hand_on_head(rig: _Rig, rng, rot: dict, small: dict):
    side = _SIDES[rng.integers(2)]
    _stand(rig, rot, rng, small)
    _hang_arm(rig, rot, rng, _OTHER[side], out=(8, 20), elbow=(10, 45))
    _arm(rig, rot, side, 60, 0, 110, up=True)
    sp, sn, _ = _surface(rig, rot, _ARM_BONES)
    top = rig.vertices0[rig.body.landmark_indices["head_top"]]
    # On top of the head, a little towards the hand's side and to the front or back.
    near = top + np.array([_OUT[side] * rng.uniform(0.0, 0.04), rng.uniform(-0.03, 0.03), 0.0])
    k = int(np.argmin(np.linalg.norm(sp - near, axis=1) - 0.5 * sp[:, 2]))
    a = np.deg2rad(rng.uniform(-40, 40))  # fingers across the head, turned forwards or back
    target = (sp[k], sn[k], np.array([-_OUT[side] * np.cos(a), np.sin(a), 0.0]))
    shoulder = rig.head(f"upperarm01.{side}")

    def extra(p: _Posed):
        import torch

        return _sq(torch.relu(_OUT[side] * (shoulder[0] - p.head(f"lowerarm01.{side}")[0]) + 0.15), 0.03)  # elbow out

    return _touch(rig, rot, [_Touch(side, lambda p: target, (_OUT[side], -0.2, 0.3))], extra, _arm_depth(rig, rot, (side,))), np.zeros(3)


def _arms_crossed(rig: _Rig, rng, rot: dict, small: dict):
    _stand(rig, rot, rng, small)
    front = _SIDES[rng.integers(2)]  # whose forearm lies in front
    for s in _SIDES:
        _arm(rig, rot, s, 10, 25, 120)
    # Each hand holds the other upper arm above the elbow, from the front and the outside.
    grip = {}
    for s in _SIDES:
        o = _OTHER[s]
        ids = rig.part(("upperarm",), o)
        shoulder, elbow = rig.head(f"upperarm01.{o}"), rig.head(f"lowerarm01.{o}")
        spot = shoulder + rng.uniform(0.6, 0.8) * (elbow - shoulder)
        d = rig.vertices0[ids] - spot
        outside = _unit([_OUT[o] * rng.uniform(0.3, 0.8), -1.0, 0.0])  # at zero pose
        grip[s] = int(ids[np.argmax(d @ outside - 3.0 * np.abs(d @ _unit(elbow - shoulder)))])

    def target(s):
        def at(p: _Posed):
            point, normal = p.skin([grip[s]])
            # Fingers up the arm and round its outside (round its back they would reach into the chest).
            up = p.head(f"upperarm01.{_OTHER[s]}") - p.head(f"lowerarm01.{_OTHER[s]}")
            return point[0], normal[0], up / up.norm() + _tensor([_OUT[_OTHER[s]], 0.0, 0.0])

        return at

    # Upper arms hang a little forwards, the elbows by the waist; the forearms cross in front of
    # the lower chest, the back one close to it.
    forward = np.deg2rad(rng.uniform(15, 30))
    elbow_at = {}
    for s in _SIDES:
        shoulder = rig.head(f"upperarm01.{s}")
        length = np.linalg.norm(rig.head(f"lowerarm01.{s}") - shoulder)
        elbow_at[s] = shoulder + length * _unit([_OUT[s] * 0.2, -np.sin(forward), -np.cos(forward)])
    sp, sn, _ = _surface(rig, rot, _ARM_BONES)
    z = float(np.mean([e[2] for e in elbow_at.values()])) + 0.06
    chest = sp[(np.abs(sp[:, 2] - z) < 0.02) & (np.abs(sp[:, 0]) < 0.08), 1].min()

    forearms = {s: _Spheres.along(rig, [(f"lowerarm01.{s}", f"wrist.{s}", 0.0)], rig.part(("lowerarm",), s)) for s in _SIDES}

    def extra(p: _Posed):
        import torch

        c = sum(_sq(p.head(f"lowerarm01.{s}") - torch.as_tensor(elbow_at[s]), 0.02) for s in _SIDES)
        mid = {s: 0.5 * (p.head(f"lowerarm01.{s}") + p.head(f"wrist.{s}")) for s in _SIDES}
        c = c + _sq(mid[_OTHER[front]][1] - (chest - 0.045), 0.02)
        # The front forearm passes in front of the other one, the two apart.
        c = c + 5 * _apart(p, forearms["L"], forearms["R"], slack=0.005)
        return c + _sq(torch.relu(mid[front][1] - mid[_OTHER[front]][1] + 0.07), 0.01)

    touches = [_Touch(s, target(s), (_OUT[s] * 0.3, -0.7, -1.0)) for s in _SIDES]  # elbows forwards of the chest
    return _touch(rig, rot, touches, extra, _arm_depth(rig, rot, _SIDES, each_other=True)), np.zeros(3)


def _hands_clasped(rig: _Rig, rng, rot: dict, small: dict):
    _stand(rig, rot, rng, small)
    for s in _SIDES:
        _arm(rig, rot, s, 5, 10, 70)
    sp, sn, _ = _surface(rig, rot, _ARM_BONES)
    belly, _ = _band_point(sp, sn, _height(rig, rng.uniform(0.05, 0.25)), np.array([0.0, -1.0, 0.0]))
    centre = belly + np.array([rng.uniform(-0.02, 0.02), -rng.uniform(0.07, 0.1), 0.0])
    down = np.deg2rad(rng.uniform(20, 50))
    fingers = np.array([0.0, -np.cos(down), -np.sin(down)])
    # Palm against palm: each lies on the other's surface, whose normal points at it.
    touches = [
        _Touch(s, lambda p, s=s: (centre + _OUT[s] * np.array([0.006, 0, 0]), np.array([_OUT[s], 0.0, 0.0]), fingers), (_OUT[s], 0.5, -0.5)) for s in _SIDES
    ]
    return _touch(rig, rot, touches, None, _arm_depth(rig, rot, _SIDES, each_other=True)), np.zeros(3)


def _arms_up(rig: _Rig, rng, rot: dict, small: dict):
    _stand(rig, rot, rng, small)
    for s in _SIDES:
        # The clavicles lift with the arms (else the shoulders collapse into the neck).
        rot[f"clavicle.{s}"] = _matrix([0, -_OUT[s], 0], rng.uniform(12, 20)) @ rot[f"clavicle.{s}"]
        _arm(rig, rot, s, rng.uniform(0, 10), rng.uniform(-8, 8), rng.uniform(0, 15), up=True)
    return rot, np.zeros(3)


def _legs_crossed(rig: _Rig, rng, rot: dict, small: dict):
    import torch

    front = _SIDES[rng.integers(2)]  # the leg that crosses in front of the other
    back = _OTHER[front]
    for s in _SIDES:
        _hang_arm(rig, rot, rng, s)
    ankle = {s: rig.head(f"foot.{s}") for s in _SIDES}
    # The standing foot moves in under the body; the crossing one lands beyond it, in front.
    goal = {back: ankle[back] * [rng.uniform(0.2, 0.4), 1, 1]}
    goal[front] = goal[back] + [_OUT[back] * rng.uniform(0.07, 0.11), -rng.uniform(0.08, 0.11), rng.uniform(0.0, 0.015)]
    hip = {s: rig.head(f"upperleg01.{s}") for s in _SIDES}
    for s in _SIDES:
        d = goal[s] - hip[s]
        out, forward = np.rad2deg(np.arctan2(_OUT[s] * d[0], -d[2])), np.rad2deg(np.arctan2(-d[1], -d[2]))
        # The crossing knee bends and comes forwards, to pass in front of the other one.
        _leg(rig, rot, s, out, forward + 10 * (s == front), 20 if s == front else 3, small[f"foot.{s}"])
    shin = {s: rig.part(("upperleg02", "lowerleg", "foot", "toe"), s) for s in _SIDES}
    legs = {s: rig.part(_LEG_BONES, s) for s in _SIDES}
    spheres = {s: _Spheres.along(rig, [(f"upperleg01.{s}", f"lowerleg01.{s}", 0.4), (f"lowerleg01.{s}", f"foot.{s}", 0.0)], legs[s]) for s in _SIDES}
    flat = {s: torch.as_tensor(small[f"foot.{s}"]) for s in _SIDES}

    def cost(p: _Posed):
        c = 0.0
        for s in _SIDES:
            c = c + _sq(p.head(f"foot.{s}") - torch.as_tensor(goal[s]), 0.01)
            c = c + 20 * (3 - torch.trace(p.turn(f"foot.{s}").T @ flat[s]))  # sole on the floor
        knee = {s: p.head(f"lowerleg01.{s}") for s in _SIDES}
        c = c + _sq(torch.relu(knee[front][1] - knee[back][1] + 0.06), 0.01)  # front knee ahead
        c = c + _apart(p, spheres[front], spheres[back], slack=0.005)
        for s in _SIDES:
            c = c + 10 * _depth(p.skin(shin[s])[0], *p.skin(legs[_OTHER[s]]), tol=0.005)
        return c

    free = [f for s in _SIDES for f in (_ball(f"upperleg01.{s}", 30), _hinge(rig, rot, f"lowerleg01.{s}", 60), _ball(f"foot.{s}", 30))]
    return _solve(rig, rot, free, cost), np.zeros(3)


def _sitting(rig: _Rig, rng, rot: dict, small: dict):
    rot["spine05"] = _matrix([1, 0, 0], rng.uniform(-8, 5)) @ rot["spine05"]  # upright, or leaning back a little
    for s in _SIDES:
        _leg(rig, rot, s, rng.uniform(4, 12), rng.uniform(82, 95), rng.uniform(80, 100), small[f"foot.{s}"])
        _arm(rig, rot, s, 10, 30, 60)
    sp, sn, _ = _surface(rig, rot, _ARM_BONES)
    touches = []
    for s in _SIDES:
        hip, knee = rig.posed(rot).head(f"upperleg01.{s}").numpy(), rig.posed(rot).head(f"lowerleg01.{s}").numpy()
        on = hip + rng.uniform(0.55, 0.8) * (knee - hip) + [0, 0, 0.1]
        k = int(np.argmin(np.linalg.norm(sp - on, axis=1)))
        touches.append(_Touch(s, lambda p, t=(sp[k], sn[k], _unit(knee - hip) + [-_OUT[s] * 0.2, 0, 0]): t, (_OUT[s], 0.6, 0.0)))
    return _touch(rig, rot, touches, None, _arm_depth(rig, rot, _SIDES)), np.zeros(3)


def _squatting(rig: _Rig, rng, rot: dict, small: dict):
    on_knees = rng.uniform() < 0.5  # hands on the knees, or arms held out in front for balance
    lean = rng.uniform(35, 45) if on_knees else rng.uniform(20, 35)  # the torso bends forwards
    rot["spine05"] = _matrix([1, 0, 0], lean * 0.6) @ rot["spine05"]
    rot["spine04"] = _matrix([1, 0, 0], lean * 0.4) @ rot["spine04"]
    for s in _SIDES:
        _leg(rig, rot, s, rng.uniform(8, 18), rng.uniform(105, 120), rng.uniform(130, 145), small[f"foot.{s}"])
    if not on_knees:
        for s in _SIDES:
            _arm(rig, rot, s, rng.uniform(5, 15), rng.uniform(70, 95) - lean, rng.uniform(0, 20))
        return rot, np.zeros(3)
    points, normals = rig.mesh(rot)
    posed = rig.posed(rot)
    touches = []
    for s in _SIDES:
        # On the kneecap (not the chest, which comes close to the knees in a deep squat).
        knee, ids = posed.head(f"lowerleg01.{s}").numpy(), rig.part(("upperleg02", "lowerleg01"), s)
        k = ids[np.argmin(np.linalg.norm(points[ids] - (knee + [0, -0.02, 0.08]), axis=1))]
        touches.append(_Touch(s, lambda p, t=(points[k], normals[k], np.array([0.0, -1.0, -0.7])): t, (_OUT[s], 0.3, 0.0)))
    return _touch(rig, rot, touches, None, _arm_depth(rig, rot, _SIDES)), np.zeros(3)


def _one_leg(rig: _Rig, rng, rot: dict, small: dict):
    up = _SIDES[rng.integers(2)]
    _leg(rig, rot, _OTHER[up], rng.uniform(-2, 2), rng.uniform(-3, 3), rng.uniform(0, 8), small[f"foot.{_OTHER[up]}"])
    if rng.uniform() < 0.6:  # knee raised in front, foot pointed
        _leg(rig, rot, up, rng.uniform(0, 10), rng.uniform(70, 95), rng.uniform(75, 100), None)
        rot[f"foot.{up}"] = _matrix(rig.body.flexion_axes[f"lowerleg01.{up}"], rng.uniform(10, 30)) @ small[f"foot.{up}"]
    else:  # foot lifted behind
        _leg(rig, rot, up, rng.uniform(0, 6), rng.uniform(-10, 8), rng.uniform(85, 115), None)
        rot[f"foot.{up}"] = _matrix(rig.body.flexion_axes[f"lowerleg01.{up}"], rng.uniform(10, 30)) @ small[f"foot.{up}"]
    for s in _SIDES:  # arms a little out, for balance
        _arm(rig, rot, s, rng.uniform(20, 45), rng.uniform(-5, 20), rng.uniform(10, 40))
    return rot, np.zeros(3)


def _lying(rig: _Rig, rng, rot: dict, small: dict):
    from scipy.spatial.transform import Rotation

    if rng.uniform() < 0.6:  # on the back, arms along the body or a little out
        for s in _SIDES:
            _leg(rig, rot, s, rng.uniform(2, 8), rng.uniform(0, 8), rng.uniform(0, 10), _matrix([1, 0, 0], -rng.uniform(10, 30)) @ small[f"foot.{s}"])
            _arm(rig, rot, s, rng.uniform(8, 35), rng.uniform(-5, 5), rng.uniform(5, 25))
        turn = _matrix([1, 0, 0], -90 + rng.uniform(-4, 4))  # the face (-y) turns up
    else:  # on one side, knees drawn up a little
        down = _SIDES[rng.integers(2)]
        for s in _SIDES:
            _leg(rig, rot, s, rng.uniform(0, 5), rng.uniform(25, 50) + 10 * (s != down), rng.uniform(40, 80), None)
        # The lower arm reaches forwards along the floor ("out" would be down into it); the upper
        # one lies along the body, its hand on the hip (lifted "out", it would point at the sky).
        _arm(rig, rot, down, rng.uniform(0, 5), rng.uniform(60, 90), rng.uniform(20, 60))
        top = _OTHER[down]
        _arm(rig, rot, top, 10, 10, 20)
        sp, sn, _ = _surface(rig, rot, _ARM_BONES)
        hip, knee = (rig.posed(rot).head(f"{b}.{top}").numpy() for b in ("upperleg01", "lowerleg01"))
        point, normal = _band_point(sp, sn, hip[2] + rng.uniform(-0.02, 0.06), np.array([_OUT[top], 0.0, 0.0]))
        target = (point, normal, knee - hip)
        rot = _touch(rig, rot, [_Touch(top, lambda p: target, (0.0, 1.0, 0.0))], None, _arm_depth(rig, rot, (top,)))
        turn = _matrix([0, _OUT[down], 0], 90 + rng.uniform(-4, 4))  # the side `down` (x) turns to -z
    heading = _matrix([0, 0, 1], rng.uniform(-20, 20))  # which way the body lies on the floor
    return rot, Rotation.from_matrix(heading @ turn).as_rotvec()


_BUILDERS: dict[str, Callable] = {
    "hands_on_hips": _hands_on_hips,
    "hand_on_head": _hand_on_head,
    "arms_crossed": _arms_crossed,
    "hands_clasped": _hands_clasped,
    "arms_up": _arms_up,
    "legs_crossed": _legs_crossed,
    "sitting": _sitting,
    "squatting": _squatting,
    "one_leg": _one_leg,
    "lying": _lying,
}


# -- public -------------------------------------------------------------------------------------


def _small_turns(rng) -> dict[str, np.ndarray]:
    """The small joint turns of :func:`random_body` (the same draws), as (3, 3) rotations."""
    out = {}
    for joint, most in _SMALL_TURNS.items():
        axis = rng.normal(size=3)
        out[joint] = _matrix(axis, rng.uniform(0, most))
    return out


def _check_name(name: str) -> str:
    if name not in HARD_POSES:
        raise ConfigError(f"unknown hard pose {name!r}; allowed: {list(HARD_POSES)}")
    return name


def _make(seed: int, name: str, body: AnnyBody) -> tuple[np.ndarray, dict[str, np.ndarray], np.ndarray, _Rig]:
    """(shape (S,), pose label -> rotvec, global rotvec (3,), rig) of one seeded hard body."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    phenotype = {k: float(rng.uniform(lo, hi)) for k, (lo, hi) in PHENOTYPE_RANGES.items()}
    shape = np.array([phenotype.get(k, 0.5) for k in body.shape_labels])
    rig = _Rig(body, shape)
    small = _small_turns(rng)
    # Feet are set by each pose (flat on the floor, or pointed) and take their small turn there.
    rot, rotation = _BUILDERS[name](rig, rng, {k: v for k, v in small.items() if not k.startswith("foot")}, small)
    pose = {k: Rotation.from_matrix(m).as_rotvec() for k, m in rot.items()}
    return shape, pose, np.asarray(rotation, dtype=np.float64), rig


def hard_pose(name: str, seed: int, body: AnnyBody | None = None) -> dict[str, np.ndarray]:
    """The pose of ``hard_body(seed, name)``: Anny bone label -> (3,) axis-angle, radians.

    The pose is made for that seed's phenotype (contacts depend on the body's size); the global
    rotation (``lying``) and translation are not part of it.
    """
    return _make(seed, _check_name(name), body or AnnyBody())[1]


def hard_body(seed: int, name: str | None = None, body: AnnyBody | None = None) -> tuple[str, BodyParams]:
    """A seeded Anny body in a hard pose: ``(pose name, BodyParams)``.

    Args:
        seed: draws the phenotype (uniform in :data:`PHENOTYPE_RANGES`, the same as
            ``random_body(seed)``'s), the pose's variation and the small joint turns; the same
            seed gives the same body.
        name: one of :data:`HARD_POSES` (default ``HARD_POSES[seed % len(HARD_POSES)]``).
        body: the Anny model (default: a new :class:`AnnyBody`).

    Returns:
        The pose name and the body's parameters: phenotype, pose, global rotation (axis-angle;
        only ``lying`` has one) and a translation (metres) that puts the body's lowest point on
        the floor its feet stand on at zero pose. 0.05-4 s per body on one CPU core (the
        contact poses solve for their arms or legs; arms_crossed and hands_clasped take longest).
    """
    name = HARD_POSES[seed % len(HARD_POSES)] if name is None else _check_name(name)
    body = body or AnnyBody()
    shape, pose, rotation, rig = _make(seed, name, body)
    params = body.params_of(dict(zip(body.shape_labels, shape)), pose).replace(rotation=rotation)
    lowest = body.forward(params).vertices[:, 2].min()
    return name, params.replace(translation=np.array([0.0, 0.0, rig.floor - lowest]))
