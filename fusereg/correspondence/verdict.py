"""Is a map plausible? Checks that need no truth, so a wrong map is reported as one.

Volumes (:func:`judge_volume_map`): a map between two solids that is right, however noisy,
keeps each neighbourhood's orientation: the best linear fit from a source vertex's k nearest
vertices to their matches has a positive determinant almost everywhere. A map whose landmarks
were mislabelled on one side (hands swapped, or a mirrored labelling) turns large parts of the
body inside out, and the embedding cannot tell: the GFE of a near-symmetric body barely changes
when its sides are swapped, and a FUSE map always lands inside the target's distribution.
Measured on the generated volume dataset (fusereg bench volumes --generate, 6 Anny bodies, 30
maps each): right maps reverse 5-10 % of the neighbourhoods (FUSE; nearest neighbour on the
embedding 9-18 %), maps with one volume's hands swapped 40-45 % (4 pairs, either matcher), a
mirror map all of them. Second, each source landmark must land near the target's landmark of
the same name (a flow that failed to carry them would not).

Surfaces (:func:`judge_map`: meshes, clouds, signed distance fields' samples): the same
orientation test in the tangent planes of both shapes' outward normals (a feet swap reverses the
legs); the handedness of each labelling of a person (:func:`labelling_chirality`: with both hands
swapped the orientation channel turns front into back too, and the map is a half-turn that keeps
every orientation, so only the anatomy can tell); the embedding residual, its mean (landmarks on
other parts) and the share of points far off (a shape whose surface joins where the other's does
not); landmarks carried. Limits in :class:`VerdictConfig`, chosen with ``fusereg bench verdict``
(the README's Map verdict section has the figures).

``fusereg match`` and ``fusereg match-volumes`` write the verdict to summary.json and report.md
and exit with code 3 when the map is not plausible.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from fusereg.errors import ConfigError
from fusereg.tolerances import TINY

__all__ = [
    "VerdictConfig",
    "MapVerdict",
    "orientation_flips",
    "tangent_orientation_flips",
    "embedding_residuals",
    "embedding_residual",
    "judge_volume_map",
    "labelling_chirality",
    "judge_map",
]


@dataclasses.dataclass(frozen=True)
class VerdictConfig:
    """Thresholds of :func:`judge_volume_map`.

    Attributes:
        max_flipped: largest share of neighbourhoods whose orientation the map may reverse
            (right maps: at most 0.18 measured; hands swapped: at least 0.40).
        max_landmark_error: largest distance from a source landmark's match to the target's
            landmark of the same name, as a share of the target's largest extent.
        neighbours: vertices in each neighbourhood of the orientation test.
        samples: neighbourhoods tested (drawn with ``seed``).
        seed: which ones.
        max_surface_flipped: largest share of surface neighbourhoods whose tangent orientation
            a surface map may reverse (:func:`tangent_orientation_flips`).
        max_residual: largest mean embedding residual of a surface map (:func:`embedding_residual`).
        residual_far: an embedding residual (:func:`embedding_residuals`, GFE units: about
            0.8 m of geodesic disagreement on an adult) that no right match leaves.
        max_far_residual: largest share of a surface map's points beyond ``residual_far``.
        min_coverage: smallest share of the target's points a surface map may reach (0: off).
        chirality_margin: two labellings' handedness (:func:`labelling_chirality`: +1 right,
            -1 mirrored) disagree when they are of opposite signs, each beyond this.
    """

    max_flipped: float = 0.25
    max_landmark_error: float = 0.10
    neighbours: int = 32
    samples: int = 2000
    seed: int = 0
    max_surface_flipped: float = 0.20
    max_residual: float = 0.25
    residual_far: float = 0.6
    max_far_residual: float = 0.05
    min_coverage: float = 0.0
    chirality_margin: float = 0.1

    def __post_init__(self):
        if not 0 < self.max_flipped < 1:
            raise ConfigError(f"verdict.max_flipped must lie in (0, 1), got {self.max_flipped}")
        if not self.max_landmark_error > 0:
            raise ConfigError(f"verdict.max_landmark_error must be > 0, got {self.max_landmark_error}")
        if not 0 <= self.chirality_margin < 1:
            raise ConfigError(f"verdict.chirality_margin must lie in [0, 1), got {self.chirality_margin}")
        if not 0 < self.max_surface_flipped < 1 or not self.max_residual > 0 or not self.residual_far > 0 or not 0 < self.max_far_residual < 1 or not 0 <= self.min_coverage < 1:
            raise ConfigError(
                "verdict.max_surface_flipped and max_far_residual must lie in (0, 1), residual_far be > 0 and min_coverage in [0, 1); got "
                f"{self.max_surface_flipped}, {self.max_far_residual}, {self.residual_far} and {self.min_coverage}"
            )
        if self.neighbours < 4 or self.samples < 1:
            raise ConfigError(f"verdict.neighbours must be >= 4 and samples >= 1, got {self.neighbours} and {self.samples}")


@dataclasses.dataclass(frozen=True)
class MapVerdict:
    """What the checks found.

    Attributes:
        plausible: every check passed.
        flipped_share: share of the tested neighbourhoods the map turns inside out.
        landmark_errors: landmark name -> distance of its match from the target's landmark, as
            a share of the target's extent.
        reasons: one sentence per failed check (empty when plausible).
        residual: a surface map's mean embedding residual (None for volumes).
        far_residual_share: share of its points whose residual exceeds ``residual_far``.
        coverage: share of the target's points a surface map reaches (None for volumes).
        chirality: "source" / "target" -> handedness of its labelling (:func:`labelling_chirality`),
            for the people among them.
    """

    plausible: bool
    flipped_share: float
    landmark_errors: dict[str, float]
    reasons: tuple[str, ...]
    residual: float | None = None
    coverage: float | None = None
    chirality: dict[str, float] = dataclasses.field(default_factory=dict)
    far_residual_share: float | None = None

    @property
    def status(self) -> str:
        return "ok" if self.plausible else "failed"

    def to_dict(self) -> dict:
        out = {
            "status": self.status,
            "reasons": list(self.reasons),
            "flipped_share": round(self.flipped_share, 4),
            "landmark_errors": {k: round(v, 4) for k, v in self.landmark_errors.items()},
        }
        for key in ("residual", "far_residual_share", "coverage"):
            if getattr(self, key) is not None:
                out[key] = round(getattr(self, key), 4)
        if self.chirality:
            out["chirality"] = {k: round(v, 3) for k, v in self.chirality.items()}
        return out


def _neighbourhoods(source_points, mapped_points, neighbours: int, samples: int, seed: int):
    """Round ``samples`` source points drawn with ``seed``: their ids, and their ``neighbours``
    nearest source points and those points' images, each centred: (ids, x, y), x and y (n, k, 3)."""
    from scipy.spatial import cKDTree

    src = np.asarray(source_points, dtype=np.float64)
    dst = np.asarray(mapped_points, dtype=np.float64)
    ids = np.random.default_rng(seed).choice(len(src), min(samples, len(src)), replace=False)
    _, nb = cKDTree(src).query(src[ids], k=min(neighbours, len(src)))
    return ids, src[nb] - src[nb].mean(axis=1, keepdims=True), dst[nb] - dst[nb].mean(axis=1, keepdims=True)


