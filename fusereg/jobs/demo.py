"""``fusereg demo``: the main job end to end on a body whose truth is known.

An Anny body of seeded random phenotype and pose is scanned by the virtual body scanner (depth
noise, 2 % outliers, a floor), and the scan goes through ``fusereg register`` (the scan_to_body
graph: cleanup, automatic landmarks, FUSE onto Anny's template, MSE fit, re-posing to a T-pose).
Since the body is known, the report scores every step against it:

- fitted vs true body: mean vertex distance (same topology) and mean surface distance;
- the re-posed scan (both variants) against the true body in the T-pose;
- the detected landmarks against the true ones.

Writes ``OUT/truth/`` (the true body, its parameters, the raw scan and its truth) beside the
files of :mod:`fusereg.jobs.register`, and its ``report.md`` with a section on the truth.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from pathlib import Path

import numpy as np

__all__ = ["run_scan_demo", "truth_errors", "SCAN_DISTANCE"]

log = logging.getLogger(__name__)

#: Camera distance of the demo's (and ``bench body``'s) scans, metres: 3.2 instead of the
#: body-scanner profile's 2.5, which tall Anny bodies with arms forward overflow.
SCAN_DISTANCE = 3.2


def truth_errors(body, true_params, fit_vertices: np.ndarray, reposed: dict[str, np.ndarray], target_pose: np.ndarray) -> dict:
    """Errors against a known body, in mm: fitted vertices, and re-posed points vs the true body in ``target_pose``."""
    from fusereg.body.fit import closest_surface
    from fusereg.body.repose import target_params

    truth = body.forward(true_params)
    out = {"v2v_mm": float(1000 * np.linalg.norm(fit_vertices - truth.vertices, axis=1).mean())}
    out["fit_to_true_surface_mm"] = float(1000 * closest_surface(truth.vertices, body.faces, fit_vertices)[2].mean())
    posed = body.forward(target_params(true_params, target_pose))
    for method, points in reposed.items():
        out[f"repose_{method}_mm"] = float(1000 * closest_surface(posed.vertices, body.faces, points)[2].mean())
    return out


def run_scan_demo(
    out_dir: str | Path,
    seed: int = 0,
    pose: str = "T",
    threads: int | None = None,
    config: str | Path | dict | None = None,
    overrides: tuple[str, ...] = (),
) -> dict:
    """Generate, scan, register and score one Anny body (module doc); returns the summary.

    ``config`` and ``overrides`` set the scan_to_body graph's parameters, as for ``fusereg run``.
    """
    from fusereg.body import create_body, random_body
    from fusereg.io import write_json
    from fusereg.jobs.register import register_scan
    from fusereg.scan.scanner import PROFILES, save_scan, scan_mesh
    from fusereg.shapes import save_shape

    out_dir = Path(out_dir)
    t0 = time.perf_counter()
    body = create_body("anny")
    phenotype, pose_dict = random_body(seed, body)
    true_params = body.params_of(phenotype, pose_dict)
    truth_mesh = body.forward(true_params).mesh(f"anny_{seed}")
    profile = dataclasses.replace(PROFILES["body_scanner"], distance=SCAN_DISTANCE)
    scan = scan_mesh(truth_mesh, profile, seed=seed, floor=True, outliers=0.02)
    truth_dir = out_dir / "truth"
    save_shape(truth_mesh, truth_dir / "true_body.ply")
    write_json(truth_dir / "true_params.json", true_params.to_dict(body))
    scan_path = save_scan(scan, truth_dir / "scan.ply")
    log.info("demo: Anny body %d scanned: %d points (floor and outliers included)", seed, len(scan.points))

    reg = register_scan(scan_path, out_dir, pose=pose, threads=threads, config=config, overrides=tuple(overrides), report=False)
    run = reg.run
    seconds = time.perf_counter() - t0
    summary = {
        "status": reg.summary["status"],
        "reasons": reg.reasons,
        "truth_errors": None,
        "fit": reg.summary,
        "true_phenotype": phenotype,
        "seed": seed,
        "pose": pose,
        "scan_points": len(scan.points),
        "seconds": round(seconds, 1),
    }
    extra = ""
    if run is not None:  # a fit was made (also when it failed its tests: the truth shows how far off)
        fit = run.value("body_fit")
        reposed = {m: run.value(f"reposed_{m}").shape.points for m in ("lbs", "offsets")}
        errors = truth_errors(body, true_params, fit.vertices, reposed, body.pose(pose))
        cleaned = run.value("cleaned", "scan")
        # A landmark-free route's labelling is its start's (its run has no FUSE landmarks).
        found = run.value("scan_landmarks" if "scan_landmarks" in run.nodes else "body_start", "landmarks")
        true_lm = truth_mesh.vertices[body.landmarks().indices]
        lm_err = np.linalg.norm(cleaned.points[found.reorder(body.landmarks().names).indices] - true_lm, axis=1)
        errors["landmark_error_mm"] = {n: round(float(1000 * e), 1) for n, e in zip(body.landmarks().names, lm_err)}
        summary["truth_errors"] = errors
        extra = _truth_section(errors, phenotype, fit.params, body, seconds)
    write_json(out_dir / "demo_summary.json", summary)
    reg.write_report(extra)
    return summary


def _truth_section(errors: dict, phenotype: dict, fitted, body, seconds: float) -> str:
    rows = "\n".join(f"| {k} | {phenotype[k]:.2f} | {v:.2f} |" for k, v in zip(body.shape_labels, fitted.shape))
    lm = ", ".join(f"{k} {v:.0f}" for k, v in errors["landmark_error_mm"].items())
    return f"""A seeded Anny body, scanned by the virtual body scanner (noise, outliers, floor), registered
by `fusereg register` and scored against the known body. Whole demo: {seconds:.0f} s.

## Against the truth

| figure | mm |
|---|---|
| fitted vs true body, mean vertex distance | {errors["v2v_mm"]:.1f} |
| fitted body to the true surface, mean | {errors["fit_to_true_surface_mm"]:.1f} |
| re-posed scan (skinning) to the true body in the target pose, mean | {errors["repose_lbs_mm"]:.1f} |
| re-posed scan (offsets) to the true body in the target pose, mean | {errors["repose_offsets_mm"]:.1f} |

Detected landmarks vs true (mm): {lm}.

| phenotype | true | fitted |
|---|---|---|
{rows}

"""

