"""Is a volume map plausible? Checks that need no truth, so a wrong map is reported as one.

A map between two solids that is right, however noisy, keeps each neighbourhood's orientation:
the best linear fit from a source vertex's k nearest vertices to their matches has a positive
determinant almost everywhere. A map whose landmarks were mislabelled on one side (hands
swapped, or a mirrored labelling) turns large parts of the body inside out, and the embedding
cannot tell: the GFE of a near-symmetric body barely changes when its sides are swapped, and a
FUSE map always lands inside the target's distribution. Measured on the generated volume
dataset (fusereg bench volumes --generate, 6 Anny bodies, 30 maps each): right maps reverse
5-10 % of the neighbourhoods (FUSE; nearest neighbour on the embedding 9-18 %), maps with one
volume's hands swapped 40-45 % (4 pairs, either matcher), a mirror map all of them. Second,
each source landmark must land near the target's landmark of the same name (a flow that failed
to carry them would not).

:func:`judge_volume_map` returns a :class:`MapVerdict`; ``fusereg match-volumes`` writes it to
summary.json and report.md and exits with code 3 when it is not plausible.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from fusereg.errors import ConfigError
from fusereg.tolerances import TINY

__all__ = ["VerdictConfig", "MapVerdict", "orientation_flips", "judge_volume_map"]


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
    """

    max_flipped: float = 0.25
    max_landmark_error: float = 0.10
    neighbours: int = 32
    samples: int = 2000
    seed: int = 0

    def __post_init__(self):
        if not 0 < self.max_flipped < 1:
            raise ConfigError(f"verdict.max_flipped must lie in (0, 1), got {self.max_flipped}")
        if not self.max_landmark_error > 0:
            raise ConfigError(f"verdict.max_landmark_error must be > 0, got {self.max_landmark_error}")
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
    """

    plausible: bool
    flipped_share: float
    landmark_errors: dict[str, float]
    reasons: tuple[str, ...]

    def to_dict(self) -> dict:
        return {
            "status": "ok" if self.plausible else "failed",
            "reasons": list(self.reasons),
            "flipped_share": round(self.flipped_share, 4),
            "landmark_errors": {k: round(v, 4) for k, v in self.landmark_errors.items()},
        }


def orientation_flips(source_points: np.ndarray, mapped_points: np.ndarray, neighbours: int = 32, samples: int = 2000, seed: int = 0) -> float:
    """Share of source neighbourhoods (``neighbours`` nearest points round ``samples`` points
    drawn with ``seed``) whose least-squares linear map onto their matches ``mapped_points``
    (N, 3), the image of each source point) has a negative determinant. For solids: a surface's
    flat neighbourhoods have no 3-D orientation of their own."""
    from scipy.spatial import cKDTree

    src = np.asarray(source_points, dtype=np.float64)
    dst = np.asarray(mapped_points, dtype=np.float64)
    rng = np.random.default_rng(seed)
    ids = rng.choice(len(src), min(samples, len(src)), replace=False)
    _, nb = cKDTree(src).query(src[ids], k=min(neighbours, len(src)))
    x = src[nb] - src[nb].mean(axis=1, keepdims=True)
    y = dst[nb] - dst[nb].mean(axis=1, keepdims=True)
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
        extent = extent or max_pairwise_distance(target.vertices)
        tgt = target_landmarks.reorder(source_landmarks.names)
        for name, s, t in zip(source_landmarks.names, source_landmarks.indices, tgt.indices):
            errors[name] = float(np.linalg.norm(mapped[s] - target.vertices[t]) / extent)
        far = {k: v for k, v in errors.items() if v > config.max_landmark_error}
        if far:
            listed = ", ".join(f"{k} {v:.0%}" for k, v in far.items())
            reasons.append(
                f"source landmarks land far from the target's of the same name ({listed} of the target's extent; "
                f"the limit is {config.max_landmark_error:.0%}): the flows did not carry them"
            )
    return MapVerdict(not reasons, flipped, errors, tuple(reasons))
