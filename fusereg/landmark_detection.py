"""Automatic human landmarks (head top, hands, feet) from geodesics, with a confidence.

1. **Extremities.** Geodesic distance from the point nearest the centroid (on the torso); the
   extremities are its local maxima, taken from the farthest down, each at least
   ``suppression`` x (largest distance) from those already taken (a toe and its heel are one
   extremity) and not on the way to one: a local maximum c is dropped when the detour
   centre -> c -> taken is under twice that radius longer than centre -> taken (noise makes
   local maxima along the ridge at the back of a limb). The first five are the limb ends.
2. **Which is which** (intrinsic, so pose does not matter). The head is the extremity with the
   smallest sum of geodesic distances to the other four (hands are about 1 m from it, feet about
   1.7 m, and hands and feet far from each other); the hands are the two extremities nearest the
   head, the feet the other two.
3. **Left from right.** Geodesic distances cannot tell a body from its mirror image; the body's
   own directions can. Up runs from the feet to the head; front is where the toes point (a foot's
   extremity is its toe tip: from the centre of the foot to the tip, flattened against up).
   The body's left is then up x front, and of two hands (or feet) the left one is the one whose
   limb (the ring of points between ``ring`` x the body's geodesic height from its tip, around
   the elbow or the knee, which stays apart even when the hands meet) lies further that way.
4. **Refinement.** Landmarks are defined by a template (a mesh with known landmarks: FAUST's
   hand landmark is a fingertip on one side and the wrist on the other), not by extremities:
   each hand and foot is moved to the scan point whose distances to the scan's extremities best
   match the template landmark's distances to the template's extremities (the head top stays
   the extremity, where the match is ill-conditioned). The embedding itself is best built on
   the extremities of both shapes, whose definitions agree by construction (see
   :attr:`LandmarkDetection.extremities` and :func:`template_extremities`).

Each step reports a confidence in [0, 1]; a side decided on a margin too thin to mean anything
is refused with a message that says how to pass landmarks by hand.
"""

from __future__ import annotations

import dataclasses
import itertools
import logging

import numpy as np

from fusereg.errors import ConfigError, LandmarkError
from fusereg.landmarks import HUMAN_LANDMARKS, Landmarks

__all__ = [
    "DetectorConfig",
    "Extremities",
    "LandmarkDetection",
    "TemplateLandmarks",
    "body_front",
    "find_extremities",
    "detect_landmarks",
    "template_landmarks",
]

log = logging.getLogger(__name__)

_HOW_TO = (
    "pass the landmarks by hand: a JSON file {\"landmarks\": {\"head_top\": INDEX or [x, y, z], \"right_hand\": ..., "
    "\"right_foot\": ..., \"left_foot\": ..., \"left_hand\": ...}} (see fusereg.landmarks), or pick them with "
    "`fusereg landmarks pick SCAN`"
)


@dataclasses.dataclass(frozen=True)
class DetectorConfig:
    """Settings of the landmark detector (see module doc).

    Attributes:
        suppression: extremities closer than this share of the largest centre distance are one
            extremity (geodesically), and so are those on the way to it with a detour under
            twice that.
        neighbors: k of the k-nearest-neighbour test for a local maximum.
        candidates: how many extremities to collect; the five most spread out are used, the
            best of the others measures ambiguity.
        ring: geodesic band, as shares of the body's geodesic height from a hand's or foot's
            tip, whose centre decides the limb's side (about the elbow and the knee).
        ridge: scales that detour test (the limit is 2 x ``ridge`` x the suppression radius;
            see step 1); 0 turns it off. Lower values
            accept more poses (a raised hand by the head) at the risk of a wrong limb.
        min_side_separation: refuse when the two hands' and the two feet's limbs are both closer
            than this share of the height along the left-right axis (the side is a guess).
    """

    suppression: float = 0.25
    neighbors: int = 12
    candidates: int = 7
    ring: tuple[float, float] = (0.3, 0.4)
    ridge: float = 1.0
    min_side_separation: float = 0.003

    def __post_init__(self):
        if not 0 < self.suppression < 1:
            raise ConfigError(f"detector.suppression must lie in (0, 1), got {self.suppression}")
        if self.neighbors < 1 or self.candidates < 5:
            raise ConfigError("detector: neighbors >= 1 and candidates >= 5 are required")
        if len(self.ring) != 2 or not 0 <= self.ring[0] < self.ring[1] <= 1:
            raise ConfigError(f"detector.ring must be (low, high) with 0 <= low < high <= 1, got {self.ring}")
        if self.ridge < 0:
            raise ConfigError(f"detector.ridge must be >= 0, got {self.ridge}")
        if self.min_side_separation < 0:
            raise ConfigError(f"detector.min_side_separation must be >= 0, got {self.min_side_separation}")


