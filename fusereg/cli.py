"""The ``fusereg`` command line: parse, validate, call the library.

fusereg match SOURCE TARGET [--landmarks F] [--target-landmarks F] --out DIR
fusereg match-volumes SOURCE TARGET [--landmarks F] [--fields F] [--truth F] --out DIR
fusereg bench match --dataset DIR --out results.json [--pairs N]
fusereg demo [--out DIR]
fusereg run PIPELINE [--config F] [--set K=V] [--input NAME=PATH ...] --out DIR
fusereg batch PIPELINE --inputs GLOB [--vary NAME] [--input NAME=PATH ...] --out DIR
fusereg stages | fusereg graph PIPELINE

Exit codes: 0 done; 2 bad input, a one-line "fusereg: error:" naming the file or key (``-v`` adds
the traceback); 1 a bug, always with its traceback; 3 ``register``/``demo``: an implausible fit,
``match-volumes``: an implausible map;
130 interrupted. Output paths are checked before any work; a command's --out folder is claimed
for the run (io.claim_output_folder: the previous run's results removed, another command's refused
unless --overwrite).
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
import traceback
from pathlib import Path

from fusereg import threads
from fusereg.errors import FuseregError

log = logging.getLogger("fusereg")


def _setup(args) -> None:
    level = logging.WARNING if args.quiet else logging.DEBUG if args.verbose else logging.INFO
    logging.basicConfig(level=level, format="%(message)s" if level == logging.INFO else "%(levelname)s %(name)s: %(message)s")
    from fusereg.progress import set_quiet

    set_quiet(args.quiet)
    # One thread count for torch and BLAS, shared among a batch's local workers (fusereg.threads).
    workers = 1 if getattr(args, "scheduler", None) else max(1, getattr(args, "workers", None) or 1)
    threads.use(threads.choose(getattr(args, "threads", None), workers))


def _settings(args) -> dict:
    """The --config file's mapping with the --set items on top (for commands without a graph;
    a graph takes both as they are, to tell per-node settings from broadcast ones)."""
    from fusereg.config import apply_overrides, load_config_file

    return apply_overrides(load_config_file(args.config) if args.config else {}, args.set or ())


def _fuse_config(args):
    from fusereg.fuse import FuseConfig

    return FuseConfig.from_dict(_settings(args))


def _cache(args):
    from fusereg.flow.cache import FlowCache

    return None if args.no_cache else FlowCache(args.cache)


def _emit(result: dict, table: str, out: str | None) -> int:
    """Print a benchmark's table and write its results JSON when asked."""
    from fusereg.io import write_json

    print(table)
    if out:
        write_json(out, result)
        print(f"wrote {out}")
    return 0


def cmd_bench_match(args) -> int:
    from fusereg.bench.match import BenchOptions, format_table, run_match_benchmark
    from fusereg.dataset import load_dataset

    config = _fuse_config(args)
    dataset = load_dataset(args.dataset)
    methods = None if args.methods is None else tuple(m.strip() for m in args.methods.split(",") if m.strip())
    opts = BenchOptions(pairs=args.pairs, seed=args.seed, methods=methods, geodesic=not args.no_geodesic)
    t0 = time.perf_counter()
    result = run_match_benchmark(dataset, config, opts, _cache(args), show_progress=not args.quiet)
    result["wall_s"] = time.perf_counter() - t0
    return _emit(result, format_table(result), args.out)


def cmd_bench_cross(args) -> int:
    from fusereg.bench.cross import CrossOptions, format_cross_table, run_cross_benchmark
    from fusereg.dataset import load_dataset

    config = _fuse_config(args)
    split = lambda text: tuple(x.strip() for x in text.split(",") if x.strip())
    opts = CrossOptions(
        representations=split(args.representations),
        methods=split(args.methods),
        pairs=args.pairs,
        max_shapes=args.shapes,
        seed=args.seed,
        cloud_points=args.cloud_points,
        sdf_spacing=args.sdf_spacing,
    )
    t0 = time.perf_counter()
    result = run_cross_benchmark(load_dataset(args.dataset), config, opts, _cache(args), show_progress=not args.quiet)
    result["wall_s"] = time.perf_counter() - t0
    return _emit(result, format_cross_table(result), args.out)


def cmd_bench_verdict(args) -> int:
    from fusereg.bench.verdict import VerdictBenchOptions, format_verdict_table, run_verdict_benchmark
    from fusereg.dataset import load_dataset

    split = lambda text: tuple(x.strip() for x in text.split(",") if x.strip())
    opts = VerdictBenchOptions(
        names=split(args.shapes or ""), representations=split(args.representations), plantings=split(args.plantings), pairs=args.pairs, seed=args.seed
    )
    t0 = time.perf_counter()
    result = run_verdict_benchmark(load_dataset(args.dataset), _fuse_config(args), opts, _cache(args), show_progress=not args.quiet)
    result["wall_s"] = time.perf_counter() - t0
    return _emit(result, format_verdict_table(result), args.out)


def cmd_bench_scans(args) -> int:
    from fusereg.bench.scans import ScanBenchOptions, format_scan_table, run_scan_benchmark
    from fusereg.config import build_dataclass
    from fusereg.dataset import load_dataset
    from fusereg.fuse import FuseConfig
    from fusereg.landmarks.detection import DetectorConfig
    from fusereg.scan.cleanup import CleanupConfig

    data = _settings(args)
    detector = build_dataclass(DetectorConfig, data.pop("detector", None) or {}, "detector")
    cleanup = build_dataclass(CleanupConfig, data.pop("cleanup", None) or {}, "cleanup")
    config = FuseConfig.from_dict(data)
    profiles = tuple(p.strip() for p in args.profiles.split(",") if p.strip())
    methods = {} if args.methods is None else {"methods": tuple(m.strip() for m in args.methods.split(",") if m.strip())}
    opts = ScanBenchOptions(
        profiles=profiles,
        seed=args.seed,
        max_shapes=args.shapes,
        large_scan=not args.no_large_scan,
        finetune_steps=args.finetune_steps,
        angles=_floats(args.angles, "--angles"),
        **methods,
    )
    t0 = time.perf_counter()
    result = run_scan_benchmark(load_dataset(args.dataset), args.template, config, detector, cleanup, opts, show_progress=not args.quiet)
    result["wall_s"] = time.perf_counter() - t0
    return _emit(result, format_scan_table(result), args.out)


