"""Which scorer picks the right landmark labelling? Detection only, on shapes whose landmarks are known.

Cases: the meshes of a dataset (FAUST registrations, with their landmarks.json) as they are and
as virtual body-scanner scans, and seeded Anny bodies in random and in hard poses
(:mod:`fusereg.body.poses`), as meshes and as scans. Each goes through the cleanup and the
detector exactly as ``fusereg register`` runs them (Anny's template).

Every labelling the detector scored is judged against the truth by its extremities:
:func:`fusereg.bench.body.landmarks_agree` (head top within 12 cm, the hands' and the feet's
right-minus-left pointing the true way). Scorers, each choosing the cheapest labelling by its
own intrinsic term plus the same extrinsic side term (step 3 of
:mod:`fusereg.landmarks.detection`):

- ``rules``: no template; the head has the smallest sum of distances to the others, the hands
  are the two nearest it (the detector before hypotheses);
- ``matrix``: the 5 x 5 distance matrix against the template's;
- ``sliced_wasserstein``: the GFE's distribution against the template's (the detector's choice);
- ``truth_among``: the share of cases where a right labelling is among the hypotheses within the
  detector's margins, i.e. where a registration's fits can still find it.

Summary per kind of case and over all: the share right for each scorer, the share of cases the
detector was sure of (confidence 1) and, of those, the share wrong (sure and wrong would be
silent).
"""

from __future__ import annotations

import dataclasses
import logging
import time

import numpy as np

from fusereg.errors import ConfigError, FuseregError
from fusereg.tolerances import TINY

__all__ = ["LandmarkBenchOptions", "run_landmark_benchmark", "format_landmark_table", "SCORERS"]

log = logging.getLogger(__name__)

SCORERS = ("rules", "matrix", "sliced_wasserstein")


@dataclasses.dataclass(frozen=True)
class LandmarkBenchOptions:
    """What the labelling benchmark runs.

    Attributes:
        random_bodies, hard_bodies: seeded Anny bodies in random and in hard poses (seeds from
            ``seed + 2000`` and ``seed + 3000``).
        inputs: "mesh" and/or "scan" (body scanner) for every shape.
        max_shapes: dataset shapes to use (0: all).
        seed: seed of the scans and the bodies.
    """

    random_bodies: int = 5
    hard_bodies: int = 20
    inputs: tuple[str, ...] = ("mesh", "scan")
    max_shapes: int = 0
    seed: int = 0

    def __post_init__(self):
        bad = [i for i in self.inputs if i not in ("mesh", "scan")]
        if bad or not self.inputs:
            raise ConfigError(f"inputs {list(self.inputs)}; allowed: mesh, scan")
        if min(self.random_bodies, self.hard_bodies, self.max_shapes) < 0:
            raise ConfigError("random_bodies, hard_bodies and max_shapes must be >= 0")


def _detect(shape, template_info, config):
    """(cleaned shape, detection) as ``fusereg register`` makes them."""
    from fusereg import stages
    from fusereg.embedding import EmbeddingSpec
    from fusereg.landmarks.detection import detect_landmarks

    cleaned, _ = stages.clean_scan(shape)
    return cleaned, detect_landmarks(cleaned, EmbeddingSpec().solver(cleaned), template_info, config)


def _judge(cleaned, detection, truth: np.ndarray, template_info, config) -> dict:
    """Which labelling each scorer picks, and whether it is right."""
    from fusereg.bench.body import landmarks_agree
    from fusereg.embedding import EmbeddingSpec
    from fusereg.landmarks.detection import _rules_group, _variants, find_extremities

    points = cleaned.points
    right = lambda order: landmarks_agree(points[detection.candidates[list(order)]], truth)
    hyps = detection.hypotheses
    side = lambda h: (max(0.0, -h.hands) + max(0.0, -h.feet)) / config.side_tolerance
    best_gap = min(h.matrix for h in hyps)
    matrix = min(hyps, key=lambda h: (h.matrix / max(best_gap, TINY) - 1.0) / config.class_tolerance + side(h))
    # The rules name the five most persistent candidates (the detector's, in the same order).
    ext = find_extremities(points, EmbeddingSpec().solver(cleaned), config)
    ruled = [h for h in hyps if h.order in _variants(list(_rules_group(ext)))]
    rules = min(ruled, key=side) if ruled else None
    within = [h for h in hyps if h.cost < hyps[0].cost + 1.0]
    return {
        "rules": bool(rules is not None and right(rules.order)),
        "matrix": right(matrix.order),
        "sliced_wasserstein": right(hyps[0].order),
        "truth_among": any(right(h.order) for h in within),
        "confidence": detection.confidence,
        "alternatives": detection.alternatives,
    }


