"""``fusereg demo --match``: FUSE between two generated Anny bodies, scored against the exact answer.

Two bodies of different phenotype (one masculine, one feminine, other traits random) and mild
random poses share Anny's topology, so vertex i of one corresponds to vertex i of the other: the
ground truth is the shared vertex index. FUSE and the nearest-neighbour baseline (KNN in the raw
geodesic embedding), and both refined as ``config.refine`` says (by default ``shells``), are
scored by the mean Euclidean error (a fraction of the target's largest Euclidean extent, see
:mod:`fusereg.correspondence.metrics`) and by coverage. Written into the output folder:

    source.ply, target.ply, landmarks.json   the bodies (``fusereg match`` can rerun on them)
    correspondence.npz                       the final (refined) map's target indices and
                                             distances; the unrefined FUSE and KNN maps
    correspondence.png, error.png            the final map and its error per source vertex
    summary.json, report.md                  metrics, timings, bodies, config and versions
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np

from fusereg.flow.cache import FlowCache
from fusereg.fuse import FuseConfig

__all__ = ["run_demo", "ANNY_UP", "ANNY_FRONT"]

log = logging.getLogger(__name__)

#: View of Anny bodies: z up, facing -y.
ANNY_UP = (0.0, 0.0, 1.0)
ANNY_FRONT = (0.0, -1.0, 0.0)


def _bodies(seed: int, body) -> list[tuple[dict, dict]]:
    """Seeded (phenotype, pose) of the source and target; genders pushed apart for contrast."""
    from fusereg.body import random_body

    params = [random_body(2 * seed + k, body) for k in range(2)]
    for (phenotype, _), (lo, hi) in zip(params, ((0.0, 0.3), (0.7, 1.0))):
        phenotype["gender"] = lo + (hi - lo) * phenotype["gender"]  # 0 is male, 1 female in Anny
    return params


def _pose_degrees(pose: dict) -> dict[str, float]:
    return {bone: round(float(np.rad2deg(np.linalg.norm(r))), 1) for bone, r in pose.items()}


def _report(summary: dict) -> str:
    m = summary["metrics"]
    rows = "\n".join(
        f"| {name} | {v['mean_euclidean_error']:.4f} | {v['median_euclidean_error']:.4f} | {v['coverage']:.3f} | {v['map_s']:.2f} |"
        for name, v in m.items()
    )
    bodies = "\n".join(
        f"| {role} | " + " | ".join(f"{summary[role]['phenotype'][k]:.2f}" for k in summary["phenotype_labels"]) + " |"
        for role in ("source", "target")
    )
    t = summary["timings_s"]
    verdict = "plausible" if summary["status"] == "ok" else "FAILED: " + "; ".join(summary["reasons"])
    return f"""# FUSE demo: two Anny bodies

**Verdict on the final map (no truth used): {verdict}.**

Seed {summary['seed']}. Both bodies have {summary['n_vertices']} vertices and Anny's topology, so the
ground truth of source vertex i is target vertex i. Landmarks: {', '.join(summary['landmarks'])}.

| body | {' | '.join(summary['phenotype_labels'])} |
|---|{'---|' * len(summary['phenotype_labels'])}
{bodies}

## Map

![correspondence](correspondence.png)

The final map ({summary['final_method']}). Target coloured by position; source coloured by the
colour of its match (the closer the two look alike, the better the map). Spheres: the landmarks.

![error](error.png)

Its error at each source vertex.

## Metrics

Euclidean error: distance between the matched and the true target vertex, divided by the
target's largest Euclidean extent ({summary['target_extent_m']:.3f} m); lower is better.
Coverage: share of target vertices hit; higher is better. A method ending in a refiner's name
(`_shells`, `_zoomout_gfe`, ...) is the map refined on the shapes' Laplace-Beltrami eigenfunctions.

| method | mean error | median error | coverage | map time (s) |
|---|---|---|---|---|
{rows}

Timings (s): geodesics {t['geodesics_source']:.1f} + {t['geodesics_target']:.1f}, flow training
{t['train_source']:.1f} + {t['train_target']:.1f}{' (cached)' if any(summary['flows_cached'].values()) else ''}, total {t['total']:.1f}.
The resolved settings and versions are in `summary.json`.

Rerun the match alone: `fusereg match source.ply target.ply --landmarks landmarks.json --out match`.
"""


def _write_bodies(out_dir: Path, body, seed: int):
    """Generate the seeded source and target bodies and write them, with the landmarks they
    share, into ``out_dir``: (source, target, landmarks, ((phenotype, pose) of each))."""
    from fusereg.io import write_json
    from fusereg.shapes import TriangleMesh, save_shape

    params = (src_ph, src_pose), (tgt_ph, tgt_pose) = _bodies(seed, body)
    # Round to float32, as the PLY files store them, so that `fusereg match` on the written files
    # finds the same shapes and reuses the flows cached here.
    source, target = (
        TriangleMesh(m.vertices.astype(np.float32), m.faces, name=m.name)
        for m in (body.generate(src_ph, src_pose, name="source"), body.generate(tgt_ph, tgt_pose, name="target"))
    )
    landmarks = body.landmarks(source)
    out_dir.mkdir(parents=True, exist_ok=True)
    save_shape(source, out_dir / "source.ply")
    save_shape(target, out_dir / "target.ply")
    write_json(out_dir / "landmarks.json", landmarks.to_json())
    return source, target, landmarks, params


def _score(correspondences, n_source: int, target_points: np.ndarray, extent: float) -> tuple[dict, dict]:
    """Metrics of each map against the shared-index truth (source vertex i is target vertex i),
    and its Euclidean errors (n_source,) as a fraction of the target's ``extent``, by method."""
    from fusereg.correspondence.metrics import coverage, euclidean_errors

    gt = np.arange(n_source)
    metrics, errors = {}, {}
    for corr in correspondences:
        e = errors[corr.method] = euclidean_errors(corr.target_index, gt, target_points, normalizer=extent)
        metrics[corr.method] = {
            "mean_euclidean_error": float(e.mean()),
            "median_euclidean_error": float(np.median(e)),
            "coverage": coverage(corr.target_index, len(target_points)),
            "map_s": corr.seconds,
        }
        log.info("%s: mean Euclidean error %.4f, coverage %.3f", corr.method, e.mean(), metrics[corr.method]["coverage"])
    return metrics, errors


