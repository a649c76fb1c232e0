"""``fusereg bench match``: FUSE and its baselines on every pair of a correspondence dataset.

For each shape: heat geodesics, GFE and a flow (trained, or reused from the flow cache), by
:func:`fusereg.fuse.embed_shape` as ``fusereg match`` does. For each pair (source before target
in name order): the maps of every method (:data:`fusereg.correspondence.maps.MATCHERS`), scored by
the metrics of :mod:`fusereg.correspondence.metrics` against the dataset's ground truth. Prints a table of
means and saves a JSON with per-pair values, the resolved config, versions and a ``summary``.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import time

import numpy as np

from fusereg.correspondence.maps import MATCHERS, OT_MAX_POINTS, EmbeddingIndex, match_ot, needs_flows
from fusereg.correspondence.metrics import (
    GeodesicDistanceTable,
    coverage,
    dirichlet_energy,
    euclidean_errors,
    geodesic_errors,
    max_pairwise_distance,
    shape_edges,
)
from fusereg.dataset import Dataset
from fusereg.errors import ConfigError
from fusereg.flow.cache import FlowCache
from fusereg.fuse import FuseConfig, PreparedShape, embed_shape
from fusereg.geodesics import geodesic_diameter
from fusereg.jobs.match import software_versions
from fusereg.progress import progress

__all__ = ["BenchOptions", "run_match_benchmark", "format_table", "METHODS"]

log = logging.getLogger(__name__)

METHODS = tuple(MATCHERS)


@dataclasses.dataclass(frozen=True)
class BenchOptions:
    """Benchmark settings.

    Attributes:
        pairs: evaluate a seeded random subset of this many pairs (0: all pairs).
        seed: seeds the pair subset.
        methods: which matchers to run.
        geodesic: also compute geodesic errors (one heat solve per distinct target point).
        ot_reg: entropic regularization of the OT baseline (relative to the mean cost).
    """

    pairs: int = 0
    seed: int = 0
    methods: tuple[str, ...] = METHODS
    geodesic: bool = True
    ot_reg: float = 0.05


def _select_pairs(dataset: Dataset, opts: BenchOptions) -> list[tuple[str, str]]:
    pairs = dataset.pairs()
    if 0 < opts.pairs < len(pairs):
        rng = np.random.default_rng(opts.seed)
        pairs = [pairs[i] for i in sorted(rng.choice(len(pairs), opts.pairs, replace=False))]
    return pairs


def _prepare_shapes(
    dataset: Dataset, names: list[str], config: FuseConfig, opts: BenchOptions, cache: FlowCache | None, show_progress: bool
) -> dict[str, PreparedShape]:
    """Geodesics, GFE and (when a method needs one) a flow for each shape of ``names``.

    Everything is loaded first: a bad file or an impossible option fails before any training."""
    loaded = {name: dataset.load(name) for name in names}
    if "ot" in opts.methods:
        biggest = max(len(shape.points) for shape, _ in loaded.values())
        if biggest > OT_MAX_POINTS:
            raise ConfigError(f"ot: shapes of up to {biggest} points exceed the dense OT limit of {OT_MAX_POINTS}; drop 'ot' from --methods")
    with_flow = needs_flows(opts.methods)
    prepared: dict[str, PreparedShape] = {}
    for name in progress(names, desc="shapes", disable=not show_progress):
        shape, lm = loaded.pop(name)
        prepared[name] = embed_shape(shape, lm, config, cache, show_progress, with_flow=with_flow)
    return prepared


def _matchers(opts: BenchOptions) -> dict:
    """The matchers of ``opts.methods`` by name, the OT one with ``opts.ot_reg``."""
    matchers = {m: MATCHERS[m] for m in opts.methods}
    if "ot" in matchers:  # the one matcher setting the benchmark exposes
        matchers["ot"] = functools.partial(match_ot, reg=opts.ot_reg)
    return matchers


def _score_pairs(
    dataset: Dataset, pairs: list[tuple[str, str]], prepared: dict[str, PreparedShape], matchers: dict, config: FuseConfig, geodesic: bool, show_progress: bool
) -> list[dict]:
    """One row of scores per pair (every matcher's metrics and map time). Pairs are taken by
    target, so that each target's distance table and embedding index are built once."""
    rows = []
    by_target: dict[str, list[tuple[str, str]]] = {}
    for a, b in pairs:
        by_target.setdefault(b, []).append((a, b))
    bar = progress(total=len(pairs), desc="pairs", disable=not show_progress)
    for target_name, group in by_target.items():
        tgt = prepared[target_name]
        y = tgt.shape.points
        eucl_norm = max_pairwise_distance(y)
        table = GeodesicDistanceTable(tgt.solver) if geodesic else None
        geo_diam = geodesic_diameter(tgt.solver) if geodesic else None
        index = EmbeddingIndex(tgt.gfe.values)
        for a, b in group:
            src = prepared[a]
            gt = dataset.ground_truth(a, b, len(src.shape.points), len(y))
            known = gt >= 0
            edges = shape_edges(src.shape)
            row = {"source": a, "target": b}
            for method, matcher in matchers.items():
                corr = matcher(src.embedded, tgt.embedded, config.ode, index)
                pred = corr.target_index
                row[f"{method}_eucl"] = float(euclidean_errors(pred[known], gt[known], y, eucl_norm).mean())
                if table is not None:
                    row[f"{method}_geod"] = float(geodesic_errors(pred[known], gt[known], table, geo_diam).mean())
                row[f"{method}_coverage"] = coverage(pred, len(y))
                row[f"{method}_dirichlet"] = dirichlet_energy(pred, src.shape, y, edges)
                row[f"{method}_map_s"] = corr.seconds
            rows.append(row)
            bar.update(1)
        del table  # a full target table can be ~200 MB
    bar.close()
    return rows


def _summary(rows: list[dict], prepared: dict[str, PreparedShape], methods: tuple[str, ...]) -> dict:
    """Means over pairs of every method's metrics, median timings, counts, and FUSE / KNN."""

    def mean(key):
        vals = [r[key] for r in rows if key in r]
        return float(np.mean(vals)) if vals else None

    summary = {f"{m}_{k}": mean(f"{m}_{k}") for m in methods for k in ("eucl", "geod", "coverage", "dirichlet")}
    trained = [p.train_s for p in prepared.values() if p.flow is not None and not p.cached]
    summary.update(
        {
            "train_s_per_shape": float(np.median(trained)) if trained else None,
            "geodesics_s_per_shape": float(np.median([p.geodesics_s for p in prepared.values()])),
            "map_s_per_pair": float(np.median([r["fuse_map_s"] for r in rows])) if "fuse" in methods else None,
            "pairs": len(rows),
            "shapes": len(prepared),
            "flows_cached": sum(p.cached for p in prepared.values() if p.flow is not None),
        }
    )
    if summary.get("fuse_eucl") is not None and summary.get("knn_eucl"):
        summary["fuse_over_knn"] = summary["fuse_eucl"] / summary["knn_eucl"]
    return summary


def run_match_benchmark(
    dataset: Dataset,
    config: FuseConfig = FuseConfig(),
    opts: BenchOptions = BenchOptions(),
    cache: FlowCache | None = None,
    show_progress: bool = True,
) -> dict:
    """Run the benchmark; returns the result dict that ``fusereg bench match`` writes as JSON."""
    import torch

    unknown = set(opts.methods) - set(METHODS)
    if unknown or not opts.methods:
        raise ConfigError(f"unknown methods {sorted(unknown) or '(none given)'}; allowed: {', '.join(METHODS)}")
    pairs = _select_pairs(dataset, opts)
    needed = sorted({n for p in pairs for n in p}, key=dataset.names.index)
    log.info("%d pairs over %d shapes, torch threads %d", len(pairs), len(needed), torch.get_num_threads())

    prepared = _prepare_shapes(dataset, needed, config, opts, cache, show_progress)
    rows = _score_pairs(dataset, pairs, prepared, _matchers(opts), config, opts.geodesic, show_progress)
    return {
        "dataset": str(dataset.root),
        "config": config.to_dict(),
        "options": dataclasses.asdict(opts),
        "versions": software_versions(),
        "torch_threads": torch.get_num_threads(),
        "shapes": {
            n: {"points": len(p.shape.points), "geodesics_s": p.geodesics_s, "train_s": p.train_s, "cached": p.cached, "gfe_scale": p.gfe.scale}
            for n, p in prepared.items()
        },
        "pairs": rows,
        "summary": _summary(rows, prepared, opts.methods),
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }


def format_table(result: dict) -> str:
    """The summary as a plain-text table (means over pairs; lower is better but for coverage)."""
    s = result["summary"]
    methods = [m for m in result["options"]["methods"]]
    cols = ("eucl", "geod", "coverage", "dirichlet")
    lines = [f"{'method':<12}" + "".join(f"{c:>11}" for c in cols)]
    for m in methods:
        cells = []
        for c in cols:
            v = s.get(f"{m}_{c}")
            cells.append(f"{v:>11.4f}" if v is not None else f"{'-':>11}")
        lines.append(f"{m:<12}" + "".join(cells))
    lines.append("")
    fmt = lambda v, unit="": "-" if v is None else f"{v:.3f}{unit}"
    lines.append(
        f"pairs {s['pairs']}, shapes {s['shapes']} ({s['flows_cached']} flows cached); "
        f"geodesics {fmt(s['geodesics_s_per_shape'], ' s')}/shape, training {fmt(s['train_s_per_shape'], ' s')}/shape, "
        f"FUSE map {fmt(s['map_s_per_pair'], ' s')}/pair (medians)"
    )
    if "fuse_over_knn" in s:
        lines.append(f"FUSE / KNN Euclidean error: {s['fuse_over_knn']:.3f}")
    return "\n".join(lines)
