"""``fusereg register``: a user's scan -> fitted body and re-posed scan, under readable names.

Runs ``pipelines/scan_to_body.yaml`` (cached node by node under ``OUT/run``, so a rerun with a
changed setting recomputes only what depends on it) and gathers its results into ``OUT``:

    params.json, params.npz      fitted body parameters (model, shape, pose, rotation, translation, scale)
    fitted_body.ply              the fitted body mesh
    scan_cleaned.ply             the scan after cleanup (a mesh stays a mesh), coloured by its template points
    reposed_lbs.ply              the scan in the target pose, inverse-then-forward skinning
    reposed_offsets.ply          the same with the paper's per-point offsets
    correspondence.npz           the correspondence the fit gives: each cleaned scan point's template
                                 triangle, barycentric, template point, nearest template vertex,
                                 distance to the fitted body (m) and confidence
    correspondence_fuse.npz      the FUSE map that started the fit (refined on the eigenfunctions with
                                 ``correspondence.refine.method=shells``; same fields; distance in
                                 embedding or spectral units)
    landmarks.json               the template's landmarks read off the fitted body, as positions in the
                                 scan file's own frame and units (pass it back with --landmarks)
    residuals.npy                each cleaned scan point's distance to the fitted surface (m)
    correspondence.png, fit.png, residuals.png, reposed.png
    summary.json, report.md

**Never silent.** Every fit is judged (:mod:`fusereg.body.plausibility`), and a landmark labelling in
doubt is acted on: when the detector's runner-up hypotheses lie within its margins, or the fit
of the best one fails the tests, the runner-ups are fitted too (up to ``max_attempts``, each in
``OUT/attempts/hK``, sharing the nodes before the landmarks) and the best plausible fit wins.
When none is plausible, the two best labellings are fitted once more with the landmark term
(``fit.landmark_weight`` = :data:`ANCHOR_WEIGHT`, in ``OUT/attempts/hK-anchored``): touching
limbs mix the geodesics and FUSE's map around the contact, while the extremities, when labelled
right, still say where the hands and feet are. Two plausible fits of different labellings whose
bodies differ and whose scores lie within ``arbitration_margin`` of each other leave the
labelling undecided. A registration with no plausible fit, an undecided labelling, or no five
extremities to label has ``"status": "failed"`` and its ``reasons`` in ``summary.json`` and
``report.md`` (with the pictures of its best attempt, to see why), writes none of the result
files above, and ``fusereg register`` exits with code 3.

**Several views.** Given several scans of one still person (one depth camera, the person
turning in front of it), each is cleaned on its own, they are aligned rigidly into the first
one's frame (:mod:`fusereg.scan.views`: a turn search with Open3D's ICP, ranked by what each
camera saw), and the merged cloud (``OUT/views/merged.ply``, in metres) is registered like one
scan; ``summary.json`` has the alignment under ``views``. Views that cannot be aligned (too
little shared surface, or a placement another camera contradicts) are refused with that reason.
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from fusereg.body.model import NAMED_POSES
from fusereg.errors import ConfigError, LandmarkError
from fusereg.io import atomic_path, write_json, write_npz
from fusereg.pipeline.graph import shipped_graph

if TYPE_CHECKING:
    from fusereg.pipeline.runner import RunResult

__all__ = ["Registration", "register_scan", "merge_view_files", "write_report", "GRAPH", "FAILED_EXIT_CODE", "ANCHOR_WEIGHT"]

log = logging.getLogger(__name__)

#: The graph ``register`` runs.
GRAPH = shipped_graph("scan_to_body")
#: Exit code of ``fusereg register`` when the registration failed its tests (2: bad input).
FAILED_EXIT_CODE = 3

_PICTURES = {"correspondence_picture": "correspondence.png", "fit_picture": "fit.png", "residual_picture": "residuals.png", "reposed_picture": "reposed.png"}
# Node outputs the results are, under readable names: node -> file (as the node wrote it).
_COPIED = {
    "reposed_lbs": "reposed_lbs.ply",
    "reposed_offsets": "reposed_offsets.ply",
    "colored_scan": "scan_cleaned.ply",
    "final_correspondence": "correspondence.npz",
    "correspondence": "correspondence_fuse.npz",
    "residuals": "residuals.npy",
}
# What an attempt needs to be judged: everything up to the verdict, no pictures, no re-posing.
_JUDGED = (
    "raw_scan",
    "cleaned",
    "template",
    "scan_landmarks",
    "scan_gfe",
    "template_gfe",
    "template_flow",
    "scan_flow",
    "correspondence",
    "body_fit",
    "verdict",
    "summary",
)


@dataclasses.dataclass(frozen=True)
class Registration:
    """What :func:`register_scan` wrote.

    Attributes:
        out_dir: the output folder.
        files: short name -> path of each result (see module doc).
        summary: ``summary.json``: the fit's figures, ``status`` ("ok" or "failed"), ``reasons``
            and the ``attempts`` made.
        run: the pipeline run of the chosen attempt, None when no fit was made; its nodes'
            results through ``run.value(node)`` (e.g. ``run.value("body_fit")``, a BodyFit).
    """

    out_dir: Path
    files: dict
    summary: dict
    run: RunResult | None

    @property
    def ok(self) -> bool:
        return self.summary.get("status") == "ok"

    @property
    def reasons(self) -> list[str]:
        return list(self.summary.get("reasons", []))

    def write_report(self, extra: str = "") -> Path:
        """Write ``report.md`` (:func:`write_report`), with ``extra`` (Markdown) before the fit's
        section, e.g. a job's own figures; adds it to ``files``."""
        self.files["report.md"] = write_report(self.out_dir / "report.md", self.summary, self.run, extra)
        return self.files["report.md"]


