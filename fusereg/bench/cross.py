"""``fusereg bench cross``: FUSE across representations, every shape as a mesh, a point cloud and an SDF.

Each dataset shape (a mesh whose vertices carry the dataset's ground truth) is given in three
representations (:func:`represent`):

- ``mesh``: the mesh itself;
- ``remesh`` (not in the default set): the same surface with other triangles: Open3D's Loop
  subdivision, then quadric decimation back to the mesh's face count. FAUST's registrations share
  one triangulation, so their cotangent Laplacians are alike to the last triangle and mesh ->
  mesh is flattered: this cell measures a mesh pair without that help;
- ``pcd``: a fresh uniform sampling of its surface (``cloud_points``, 10k, seeded; not its
  vertices) with isotropic Gaussian noise of ``cloud_noise`` times the shape's largest extent
  (0.05 %: about 0.9 mm on a FAUST body), and normals estimated from the points alone
  (:func:`fusereg.geometry.differential.outward_normals`), as a raw cloud file would come;
- ``sdf``: its signed distance field (:func:`fusereg.sdf.sdf_from_mesh`, the default 8 mm grid
  and its 15k level-set samples).

All source -> target pairings (nine of the default three) run on every pair (source before
target in name order), for each method: a matcher of :data:`fusereg.correspondence.maps.MATCHERS` (``fuse``, ``knn``) or one
refined, ``<matcher>_<refiner>`` (``fuse_shells``). Errors are measured on the original mesh
vertices, so every cell is scored on the same points: each source vertex is carried onto the
source representation's samples (itself on the mesh, its nearest sample on the cloud, its
projection onto the SDF's level set, then the nearest level-set sample), mapped, and the
predicted target sample is carried back to the target mesh's nearest vertex; the error is its
distance to the true vertex over the target mesh's largest extent, as ``bench match`` does.

``summary``: ``"SRC->TGT"`` -> ``{method: mean error}`` for the nine cells; ``sdf_build_s`` and
``sdf_embed_s`` (build + geodesics + GFE) medians per shape; ``pair_s`` -> method -> median map
seconds; per cell ``<method>_pass_share`` (the share of maps passing the truth-free verdict,
:func:`fusereg.correspondence.verdict.judge_map`, which each row carries as ``<method>_verdict``),
``fuse_over_knn`` (best FUSE method over nearest neighbour) and, for the cells
with an SDF, ``over_mesh`` (best FUSE over the mesh -> mesh cell's) and, when ``remesh`` runs,
``over_remesh`` (over the remesh -> remesh cell's).
"""

from __future__ import annotations

import dataclasses
import logging
import time

import numpy as np

from fusereg.correspondence.maps import MATCHERS, EmbeddingIndex
from fusereg.correspondence.metrics import euclidean_errors, max_pairwise_distance
from fusereg.correspondence.refine import REFINERS, refine_correspondence, split_method
from fusereg.correspondence.verdict import judge_map
from fusereg.dataset import Dataset
from fusereg.errors import ConfigError
from fusereg.flow.cache import FlowCache
from fusereg.fuse import FuseConfig, embed_shape
from fusereg.geometry.differential import outward_normals
from fusereg.jobs.match import software_versions
from fusereg.landmarks.format import Landmarks
from fusereg.progress import progress
from fusereg.shapes import PointCloud, TriangleMesh

__all__ = ["REPRESENTATIONS", "DEFAULT_REPRESENTATIONS", "CrossOptions", "Represented", "represent", "select_pairs", "load_meshes", "prepare_represented", "run_cross_benchmark", "format_cross_table"]

log = logging.getLogger(__name__)

#: Representations :func:`represent` builds; the benchmark runs :data:`DEFAULT_REPRESENTATIONS` unless told.
REPRESENTATIONS = ("mesh", "remesh", "pcd", "sdf")
DEFAULT_REPRESENTATIONS = ("mesh", "pcd", "sdf")


