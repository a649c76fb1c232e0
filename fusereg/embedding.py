"""The Geodesic Feature Embedding (GFE): per-point geodesic distances to landmarks, normalized.

A point p of a shape with landmarks l_1..l_L maps to ``g(p) = (d(p, l_1), ..., d(p, l_L)) / s`` where
d is the heat-method geodesic distance and s a per-shape scale chosen by the normalization:

- ``"landmarks"`` (default): s = mean geodesic distance between pairs of landmarks. It comes free
  with the L distance fields (no extra solve, no N x N matrix), is unchanged by pose (an isometry)
  and ignores everything but the landmarks, so holes or clutter far from them do not move it.
- ``"max"``: s = largest entry of the distance fields, i.e. the farthest any point lies from a
  landmark, which on a body approximates the geodesic diameter the paper divides by.
- ``"none"``: s = 1 (raw distances in the shape's units).

The same normalization must be used for every shape that is compared; it is stored with each
embedding and each trained flow.

Orientation channel (``orientation_weight`` > 0, an extension of the paper's GFE): distances to
five extremities barely tell the front of a torso from its back, so nearest neighbours flip
between them. With u, r, l the unit directions towards the head and the two hands (minus the
gradients of their distance fields) and n the outward normal, the extra coordinate

    o(p) = w * n . (u x (r - l)) / 2        in [-w, w]

is about +w on the front and -w on the back. It is intrinsic given a consistent outward
orientation (fusereg orients closed meshes by their signed volume, other shapes away from their
centroid) and costs no further solves. Set the weight to 0 for the paper's pure GFE. Inside a
volume (:class:`~fusereg.volume.tetmesh.TetMesh`), n is the direction away from the nearest
boundary (minus the gradient of the depth below; the surface's own normal on the boundary).

Depth channel (volumes only, ``depth_weight`` > 0, also beyond the paper): distances to five
extremities cannot tell a point under the skin from one deep inside the torso at the same
distances; the depth below the boundary, ``w_d * depth(p) / s`` (s the GFE's scale, so it is as
pose-invariant as the GFE), can. It costs one more solve (heat from the whole boundary).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np

from fusereg.errors import ConfigError
from fusereg.geodesics import HeatGeodesicSolver
from fusereg.landmarks.format import Landmarks

__all__ = ["EmbeddingSpec", "GeodesicEmbedding", "compute_gfe", "spec_for", "NORMALIZATIONS"]


def _scale_landmarks(dist: np.ndarray, idx: np.ndarray) -> float:
    sub = dist[idx]  # (L, L): distance from landmark j (column) at landmark i (row)
    sym = 0.5 * (sub + sub.T)  # the heat method is not exactly symmetric
    iu = np.triu_indices(len(idx), k=1)
    return float(sym[iu].mean())


NORMALIZATIONS: dict[str, Callable[[np.ndarray, np.ndarray], float]] = {
    "landmarks": _scale_landmarks,
    "max": lambda dist, idx: float(dist.max()),
    "none": lambda dist, idx: 1.0,
}


@dataclasses.dataclass(frozen=True)
class EmbeddingSpec:
    """How a GFE is computed; identical specs give comparable embeddings.

    Attributes:
        landmarks: landmark names, in embedding-dimension order.
        normalization: one of ``NORMALIZATIONS`` (see module doc).
        t_coef: heat-method diffusion time coefficient.
        cloud_normal_angle: on point clouds with normals, neighbours whose normals differ by
            more than this (degrees) are not joined by the geodesic solver (180: off); see
            :class:`~fusereg.geodesics.HeatGeodesicSolver`.
        orientation_weight: weight w of the front/back orientation channel (0: pure GFE).
        orientation_landmarks: the (up, right, left) landmarks that define it.
        depth_weight: weight w_d of the depth channel on volumes (0: off; surfaces have none).
    """

    landmarks: tuple[str, ...] = ("head_top", "right_hand", "right_foot", "left_foot", "left_hand")
    normalization: str = "landmarks"
    t_coef: float = 1.0
    cloud_normal_angle: float = 90.0
    orientation_weight: float = 0.2
    orientation_landmarks: tuple[str, str, str] = ("head_top", "right_hand", "left_hand")
    depth_weight: float = 1.0

    def __post_init__(self):
        object.__setattr__(self, "landmarks", tuple(self.landmarks))
        if self.normalization not in NORMALIZATIONS:
            raise ConfigError(f"normalization {self.normalization!r} unknown; allowed: {sorted(NORMALIZATIONS)}")
        if len(self.landmarks) == 0 or (self.normalization == "landmarks" and len(self.landmarks) < 2):
            raise ConfigError("the GFE needs at least 2 landmarks with normalization 'landmarks' (1 otherwise)")
        if not self.t_coef > 0:
            raise ConfigError(f"t_coef must be > 0, got {self.t_coef}")
        if not 0 < self.cloud_normal_angle <= 180:
            raise ConfigError(f"cloud_normal_angle must lie in (0, 180] degrees, got {self.cloud_normal_angle}")
        object.__setattr__(self, "orientation_landmarks", tuple(self.orientation_landmarks))
        if self.depth_weight < 0:
            raise ConfigError(f"depth_weight must be >= 0, got {self.depth_weight}")
        if self.orientation_weight < 0:
            raise ConfigError(f"orientation_weight must be >= 0, got {self.orientation_weight}")
        if self.orientation_weight > 0:
            missing = [n for n in self.orientation_landmarks if n not in self.landmarks]
            if len(self.orientation_landmarks) != 3 or missing:
                raise ConfigError(
                    f"orientation_landmarks must name 3 of the landmarks {list(self.landmarks)}; got {list(self.orientation_landmarks)}"
                )

    def solver(self, shape) -> HeatGeodesicSolver:
        """The heat-method solver these settings call for on ``shape`` (shared with the other steps
        of this process that ask for the same, see :func:`fusereg.geodesics.shared_solver`)."""
        from fusereg.geodesics import shared_solver

        return shared_solver(shape, self.t_coef, cloud_normal_angle=self.cloud_normal_angle)

    @property
    def dim(self) -> int:
        """Embedding dimension on a surface: one per landmark, plus the orientation channel when enabled."""
        return len(self.landmarks) + (self.orientation_weight > 0)

    @property
    def volume_dim(self) -> int:
        """Embedding dimension on a volume: :attr:`dim`, plus the depth channel when enabled."""
        return self.dim + (self.depth_weight > 0)

    def to_dict(self) -> dict:
        return {
            "landmarks": list(self.landmarks),
            "normalization": self.normalization,
            "t_coef": self.t_coef,
            "cloud_normal_angle": self.cloud_normal_angle,
            "orientation_weight": self.orientation_weight,
            "orientation_landmarks": list(self.orientation_landmarks),
            "depth_weight": self.depth_weight,
        }

    @classmethod
    def from_dict(cls, d: dict) -> EmbeddingSpec:
        from fusereg.config import build_dataclass

        return build_dataclass(cls, d, "embedding")


@dataclasses.dataclass(frozen=True, eq=False)
class GeodesicEmbedding:
    """A shape's GFE at its points.

    Attributes:
        values: (N, spec.dim or spec.volume_dim) normalized geodesic distances (dimensionless), then the
            orientation channel and (volumes) the depth channel when enabled.
        scale: s, in the shape's units: raw distance = values * scale.
        spec: how it was computed.
    """

    values: np.ndarray
    scale: float
    spec: EmbeddingSpec

    def at(self, samples) -> np.ndarray:
        """(n, L) GFE at :class:`~fusereg.shapes.SurfaceSamples` (barycentric blend on meshes)."""
        return samples.interpolate(self.values)


#: The orientation channel's landmarks when a hand is missing: the feet span the body's width too.
_FEET_ORIENTATION = ("head_top", "right_foot", "left_foot")


def spec_for(spec: EmbeddingSpec, names) -> EmbeddingSpec:
    """``spec`` on the landmarks among ``names`` (in the spec's order), when some of its own are
    missing (a one-view scan's hidden hand or foot): the orientation channel takes the head and
    the feet when a hand is missing, and is off when neither pair is whole. ``spec`` itself when
    every landmark is there."""
    have = [n for n in spec.landmarks if n in names]
    if len(have) == len(spec.landmarks):
        return spec
    if len(have) < 2:
        raise ConfigError(f"the GFE needs at least 2 of its landmarks {list(spec.landmarks)}; have {list(names)}")
    orientation, weight = spec.orientation_landmarks, spec.orientation_weight
    if not set(orientation) <= set(have):
        orientation = _FEET_ORIENTATION if set(_FEET_ORIENTATION) <= set(have) else orientation
        weight = weight if set(orientation) <= set(have) else 0.0
    return dataclasses.replace(spec, landmarks=tuple(have), orientation_landmarks=orientation, orientation_weight=weight)


def compute_gfe(
    shape,
    landmarks: Landmarks,
    spec: EmbeddingSpec | None = None,
    solver: HeatGeodesicSolver | None = None,
) -> GeodesicEmbedding:
    """The GFE of ``shape`` (N points) from its landmarks: one heat factorization, L solves."""
    if spec is None:
        # The orientation channel needs its (up, right, left) landmarks; without them, pure GFE.
        has_orientation = set(EmbeddingSpec.orientation_landmarks) <= set(landmarks.names)
        spec = EmbeddingSpec(landmarks.names, orientation_weight=EmbeddingSpec.orientation_weight if has_orientation else 0.0)
    lm = landmarks.reorder(spec.landmarks).check(len(shape.points), getattr(shape, "name", "shape"))
    solver = solver or spec.solver(shape)
    dist = solver.distances(lm.indices)
    scale = NORMALIZATIONS[spec.normalization](dist, lm.indices)
    if not scale > 0:
        raise ConfigError(f"{getattr(shape, 'name', 'shape')}: GFE scale is {scale}; are the landmarks distinct?")
    values = dist / scale
    # A volume (tets) has a depth below its boundary: the depth channel, and the outward
    # direction the orientation channel needs inside.
    depth = solver.boundary_depth() if hasattr(shape, "tets") else None
    if spec.orientation_weight > 0:
        up, right, left = (dist[:, spec.landmarks.index(n)] for n in spec.orientation_landmarks)
        values = np.column_stack([values, spec.orientation_weight * orientation_channel(shape, up, right, left, depth)])
    if depth is not None and spec.depth_weight > 0:
        values = np.column_stack([values, spec.depth_weight * depth / scale])
    return GeodesicEmbedding(values.astype(np.float64), scale, spec)


def orientation_channel(shape, d_up: np.ndarray, d_right: np.ndarray, d_left: np.ndarray, depth: np.ndarray | None = None) -> np.ndarray:
    """(N,) n . (u x (r - l)) / 2 from three distance fields (see module doc); in [-1, 1].
    ``depth`` (N,): on a volume, the depth below its boundary, whose descent gives n inside."""
    from fusereg.geometry.differential import field_gradients, outward_normals, unit, volume_outward

    grads = field_gradients(shape, np.column_stack([d_up, d_right, d_left]))  # (N, 3, 3)
    u, r, l = (unit(-grads[:, k]) for k in range(3))
    n = outward_normals(shape) if depth is None else volume_outward(shape, depth)
    return 0.5 * np.einsum("ij,ij->i", n, np.cross(u, r - l))
