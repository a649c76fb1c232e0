"""How noisy a capture is: local surface residuals, surface thickness and isolated points.

The registration scales its distance limits by these figures, so they read a few millimetres on
a clean scan and grow with what real sensors add: time-of-flight noise (residual), misaligned
cameras or a drifting fusion (thickness) and flying pixels (isolated share).

The residual and the thickness are measured around a seeded subsample of the points:
    plane residual
        RMS distance of the neighbours within ``plane_radius`` to their least-squares plane.
        Curvature adds to it (at 2 cm, about 0.2 mm on a ball of radius 30 cm, 1 mm on one of
        5 cm); on real sensors noise dominates.
    thickness
        the 90th minus the 10th percentile of the signed offsets, along the local normal, of the
        neighbours in a cylinder about it (radius ``thickness_radius``, half-height
        ``thickness_depth``; a cylinder rather than a ball, so that a far layer counts as much as
        a near one), from their least-squares quadric height field. The normal is the plane's
        above (or the given one). With oriented normals given, neighbours facing against the
        sample's (cosine below ``facing``) are left out: they lie on another part of the body
        that touches or nears this one (a thigh under the belly, fingers side by side), not on
        a second copy of this surface, whose normals agree. The quadric takes out curvature (a
        plane would read a 5 cm limb as ~5 mm thick) but not a second layer: two copies of a surface d apart read 1-1.3 d (the
        quadric tilts towards the layer with more points), up to ``thickness_depth``. Residuals
        are scaled by sqrt(n / (n - 6)) for the quadric's six coefficients, so that Gaussian
        noise of sigma reads about 2.56 sigma however dense the cloud.
    isolated share
        the share of all points whose ``isolation_k``-th nearest neighbour is farther than
        ``isolation_factor`` times the median of that distance over the cloud: flying pixels and
        stray points, away from any surface as dense as the scan.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from scipy.spatial import cKDTree

from fusereg.errors import ConfigError, ShapeError
from fusereg.shapes import TriangleMesh, blend

__all__ = ["CaptureNoise", "capture_noise", "surface_noise"]

#: Fewest neighbours (the point itself included) for a plane or quadric fit to count: well above
#: the quadric's 6 coefficients, which would otherwise fit the noise away.
MIN_NEIGHBOURS = 12

#: Neighbourhood balls hold at most about this many times ``max_neighbours`` points on average;
#: denser clouds are thinned (a seeded uniform subset) before the neighbours are gathered.
NEIGHBOUR_BUDGET = 4


@dataclasses.dataclass(frozen=True)
class CaptureNoise:
    """Noise figures of one capture (lower = cleaner for every length and share).

    Attributes:
        plane_rms_median: median over the samples of the RMS distance of the neighbours within
            ``plane_radius`` to their least-squares plane (m).
        plane_rms_p90: 90th percentile of the same (m).
        thickness_median: median over the samples of the p90 - p10 spread of the neighbours'
            offsets along the normal from their quadric (m).
        thickness_p90: 90th percentile of the same (m).
        isolated_share: share of all points that are isolated (module doc), in [0, 1].
        spacing: median distance from a point to its nearest neighbour (m), for scale.
        n_points: points in the cloud.
        n_samples: samples with at least :data:`MIN_NEIGHBOURS` neighbours within
            ``plane_radius`` (those the medians are over).
    """

    plane_rms_median: float
    plane_rms_p90: float
    thickness_median: float
    thickness_p90: float
    isolated_share: float
    spacing: float
    n_points: int
    n_samples: int

    def __str__(self) -> str:
        mm = 1e3
        return (
            f"plane rms {self.plane_rms_median * mm:.2f} mm (p90 {self.plane_rms_p90 * mm:.2f}), "
            f"thickness {self.thickness_median * mm:.1f} mm (p90 {self.thickness_p90 * mm:.1f}), "
            f"isolated {100 * self.isolated_share:.2f} %, spacing {self.spacing * mm:.1f} mm, "
            f"{self.n_points} points, {self.n_samples} samples"
        )


def _check(points, normals) -> tuple[np.ndarray, np.ndarray | None]:
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) < MIN_NEIGHBOURS:
        raise ShapeError(f"points: expected shape (N, 3) with N >= {MIN_NEIGHBOURS}, got {points.shape}")
    if not np.isfinite(points).all():
        raise ShapeError("points: non-finite coordinates")
    if normals is not None:
        normals = np.asarray(normals, dtype=np.float64)
        if normals.shape != points.shape:
            raise ShapeError(f"normals: expected shape {points.shape}, got {normals.shape}")
        length = np.linalg.norm(normals, axis=1, keepdims=True)
        normals = np.divide(normals, length, out=np.zeros_like(normals), where=length > 0)
    return points, normals


def _check_settings(integers: dict, lengths: dict) -> None:
    for name, value in {**integers, **lengths}.items():
        if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) or not math.isfinite(value) or value <= 0:
            raise ConfigError(f"capture_noise: {name} must be a positive number, got {value!r}")
    for name, value in integers.items():
        if int(value) != value:
            raise ConfigError(f"capture_noise: {name} must be an integer, got {value!r}")


def _plane_fits(owner: np.ndarray, offsets: np.ndarray, n_samples: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Least-squares planes of the neighbour ``offsets`` (P, 3) of samples ``owner`` (P,).

    Returns (S,) neighbour counts, (S,) RMS distances to the plane (m) and (S, 3) unit normals."""
    count = np.bincount(owner, minlength=n_samples).astype(np.float64)
    safe = np.maximum(count, 1.0)
    mean = np.stack([np.bincount(owner, offsets[:, i], n_samples) for i in range(3)], axis=1) / safe[:, None]
    second = np.empty((n_samples, 3, 3))
    for i in range(3):
        for j in range(i, 3):
            second[:, i, j] = second[:, j, i] = np.bincount(owner, offsets[:, i] * offsets[:, j], n_samples) / safe
    cov = second - mean[:, :, None] * mean[:, None, :]
    eigenvalues, eigenvectors = np.linalg.eigh(cov)  # ascending: column 0 is the normal
    return count, np.sqrt(np.maximum(eigenvalues[:, 0], 0.0)), eigenvectors[:, :, 0]