@dataclasses.dataclass(frozen=True, eq=False)
class Extremities:
    """Geodesic extremities of a shape.

    Attributes:
        indices: (K,) point indices, farthest from the centre first.
        center: index of the centre point.
        center_distance: (K,) geodesic distance of each from the centre (shape units).
        distances: (N, K) geodesic distances from each extremity to every point.
    """

    indices: np.ndarray
    center: int
    center_distance: np.ndarray
    distances: np.ndarray

    @property
    def ambiguity(self) -> float:
        """Centre distance of the 6th extremity over the 5th's (0 = five clear limb ends)."""
        if len(self.indices) < 6:
            return 0.0
        return float(self.center_distance[5] / self.center_distance[4])


def find_extremities(points: np.ndarray, solver, config: DetectorConfig = DetectorConfig()) -> Extremities:
    """The geodesic extremities of a shape (step 1 of the module doc)."""
    from scipy.spatial import cKDTree

    points = np.asarray(points, dtype=np.float64)
    center = int(np.argmin(np.linalg.norm(points - points.mean(axis=0), axis=1)))
    d0 = solver.distance(center)
    _, nn = cKDTree(points).query(points, k=min(config.neighbors + 1, len(points)))
    is_max = d0 >= d0[nn[:, 1:]].max(axis=1)
    order = np.nonzero(is_max)[0]
    order = order[np.argsort(-d0[order], kind="stable")]
    radius = config.suppression * d0.max()
    taken, dist = [], []
    for c in order:
        # Near one already taken, or on the way to it: centre -> c -> taken barely longer than
        # centre -> taken (a ridge along a limb).
        if dist and min(min(d[c], 0.5 * (d0[c] + d[c] - d0[t]) / max(config.ridge, 1e-9)) for d, t in zip(dist, taken)) < radius:
            continue
        taken.append(int(c))
        dist.append(solver.distance(int(c)))
        if len(taken) == config.candidates:
            break
    if len(taken) < 5:
        raise LandmarkError(f"found {len(taken)} geodesic extremities, a body has 5 (head, hands, feet); {_HOW_TO}")
    taken, dist = np.array(taken), np.stack(dist, axis=1)
    # Limb ends are far from each other, not only from the centre: of the candidates, keep the
    # five most spread out (largest sum of pairwise distances), farthest from the centre first.
    pair = 0.5 * (dist[taken] + dist[taken].T)
    best = max(itertools.combinations(range(len(taken)), 5), key=lambda c: pair[np.ix_(c, c)].sum())
    order = list(best) + [i for i in range(len(taken)) if i not in best]
    order = sorted(best, key=lambda i: -d0[taken[i]]) + order[5:]
    return Extremities(taken[order], center, d0[taken[order]], dist[:, order])


