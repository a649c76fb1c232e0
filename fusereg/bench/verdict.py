"""``fusereg bench verdict``: how often the map verdict passes right maps and catches wrong ones.

For every pair of a dataset of people (source before target in name order) and every
representation (:func:`fusereg.bench.cross.represent`: mesh, point cloud, SDF; source and target
in the same one), the source keeps its right landmarks and the target is given each labelling
of :data:`PLANTINGS`: the right one, and the wrong ones a user makes (hands swapped, feet
swapped, the whole labelling mirrored, the head and a hand swapped). Each map is FUSE refined as
``fusereg match`` refines it (``config.refine``), judged by
:func:`fusereg.correspondence.verdict.judge_map` without truth, and scored against the
dataset's truth as ``bench cross`` scores it.

A planted labelling permutes the target's landmark channels, so its flow is the target's flow
conjugated by that permutation, ``P F(P^T z)``: a flow of exactly the mislabelled target's
embedding (the Gaussian is unchanged by the permutation), so planting costs no training; the
orientation channel is recomputed from the planted landmarks.

A map is *right* when its labelling is and its true error is at most ``right_error`` (3 % of
the target's extent); a right labelling can still give a wrong map (a field whose hands touch:
its surface joins there), and such a *bad* map should fail too. ``summary``:
``right_pass_share`` (right maps that pass), ``wrong_caught_share`` (planted maps that fail),
``bad_caught_share`` (right labellings' wrong maps that fail), each overall, per representation
and per planting; ``wrong_passed``: every planted or bad map that passed, with its true error;
``right_failed``: every right map that failed, with its reasons; ``measures``: per planting, the
quantiles of each check's figure (to choose limits on some shapes and report on others).
"""

from __future__ import annotations

import dataclasses
import logging
import time

import numpy as np

from fusereg.bench.cross import REPRESENTATIONS, CrossOptions, load_meshes, prepare_represented, select_pairs
from fusereg.correspondence.maps import Embedded, match
from fusereg.correspondence.metrics import euclidean_errors, max_pairwise_distance
from fusereg.correspondence.refine import refine_correspondence
from fusereg.correspondence.verdict import judge_map
from fusereg.dataset import Dataset
from fusereg.embedding import compute_gfe
from fusereg.errors import ConfigError
from fusereg.flow.cache import FlowCache
from fusereg.fuse import FuseConfig
from fusereg.geometry.differential import outward_normals
from fusereg.jobs.match import software_versions
from fusereg.landmarks.format import Landmarks
from fusereg.progress import progress

__all__ = ["PLANTINGS", "VerdictBenchOptions", "plant", "PermutedFlow", "run_verdict_benchmark", "format_verdict_table"]

log = logging.getLogger(__name__)

_HANDS = {"left_hand": "right_hand", "right_hand": "left_hand"}
_FEET = {"left_foot": "right_foot", "right_foot": "left_foot"}

#: planting name -> which landmark each name is given instead (names not listed keep theirs).
PLANTINGS: dict[str, dict[str, str]] = {
    "right": {},
    "hands": _HANDS,
    "feet": _FEET,
    "mirror": {**_HANDS, **_FEET},
    "head_hand": {"head_top": "right_hand", "right_hand": "head_top"},
}


@dataclasses.dataclass(frozen=True)
class VerdictBenchOptions:
    """Benchmark settings.

    Attributes:
        names: the dataset's shapes to use (empty: all); e.g. one half to choose the limits, the
            other to report on.
        representations: of :data:`fusereg.bench.cross.REPRESENTATIONS`.
        plantings: of :data:`PLANTINGS`.
        pairs: a seeded random subset of this many pairs (0: all).
        seed: seeds the pair subset and the clouds.
        cloud_points: samples of each point cloud (as ``bench cross``).
        sdf_spacing: the SDF grid's spacing (the dataset's units; None: the default 8 mm).
        right_error: largest true error (over the target's extent) of a map counted as right.
    """

    names: tuple[str, ...] = ()
    representations: tuple[str, ...] = ("mesh", "pcd", "sdf")
    plantings: tuple[str, ...] = tuple(PLANTINGS)
    pairs: int = 0
    seed: int = 0
    cloud_points: int = 10_000
    sdf_spacing: float | None = None
    right_error: float = 0.03

    def __post_init__(self):
        bad = [r for r in self.representations if r not in REPRESENTATIONS] + [p for p in self.plantings if p not in PLANTINGS]
        if bad or not self.representations or not self.plantings:
            raise ConfigError(f"unknown representations or plantings {bad}; allowed: {', '.join(REPRESENTATIONS)} and {', '.join(PLANTINGS)}")


