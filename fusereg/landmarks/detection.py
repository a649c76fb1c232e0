"""Automatic human landmarks (head top, hands, feet) from geodesics, chosen among hypotheses.

1. **Extremities** (candidates). ``d0`` is the geodesic distance from the point nearest the
   centroid. Its local maxima over the surface's own graph (mesh edges, or the cloud's filtered
   local triangulation) are ranked by *persistence*: how far ``d0`` falls from a maximum before
   its region meets a higher one. A limb end stands tens of centimetres above its saddle (the
   head above the neck), a bump of noise along the back of a limb millimetres. The most
   persistent are kept, each at least ``suppression`` x max(d0) from a more persistent one (a
   toe and its heel are one extremity); maxima dropped only for being close (a hand clasping
   the other is close through the contact) fill the places left, up to ``candidates``, and with
   fewer than five the next, weaker maxima are taken (a hand resting on a hip joins it on a
   cloud, and its elbow or the bump it makes is what is left). So an elbow, a knee or a touching
   hand is kept for the labelling and the fit to judge instead of the detector guessing.
2. **Labellings** (hypotheses). A *group* names one candidate the head, two the hands and two
   the feet (with eight candidates: 1680 groups); each group has four ways to put right and
   left. They are scored in FUSE's own terms:

   a. the 5 x 5 matrix of geodesic distances among the five, divided by its mean, against the
      template's (cheap and pose-invariant: it prunes to the ``classes`` best groups);
   b. the sliced Wasserstein distance between the shape's GFE under the labelling and the
      template's GFE (area-uniform samples of both, fixed projections): the distribution the
      flows will have to carry onto each other.

   A left-right symmetric body's GFE does not change when both sides are swapped together (a
   mirror), so (b) tells a group's two *pairs* apart, {right as labelled, the mirror} against
   {only the hands swapped, only the feet swapped}, and groups from each other (head/hand
   swaps by a wide margin), but not a labelling from its mirror.
3. **Right from left** (extrinsic: only the body's directions can decide a mirror). Up runs from
   the feet to the head. Front is where the toes point (each foot's tip from its middle, across
   the shin), bent knees adding their forward bulge; or the direction given. Each hand's (foot's)
   limb root is found on the path of steepest descent of the distance to the head from its tip,
   at a fixed share of the way (shoulder: 57 %, hip: 47 %, measured on Anny's template), so it
   stays on the limb's own side when hands or ankles cross or touch. A pair's *side score* is
   the cosine between (labelled right root - left root) and the body's right, front x up
   (up x front is the left), scaled down when the roots barely separate: > 0 agrees.
4. **Refinement.** Landmarks are defined by a template (FAUST's hand landmark is a fingertip on
   one side and the wrist on the other), not by extremities: each hand and foot is moved to the
   scan point whose distances to the scan's extremities best match the template landmark's
   distances to the template's extremities (the head top stays the extremity, where the match
   is ill-conditioned). The embedding itself is best built on the extremities of both shapes,
   whose definitions agree by construction (:attr:`LandmarkDetection.extremities` and
   :attr:`TemplateLandmarks.extremities`).

**A missing extremity.** A one-view scan may hide a hand or a foot (behind the body, or lost at
grazing angles). With only four extremities (``min_extremities`` 4), a labelling names the head
and three of the four limb ends and leaves one out; the matrix and the sliced Wasserstein
distance compare the four with the template's same four (their own normalization), a pair with
a missing member has no side score, and the landmarks are four: the embedding is built on those
four on both shapes, and the fitted model supplies the fifth.

**Doubt.** Every hypothesis gets a cost in tolerances: ``(its distance / the best's - 1) /
class_tolerance``, plus ``|side score| / side_tolerance`` for each pair it puts against the
evidence of step 3. The cheapest labelling is chosen; a runner-up under 1 lies within the
margins, and a registration must then decide between them by its fits
(:mod:`fusereg.jobs.register`); ``hypothesis=k`` picks the k-th cheapest. The detection's
confidence is the runner-up's cost, capped at 1.
"""

from __future__ import annotations

import dataclasses
import itertools
import logging

import numpy as np

from fusereg.errors import ConfigError, LandmarkError
from fusereg.geometry.differential import unit
from fusereg.landmarks.format import HUMAN_LANDMARKS, Landmarks
from fusereg.tolerances import TINY

__all__ = [
    "DetectorConfig",
    "Extremities",
    "Labelling",
    "LandmarkDetection",
    "TemplateLandmarks",
    "BodyFrame",
    "body_frame",
    "find_extremities",
    "detect_landmarks",
    "template_landmarks",
    "sliced_wasserstein",
]

log = logging.getLogger(__name__)