def _label(ext: Extremities) -> dict[str, object]:
    """Head, hands and feet among the five extremities (step 2); indices into ``ext.indices``."""
    D = ext.distances[ext.indices[:5]][:, :5]  # (5, 5) geodesic distances among the five
    D = 0.5 * (D + D.T)
    head = int(np.argmin(D.sum(axis=1)))
    rest = [i for i in range(5) if i != head]
    hands = sorted(rest, key=lambda i: D[head, i])[:2]
    feet = [i for i in rest if i not in hands]
    return {"head": head, "hands": hands, "feet": feet, "height": float(D[head, feet].mean())}


@dataclasses.dataclass(frozen=True, eq=False)
class TemplateLandmarks:
    """What the detector needs of a template: its extremity embedding and true landmarks.

    Attributes:
        landmarks: its landmarks (HUMAN_LANDMARKS).
        extremities: its geodesic extremities, named after the landmark nearest each.
        embedding: (M, 5) normalized distances to those extremities (HUMAN_LANDMARKS order).
    """

    landmarks: Landmarks
    extremities: Landmarks
    embedding: np.ndarray


def _extremity_embedding(ext: Extremities, order: list[int]) -> np.ndarray:
    d = ext.distances[:, order]
    pair = d[ext.indices[order]]
    iu = np.triu_indices(len(order), 1)
    return d / pair[iu].mean()


def template_landmarks(shape, landmarks: Landmarks, solver, config: DetectorConfig = DetectorConfig()) -> TemplateLandmarks:
    """Prepare a template: detect its extremities and label them from its known landmarks."""
    lm = landmarks.reorder(HUMAN_LANDMARKS)
    ext = find_extremities(shape.points, solver, config)
    # Each true landmark names the extremity nearest to it geodesically.
    near = np.argmin(ext.distances[lm.indices][:, :5], axis=1)
    if len(set(near.tolist())) != 5:
        raise LandmarkError(f"{shape.name}: the template's landmarks do not sit on five distinct extremities ({near.tolist()})")
    order = near.tolist()  # extremity per landmark, in HUMAN_LANDMARKS order
    extremities = Landmarks(HUMAN_LANDMARKS, ext.indices[order])
    return TemplateLandmarks(lm, extremities, _extremity_embedding(ext, order))


@dataclasses.dataclass(frozen=True, eq=False)
class LandmarkDetection:
    """Detected landmarks with how sure the detector is.

    Attributes:
        landmarks: HUMAN_LANDMARKS on the shape (refined to the template's definitions when a
            template was given).
        extremities: the labelled extremities before refinement (same names).
        up, front: (3,) the body's directions found on the way (unit vectors).
        confidence: 0..1, the weakest of ``parts`` (higher is surer).
        parts: "extremities" (how clearly five limb ends stand out), "front" (how well the feet
            agree on it), "hands" and "feet" (how far apart their limbs are, left to right).
    """

    landmarks: Landmarks
    extremities: Landmarks
    up: np.ndarray
    front: np.ndarray
    confidence: float
    parts: dict[str, float]

    def to_dict(self) -> dict:
        return {
            "landmarks": self.landmarks.to_json()["landmarks"],
            "extremities": self.extremities.to_json()["landmarks"],
            "up": self.up.tolist(),
            "front": self.front.tolist(),
            "confidence": self.confidence,
            "parts": self.parts,
        }


def body_front(points: np.ndarray, ext: Extremities, labels: dict) -> tuple[np.ndarray, np.ndarray, float]:
    """(up, front, agreement) of a body from its labelled extremities (step 3).

    agreement is the cosine between the two feet's directions (1: parallel).
    """
    head = points[ext.indices[labels["head"]]]
    tips = points[ext.indices[labels["feet"]]]
    up = head - tips.mean(axis=0)
    up /= np.linalg.norm(up)
    dirs = []
    for f in labels["feet"]:
        region = ext.distances[:, f] < 0.12 * labels["height"]  # the foot, up to the ankle
        d = points[ext.indices[f]] - points[region].mean(axis=0)
        d -= (d @ up) * up
        dirs.append(d / max(np.linalg.norm(d), 1e-12))
    front = dirs[0] + dirs[1]
    front /= max(np.linalg.norm(front), 1e-12)
    return up, front, float(dirs[0] @ dirs[1])