def register_scan(
    scan: str | Path | list,
    out_dir: str | Path,
    *,
    body: str = "anny",
    model_path: str | Path | None = None,
    gender: str = "neutral",
    pose: str | Path = "T",
    landmarks: str | Path | None = None,
    config: str | Path | dict | None = None,
    overrides: tuple[str, ...] = (),
    threads: int | None = None,
    max_attempts: int = 3,
    arbitration_margin: float = 0.1,
    report: bool = True,
    views_aligned: bool = False,
) -> Registration:
    """Register ``scan`` to a body model and re-pose it (module doc).

    Args:
        scan: the raw scan file, or a list of files: views of one still person (module doc).
        out_dir: where results go (``out_dir/run`` keeps the pipeline's nodes).
        body: "anny" (default, needs nothing) or "smplx" (needs ``model_path``).
        model_path: SMPL-X model folder or .npz file.
        gender: SMPL-X model gender.
        pose: target pose: "T", "A", "rest", or a pose JSON file (see :mod:`fusereg.body.model`).
        landmarks: the scan's landmarks JSON, instead of detecting them.
        config, overrides: settings for the graph's nodes, as for ``fusereg run``.
        threads: torch CPU threads.
        max_attempts: landmark labellings fitted at most (module doc).
        arbitration_margin: two plausible fits of different bodies whose scores differ by less
            than this share leave the labelling undecided.
        report: write ``report.md``; a job that adds its own section leaves it to
            :meth:`Registration.write_report`.
        views_aligned: several views are already in one frame (a calibrated rig): merged as they are.

    Returns the :class:`Registration`; ``registration.ok`` is False when it failed (module doc).
    """
    from fusereg.pipeline import load_graph

    if max_attempts < 1 or not 0 <= arbitration_margin < 1:
        raise ConfigError(f"max_attempts must be >= 1 and arbitration_margin in [0, 1), got {max_attempts}, {arbitration_margin}")
    out_dir = Path(out_dir)
    paths = [Path(p) for p in scan] if isinstance(scan, (list, tuple)) else [Path(scan)]
    if not paths:
        raise ConfigError("register: no scan given")
    inputs: dict[str, str | Path] = {"scan": paths[0]}
    # Typed settings in the --set layer, before the user's items (which may override them).
    sets = {"body": body, "gender": gender}
    if body == "smplx":
        from fusereg.body.smplx_model import model_file

        inputs["body_model"] = model_file(model_path, gender)
    elif model_path is not None:
        raise ConfigError(f"--model-path is for --body smplx; the {body} model needs no files")
    if str(pose) in NAMED_POSES:
        sets["pose"] = str(pose)
    elif Path(pose).is_file():
        inputs["pose_file"] = pose
    else:
        raise ConfigError(f"pose {str(pose)!r}: neither a named pose {list(NAMED_POSES)} nor a pose file")
    if landmarks is not None:
        inputs["scan_landmarks"] = landmarks
    base = [sets, *overrides]
    load_graph(GRAPH, config, base)  # bad settings are refused before any work
    views = None
    if len(paths) > 1:
        inputs["scan"], views = merge_view_files(paths, out_dir / "views" / "merged.ply", aligned=views_aligned)

    def graph(k: int, anchored: bool):
        attempt = {"scan_landmarks": {"hypothesis": k}}
        if anchored:
            attempt["body_fit"] = {"fit": {"landmark_weight": ANCHOR_WEIGHT}}
        return load_graph(GRAPH, config, [*base, attempt])

    return _Attempts(graph, inputs, out_dir, threads, max_attempts, arbitration_margin, report, views).register()