_HOW_TO = (
    'pass the landmarks by hand: a JSON file {"landmarks": {"head_top": INDEX or [x, y, z], "right_hand": ..., '
    '"right_foot": ..., "left_foot": ..., "left_hand": ...}} (see fusereg.landmarks.format), or pick them with '
    "`fusereg landmarks pick SCAN`"
)

# Labelling order (HUMAN_LANDMARKS): head, right hand, right foot, left foot, left hand.
_HEAD, _RH, _RF, _LF, _LH = range(5)
# Shares of the way from a hand (foot) to the head at which its limb's root lies (Anny's
# template: shoulder joint 0.60, hip joint 0.52; a little below, where the limb is a clean tube).
_ARM_ROOT, _LEG_ROOT = 0.57, 0.47
# With fewer than five candidates, maxima down to this persistence (share of the largest centre
# distance) are taken too; below it is noise along a limb.
_WEAKEST = 0.01


@dataclasses.dataclass(frozen=True)
class DetectorConfig:
    """Settings of the landmark detector (see module doc).

    Attributes:
        suppression: a candidate closer than this share of the largest centre distance to a more
            persistent one is the same extremity (unless places are left, step 1).
        neighbors: k of the k-nearest-neighbour graph used for the maxima when the geodesic
            solver has no triangles of its own.
        candidates: how many extremities to collect (5 to 10); the labelling chooses five.
        min_extremities: with fewer than five extremities but at least this many (4 or 5),
            the labellings leave a hand or a foot out (module doc); fewer is refused.
        min_persistence: a maximum must stand this share of the largest centre distance above
            its saddle to be a candidate (noise along a limb stands millimetres).
        classes: groups (head, hands, feet) whose sliced Wasserstein distances are computed,
            after pruning by the distance matrix.
        samples, projections: area-uniform samples of each shape and random directions of the
            sliced Wasserstein distance (seeded: the same for every labelling).
        class_tolerance: a labelling whose distance exceeds the best one's by less than this
            share is within the margin (step 2).
        side_tolerance: a side score below this decides right from left within the margin
            (step 3).
    """

    suppression: float = 0.25
    neighbors: int = 12
    candidates: int = 8
    min_extremities: int = 4
    min_persistence: float = 0.03
    classes: int = 12
    samples: int = 2000
    projections: int = 256
    class_tolerance: float = 0.1
    side_tolerance: float = 0.5

    def __post_init__(self):
        if not 0 < self.suppression < 1:
            raise ConfigError(f"detector.suppression must lie in (0, 1), got {self.suppression}")
        if self.neighbors < 1 or not 5 <= self.candidates <= 10:
            raise ConfigError(f"detector: neighbors >= 1 and 5 <= candidates <= 10 are required, got {self.neighbors}, {self.candidates}")
        if self.min_extremities not in (4, 5):
            raise ConfigError(f"detector.min_extremities must be 4 or 5, got {self.min_extremities}")
        if not 0 <= self.min_persistence < 1:
            raise ConfigError(f"detector.min_persistence must lie in [0, 1), got {self.min_persistence}")
        if self.classes < 1 or self.samples < 10 or self.projections < 1:
            raise ConfigError("detector: classes >= 1, samples >= 10 and projections >= 1 are required")
        for name in ("class_tolerance", "side_tolerance"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"detector.{name} must be > 0, got {getattr(self, name)}")


# -- step 1: extremities ------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, eq=False)
class Extremities:
    """Geodesic extremities of a shape (candidates, step 1).

    Attributes:
        indices: (K,) point indices: the five most persistent farthest from the centre first,
            then the others by persistence.
        center: index of the centre point.
        center_distance: (K,) geodesic distance of each from the centre (shape units).
        persistence: (K,) how far the centre distance falls from each before its region meets a
            higher maximum (shape units; the farthest point: its whole distance).
        distances: (N, K) geodesic distances from each extremity to every point.
    """

    indices: np.ndarray
    center: int
    center_distance: np.ndarray
    persistence: np.ndarray
    distances: np.ndarray

    @property
    def ambiguity(self) -> float:
        """Persistence of the most persistent 6th or later candidate over the 5th's (0: five
        clear limb ends)."""
        if len(self.indices) < 6:
            return 0.0
        return float(self.persistence[5:].max() / max(self.persistence[:5].min(), TINY))


def _adjacency(points: np.ndarray, solver, k: int):
    """The surface graph as CSR (indptr, indices): the solver's triangles' edges, else k
    nearest neighbours."""
    import scipy.sparse as sp

    faces = getattr(solver, "faces", None)
    if faces is not None:
        f = np.asarray(faces, dtype=np.int64)
        edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    else:
        from scipy.spatial import cKDTree

        _, nn = cKDTree(points).query(points, k=min(k + 1, len(points)))
        edges = np.column_stack([np.repeat(np.arange(len(points)), nn.shape[1] - 1), nn[:, 1:].ravel()])
    n = len(points)
    graph = sp.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n)).tocsr()
    graph = (graph + graph.T).tocsr()
    return graph.indptr, graph.indices