def plant(landmarks: Landmarks, swap: dict[str, str]) -> Landmarks:
    """``landmarks`` with each name given the point of ``swap[name]`` (a wrong labelling)."""
    where = dict(zip(landmarks.names, landmarks.indices))
    return Landmarks(landmarks.names, [where[swap.get(n, n)] for n in landmarks.names])


class PermutedFlow:
    """A flow conjugated by a channel permutation, ``x -> x[:, perm]``: ``P F(P^T z)``.

    If ``flow`` carries the Gaussian to an embedding, this carries it to the same embedding
    with channel c taken from channel ``perm[c]``."""

    def __init__(self, flow, perm: np.ndarray):
        self.flow = flow
        self.perm = np.asarray(perm)
        self._inv = np.argsort(self.perm)
        self.dim = flow.dim

    def forward(self, z, ode):
        return self.flow.forward(np.asarray(z)[:, self._inv], ode)[:, self.perm]

    def inverse(self, x, ode):
        return self.flow.inverse(np.asarray(x)[:, self._inv], ode)[:, self.perm]


def _planted_target(prepared, swap: dict[str, str], config: FuseConfig) -> tuple[Embedded, Landmarks]:
    """The target as a user with the labelling ``swap`` would have it: its embedding from the
    planted landmarks and its flow conjugated to match."""
    order = config.embedding.landmarks
    lm = plant(prepared.landmarks.reorder(order), swap)
    gfe = compute_gfe(prepared.shape, lm, config.embedding, prepared.solver)
    perm = np.array([order.index(swap.get(n, n)) for n in order[: prepared.flow.dim]])
    return Embedded(gfe.values, PermutedFlow(prepared.flow, perm), f"{prepared.shape.name}:planted"), lm, gfe


def _one_map(src, tgt, tgt_emb: Embedded, tgt_lm: Landmarks, tgt_gfe, bases, normals, config: FuseConfig) -> tuple:
    """FUSE refined as ``fusereg match`` does, and its verdict: (target_index, verdict)."""
    corr = match(src.embedded, tgt_emb, config.ode)
    if config.refine.enabled:
        ref = config.refine.method
        corr = refine_correspondence(
            corr, *bases, ref, source_gfe=src.gfe.values, target_gfe=tgt_emb.gfe, source_points=src.shape.points, target_points=tgt.shape.points, config=config.refine.refiner_config(ref)
        )
    found = judge_map(src.shape, tgt.shape, corr.target_index, src.gfe, tgt_gfe, src.landmarks, tgt_lm, config.verdict, *normals)
    return corr.target_index, found


def _rows(dataset, meshes, pairs, represented, prepared, bases, opts, config, show_progress) -> list[dict]:
    from scipy.spatial import cKDTree

    normals = {key: outward_normals(p.shape) for key, p in prepared.items()}
    rows = []
    bar = progress(total=len(pairs) * len(opts.representations) * len(opts.plantings), desc="maps", disable=not show_progress)
    for a, b in pairs:
        va, vb = meshes[a][0].vertices, meshes[b][0].vertices
        gt = dataset.ground_truth(a, b, len(va), len(vb))
        known = gt >= 0
        norm = max_pairwise_distance(vb)
        for kind in opts.representations:
            src, tgt = prepared[(a, kind)], prepared[(b, kind)]
            back = cKDTree(vb).query(tgt.shape.points)[1]
            carry = represented[(a, kind)].carry
            for planting in opts.plantings:
                t0 = time.perf_counter()
                emb, lm, gfe = _planted_target(tgt, PLANTINGS[planting], config)
                idx, found = _one_map(src, tgt, emb, lm, gfe, (bases.get((a, kind)), bases.get((b, kind))), (normals[(a, kind)], normals[(b, kind)]), config)
                error = float(euclidean_errors(back[idx[carry]][known], gt[known], vb, norm).mean())
                row = {"source": a, "target": b, "representation": kind, "planting": planting, "error": error, **found.to_dict()}
                row["landmark_error_max"] = max(found.landmark_errors.values(), default=0.0)
                row["target_chirality"] = found.chirality.get("target")
                row["seconds"] = round(time.perf_counter() - t0, 2)
                rows.append(row)
                bar.update(1)
    bar.close()
    return rows


def _share(rows: list[dict], status: str) -> float | None:
    return float(np.mean([r["status"] == status for r in rows])) if rows else None