def merge_view_files(paths: list[Path], out_path: Path, aligned: bool = False) -> tuple[Path, dict]:
    """Clean each view file, align the views (:func:`fusereg.scan.views.align_views`), write the
    merged cloud to ``out_path`` (metres, the first view's frame); (its path, the alignment)."""
    from fusereg.scan.cleanup import clean_point_cloud
    from fusereg.scan.views import align_views, merge_views
    from fusereg.shapes import PointCloud, load_raw_scan, save_shape

    clouds = []
    for path in paths:
        shape, _ = load_raw_scan(path)
        cloud, _ = clean_point_cloud(PointCloud(shape.points, getattr(shape, "normals", None), name=path.stem))
        clouds.append(cloud)
    alignment = align_views(clouds, aligned=aligned)
    merged = merge_views(clouds, alignment, name=out_path.stem)
    save_shape(merged, out_path)
    info = {"files": [str(p) for p in paths], "points": [len(c.points) for c in clouds], "aligned_as_given": aligned, **alignment.to_dict()}
    log.info("%d views aligned into %s", len(paths), out_path)
    return out_path, info


#: Weight of the landmark term in the anchored attempts (module doc).
ANCHOR_WEIGHT = 1.0


@dataclasses.dataclass
class _Attempts:
    """The attempts of one registration (module doc); an attempt is (hypothesis, anchored)."""

    graph: object
    inputs: dict
    out_dir: Path
    threads: int | None
    max_attempts: int
    margin: float
    report: bool
    views: dict | None = None

    def folder(self, k: int, anchored: bool = False) -> Path:
        if k == 0 and not anchored:
            return self.out_dir / "run"
        return self.out_dir / "attempts" / (f"h{k}-anchored" if anchored else f"h{k}")

    def judge(self, k: int, anchored: bool = False):
        """Run an attempt up to its verdict: (run, summary)."""
        from fusereg.pipeline import run_graph

        reuse = tuple(f for f in (self.out_dir / "run", self.folder(k)) if f != self.folder(k, anchored))
        run = run_graph(self.graph(k, anchored).subgraph(_JUDGED), self.inputs, self.folder(k, anchored), reuse=reuse, report=False, threads=self.threads)
        return run, run.value("summary")

    def register(self) -> Registration:
        from fusereg.pipeline import run_graph
        from fusereg.pipeline.runner import NodeError

        try:
            first, summary = self.judge(0)
        except NodeError as exc:
            if isinstance(exc.__cause__, LandmarkError):
                return self.failed([f"no landmark labelling: {exc.__cause__}"], [], None)
            raise
        tried = [((0, False), first, summary)]
        detected = summary["landmarks"].get("source") == "detected"
        within = summary["landmarks"].get("alternatives", 0)
        plausible = lambda: any(s["status"] == "ok" for _, _, s in tried)
        k = 1
        while detected and k < self.max_attempts and (k <= within or not plausible()):
            try:
                run, s = self.judge(k)
            except NodeError as exc:  # e.g. fewer hypotheses than asked for
                log.info("attempt with hypothesis %d: %s", k, exc)
                break
            tried.append(((k, False), run, s))
            k += 1
        if not plausible():
            # Touching limbs mix the geodesics and FUSE's map there; the extremities, when right,
            # still anchor the fit: the two best labellings again, with the landmark term.
            for (k, _), _, _ in sorted(tried, key=lambda t: t[2]["check_score"])[:2]:
                run, s = self.judge(k, anchored=True)
                tried.append(((k, True), run, s))
        attempts = [{"hypothesis": k, "anchored": a, "status": s["status"], "score": s["check_score"], "reasons": s["reasons"]} for (k, a), _, s in tried]
        for a in attempts:
            why = "; " + "; ".join(a["reasons"]) if a["reasons"] else ""
            log.info("landmark hypothesis %d%s: %s (score %.1f)%s", a["hypothesis"], " (anchored)" if a["anchored"] else "", a["status"], a["score"], why)
        ok = sorted((t for t in tried if t[2]["status"] == "ok"), key=lambda t: t[2]["check_score"])
        reasons = []
        if not ok:
            best = min(tried, key=lambda t: t[2]["check_score"])
            (k, a), _, s = best
            which = f"landmark hypothesis {k}{' anchored' if a else ''}"
            reasons = [f"no plausible fit among {len(tried)} attempt(s); the best ({which}) failed because:"] + list(s["reasons"])
        else:
            best = ok[0]
            if len(ok) > 1 and ok[1][0][0] != best[0][0] and ok[1][2]["check_score"] < (1 + self.margin) * best[2]["check_score"] and self._differ(best[1], ok[1][1]):
                scores = f"scores {best[2]['check_score']:.1f} and {ok[1][2]['check_score']:.1f}"
                reasons = [f"landmark hypotheses {best[0][0]} and {ok[1][0][0]} fit different bodies equally well ({scores}): the labelling is undecided"]
        (chosen, anchored) = best[0]
        reuse = (self.folder(chosen, anchored),) if (chosen, anchored) != (0, False) else ()
        run = run_graph(self.graph(chosen, anchored), self.inputs, self.out_dir / "run", reuse=reuse, threads=self.threads)
        summary = run.value("summary") | {"attempts": attempts, "chosen_hypothesis": chosen, "anchored": anchored}
        if self.views is not None:
            summary["views"] = self.views
        summary["input"] = input_summary(run.value("cleaned", "report"))
        if reasons:
            return self.failed(reasons, attempts, run, summary)
        return _export(run, self.out_dir, summary, self.report)

    @staticmethod
    def _differ(run_a, run_b, limit: float = 0.03) -> bool:
        """Whether two attempts fitted bodies more than ``limit`` m apart (mean vertex distance)."""
        a, b = (r.value("body_fit").vertices for r in (run_a, run_b))
        return float(np.linalg.norm(a - b, axis=1).mean()) > limit

    def failed(self, reasons: list[str], attempts: list, run, summary: dict | None = None) -> Registration:
        """Write the failure's summary, report and (with a run) its pictures; nothing else."""
        summary = (summary or {}) | {"status": "failed", "reasons": reasons, "attempts": attempts}
        if self.views is not None:
            summary["views"] = self.views
        log.warning("registration failed: %s", "; ".join(reasons))
        files = {}
        if run is not None:
            for node, name in _PICTURES.items():
                files[name] = run.export(node, self.out_dir / name)
        files["summary.json"] = write_json(self.out_dir / "summary.json", summary)
        return _done(Registration(self.out_dir, files, summary, run), self.report)


