"""Body-fit benchmark: ``fusereg register`` on virtual scans whose body is known.

Cases, each run through :func:`fusereg.registration.register_scan` exactly as a user's scan
(the scan_to_body graph, automatic landmarks, the Anny model, target pose T):

- ``anny``: seeded Anny bodies (:func:`fusereg.body.random_body`: varied phenotypes, elbows,
  knees, arms and thighs bent) scanned in each profile. Figures: mean distance between fitted and
  true vertices (one topology), and the mean distance from each re-posed scan point (both
  variants) to the true body in the T-pose.
- ``faust``: the shapes of a dataset folder (FAUST registrations) scanned in the body-scanner
  profile. Figure: mean distance from the scan's body points (floor and outliers excluded by the
  scan's truth) to the fitted surface.

Scans are taken ``distance`` metres from the body (3.2 by default instead of the profile's 2.5:
the tallest Anny bodies, near 2 m with arms forward, do not fit the 2.5 m frame). A case whose
landmarks cannot be detected (or that fails otherwise) is counted and left out of the means.
Summary (body-scanner cases): ``anny_v2v_mm``, ``anny_repose_mm`` (skinning),
``anny_repose_offsets_mm``, ``faust_scan_to_fit_mm`` (means over cases) and ``fit_s`` (median).
"""

from __future__ import annotations

import dataclasses
import logging
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from fusereg.errors import ConfigError, FuseregError
from fusereg.scan_demo import SCAN_DISTANCE

__all__ = ["BodyBenchOptions", "run_body_benchmark", "format_body_table"]

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class BodyBenchOptions:
    """What the body benchmark runs.

    Attributes:
        anny_bodies: number of seeded Anny bodies (seeds ``seed`` .. ``seed + n - 1``).
        profiles: scanner profiles of the Anny cases.
        max_faust: FAUST shapes to use (0: all in the folder; needs ``dataset``).
        seed: first Anny seed; also the scan seed offset.
        distance: camera distance of every scan (m).
        pose: target pose of the re-posing.
    """

    anny_bodies: int = 5
    profiles: tuple[str, ...] = ("body_scanner", "depth_camera")
    max_faust: int = 0
    seed: int = 0
    distance: float = SCAN_DISTANCE
    pose: str = "T"

    def __post_init__(self):
        from fusereg.scanner import PROFILES

        bad = [p for p in self.profiles if p not in PROFILES]
        if bad:
            raise ConfigError(f"profiles {bad}; allowed: {', '.join(PROFILES)}")
        if self.anny_bodies < 0 or self.max_faust < 0 or not self.distance > 0:
            raise ConfigError("anny_bodies and max_faust must be >= 0 and distance > 0")


def _scan(mesh, profile: str, seed: int, distance: float):
    from fusereg.scanner import PROFILES, scan_mesh

    return scan_mesh(mesh, dataclasses.replace(PROFILES[profile], distance=distance), seed=seed)


def _register(scan, work: Path, name: str, pose: str, overrides: tuple[str, ...]) -> tuple[dict, object]:
    from fusereg.pipeline.kinds import KINDS
    from fusereg.registration import register_scan
    from fusereg.scanner import save_scan

    path = save_scan(scan, work / name / "scan.ply")
    reg = register_scan(path, work / name / "out", pose=pose, overrides=overrides)
    fit = KINDS["body_fit"].load(reg.run.output("body_fit"))
    reposed = {m: KINDS["colored"].load(reg.run.output(f"reposed_{m}")).shape.points for m in ("lbs", "offsets")}
    return {"fit_s": fit.seconds, "total_s": reg.run.seconds, "scan_to_fit_mm_cleaned": float(1000 * fit.surface_distance.mean())}, (fit, reposed)


