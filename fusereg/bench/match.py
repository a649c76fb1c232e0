"""``fusereg bench match``: FUSE and its baselines on every pair of a correspondence dataset.

For each shape: heat geodesics, GFE and a flow (trained, or reused from the flow cache), by
:func:`fusereg.fuse.embed_shape` as ``fusereg match`` does, and (when a refined method runs) its
Laplace-Beltrami eigenfunctions (from the spectral cache). For each pair (source before target in
name order): the maps of every method, scored by the metrics of
:mod:`fusereg.correspondence.metrics` against the dataset's ground truth. A method is a matcher of
:data:`fusereg.correspondence.maps.MATCHERS` (``fuse``, ``knn``, ...) or a matcher's map refined
by a refiner of :data:`fusereg.correspondence.refine.REFINERS`, named ``<matcher>_<refiner>``
(``fuse_zoomout``, ``knn_zoomout_gfe``, ...); a refined method's ``map_s`` is its initial map's
time plus the refinement's (the bases' time is per shape, ``basis_s_per_shape``). Without
``methods``, every method that fits the data runs: every matcher (dense OT only up to
:data:`~fusereg.correspondence.maps.OT_MAX_POINTS` points) and each one refined by every refiner.
Prints a table of means and saves a JSON with per-pair values, the resolved config, versions and
a ``summary`` (``<method>_eucl``, ``_geod``, ``_coverage``, ``_dirichlet``, ``_map_s``, and
``_pass_share``: the share of maps passing the truth-free verdict, which each row carries as
``<method>_verdict``, :func:`fusereg.correspondence.verdict.judge_map`; FUSE
against nearest neighbour, plain and refined alike: ``fuse_over_knn``, ``fuse_<r>_over_knn_<r>``).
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
from fusereg.correspondence.refine import REFINERS, RefineSpec, refine_correspondence, split_method
from fusereg.correspondence.verdict import judge_map
from fusereg.dataset import Dataset
from fusereg.errors import ConfigError
from fusereg.flow.cache import FlowCache
from fusereg.fuse import FuseConfig, PreparedShape, embed_shape
from fusereg.geodesics import geodesic_diameter
from fusereg.jobs.match import software_versions
from fusereg.progress import progress

__all__ = ["BenchOptions", "run_match_benchmark", "format_table", "METHODS"]

log = logging.getLogger(__name__)

#: Every method by name: the matchers, then each matcher refined by each refiner.
METHODS = (*MATCHERS, *(f"{m}_{r}" for m in MATCHERS for r in REFINERS))


@dataclasses.dataclass(frozen=True)
class BenchOptions:
    """Benchmark settings.

    Attributes:
        pairs: evaluate a seeded random subset of this many pairs (0: all pairs).
        seed: seeds the pair subset.
        methods: which methods to run (see module doc); None: every method that fits the data.
        geodesic: also compute geodesic errors (one heat solve per distinct target point).
        ot_reg: entropic regularization of the OT baseline (relative to the mean cost).
    """

    pairs: int = 0
    seed: int = 0
    methods: tuple[str, ...] | None = None
    geodesic: bool = True
    ot_reg: float = 0.05


def _select_pairs(dataset: Dataset, opts: BenchOptions) -> list[tuple[str, str]]:
    pairs = dataset.pairs()
    if 0 < opts.pairs < len(pairs):
        rng = np.random.default_rng(opts.seed)
        pairs = [pairs[i] for i in sorted(rng.choice(len(pairs), opts.pairs, replace=False))]
    return pairs


def resolve_methods(methods: tuple[str, ...] | None, biggest: int) -> tuple[str, ...]:
    """The methods to run on shapes of up to ``biggest`` points: ``methods`` checked (ConfigError
    on an unknown name, or dense OT over its limit), or every method that fits (module doc)."""
    if methods is None:
        fits = [m for m in MATCHERS if m != "ot" or biggest <= OT_MAX_POINTS]
        return (*fits, *(f"{m}_{r}" for m in fits for r in REFINERS))
    if not methods:
        raise ConfigError(f"no methods given; allowed: {', '.join(METHODS)}")
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        raise ConfigError(f"unknown methods {unknown}; allowed: {', '.join(METHODS)}")
    if biggest > OT_MAX_POINTS and any(split_method(m, MATCHERS)[0] == "ot" for m in methods):
        raise ConfigError(f"ot: shapes of up to {biggest} points exceed the dense OT limit of {OT_MAX_POINTS}; drop the ot methods from --methods")
    return tuple(dict.fromkeys(methods))


def _prepare_shapes(
    loaded: dict, methods: tuple[str, ...], config: FuseConfig, cache: FlowCache | None, show_progress: bool
) -> dict[str, PreparedShape]:
    """Geodesics, GFE and (when a method needs one) a flow for each loaded shape."""
    with_flow = needs_flows([split_method(m, MATCHERS)[0] for m in methods])
    prepared: dict[str, PreparedShape] = {}
    for name in progress(list(loaded), desc="shapes", disable=not show_progress):
        shape, lm = loaded.pop(name)
        prepared[name] = embed_shape(shape, lm, config, cache, show_progress, with_flow=with_flow)
    return prepared


def _bases(prepared: dict[str, PreparedShape], methods: tuple[str, ...], spec: RefineSpec, cache: FlowCache | None, show_progress: bool) -> tuple[dict, dict]:
    """Each shape's eigenfunctions when a refined method runs (from the spectral cache unless the
    run has no cache): (bases by name, seconds spent computing each)."""
    from fusereg.correspondence.spectral import SpectralCache, load_or_compute_basis

    refiners = {split_method(m, MATCHERS)[1] for m in methods} - {None}
    if not refiners:
        return {}, {}
    k = max(REFINERS[r].config_type().k_final for r in refiners) + 1
    spectral = SpectralCache() if cache is not None else None
    bases, seconds = {}, {}
    for name, p in progress(list(prepared.items()), desc="eigenfunctions", disable=not show_progress):
        bases[name], _, seconds[name] = load_or_compute_basis(p.shape, k, spectral, laplacian=spec.laplacian)
    return bases, seconds


def _matchers(methods: tuple[str, ...], opts: BenchOptions) -> dict:
    """The initial matchers the methods need, by name, the OT one with ``opts.ot_reg``."""
    matchers = {m: MATCHERS[m] for m in dict.fromkeys(split_method(m, MATCHERS)[0] for m in methods)}
    if "ot" in matchers:  # the one matcher setting the benchmark exposes
        matchers["ot"] = functools.partial(match_ot, reg=opts.ot_reg)
    return matchers


def _score_pairs(
    dataset: Dataset,
    pairs: list[tuple[str, str]],
    prepared: dict[str, PreparedShape],
    methods: tuple[str, ...],
    matchers: dict,
    bases: dict,
    config: FuseConfig,
    geodesic: bool,
    show_progress: bool,
) -> list[dict]:
    """One row of scores per pair (every method's metrics and map time). Pairs are taken by
    target, so that each target's distance table and embedding index are built once."""
    from fusereg.geometry.differential import outward_normals

    rows = []
    normals = {name: outward_normals(p.shape) for name, p in prepared.items()}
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
            initial = {name: m(src.embedded, tgt.embedded, config.ode, index) for name, m in matchers.items()}
            for method in methods:
                start, ref = split_method(method, MATCHERS)
                corr = initial[start]
                if ref is not None:
                    settings = config.refine.refiner_config(ref)
                    gfe = {"source_gfe": src.gfe.values, "target_gfe": tgt.gfe.values}
                    corr = refine_correspondence(corr, bases[a], bases[b], ref, **gfe, source_points=src.shape.points, target_points=y, config=settings)
                pred = corr.target_index
                row[f"{method}_eucl"] = float(euclidean_errors(pred[known], gt[known], y, eucl_norm).mean())
                if table is not None:
                    row[f"{method}_geod"] = float(geodesic_errors(pred[known], gt[known], table, geo_diam).mean())
                row[f"{method}_coverage"] = coverage(pred, len(y))
                row[f"{method}_dirichlet"] = dirichlet_energy(pred, src.shape, y, edges)
                row[f"{method}_map_s"] = corr.seconds
                found = judge_map(src.shape, tgt.shape, pred, src.gfe, tgt.gfe, src.landmarks, tgt.landmarks, config.verdict, normals[a], normals[b])
                row[f"{method}_verdict"] = found.to_dict()
            rows.append(row)
            bar.update(1)
        del table  # a full target table can be ~200 MB
    bar.close()
    return rows


def _summary(rows: list[dict], prepared: dict[str, PreparedShape], methods: tuple[str, ...], basis_s: dict) -> dict:
    """Means over pairs of every method's metrics, median map times, median timings per shape,
    counts, and FUSE / KNN, plain and after each refiner."""

    def mean(key):
        vals = [r[key] for r in rows if key in r]
        return float(np.mean(vals)) if vals else None

    summary = {f"{m}_{k}": mean(f"{m}_{k}") for m in methods for k in ("eucl", "geod", "coverage", "dirichlet")}
    summary.update({f"{m}_map_s": float(np.median([r[f"{m}_map_s"] for r in rows])) if rows else None for m in methods})
    summary.update({f"{m}_pass_share": float(np.mean([r[f"{m}_verdict"]["status"] == "ok" for r in rows])) if rows else None for m in methods})
    trained = [p.train_s for p in prepared.values() if p.flow is not None and not p.cached]
    computed = [s for s in basis_s.values() if s > 0]
    summary.update(
        {
            "train_s_per_shape": float(np.median(trained)) if trained else None,
            "geodesics_s_per_shape": float(np.median([p.geodesics_s for p in prepared.values()])),
            "basis_s_per_shape": float(np.median(computed)) if computed else None,
            "map_s_per_pair": summary.get("fuse_map_s"),
            "pairs": len(rows),
            "shapes": len(prepared),
            "flows_cached": sum(p.cached for p in prepared.values() if p.flow is not None),
            "bases_cached": sum(s == 0 for s in basis_s.values()),
        }
    )
    for suffix in ("", *(f"_{r}" for r in REFINERS)):
        f, k = summary.get(f"fuse{suffix}_eucl"), summary.get(f"knn{suffix}_eucl")
        if f is not None and k:
            summary[f"fuse{suffix}_over_knn{suffix}"] = f / k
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

    if opts.methods is not None:
        resolve_methods(opts.methods, 0)  # a misspelt name fails before any file is read
    pairs = _select_pairs(dataset, opts)
    needed = sorted({n for p in pairs for n in p}, key=dataset.names.index)
    # Everything is loaded first: a bad file or an impossible option fails before any training.
    loaded = {name: dataset.load(name) for name in needed}
    methods = resolve_methods(opts.methods, max(len(shape.points) for shape, _ in loaded.values()))
    log.info("%d pairs over %d shapes, %d methods, torch threads %d", len(pairs), len(needed), len(methods), torch.get_num_threads())

    prepared = _prepare_shapes(loaded, methods, config, cache, show_progress)
    bases, basis_s = _bases(prepared, methods, config.refine, cache, show_progress)
    rows = _score_pairs(dataset, pairs, prepared, methods, _matchers(methods, opts), bases, config, opts.geodesic, show_progress)
    return {
        "dataset": str(dataset.root),
        "config": config.to_dict(),
        "options": {**dataclasses.asdict(opts), "methods": list(methods)},
        "versions": software_versions(),
        "torch_threads": torch.get_num_threads(),
        "shapes": {
            n: {"points": len(p.shape.points), "geodesics_s": p.geodesics_s, "train_s": p.train_s, "cached": p.cached, "gfe_scale": p.gfe.scale, "basis_s": basis_s.get(n)}
            for n, p in prepared.items()
        },
        "pairs": rows,
        "summary": _summary(rows, prepared, methods, basis_s),
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }


def format_table(result: dict) -> str:
    """The summary as a plain-text table (means over pairs; lower is better but for coverage)."""
    s = result["summary"]
    methods = [m for m in result["options"]["methods"]]
    cols = ("eucl", "geod", "coverage", "dirichlet", "map_s", "pass_share")
    width = max(12, *(len(m) + 2 for m in methods))
    lines = [f"{'method':<{width}}" + "".join(f"{c:>11}" for c in cols)]
    for m in methods:
        cells = []
        for c in cols:
            v = s.get(f"{m}_{c}")
            cells.append(f"{v:>11.4f}" if v is not None else f"{'-':>11}")
        lines.append(f"{m:<{width}}" + "".join(cells))
    lines.append("")
    fmt = lambda v, unit="": "-" if v is None else f"{v:.3f}{unit}"
    lines.append(
        f"pairs {s['pairs']}, shapes {s['shapes']} ({s['flows_cached']} flows cached); "
        f"geodesics {fmt(s['geodesics_s_per_shape'], ' s')}/shape, training {fmt(s['train_s_per_shape'], ' s')}/shape, "
        f"eigenfunctions {fmt(s['basis_s_per_shape'], ' s')}/shape ({s['bases_cached']} cached), "
        f"FUSE map {fmt(s['map_s_per_pair'], ' s')}/pair (medians)"
    )
    for key in sorted(k for k in s if k.startswith("fuse") and "_over_knn" in k):
        fuse, _, knn = key.partition("_over_")
        lines.append(f"{fuse} / {knn} Euclidean error: {s[key]:.3f}")
    return "\n".join(lines)