def _done(registration: Registration, report: bool) -> Registration:
    """The registration, with its ``report.md`` written unless the caller writes its own."""
    if report:
        registration.write_report()
    return registration


def _export(run: RunResult, out_dir: Path, summary: dict, report: bool) -> Registration:
    """Gather the run's results under readable names (module doc)."""
    from fusereg.shapes import save_shape

    fit = run.value("body_fit")
    files = {}
    params = fit.params
    # The summary's copy also names shape values and joints (the summary stage built the model).
    files["params.json"] = write_json(out_dir / "params.json", summary["params"])
    files["params.npz"] = write_npz(
        out_dir / "params.npz",
        shape=params.shape,
        pose=params.pose,
        rotation=params.rotation,
        translation=params.translation,
        scale=np.float64(params.scale),
        model=np.array(params.model),
    )
    files["fitted_body.ply"] = save_shape(fit.mesh(), out_dir / "fitted_body.ply")
    files["landmarks.json"] = write_json(out_dir / "landmarks.json", _landmarks_file(run.value("fit_landmarks"), run.value("cleaned", "report")))
    for node, name in (_COPIED | _PICTURES).items():
        files[name] = run.export(node, out_dir / name)
    files["summary.json"] = write_json(out_dir / "summary.json", summary)
    return _done(Registration(out_dir, files, summary, run), report)