@dataclasses.dataclass(frozen=True)
class CrossOptions:
    """Benchmark settings.

    Attributes:
        representations: which of :data:`REPRESENTATIONS` to build (every pairing of them runs).
        methods: matchers and refined matchers (module doc).
        pairs: a seeded random subset of this many pairs (0: all).
        max_shapes: only the first N shapes of the dataset (0: all).
        seed: seeds the pair subset and the clouds' sampling and noise.
        cloud_points: samples of each point cloud.
        cloud_noise: the clouds' noise, as a fraction of the shape's largest extent.
        sdf_spacing: the SDF grid's spacing (the dataset's units; None: :data:`fusereg.sdf.DEFAULT_SPACING`).
    """

    representations: tuple[str, ...] = DEFAULT_REPRESENTATIONS
    methods: tuple[str, ...] = ("fuse", "knn", "fuse_shells")
    pairs: int = 0
    max_shapes: int = 0
    seed: int = 0
    cloud_points: int = 10_000
    cloud_noise: float = 0.0005
    sdf_spacing: float | None = None

    def __post_init__(self):
        bad = [r for r in self.representations if r not in REPRESENTATIONS]
        if bad or not self.representations:
            raise ConfigError(f"representations {list(self.representations)}; allowed: {', '.join(REPRESENTATIONS)}")
        allowed = (*MATCHERS, *(f"{m}_{r}" for m in MATCHERS for r in REFINERS))
        unknown = [m for m in self.methods if m not in allowed]
        if unknown or not self.methods:
            raise ConfigError(f"unknown methods {unknown or '(none)'}; allowed: {', '.join(allowed)}")
        if self.cloud_points < 100 or not 0 <= self.cloud_noise < 0.05:
            raise ConfigError("cloud_points must be >= 100 and cloud_noise in [0, 0.05)")
        if self.sdf_spacing is not None and not self.sdf_spacing > 0:
            raise ConfigError(f"sdf_spacing must be > 0, got {self.sdf_spacing}")


@dataclasses.dataclass(frozen=True, eq=False)
class Represented:
    """One shape in one representation.

    Attributes:
        shape: the mesh, the cloud or the SDF.
        landmarks: the dataset's landmarks carried onto its points.
        carry: (V,) the point each original mesh vertex is carried to.
        build_s: seconds to build it from the mesh.
    """

    shape: object
    landmarks: Landmarks
    carry: np.ndarray
    build_s: float


def represent(mesh: TriangleMesh, landmarks: Landmarks, kind: str, opts: CrossOptions = CrossOptions()) -> Represented:
    """``mesh`` as ``kind`` (module doc), its landmarks and vertices carried onto the result."""
    from scipy.spatial import cKDTree

    t0 = time.perf_counter()
    name = f"{mesh.name}_{kind}"
    if kind == "mesh":
        return Represented(mesh, landmarks, np.arange(len(mesh.vertices)), 0.0)
    if kind == "remesh":
        shape = remesh(mesh, name)
        carry = cKDTree(shape.vertices).query(mesh.vertices)[1]
    elif kind == "pcd":
        from fusereg.geometry.differential import outward_normals

        # Seeded by the shape's name too, so every shape gets its own sampling.
        rng = np.random.default_rng([opts.seed, *map(ord, mesh.name)])
        points = mesh.sample(opts.cloud_points, rng).points
        points = points + rng.normal(0.0, opts.cloud_noise * float(np.ptp(mesh.vertices, axis=0).max()), points.shape)
        shape = PointCloud(points, outward_normals(PointCloud(points)), name=name)
        carry = cKDTree(shape.points).query(mesh.vertices)[1]
    elif kind == "sdf":
        from fusereg.sdf import DEFAULT_SPACING, sdf_from_mesh

        shape = sdf_from_mesh(mesh, spacing=opts.sdf_spacing or DEFAULT_SPACING, name=name)
        carry = shape.nearest_samples(shape.project(mesh.vertices, steps=3))
    else:
        raise ConfigError(f"representation {kind!r}; allowed: {', '.join(REPRESENTATIONS)}")
    moved = Landmarks(landmarks.names, carry[landmarks.indices])
    return Represented(shape, moved, np.asarray(carry, dtype=np.int64), time.perf_counter() - t0)


def remesh(mesh: TriangleMesh, name: str | None = None) -> TriangleMesh:
    """The surface of ``mesh`` with other triangles (the ``remesh`` representation): one Loop
    subdivision, then quadric decimation back to its face count (deterministic)."""
    import open3d as o3d  # lazy: heavy import

    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(mesh.vertices), o3d.utility.Vector3iVector(mesh.faces))
    m = m.subdivide_loop(number_of_iterations=1).simplify_quadric_decimation(len(mesh.faces))
    m.remove_unreferenced_vertices()
    return TriangleMesh(np.asarray(m.vertices, dtype=np.float64), np.asarray(m.triangles, dtype=np.int64), name=name or f"{mesh.name}_remesh")


def select_pairs(dataset: Dataset, names: list[str], count: int = 0, seed: int = 0) -> list[tuple[str, str]]:
    """The dataset's pairs among ``names``: all, or a subset of ``count`` drawn with ``seed``."""
    pairs = [(a, b) for a, b in dataset.pairs() if a in names and b in names]
    if 0 < count < len(pairs):
        rng = np.random.default_rng(seed)
        pairs = [pairs[i] for i in sorted(rng.choice(len(pairs), count, replace=False))]
    return pairs


