"""Scan -> template benchmark on virtual scans with exact ground truth.

Every shape of a dataset (meshes sharing the template's connectivity, e.g. FAUST registrations)
is scanned by :func:`fusereg.scan.scanner.scan_mesh` in each profile (seeded), then run through the
scan stages exactly as ``pipelines/scan_to_template.yaml`` does: cleanup, automatic landmarks,
geodesic embedding, the scan's flow (the template's is trained once), and the map onto the
template's surface by FUSE and by nearest neighbour on the same embedding, and each of them
refined on the scan's and the template's eigenfunctions (methods ``<start>_<refiner>``, e.g.
``fuse_zoomout_gfe``; :func:`fusereg.correspondence.template.refine_template_map`).

Truth: a scan hit (triangle, barycentric) on shape k is the same (triangle, barycentric) on the
template. The scan's flow fine-tunes the template's (``finetune_steps``). A cleaned point takes the truth of the raw hit nearest to it (cleanup moves points by
less than its voxel size). Errors: Euclidean distance from each scan point's template point to
its true template point, over the template's largest pairwise distance (as in ``bench match``);
the share within 5 cm is in metres. Landmarks: distance from each detected landmark to the true
one (the scanned shape's landmark vertex); left/right is right when each detected hand and foot
is nearer its own side's true landmark than the other side's. A scan whose landmarks cannot be
detected counts as wrong for both landmark figures and is left out of the error means (the count
is reported).

A one-view profile (the depth camera) scans each shape from each of ``angles``: the camera's
azimuth from the body's front (0: facing it, 45, 90: its left side), the front being the
template's from its feet (:func:`fusereg.scan.scanner.landmark_front`; the dataset's shapes
share its frame). Summary keys: ``scanner_<method>_eucl``
for the body scanner and ``depth<angle>_<method>_eucl`` (``depth0_fuse_eucl``, ``depth45_knn_eucl``,
...) for the depth camera, with ``<tag>_fuse_over_knn`` ratios and ``<tag>_landmarks_failed``;
``<method>_pass_share``: the share of maps passing the truth-free verdict
(:func:`fusereg.correspondence.verdict.judge_map`), which each scan's record carries per method.
"""

from __future__ import annotations

import dataclasses
import logging
import statistics
import time

import numpy as np

from fusereg.correspondence.maps import TRANSPORTS, needs_flows
from fusereg.correspondence.metrics import max_pairwise_distance
from fusereg.correspondence.refine import REFINERS, split_method
from fusereg.correspondence.verdict import judge_map
from fusereg.correspondence.template import match_to_template, refine_template_map
from fusereg.dataset import Dataset
from fusereg.embedding import compute_gfe
from fusereg.errors import ConfigError, FuseregError
from fusereg.fuse import FuseConfig
from fusereg.landmarks.detection import DetectorConfig, detect_landmarks, template_landmarks
from fusereg.landmarks.format import load_landmarks
from fusereg.progress import progress
from fusereg.scan.cleanup import CleanupConfig, clean_point_cloud

__all__ = ["ScanBenchOptions", "run_scan_benchmark", "format_scan_table"]

log = logging.getLogger(__name__)

_SIDES = ((1, 4), (4, 1), (2, 3), (3, 2))  # (landmark, its mirror) in HUMAN_LANDMARKS order

#: The scan -> template methods: the transports (fuse, knn), then each refined by each refiner.
METHODS = (*TRANSPORTS, *(f"{m}_{r}" for m in TRANSPORTS for r in REFINERS))