def cmd_bench_volumes(args) -> int:
    from fusereg.errors import ConfigError

    if bool(args.generate) == bool(args.dataset):
        raise ConfigError("bench volumes: give --generate DIR (write a dataset) or --dataset DIR (score one)")
    if args.generate:
        from fusereg.bench.volumes import VOLUME_TET_CONFIG, generate_volume_dataset
        from fusereg.config import build_dataclass

        tets = build_dataclass(type(VOLUME_TET_CONFIG), {**_asdict(VOLUME_TET_CONFIG), **(_settings(args).get("tetrahedra") or {})}, "tetrahedra")
        root = generate_volume_dataset(args.generate, bodies=args.bodies, seed=args.seed, config=tets, show_progress=not args.quiet)
        print(f"wrote {root}")
        return 0
    from fusereg.bench.volumes import format_volume_table, run_volume_benchmark

    methods = tuple(m.strip() for m in args.methods.split(",") if m.strip())
    result = run_volume_benchmark(args.dataset, _fuse_config(args), methods, args.pairs or None, _cache(args), show_progress=not args.quiet)
    return _emit(result, format_volume_table(result), args.out)


def _asdict(obj) -> dict:
    import dataclasses

    return dataclasses.asdict(obj)


def _floats(text: str, option: str) -> tuple[float, ...]:
    """Comma-separated numbers of an option, or a ConfigError naming it."""
    from fusereg.errors import ConfigError

    try:
        return tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise ConfigError(f"{option}: expected comma-separated numbers, got {text!r}") from None


def cmd_bench_body(args) -> int:
    from fusereg.bench.body import BodyBenchOptions, format_body_table, run_body_benchmark

    profiles = tuple(p.strip() for p in args.profiles.split(",") if p.strip())
    faust = tuple(p.strip() for p in args.faust.split(",") if p.strip())
    hard = tuple(p.strip() for p in args.hard_as.split(",") if p.strip())
    opts = BodyBenchOptions(
        anny_bodies=args.anny,
        profiles=profiles,
        poses=args.poses,
        hard_bodies=args.hard,
        hard_inputs=hard,
        max_faust=args.shapes,
        faust_inputs=faust,
        seed=args.seed,
        angles=_floats(args.angles, "--angles"),
        multi_view=_floats(args.multi_view, "--multi-view"),
    )
    t0 = time.perf_counter()
    result = run_body_benchmark(args.dataset, opts, args.work, tuple(args.set or ()))
    result["wall_s"] = time.perf_counter() - t0
    return _emit(result, format_body_table(result), args.out)


def cmd_bench_pairs(args) -> int:
    from fusereg.bench.pairs import PairsBenchOptions, format_pairs_table, run_pairs_benchmark

    opts = PairsBenchOptions(profile=args.profile, max_shapes=args.shapes, seed=args.seed)
    t0 = time.perf_counter()
    result = run_pairs_benchmark(args.dataset, opts, args.work, tuple(args.set or ()), show_progress=not args.quiet)
    result["wall_s"] = time.perf_counter() - t0
    return _emit(result, format_pairs_table(result), args.out)


def cmd_bench_captures(args) -> int:
    from fusereg.bench.captures import CapturesBenchOptions, format_captures_table, run_captures_benchmark

    opts = CapturesBenchOptions(with_joints=not args.no_joints, time_budget=args.time_budget)
    t0 = time.perf_counter()
    result = run_captures_benchmark(args.dataset, opts, args.work, tuple(args.set or ()))
    result["wall_s"] = time.perf_counter() - t0
    return _emit(result, format_captures_table(result), args.out)


def cmd_bench_landmarks(args) -> int:
    from fusereg.bench.landmarks import LandmarkBenchOptions, format_landmark_table, run_landmark_benchmark

    inputs = tuple(p.strip() for p in args.inputs.split(",") if p.strip())
    opts = LandmarkBenchOptions(random_bodies=args.anny, hard_bodies=args.hard, inputs=inputs, max_shapes=args.shapes, seed=args.seed)
    t0 = time.perf_counter()
    result = run_landmark_benchmark(args.dataset, opts, show_progress=not args.quiet)
    result["wall_s"] = time.perf_counter() - t0
    return _emit(result, format_landmark_table(result), args.out)


def cmd_landmarks_pick(args) -> int:
    from fusereg.landmarks.picking import pick_landmarks

    path = pick_landmarks(args.scan, args.out)
    print(f"wrote {path}")
    return 0


def cmd_bench_pipeline(args) -> int:
    from fusereg.bench.pipeline import format_pipeline_table, run_pipeline_benchmark

    result = run_pipeline_benchmark(args.dataset, Path(args.run_dir), args.repeats, args.config)
    return _emit(result, format_pipeline_table(result), args.out)


def cmd_bench_threads(args) -> int:
    from fusereg.bench.threads import format_threads_table, run_threads_benchmark

    result = run_threads_benchmark(args.steps, args.points, args.processes, args.repeats, tuple(p.strip() for p in args.policies.split(",") if p.strip()))
    return _emit(result, format_threads_table(result), args.out)


def _refine_choices() -> tuple[str, ...]:
    from fusereg.correspondence.refine import REFINE_CHOICES

    return REFINE_CHOICES


def cmd_match(args) -> int:
    from fusereg.jobs.match import match_files

    if args.refine:
        args.set = [*(args.set or ()), f"refine.method={args.refine}"]
    config = _fuse_config(args)
    summary = match_files(
        args.source,
        args.target,
        Path(args.out),
        config,
        source_landmarks=args.landmarks,
        target_landmarks=args.target_landmarks or args.landmarks,
        cache=_cache(args),
        render=not args.no_render,
        keep_failed=args.keep_failed,
    )
    _print_summary(summary, Path(args.out))
    if summary["status"] != "ok":
        from fusereg.errors import FAILED_EXIT_CODE

        print("match: the map FAILED its verdict: " + "; ".join(summary["reasons"]), file=sys.stderr)
        return FAILED_EXIT_CODE
    return 0


def cmd_match_volumes(args) -> int:
    from fusereg.jobs.match_volumes import match_volumes, summary_line

    result = match_volumes(
        args.source,
        args.target,
        args.landmarks,
        Path(args.out),
        target_landmarks=args.target_landmarks,
        fields=args.fields,
        truth=args.truth,
        method=args.method,
        config=args.config,
        overrides=tuple(args.set or ()),
        threads=args.threads,
        branches=args.branches,
        render=not args.no_render,
    )
    if not result.ok:
        from fusereg.jobs.match_volumes import FAILED_EXIT_CODE

        print(summary_line(result), file=sys.stderr)
        return FAILED_EXIT_CODE
    print(summary_line(result))
    return 0