def input_summary(cleanup: dict) -> dict:
    """What the user must know of how the input was read: its units (every output is in metres,
    but ``landmarks.json``), and what cleanup dropped or changed."""
    out = {k: cleanup[k] for k in ("units", "units_how", "scale", "representation", "note", "input_points", "final_points") if k in cleanup}
    out["dropped_non_finite"] = int(cleanup.get("dropped_non_finite", 0))
    return out


def _input_lines(info: dict | None) -> list[str]:
    """report.md's lines on the input: units always (a scan in mm gives outputs in metres)."""
    if not info:
        return []
    how = "detected" if info.get("units_how") == "auto" else "given"
    lines = [f"Input: units {info['units']} ({how})"]
    if info["units"] != "m":
        lines[0] += f", scaled by {info['scale']:g}: every output is in metres, except landmarks.json (in the scan's {info['units']})"
    lines[0] += f"; {info.get('input_points')} points -> {info.get('final_points')} after cleanup, as a {info.get('representation', 'cloud')}."
    if info.get("note"):
        lines.append(f"Cleanup: {info['note']}.")
    if info.get("dropped_non_finite"):
        lines.append(f"Cleanup dropped {info['dropped_non_finite']} points with NaN or Inf coordinates.")
    return lines + [""]


def _landmarks_file(fitted: dict, cleanup: dict) -> dict:
    """landmarks.json: the fitted body's landmarks as positions in the scan file's frame and units
    (the cleaned scan is the file's, scaled to metres), in the landmarks file format."""
    scale = float(cleanup["scale"])
    positions = {n: [round(c / scale, 6) for c in p] for n, p in zip(fitted["names"], fitted["positions"])}
    return {
        "landmarks": positions,
        "order": fitted["names"],
        "units": cleanup["units"],
        "source": "the template's landmarks read off the fitted body (fusereg register)",
        "scan_cleaned_indices": dict(zip(fitted["names"], fitted["scan_indices"])),
        "scan_distance_mm": dict(zip(fitted["names"], fitted["scan_distance_mm"])),
    }