@dataclasses.dataclass(frozen=True)
class ScanBenchOptions:
    """What the scan benchmark runs.

    Attributes:
        profiles: scanner profiles (see fusereg.scan.scanner.PROFILES).
        seed: scan seed (shape i is scanned with seed + i).
        methods: some of :data:`METHODS` ("fuse", "knn", "fuse_zoomout_gfe", ...).
        max_shapes: use the first N shapes only (0: all).
        large_scan: also time one raw scan of about 100k points (floor and outliers on) from
            cleanup to correspondence.
        finetune_steps: the scan's flow fine-tunes the template's for this many steps at
            ``finetune_lr`` (as ``pipelines/scan_to_template.yaml`` does); 0 trains it afresh with
            the config's training settings.
        finetune_lr: learning rate of the fine-tuning.
        angles: camera azimuths (degrees from the body's front) of the one-view profiles.
    """

    profiles: tuple[str, ...] = ("body_scanner", "depth_camera")
    seed: int = 0
    methods: tuple[str, ...] = METHODS
    max_shapes: int = 0
    large_scan: bool = True
    finetune_steps: int = 500
    finetune_lr: float = 1e-3
    angles: tuple[float, ...] = (0.0, 45.0, 90.0)

    def __post_init__(self):
        from fusereg.scan.scanner import PROFILES

        bad = [p for p in self.profiles if p not in PROFILES]
        if bad or not self.profiles:
            raise ConfigError(f"profiles {bad or '()'}; allowed: {', '.join(PROFILES)}")
        if not set(self.methods) <= set(METHODS) or not self.methods:
            raise ConfigError(f"methods {list(self.methods)}; allowed: {', '.join(METHODS)}")
        if self.finetune_steps < 0 or not self.finetune_lr > 0:
            raise ConfigError("finetune_steps must be >= 0 and finetune_lr > 0")
        if not self.angles or not all(np.isfinite(a) for a in self.angles):
            raise ConfigError(f"angles must be one or more finite azimuths in degrees, got {self.angles!r}")

    def views(self) -> list[tuple[str, float | None]]:
        """(profile, camera azimuth or None) of every scan of a shape."""
        from fusereg.scan.scanner import PROFILES

        return [(p, a) for p in self.profiles for a in (self.angles if PROFILES[p].n_views == 1 else (None,))]


def profile_tag(profile: str, angle: float | None) -> str:
    """Summary key prefix of a profile seen from ``angle``: scanner, depth0, depth45, ..."""
    base = {"body_scanner": "scanner", "depth_camera": "depth"}.get(profile, profile)
    return base if angle is None else f"{base}{angle:g}"


def _landmark_report(found, truth: np.ndarray, points: np.ndarray) -> dict:
    pos = points[found.indices]
    err = np.linalg.norm(pos - truth, axis=1)
    sides_ok = all(np.linalg.norm(pos[i] - truth[i]) < np.linalg.norm(pos[i] - truth[j]) for i, j in _SIDES)
    return {"errors_m": err.tolist(), "within_5cm": (err <= 0.05).tolist(), "left_right_correct": bool(sides_ok)}