def _print_summary(summary: dict, out: Path) -> None:
    # Scalars only; the nested parts (config, versions, bodies) are in summary.json.
    for k, v in summary.items():
        if not isinstance(v, (dict, list)):
            print(f"{k}: {v}")
    print(f"full summary: {out / 'summary.json'}")


def cmd_demo(args) -> int:
    if args.match and args.volumes:
        from fusereg.errors import ConfigError

        raise ConfigError("demo: --match and --volumes are two demos; pick one")
    if args.volumes:
        from fusereg.jobs.volume_demo import run_volume_demo

        s = run_volume_demo(Path(args.out), seed=args.seed, config=args.config, overrides=tuple(args.set or ()), branches=None)
        if s["status"] != "ok":
            from fusereg.jobs.match_volumes import FAILED_EXIT_CODE

            print("demo: volume map FAILED: " + "; ".join(s["reasons"]) + f" (its error against the truth: {s['eucl']:.4f})", file=sys.stderr)
            return FAILED_EXIT_CODE
        print(
            f"demo: volume map {s['source_vertices']} -> {s['target_vertices']} vertices, error {s['eucl']:.4f} of the body's extent "
            f"(interior {s['interior_eucl']:.4f}, boundary {s['boundary_eucl']:.4f}); {s['seconds']:.0f} s"
        )
        print(f"results: {args.out}")
        return 0
    if not args.match:
        from fusereg.jobs.demo import run_scan_demo

        summary = run_scan_demo(Path(args.out), seed=args.seed, pose=args.pose, config=args.config, overrides=tuple(args.set or ()))
        e = summary["truth_errors"]
        if summary["status"] != "ok":
            from fusereg.jobs.register import FAILED_EXIT_CODE

            print("demo: registration FAILED: " + "; ".join(summary["reasons"]), file=sys.stderr)
            if e:
                print(f"demo: (the failed fit is {e['v2v_mm']:.1f} mm from the true body)", file=sys.stderr)
            print(f"report: {Path(args.out) / 'report.md'}", file=sys.stderr)
            return FAILED_EXIT_CODE
        print(
            f"demo: fitted vs true body {e['v2v_mm']:.1f} mm; re-posed scan to the true {args.pose}-pose body: "
            f"skinning {e['repose_lbs_mm']:.1f} mm, offsets {e['repose_offsets_mm']:.1f} mm; {summary['seconds']:.0f} s"
        )
        print(f"report: {Path(args.out) / 'report.md'}")
        return 0
    from fusereg.jobs.match_demo import run_demo

    config = _fuse_config(args)
    summary = run_demo(Path(args.out), config, seed=args.seed, cache=_cache(args))
    _print_summary(summary, Path(args.out))
    if summary["status"] != "ok":
        from fusereg.errors import FAILED_EXIT_CODE

        print("demo: the map FAILED its verdict: " + "; ".join(summary["reasons"]), file=sys.stderr)
        return FAILED_EXIT_CODE
    return 0


def cmd_register(args) -> int:
    from fusereg.errors import ConfigError
    from fusereg.jobs.register import register_scan

    options = dict(
        body=args.body,
        model_path=args.model_path,
        gender=args.gender,
        pose=args.pose,
        config=args.config,
        overrides=tuple(args.set or ()),
        threads=args.threads,
        time_budget=args.time_budget,
        routes=tuple(r.strip() for r in args.routes.split(",") if r.strip()),
    )
    if args.each:
        return _register_each(args, options)
    if args.workers is not None or args.scheduler:
        raise ConfigError("--workers and --scheduler are for --each (many scans, each on its own)")
    reg = register_scan(
        args.scan if len(args.scan) > 1 else args.scan[0],
        Path(args.out),
        landmarks=args.landmarks,
        views_aligned=args.views_aligned,
        joints=args.joints,
        **options,
    )
    from fusereg.jobs.register import FAILED_EXIT_CODE

    if not reg.ok:
        print("register: FAILED: " + "; ".join(reg.reasons), file=sys.stderr)
        print(f"no results written; see {reg.out_dir / 'report.md'} and {reg.out_dir / 'summary.json'}", file=sys.stderr)
        return FAILED_EXIT_CODE
    s = reg.summary["scan_to_surface_mm"]
    lm = reg.summary.get("landmarks", {})
    print(
        f"register: {reg.summary['model']} fitted in {reg.summary['fit_seconds']:.1f} s; scan to fitted surface {s['mean']:.1f} mm mean, "
        f"{s['median']:.1f} median; landmarks {lm.get('source', '?')} (confidence {lm.get('confidence', 1.0):.2f}, "
        f"{len(reg.summary.get('attempts', [])) or 1} labelling(s) fitted)"
    )
    views = reg.summary.get("views")
    if views:
        fits = ", ".join(f"{f:.2f}" for f in views["fitness"][1:])
        print(f"register: {len(views['files'])} views aligned into one cloud (share of each view's points on the view before: {fits})")
    if reg.summary.get("one_view"):
        unseen = reg.summary.get("unseen_share") or 0.0
        print(
            f"register: note: one view: {unseen:.0%} of the fitted body has no scan point within 3 cm; there the body is the model's guess "
            "(checked: the side the camera saw; blue in residuals.png)",
            file=sys.stderr,
        )
    print(f"results: {reg.out_dir}   report: {reg.out_dir / 'report.md'}")
    return 0


def _register_each(args, options: dict) -> int:
    from fusereg.errors import ConfigError
    from fusereg.jobs.register_many import register_many, table

    given = [flag for flag, value in (("--landmarks", args.landmarks), ("--joints", args.joints), ("--views-aligned", args.views_aligned)) if value]
    if given:
        raise ConfigError(f"{', '.join(given)}: for one scan (or its views), not with --each; register that scan on its own to give them")
    many = register_many(args.scan, Path(args.out), workers=args.workers or 2, scheduler=args.scheduler, **options)
    print("\n".join(table(many.outcomes)))
    counts = ", ".join(f"{many.count(s)} {s}" for s in ("ok", "refused", "failed"))
    print(f"register: {len(many.outcomes)} scans, {counts} in {many.seconds:.0f} s   table: {many.report}")
    return many.exit_code