def _render(out_dir: Path, source, target, fuse, landmarks, seed: int, fuse_errors: np.ndarray) -> float:
    """Draw correspondence.png (the final map ``fuse``) and error.png (its errors, (N_source,),
    per source vertex); returns the seconds it took."""
    from fusereg.viz import render_correspondence, render_error

    t0 = time.perf_counter()
    log.info("demo: rendering pictures")
    view = {"up": ANNY_UP, "front": ANNY_FRONT}
    render_correspondence(
        source.points,
        source.faces,
        target.points,
        target.faces,
        fuse.target_index,
        out_dir / "correspondence.png",
        landmarks,
        landmarks,
        title=f"{fuse.method} on two Anny bodies (seed {seed})",
        **view,
    )
    mean_fuse = float(fuse_errors.mean())  # as in the metrics
    title = f"{fuse.method} error per source vertex (mean {mean_fuse:.4f} of the target's extent)"
    render_error(source.points, source.faces, fuse_errors, out_dir / "error.png", title=title, **view)
    return time.perf_counter() - t0


def run_demo(out_dir: Path, config: FuseConfig = FuseConfig(), seed: int = 0, cache: FlowCache | None = None, show_progress: bool = True) -> dict:
    """Generate two Anny bodies, match them with FUSE and KNN, score, draw and report.

    Args:
        out_dir: output folder (see module doc), created if missing.
        config: FUSE settings.
        seed: seeds the two bodies (phenotypes and poses).
        cache: flow cache (None: always train).
        show_progress: show training progress bars.

    Returns:
        The summary written to ``summary.json``: headline metrics first, then details.
    """
    from fusereg.body import AnnyBody
    from fusereg.correspondence.maps import match_knn
    from fusereg.correspondence.metrics import max_pairwise_distance
    from fusereg.correspondence.refine import refine_between
    from fusereg.correspondence.spectral import SpectralCache
    from fusereg.io import write_json, write_npz, write_text
    from fusereg.jobs.match import match_shapes, software_versions

    out_dir = Path(out_dir)
    t_start = time.perf_counter()
    log.info("demo: generating two Anny bodies (seed %d)", seed)
    body = AnnyBody()
    source, target, landmarks, ((src_ph, src_pose), (tgt_ph, tgt_pose)) = _write_bodies(out_dir, body, seed)
    bodies_s = time.perf_counter() - t_start

    spectral = SpectralCache() if cache is not None else None
    result = match_shapes(source, landmarks, target, landmarks, config, cache, show_progress, spectral)
    fuse, final = result.initial, result.correspondence
    knn = match_knn(result.source.embedded, result.target.embedded)
    maps = [fuse, knn]
    if config.refine.enabled:
        src, tgt = result.source, result.target
        knn_refined = refine_between(knn, src.shape, tgt.shape, config.refine, source_gfe=src.gfe.values, target_gfe=tgt.gfe.values, cache=spectral)[0]
        maps += [final, knn_refined]
    extent = max_pairwise_distance(target.points)
    metrics, errors = _score(maps, len(source.points), target.points, extent)

    write_npz(
        out_dir / "correspondence.npz",
        target_index=final.target_index,
        distance=final.distance,
        fuse_target_index=fuse.target_index,
        knn_target_index=knn.target_index,
    )
    render_s = _render(out_dir, source, target, final, landmarks, seed, errors[final.method])

    refined = {f"{m}_mean_error": metrics[c.method]["mean_euclidean_error"] for m, c in zip(("refined_fuse", "refined_knn"), maps[2:])}
    verdict = result.verdict.to_dict()
    summary = {
        "status": verdict.pop("status"),
        "reasons": verdict.pop("reasons"),
        "fuse_mean_error": metrics["fuse"]["mean_euclidean_error"],
        "knn_mean_error": metrics["knn"]["mean_euclidean_error"],
        **refined,
        "fuse_coverage": metrics["fuse"]["coverage"],
        "knn_coverage": metrics["knn"]["coverage"],
        "final_method": final.method,
        "verdict": verdict,
        "report": str(out_dir / "report.md"),
        "seed": seed,
        "n_vertices": len(source.points),
        "landmarks": list(config.embedding.landmarks),
        "target_extent_m": extent,
        "metrics": metrics,
        "phenotype_labels": list(body.phenotype_labels),
        "source": {"phenotype": src_ph, "pose_degrees": _pose_degrees(src_pose)},
        "target": {"phenotype": tgt_ph, "pose_degrees": _pose_degrees(tgt_pose)},
        "flows_cached": {"source": result.source.cached, "target": result.target.cached},
        "timings_s": {
            "bodies": bodies_s,
            "geodesics_source": result.source.geodesics_s,
            "geodesics_target": result.target.geodesics_s,
            "train_source": result.source.train_s,
            "train_target": result.target.train_s,
            "render": render_s,
            "total": time.perf_counter() - t_start,
        },
        "config": config.to_dict(),
        "versions": software_versions(),
    }
    write_json(out_dir / "summary.json", summary)
    write_text(out_dir / "report.md", _report(summary))
    log.info("demo: wrote %s (report.md, correspondence.png, error.png)", out_dir)
    return summary