def load_meshes(dataset: Dataset, pairs: list[tuple[str, str]], bench: str) -> dict:
    """Name -> (mesh, landmarks) of every shape in ``pairs``, all read (and refused) before any
    work; a shape that is not a mesh is refused, since ``bench`` builds the others from it."""
    meshes = {}
    for name in sorted({n for p in pairs for n in p}, key=dataset.names.index):
        shape, lm = dataset.load(name)
        if not isinstance(shape, TriangleMesh):
            raise ConfigError(f"{dataset.root}: {name} is not a mesh; {bench} builds the cloud and the SDF from each shape's mesh")
        meshes[name] = (shape, lm)
    return meshes


def prepare_represented(meshes: dict, opts: CrossOptions, config: FuseConfig, cache: FlowCache | None, show_progress: bool):
    """Every shape in every representation, embedded (flows from the cache or trained), with
    eigenfunctions when a refined method runs: (represented, prepared, bases, timings) keyed by
    (name, representation)."""
    from fusereg.correspondence.spectral import SpectralCache, load_or_compute_basis

    refiners = {split_method(m, MATCHERS)[1] for m in opts.methods} - {None}
    k = max((REFINERS[r].config_type().k_final for r in refiners), default=0) + 1
    spectral = SpectralCache() if cache is not None and refiners else None
    represented, prepared, bases, timings = {}, {}, {}, {}
    jobs = [(name, kind) for name in meshes for kind in opts.representations]
    for name, kind in progress(jobs, desc="shapes x representations", disable=not show_progress):
        mesh, lm = meshes[name]
        rep = represent(mesh, lm, kind, opts)
        t0 = time.perf_counter()
        p = embed_shape(rep.shape, rep.landmarks, config, cache, show_progress=False, with_flow=True)
        key = (name, kind)
        represented[key], prepared[key] = rep, p
        timings[key] = {"points": len(rep.shape.points), "build_s": rep.build_s, "embed_s": rep.build_s + p.geodesics_s, "train_s": p.train_s, "cached": p.cached}
        if refiners:
            bases[key], _, timings[key]["basis_s"] = load_or_compute_basis(rep.shape, k, spectral, laplacian=config.refine.laplacian)
        log.info("%s as %s: %d points, built in %.1fs, embedded in %.1fs", name, kind, len(rep.shape.points), rep.build_s, time.perf_counter() - t0)
    return represented, prepared, bases, timings


def _score(
    dataset: Dataset, meshes: dict, pairs, represented: dict, prepared: dict, bases: dict, opts: CrossOptions, config: FuseConfig, show_progress: bool
) -> list[dict]:
    """One row per (pair, source representation, target representation): each method's mean
    error over the source mesh's vertices and its map seconds."""
    from scipy.spatial import cKDTree

    cells = [(s, t) for s in opts.representations for t in opts.representations]
    starts = list(dict.fromkeys(split_method(m, MATCHERS)[0] for m in opts.methods))
    normals = {key: outward_normals(p.shape) for key, p in prepared.items()}
    rows = []
    bar = progress(total=len(pairs) * len(cells), desc="pairs x cells", disable=not show_progress)
    for a, b in pairs:
        va, vb = meshes[a][0].vertices, meshes[b][0].vertices
        gt = dataset.ground_truth(a, b, len(va), len(vb))
        known = gt >= 0
        norm = max_pairwise_distance(vb)
        for src_kind, tgt_kind in cells:
            src, tgt = prepared[(a, src_kind)], prepared[(b, tgt_kind)]
            back = cKDTree(vb).query(tgt.shape.points)[1]  # target samples -> target mesh vertices
            carry = represented[(a, src_kind)].carry
            index = EmbeddingIndex(tgt.gfe.values)
            initial = {m: MATCHERS[m](src.embedded, tgt.embedded, config.ode, index) for m in starts}
            row = {"source": a, "target": b, "cell": f"{src_kind}->{tgt_kind}"}
            for method in opts.methods:
                start, ref = split_method(method, MATCHERS)
                corr = initial[start]
                if ref is not None:
                    corr = refine_correspondence(
                        corr,
                        bases[(a, src_kind)],
                        bases[(b, tgt_kind)],
                        ref,
                        source_gfe=src.gfe.values,
                        target_gfe=tgt.gfe.values,
                        source_points=src.shape.points,
                        target_points=tgt.shape.points,
                        config=config.refine.refiner_config(ref),
                    )
                pred = back[corr.target_index[carry]]
                row[f"{method}_eucl"] = float(euclidean_errors(pred[known], gt[known], vb, norm).mean())
                row[f"{method}_map_s"] = float(corr.seconds)
                found = judge_map(src.shape, tgt.shape, corr.target_index, src.gfe, tgt.gfe, src.landmarks, tgt.landmarks, config.verdict, normals[(a, src_kind)], normals[(b, tgt_kind)])
                row[f"{method}_verdict"] = found.to_dict()
            rows.append(row)
            bar.update(1)
    bar.close()
    return rows