def _inputs(items) -> dict[str, str]:
    from fusereg.errors import ConfigError

    out = {}
    for item in items or []:
        name, sep, path = item.partition("=")
        if not sep or not name or not path:
            raise ConfigError(f"--input {item!r}: expected NAME=PATH")
        out[name] = path
    return out


def _graph(args):
    from fusereg.pipeline import load_graph

    return load_graph(_pipeline_path(args.pipeline), args.config, args.set or ())


def _pipeline_path(name: str) -> Path:
    # A bare name (match_meshes) means the graph shipped with fusereg (pipelines/).
    from fusereg.pipeline.graph import shipped_graph, shipped_graphs

    path = Path(name)
    if path.is_file():
        return path
    if not path.suffix and "/" not in name and name in shipped_graphs():
        return shipped_graph(name)
    raise FileNotFoundError(f"{name}: no such graph file, nor a shipped graph of that name; shipped graphs: {', '.join(shipped_graphs()) or 'none found'}")


def cmd_run(args) -> int:
    from fusereg.pipeline import run_graph

    graph = _graph(args)
    result = run_graph(graph, _inputs(args.input), Path(args.out), threads=args.threads, branches=args.branches or 1)
    ran = len(result.executed)
    print(f"{graph.name}: {len(result.nodes)} nodes, {ran} computed, {len(result.nodes) - ran} reused, {result.seconds:.1f} s")
    print(f"outputs: {Path(args.out) / 'nodes'}   report: {Path(args.out) / 'report.md'}")
    verdict = result.value("verdict") if "verdict" in graph.nodes else None
    if isinstance(verdict, dict) and verdict.get("status") == "failed":
        from fusereg.errors import FAILED_EXIT_CODE

        print(f"{graph.name}: the result FAILED its verdict: " + "; ".join(verdict.get("reasons", ())), file=sys.stderr)
        return FAILED_EXIT_CODE
    return 0


def cmd_batch(args) -> int:
    import glob

    from fusereg.pipeline import run_batch

    graph = _graph(args)
    paths = sorted(glob.glob(args.inputs))
    result = run_batch(
        graph, paths, Path(args.out), vary=args.vary, fixed=_inputs(args.input), workers=args.workers, scheduler=args.scheduler, threads=args.threads
    )
    ok = len(result.items) - len(result.failed)
    print(f"{graph.name}: {len(result.items)} inputs, {ok} ok, {len(result.failed)} failed, {result.seconds:.1f} s   summary: {result.summary}")
    for item in result.failed:
        print(f"  FAILED {item.input}: {item.error}", file=sys.stderr)
    return 1 if result.failed else 0


def _type_name(typ) -> str:
    return getattr(typ, "__name__", None) or str(typ).replace("typing.", "")


def cmd_stages(args) -> int:
    import dataclasses

    from fusereg.pipeline import get_stage, stage_names

    for name in stage_names():
        spec = get_stage(name)
        print(f"{name}: {spec.doc}")
        for port in spec.inputs:
            print(f"    in   {port.name}: {port.type_name}  [{port.kind}]")
        for port in spec.outputs:
            print(f"    out  {port.name}: {port.type_name}  [{port.kind}]")
        for param in spec.params:
            if dataclasses.is_dataclass(param.default):
                fields = ", ".join(f"{k}={v!r}" for k, v in dataclasses.asdict(param.default).items())
                print(f"    param {param.name}: {param.type_name}({fields})")
            else:
                print(f"    param {param.name}: {param.type_name} = {param.default!r}")
    return 0


def cmd_graph(args) -> int:
    graph = _graph(args)
    print(f"{graph.name}: {graph.description}")
    for name, decl in graph.inputs.items():
        print(f"  input {name}{' (optional)' if decl.optional else ''}: {decl.description}")
    for name, node in graph.nodes.items():
        wires = ", ".join(f"{port} <- {ref}" for port, ref in node.inputs.items())
        print(f"  {name} = {node.stage.name}({wires})")
        if args.verbose:
            for k, v in node.params.items():
                print(f"      {k} = {v!r}")
    return 0


def _add_settings(p: argparse.ArgumentParser, config: bool = True, overrides: bool = True) -> None:
    # One declaration, one meaning everywhere: a settings file, and single settings over it. A
    # graph's nodes take a setting by its parameter name, as the engine's sections do.
    if config:
        p.add_argument("--config", metavar="FILE", help="settings file (YAML/JSON), a section or parameter per key, e.g. train: {steps: 800}; nodes: {NODE: {...}} sets one node of a graph; see sample_configs/")
    if overrides:
        p.add_argument(
            "--set",
            action="append",
            metavar="KEY=VALUE",
            help="one setting over the command's settings (and --config), value as YAML, e.g. train.steps=500; NODE.PARAM=VALUE sets one node of a graph (repeatable)",
        )


def _thread_count(text: str) -> int:
    """--threads: a whole number >= 0 (0, as leaving it out: fusereg's choice); argparse's error
    otherwise (torch raised only when the first stage ran)."""
    try:
        value = int(text)
    except ValueError:
        value = -1
    if value < 0:
        raise argparse.ArgumentTypeError(f"{text!r} is not a thread count: give 1 or more (0: fusereg's choice)")
    return value


def _add_threads(p: argparse.ArgumentParser, help: str = "CPU threads of torch and BLAS (default or 0: $FUSEREG_THREADS, else this machine's cores)") -> None:
    p.add_argument("--threads", type=_thread_count, default=None, help=help)


def _add_branches(p: argparse.ArgumentParser, help: str) -> None:
    p.add_argument("--branches", type=_thread_count, default=None, metavar="N", help=help)


def _add_graph_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("pipeline", help="graph file (or the name of one in pipelines/, e.g. match_meshes)")
    _add_settings(p)


def _add_common(p: argparse.ArgumentParser, engine: bool = True) -> None:
    p.add_argument("-q", "--quiet", action="store_true", help="only warnings and results")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    if engine:
        _add_settings(p)
        p.add_argument("--cache", help="flow cache folder (default: $FUSEREG_CACHE_DIR/flows or ~/.cache/fusereg/flows)")
        p.add_argument("--no-cache", action="store_true", help="always train flows, store nothing")