def _padded(owner: np.ndarray, values: np.ndarray, n_samples: int, cap: int, rng) -> tuple[np.ndarray, np.ndarray]:
    """Rows (S, K, ...) of ``values`` (P, ...) grouped by ``owner`` (P,), at most ``cap`` per
    sample (a seeded random subset, so that every layer keeps its share), and the (S, K) 0/1
    weights of the filled entries."""
    order = np.lexsort((rng.random(len(owner)), owner))
    owner, values = owner[order], values[order]
    start = np.searchsorted(owner, np.arange(n_samples))
    rank = np.arange(len(owner)) - start[owner]
    keep = rank < cap
    width = max(int(rank[keep].max()) + 1 if keep.any() else 1, 1)
    rows = np.zeros((n_samples, width, *values.shape[1:]))
    weight = np.zeros((n_samples, width))
    rows[owner[keep], rank[keep]] = values[keep]
    weight[owner[keep], rank[keep]] = 1.0
    return rows, weight


def _frames(normals: np.ndarray) -> np.ndarray:
    """(S, 3, 3) rows: two unit tangents and the unit ``normals`` (S, 3)."""
    helper = np.where(np.abs(normals[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    t1 = np.cross(normals, helper)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    return np.stack([t1, np.cross(normals, t1), normals], axis=1)


def _quadric_residuals(local: np.ndarray, weight: np.ndarray) -> np.ndarray:
    """(S, K) heights of the neighbours ``local`` (S, K, 3) (tangent, tangent, normal) above the
    weighted least-squares quadric h = a x^2 + b xy + c y^2 + d x + e y + f."""
    x, y, h = local[..., 0], local[..., 1], local[..., 2]
    design = np.stack([x * x, x * y, y * y, x, y, np.ones_like(x)], axis=-1)  # (S, K, 6)
    wd = design * weight[..., None]
    gram = np.einsum("ska,skb->sab", wd, design)
    # A whisker of ridge keeps near-collinear neighbourhoods (a scan line, a thin rim) solvable.
    gram += 1e-12 * np.eye(6)
    rhs = np.einsum("ska,sk->sa", wd, h)
    coef = np.linalg.solve(gram, rhs[..., None])[..., 0]
    # The fit takes 6 degrees of freedom out of the n heights: scale the residuals back up so that
    # a sparse neighbourhood does not read thinner than a dense one.
    n = weight.sum(axis=1, keepdims=True)
    return (h - np.einsum("ska,sa->sk", design, coef)) * np.sqrt(n / np.maximum(n - 6, 1))


def _masked_spread(values: np.ndarray, weight: np.ndarray) -> np.ndarray:
    """(S,) 90th minus 10th percentile (linear interpolation) of each row's weighted entries."""
    n = weight.sum(axis=1).astype(np.int64)
    ordered = np.sort(np.where(weight > 0, values, np.inf), axis=1)
    rows = np.arange(len(values))

    def percentile(q: float) -> np.ndarray:
        pos = q * (n - 1)
        lo = np.floor(pos).astype(np.int64)
        hi = np.minimum(lo + 1, n - 1)
        frac = pos - lo
        return ordered[rows, lo] * (1 - frac) + ordered[rows, hi] * frac

    return percentile(0.9) - percentile(0.1)


def _isolated_share(tree: cKDTree, points: np.ndarray, k: int, factor: float) -> tuple[float, float]:
    """(share of isolated points, median nearest-neighbour spacing in m)."""
    k = min(k, len(points) - 1)
    dist, _ = tree.query(points, k=k + 1)
    kth = dist[:, k]
    spacing = float(np.median(dist[:, 1]))
    return float(np.mean(kth > factor * np.median(kth))), spacing


def _thinned(points: np.ndarray, tree: cKDTree, centres: np.ndarray, reach: float, budget: int, rng) -> tuple[np.ndarray, cKDTree]:
    """The indices of the points the neighbourhoods are drawn from, and their tree: all of
    ``points``, or a seeded uniform subset where the balls of radius ``reach`` about ``centres``
    would hold more than ``budget`` points on average (a very dense cloud: the figures need no
    more)."""
    mean = float(np.mean(tree.query_ball_point(centres, reach, return_length=True)))
    if mean <= budget:
        return np.arange(len(points)), tree
    subset = np.flatnonzero(rng.random(len(points)) < budget / mean)
    return subset, cKDTree(points[subset])


def _percentile(values: np.ndarray, q: float) -> float:
    return float(np.percentile(values, q)) if len(values) else float("nan")


def capture_noise(
    points,
    normals=None,
    *,
    n_samples: int = 2000,
    plane_radius: float = 0.02,
    thickness_radius: float = 0.02,
    thickness_depth: float = 0.04,
    max_neighbours: int = 192,
    isolation_k: int = 8,
    isolation_factor: float = 3.0,
    facing: float = 0.5,
    seed: int = 0,
) -> CaptureNoise:
    """Noise figures of a captured point cloud (module doc); deterministic under ``seed``.

    Args:
        points: (N, 3) the capture, in metres.
        normals: optional (N, 3) normals, oriented consistently (outward); where given
            (non-zero) the sample's normal is the axis of its thickness cylinder, otherwise its
            neighbours' least-squares plane's normal, and neighbours facing against it are left
            out of the thickness (``facing``).
        n_samples: points sampled (without replacement, seeded) to measure around.
        plane_radius: neighbourhood radius of the plane residual and the normal (m).
        thickness_radius: radius of the thickness cylinder about the normal (m).
        thickness_depth: half-height of the thickness cylinder along the normal (m): the largest
            thickness that can be read.
        max_neighbours: at most this many neighbours in a thickness cylinder (a seeded random
            subset beyond; caps the cost on dense clouds).
        isolation_k: the neighbour whose distance tells an isolated point.
        isolation_factor: a point is isolated when that distance exceeds this times its median.
        facing: with normals, a neighbour whose normal's cosine to the sample's is below this
            is on another surface and left out of the thickness (-1 keeps all). 0.5 (60
            degrees): a clean squatting body's calves on its thighs read 21 mm, not 29 at 0,
            while a virtual multi-camera cloud's layers keep 96 % of their spread.
        seed: seeds the subsample.

    Returns:
        a :class:`CaptureNoise`. Samples with fewer than :data:`MIN_NEIGHBOURS` neighbours (in
        the plane ball, or in the cylinder for the thickness) are left out of the statistics
        (NaN figures when none has enough).

    Raises ShapeError for a malformed cloud, ConfigError for bad settings.
    """
    points, normals = _check(points, normals)
    _check_settings(
        {"n_samples": n_samples, "max_neighbours": max_neighbours, "isolation_k": isolation_k},
        {
            "plane_radius": plane_radius,
            "thickness_radius": thickness_radius,
            "thickness_depth": thickness_depth,
            "isolation_factor": isolation_factor,
        },
    )
    if isinstance(facing, bool) or not isinstance(facing, (int, float, np.integer, np.floating)) or not -1.0 <= facing <= 1.0:
        raise ConfigError(f"capture_noise: facing must be a cosine in [-1, 1], got {facing!r}")
    tree = cKDTree(points)
    isolated, spacing = _isolated_share(tree, points, int(isolation_k), float(isolation_factor))

    rng = np.random.default_rng(seed)
    sample = np.sort(rng.choice(len(points), size=min(int(n_samples), len(points)), replace=False))
    reach = max(plane_radius, math.hypot(thickness_radius, thickness_depth))
    subset, tree = _thinned(points, tree, points[sample], reach, NEIGHBOUR_BUDGET * int(max_neighbours), rng)
    lists = tree.query_ball_point(points[sample], reach, return_sorted=False)
    lengths = np.fromiter((len(x) for x in lists), dtype=np.int64, count=len(lists))
    owner = np.repeat(np.arange(len(sample)), lengths)
    neighbour = subset[np.concatenate(lists).astype(np.int64)]
    offsets = points[neighbour] - points[sample][owner]

    near = np.einsum("pd,pd->p", offsets, offsets) <= plane_radius**2
    count, rms, axis = _plane_fits(owner[near], offsets[near], len(sample))
    enough = count >= MIN_NEIGHBOURS
    if normals is not None:
        given = np.linalg.norm(normals[sample], axis=1) > 0.5
        axis[given] = normals[sample][given]

    local = np.einsum("pab,pb->pa", _frames(axis)[owner], offsets)
    in_cylinder = enough[owner] & (np.hypot(local[:, 0], local[:, 1]) <= thickness_radius) & (np.abs(local[:, 2]) <= thickness_depth)
    if normals is not None:
        own = normals[sample][owner]
        given = (np.linalg.norm(own, axis=1) > 0.5) & (np.linalg.norm(normals[neighbour], axis=1) > 0.5)
        in_cylinder &= ~given | (np.einsum("pd,pd->p", own, normals[neighbour]) >= facing)
    rows, weight = _padded(owner[in_cylinder], local[in_cylinder], len(sample), int(max_neighbours), rng)
    fit = weight.sum(axis=1) >= MIN_NEIGHBOURS
    thickness = _masked_spread(_quadric_residuals(rows[fit], weight[fit]), weight[fit])
    rms = rms[enough]

    return CaptureNoise(
        plane_rms_median=_percentile(rms, 50),
        plane_rms_p90=_percentile(rms, 90),
        thickness_median=_percentile(thickness, 50),
        thickness_p90=_percentile(thickness, 90),
        isolated_share=isolated,
        spacing=spacing,
        n_points=len(points),
        n_samples=int(enough.sum()),
    )


def surface_noise(surface, normals=None, *, mesh_samples: int = 30000, seed: int = 0, **settings) -> CaptureNoise:
    """:func:`capture_noise` of a scan as the pipeline holds it, a cloud or a mesh.

    A cloud is measured at its points. A mesh is measured at ``mesh_samples`` area-uniform
    points (seeded), its ``normals`` (per vertex, outward) blended there: a body model's or an
    artist's vertices crowd where the detail is (face, ears, fingers), and measured at the
    vertices that detail would read as a thick surface (20-40 mm on clean Anny meshes).
    ``settings`` go to :func:`capture_noise`."""
    if not isinstance(surface, TriangleMesh):
        return capture_noise(surface.points, normals, seed=seed, **settings)
    samples = surface.sample(int(mesh_samples), np.random.default_rng(seed))
    at = None
    if normals is not None:
        at = blend(np.asarray(normals, dtype=np.float64), samples.vertex_ids, samples.weights)
    return capture_noise(samples.points, at, seed=seed, **settings)
