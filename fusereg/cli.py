"""The ``fusereg`` command line: parse, validate, call the library.

    fusereg match SOURCE TARGET [--landmarks F] [--target-landmarks F] --out DIR
    fusereg bench match --dataset DIR --out results.json [--pairs N]
    fusereg demo [--out DIR]
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

from fusereg.errors import FuseregError

log = logging.getLogger("fusereg")


def _setup(args) -> None:
    level = logging.WARNING if args.quiet else logging.DEBUG if args.verbose else logging.INFO
    logging.basicConfig(level=level, format="%(message)s" if level == logging.INFO else "%(levelname)s %(name)s: %(message)s")
    from fusereg.progress import set_quiet

    set_quiet(args.quiet)


def _fuse_config(args):
    from fusereg.config import apply_overrides, load_config_file
    from fusereg.engine import FuseConfig

    data = load_config_file(args.config) if getattr(args, "config", None) else {}
    data = apply_overrides(data, getattr(args, "set", None) or [])
    return FuseConfig.from_dict(data)


def _cache(args):
    from fusereg.engine import FlowCache

    return None if args.no_cache else FlowCache(args.cache)


def cmd_bench_match(args) -> int:
    from fusereg.bench.match import BenchOptions, format_table, run_match_benchmark
    from fusereg.dataset import load_dataset
    from fusereg.io import write_json

    config = _fuse_config(args)
    dataset = load_dataset(args.dataset)
    methods = tuple(m.strip() for m in args.methods.split(",") if m.strip())
    opts = BenchOptions(pairs=args.pairs, seed=args.seed, methods=methods, geodesic=not args.no_geodesic)
    t0 = time.perf_counter()
    result = run_match_benchmark(dataset, config, opts, _cache(args), show_progress=not args.quiet)
    result["wall_s"] = time.perf_counter() - t0
    print(format_table(result))
    if args.out:
        write_json(args.out, result)
        print(f"wrote {args.out}")
    return 0


def cmd_match(args) -> int:
    from fusereg.matching import match_files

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
    )
    _print_summary(summary, Path(args.out))
    return 0


def _print_summary(summary: dict, out: Path) -> None:
    # Scalars only; the nested parts (config, versions, bodies) are in summary.json.
    for k, v in summary.items():
        if not isinstance(v, (dict, list)):
            print(f"{k}: {v}")
    print(f"full summary: {out / 'summary.json'}")


def cmd_demo(args) -> int:
    from fusereg.demo import run_demo

    config = _fuse_config(args)
    summary = run_demo(Path(args.out), config, seed=args.seed, cache=_cache(args))
    _print_summary(summary, Path(args.out))
    return 0


def _add_common(p: argparse.ArgumentParser, engine: bool = True) -> None:
    p.add_argument("-q", "--quiet", action="store_true", help="only warnings and results")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    if engine:
        p.add_argument("--config", help="YAML/JSON with sections embedding, arch, train, ode")
        p.add_argument("--set", action="append", metavar="KEY=VALUE", help="override one setting, e.g. train.steps=500 (repeatable)")
        p.add_argument("--cache", help="flow cache folder (default: $FUSEREG_CACHE_DIR/flows or ~/.cache/fusereg/flows)")
        p.add_argument("--no-cache", action="store_true", help="always train flows, store nothing")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="fusereg", description="FUSE shape correspondence and scan registration")
    from fusereg import __version__

    parser.add_argument("--version", action="version", version=f"fusereg {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("match", help="match two shapes (meshes or point clouds) with FUSE")
    p.add_argument("source")
    p.add_argument("target")
    p.add_argument("--landmarks", required=True, help="landmarks JSON of the source (and target, unless --target-landmarks)")
    p.add_argument("--target-landmarks", help="landmarks JSON of the target")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--no-render", action="store_true", help="skip the picture")
    _add_common(p)
    p.set_defaults(func=cmd_match)

    p = sub.add_parser("demo", help="FUSE match between two generated Anny bodies, with a picture")
    p.add_argument("--out", default="out/demo", help="output folder (default out/demo)")
    p.add_argument("--seed", type=int, default=0)
    _add_common(p)
    p.set_defaults(func=cmd_demo)

    bench = sub.add_parser("bench", help="benchmarks").add_subparsers(dest="bench", required=True)
    p = bench.add_parser("match", help="FUSE vs baselines on every pair of a dataset")
    p.add_argument("--dataset", required=True, help="folder of meshes with landmarks.json (see fusereg.dataset)")
    p.add_argument("--out", help="results JSON")
    p.add_argument("--pairs", type=int, default=0, help="evaluate a seeded subset of N pairs (default: all)")
    p.add_argument("--seed", type=int, default=0, help="seed of the pair subset")
    p.add_argument("--methods", default="fuse,fuse_anchor,knn,ot", help="comma-separated: fuse, fuse_anchor, knn, ot")
    p.add_argument("--no-geodesic", action="store_true", help="skip geodesic errors (saves one heat solve per target point)")
    _add_common(p)
    p.set_defaults(func=cmd_bench_match)
    return parser


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    _setup(args)
    try:
        return args.func(args)
    except (FuseregError, FileNotFoundError) as exc:
        print(f"fusereg: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("fusereg: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