def _summary(rows: list[dict], timings: dict, opts: CrossOptions) -> dict:
    median = lambda vals: float(np.median(vals)) if len(vals) else None
    summary: dict = {}
    fuse_methods = [m for m in opts.methods if split_method(m, MATCHERS)[0] == "fuse"]
    for s in opts.representations:
        for t in opts.representations:
            cell = f"{s}->{t}"
            mine = [r for r in rows if r["cell"] == cell]
            summary[cell] = {m: float(np.mean([r[f"{m}_eucl"] for r in mine])) if mine else None for m in opts.methods}
            summary[cell].update({f"{m}_pass_share": float(np.mean([r[f"{m}_verdict"]["status"] == "ok" for r in mine])) if mine else None for m in opts.methods})
    best = {cell: min((e[m] for m in fuse_methods if e.get(m) is not None), default=None) for cell, e in summary.items()}
    for cell, errors in summary.items():
        errors["best_fuse"] = best[cell]
        if best[cell] is not None and errors.get("knn"):
            errors["fuse_over_knn"] = best[cell] / errors["knn"]
        if "sdf" in cell and best[cell] is not None:
            for ref, key in (("mesh->mesh", "over_mesh"), ("remesh->remesh", "over_remesh")):
                if best.get(ref):
                    errors[key] = best[cell] / best[ref]
    sdf = [v for (_, kind), v in timings.items() if kind == "sdf"]
    summary["sdf_build_s"] = median([v["build_s"] for v in sdf])
    summary["sdf_embed_s"] = median([v["embed_s"] for v in sdf])
    summary["pair_s"] = {m: median([r[f"{m}_map_s"] for r in rows]) for m in opts.methods}
    summary["pass_share"] = {m: float(np.mean([r[f"{m}_verdict"]["status"] == "ok" for r in rows])) if rows else None for m in opts.methods}
    summary["pairs"] = len({(r["source"], r["target"]) for r in rows})
    summary["maps"] = len(rows)
    trained = [v["train_s"] for v in timings.values() if not v["cached"]]
    summary["train_s_per_shape"] = median(trained)
    return summary


def run_cross_benchmark(
    dataset: Dataset, config: FuseConfig = FuseConfig(), opts: CrossOptions = CrossOptions(), cache: FlowCache | None = None, show_progress: bool = True
) -> dict:
    """Run the benchmark; returns the dict ``fusereg bench cross`` writes as JSON."""
    import torch

    names = list(dataset.names[: opts.max_shapes] if opts.max_shapes else dataset.names)
    pairs = select_pairs(dataset, names, opts.pairs, opts.seed)
    meshes = load_meshes(dataset, pairs, "bench cross")
    log.info("%d pairs over %d shapes, %s, torch threads %d", len(pairs), len(meshes), ", ".join(opts.representations), torch.get_num_threads())
    represented, prepared, bases, timings = prepare_represented(meshes, opts, config, cache, show_progress)
    rows = _score(dataset, meshes, pairs, represented, prepared, bases, opts, config, show_progress)
    return {
        "dataset": str(dataset.root),
        "config": config.to_dict(),
        "options": dataclasses.asdict(opts),
        "versions": software_versions(),
        "torch_threads": torch.get_num_threads(),
        "shapes": {f"{n}:{k}": v for (n, k), v in timings.items()},
        "rows": rows,
        "summary": _summary(rows, timings, opts),
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }


def format_cross_table(result: dict) -> str:
    """The nine cells as a table: rows the source representation, one block per method."""
    s, opts = result["summary"], result["options"]
    reps, methods = opts["representations"], opts["methods"]
    lines = []
    for m in methods:
        lines.append(f"{m:<12}" + "".join(f"{'-> ' + t:>10}" for t in reps))
        for src in reps:
            cells = [s.get(f"{src}->{t}", {}).get(m) for t in reps]
            lines.append(f"{src:<12}" + "".join(f"{c:>10.4f}" if c is not None else f"{'-':>10}" for c in cells))
        lines.append("")
    fmt = lambda v: "-" if v is None else f"{v:.1f} s"
    lines.append(
        f"pairs {s['pairs']} ({s['maps']} maps); SDF build {fmt(s['sdf_build_s'])}, build + embedding {fmt(s['sdf_embed_s'])} per shape; "
        + ", ".join(f"{m} {fmt(v)}" for m, v in s["pair_s"].items())
        + " per map (medians)"
    )
    lines.append("maps passing the verdict: " + ", ".join(f"{m} {'-' if v is None else f'{v:.0%}'}" for m, v in s["pass_share"].items()))
    return "\n".join(lines)