# The files each command writes into its --out folder (caches such as run/ and nodes/ are kept:
# reruns reuse them); a rerun removes the previous run's before it writes (io.claim_output_folder).
_MATCH_OUTPUTS = ("correspondence.npz", "source_colored.ply", "correspondence.png", "report.md", "summary.json")
_MATCH_VOLUMES_OUTPUTS = ("map.npz", "source_mapped.vtu", "source.vtu", "target.vtu", "correspondence.png", "summary.json", "report.md", "landmarks_both.json")
_DEMO_OUTPUTS = (
    *("truth/true_body.ply", "truth/true_params.json", "truth/scan.ply", "demo_summary.json"),  # the scan demo (register's files too: _demo_outputs)
    *("source.ply", "target.ply", "error.png"),  # --match
    *_MATCH_VOLUMES_OUTPUTS,  # --volumes
)
_RUN_OUTPUTS = ("run.json", "report.md")
_BATCH_OUTPUTS = ("batch.json",)


def _register_outputs(args) -> tuple[str, ...]:
    from fusereg.jobs.register import RESULTS
    from fusereg.jobs.register_many import SUMMARY

    return SUMMARY if getattr(args, "each", False) else RESULTS


def _demo_outputs(args) -> tuple[str, ...]:
    from fusereg.jobs.register import RESULTS

    return (*RESULTS, *_DEMO_OUTPUTS)


def _add_overwrite(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="write into a folder holding another command's results or results no run recorded (their files of this command's names are replaced; other files are kept)",
    )


# One function per command declares its arguments (``commands``: the subparsers it joins);
# build_parser calls them in the order of --help.


def _declare_match(commands) -> None:
    p = commands.add_parser(
        "match", help="match two shapes (meshes, point clouds or signed distance fields) with FUSE; exit code 3 when the map fails its verdict"
    )
    p.add_argument("source", help="mesh (.ply .obj .off .stl), point cloud (.ply .pcd .xyz .npy) or signed distance field (.npz .vti)")
    p.add_argument("target", help="as the source")
    p.add_argument("--landmarks", required=True, help="landmarks JSON of the source (and target, unless --target-landmarks)")
    p.add_argument("--target-landmarks", help="landmarks JSON of the target")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--no-render", action="store_true", help="skip the picture")
    p.add_argument("--keep-failed", action="store_true", help="write correspondence.npz even when the map fails its verdict")
    p.add_argument(
        "--refine",
        choices=_refine_choices(),
        help="refinement of the FUSE map on the shapes' eigenfunctions (default shells: ZoomOut held by the embedding, then smooth-shell steps; zoomout_gfe: without them, 0.4 s faster; none: the FUSE map as it is); same as --set refine.method=NAME",
    )
    _add_common(p)
    _add_overwrite(p)
    p.set_defaults(func=cmd_match, outputs={"out": True}, results=_MATCH_OUTPUTS)


def _declare_match_volumes(commands) -> None:
    from fusereg.correspondence.maps import MATCHERS  # light: numpy only

    p = commands.add_parser(
        "match-volumes",
        help="match two volumes (tet meshes, or closed surfaces filled with tets) with FUSE and carry fields over; exit code 3 when the map is implausible",
    )
    p.add_argument("source", help="tet file (.vtu, .msh, .vtk, .mesh, .node/.ele) or closed surface mesh")
    p.add_argument("target", help="as the source")
    p.add_argument(
        "--landmarks",
        help="landmarks JSON of both (per-shape tables by file stem), or of the source with --target-landmarks; for a surface input, "
        "indices count its own vertices; without it, landmarks are detected on each volume's boundary (against Anny's template)",
    )
    p.add_argument("--target-landmarks", help="landmarks JSON of the target")
    p.add_argument("--fields", help="tet file over the target's vertices and tets whose arrays are carried to the source (default: the target's positions)")
    p.add_argument("--truth", help="ground truth .npy: target vertex per source vertex, or (N, 3) true positions (adds errors)")
    p.add_argument("--method", default="fuse", choices=tuple(MATCHERS), help="matcher (default fuse)")
    p.add_argument("--out", required=True, help="output folder (results under readable names, run/ keeps the pipeline's nodes)")
    p.add_argument("--no-render", action="store_true", help="skip the picture")
    _add_settings(p)
    _add_threads(p)
    _add_branches(p, "processes the source's and the target's fill, geodesics and flow run in, side by side (default: 2 where there are 2 threads or more)")
    _add_common(p, engine=False)
    _add_overwrite(p)
    p.set_defaults(func=cmd_match_volumes, outputs={"out": True}, results=_MATCH_VOLUMES_OUTPUTS)


def _declare_demo(commands) -> None:
    p = commands.add_parser("demo", help="the main job on a known body: Anny body -> virtual scan -> fitted body and re-posed scan")
    p.add_argument("--out", default="out/demo", help="output folder (default out/demo)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--pose", default="T", help="target pose of the re-posed scan: T, A, rest (default T)")
    p.add_argument("--match", action="store_true", help="instead: FUSE between two generated Anny bodies (the correspondence demo)")
    p.add_argument("--volumes", action="store_true", help="instead: FUSE between the tet volumes of two Anny bodies, scored against their known truth")
    _add_common(p)
    _add_overwrite(p)
    p.set_defaults(func=cmd_demo, outputs={"out": True}, results=_demo_outputs)