def orientation_flips(source_points: np.ndarray, mapped_points: np.ndarray, neighbours: int = 32, samples: int = 2000, seed: int = 0) -> float:
    """Share of source neighbourhoods (``neighbours`` nearest points round ``samples`` points
    drawn with ``seed``) whose least-squares linear map onto their matches ``mapped_points``
    (N, 3), the image of each source point) has a negative determinant. For solids: a surface's
    flat neighbourhoods have no 3-D orientation of their own."""
    ids, x, y = _neighbourhoods(source_points, mapped_points, neighbours, samples, seed)
    xtx = np.einsum("nki,nkj->nij", x, x)
    xty = np.einsum("nki,nkj->nij", x, y)
    # A neighbourhood whose matches collapse onto a point or a plane has no orientation: it is
    # counted as kept, so only a clear reversal counts against the map.
    keep = np.abs(np.linalg.det(xtx)) > TINY * np.einsum("nii->n", xtx) ** 3
    det = np.zeros(len(ids))
    det[keep] = np.linalg.det(np.linalg.solve(xtx[keep], xty[keep]))
    return float((det < 0).mean())


def judge_volume_map(
    source, target, target_index: np.ndarray, source_landmarks=None, target_landmarks=None, config: VerdictConfig = VerdictConfig(), extent: float | None = None
) -> MapVerdict:
    """Check the vertex map ``target_index`` (N_source,) from the volume ``source`` onto
    ``target`` (module doc); the landmark check runs when both volumes' landmarks are given.
    ``extent``: the target's largest pairwise distance, when the caller has it already."""
    from fusereg.correspondence.metrics import max_pairwise_distance

    mapped = target.vertices[np.asarray(target_index)]
    flipped = orientation_flips(source.vertices, mapped, config.neighbours, config.samples, config.seed)
    reasons = []
    if flipped > config.max_flipped:
        reasons.append(
            f"the map turns {flipped:.0%} of the source's neighbourhoods inside out (right maps keep all but a few, "
            f"the limit is {config.max_flipped:.0%}): the landmarks are likely mislabelled on one volume "
            "(left and right swapped); check both landmark files"
        )
    errors = {}
    if source_landmarks is not None and target_landmarks is not None:
        errors = _landmark_errors(mapped, target.vertices, source_landmarks, target_landmarks, extent or max_pairwise_distance(target.vertices))
        far = _far_landmarks(errors, config.max_landmark_error)
        if far:
            reasons.append(far)
    return MapVerdict(not reasons, flipped, errors, tuple(reasons))