def write_report(path: Path, summary: dict, run: RunResult | None, extra: str = "") -> Path:
    """``report.md``: the status first, then the fit's figures and pictures (when there is a fit)."""
    status = summary.get("status", "ok")
    lines = [f"# Scan registration: {summary.get('model', 'body')} body", "", f"**Status: {status}**", ""]
    if summary.get("reasons"):
        lines += [f"- {r}" for r in summary["reasons"]] + [""]
    if status != "ok":
        lines += ["This registration is not to be used: no result files were written. The pictures show its best attempt.", ""]
    lines += _input_lines(summary.get("input"))
    views = summary.get("views")
    if views:
        rows = "\n".join(
            f"| {Path(f).name} | {fit:.3f} | {rmse:.1f} | {v:.3f} |"
            for f, fit, rmse, v in zip(views["files"], views["fitness"], views["rmse_mm"], views["free_space_violation"])
        )
        lines += [
            f"**{len(views['files'])} views** of one still person, aligned into the first one's frame (views/merged.ply):",
            "",
            "| view | share of its points on the view before | RMS (mm) | contradicting another camera |",
            "|---|---|---|---|",
            rows,
            "",
        ]
    if summary.get("one_view"):
        unseen = summary.get("unseen_share")
        share = f"{unseen:.0%} of the fitted body" if isinstance(unseen, float) else "the far side"
        lines += [
            f"**One view**: the scan sees the body from one side. {share[0].upper() + share[1:]} has no scan point within 3 cm: "
            "there the body is the model's guess from its shape and pose priors (blue in residuals.png), and the checks judge the side the camera saw.",
            "",
        ]
    lm = summary.get("landmarks")
    if lm:
        parts = ", ".join(f"{k} {v:.2f}" for k, v in lm.get("parts", {}).items())
        lines += [f"Landmarks: {lm.get('source')}, confidence {lm.get('confidence', 1.0):.2f}" + (f" ({parts})" if parts else "") + "."]
        for a in summary.get("attempts", []):
            why = f": {'; '.join(a['reasons'])}" if a["reasons"] else ""
            anchored = " (anchored by the landmarks)" if a.get("anchored") else ""
            lines.append(f"- labelling hypothesis {a['hypothesis']}{anchored}: {a['status']}, score {a['score']:.1f}{why}")
        lines.append("")
    lines.append(extra)
    if "scan_to_surface_mm" in summary:
        s, r = summary["scan_to_surface_mm"], summary["correspondence_residual_mm"]
        c = summary.get("checks", {})
        parts = ", ".join(f"{k} {v:.1f}" for k, v in c.get("part_distance_mm", {}).items() if v is not None)
        lines.append(f"""## Fit

| figure | value |
|---|---|
| scan points | {summary["points"]} |
| scan to fitted surface, mean / median / 95th percentile (mm) | {s["mean"]:.1f} / {s["median"]:.1f} / {s["p95"]:.1f} |
| share of scan points more than 3 cm from the fit | {c.get("far_share", float("nan")):.3f} |
| share of the fitted body more than 3 cm from the scan (seen parts) | {c.get("uncovered_share", float("nan")):.3f} |
| share of the fitted body with no scan point within 3 cm (the model's guess) | {c.get("unseen_share", float("nan")):.3f} |
| around each extremity, scan to fit (mm) | {parts} |
| scan point to its FUSE body point, mean / median (mm) | {r["mean"]:.1f} / {r["median"]:.1f} |
| fit time (s) | {summary["fit_seconds"]:.1f} |

![scan over the fitted body](fit.png)

![scan to fitted surface, mm](residuals.png)

## Correspondence with the template (from the fit)

![template colours on the scan](correspondence.png)

## The scan re-posed (inverse-then-forward skinning)

![re-posed scan](reposed.png)
""")
    if run is not None:
        times = "\n".join(f"| {name} | {res.status} | {res.seconds:.2f} |" for name, res in run.nodes.items())
        lines.append(f"## Pipeline nodes\n\n| node | status | seconds |\n|---|---|---|\n{times}\n")
    if status == "ok":
        lines.append(
            "Files: params.json / params.npz (fitted parameters), fitted_body.ply, scan_cleaned.ply, reposed_lbs.ply, "
            "reposed_offsets.ply, correspondence.npz (from the fit), correspondence_fuse.npz (FUSE), landmarks.json, residuals.npy, summary.json."
        )
    with atomic_path(path) as tmp:
        Path(tmp).write_text("\n".join(lines) + "\n")
    return path
