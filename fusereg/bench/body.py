"""Body-fit benchmark: ``fusereg register`` on virtual scans (and meshes) whose body is known.

Cases, each run through :func:`fusereg.jobs.register.register_scan` exactly as a user's scan
(the scan_to_body graph, automatic landmarks, the Anny model, target pose T):

- ``anny``: seeded Anny bodies (:func:`fusereg.body.random_body`: varied phenotypes, elbows,
  knees, arms and thighs bent; or with ``poses="apose"`` the same phenotypes standing in an
  A-pose, :func:`fusereg.body.standing_body`) scanned in each profile (also the real-capture
  profiles ``kinect_view``, ``multi_camera`` and ``kinect_fusion`` of :mod:`fusereg.scan.scanner`). Figures: mean distance between fitted and
  true vertices (one topology), and the mean distance from each re-posed scan point (both
  variants) to the true body in the T-pose.
- ``hard`` (``poses="hard"``): seeded Anny bodies in the poses that break extremity detection
  (:data:`fusereg.body.poses.HARD_POSES`: hands on the hips, a hand on the head, arms crossed,
  hands clasped, arms up, legs crossed, sitting, squatting, one leg, lying), scanned by the
  body scanner and given as the meshes themselves (as a user with a clean mesh would).
- ``faust``: the shapes of a dataset folder (FAUST registrations) scanned in the body-scanner
  profile (and the depth camera's, when ``profiles`` has it), and (``faust_inputs`` with "mesh")
  registered as the meshes themselves. Figures: mean distance from the scan's body points (floor
  and outliers excluded by the scan's truth), or the mesh's vertices, to the fitted surface; and
  for scans ``scan_to_template_eucl``, the scan -> template correspondence after the fits: the
  dataset's first shape is the template, registered once as a mesh, and each cleaned scan point
  goes to its closest point on its fitted body, to the same body point on the template's fitted
  body and to the template's nearest surface point; error over the template's largest extent,
  against the scan's truth (as ``fusereg bench scans``).

A one-view profile (the depth camera) is scanned from each of ``angles``: the camera's azimuth
from the body's front (0: facing it, 45, 90: its left side). The front is the model's (Anny),
or the dataset's first shape's from its feet (:func:`fusereg.scan.scanner.landmark_front`), not
the scanner's guess from the extents, which took a side for the front on 3 of 10 FAUST shapes. Such a case also has
``v2v_visible_mm``: the vertex error over the vertices of the triangles the camera hit (the side
the scan saw), and every case the fit's ``unseen_share`` (the share of fitted vertices with no
scan point within 3 cm: where the body is the model's guess).

Every case has a ``status`` ("ok" or "failed": the registration's own verdict, or "error"
when it raised) and a ``success`` by the issue's targets: ok, scan to fit <= 10 mm and, on Anny
bodies, a vertex error <= 15 mm. A **silent failure** is a case whose status is ok but whose
true error is beyond the documented limits: an Anny vertex error over 25 mm
(:data:`SILENT_V2V_MM`; between 15 and 25 mm a case is imprecise, not a success), or on FAUST
landmarks read off the fitted body with the hands or the feet mirrored, or a head top more
than 12 cm from the true one (:func:`landmarks_agree`).

``multi_view`` (azimuths, e.g. 0, 60, 120): each Anny body is also seen by the depth camera
from each of them, as a person turning in front of one camera: every view's points are turned
back by its azimuth (less the first's) about the body's up axis through its centre, and moved
a few cm, so only the first view is in the body's frame; ``fusereg register`` is given the
views, aligns them and fits one body (case profile ``depth_camera@0+60+120``).

Scans are taken ``distance`` metres from the body (3.2 by default instead of the profile's 2.5:
the tallest Anny bodies, near 2 m with arms forward, do not fit the 2.5 m frame).
Summary (body-scanner cases): ``anny_v2v_mm``, ``anny_repose_mm`` (skinning),
``anny_repose_offsets_mm``, ``faust_scan_to_fit_mm``, ``faust_scan_to_template_eucl`` (means over ok cases), ``fit_s`` and
``register_total_s_median`` (medians), ``succeeded`` (share of all cases), ``silent_failures``.
The same keys for the depth camera at each angle, prefixed ``depth<angle>_`` (``depth0_anny_v2v_mm``,
``depth45_succeeded``, ...; the vertex errors are medians over ok cases, as the single-view
targets are), with ``depth<angle>_anny_v2v_visible_mm``, ``..._unseen_share`` and
``..._silent_failures``; multi-view cases ``multiview_anny_v2v_mm`` (median),
``multiview_succeeded``, ``multiview_silent_failures``.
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
from fusereg.jobs.demo import SCAN_DISTANCE
from fusereg.pipeline.runner import NodeBug

__all__ = ["BodyBenchOptions", "run_body_benchmark", "format_body_table", "landmarks_agree", "SUCCESS_SCAN_MM", "SUCCESS_V2V_MM", "SILENT_V2V_MM"]

log = logging.getLogger(__name__)

#: Success limits (the issue's targets): scan to fitted surface, and Anny's vertex error (mm).
SUCCESS_SCAN_MM = 10.0
SUCCESS_V2V_MM = 15.0
#: One view: the far side is the model's guess (the single-view issue's target, mm); the same for
#: the real-capture profiles, whose surfaces are centimetres thick or fused (:data:`NOISY_PROFILES`).
SUCCESS_V2V_ONE_VIEW_MM = 20.0
#: Profiles judged without the scan-to-fit limit: the surface itself spreads centimetres.
NOISY_PROFILES = ("kinect_fusion", "multi_camera")
#: An "ok" fit farther than this from the true Anny body (mean vertex error, mm) is a silent
#: failure: a wrong result, not an imprecise one (wrong labellings fit 100-500 mm off, right
#: ones 1-16 mm, in the calibration and the hard poses).
SILENT_V2V_MM = 25.0
#: On FAUST, a fitted head top farther than this from the true one is wrong (m); hands or feet
#: closer than TOGETHER to each other are not judged left from right (m).
HEAD_LIMIT = 0.12
TOGETHER = 0.15


def landmarks_agree(fitted: np.ndarray, true: np.ndarray, head_limit: float = HEAD_LIMIT, together: float = TOGETHER) -> bool:
    """Whether landmarks read off a fitted body (5, 3) agree with the true ones (5, 3), both in
    HUMAN_LANDMARKS order: the head top within ``head_limit``, and the fitted right-minus-left
    vector of the hands, and of the feet, pointing the way the true one does. (Definitions differ
    between bodies, FAUST's foot landmark lies about 20 cm from Anny's toe tip and its hand
    landmark is a fingertip on one side and the wrist on the other, so positions are loose; the
    offsets are alike on both sides and cancel in the difference, a mirror or a swap does not.)
    A pair whose true landmarks lie within ``together`` of each other (clasped hands, feet side
    by side) is not judged: swapping them moves each by less than that."""
    head = np.linalg.norm(fitted[0] - true[0]) < head_limit
    sides = all(float((fitted[r] - fitted[l]) @ (true[r] - true[l])) > 0 for r, l in ((1, 4), (2, 3)) if np.linalg.norm(true[r] - true[l]) >= together)
    return bool(head and sides)


@dataclasses.dataclass(frozen=True)
class BodyBenchOptions:
    """What the body benchmark runs.

    Attributes:
        anny_bodies: number of seeded random-pose Anny bodies (seeds ``seed`` .. ``seed + n - 1``).
        profiles: scanner profiles of those Anny cases.
        poses: "random" (those only), "apose" (the same phenotypes standing in an A-pose,
            :func:`fusereg.body.standing_body`, as people stand to be scanned: legs close, which
            a fusion joins) or "hard" (random, and ``hard_bodies`` hard-pose bodies).
        hard_bodies: hard-pose Anny bodies (seeds ``seed + 1000`` on; the pose cycles through
            :data:`fusereg.body.poses.HARD_POSES`).
        hard_inputs: each hard-pose body as a "scan" (body scanner) and/or as its "mesh".
        max_faust: FAUST shapes to use (0: all in the folder; needs ``dataset``).
        faust_inputs: "scan" (virtual body-scanner scans) and/or "mesh" (the meshes themselves).
        seed: first Anny seed; also the scan seed offset.
        distance: camera distance of every scan (m).
        pose: target pose of the re-posing.
        angles: camera azimuths (degrees from the body's front) of the one-view profiles.
        multi_view: azimuths of the depth camera's views of one turning person (module doc;
            empty: no multi-view cases).
    """

    anny_bodies: int = 5
    profiles: tuple[str, ...] = ("body_scanner", "depth_camera")
    poses: str = "random"
    hard_bodies: int = 20
    hard_inputs: tuple[str, ...] = ("scan", "mesh")
    max_faust: int = 0
    faust_inputs: tuple[str, ...] = ("scan",)
    seed: int = 0
    distance: float = SCAN_DISTANCE
    pose: str = "T"
    angles: tuple[float, ...] = (0.0, 45.0, 90.0)
    multi_view: tuple[float, ...] = ()

    def __post_init__(self):
        from fusereg.scan.scanner import PROFILES

        bad = [p for p in self.profiles if p not in PROFILES]
        if bad:
            raise ConfigError(f"profiles {bad}; allowed: {', '.join(PROFILES)}")
        if self.poses not in ("random", "apose", "hard"):
            raise ConfigError(f"poses {self.poses!r}; allowed: random, apose, hard")
        bad = [f for f in (*self.faust_inputs, *self.hard_inputs) if f not in ("scan", "mesh")]
        if bad:
            raise ConfigError(f"inputs {bad}; allowed: scan, mesh")
        if self.anny_bodies < 0 or self.hard_bodies < 0 or self.max_faust < 0 or not self.distance > 0:
            raise ConfigError("anny_bodies, hard_bodies and max_faust must be >= 0 and distance > 0")
        if not self.angles or not all(np.isfinite(a) for a in self.angles):
            raise ConfigError(f"angles must be one or more finite azimuths in degrees, got {self.angles!r}")
        if len(self.multi_view) == 1 or not all(np.isfinite(a) for a in self.multi_view):
            raise ConfigError(f"multi_view must be empty or two or more finite azimuths in degrees, got {self.multi_view!r}")


def one_view(profile: str) -> bool:
    """Whether a scanner profile sees the body from one camera (scanned at each of the angles)."""
    from fusereg.scan.scanner import PROFILES

    return profile in PROFILES and PROFILES[profile].n_views == 1


def _label(profile: str, angle: float | None) -> str:
    """A case's profile label: ``depth_camera@45`` for a one-view profile at 45 degrees."""
    return profile if angle is None else f"{profile}@{angle:g}"


