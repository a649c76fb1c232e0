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
                                 embedding or spectral units); ``correspondence_start.npz`` instead
                                 when a landmark-free start won (each point's closest point on it)
    landmarks.json               the template's landmarks read off the fitted body, as positions in the
                                 scan file's own frame and units (pass it back with --landmarks)
    residuals.npy                each cleaned scan point's distance to the fitted surface (m)
    correspondence.png, fit.png, residuals.png, reposed.png (upright in the fitted body's frame)
    summary.json, report.md

**Routes.** A fit starts from FUSE's map under a landmark labelling (route "fuse"), or from a
landmark-free start (:mod:`fusereg.body.start`): the body stood up in the scan in the poses people
are scanned in ("canonical"), or posed to the capture's joints given with ``joints`` ("joints").
When the labelling is given, or detected and sure (no runner-up within the detector's margins),
its fit is made at once, as before. Otherwise, or when that fit fails, every labelling up to
``max_attempts`` and every landmark-free start is fitted coarsely on one coarse cloud of the scan
and judged there, and the best are fitted at full size in turn (each in ``OUT/attempts/``,
sharing the nodes before them) until one is plausible, ``max_attempts`` fits were made, or
another would end past ``time_budget`` seconds (by the longest full fit so far): a fused
capture whose extremities cannot be found, or a cloud no labelling explains, no longer waits
for every hypothesis's full fit. When none is
plausible, the two best labellings are fitted once more with the landmark term
(``fit.landmark_weight`` = :data:`ANCHOR_WEIGHT`, in ``OUT/attempts/hK-anchored``): touching
limbs mix the geodesics and FUSE's map around the contact, while the extremities, when labelled
right, still say where the hands and feet are. ``summary.json`` says which route won (``route``)
and lists every attempt.

**Never silent.** Every fit is judged (:mod:`fusereg.body.plausibility`). Two plausible fits of
different starts whose bodies differ and whose scores lie within ``arbitration_margin`` of each
other leave the labelling undecided. A registration with no plausible fit, an undecided
labelling, or no route to a start has ``"status": "failed"`` and its ``reasons`` in
``summary.json`` and ``report.md`` (with the pictures of its best attempt, to see why), writes
none of the result files above, and ``fusereg register`` exits with code 3.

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
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from fusereg.body.model import NAMED_POSES
from fusereg.errors import ConfigError, LandmarkError
from fusereg.io import write_json, write_npz, write_text
from fusereg.pipeline.graph import shipped_graph

if TYPE_CHECKING:
    from fusereg.pipeline.runner import RunResult

__all__ = ["Registration", "register_scan", "prepare_template", "RESULTS", "ROUTES", "merge_view_files", "write_report", "GRAPH", "FAILED_EXIT_CODE", "ANCHOR_WEIGHT"]

log = logging.getLogger(__name__)

#: The graph ``register`` runs.
GRAPH = shipped_graph("scan_to_body")
#: Exit code of ``fusereg register`` when the registration failed its tests (2: bad input).
FAILED_EXIT_CODE = 3
#: The files a registration writes in its folder (module doc); caches such as run/ are kept.
RESULTS = (
    *("params.json", "params.npz", "fitted_body.ply", "scan_cleaned.ply", "reposed_lbs.ply", "reposed_offsets.ply", "landmarks.json", "residuals.npy"),
    *("correspondence.npz", "correspondence_fuse.npz", "correspondence_start.npz", "correspondence.png", "fit.png", "residuals.png", "reposed.png"),
    *("summary.json", "report.md", "views/merged.ply"),
)
#: Where a registration's fits may start (register_scan's ``routes``).
ROUTES = ("fuse", "start")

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
    joints: str | Path | None = None,
    time_budget: float = 150.0,
    routes: tuple[str, ...] = ROUTES,
    reuse: tuple[str | Path, ...] = (),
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
        joints: the capture's 3D joints file (:mod:`fusereg.landmarks.joints`), in the scan's frame
            and units: a start posed to them, and an anchor for its fit.
        time_budget: seconds within which fits are made: after the first full fit, another is
            begun only while more time is left than the longest full fit so far took; then the
            best verdict so far is reported (the outputs come on top).
        routes: where fits may start (:data:`ROUTES`): "fuse" (FUSE's map under the landmark
            labellings), "start" (the landmark-free starts of :mod:`fusereg.body.start`: the
            canonical poses, and the capture's joints when given).
        reuse: run folders whose valid node results are read instead of recomputed, e.g. the
            template's from :func:`prepare_template` for many scans.

    Returns the :class:`Registration`; ``registration.ok`` is False when it failed (module doc).
    """
    from fusereg.pipeline import load_graph

    if max_attempts < 1 or not 0 <= arbitration_margin < 1:
        raise ConfigError(f"max_attempts must be >= 1 and arbitration_margin in [0, 1), got {max_attempts}, {arbitration_margin}")
    if not time_budget > 0:
        raise ConfigError(f"time budget must be > 0 seconds, got {time_budget}")
    routes = tuple(routes)
    if not routes or any(r not in ROUTES for r in routes):
        raise ConfigError(f"routes {list(routes)}: choose one or more of {list(ROUTES)}")
    out_dir = Path(out_dir)
    paths = [Path(p) for p in scan] if isinstance(scan, (list, tuple)) else [Path(scan)]
    if not paths:
        raise ConfigError("register: no scan given")
    inputs, sets = _model_settings(body, model_path, gender, pose)
    inputs["scan"] = paths[0]
    if landmarks is not None:
        inputs["scan_landmarks"] = landmarks
    if joints is not None:
        inputs["joints"] = joints
    base = [sets, *overrides]
    load_graph(GRAPH, config, base)  # bad settings are refused before any work
    views = None
    if len(paths) > 1:
        inputs["scan"], views = merge_view_files(paths, out_dir / "views" / "merged.ply", aligned=views_aligned)

    def graph(a: Attempt):
        if a.route != "fuse":
            return load_graph(GRAPH, config, [*base, {"body_start": {"hypothesis": a.k}}]).rewired(START_WIRING)
        attempt = {"scan_landmarks": {"hypothesis": a.k}}
        if a.anchored:
            attempt["body_fit"] = {"fit": {"landmark_weight": ANCHOR_WEIGHT}}
        return load_graph(GRAPH, config, [*base, attempt])

    return _Attempts(graph, inputs, out_dir, threads, max_attempts, arbitration_margin, report, views, time_budget, routes, tuple(map(Path, reuse))).register()


def _model_settings(body: str, model_path, gender: str, pose) -> tuple[dict, dict]:
    """The graph inputs and typed settings the body model and target pose make."""
    inputs: dict[str, str | Path] = {}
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
    return inputs, sets


def prepare_template(
    out_dir: str | Path,
    *,
    body: str = "anny",
    model_path: str | Path | None = None,
    gender: str = "neutral",
    pose: str | Path = "T",
    config: str | Path | dict | None = None,
    overrides: tuple[str, ...] = (),
    threads: int | None = None,
) -> Path:
    """Make the template's nodes (shape, landmarks, embedding, flow) of the register graph in
    ``out_dir`` once, for many registrations to read (:func:`register_scan`'s ``reuse``), with
    the same settings as theirs. The template's embedding is built on the landmarks that a scan's
    detection labels, so the graph runs up to the template's flow on the template itself as its
    scan: every scan whose five landmarks are found then reads that flow (one with a hidden hand
    or foot makes its own, on four). Returns ``out_dir``."""
    from fusereg.pipeline import load_graph, run_graph
    from fusereg.shapes import save_shape

    out_dir = Path(out_dir)
    inputs, sets = _model_settings(body, model_path, gender, pose)
    graph = load_graph(GRAPH, config, [sets, *overrides])
    made = lambda nodes, given: run_graph(graph.subgraph(graph.upstream(nodes)), given, out_dir, report=False, threads=threads)
    model_inputs = {k: v for k, v in inputs.items() if k == "body_model"}
    template = made(["template"], model_inputs).value("template", "template")
    scan = save_shape(template, out_dir / "template_as_scan.ply")
    made(["template_flow"], {**model_inputs, "scan": scan})
    return Path(out_dir)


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

#: A landmark-free start (fusereg.body.start) feeds the fit in place of FUSE's map and labelling.
START_WIRING = {
    "correspondence.correspondence": "body_start.correspondence",
    "scan_landmarks.landmarks": "body_start.landmarks",
    "scan_landmarks.scan_embedding": "body_start.landmarks",
    "scan_landmarks.template_embedding": "template.landmarks",
    "scan_landmarks.report": "body_start.report",
    "body_fit:start": "body_start.start",  # the fit starts from the start's body, not from rest
}
# What a whole run makes, whatever its route (its start's node is added).
_MADE = ("summary", "final_correspondence", "fit_landmarks", *(n for n in _COPIED if n != "correspondence"), *_PICTURES)


@dataclasses.dataclass(frozen=True)
class Attempt:
    """One fit a registration may make: FUSE's map under the ``k``-th landmark labelling (route
    "fuse"; ``anchored``: with the landmark term), or the ``k``-th landmark-free start (route
    "canonical" or "joints", :mod:`fusereg.body.start`)."""

    route: str
    k: int
    anchored: bool = False

    @property
    def name(self) -> str:
        if self.route != "fuse":
            return f"start{self.k}"
        return f"h{self.k}" + ("-anchored" if self.anchored else "")

    @property
    def start_node(self) -> str:
        return "correspondence" if self.route == "fuse" else "body_start"

    def to_dict(self, summary: dict) -> dict:
        return {"route": self.route, "hypothesis": self.k, "anchored": self.anchored, "status": summary["status"], "score": summary["check_score"], "reasons": summary["reasons"]}


_FIRST = Attempt("fuse", 0)


@dataclasses.dataclass
class _Attempts:
    """The attempts of one registration (module doc)."""

    graph: object
    inputs: dict
    out_dir: Path
    threads: int | None
    max_attempts: int
    margin: float
    report: bool
    views: dict | None = None
    time_budget: float = 150.0
    routes: tuple[str, ...] = ("fuse", "start")
    shared: tuple[Path, ...] = ()  # other registrations' folders to read (prepare_template)
    t0: float = dataclasses.field(default_factory=time.perf_counter)
    folders: list = dataclasses.field(default_factory=list)
    fit_seconds: list = dataclasses.field(default_factory=list)  # of the full fits after the first run

    def folder(self, a: Attempt) -> Path:
        return self.out_dir / "run" if a == _FIRST else self.out_dir / "attempts" / a.name

    def run(self, a: Attempt, nodes) -> RunResult:
        """Run the nodes ``nodes`` need of attempt ``a``'s graph in its folder, reading what any
        earlier attempt already made."""
        from fusereg.pipeline import run_graph

        graph = self.graph(a)
        graph = graph.subgraph(graph.upstream(nodes))
        folder = self.folder(a)
        reuse = tuple(f for f in [self.out_dir / "run", *self.folders] if f != folder) + self.shared
        inputs = {k: v for k, v in self.inputs.items() if k in graph.inputs}  # those these nodes read
        run = run_graph(graph, inputs, folder, reuse=reuse, report=False, threads=self.threads)
        if folder not in self.folders:
            self.folders.append(folder)
        return run

    def judge(self, a: Attempt):
        """Run an attempt up to its verdict: (run, summary)."""
        t = time.perf_counter()
        run = self.run(a, ["summary"])
        if a != _FIRST:  # the first run holds the cleanup, the geodesics and the flows too
            self.fit_seconds.append(time.perf_counter() - t)
        return run, run.value("summary")

    def left(self) -> float:
        return self.time_budget - (time.perf_counter() - self.t0)

    def room(self) -> bool:
        """Whether another full fit would end within the budget, by the longest one so far."""
        return self.left() > max(self.fit_seconds, default=0.0)

    def register(self) -> Registration:
        from fusereg.body.start import BodyStart
        from fusereg.pipeline.runner import NodeError

        tried: list = []  # (attempt, run, summary)
        ok = lambda: [t for t in tried if t[2]["status"] == "ok"]
        labelling, no_labelling = None, "the fuse route is off"
        try:
            if "fuse" in self.routes:
                labelling = self.run(_FIRST, ["scan_landmarks"]).value("scan_landmarks", "report")
        except NodeError as exc:
            if not isinstance(exc.__cause__, LandmarkError):
                raise
            log.info("no landmark labelling (%s): landmark-free starts only", exc.__cause__)
            no_labelling = str(exc.__cause__)
        detected = labelling is not None and labelling.get("source") == "detected"
        within = labelling.get("alternatives", 0) if labelling else 0
        # 1. FUSE's map, at once, when the labelling is given or the detector is sure of it.
        if labelling is not None and (not detected or within == 0):
            tried.append((_FIRST, *self.judge(_FIRST)))
        # 2. Otherwise (or when it failed): every route's start fitted coarsely, the best fitted
        # at full size, in turn, while none is plausible and time is left.
        if not ok():
            candidates = []
            if detected:
                for k in range(min(self.max_attempts, within + 1)):
                    a = Attempt("fuse", k)
                    if any(t[0] == a for t in tried):
                        continue
                    try:
                        coarse = self.run(a, ["coarse_fit"]).value("coarse_fit")
                    except NodeError as exc:  # e.g. fewer hypotheses than asked for
                        log.info("landmark hypothesis %d: %s", k, exc)
                        break
                    candidates.append((a, BodyStart.from_dict(coarse)))
            if "start" in self.routes:
                starts = self.run(_FIRST, ["body_starts"]).value("body_starts")["starts"]
                candidates += [(Attempt(d["route"], j), BodyStart.from_dict(d)) for j, d in enumerate(starts)]
            candidates.sort(key=lambda c: (not c[1].verdict.ok, c[1].score))
            for a, start in candidates:
                log.info("start %s (%s): coarse fit %s, score %.1f", a.name, start.route, start.verdict.status, start.score)
            plausible_at = None  # the coarse score of the first start whose full fit passed
            for a, start in candidates[: self.max_attempts]:
                if plausible_at is not None and (not start.verdict.ok or start.score > (1 + self.margin) * plausible_at):
                    break  # else a rival about as good: fitted too, to tell them apart (module doc)
                if tried and not self.room():
                    log.warning("time budget of %.0f s spent after %d fit(s)", self.time_budget, len(tried))
                    break
                tried.append((a, *self.judge(a)))
                if plausible_at is None and tried[-1][2]["status"] == "ok":
                    plausible_at = start.score
        # 3. Touching limbs mix the geodesics and FUSE's map there; the extremities, when right,
        # still anchor the fit: the two best labellings again, with the landmark term.
        if not ok() and self.room():
            fused = sorted((t for t in tried if t[0].route == "fuse"), key=lambda t: t[2]["check_score"])
            for t in fused[:2]:
                if not self.room():
                    break
                a = Attempt("fuse", t[0].k, anchored=True)
                tried.append((a, *self.judge(a)))
        if not tried:
            return self.failed([f"no landmark labelling ({no_labelling}) and no other route"], [], None)
        return self.conclude(tried)

    def conclude(self, tried: list) -> Registration:
        """The best attempt run whole and exported, or the registration failed (module doc)."""
        from fusereg.pipeline import run_graph

        attempts = [a.to_dict(s) for a, _, s in tried]
        for (a, _, s), row in zip(tried, attempts):
            why = "; " + "; ".join(row["reasons"]) if row["reasons"] else ""
            log.info("%s: %s (score %.1f)%s", _described(a), row["status"], row["score"], why)
        ok = sorted((t for t in tried if t[2]["status"] == "ok"), key=lambda t: t[2]["check_score"])
        reasons = []
        if not ok:
            best = min(tried, key=lambda t: t[2]["check_score"])
            reasons = [f"no plausible fit among {len(tried)} attempt(s); the best ({_described(best[0])}) failed because:"] + list(best[2]["reasons"])
        else:
            best = ok[0]
            if len(ok) > 1 and ok[1][0] != best[0] and ok[1][2]["check_score"] < (1 + self.margin) * best[2]["check_score"] and self._differ(best[1], ok[1][1]):
                scores = f"scores {best[2]['check_score']:.1f} and {ok[1][2]['check_score']:.1f}"
                reasons = [f"{_described(best[0])} and {_described(ok[1][0])} fit different bodies equally well ({scores}): the labelling is undecided"]
        chosen = best[0]
        graph = self.graph(chosen)
        reuse = tuple(f for f in self.folders if f != self.out_dir / "run") + self.shared
        graph = graph.subgraph(graph.upstream([*_MADE, chosen.start_node]))
        inputs = {k: v for k, v in self.inputs.items() if k in graph.inputs}
        run = run_graph(graph, inputs, self.out_dir / "run", reuse=reuse, threads=self.threads)
        summary = run.value("summary") | {"attempts": attempts, "route": chosen.route, "chosen_hypothesis": chosen.k, "anchored": chosen.anchored}
        summary["seconds"] = round(time.perf_counter() - self.t0, 1)
        if self.views is not None:
            summary["views"] = self.views
        summary["input"] = input_summary(run.value("cleaned", "report"))
        if reasons:
            return self.failed(reasons, attempts, run, summary)
        return _export(run, self.out_dir, summary, self.report, chosen.start_node)

    @staticmethod
    def _differ(run_a, run_b, limit: float = 0.03) -> bool:
        """Whether two attempts fitted bodies more than ``limit`` m apart (mean vertex distance)."""
        a, b = (r.value("body_fit").vertices for r in (run_a, run_b))
        return float(np.linalg.norm(a - b, axis=1).mean()) > limit

    def failed(self, reasons: list[str], attempts: list, run, summary: dict | None = None) -> Registration:
        """Write the failure's summary, report and (with a run) its pictures; nothing else."""
        summary = (summary or {}) | {"status": "failed", "reasons": reasons, "attempts": attempts}
        summary.setdefault("seconds", round(time.perf_counter() - self.t0, 1))
        if self.views is not None:
            summary["views"] = self.views
        log.warning("registration failed: %s", "; ".join(reasons))
        files = {}
        if run is not None:
            for node, name in _PICTURES.items():
                files[name] = run.export(node, self.out_dir / name)
        files["summary.json"] = write_json(self.out_dir / "summary.json", summary)
        return _done(Registration(self.out_dir, files, summary, run), self.report)


def _described(a: Attempt) -> str:
    """An attempt in words: 'landmark hypothesis 1 (anchored)', 'the canonical start 0'."""
    if a.route == "fuse":
        return f"landmark hypothesis {a.k}{' anchored' if a.anchored else ''}"
    return f"the {a.route} start {a.k}"


def _done(registration: Registration, report: bool) -> Registration:
    """The registration, with its ``report.md`` written unless the caller writes its own."""
    if report:
        registration.write_report()
    return registration


def _export(run: RunResult, out_dir: Path, summary: dict, report: bool, start_node: str = "correspondence") -> Registration:
    """Gather the run's results under readable names (module doc); the start's map is
    ``correspondence_fuse.npz`` from FUSE, ``correspondence_start.npz`` from a body start."""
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
    copied = {k: v for k, v in _COPIED.items() if k != "correspondence"}
    copied[start_node] = "correspondence_fuse.npz" if start_node == "correspondence" else "correspondence_start.npz"
    for node, name in (copied | _PICTURES).items():
        files[name] = run.export(node, out_dir / name, output="correspondence" if node == start_node else None)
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


#: Each route's start, in words (report.md).
_ROUTES = {
    "fuse": "FUSE's map onto the template under a landmark labelling",
    "canonical": "the body stood up in the scan in a pose people are scanned in, no landmarks",
    "joints": "a pose fitted to the capture's joints",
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
    noise, limits = summary.get("noise"), summary.get("checks", {}).get("limits_mm")
    if noise and limits and noise.get("thickness_p90") is None:
        lines += ["Capture noise: not measured (the cleaned scan is too sparse: fewer than a dozen points within 2 cm); the documented distance limits apply.", ""]
    elif noise and limits:
        lines += [
            f"Capture noise: the surface spreads {1000 * noise['thickness_p90']:.1f} mm (90th percentile of the local thickness; median "
            f"{1000 * noise['thickness_median']:.1f} mm), plane residual {1000 * noise['plane_rms_median']:.1f} mm. Distance limits for it: mean "
            f"{limits['mean_distance']:.0f} mm, far {limits['far']:.0f} mm, misplaced {limits['misplaced']:.0f} mm, around an extremity "
            f"{limits['part_distance']:.0f} mm (15 / 30 / 100 / 25 mm up to a 10 mm spread; the shape tests stay as they are).",
            "",
        ]
    lm = summary.get("landmarks")
    if lm:
        parts = ", ".join(f"{k} {v:.2f}" for k, v in lm.get("parts", {}).items())
        lines += [f"Landmarks: {lm.get('source')}, confidence {lm.get('confidence', 1.0):.2f}" + (f" ({parts})" if parts else "") + "."]
        if summary.get("route"):
            lines.append(f"Route: {summary['route']} (the fit started from {_ROUTES.get(summary['route'], summary['route'])}).")
        for a in summary.get("attempts", []):
            why = f": {'; '.join(a['reasons'])}" if a["reasons"] else ""
            anchored = " (anchored by the landmarks)" if a.get("anchored") else ""
            what = f"labelling hypothesis {a['hypothesis']}" if a.get("route", "fuse") == "fuse" else f"{a['route']} start {a['hypothesis']}"
            lines.append(f"- {what}{anchored}: {a['status']}, score {a['score']:.1f}{why}")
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
    return write_text(path, "\n".join(lines) + "\n")