def _declare_register(commands) -> None:
    p = commands.add_parser(
        "register",
        help="fit a body model to a scan and re-pose the scan (the scan_to_body pipeline); exit code 3 when the result is implausible",
    )
    p.add_argument(
        "scan",
        nargs="+",
        help="the raw scan: point cloud (PLY, PCD, XYZ, NPY) or mesh; several: views of one still person (a turn in front of one camera), aligned and fitted as one",
    )
    p.add_argument("--views-aligned", action="store_true", help="several views are already in one frame (a calibrated rig): merge them as they are")
    p.add_argument(
        "--each",
        action="store_true",
        help="register each scan on its own (a folder of scans; quoted globs such as 'scans/*.ply' are expanded) into OUT/<name>/, "
        "with one table of ok / refused / failed in OUT/report.md; exit 0 all ok, 3 some refused, 2 some failed",
    )
    p.add_argument("--workers", type=int, help="with --each: local worker processes (default 2; the cores are divided among them)")
    p.add_argument("--scheduler", help="with --each: a dask.distributed scheduler address (tcp://host:8786) instead of local workers")
    p.add_argument("--out", required=True, help="output folder (results under readable names, run/ keeps the pipeline's nodes)")
    p.add_argument("--body", default="anny", choices=("anny", "smplx"), help="body model (default anny: needs nothing)")
    p.add_argument("--model-path", help="SMPL-X model folder or SMPLX_*.npz file (for --body smplx)")
    p.add_argument("--gender", default="neutral", choices=("neutral", "male", "female"), help="SMPL-X model gender")
    p.add_argument("--pose", default="T", help="target pose: T, A, rest, or a pose JSON file (default T)")
    p.add_argument("--landmarks", help="the scan's landmarks JSON instead of detecting them")
    p.add_argument(
        "--joints",
        help="the capture's 3D joints in the scan's frame and units (Kinect v2 CSV/JSON, OpenPose BODY_25 or COCO-17 JSON): a start and an anchor for the fit",
    )
    p.add_argument(
        "--time-budget",
        type=float,
        default=150.0,
        help="seconds after which no further fit is tried; the best verdict so far is reported (default 150)",
    )
    p.add_argument(
        "--routes",
        default="fuse,start",
        help="where fits may start: fuse (FUSE's map under the detected or given landmarks), start (the body stood up in the scan "
        "in the poses people are scanned in, and posed to --joints); default both, the verdict chooses",
    )
    _add_settings(p)
    _add_threads(p)
    _add_common(p, engine=False)
    _add_overwrite(p)
    p.set_defaults(func=cmd_register, outputs={"out": True}, results=_register_outputs)


def _declare_run(commands) -> None:
    p = commands.add_parser("run", help="run a pipeline graph (cached, resumable)")
    _add_graph_args(p)
    p.add_argument("--input", action="append", metavar="NAME=PATH", help="a graph input file (repeatable)")
    p.add_argument("--out", required=True, help="output folder (nodes/, run.json, report.md)")
    _add_threads(p)
    _add_branches(p, "nodes that do not depend on each other run side by side in this many processes, sharing the threads (default 1)")
    _add_common(p, engine=False)
    _add_overwrite(p)
    p.set_defaults(func=cmd_run, outputs={"out": True}, results=_RUN_OUTPUTS)


def _declare_batch(commands) -> None:
    p = commands.add_parser("batch", help="run a pipeline once per input file, in parallel or on a Dask cluster")
    _add_graph_args(p)
    p.add_argument("--inputs", required=True, help="glob of the files that vary, e.g. 'scans/*.ply' (quote it)")
    p.add_argument("--vary", help="the graph input they feed (default: the graph's first input)")
    p.add_argument("--input", action="append", metavar="NAME=PATH", help="a fixed graph input (repeatable)")
    p.add_argument("--out", required=True, help="output folder: shared/, one folder per input, batch.json")
    p.add_argument("--workers", type=int, default=2, help="local worker processes (default 2)")
    p.add_argument("--scheduler", help="dask.distributed scheduler address, e.g. tcp://host:8786")
    _add_threads(p, "CPU threads per task (default or 0: $FUSEREG_THREADS, else the cores divided among --workers)")
    _add_common(p, engine=False)
    _add_overwrite(p)
    p.set_defaults(func=cmd_batch, outputs={"out": True}, results=_BATCH_OUTPUTS)


def _declare_stages(commands) -> None:
    p = commands.add_parser("stages", help="list the registered pipeline stages and their parameters")
    _add_common(p, engine=False)
    p.set_defaults(func=cmd_stages)


def _declare_graph(commands) -> None:
    p = commands.add_parser("graph", help="print a pipeline graph after validation")
    _add_graph_args(p)
    _add_common(p, engine=False)
    p.set_defaults(func=cmd_graph)


def _declare_bench_match(commands) -> None:
    p = commands.add_parser("match", help="FUSE vs baselines on every pair of a dataset")
    p.add_argument("--dataset", required=True, help="folder of meshes with landmarks.json (see fusereg.dataset)")
    p.add_argument("--out", help="results JSON")
    p.add_argument("--pairs", type=int, default=0, help="evaluate a seeded subset of N pairs (default: all)")
    p.add_argument("--seed", type=int, default=0, help="seed of the pair subset")
    from fusereg.correspondence.maps import MATCHERS  # light: numpy only

    p.add_argument(
        "--methods",
        help=f"comma-separated: a matcher ({', '.join(MATCHERS)}) or a matcher refined, <matcher>_<refiner> (e.g. fuse_zoomout, knn_zoomout_gfe); default: every method that fits the data, refined ones included",
    )
    p.add_argument("--no-geodesic", action="store_true", help="skip geodesic errors (saves one heat solve per target point)")
    _add_common(p)
    p.set_defaults(func=cmd_bench_match, outputs={"out": False})


def _declare_bench_cross(commands) -> None:
    p = commands.add_parser("cross", help="FUSE across representations: each shape as mesh, point cloud and SDF, all nine pairings")
    p.add_argument("--dataset", required=True, help="folder of closed meshes with landmarks.json and shared vertex order (e.g. ../shared/data/faust)")
    p.add_argument("--out", help="results JSON")
    p.add_argument("--representations", default="mesh,pcd,sdf", help="comma-separated subset of mesh, remesh, pcd, sdf (default mesh,pcd,sdf; remesh: the mesh with other triangles, a mesh pair without a shared triangulation)")
    p.add_argument("--methods", default="fuse,knn,fuse_shells", help="comma-separated matchers or refined matchers (default fuse,knn,fuse_shells)")
    p.add_argument("--pairs", type=int, default=0, help="evaluate a seeded subset of N pairs (default: all)")
    p.add_argument("--shapes", type=int, default=0, help="only the first N shapes (default all)")
    p.add_argument("--seed", type=int, default=0, help="seed of the pair subset and the clouds")
    p.add_argument("--cloud-points", type=int, default=10_000, help="samples of each point cloud (default 10000)")
    p.add_argument("--sdf-spacing", type=float, help="SDF grid spacing in the dataset's units (default 0.008: 8 mm for bodies in metres)")
    _add_common(p)
    p.set_defaults(func=cmd_bench_cross, outputs={"out": False})