def run_body_benchmark(
    dataset_dir: str | Path | None,
    opts: BodyBenchOptions = BodyBenchOptions(),
    work_dir: str | Path | None = None,
    overrides: tuple[str, ...] = (),
) -> dict:
    """Run every case (module doc); returns ``{"cases": [...], "summary": {...}, "options": ...}``."""
    from fusereg.body import create_body, random_body
    from fusereg.fitting import closest_surface
    from fusereg.progress import progress
    from fusereg.scan_demo import truth_errors

    body = create_body("anny")
    tmp = None
    if work_dir is None:
        tmp = tempfile.TemporaryDirectory(prefix="fusereg-bench-body-")
        work_dir = tmp.name
    work = Path(work_dir)
    plan = [("anny", s, p) for s in range(opts.seed, opts.seed + opts.anny_bodies) for p in opts.profiles]
    faust = []
    if dataset_dir is not None:
        from fusereg.dataset import load_dataset

        data = load_dataset(dataset_dir)
        names = data.names[: opts.max_faust] if opts.max_faust else data.names
        faust = [data.load(n)[0] for n in names]
        plan += [("faust", k, "body_scanner") for k in range(len(faust))]
    cases = []
    for kind, k, profile in progress(plan, desc="body bench"):
        t0 = time.perf_counter()
        rec = {"kind": kind, "profile": profile}
        try:
            if kind == "anny":
                truth = body.params_of(*random_body(k, body))
                scan = _scan(body.forward(truth).mesh(f"anny_{k}"), profile, k, opts.distance)
                rec["name"] = f"anny_{k}"
                info, (fit, reposed) = _register(scan, work, f"anny_{k}_{profile}", opts.pose, overrides)
                rec.update(info)
                rec.update(truth_errors(body, truth, fit.vertices, reposed, body.pose(opts.pose)))
            else:
                mesh = faust[k]
                scan = _scan(mesh, profile, opts.seed + k, opts.distance)
                rec["name"] = mesh.name
                info, (fit, _) = _register(scan, work, f"faust_{rec['name']}", opts.pose, overrides)
                rec.update(info)
                points = scan.points[scan.is_body]
                rec["scan_to_fit_mm"] = float(1000 * closest_surface(fit.vertices, fit.faces, points)[2].mean())
            rec["ok"] = True
        except FuseregError as exc:
            rec.update(ok=False, error=str(exc).splitlines()[0])
            log.warning("body bench: %s %s failed: %s", rec.get("name", k), profile, rec["error"])
        rec["case_s"] = time.perf_counter() - t0
        cases.append(rec)
    if tmp is not None:
        tmp.cleanup()
    return {"cases": cases, "summary": _summary(cases), "options": dataclasses.asdict(opts)}


def _mean(values) -> float | None:
    values = [v for v in values if v is not None]
    return float(np.mean(values)) if values else None


def _summary(cases: list[dict]) -> dict:
    ok = [c for c in cases if c["ok"]]

    def of(kind, profile, key):
        return [c[key] for c in ok if c["kind"] == kind and c["profile"] == profile and key in c]

    out = {
        "anny_v2v_mm": _mean(of("anny", "body_scanner", "v2v_mm")),
        "anny_repose_mm": _mean(of("anny", "body_scanner", "repose_lbs_mm")),
        "anny_repose_offsets_mm": _mean(of("anny", "body_scanner", "repose_offsets_mm")),
        "faust_scan_to_fit_mm": _mean(of("faust", "body_scanner", "scan_to_fit_mm")),
        "fit_s": statistics.median([c["fit_s"] for c in ok]) if ok else None,
        "depth_anny_v2v_mm": _mean(of("anny", "depth_camera", "v2v_mm")),
        "depth_anny_repose_mm": _mean(of("anny", "depth_camera", "repose_lbs_mm")),
        "depth_anny_repose_offsets_mm": _mean(of("anny", "depth_camera", "repose_offsets_mm")),
        "register_total_s_median": statistics.median([c["total_s"] for c in ok]) if ok else None,
        "cases": len(cases),
        "failed": len(cases) - len(ok),
    }
    return out


def format_body_table(result: dict) -> str:
    """The cases and the summary as text."""
    lines = [f"{'case':22s} {'profile':13s} {'v2v':>7s} {'rep lbs':>8s} {'rep off':>8s} {'scan-fit':>8s} {'fit s':>6s}"]
    fmt = lambda v: f"{v:8.1f}" if isinstance(v, float) else f"{'-':>8s}"
    for c in result["cases"]:
        if not c["ok"]:
            lines.append(f"{c.get('name', '?'):22s} {c['profile']:13s} failed: {c['error'][:70]}")
            continue
        lines.append(
            f"{c['name']:22s} {c['profile']:13s} {fmt(c.get('v2v_mm'))[1:]} {fmt(c.get('repose_lbs_mm'))} {fmt(c.get('repose_offsets_mm'))} "
            f"{fmt(c.get('scan_to_fit_mm'))} {c['fit_s']:6.1f}"
        )
    s = result["summary"]
    lines.append("summary (mm, body-scanner cases; depth_* for the depth camera):")
    lines += [f"  {k:30s} {v:.2f}" if isinstance(v, float) else f"  {k:30s} {v}" for k, v in s.items()]
    return "\n".join(lines)