def _tangent_frames(normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit tangents (a, b) per normal (n, 3) with (a, b, n) right-handed."""
    from fusereg.geometry.differential import unit

    n = unit(normals)
    # Any helper not parallel to n gives a tangent; the axis least aligned with n is safe.
    helper = np.eye(3)[np.argmin(np.abs(n), axis=1)]
    a = unit(np.cross(helper, n))
    return a, np.cross(n, a)


def tangent_orientation_flips(
    source_points: np.ndarray,
    source_normals: np.ndarray,
    mapped_points: np.ndarray,
    mapped_normals: np.ndarray,
    neighbours: int = 32,
    samples: int = 2000,
    seed: int = 0,
    min_ratio: float = 0.2,
) -> float:
    """Share of surface neighbourhoods a map reverses: round ``samples`` source points (drawn
    with ``seed``), the least-squares linear map of the ``neighbours`` nearest source points,
    in the tangent plane of the source's outward normal, onto their matches ``mapped_points``
    (N, 3), in the tangent plane of the matched point's outward normal ``mapped_normals`` (N, 3).
    With both planes oriented by the outward normals, a right map keeps the orientation and a
    mirror (a left/right swap) reverses it. A reversal counts when the determinant is below
    ``-min_ratio`` times the map's squared size (half its squared Frobenius norm), so a
    neighbourhood collapsed onto a point or a line, which has no orientation, does not."""
    ids, x, y = _neighbourhoods(source_points, mapped_points, neighbours, samples, seed)
    sa, sb = _tangent_frames(np.asarray(source_normals, dtype=np.float64)[ids])
    ta, tb = _tangent_frames(np.asarray(mapped_normals, dtype=np.float64)[ids])
    x2 = np.stack([np.einsum("nki,ni->nk", x, sa), np.einsum("nki,ni->nk", x, sb)], axis=2)
    y2 = np.stack([np.einsum("nki,ni->nk", y, ta), np.einsum("nki,ni->nk", y, tb)], axis=2)
    xtx = np.einsum("nki,nkj->nij", x2, x2)
    xty = np.einsum("nki,nkj->nij", x2, y2)
    keep = np.linalg.det(xtx) > TINY * np.einsum("nii->n", xtx) ** 2
    m = np.linalg.solve(xtx[keep], xty[keep])
    size = 0.5 * np.einsum("nij,nij->n", m, m)
    flipped = np.linalg.det(m) < -min_ratio * np.maximum(size, TINY)
    return float(flipped.sum() / max(len(ids), 1))


def embedding_residuals(source_gfe: np.ndarray, target_gfe: np.ndarray, target_index: np.ndarray) -> np.ndarray:
    """(N_source,) each source point's largest embedding channel's mismatch with its match,
    ``max_c |gfe_src(i, c) - gfe_tgt(map(i), c)|``."""
    s = np.asarray(source_gfe, dtype=np.float64)
    t = np.asarray(target_gfe, dtype=np.float64)[np.asarray(target_index)]
    return np.abs(s - t).max(axis=1)


def embedding_residual(source_gfe: np.ndarray, target_gfe: np.ndarray, target_index: np.ndarray) -> float:
    """Mean of :func:`embedding_residuals`."""
    return float(embedding_residuals(source_gfe, target_gfe, target_index).mean())


#: Regions of :func:`labelling_chirality`, in GFE units (about 1.3 m on an adult): the foot
#: (within FOOT of its landmark), two rings up the leg beyond it (RING wide) that give the shin's
#: axis, and the torso (farther than TORSO from every landmark).
FOOT, RING, TORSO = 0.15, 0.05, 0.35
#: Largest radius of the leg's ring, as a share of the ring-to-toes distance (people: about 0.12).
LEG_WIDTH = 0.5
_HUMAN = ("head_top", "right_hand", "left_hand", "right_foot", "left_foot")


def labelling_chirality(points: np.ndarray, normals: np.ndarray, distances: np.ndarray, names, orientation: np.ndarray) -> float | None:
    """Whether a person's labelling has a person's handedness: +1 when the toes point to the
    front that its hands and head define, -1 when they point to its back (the hands swapped, or
    the whole labelling mirrored: left and right read from the viewer's side), None when the
    shape has no such landmarks or no feet to measure.

    The front: the torso's outward normals weighted by the orientation channel ``orientation``
    (N,) (n . (u x (r - l)), positive on the front by the labelling). Each foot's toes: the foot
    point farthest from the head, seen from the shin's axis (two rings up the leg); a foot whose
    toes lie along the shin (pointed) says little, so each foot is weighted by how far its toes
    stand off that axis, and a foot whose ring is not a leg (wider than :data:`LEG_WIDTH` of
    the foot's reach) is not read at all. ``distances`` (N, L): the GFE's landmark channels,
    named ``names``."""
    from fusereg.geometry.differential import unit

    names = list(names)
    if not set(_HUMAN) <= set(names):
        return None
    d = {n: distances[:, names.index(n)] for n in _HUMAN}
    torso = distances.min(axis=1) > TORSO
    if not torso.any():
        return None
    front = unit((orientation[torso, None] * normals[torso]).sum(axis=0))
    total = weight = 0.0
    for foot in ("left_foot", "right_foot"):
        rings = [(d[foot] >= FOOT + k * RING) & (d[foot] < FOOT + (k + 1) * RING) for k in (0, 1)]
        region = d[foot] < FOOT
        if not region.any() or not all(r.any() for r in rings):
            continue
        toes = points[region][np.argmax(d["head_top"][region])]
        ankle, shin = (points[r].mean(axis=0) for r in rings)
        axis = unit(shin - ankle)
        v = toes - ankle
        # Only a foot at the end of a leg: a ring as wide as the foot is long (a blob, not a
        # person) has no toes to read.
        width = np.sqrt(np.mean(np.sum((points[rings[0]] - ankle) ** 2, axis=1)))
        if width > LEG_WIDTH * np.linalg.norm(v):
            continue
        off = v - (v @ axis) * axis
        w = float(np.linalg.norm(off) / max(np.linalg.norm(v), TINY))
        total += w * float(unit(off) @ front)
        weight += w
    return total / weight if weight > 0 else None


def _landmark_errors(mapped: np.ndarray, target_points: np.ndarray, source_landmarks, target_landmarks, extent: float) -> dict[str, float]:
    """Landmark name -> distance of the source landmark's match from the target's landmark of
    that name, over ``extent``."""
    tgt = target_landmarks.reorder(source_landmarks.names)
    return {n: float(np.linalg.norm(mapped[s] - target_points[t]) / extent) for n, s, t in zip(source_landmarks.names, source_landmarks.indices, tgt.indices)}


def _far_landmarks(errors: dict[str, float], limit: float) -> str | None:
    far = {k: v for k, v in errors.items() if v > limit}
    if not far:
        return None
    listed = ", ".join(f"{k} {v:.0%}" for k, v in far.items())
    return f"source landmarks land far from the target's of the same name ({listed} of the target's extent; the limit is {limit:.0%}): the flows did not carry them"


def _chirality(shape, normals: np.ndarray, embedding) -> float | None:
    """:func:`labelling_chirality` of a shape from its GFE (the stored orientation channel when
    it is the head-and-hands one, else computed)."""
    spec = embedding.spec
    names = spec.landmarks
    distances = embedding.values[:, : len(names)]
    if not set(_HUMAN) <= set(names):
        return None
    if spec.orientation_weight > 0 and tuple(spec.orientation_landmarks) == ("head_top", "right_hand", "left_hand"):
        orientation = embedding.values[:, len(names)] / spec.orientation_weight
    else:
        from fusereg.embedding import orientation_channel

        orientation = orientation_channel(shape, *(distances[:, names.index(n)] for n in ("head_top", "right_hand", "left_hand")))
    return labelling_chirality(shape.points, normals, distances, names, orientation)


def _mirrored_one(chirality: dict[str, float], margin: float) -> str | None:
    """Which shape's labelling is mirrored against the other's: the one of negative handedness
    when the two are of opposite signs, each beyond ``margin`` (two labellings mirrored alike
    make a right map, and shapes other than people have no handedness to trust)."""
    if len(chirality) < 2 or not min(chirality.values()) < -margin < margin < max(chirality.values()):
        return None
    return min(chirality, key=chirality.get)


def judge_map(
    source,
    target,
    target_index: np.ndarray,
    source_gfe=None,
    target_gfe=None,
    source_landmarks=None,
    target_landmarks=None,
    config: VerdictConfig = VerdictConfig(),
    source_normals: np.ndarray | None = None,
    target_normals: np.ndarray | None = None,
) -> MapVerdict:
    """Check the point map ``target_index`` (N_source,) between two surfaces (meshes, clouds or
    signed distance fields' samples), needing no truth: tangent orientation kept
    (:func:`tangent_orientation_flips`, outward normals computed unless given); with both
    shapes' GFEs (:class:`~fusereg.embedding.GeodesicEmbedding`), the embedding residual and,
    for people, each labelling's handedness (:func:`labelling_chirality`); landmarks carried
    (when both sets are given); the coverage of the target."""
    from fusereg.correspondence.metrics import coverage, max_pairwise_distance
    from fusereg.geometry.differential import outward_normals

    idx = np.asarray(target_index)
    src_n = outward_normals(source) if source_normals is None else source_normals
    tgt_n = outward_normals(target) if target_normals is None else target_normals
    mapped = target.points[idx]
    flipped = tangent_orientation_flips(source.points, src_n, mapped, tgt_n[idx], config.neighbours, config.samples, config.seed)
    reasons = []
    if flipped > config.max_surface_flipped:
        reasons.append(
            f"the map reverses the orientation of {flipped:.0%} of the source's surface neighbourhoods (the limit is "
            f"{config.max_surface_flipped:.0%}): left and right are likely swapped on one shape (hands or feet "
            "mislabelled); check both landmark files"
        )
    residual, far, chirality = None, None, {}
    if source_gfe is not None and target_gfe is not None:
        residuals = embedding_residuals(source_gfe.values, target_gfe.values, idx)
        residual, far = float(residuals.mean()), float(np.mean(residuals > config.residual_far))
        if residual > config.max_residual:
            reasons.append(
                f"matched points are {residual:.3f} apart in the embedding on average (the limit is {config.max_residual:g}): "
                "the two labellings likely put landmarks on different parts (a head and a hand swapped?)"
            )
        if far > config.max_far_residual:
            reasons.append(
                f"{far:.1%} of the source's points lie more than {config.residual_far:g} from their matches in the embedding "
                f"(the limit is {config.max_far_residual:.1%}): the shapes' geodesics disagree there (parts that touch on one "
                "shape and not on the other, a hole, or landmarks on different parts)"
            )
        for role, shape, normals, emb in (("source", source, src_n, source_gfe), ("target", target, tgt_n, target_gfe)):
            found = _chirality(shape, normals, emb)
            if found is not None:
                chirality[role] = found
        mirrored = _mirrored_one(chirality, config.chirality_margin)
        if mirrored:
            reasons.append(
                f"the two labellings have opposite handedness (source {chirality['source']:+.2f}, target {chirality['target']:+.2f}): "
                f"by the {mirrored}'s landmarks its toes point to the body's back, so its hands, or its hands and feet, are likely "
                f"swapped (left and right read from the viewer's side?); check the {mirrored}'s landmark file"
            )
    errors = {}
    if source_landmarks is not None and target_landmarks is not None:
        errors = _landmark_errors(mapped, target.points, source_landmarks, target_landmarks, max_pairwise_distance(target.points))
        landed_far = _far_landmarks(errors, config.max_landmark_error)
        if landed_far:
            reasons.append(landed_far)
    reached = coverage(idx, len(target.points))
    if reached < config.min_coverage:
        reasons.append(f"the map reaches {reached:.1%} of the target's points (the limit is {config.min_coverage:.0%}): it collapsed")
    return MapVerdict(not reasons, flipped, errors, tuple(reasons), residual, reached, chirality, far)