def _declare_bench_verdict(commands) -> None:
    from fusereg.bench.verdict import PLANTINGS

    p = commands.add_parser("verdict", help="the map verdict on right and planted wrong labellings (hands, feet swapped, mirrored, ...) of people")
    p.add_argument("--dataset", required=True, help="folder of meshes of people with landmarks.json and shared vertex order (e.g. ../shared/data/faust)")
    p.add_argument("--out", help="results JSON")
    p.add_argument("--shapes", help="comma-separated shape names to use (default all): choose the limits on some, report on the others")
    p.add_argument("--representations", default="mesh,pcd,sdf", help="comma-separated subset of mesh, remesh, pcd, sdf (default mesh,pcd,sdf)")
    p.add_argument("--plantings", default=",".join(PLANTINGS), help=f"comma-separated labellings of the target (default {','.join(PLANTINGS)})")
    p.add_argument("--pairs", type=int, default=0, help="evaluate a seeded subset of N pairs (default: all)")
    p.add_argument("--seed", type=int, default=0, help="seed of the pair subset and the clouds")
    _add_common(p)
    p.set_defaults(func=cmd_bench_verdict, outputs={"out": False})


def _declare_bench_scans(commands) -> None:
    p = commands.add_parser("scans", help="virtual scans of a dataset registered to a template (FUSE vs KNN, landmarks)")
    p.add_argument("--dataset", required=True, help="meshes with the template's connectivity and landmarks.json (e.g. ../shared/data/faust)")
    p.add_argument("--template", required=True, help="the template mesh (its landmarks come from the dataset's landmarks.json)")
    p.add_argument("--profiles", default="body_scanner,depth_camera", help="comma-separated scanner profiles")
    p.add_argument("--angles", default="0,45,90", help="camera azimuths (degrees from the body's front) of one-view profiles (default 0,45,90)")
    p.add_argument("--shapes", type=int, default=0, help="only the first N shapes (default: all)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-large-scan", action="store_true", help="skip timing one ~100k-point raw scan")
    p.add_argument("--finetune-steps", type=int, default=500, help="scan flows fine-tune the template's for N steps (0: train afresh)")
    p.add_argument("--methods", help="comma-separated: fuse, knn, or either refined, <start>_<refiner> (e.g. fuse_zoomout_gfe); default: all of them")
    _add_settings(p)  # sections embedding, arch, train, ode, detector, cleanup
    p.add_argument("--out", help="results JSON")
    _add_common(p, engine=False)
    p.set_defaults(func=cmd_bench_scans, outputs={"out": False})


def _declare_bench_body(commands) -> None:
    p = commands.add_parser("body", help="fusereg register on virtual scans of known bodies (Anny, FAUST): fit and re-posing errors")
    p.add_argument("--dataset", help="folder of FAUST-like meshes to scan too (body scanner, and the depth camera when --profiles has it)")
    p.add_argument("--anny", type=int, default=5, help="number of seeded Anny bodies (default 5)")
    p.add_argument("--profiles", default="body_scanner,depth_camera", help="profiles of the Anny scans")
    p.add_argument("--angles", default="0,45,90", help="camera azimuths (degrees from the body's front) of one-view profiles (default 0,45,90)")
    p.add_argument("--multi-view", default="", help="also register each Anny body from several depth-camera views of it turning, at these azimuths (e.g. 0,60,120)")
    p.add_argument("--shapes", type=int, default=0, help="use the first N dataset shapes (default all)")
    p.add_argument("--faust", default="scan", help="dataset shapes as: scan (virtual body-scanner scans), mesh (the meshes), or scan,mesh")
    p.add_argument(
        "--poses",
        default="random",
        choices=("random", "apose", "hard"),
        help="apose: the Anny bodies standing in an A-pose instead; hard: also Anny bodies in hard poses (hands on hips, arms crossed, sitting, lying, ...)",
    )
    p.add_argument("--hard", type=int, default=20, help="number of hard-pose Anny bodies with --poses hard (default 20: two per pose)")
    p.add_argument("--hard-as", default="scan,mesh", help="hard-pose bodies as: scan (body scanner), mesh, or both (default)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--work", help="keep every case's registration here (default: a temporary folder)")
    _add_settings(p, config=False)  # over the scan_to_body graph's settings, as for fusereg register
    p.add_argument("--out", help="results JSON")
    _add_common(p, engine=False)
    p.set_defaults(func=cmd_bench_body, outputs={"out": False, "work": True})


def _declare_bench_register_pairs(commands) -> None:
    p = commands.add_parser("register-pairs", help="register every shape of a dataset, then map every pair through the two fits (vs direct FUSE)")
    p.add_argument("--dataset", required=True, help="folder of meshes with known correspondence and landmarks.json (e.g. ../shared/data/faust)")
    p.add_argument("--profile", default="mesh", help="mesh (register the meshes themselves) or a scanner profile: body_scanner, depth_camera")
    p.add_argument("--shapes", type=int, default=0, help="use the first N shapes (default all)")
    p.add_argument("--seed", type=int, default=0, help="scan seed")
    p.add_argument("--work", help="keep every registration here (default: a temporary folder)")
    _add_settings(p, config=False)  # over the scan_to_body graph's settings, as for fusereg register
    p.add_argument("--out", help="results JSON")
    _add_common(p, engine=False)
    p.set_defaults(func=cmd_bench_pairs, outputs={"out": False, "work": True})


def _declare_bench_captures(commands) -> None:
    p = commands.add_parser("captures", help="fusereg register on every real capture of a folder: registered or refused, route, seconds, joints")
    p.add_argument("--dataset", required=True, help="folder of captures (e.g. ../shared/data/real); NAME_joints.* beside NAME.* is its joints file")
    p.add_argument("--no-joints", action="store_true", help="register without the joints files only")
    p.add_argument("--time-budget", type=float, default=150.0, help="fusereg register's --time-budget (default 150)")
    p.add_argument("--work", help="keep every registration here (default: a temporary folder)")
    _add_settings(p, config=False)  # over the scan_to_body graph's settings, as for fusereg register
    p.add_argument("--out", help="results JSON")
    _add_common(p, engine=False)
    p.set_defaults(func=cmd_bench_captures, outputs={"out": False, "work": True})


def _declare_bench_landmarks(commands) -> None:
    p = commands.add_parser("landmarks", help="which scorer picks the right landmark labelling (detection only; dataset shapes and Anny bodies)")
    p.add_argument("--dataset", help="folder of meshes with landmarks.json (e.g. ../shared/data/faust)")
    p.add_argument("--anny", type=int, default=5, help="seeded random-pose Anny bodies (default 5)")
    p.add_argument("--hard", type=int, default=20, help="seeded hard-pose Anny bodies (default 20)")
    p.add_argument("--inputs", default="mesh,scan", help="each shape as: mesh, scan (body scanner), or both (default)")
    p.add_argument("--shapes", type=int, default=0, help="use the first N dataset shapes (default all)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", help="results JSON")
    _add_common(p, engine=False)
    p.set_defaults(func=cmd_bench_landmarks, outputs={"out": False})


