"""``fusereg register --each``: many scans, each registered on its own, in parallel.

Every scan gets the whole ``register`` job (:func:`fusereg.jobs.register.register_scan`: its
labelling hypotheses, its verdict) in ``OUT/<scan stem>/``. The template's nodes (shape,
embedding, flow) run once first, into ``OUT/shared``, and every scan reads them there. Scans run
in a local process pool (``workers``; the machine's cores are divided among them,
:mod:`fusereg.threads`) or on a Dask cluster (``scheduler``, whose workers must see ``OUT`` and
the scans at the same paths, e.g. on a shared filesystem).

``OUT/registrations.json`` and ``OUT/report.md`` hold one row per scan: ``ok``; ``refused``
(the scan was registered but no fit passed its verdict: the reasons, as ``register`` exits 3);
``failed`` (an error: a file that cannot be read, a bug; the message). The job's exit code
(:attr:`ManyRegistrations.exit_code`): 0 when every scan is ok, 2 when any failed, else 3.
"""

from __future__ import annotations

import dataclasses
import glob
import logging
import time
from pathlib import Path

from fusereg.errors import FAILED_EXIT_CODE, ConfigError, FuseregError
from fusereg.io import claim_output_folder, write_json, write_text
from fusereg.jobs.register import RESULTS, prepare_template, register_scan
from fusereg.pipeline.batch import folder_names
from fusereg.progress import progress
from fusereg.threads import choose as choose_threads

__all__ = ["ScanOutcome", "ManyRegistrations", "expand_scans", "register_many", "table", "SUMMARY"]

log = logging.getLogger(__name__)

#: What the job writes in its folder (besides ``shared/`` and one folder per scan).
SUMMARY = ("registrations.json", "report.md")
# The settings of register_scan that are the same for every scan (not its scan or landmarks).
_SHARED_OPTIONS = ("body", "model_path", "gender", "pose", "config", "overrides")


@dataclasses.dataclass(frozen=True)
class ScanOutcome:
    """One scan's registration.

    Attributes:
        scan: the scan file.
        out_dir: its results folder.
        status: "ok", "refused" (no plausible fit) or "failed" (an error).
        reasons: why it was refused, or the error.
        seconds: wall time of its registration.
        scan_to_surface_mm: mean distance from the scan to the fitted body (ok scans).
        route: where the chosen fit started ("fuse", "canonical", "joints"), when one was made.
    """

    scan: Path
    out_dir: Path
    status: str
    reasons: tuple[str, ...]
    seconds: float
    scan_to_surface_mm: float | None = None
    route: str | None = None

    def to_dict(self) -> dict:
        return {**dataclasses.asdict(self), "scan": str(self.scan), "out_dir": str(self.out_dir), "reasons": list(self.reasons)}


@dataclasses.dataclass(frozen=True)
class ManyRegistrations:
    """Every scan's outcome, the shared folder, the summary files and the wall time."""

    outcomes: tuple[ScanOutcome, ...]
    shared_dir: Path
    summary: Path
    report: Path
    seconds: float

    def count(self, status: str) -> int:
        return sum(o.status == status for o in self.outcomes)

    @property
    def exit_code(self) -> int:
        """0 every scan ok, 2 any failed with an error, else 3 (some refused)."""
        if self.count("failed"):
            return 2
        return FAILED_EXIT_CODE if self.count("refused") else 0


def expand_scans(patterns) -> list[Path]:
    """Files and quoted globs (``'scans/*.ply'``) -> the scan files, sorted within each glob;
    a pattern that matches no file is an error naming it."""
    paths: list[Path] = []
    for pattern in patterns:
        pattern = str(pattern)
        if glob.has_magic(pattern):
            matched = sorted(Path(p) for p in glob.glob(pattern) if Path(p).is_file())
            if not matched:
                raise ConfigError(f"{pattern}: no scan file matches this pattern")
            paths += matched
        else:
            paths.append(Path(pattern))
    if not paths:
        raise ConfigError("register --each: no scan given")
    return list(dict.fromkeys(paths))


def _register_one(scan: str, out_dir: str, shared: str, threads: int, options: dict) -> dict:
    """One scan (runs in a worker: returns plain data, never raises)."""
    t0 = time.perf_counter()
    row = {"scan": scan, "out_dir": out_dir}
    try:
        # The folder is this job's: a previous run's results there are replaced, not mixed in.
        claim_output_folder(out_dir, "register", RESULTS, what=f"{Path(scan).name}'s folder", overwrite=True)
        reg = register_scan(scan, out_dir, reuse=(shared,), threads=threads, **options)
    except FuseregError as exc:
        return row | {"status": "failed", "reasons": [str(exc)], "seconds": time.perf_counter() - t0}
    except Exception as exc:  # a bug: said with its type, and the other scans go on
        log.exception("%s: internal error", scan)
        return row | {"status": "failed", "reasons": [f"internal error: {type(exc).__name__}: {exc} (a bug in fusereg)"], "seconds": time.perf_counter() - t0}
    surface = reg.summary.get("scan_to_surface_mm") or {}
    return row | {
        "status": "ok" if reg.ok else "refused",
        "reasons": reg.reasons,
        "seconds": time.perf_counter() - t0,
        "scan_to_surface_mm": surface.get("mean") if reg.ok else None,
        "route": reg.summary.get("route"),
    }