def _persistent_maxima(values: np.ndarray, graph) -> tuple[np.ndarray, np.ndarray]:
    """(maxima, persistence) of ``values`` over a graph, most persistent first (0-dimensional
    persistence of the superlevel sets, by union-find: where two regions meet, the one with the
    lower maximum dies)."""
    indptr, nbrs = graph
    n = len(values)
    parent = np.full(n, -1, dtype=np.int64)  # -1: not yet in the superlevel set
    peak: dict[int, int] = {}  # root -> its maximum
    persistence: dict[int, float] = {}

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = int(parent[i])
        return i

    for v in np.argsort(-values, kind="stable").tolist():
        roots = {root(int(u)) for u in nbrs[indptr[v] : indptr[v + 1]] if parent[u] >= 0}
        if not roots:
            parent[v] = v
            peak[v] = v
            continue
        elder = max(roots, key=lambda r: values[peak[r]])
        parent[v] = elder
        for r in roots - {elder}:
            persistence[peak[r]] = float(values[peak[r]] - values[v])
            parent[r] = elder
    for r in {root(i) for i in range(n)}:
        persistence[peak[r]] = float(values[peak[r]])
    maxima = np.array(sorted(persistence, key=lambda i: -persistence[i]), dtype=np.int64)
    return maxima, np.array([persistence[i] for i in maxima.tolist()])


def find_extremities(points: np.ndarray, solver, config: DetectorConfig = DetectorConfig(), graph=None) -> Extremities:
    """The geodesic extremities of a shape (step 1 of the module doc); raises LandmarkError with
    fewer than ``config.min_extremities``. ``graph``: the surface graph, when the caller has built it."""
    points = np.asarray(points, dtype=np.float64)
    graph = graph if graph is not None else _adjacency(points, solver, config.neighbors)
    center = int(np.argmin(np.linalg.norm(points - points.mean(axis=0), axis=1)))
    d0 = solver.distance(center)
    maxima, pers = _persistent_maxima(d0, graph)
    keep = pers >= config.min_persistence * d0.max()
    radius = config.suppression * d0.max()
    taken, tp, dist, near = [], [], [], []
    for c, p in zip(maxima[keep].tolist(), pers[keep].tolist()):
        if any(d[c] < radius for d in dist):
            near.append((c, p))
            continue
        taken.append(c)
        tp.append(p)
        dist.append(solver.distance(c))
        if len(taken) == config.candidates:
            break
    for c, p in near[: config.candidates - len(taken)]:
        taken.append(c)
        tp.append(p)
        dist.append(solver.distance(c))
    # Fewer than five: a limb end lost in a contact may still leave the next, weaker maximum
    # (an elbow, a bump where the hand rests), for the labelling and the fit to judge.
    weak = [(c, p) for c, p in zip(maxima[~keep].tolist(), pers[~keep].tolist()) if p >= _WEAKEST * d0.max()]
    for c, p in weak:
        if len(taken) >= 5:
            break
        if any(d[c] < radius for d in dist):
            continue
        taken.append(c)
        tp.append(p)
        dist.append(solver.distance(c))
    if len(taken) < config.min_extremities:
        raise LandmarkError(f"found {len(taken)} geodesic extremities, a body has 5 (head, hands, feet); {_HOW_TO}")
    taken, tp, dist = np.array(taken), np.array(tp), np.stack(dist, axis=1)
    first = min(5, len(taken))
    order = sorted(range(first), key=lambda i: -d0[taken[i]]) + list(range(first, len(taken)))
    return Extremities(taken[order], center, d0[taken[order]], tp[order], dist[:, order])


# -- the template -------------------------------------------------------------------------------


def _normalized_pairs(distances: np.ndarray, indices: np.ndarray) -> np.ndarray:
    """(L, L) symmetric distances among ``indices`` (columns of ``distances``), over their mean."""
    d = distances[indices]
    d = 0.5 * (d + d.T)
    return d / d[np.triu_indices(len(indices), 1)].mean()


def _extremity_embedding(distances: np.ndarray, indices: np.ndarray) -> np.ndarray:
    """(N, L) the GFE on L extremities (five, or four): distances over their mean pairwise distance."""
    pair = distances[indices]
    return distances / (0.5 * (pair + pair.T))[np.triu_indices(len(indices), 1)].mean()


def _directions(dim: int, n: int, seed: int = 0) -> np.ndarray:
    p = np.random.default_rng(seed).normal(size=(dim, n))
    return p / np.linalg.norm(p, axis=0)