def run_landmark_benchmark(dataset_dir=None, opts: LandmarkBenchOptions = LandmarkBenchOptions(), show_progress: bool = True) -> dict:
    """Detect and judge every case (module doc); returns cases and summary."""
    from fusereg.body import create_body, random_body
    from fusereg.body.poses import hard_body
    from fusereg.embedding import EmbeddingSpec
    from fusereg.jobs.demo import SCAN_DISTANCE
    from fusereg.landmarks.detection import DetectorConfig, template_landmarks
    from fusereg.landmarks.format import HUMAN_LANDMARKS
    from fusereg.progress import progress
    from fusereg.scan.scanner import PROFILES, scan_mesh

    body = create_body("anny")
    template = body.template()
    config = DetectorConfig()
    info = template_landmarks(template, body.landmarks(template), EmbeddingSpec().solver(template), config)
    shapes = []  # (kind, name, mesh, true landmark positions)
    if dataset_dir is not None:
        from fusereg.dataset import load_dataset

        data = load_dataset(dataset_dir)
        for name in data.names[: opts.max_shapes] if opts.max_shapes else data.names:
            mesh, lm = data.load(name)
            shapes.append(("dataset", name, mesh, mesh.vertices[lm.reorder(HUMAN_LANDMARKS).indices]))
    lm_idx = body.landmarks().indices
    for i in range(opts.random_bodies):
        mesh = body.forward(body.params_of(*random_body(opts.seed + 2000 + i, body))).mesh(f"anny_{opts.seed + 2000 + i}")
        shapes.append(("anny", mesh.name, mesh, mesh.vertices[lm_idx]))
    for i in range(opts.hard_bodies):
        pose, params = hard_body(opts.seed + 3000 + i, body=body)
        mesh = body.forward(params).mesh(f"hard_{opts.seed + 3000 + i}_{pose}")
        shapes.append(("hard", mesh.name, mesh, mesh.vertices[lm_idx]))
    profile = dataclasses.replace(PROFILES["body_scanner"], distance=SCAN_DISTANCE)
    plan = [(s, how) for s in shapes for how in opts.inputs]
    cases = []
    for (kind, name, mesh, truth), how in progress(plan, desc="labellings", disable=not show_progress):
        rec = {"kind": kind, "name": name, "input": how}
        t0 = time.perf_counter()
        try:
            shape = mesh if how == "mesh" else scan_mesh(mesh, profile, seed=opts.seed).to_point_cloud(name)
            cleaned, detection = _detect(shape, info, config)  # a scan stays in the mesh's frame, as its truth
            rec.update(_judge(cleaned, detection, truth, info, config))
            rec["status"] = "ok"
        except FuseregError as exc:
            rec.update(status="refused", reason=str(exc).splitlines()[0])
            rec.update({k: False for k in SCORERS}, truth_among=False, confidence=None)
        rec["seconds"] = time.perf_counter() - t0
        cases.append(rec)
    return {"cases": cases, "summary": _summary(cases), "options": dataclasses.asdict(opts)}


def _summary(cases: list[dict]) -> dict:
    def shares(sel):
        sel = list(sel)
        if not sel:
            return None
        sure = [c for c in sel if c.get("confidence") == 1.0]
        out = {k: round(float(np.mean([c[k] for c in sel])), 3) for k in (*SCORERS, "truth_among")}
        out |= {"cases": len(sel), "refused": sum(c["status"] == "refused" for c in sel), "sure": len(sure)}
        out["sure_and_wrong"] = sum(not c["sliced_wasserstein"] for c in sure)
        return out

    groups = {"all": cases}
    for c in cases:
        groups.setdefault(f"{c['kind']}_{c['input']}", []).append(c)
    return {k: shares(v) for k, v in groups.items()}


def format_landmark_table(result: dict) -> str:
    """The cases and the per-group shares as text."""
    yes = lambda v: "yes" if v else "-"
    lines = [f"{'case':26s} {'input':5s} {'rules':>5s} {'matrix':>6s} {'sw':>4s} {'among':>5s} {'conf':>5s}"]
    for c in result["cases"]:
        conf = f"{c['confidence']:.2f}" if c.get("confidence") is not None else "-"
        line = f"{c['name'][:26]:26s} {c['input']:5s} {yes(c['rules']):>5s} {yes(c['matrix']):>6s} {yes(c['sliced_wasserstein']):>4s} {yes(c['truth_among']):>5s} {conf:>5s}"
        lines.append(line + (f"  refused: {c['reason'][:60]}" if c["status"] == "refused" else ""))
    lines.append("share right per scorer:")
    for group, s in result["summary"].items():
        if s:
            lines.append(f"  {group:14s} " + ", ".join(f"{k} {v}" for k, v in s.items()))
    return "\n".join(lines)