def _scan(mesh, profile: str, seed: int, distance: float, angle: float | None = None, frame=None):
    """A virtual scan; ``frame``: the body's (up, front), so that an azimuth means what it says
    (the scanner's guess from the extents takes a side for the front when the arms reach forward)."""
    from fusereg.scan.scanner import PROFILES, scan_mesh

    changes = {"distance": distance} if angle is None else {"distance": distance, "azimuths_deg": (float(angle),)}
    up, front = frame if frame is not None else (None, None)
    return scan_mesh(mesh, dataclasses.replace(PROFILES[profile], **changes), seed=seed, up=up, front=front)


def turning_views(mesh, seed: int, distance: float, angles, folder: Path, frame=None) -> list[Path]:
    """The depth camera's views of ``mesh`` from ``angles``, each turned back as a person turning
    in front of a fixed camera would be seen (module doc), written as PLY files."""
    from scipy.spatial.transform import Rotation

    from fusereg.shapes import PointCloud, save_shape

    paths = []
    for k, angle in enumerate(angles):
        scan = _scan(mesh, "depth_camera", seed + 100 * k, distance, angle, frame)
        centre = 0.5 * (mesh.vertices.min(axis=0) + mesh.vertices.max(axis=0))
        R = Rotation.from_rotvec(np.radians(angles[0] - angle) * scan.up).as_matrix()
        shift = np.zeros(3) if k == 0 else np.random.default_rng(seed + k).normal(0.0, 0.03, 3)
        body = scan.is_body
        points = (scan.points[body] - centre) @ R.T + centre + shift
        paths.append(save_shape(PointCloud(points, scan.normals[body] @ R.T, name=f"view{k}"), folder / f"view{k}_{angle:g}.ply"))
    return paths