def sliced_wasserstein(x: np.ndarray, sorted_y: np.ndarray, directions: np.ndarray) -> float:
    """Sliced 2-Wasserstein distance between ``x`` (n, D), n equal samples, and a distribution
    given by n samples projected onto ``directions`` (D, P) and sorted per column (n, P)."""
    xs = np.sort(x @ directions, axis=0)
    return float(np.sqrt(np.mean((xs - sorted_y) ** 2)))


@dataclasses.dataclass(frozen=True, eq=False)
class TemplateLandmarks:
    """What the detector needs of a template.

    Attributes:
        landmarks: its landmarks (HUMAN_LANDMARKS).
        extremities: its geodesic extremities, named after the landmark nearest each.
        embedding: (M, 5) normalized distances to those extremities (HUMAN_LANDMARKS order).
        pairs: (5, 5) normalized distances among its extremities (step 2a).
        projected: (samples, projections) its embedding at area-uniform samples projected onto
            :attr:`directions`, sorted per column (step 2b).
        directions: (5, projections) the sliced Wasserstein directions.
        sampled: (samples, 5) its embedding at those samples (for labellings of four).
    """

    landmarks: Landmarks
    extremities: Landmarks
    embedding: np.ndarray
    pairs: np.ndarray
    projected: np.ndarray
    directions: np.ndarray
    sampled: np.ndarray | None = None

    def projected_without(self, missing: int) -> tuple[np.ndarray, np.ndarray]:
        """(sorted projections (samples, P), directions (4, P)) of the embedding on the four
        extremities other than ``missing``, normalized by their own mean pairwise distance."""
        keep = [i for i in range(5) if i != missing]
        scale = self.pairs[np.ix_(keep, keep)][np.triu_indices(4, 1)].mean()
        directions = _directions(4, self.directions.shape[1])
        return np.sort(self.sampled[:, keep] / scale @ directions, axis=0), directions


def template_landmarks(shape, landmarks: Landmarks, solver, config: DetectorConfig = DetectorConfig()) -> TemplateLandmarks:
    """Prepare a template: detect its extremities and label them from its known landmarks."""
    lm = landmarks.reorder(HUMAN_LANDMARKS)
    ext = find_extremities(shape.points, solver, config)
    # Each true landmark names the extremity nearest to it geodesically.
    near = np.argmin(ext.distances[lm.indices], axis=1)
    if len(set(near.tolist())) != 5:
        raise LandmarkError(f"{shape.name}: the template's landmarks do not sit on five distinct extremities ({near.tolist()})")
    dist = ext.distances[:, near]
    embedding = _extremity_embedding(dist, ext.indices[near])
    directions = _directions(5, config.projections)
    samples = shape.sample(config.samples, np.random.default_rng(0))
    sampled = samples.interpolate(embedding)
    projected = np.sort(sampled @ directions, axis=0)
    pairs = _normalized_pairs(dist, ext.indices[near])
    return TemplateLandmarks(lm, Landmarks(HUMAN_LANDMARKS, ext.indices[near]), embedding, pairs, projected, directions, sampled)


# -- step 3: the body's directions --------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class BodyFrame:
    """A body's directions from its labelled extremities (step 3).

    Attributes:
        up: (3,) unit, from the feet towards the head.
        front: (3,) unit, the way the body faces (perpendicular to up).
        hands, feet: side scores in [-1, 1]: the cosine between (labelled right root - left
            root) and the body's right (front x up), scaled down when the roots are closer
            than a tenth of the height; > 0: the labelled sides agree with the body.
        toe_agreement: cosine between the two feet's directions (1: parallel).
        front_how: "toes" or "given".
    """

    up: np.ndarray
    front: np.ndarray
    hands: float
    feet: float
    toe_agreement: float
    front_how: str

    @property
    def right(self) -> np.ndarray:
        """(3,) unit, the body's right."""
        return np.cross(self.front, self.up)


def _descent(d: np.ndarray, start: int, graph, limit: int = 100_000) -> np.ndarray:
    """Point indices along the steepest descent of ``d`` from ``start`` over the graph."""
    indptr, nbrs = graph
    path = [int(start)]
    for _ in range(limit):
        v = path[-1]
        nb = nbrs[indptr[v] : indptr[v + 1]]
        if not len(nb):
            break
        u = int(nb[np.argmin(d[nb])])
        if d[u] >= d[v]:
            break
        path.append(u)
    return np.array(path)


def _root(points: np.ndarray, d_head: np.ndarray, tip: int, share: float, graph) -> np.ndarray:
    """(3,) the limb's root: the mean of the points at ``share`` +- 0.03 of the way from ``tip``
    to the head along the descent of the head's distance."""
    path = _descent(d_head, tip, graph)
    length = d_head[tip]
    done = 1.0 - d_head[path] / max(length, TINY)
    sel = np.abs(done - share) < 0.03
    return points[path[sel]].mean(axis=0) if sel.any() else points[path[np.argmin(np.abs(done - share))]]