def _sides(points: np.ndarray, ext: Extremities, pair: list[int], left: np.ndarray, height: float, ring: tuple[float, float]) -> tuple[int, int, float]:
    """(right, left) of two limbs and their separation along ``left`` (share of the height)."""
    centres = []
    for i in pair:
        d = ext.distances[:, i]
        sel = (d > ring[0] * height) & (d < ring[1] * height)
        centres.append(points[sel].mean(axis=0) if sel.any() else points[ext.indices[i]])
    offset = float((centres[0] - centres[1]) @ left)
    right, lft = (pair[1], pair[0]) if offset > 0 else (pair[0], pair[1])
    return right, lft, abs(offset) / height


def detect_landmarks(
    shape,
    solver,
    template: TemplateLandmarks | None = None,
    config: DetectorConfig = DetectorConfig(),
    front=None,
) -> LandmarkDetection:
    """Head top, hands and feet of a human ``shape`` (see module doc); raises LandmarkError when unsure.

    Args:
        shape: the mesh or cloud (``points`` (N, 3), metres).
        solver: its :class:`~fusereg.geodesics.HeatGeodesicSolver`.
        template: refines the landmarks to the template's definitions (see
            :func:`template_landmarks`); without it, the extremities are the landmarks.
        front: (3,) the direction the body faces, when known (e.g. towards a depth camera);
            default: from the feet.
    """
    from scipy.spatial import cKDTree

    name = getattr(shape, "name", "shape")
    points = np.asarray(shape.points, dtype=np.float64)
    ext = find_extremities(points, solver, config)
    labels = _label(ext)
    up, toe_front, agreement = body_front(points, ext, labels)
    if front is not None:
        front = np.asarray(front, dtype=np.float64)
        front = front - (front @ up) * up
        front /= np.linalg.norm(front)
    else:
        front = toe_front
    left = np.cross(up, front)
    height = labels["height"]
    rh, lh, hand_sep = _sides(points, ext, labels["hands"], left, height, config.ring)
    rf, lf, foot_sep = _sides(points, ext, labels["feet"], left, height, config.ring)
    if max(hand_sep, foot_sep) < config.min_side_separation:
        raise LandmarkError(f"{name}: cannot tell left from right (hands and feet line up front to back); {_HOW_TO}")
    parts = {
        "extremities": float(np.clip(1.0 - ext.ambiguity, 0, 1)),
        "front": 1.0 if front is not toe_front else float(np.clip(agreement, 0, 1)),
        "hands": float(np.clip(hand_sep / 0.1, 0, 1)),
        "feet": float(np.clip(foot_sep / 0.1, 0, 1)),
    }
    order = [labels["head"], rh, rf, lf, lh]  # HUMAN_LANDMARKS order
    raw = Landmarks(HUMAN_LANDMARKS, ext.indices[order])
    if template is not None:
        emb = _extremity_embedding(ext, order)
        _, refined = cKDTree(emb).query(template.embedding[template.landmarks.indices])
        # The head top stays the extremity: around it the other distances barely change, so the
        # match would wander on a ring round the tip instead of following the definition.
        refined[0] = raw.indices[0]
        found = Landmarks(HUMAN_LANDMARKS, np.asarray(refined))
    else:
        found = raw
    if len(np.unique(found.indices)) != 5:
        raise LandmarkError(f"{name}: two detected landmarks fall on the same point; {_HOW_TO}")
    confidence = float(min(parts.values()))
    log.info("%s: landmarks detected (confidence %.2f: %s)", name, confidence, ", ".join(f"{k} {v:.2f}" for k, v in parts.items()))
    return LandmarkDetection(found, raw, up, front, confidence, parts)
