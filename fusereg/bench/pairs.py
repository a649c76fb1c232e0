"""Pairs through the fits: register every shape of a dataset, then map every pair through them.

Each shape of a dataset with known correspondence (e.g. FAUST registrations: vertex i is vertex
i on every shape) is registered as a user would register it (``fusereg register``: automatic
landmarks, the Anny model), either as the mesh itself (``profile="mesh"``) or as a seeded
virtual scan of it (a scanner profile, from 3.2 m as ``fusereg bench body`` scans: a work
folder shared with it reuses its registrations). Then, for every unordered pair (A, B):

- ``via_fit``: each point of A goes to its closest point on A's fitted body (a triangle and
  barycentric weights of the body model), to the same body point on B's fitted body, and to
  the nearest point of B;
- ``fuse``: the direct FUSE map between the two registrations' own embeddings and flows (the
  same landmarks, no fit); none where a registration's fit came from a landmark-free start,
  whose run holds no embedding.

The points are the registrations' cleaned points (a clean mesh's vertices; a scan's points after
cleanup, each taking the truth of the raw hit nearest to it). The error of a mapped point is the
Euclidean distance between its image and the true image on B's mesh, over B's largest extent
(as in ``fusereg bench match``); a pair's error is the mean over A's points. A registration that
failed its tests still maps through its best fit ("failures included"); one with no fit at all
(no five extremities) leaves its pairs out, and they are counted.

Summary: ``via_fit_eucl`` and ``fuse_eucl`` (means over pairs), ``via_fit_eucl_ok`` (over pairs
of two ok registrations), ``registered`` (share with status ok), ``silent_failures`` (status ok
but landmarks read off the fit disagree with the true ones:
:func:`fusereg.bench.body.landmarks_agree`), ``register_s`` (median), ``pairs_without_fit``.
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
from fusereg.pipeline.runner import NodeBug

__all__ = ["PairsBenchOptions", "run_pairs_benchmark", "format_pairs_table"]

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class PairsBenchOptions:
    """What the pairs benchmark runs.

    Attributes:
        profile: "mesh" (the dataset's meshes as they are) or a scanner profile.
        max_shapes: use the first N shapes only (0: all).
        seed: scan seed (shape i is scanned with seed + i).
    """

    profile: str = "mesh"
    max_shapes: int = 0
    seed: int = 0

    def __post_init__(self):
        from fusereg.scan.scanner import PROFILES

        if self.profile != "mesh" and self.profile not in PROFILES:
            raise ConfigError(f"profile {self.profile!r}; allowed: mesh, {', '.join(PROFILES)}")
        if self.max_shapes < 0 or self.max_shapes == 1:
            raise ConfigError(f"max_shapes must be 0 (all) or at least 2, got {self.max_shapes}")


@dataclasses.dataclass(frozen=True, eq=False)
class _Registered:
    """One registered shape: its record, cleaned points and their truth, fit, embedding."""

    record: dict
    mesh: object
    points: np.ndarray  # (P, 3) the cleaned points (metres, the scan's frame)
    truth_ids: np.ndarray  # (P, 3) mesh vertices blended into each cleaned point's true position
    truth_w: np.ndarray  # (P, 3) their weights
    fit: object | None
    gfe: object | None
    flow: object | None

    def truth_on(self, vertices: np.ndarray) -> np.ndarray:
        """(P, 3) each cleaned point's true position on a mesh of the dataset's connectivity."""
        from fusereg.shapes import blend

        return blend(vertices, self.truth_ids, self.truth_w)


def _register(mesh, lm_true, k: int, opts: PairsBenchOptions, path: Path, work: Path, overrides) -> _Registered:
    from scipy.spatial import cKDTree

    from fusereg.bench.body import landmarks_agree
    from fusereg.body import create_body
    from fusereg.jobs.demo import SCAN_DISTANCE
    from fusereg.jobs.register import register_scan
    from fusereg.scan.scanner import PROFILES, save_scan, scan_mesh

    scan = None
    if opts.profile != "mesh":
        scan = scan_mesh(mesh, dataclasses.replace(PROFILES[opts.profile], distance=SCAN_DISTANCE), seed=opts.seed + k)
        path = save_scan(scan, work / f"faust_{mesh.name}" / "scan.ply")
    t0 = time.perf_counter()
    # The folders of `fusereg bench body`'s dataset cases: a work folder shared with it reuses them.
    reg = register_scan(path, work / f"faust_{mesh.name}_{opts.profile}" / "out", overrides=overrides)
    rec = {"name": mesh.name, "status": reg.summary["status"], "reasons": reg.reasons, "register_s": time.perf_counter() - t0}
    rec["attempts"] = len(reg.summary.get("attempts", [])) or 1
    if reg.run is None:
        return _unregistered(rec, mesh)
    fit = reg.run.value("body_fit")
    points = reg.run.value("cleaned", "scan").points
    if scan is None:
        # A clean mesh stays itself (same vertices, metres); otherwise take the nearest vertex.
        same = len(points) == len(mesh.vertices) and np.allclose(points, mesh.vertices)
        ids = np.arange(len(points)) if same else cKDTree(mesh.vertices).query(points)[1]
        truth_ids, truth_w = np.repeat(ids[:, None], 3, axis=1), np.tile([1.0, 0.0, 0.0], (len(ids), 1))
    else:
        body_hits = np.flatnonzero(scan.is_body)
        nearest = body_hits[cKDTree(scan.points[body_hits]).query(points)[1]]
        truth_ids, truth_w = mesh.faces[scan.triangle[nearest]], scan.barycentric[nearest]
    body = create_body("anny")
    rec["scan_to_fit_mm"] = float(1000 * fit.surface_distance.mean())
    rec["landmarks_agree"] = landmarks_agree(fit.vertices[body.landmarks().indices], lm_true)
    rec["silent_failure"] = bool(rec["status"] == "ok" and not rec["landmarks_agree"])
    if "scan_gfe" not in reg.run.nodes:  # a landmark-free route's fit: no FUSE map of its own
        return _Registered(rec, mesh, points, truth_ids, truth_w, fit, None, None)
    return _Registered(rec, mesh, points, truth_ids, truth_w, fit, reg.run.value("scan_gfe"), reg.run.value("scan_flow"))


def _unregistered(rec: dict, mesh) -> _Registered:
    return _Registered(rec, mesh, np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros((0, 3)), None, None, None)


def _via_fit(a: _Registered, b: _Registered, b_tree) -> np.ndarray:
    """(P_a,) index of B's point for each of A's cleaned points, through the two fits: each
    point's closest point on A's fitted body (the fit found it), at the same triangle and
    barycentric weights on B's."""
    from fusereg.shapes import surface_points

    return b_tree.query(surface_points(b.fit.vertices, b.fit.faces, a.fit.surface_triangle, a.fit.surface_barycentric))[1]


def run_pairs_benchmark(
    dataset_dir, opts: PairsBenchOptions = PairsBenchOptions(), work_dir=None, overrides: tuple[str, ...] = (), show_progress: bool = True
) -> dict:
    """Register every shape and map every pair (module doc); returns cases, pairs and summary."""
    from scipy.spatial import cKDTree

    from fusereg.correspondence.maps import Embedded, match
    from fusereg.correspondence.metrics import max_pairwise_distance
    from fusereg.dataset import load_dataset
    from fusereg.landmarks.format import HUMAN_LANDMARKS
    from fusereg.progress import progress

    data = load_dataset(dataset_dir)
    names = data.names[: opts.max_shapes] if opts.max_shapes else data.names
    tmp = None
    if work_dir is None:
        tmp = tempfile.TemporaryDirectory(prefix="fusereg-bench-pairs-")
        work_dir = tmp.name
    work = Path(work_dir)
    regs = {}
    for k, name in enumerate(progress(names, desc="registering", disable=not show_progress)):
        mesh, lm = data.load(name)
        try:
            regs[name] = _register(mesh, mesh.vertices[lm.reorder(HUMAN_LANDMARKS).indices], k, opts, data.paths[data.names.index(name)], work, overrides)
        except (FuseregError, NodeBug) as exc:  # a bug in one case is recorded, with its traceback in the log
            log.warning("pairs bench: %s raised: %s", name, exc, exc_info=isinstance(exc, NodeBug))
            rec = {"name": name, "status": "error", "reasons": [str(exc).splitlines()[0]], "silent_failure": False}
            regs[name] = _unregistered(rec, mesh)
        log.info("%s: %s", name, regs[name].record["status"])
    extent = {n: max_pairwise_distance(r.mesh.vertices) for n, r in regs.items()}
    pairs = []
    pair_list = [(a, b) for i, a in enumerate(names) for b in names[i + 1 :]]
    for a, b in progress(pair_list, desc="pairs", disable=not show_progress):
        ra, rb = regs[a], regs[b]
        rec = {"source": a, "target": b, "both_ok": ra.record["status"] == "ok" and rb.record["status"] == "ok"}
        if ra.fit is None or rb.fit is None:
            rec["via_fit_eucl"] = rec["fuse_eucl"] = None
            pairs.append(rec)
            continue
        true_on_b = ra.truth_on(rb.mesh.vertices)  # where A's points truly are on B
        b_true = rb.truth_on(rb.mesh.vertices)  # where B's points truly are
        t0 = time.perf_counter()
        pred = _via_fit(ra, rb, cKDTree(rb.points))
        rec["via_fit_s"] = time.perf_counter() - t0
        rec["via_fit_eucl"] = float(np.linalg.norm(b_true[pred] - true_on_b, axis=1).mean() / extent[b])
        rec["fuse_eucl"] = None
        if ra.gfe is not None and rb.gfe is not None:
            corr = match(Embedded(ra.gfe.values, ra.flow, a), Embedded(rb.gfe.values, rb.flow, b))
            rec["fuse_eucl"] = float(np.linalg.norm(b_true[corr.target_index] - true_on_b, axis=1).mean() / extent[b])
        pairs.append(rec)
    if tmp is not None:
        tmp.cleanup()
    cases = [r.record for r in regs.values()]
    return {"cases": cases, "pairs": pairs, "summary": _summary(cases, pairs), "options": dataclasses.asdict(opts)}


def _summary(cases: list[dict], pairs: list[dict]) -> dict:
    mean = lambda v: float(np.mean(v)) if v else None
    via = [p["via_fit_eucl"] for p in pairs if p["via_fit_eucl"] is not None]
    times = [c["register_s"] for c in cases if "register_s" in c]
    return {
        "via_fit_eucl": mean(via),
        "fuse_eucl": mean([p["fuse_eucl"] for p in pairs if p["fuse_eucl"] is not None]),
        "via_fit_eucl_ok": mean([p["via_fit_eucl"] for p in pairs if p["via_fit_eucl"] is not None and p["both_ok"]]),
        "pairs": len(pairs),
        "pairs_without_fit": sum(p["via_fit_eucl"] is None for p in pairs),
        "registered": float(np.mean([c["status"] == "ok" for c in cases])) if cases else None,
        "silent_failures": sum(bool(c.get("silent_failure")) for c in cases),
        "register_s": statistics.median(times) if times else None,
    }


def format_pairs_table(result: dict) -> str:
    """The registrations, the pairs' means and the summary as text."""
    lines = [f"{'shape':14s} {'status':7s} {'scan-fit mm':>11s} {'attempts':>8s} {'seconds':>8s}  landmarks"]
    for c in result["cases"]:
        agree = {True: "agree", False: "DISAGREE", None: "-"}[c.get("landmarks_agree")]
        lines.append(
            f"{c['name']:14s} {c['status']:7s} {c.get('scan_to_fit_mm', float('nan')):11.1f} {c.get('attempts', 0):8d} {c.get('register_s', float('nan')):8.1f}  {agree}"
        )
        if c["status"] != "ok" and c.get("reasons"):
            lines.append(f"{'':14s} {c['reasons'][0][:110]}")
    lines.append("summary:")
    lines += [f"  {k:22s} {v:.4f}" if isinstance(v, float) else f"  {k:22s} {v}" for k, v in result["summary"].items()]
    return "\n".join(lines)