def _band(points: np.ndarray, d: np.ndarray, share: float, length: float, fallback: np.ndarray) -> np.ndarray:
    sel = np.abs(d - share * length) < 0.02 * length
    return points[sel].mean(axis=0) if sel.any() else fallback


def body_frame(points: np.ndarray, distances: np.ndarray, tips: np.ndarray, graph, front=None) -> BodyFrame:
    """The body's frame and side scores (step 3) under one labelling.

    Args:
        points: (N, 3) the shape's points.
        distances: (N, 5) geodesic distances from the five labelled extremities, HUMAN_LANDMARKS
            order (head, right hand, right foot, left foot, left hand).
        tips: (5,) their point indices; -1 for a hand or foot the labelling leaves out (its
            pair then has side score 0, no evidence either way).
        graph: the surface graph (CSR indptr, indices) the descents follow.
        front: optional (3,) the way the body faces, when known (e.g. towards a depth camera).
    """
    feet = [f for f in (_RF, _LF) if tips[f] >= 0]
    up = unit(points[tips[_HEAD]] - points[tips[feet]].mean(axis=0))
    across = lambda v: v - (v @ up) * up
    cues, toe_dirs = [], []
    for f in feet:
        d, length = distances[:, f], distances[tips[_HEAD], f]
        foot = points[d < 0.07 * length].mean(axis=0)
        ankle = _band(points, d, 0.12, length, foot)
        shin = unit(_band(points, d, 0.22, length, ankle) - ankle)
        toe = points[tips[f]] - foot
        toe = unit(toe - (toe @ shin) * shin)
        toe_dirs.append(unit(across(toe)))
        cues.append(toe)
        # A bent knee bulges forward of the line from the hip to the ankle.
        hip, knee = _band(points, d, _LEG_ROOT, length, ankle), _band(points, d, 0.30, length, ankle)
        axis = unit(hip - ankle)
        bulge = knee - 0.5 * (hip + ankle)
        bulge -= (bulge @ axis) * axis
        bend = float(np.linalg.norm(bulge) / max(np.linalg.norm(hip - ankle), TINY))
        if bend > 0.05:
            cues.append(min(1.0, bend / 0.2) * unit(bulge))
    if front is not None:
        front_v, how = unit(across(np.asarray(front, dtype=np.float64))), "given"
    else:
        front_v, how = unit(across(np.sum(cues, axis=0))), "toes"
    right = np.cross(front_v, up)
    height = float(distances[tips[_HEAD], feet].mean())
    d_head = distances[:, _HEAD]
    scores = []
    for r, l, share in ((_RH, _LH, _ARM_ROOT), (_RF, _LF, _LEG_ROOT)):
        if tips[r] < 0 or tips[l] < 0:
            scores.append(0.0)
            continue
        offset = across(_root(points, d_head, tips[r], share, graph) - _root(points, d_head, tips[l], share, graph))
        separation = min(1.0, float(np.linalg.norm(offset)) / (0.1 * height))
        scores.append(float(unit(offset) @ right) * separation)
    # One foot gives one toe: the front is half as sure.
    agreement = float(toe_dirs[0] @ toe_dirs[1]) if len(toe_dirs) == 2 else 0.5
    return BodyFrame(up, front_v, scores[0], scores[1], agreement, how)


# -- step 2: labellings -------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Labelling:
    """One way to name five extremities (a hypothesis).

    Attributes:
        order: (5,) positions in :attr:`Extremities.indices` named head, right hand, right
            foot, left foot, left hand (HUMAN_LANDMARKS order).
        matrix: L1 gap between its group's normalized distance matrix and the template's
            (lower: closer; the smallest of the group's four).
        distance: sliced Wasserstein distance of its GFE to the template's (lower: closer).
        hands, feet: its side scores (:class:`BodyFrame`; > 0: its sides agree with the body).
        cost: doubt in tolerances (module doc): 0 for the best; under 1, within the margins.
    """

    order: tuple[int, ...]
    matrix: float
    distance: float
    hands: float
    feet: float
    cost: float

    def to_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else round(float(v), 5)) for k, v in dataclasses.asdict(self).items()}


def _groups(k: int) -> np.ndarray:
    """(G, 5) every (head, hand, foot, foot, hand) choice of k candidates up to the sides: the
    first hand and foot are the lower-numbered of their pairs."""
    out = []
    for five in itertools.combinations(range(k), 5):
        for head in five:
            rest = [c for c in five if c != head]
            for hands in itertools.combinations(rest, 2):
                feet = [c for c in rest if c not in hands]
                out.append((head, hands[0], feet[0], feet[1], hands[1]))
    return np.array(out, dtype=np.int64)