def register_many(
    scans,
    out_dir: str | Path,
    *,
    workers: int = 2,
    scheduler: str | None = None,
    threads: int | None = None,
    show_progress: bool = True,
    **options,
) -> ManyRegistrations:
    """Register each of ``scans`` (files or globs, :func:`expand_scans`) on its own (module doc).

    Args:
        out_dir: the job's folder: ``shared/``, one folder per scan, the summary files.
        workers: local worker processes (ignored with ``scheduler``).
        scheduler: a ``dask.distributed`` scheduler's address (``tcp://host:8786``), or a
            ``distributed.Client``'s cluster object; None runs a local process pool.
        threads: CPU threads per scan (None: the cores divided among the local workers; 1 each
            on a cluster).
        options: :func:`~fusereg.jobs.register.register_scan`'s settings, the same for every
            scan (``body``, ``pose``, ``overrides``, ``time_budget``, ...).
    """
    if "landmarks" in options or "joints" in options:
        raise ConfigError("register --each: landmarks and joints belong to one scan; register that scan on its own to give them")
    if workers < 1:
        raise ConfigError(f"workers must be >= 1, got {workers}")
    paths = expand_scans(scans)
    out_dir = Path(out_dir)
    alone = choose_threads(threads)  # the template is made before the scans, with every core
    threads = (threads or 1) if scheduler is not None else choose_threads(threads, min(workers, len(paths)))
    t0 = time.perf_counter()
    shared = out_dir / "shared"
    log.info("register: %d scans, %s; the template first", len(paths), f"on {scheduler}" if scheduler else f"{workers} local worker(s), {threads} thread(s) each")
    template_options = {k: v for k, v in options.items() if k in _SHARED_OPTIONS}
    jobs = [(str(p), str(out_dir / name), str(shared), threads, options) for p, name in zip(paths, folder_names(paths))]
    rows = []
    with progress(total=len(jobs), desc="registering", disable=not show_progress) as bar:
        if scheduler is not None:
            from distributed import Client, as_completed

            with Client(scheduler) as client:
                client.submit(prepare_template, str(shared), threads=threads, pure=False, **template_options).result()
                for future in as_completed([client.submit(_register_one, *job, pure=False) for job in jobs]):
                    rows.append(future.result())
                    bar.update(1)
        else:
            prepare_template(shared, threads=alone, **template_options)
            if workers == 1 or len(jobs) == 1:
                for job in jobs:
                    rows.append(_register_one(*job))
                    bar.update(1)
            else:
                import multiprocessing
                from concurrent.futures import ProcessPoolExecutor, as_completed

                # spawn: a fresh interpreter per worker (torch and forked threads do not mix).
                with ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=multiprocessing.get_context("spawn")) as pool:
                    for future in as_completed([pool.submit(_register_one, *job) for job in jobs]):
                        rows.append(future.result())
                        bar.update(1)
    order = {job[0]: k for k, job in enumerate(jobs)}
    rows.sort(key=lambda r: order[r["scan"]])
    outcomes = tuple(
        ScanOutcome(Path(r["scan"]), Path(r["out_dir"]), r["status"], tuple(r["reasons"]), r["seconds"], r.get("scan_to_surface_mm"), r.get("route"))
        for r in rows
    )
    seconds = time.perf_counter() - t0
    counts = {s: sum(o.status == s for o in outcomes) for s in ("ok", "refused", "failed")}
    summary = write_json(out_dir / "registrations.json", {**counts, "scans": [o.to_dict() for o in outcomes], "seconds": seconds, "workers": 1 if scheduler else workers, "threads": threads})
    report = _write_report(out_dir / "report.md", outcomes, counts, seconds)
    return ManyRegistrations(outcomes, shared, summary, report, seconds)


def table(outcomes) -> list[str]:
    """The outcomes as Markdown table lines (scan, status, mm, route, seconds, reasons)."""
    lines = ["| scan | status | scan to fit (mm) | route | seconds | reasons |", "|---|---|---|---|---|---|"]
    for o in outcomes:
        mm = "" if o.scan_to_surface_mm is None else f"{o.scan_to_surface_mm:.1f}"
        why = "; ".join(o.reasons).replace("|", "/").replace("\n", " ")
        lines.append(f"| {o.scan.name} | {o.status} | {mm} | {o.route or ''} | {o.seconds:.0f} | {why} |")
    return lines


def _write_report(path: Path, outcomes, counts: dict, seconds: float) -> Path:
    head = f"# fusereg register: {len(outcomes)} scans, {counts['ok']} ok, {counts['refused']} refused, {counts['failed']} failed ({seconds:.0f} s)"
    return write_text(path, "\n".join([head, "", *table(outcomes), ""]))