def _one_scan(
    shape, true_lm, profile, seed, template, tpl_gfe, tpl_flow, tpl_info, diameter, config, detector, cleanup, opts, methods, spectral, scan_kw=None, angle=None, frame=None
) -> dict:
    """One virtual scan through the scan stages; the GFEs are built on both shapes' extremities."""
    from scipy.spatial import cKDTree

    from fusereg.flow.cache import load_or_train_flow
    from fusereg.scan.scanner import PROFILES, scan_mesh

    timings = {}
    seen_as = PROFILES[profile] if angle is None else dataclasses.replace(PROFILES[profile], azimuths_deg=(float(angle),))
    up, front = frame if frame is not None and angle is not None else (None, None)
    scan = scan_mesh(shape, seen_as, seed=seed, up=up, front=front, **(scan_kw or {}))
    t0 = time.perf_counter()
    cloud, report = clean_point_cloud(scan.to_point_cloud(shape.name), cleanup)
    timings["cleanup"] = time.perf_counter() - t0
    out = {"shape": shape.name, "profile": profile, "tag": profile_tag(profile, angle), "seed": seed, "raw_points": len(scan.points), "points": len(cloud.points)}
    if angle is not None:
        out["angle"] = float(angle)

    t0 = time.perf_counter()
    solver = config.embedding.solver(cloud)
    timings["geodesic_setup"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    try:
        found = detect_landmarks(cloud, solver, tpl_info, detector)
    except FuseregError as exc:
        out.update(status="landmarks_failed", error=str(exc), timings_s=timings)
        return out
    timings["landmarks"] = time.perf_counter() - t0
    out["landmarks"] = _landmark_report(found.landmarks, shape.points[true_lm.indices], cloud.points)
    out["landmark_confidence"] = found.confidence

    t0 = time.perf_counter()
    gfe = compute_gfe(cloud, found.extremities, config.embedding, solver)
    timings["embedding"] = time.perf_counter() - t0
    flow = None
    if needs_flows([split_method(m, TRANSPORTS)[0] for m in methods]):
        t0 = time.perf_counter()
        if opts.finetune_steps:
            tune = dataclasses.replace(config.train, steps=opts.finetune_steps, lr=opts.finetune_lr)
            flow = load_or_train_flow(cloud, gfe, config.arch, tune, show_progress=False, init=tpl_flow)[0]
        else:
            flow = load_or_train_flow(cloud, gfe, config.arch, config.train, show_progress=False)[0]
        timings["train"] = time.perf_counter() - t0

    _, nearest_hit = cKDTree(scan.points).query(cloud.points)
    truth = scan.truth_points(template.vertices, template.faces)[nearest_hit]
    known = np.isfinite(truth[:, 0])
    starts = {}
    for method in methods:
        start, ref = split_method(method, TRANSPORTS)
        if start not in starts:
            starts[start] = match_to_template(gfe.values, tpl_gfe.values, template, flow, tpl_flow, start, config.ode)
        corr = starts[start]
        if ref is not None:
            spec = dataclasses.replace(config.refine, method=ref)
            corr = refine_template_map(corr, cloud, template, gfe.values, tpl_gfe.values, spec, spectral)
        timings[f"map_{method}"] = corr.seconds
        err = np.linalg.norm(corr.points[known] - truth[known], axis=1)
        out[method] = {"eucl": float(err.mean() / diameter), "within_5cm": float(np.mean(err <= 0.05)), "mean_confidence": float(corr.confidence.mean())}
        out[method]["verdict"] = judge_map(cloud, template, corr.vertex, gfe, tpl_gfe, config=config.verdict).to_dict()
    first = methods[0]
    timings["total"] = sum(v for k, v in timings.items() if not k.startswith("map_")) + timings[f"map_{first}"]
    out.update(status="ok", timings_s=timings, truth_points=int(known.sum()))
    return out


def run_scan_benchmark(
    dataset: Dataset,
    template_path,
    config: FuseConfig = FuseConfig(),
    detector: DetectorConfig = DetectorConfig(),
    cleanup: CleanupConfig = CleanupConfig(),
    opts: ScanBenchOptions = ScanBenchOptions(),
    show_progress: bool = True,
) -> dict:
    """Run the benchmark (module doc) and return per-scan records and a ``summary``."""
    from fusereg.correspondence.spectral import SpectralCache
    from fusereg.flow.cache import load_or_train_flow
    from fusereg.shapes import TriangleMesh, load_shape

    template = load_shape(template_path, kind="mesh")
    if not isinstance(template, TriangleMesh):
        raise ConfigError(f"{template_path}: the template must be a mesh")
    tpl_lm = load_landmarks(dataset.root / "landmarks.json", template.points, shape_name=template.name)
    names = list(dataset.names[: opts.max_shapes] if opts.max_shapes else dataset.names)
    shapes = []
    for name in names:
        shape, lm = dataset.load(name)
        if not isinstance(shape, TriangleMesh) or not np.array_equal(shape.faces, template.faces):
            raise ConfigError(f"{name}: the scan benchmark needs meshes with the template's connectivity (its truth is the shared triangle)")
        shapes.append((shape, lm))

    t0 = time.perf_counter()
    tpl_solver = config.embedding.solver(template)
    tpl_info = template_landmarks(template, tpl_lm, tpl_solver, detector)
    tpl_gfe = compute_gfe(template, tpl_info.extremities, config.embedding, tpl_solver)
    starts = [split_method(m, TRANSPORTS)[0] for m in opts.methods]
    tpl_flow = load_or_train_flow(template, tpl_gfe, config.arch, config.train, show_progress=False)[0] if needs_flows(starts) else None
    spectral = SpectralCache() if any(split_method(m, TRANSPORTS)[1] for m in opts.methods) else None
    template_s = time.perf_counter() - t0
    diameter = max_pairwise_distance(template.points)

    from fusereg.landmarks.format import HUMAN_LANDMARKS
    from fusereg.scan.scanner import default_up, landmark_front

    # The dataset's frame, from the template's feet, so that an azimuth means what it says.
    up = default_up(template.vertices)
    frame = (up, landmark_front(template.vertices[tpl_lm.reorder(HUMAN_LANDMARKS).indices], up))
    records = []
    jobs = [(profile, angle, i, shape, lm) for profile, angle in opts.views() for i, (shape, lm) in enumerate(shapes)]
    for profile, angle, i, shape, lm in progress(jobs, desc="scans", disable=not show_progress):
        rec = _one_scan(
            shape, lm, profile, opts.seed + i, template, tpl_gfe, tpl_flow, tpl_info, diameter, config, detector, cleanup, opts, opts.methods, spectral, angle=angle, frame=frame
        )
        records.append(rec)
        log.info("%s %s: %s", rec["tag"], shape.name, rec.get("status"))

    large = None
    if opts.large_scan:
        shape, lm = shapes[-1]
        large = _one_scan(
            shape, lm, "body_scanner", opts.seed + 1000, template, tpl_gfe, tpl_flow, tpl_info, diameter, config, detector, cleanup, opts, opts.methods[:1], spectral,
            scan_kw={"floor": True, "outliers": 0.05},
        )
    return {"dataset": str(dataset.root), "template": str(template_path), "template_s": template_s, "scans": records, "large_scan": large,
            "config": config.to_dict(), "summary": _summary(records, opts, large)}


def _summary(records: list[dict], opts: ScanBenchOptions, large: dict | None) -> dict:
    tags = [profile_tag(p, a) for p, a in opts.views()]

    def mean_of(tag, method):
        vals = [r[method]["eucl"] for r in records if r["tag"] == tag and r["status"] == "ok" and method in r]
        return float(np.mean(vals)) if vals else None

    lm_hits, lr = [], []
    for r in records:
        if r["status"] == "ok":
            lm_hits += r["landmarks"]["within_5cm"]
            lr.append(r["landmarks"]["left_right_correct"])
        else:
            lm_hits += [False] * 5
            lr.append(False)
    totals = [r["timings_s"]["total"] for r in records if r["status"] == "ok"]
    out = {f"{tag}_{m}_eucl": mean_of(tag, m) for tag in tags for m in opts.methods}
    judged = lambda m: [r[m]["verdict"]["status"] == "ok" for r in records if r["status"] == "ok" and m in r]
    out |= {f"{m}_pass_share": float(np.mean(judged(m))) if judged(m) else None for m in opts.methods}
    out |= {f"{tag}_landmarks_failed": sum(r["status"] != "ok" for r in records if r["tag"] == tag) for tag in tags}
    out |= {
        "landmarks_within_5cm": float(np.mean(lm_hits)) if lm_hits else None,
        "left_right_correct": float(np.mean(lr)) if lr else None,
        "scan_total_s": statistics.median(totals) if totals else None,
        "scans": len(records),
        "landmarks_failed": sum(r["status"] != "ok" for r in records),
    }
    for tag in tags:
        for suffix in ("", *(f"_{r}" for r in REFINERS)):
            f, k = out.get(f"{tag}_fuse{suffix}_eucl"), out.get(f"{tag}_knn{suffix}_eucl")
            if f is not None and k:
                out[f"{tag}_fuse{suffix}_over_knn{suffix}"] = f / k
    if large is not None and large.get("status") == "ok":
        out["large_scan_points"] = large["raw_points"]
        out["large_scan_total_s"] = large["timings_s"]["total"]
    return out


def format_scan_table(result: dict) -> str:
    """Mean scan -> template error per profile and method, then FUSE / KNN per refinement."""
    s = result["summary"]
    tags = list(dict.fromkeys(k[: -len("_landmarks_failed")] for k in s if k.endswith("_landmarks_failed")))
    methods = [m for m in METHODS if any(f"{tag}_{m}_eucl" in s for tag in tags)]
    profiles = [tag for tag in tags if any(s.get(f"{tag}_{m}_eucl") is not None for m in methods)]

    def f(v, fmt="{:.4f}"):
        return "-" if v is None else fmt.format(v)

    width = max(8, *(len(m) + 2 for m in methods))
    lines = [f"{'method':<{width}}" + "".join(f"{p:>14}" for p in profiles)]
    lines += [f"{m:<{width}}" + "".join(f"{f(s.get(f'{tag}_{m}_eucl')):>14}" for tag in profiles) for m in methods]
    for key in sorted(k for k in s if "_over_knn" in k and s[k] is not None):
        lines.append(f"{key.replace('_over_', ' / ')}: {s[key]:.3f}")
    lines += [
        f"landmarks within 5 cm {f(s['landmarks_within_5cm'], '{:.3f}')}, left/right correct {f(s['left_right_correct'], '{:.3f}')}, "
        f"detection failed on {s['landmarks_failed']} of {s['scans']} scans",
        f"scan total (cleanup to correspondence, median) {f(s['scan_total_s'], '{:.1f}')} s",
    ]
    if "large_scan_total_s" in s:
        lines.append(f"raw scan of {s['large_scan_points']} points: {s['large_scan_total_s']:.1f} s cleanup to correspondence")
    return "\n".join(lines)