def _variants(group) -> list[tuple[int, ...]]:
    """A group's four labellings: as given, feet swapped, hands swapped, both (the mirror)."""
    h, a, f, g, b = group
    return [(h, a, f, g, b), (h, a, g, f, b), (h, b, f, g, a), (h, b, g, f, a)]


def _matrix_gaps(D: np.ndarray, labellings: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """(H,) L1 gaps of each labelling's normalized 5 x 5 matrix to ``reference`` (upper triangle)."""
    iu = np.triu_indices(5, 1)
    sub = D[labellings[:, iu[0]], labellings[:, iu[1]]]  # (H, 10)
    sub = sub / sub.mean(axis=1, keepdims=True)
    return np.abs(sub - reference[iu]).sum(axis=1)


def _priced(variants, distances, frame: BodyFrame, best: float, config: DetectorConfig, matrix: float) -> list[Labelling]:
    """The four labellings of a group with their costs. ``variants[k]`` puts the hands (feet) as
    the group does unless k is 2 or 3 (1 or 3); the frame scored the group as given."""
    out = []
    for k, (order, dist) in enumerate(zip(variants, distances)):
        hands = frame.hands if k in (0, 1) else -frame.hands
        feet = frame.feet if k in (0, 2) else -frame.feet
        cost = (dist / max(best, TINY) - 1.0) / config.class_tolerance if best > 0 else 0.0
        cost += (max(0.0, -hands) + max(0.0, -feet)) / config.side_tolerance
        out.append(Labelling(tuple(int(c) for c in order), matrix, dist, hands, feet, cost))
    return out


def _score(points, ext: Extremities, template: TemplateLandmarks, samples, graph, config: DetectorConfig, front) -> list[Labelling]:
    """Every labelling of the ``classes`` best groups with its cost (module doc), cheapest first."""
    D = ext.distances[ext.indices]
    D = 0.5 * (D + D.T)
    groups = _groups(len(ext.indices))
    every = np.array([v for g in groups.tolist() for v in _variants(g)], dtype=np.int64)
    gaps = _matrix_gaps(D, every, template.pairs).reshape(len(groups), 4).min(axis=1)
    best_groups = np.argsort(gaps, kind="stable")[: config.classes]
    field = samples.interpolate(ext.distances)  # (n, K) the candidates' distances at the samples
    iu = np.triu_indices(5, 1)

    def distance(order) -> float:
        o = list(order)
        return sliced_wasserstein(field[:, o] / D[np.ix_(o, o)][iu].mean(), template.projected, template.directions)

    scored = []
    for g in best_groups.tolist():
        variants = _variants(groups[g].tolist())
        # A mirror leaves the GFE of a symmetric body as it is: one distance per pair.
        as_given, swapped = distance(variants[0]), distance(variants[1])
        scored.append((g, variants, [as_given, swapped, swapped, as_given]))
    best = min(min(d) for _, _, d in scored)
    out = []
    for g, variants, dists in scored:
        group = list(variants[0])
        frame = body_frame(points, ext.distances[:, group], ext.indices[group], graph, front)
        out += _priced(variants, dists, frame, best, config, float(gaps[g]))
    return _distinct(sorted(out, key=lambda h: h.cost), D < config.suppression * ext.center_distance.max())


def _labelled(ext: Extremities, order) -> tuple[np.ndarray, np.ndarray]:
    """(distances (N, 5), tips (5,)) of a labelling in HUMAN_LANDMARKS order; a label left out
    (-1 in ``order``) has tip -1 and zero distances."""
    order = np.asarray(order, dtype=np.int64)
    tips = np.where(order >= 0, ext.indices[np.maximum(order, 0)], -1)
    distances = np.where(order >= 0, ext.distances[:, np.maximum(order, 0)], 0.0)
    return distances, tips


def _score_four(points, ext: Extremities, template: TemplateLandmarks, samples, graph, config: DetectorConfig, front) -> list[Labelling]:
    """Every labelling of four extremities (head and three of the limb ends; module doc) with
    its cost, cheapest first; ``order`` holds -1 for the label left out."""
    D = ext.distances[ext.indices]
    D = 0.5 * (D + D.T)
    field = samples.interpolate(ext.distances)
    iu = np.triu_indices(4, 1)
    targets = {m: template.projected_without(m) for m in (_RH, _RF, _LF, _LH)}
    scored = []
    for head in range(4):
        rest = [c for c in range(4) if c != head]
        for missing in (_RH, _RF, _LF, _LH):
            labels = [i for i in (_RH, _RF, _LF, _LH) if i != missing]
            for perm in itertools.permutations(rest):
                order = [-1] * 5
                order[_HEAD] = head
                for label, c in zip(labels, perm):
                    order[label] = c
                o = [order[i] for i in range(5) if i != missing]  # the four, in label order
                sub = D[np.ix_(o, o)]
                keep = [i for i in range(5) if i != missing]
                ref = template.pairs[np.ix_(keep, keep)]
                matrix = float(np.abs(sub[iu] / sub[iu].mean() - ref[iu] / ref[iu].mean()).sum())
                scored.append((matrix, tuple(order), missing, o))
    scored.sort(key=lambda t: t[0])
    scored = scored[: 4 * config.classes]
    dists = []
    for _, _, missing, o in scored:
        target, directions = targets[missing]
        dists.append(sliced_wasserstein(field[:, o] / D[np.ix_(o, o)][iu].mean(), target, directions))
    best = min(dists)
    out = []
    for (matrix, order, _, _), dist in zip(scored, dists):
        distances, tips = _labelled(ext, order)
        frame = body_frame(points, distances, tips, graph, front)
        cost = (dist / max(best, TINY) - 1.0) / config.class_tolerance if best > 0 else 0.0
        cost += (max(0.0, -frame.hands) + max(0.0, -frame.feet)) / config.side_tolerance
        out.append(Labelling(order, matrix, dist, frame.hands, frame.feet, cost))
    return _distinct(sorted(out, key=lambda h: h.cost), D < config.suppression * ext.center_distance.max())


def _distinct(hyps: list[Labelling], near: np.ndarray) -> list[Labelling]:
    """``hyps`` without those that only put a candidate near one of a cheaper labelling's in
    its place (a thumb for a fingertip, a heel for a toe: the same labelling, not a rival).
    ``near`` (K, K): candidates within the suppression radius of each other."""
    kept: list[Labelling] = []
    for h in hyps:
        same = False
        for k in kept:
            swapped_in = set(h.order) - set(k.order)
            if swapped_in and all(a == b or (a >= 0 and b >= 0 and near[a, b] and a in swapped_in) for a, b in zip(h.order, k.order)):
                same = True
                break
        if not same:
            kept.append(h)
    return kept


def _rules_group(ext: Extremities) -> tuple[int, ...]:
    """Head, hands and feet among the five most persistent, by their distances (no template):
    the head has the smallest sum of distances to the others, the hands are the two nearest it."""
    D = ext.distances[ext.indices[:5]][:, :5]
    D = 0.5 * (D + D.T)
    head = int(np.argmin(D.sum(axis=1)))
    rest = [i for i in range(5) if i != head]
    hands = sorted(sorted(rest, key=lambda i: D[head, i])[:2])
    feet = sorted(i for i in rest if i not in hands)
    return (head, hands[0], feet[0], feet[1], hands[1])


# -- detection ----------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, eq=False)
class LandmarkDetection:
    """Detected landmarks with how sure the detector is.

    Attributes:
        landmarks: HUMAN_LANDMARKS on the shape, or four of them when only four extremities
            stood out (module doc), refined to the template's definitions when a
            template was given).
        extremities: the labelled extremities before refinement (same names).
        up, front: (3,) the body's directions (unit vectors; :class:`BodyFrame`).
        confidence: 0..1, the runner-up hypothesis's cost over the chosen one's, capped at 1
            (higher is surer; under 1, a registration decides between them by their fits).
        parts: margins of the chosen labelling, each capped at 1: "labelling" (the cheapest
            hypothesis naming other candidates head, hands or feet, or swapping one pair's
            sides), "sides" (its mirror), "front" (the feet's agreement on it; 1 when given).
        hypotheses: the labellings scored, cheapest first (:class:`Labelling`).
        chosen: which of them the landmarks follow (0 unless asked for another).
        candidates: (K,) the candidate extremities' point indices.
    """

    landmarks: Landmarks
    extremities: Landmarks
    up: np.ndarray
    front: np.ndarray
    confidence: float
    parts: dict[str, float]
    hypotheses: tuple[Labelling, ...] = ()
    chosen: int = 0
    candidates: np.ndarray | None = None

    @property
    def alternatives(self) -> int:
        """How many other hypotheses lie within the margins (cost under the chosen one's + 1)."""
        base = self.hypotheses[self.chosen].cost if self.hypotheses else 0.0
        return sum(1 for k, h in enumerate(self.hypotheses) if k != self.chosen and h.cost < base + 1.0)

    def to_dict(self) -> dict:
        return {
            "landmarks": self.landmarks.to_json()["landmarks"],
            "extremities": self.extremities.to_json()["landmarks"],
            "up": self.up.tolist(),
            "front": self.front.tolist(),
            "confidence": self.confidence,
            "parts": self.parts,
            "chosen": self.chosen,
            "alternatives": self.alternatives,
            "hypotheses": [h.to_dict() for h in self.hypotheses[:8]],
            "candidates": [] if self.candidates is None else self.candidates.tolist(),
        }


def detect_landmarks(
    shape,
    solver,
    template: TemplateLandmarks | None = None,
    config: DetectorConfig = DetectorConfig(),
    front=None,
    hypothesis: int = 0,
) -> LandmarkDetection:
    """Head top, hands and feet of a human ``shape`` (see module doc); raises LandmarkError when
    fewer than five extremities stand out.

    Args:
        shape: the mesh or cloud (``points`` (N, 3), metres).
        solver: its :class:`~fusereg.geodesics.HeatGeodesicSolver`.
        template: scores the labellings against the template's GFE and refines the landmarks to
            its definitions (see :func:`template_landmarks`); without it the five most
            persistent extremities are named by their distances, only their sides are
            hypotheses, and the landmarks are the extremities.
        front: (3,) the direction the body faces, when known (e.g. towards a depth camera);
            default: from the toes and knees.
        hypothesis: follow the k-th cheapest labelling instead of the best (0).
    """
    from scipy.spatial import cKDTree

    name = getattr(shape, "name", "shape")
    points = np.asarray(shape.points, dtype=np.float64)
    graph = _adjacency(points, solver, config.neighbors)
    ext = find_extremities(points, solver, config, graph)
    four = len(ext.indices) < 5
    if four and template is None:
        raise LandmarkError(f"{name}: found 4 geodesic extremities, a body has 5 (head, hands, feet), and four are labelled only against a template; {_HOW_TO}")
    if template is not None:
        samples = shape.sample(config.samples, np.random.default_rng(0))
        score = _score_four if four else _score
        hyps = score(points, ext, template, samples, graph, config, front)
    else:
        group = list(_rules_group(ext))
        frame = body_frame(points, ext.distances[:, group], ext.indices[group], graph, front)
        hyps = sorted(_priced(_variants(group), [0.0] * 4, frame, 0.0, config, 0.0), key=lambda h: h.cost)
    if not 0 <= hypothesis < len(hyps):
        raise ConfigError(f"{name}: hypothesis {hypothesis} asked for; {len(hyps)} labellings were scored")
    pick = hyps[hypothesis]
    order = list(pick.order)
    distances, tips = _labelled(ext, order)
    frame = body_frame(points, distances, tips, graph, front)
    mirror_order = tuple(pick.order[i] for i in (_HEAD, _LH, _LF, _RF, _RH))
    others = [h for k, h in enumerate(hyps) if k != hypothesis]
    margin = lambda hs: float(np.clip(min((h.cost for h in hs), default=pick.cost + 1.0) - pick.cost, 0, 1))
    parts = {
        "labelling": margin([h for h in others if h.order != mirror_order]),
        "sides": margin([h for h in others if h.order == mirror_order]),
        "front": 1.0 if front is not None else float(np.clip(frame.toe_agreement, 0, 1)),
    }
    present = [i for i in range(5) if order[i] >= 0]
    names = tuple(HUMAN_LANDMARKS[i] for i in present)
    raw = Landmarks(names, tips[present])
    if template is not None:
        used = [order[i] for i in present]
        emb = _extremity_embedding(ext.distances[:, used], ext.indices[used])
        # The template's embedding on the same extremities, in their own normalization.
        ref = template.embedding[template.landmarks.indices[present]][:, present]
        ref = ref / template.pairs[np.ix_(present, present)][np.triu_indices(len(present), 1)].mean()
        _, refined = cKDTree(emb).query(ref)
        # The head top stays the extremity: around it the other distances barely change, so the
        # match would wander on a ring round the tip instead of following the definition.
        refined[0] = raw.indices[0]
        # Two definitions landing on one point (a short or foreshortened limb on a one-view
        # scan): those landmarks stay their extremities, which are distinct.
        values, counts = np.unique(refined, return_counts=True)
        clash = np.isin(refined, values[counts > 1])
        refined[clash] = raw.indices[clash]
        found = Landmarks(names, np.asarray(refined))
    else:
        found = raw
    if len(np.unique(found.indices)) != len(names):
        raise LandmarkError(f"{name}: two detected landmarks fall on the same point; {_HOW_TO}")
    confidence = margin(others)
    log.info(
        "%s: landmarks detected from %d candidates (confidence %.2f: %s)%s",
        name,
        len(ext.indices),
        confidence,
        ", ".join(f"{k} {v:.2f}" for k, v in parts.items()),
        f"; {', '.join(n for n in HUMAN_LANDMARKS if n not in names)} left out (not found)" if four else "",
    )
    return LandmarkDetection(found, raw, frame.up, frame.front, confidence, parts, tuple(hyps), hypothesis, ext.indices.copy())