def _declare_bench_volumes(commands) -> None:
    p = commands.add_parser("volumes", help="FUSE inside tet volumes of Anny bodies with known truth (--generate writes the dataset, --dataset scores it)")
    p.add_argument("--generate", metavar="DIR", help="write a dataset with known truth into DIR (fTetWild settings: --set tetrahedra.edge_length_fac=...)")
    p.add_argument("--bodies", type=int, default=6, help="bodies to generate (default 6: 15 pairs)")
    p.add_argument("--seed", type=int, default=0, help="seed of the bodies' phenotypes and poses")
    p.add_argument("--dataset", metavar="DIR", help="a volume dataset to score (see the README's volume dataset format)")
    p.add_argument("--methods", default="fuse,knn", help="comma-separated matchers (default fuse,knn)")
    p.add_argument("--pairs", type=int, default=0, help="score the first N unordered pairs (default: all)")
    p.add_argument("--out", help="results JSON")
    _add_common(p)
    p.set_defaults(func=cmd_bench_volumes, outputs={"out": False, "generate": True})


def _declare_bench_pipeline(commands) -> None:
    p = commands.add_parser("pipeline", help="overhead of fusereg run: fresh run, unchanged reruns, one changed parameter")
    p.add_argument("--dataset", required=True, help="folder of meshes with landmarks.json; its first two shapes are used")
    p.add_argument("--run-dir", required=True, help="folder for the pipeline run (empty for a fresh first run)")
    p.add_argument("--repeats", type=int, default=5, help="unchanged reruns to time (default 5)")
    _add_settings(p, overrides=False)  # the match_meshes graph's, e.g. sample_configs/preview.yaml
    p.add_argument("--out", help="results JSON")
    _add_common(p, engine=False)
    p.set_defaults(func=cmd_bench_pipeline, outputs={"out": False, "run_dir": True})


def _declare_bench_threads(commands) -> None:
    p = commands.add_parser("threads", help="one flow's training alone and beside other fusereg processes, per thread policy")
    p.add_argument("--steps", type=int, default=3000, help="training steps of each flow (default 3000, the default flow's)")
    p.add_argument("--points", type=int, default=20000, help="points of the embedding (default 20000)")
    p.add_argument("--processes", type=int, default=2, help="processes at once in the shared runs (default 2)")
    p.add_argument("--repeats", type=int, default=3, help="runs of each (default 3; medians)")
    p.add_argument("--policies", default="fusereg,torch", help="fusereg (fusereg.threads), torch (torch's defaults), or both (default)")
    p.add_argument("--out", help="results JSON")
    _add_common(p, engine=False)
    p.set_defaults(func=cmd_bench_threads, outputs={"out": False})


def _declare_landmarks_pick(commands) -> None:
    p = commands.add_parser("pick", help="pick a scan's landmarks by clicking (needs a screen)")
    p.add_argument("scan", help="the scan or mesh")
    p.add_argument("--out", required=True, help="landmarks JSON to write (positions, in the format of fusereg.landmarks.format)")
    _add_common(p, engine=False)
    p.set_defaults(func=cmd_landmarks_pick, outputs={"out": False})


def build_parser() -> argparse.ArgumentParser:
    # Each command's output paths are set_defaults(outputs={DEST: True for a folder, False for a
    # file}), checked by _check_outputs before the command runs.
    parser = argparse.ArgumentParser(prog="fusereg", description="FUSE shape correspondence and scan registration")
    from fusereg import __version__

    parser.add_argument("--version", action="version", version=f"fusereg {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    for declare in (
        _declare_match,
        _declare_match_volumes,
        _declare_demo,
        _declare_register,
        _declare_run,
        _declare_batch,
        _declare_stages,
        _declare_graph,
    ):
        declare(sub)
    bench = sub.add_parser("bench", help="benchmarks").add_subparsers(dest="bench", required=True)
    for declare in (
        _declare_bench_match,
        _declare_bench_cross,
        _declare_bench_verdict,
        _declare_bench_scans,
        _declare_bench_body,
        _declare_bench_register_pairs,
        _declare_bench_captures,
        _declare_bench_landmarks,
        _declare_bench_pipeline,
        _declare_bench_threads,
        _declare_bench_volumes,
    ):
        declare(bench)
    lm = sub.add_parser("landmarks", help="landmark tools").add_subparsers(dest="landmarks", required=True)
    _declare_landmarks_pick(lm)
    return parser


def _check_outputs(args) -> list:
    """Refuse output paths that cannot be written before any work: a file where a folder goes
    (or the reverse), a read-only folder, otherwise fail only when the results are written,
    after all the computing. A command's --out folder is claimed for this run (its previous
    run's results removed, io.claim_output_folder); returns [(folder, the folder made)]."""
    from fusereg.io import check_output_path, claim_output_folder

    claimed = []
    for dest, folder in getattr(args, "outputs", {}).items():
        path, what = getattr(args, dest, None), "--" + dest.replace("_", "-")
        if path and dest == "out" and getattr(args, "results", None):
            names = args.results(args) if callable(args.results) else args.results
            claimed.append((path, claim_output_folder(path, args.command, names, what, args.overwrite)))
        elif path:
            check_output_path(path, what, folder)
    return claimed


def main(argv=None) -> int:
    threads.sleep_when_idle()  # before anything loads torch
    args = build_parser().parse_args(argv)
    _setup(args)
    claimed = []
    try:
        claimed = _check_outputs(args)
        return args.func(args)
    except (FuseregError, OSError) as exc:
        # Bad input or a file that cannot be read or written: one line to act on (-v: where).
        if args.verbose:
            traceback.print_exc()
        print(f"fusereg: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("fusereg: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:
        # A bug: always the traceback, which is what a fix needs. A node's message names its node.
        from fusereg.pipeline import NodeBug

        traceback.print_exc()
        what = str(exc) if isinstance(exc, NodeBug) else f"{type(exc).__name__}: {exc}"
        print(f"fusereg: internal error: {what}\n(a bug in fusereg, not in your input: please report it with the traceback above)", file=sys.stderr)
        return 1
    finally:
        from fusereg.io import release_output_folder

        for path, made in claimed:
            release_output_folder(path, made)


if __name__ == "__main__":
    sys.exit(main())