def _shares(rows: list[dict], right_error: float) -> dict:
    right = [r for r in rows if r["planting"] == "right" and r["error"] <= right_error]
    bad = [r for r in rows if r["planting"] == "right" and r["error"] > right_error]
    wrong = [r for r in rows if r["planting"] != "right"]
    return {"right_pass_share": _share(right, "ok"), "wrong_caught_share": _share(wrong, "failed"), "bad_caught_share": _share(bad, "failed"), "right": len(right), "bad": len(bad)}


def _summary(rows: list[dict], opts: VerdictBenchOptions) -> dict:
    right = [r for r in rows if r["planting"] == "right" and r["error"] <= opts.right_error]
    summary = {"maps": len(rows), **_shares(rows, opts.right_error), "right_error_mean": float(np.mean([r["error"] for r in right])) if right else None}
    summary["by_representation"] = {k: _shares([r for r in rows if r["representation"] == k], opts.right_error) for k in opts.representations}
    summary["by_planting"] = {p: _share([r for r in rows if r["planting"] == p], "failed") for p in opts.plantings if p != "right"}
    keys = ("source", "target", "representation", "planting", "error")
    summary["wrong_passed"] = [{k: r[k] for k in keys} for r in rows if r["status"] == "ok" and (r["planting"] != "right" or r["error"] > opts.right_error)]
    summary["right_failed"] = [{k: r[k] for k in (*keys, "reasons")} for r in right if r["status"] != "ok"]
    measures = {}
    for p in opts.plantings:
        mine = [r for r in rows if r["planting"] == p]
        measures[p] = {
            key: [round(float(q), 4) for q in np.quantile([r[key] for r in mine if r.get(key) is not None], (0.0, 0.05, 0.5, 0.95, 1.0))]
            for key in ("flipped_share", "residual", "far_residual_share", "target_chirality", "landmark_error_max", "coverage", "error")
            if any(r.get(key) is not None for r in mine)
        }
    summary["measures"] = measures
    return summary


def run_verdict_benchmark(
    dataset: Dataset,
    config: FuseConfig = FuseConfig(),
    opts: VerdictBenchOptions = VerdictBenchOptions(),
    cache: FlowCache | None = None,
    show_progress: bool = True,
) -> dict:
    """Run the benchmark (the verdict's limits from ``config.verdict``); returns the dict
    ``fusereg bench verdict`` writes as JSON."""
    names = list(opts.names) or list(dataset.names)
    unknown = [n for n in names if n not in dataset.names]
    if unknown:
        raise ConfigError(f"{dataset.root}: no shapes named {unknown}; it has {', '.join(dataset.names)}")
    pairs = select_pairs(dataset, names, opts.pairs, opts.seed)
    meshes = load_meshes(dataset, pairs, "bench verdict")
    methods = (f"fuse_{config.refine.method}",) if config.refine.enabled else ("fuse",)
    cross = CrossOptions(representations=opts.representations, methods=methods, seed=opts.seed, cloud_points=opts.cloud_points, sdf_spacing=opts.sdf_spacing)
    represented, prepared, bases, timings = prepare_represented(meshes, cross, config, cache, show_progress)
    rows = _rows(dataset, meshes, pairs, represented, prepared, bases, opts, config, show_progress)
    return {
        "dataset": str(dataset.root),
        "config": config.to_dict(),
        "options": dataclasses.asdict(opts) | {"names": list(meshes)},
        "versions": software_versions(),
        "shapes": {f"{n}:{k}": v for (n, k), v in timings.items()},
        "rows": rows,
        "summary": _summary(rows, opts),
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }


def format_verdict_table(result: dict) -> str:
    """The summary as text: shares per representation and planting, then the maps judged wrongly."""
    s = result["summary"]
    pct = lambda v: "-" if v is None else f"{v:.0%}"
    shares = lambda v: f"right maps passing {pct(v['right_pass_share'])} (of {v['right']}), planted wrong maps caught {pct(v['wrong_caught_share'])}, right labellings' wrong maps caught {pct(v['bad_caught_share'])} (of {v['bad']})"
    lines = [f"{s['maps']} maps; " + shares(s)]
    lines += [f"  {k:6s} " + shares(v) for k, v in s["by_representation"].items()]
    lines += [f"  planted {p:10s} caught {pct(v)}" for p, v in s["by_planting"].items()]
    for r in s["wrong_passed"]:
        lines.append(f"  passed though wrong: {r['source']} -> {r['target']} ({r['representation']}, {r['planting']}), true error {r['error']:.4f}")
    for r in s["right_failed"]:
        lines.append(f"  failed though right: {r['source']} -> {r['target']} ({r['representation']}), true error {r['error']:.4f}: {'; '.join(r['reasons'])}")
    return "\n".join(lines)