def _seen_vertices(scan, faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """(V,) bool: the corners of the triangles the scan hit (the side the camera saw)."""
    seen = np.zeros(n_vertices, bool)
    seen[faces[scan.triangle[scan.triangle >= 0]].ravel()] = True
    return seen


def _unseen_share(fit, points: np.ndarray, gap: float = 0.03) -> float:
    """Share of the fitted vertices with no scan point within ``gap`` m."""
    from scipy.spatial import cKDTree

    return float(np.mean(cKDTree(points).query(fit.vertices)[0] > gap))


def _register(path: Path | list[Path], work: Path, name: str, pose: str, overrides: tuple[str, ...]):
    """(record, fit or None, re-posed points or None, cleaned points or None) of one registration."""
    from fusereg.jobs.register import register_scan

    reg = register_scan(path, work / name / "out", pose=pose, overrides=overrides)
    rec = {"status": reg.summary["status"], "reasons": reg.reasons, "attempts": len(reg.summary.get("attempts", [])) or 1}
    rec["landmark_confidence"] = reg.summary.get("landmarks", {}).get("confidence")
    if reg.run is None:
        return rec, None, None, None
    fit = reg.run.value("body_fit")
    reposed = {m: reg.run.value(f"reposed_{m}").shape.points for m in ("lbs", "offsets")}
    rec.update(fit_s=fit.seconds, scan_to_fit_mm_cleaned=float(1000 * fit.surface_distance.mean()))
    return rec, fit, reposed, reg.run.value("cleaned", "scan").points


def _to_template(scan, cleaned: np.ndarray, fit, template, template_fit, extent: float) -> float:
    """Mean error (over the template's largest extent) of the scan -> template correspondence
    after the fits (module doc): each cleaned point's closest point on its fitted body, the same
    body point on the template's fitted body, its closest point on the template; the truth is
    the scan hit nearest each cleaned point, on the template (same connectivity)."""
    from scipy.spatial import cKDTree

    from fusereg.body.fit import closest_surface
    from fusereg.shapes import surface_points

    _, hit = cKDTree(scan.points).query(cleaned)
    truth = scan.truth_points(template.vertices, template.faces)[hit]
    known = np.isfinite(truth[:, 0])
    on_body = surface_points(template_fit.vertices, template_fit.faces, fit.surface_triangle, fit.surface_barycentric)
    tri, bary, _ = closest_surface(template.vertices, template.faces, on_body)
    predicted = surface_points(template.vertices, template.faces, tri, bary)
    return float(np.linalg.norm(predicted[known] - truth[known], axis=1).mean() / extent)


def run_body_benchmark(
    dataset_dir: str | Path | None,
    opts: BodyBenchOptions = BodyBenchOptions(),
    work_dir: str | Path | None = None,
    overrides: tuple[str, ...] = (),
) -> dict:
    """Run every case (module doc); returns ``{"cases": [...], "summary": {...}, "options": ...}``."""
    from fusereg.body import create_body, random_body, standing_body
    from fusereg.body.fit import closest_surface
    from fusereg.jobs.demo import truth_errors
    from fusereg.progress import progress
    from fusereg.scan.scanner import save_scan
    from fusereg.shapes import save_shape

    body = create_body("anny")
    # The model's frame: azimuth 0 looks at its face (left x up: Anny faces -y with z up, x left).
    anny_frame = (body.up, np.cross(body.left, body.up))
    faust_frame = None
    tmp = None
    if work_dir is None:
        tmp = tempfile.TemporaryDirectory(prefix="fusereg-bench-body-")
        work_dir = tmp.name
    work = Path(work_dir)
    views = [(p, a) for p in opts.profiles for a in (opts.angles if one_view(p) else (None,))]
    plan = [("anny", s, p, a) for s in range(opts.seed, opts.seed + opts.anny_bodies) for p, a in views]
    if opts.multi_view:
        plan += [("multiview", s, "depth_camera", None) for s in range(opts.seed, opts.seed + opts.anny_bodies)]
    if opts.poses == "hard":
        plan += [("hard", opts.seed + 1000 + i, "body_scanner" if how == "scan" else "mesh", None) for how in opts.hard_inputs for i in range(opts.hard_bodies)]
    faust, faust_lm = [], []
    if dataset_dir is not None:
        from fusereg.dataset import load_dataset
        from fusereg.landmarks.format import HUMAN_LANDMARKS

        data = load_dataset(dataset_dir)
        names = data.names[: opts.max_faust] if opts.max_faust else data.names
        for n in names:
            mesh, lm = data.load(n)
            faust.append(mesh)
            faust_lm.append(mesh.vertices[lm.reorder(HUMAN_LANDMARKS).indices])
        faust_views = [("mesh", None)] if "mesh" in opts.faust_inputs else []
        if "scan" in opts.faust_inputs:
            faust_views += [("body_scanner", None)] + [v for v in views if v[1] is not None]
        plan += [("faust", k, p, a) for p, a in faust_views for k in range(len(faust))]
        if faust:
            from fusereg.scan.scanner import default_up, landmark_front

            # Registrations of a dataset share a frame: the first shape's, from its feet.
            up = default_up(faust[0].vertices)
            faust_frame = (up, landmark_front(faust_lm[0], up))
    cases = []
    template_fit = None
    if faust:
        from fusereg.correspondence.metrics import max_pairwise_distance

        extent = max_pairwise_distance(faust[0].vertices)
    for kind, k, profile, angle in progress(plan, desc="body bench"):
        t0 = time.perf_counter()
        rec = {"kind": kind, "profile": _label(profile, angle)}
        if angle is not None:
            rec["angle"] = float(angle)
        if kind == "multiview":
            rec["profile"], rec["views"] = "depth_camera@" + "+".join(f"{a:g}" for a in opts.multi_view), list(opts.multi_view)
        try:
            if kind == "multiview":
                truth, rec["name"] = body.params_of(*random_body(k, body)), f"anny_{k}"
                mesh = body.forward(truth).mesh(rec["name"])
                case = f"{rec['name']}_views"
                paths = turning_views(mesh, k, opts.distance, opts.multi_view, work / case, anny_frame)
                info, fit, reposed, _ = _register(paths, work, case, opts.pose, overrides)
                rec.update(info)
                if fit is not None:
                    rec.update(truth_errors(body, truth, fit.vertices, reposed, body.pose(opts.pose)))
                    rec["truth_wrong"] = rec["v2v_mm"] > SILENT_V2V_MM
            elif kind in ("anny", "hard"):
                if kind == "anny":
                    drawn = standing_body(k, body) if opts.poses == "apose" else random_body(k, body)
                    truth, rec["name"] = body.params_of(*drawn), f"anny_{k}" + ("_A" if opts.poses == "apose" else "")
                else:
                    from fusereg.body.poses import hard_body

                    pose_name, truth = hard_body(k, body=body)
                    rec["name"], rec["pose"] = f"hard_{k}_{pose_name}", pose_name
                mesh = body.forward(truth).mesh(rec["name"])
                case = f"{rec['name']}_{rec['profile']}".replace("@", "_")
                if profile == "mesh":
                    path, points, seen = save_shape(mesh, work / case / "body.ply"), mesh.vertices, None
                else:
                    scan = _scan(mesh, profile, k, opts.distance, angle, anny_frame if angle is not None else None)
                    path, points = save_scan(scan, work / case / "scan.ply"), scan.points[scan.is_body]
                    seen = _seen_vertices(scan, mesh.faces, len(mesh.vertices)) if angle is not None else None
                info, fit, reposed, _ = _register(path, work, case, opts.pose, overrides)
                rec.update(info)
                if fit is not None:
                    rec.update(truth_errors(body, truth, fit.vertices, reposed, body.pose(opts.pose)))
                    rec["unseen_share"] = _unseen_share(fit, points)
                    if seen is not None:
                        true_vertices = body.forward(truth).vertices
                        rec["v2v_visible_mm"] = float(1000 * np.linalg.norm(fit.vertices[seen] - true_vertices[seen], axis=1).mean())
                    rec["truth_wrong"] = rec["v2v_mm"] > SILENT_V2V_MM
            else:
                mesh = faust[k]
                rec["name"] = mesh.name
                case = rec["profile"].replace("@", "_")
                if profile == "mesh":
                    path, points = data.paths[data.names.index(mesh.name)], mesh.vertices
                else:
                    scan = _scan(mesh, profile, opts.seed + k, opts.distance, angle, faust_frame if angle is not None else None)
                    path, points = save_scan(scan, work / f"faust_{mesh.name}" / case / "scan.ply"), scan.points[scan.is_body]
                info, fit, _, cleaned = _register(path, work, f"faust_{mesh.name}_{case}", opts.pose, overrides)
                rec.update(info)
                if fit is not None:
                    rec["scan_to_fit_mm"] = float(1000 * closest_surface(fit.vertices, fit.faces, points)[2].mean())
                    rec["unseen_share"] = _unseen_share(fit, points)
                    if profile != "mesh":
                        if template_fit is None:
                            # The dataset's first shape, registered once as a mesh, is the template.
                            template_fit = _register(data.paths[0], work, "faust_template_mesh", opts.pose, overrides)[1]
                        if template_fit is not None:
                            rec["scan_to_template_eucl"] = _to_template(scan, cleaned, fit, faust[0], template_fit, extent)
                    rec["truth_wrong"] = not landmarks_agree(fit.vertices[body.landmarks().indices], faust_lm[k])
        except (FuseregError, NodeBug) as exc:
            # A bug in one case is recorded (with its traceback in the log), not the end of a long bench.
            rec.update(status="error", reasons=[str(exc).splitlines()[0]])
            log.warning("body bench: %s %s raised: %s", rec.get("name", k), profile, rec["reasons"][0], exc_info=isinstance(exc, NodeBug))
        rec["case_s"] = time.perf_counter() - t0
        scan_mm = rec.get("scan_to_fit_mm", rec.get("scan_to_fit_mm_cleaned"))
        noisy = profile in NOISY_PROFILES  # a thick or fused surface: the verdict's scaled limits judge the distance
        rec["success"] = bool(
            rec["status"] == "ok"
            and scan_mm is not None
            and (noisy or scan_mm <= SUCCESS_SCAN_MM)
            and rec.get("v2v_mm", 0.0) <= (SUCCESS_V2V_ONE_VIEW_MM if angle is not None or noisy else SUCCESS_V2V_MM)
            and not rec.get("truth_wrong")
        )
        rec["silent_failure"] = bool(rec["status"] == "ok" and rec.get("truth_wrong"))
        cases.append(rec)
    if tmp is not None:
        tmp.cleanup()
    return {"cases": cases, "summary": _summary(cases), "options": dataclasses.asdict(opts)}


def _mean(values) -> float | None:
    values = [v for v in values if v is not None]
    return float(np.mean(values)) if values else None


def _median(values) -> float | None:
    values = [v for v in values if v is not None]
    return float(np.median(values)) if values else None


def _summary(cases: list[dict]) -> dict:
    ok = [c for c in cases if c["status"] == "ok"]

    def of(kind, profile, key):
        return [c[key] for c in ok if c["kind"] == kind and c["profile"] == profile and key in c]

    def share(sel):
        sel = list(sel)
        return float(np.mean([c["success"] for c in sel])) if sel else None

    fits = [c["fit_s"] for c in ok if "fit_s" in c]
    totals = [c["case_s"] for c in ok]
    out = {
        "anny_v2v_mm": _mean(of("anny", "body_scanner", "v2v_mm")),
        "anny_repose_mm": _mean(of("anny", "body_scanner", "repose_lbs_mm")),
        "anny_repose_offsets_mm": _mean(of("anny", "body_scanner", "repose_offsets_mm")),
        "faust_scan_to_fit_mm": _mean(of("faust", "body_scanner", "scan_to_fit_mm")),
        "faust_scan_to_template_eucl": _mean(of("faust", "body_scanner", "scan_to_template_eucl")),
        "faust_mesh_to_fit_mm": _mean(of("faust", "mesh", "scan_to_fit_mm")),
        "hard_v2v_mm": _mean(of("hard", "body_scanner", "v2v_mm")),
        "hard_mesh_v2v_mm": _mean(of("hard", "mesh", "v2v_mm")),
        "fit_s": statistics.median(fits) if fits else None,
        "register_total_s_median": statistics.median(totals) if totals else None,
        "cases": len(cases),
        "ok": len(ok),
        "failed": sum(c["status"] == "failed" for c in cases),
        "errors": sum(c["status"] == "error" for c in cases),
        "succeeded": share(cases),
        "succeeded_body_scanner": share(c for c in cases if c["profile"] in ("body_scanner", "mesh")),
        "succeeded_hard_scans": share(c for c in cases if c["kind"] == "hard" and c["profile"] != "mesh"),
        "succeeded_hard_meshes": share(c for c in cases if c["kind"] == "hard" and c["profile"] == "mesh"),
        "succeeded_faust": share(c for c in cases if c["kind"] == "faust"),
        "silent_failures": sum(c["silent_failure"] for c in cases),
    }
    for label in sorted({c["profile"] for c in cases if c["kind"] == "anny" and "angle" not in c and c["profile"] != "body_scanner"}):
        sel = [c for c in cases if c["kind"] == "anny" and c["profile"] == label]
        out.update(
            {
                f"{label}_anny_v2v_mm": _median(of("anny", label, "v2v_mm")),
                f"{label}_scan_to_fit_mm": _median(of("anny", label, "scan_to_fit_mm_cleaned")),
                f"{label}_register_s": _median([c["case_s"] for c in sel]),
                f"{label}_succeeded": share(sel),
                f"{label}_silent_failures": sum(c["silent_failure"] for c in sel),
            }
        )
    views = [c for c in cases if c["kind"] == "multiview"]
    if views:
        out.update(
            multiview_anny_v2v_mm=_median([c.get("v2v_mm") for c in views if c["status"] == "ok"]),
            multiview_succeeded=share(views),
            multiview_silent_failures=sum(c["silent_failure"] for c in views),
        )
    for label in sorted({c["profile"] for c in cases if "angle" in c}, key=lambda l: float(l.split("@")[1])):
        p = f"depth{label.split('@')[1]}_" if label.startswith("depth_camera@") else f"{label}_"
        sel = [c for c in cases if c["profile"] == label]
        out.update(
            {
                p + "anny_v2v_mm": _median(of("anny", label, "v2v_mm")),
                p + "anny_v2v_visible_mm": _median(of("anny", label, "v2v_visible_mm")),
                p + "anny_repose_mm": _mean(of("anny", label, "repose_lbs_mm")),
                p + "anny_repose_offsets_mm": _mean(of("anny", label, "repose_offsets_mm")),
                p + "faust_scan_to_fit_mm": _mean(of("faust", label, "scan_to_fit_mm")),
                p + "faust_scan_to_template_eucl": _mean(of("faust", label, "scan_to_template_eucl")),
                p + "unseen_share": _mean([c.get("unseen_share") for c in ok if c["profile"] == label]),
                p + "succeeded": share(sel),
                p + "silent_failures": sum(c["silent_failure"] for c in sel),
            }
        )
    return out


def format_body_table(result: dict) -> str:
    """The cases and the summary as text."""
    lines = [f"{'case':28s} {'profile':16s} {'status':7s} {'v2v':>6s} {'rep lbs':>7s} {'scan-fit':>8s} {'fit s':>6s}  ok?"]
    fmt = lambda v, w=7: f"{v:{w}.1f}" if isinstance(v, float) else f"{'-':>{w}s}"
    for c in result["cases"]:
        flag = "yes" if c["success"] else ("SILENT" if c["silent_failure"] else "no")
        scan_mm = c.get("scan_to_fit_mm", c.get("scan_to_fit_mm_cleaned"))
        line = f"{c.get('name', '?'):28s} {c['profile']:16s} {c['status']:7s} {fmt(c.get('v2v_mm'), 6)} {fmt(c.get('repose_lbs_mm'))} {fmt(scan_mm, 8)} {fmt(c.get('fit_s'), 6)}  {flag}"
        if c["status"] != "ok" and c.get("reasons"):
            line += f"  ({c['reasons'][0][:80]})"
        lines.append(line)
    s = result["summary"]
    lines.append("summary (mm; body-scanner cases unless named; depth_* for the depth camera):")
    lines += [f"  {k:30s} {v:.3f}" if isinstance(v, float) else f"  {k:30s} {v}" for k, v in s.items()]
    return "\n".join(lines)
