"""Run one graph over many inputs, in local processes or on a Dask cluster.

One graph input varies (e.g. ``source``); the others are fixed. The nodes that do not depend on
the varying input (a template's shape, embedding and flow) run once, into ``DIR/shared``; then
every input runs in its own folder ``DIR/<stem>/`` reusing them. Each input is one task: in a
local process pool, or on a ``dask.distributed`` cluster given by its scheduler address (the
workers must see ``DIR`` and the input files at the same paths, e.g. on a shared filesystem). A
failing input is recorded with its error and does not stop the others; ``DIR/batch.json`` lists
every input's status.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from pathlib import Path

from fusereg.errors import ConfigError
from fusereg.io import write_json
from fusereg.pipeline.graph import Graph
from fusereg.pipeline.runner import run_graph
from fusereg.threads import choose as choose_threads

__all__ = ["BatchItem", "BatchResult", "run_batch", "batch_input_name", "folder_names"]

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class BatchItem:
    """One input of a batch.

    Attributes:
        input: the varying file.
        out_dir: its run folder.
        status: "ok" or "failed".
        seconds: wall time of its run.
        executed: nodes computed for it.
        error: the error message when it failed.
    """

    input: Path
    out_dir: Path
    status: str
    seconds: float
    executed: tuple[str, ...] = ()
    error: str = ""


@dataclasses.dataclass(frozen=True)
class BatchResult:
    """All inputs of a batch, with the shared folder and the summary file."""

    items: tuple[BatchItem, ...]
    shared_dir: Path
    summary: Path
    seconds: float

    @property
    def failed(self) -> list[BatchItem]:
        return [i for i in self.items if i.status != "ok"]


def batch_input_name(graph: Graph, name: str | None) -> str:
    """The graph input that varies: ``name``, else the graph's first declared input."""
    if name is None:
        required = [n for n, d in graph.inputs.items() if not d.optional]
        if not required:
            raise ConfigError(f"{graph.source}: the graph declares no required input to vary over")
        return required[0]
    if name not in graph.inputs:
        raise ConfigError(f"{graph.source}: no graph input {name!r}; inputs: {sorted(graph.inputs)}")
    return name


def _run_item(graph: Graph, inputs: dict, out_dir: str, shared: str, threads: int | None) -> dict:
    """One batch input (runs in a worker: returns plain data, never raises)."""
    from fusereg.errors import FuseregError

    t0 = time.perf_counter()
    try:
        result = run_graph(graph, inputs, out_dir, reuse=(shared,), threads=threads)
        return {"status": "ok", "seconds": time.perf_counter() - t0, "executed": result.executed, "error": ""}
    except (FuseregError, FileNotFoundError, OSError) as exc:
        return {"status": "failed", "seconds": time.perf_counter() - t0, "executed": [], "error": str(exc)}
    except Exception as exc:  # a bug: report it with its traceback (what a fix needs), and go on with the others
        import traceback

        error = f"{type(exc).__name__}: {exc} (a bug in fusereg)\n{traceback.format_exc().rstrip()}"
        return {"status": "failed", "seconds": time.perf_counter() - t0, "executed": [], "error": error}


def _run_shared(graph: Graph, inputs: dict, out_dir: str, threads: int | None) -> list[str]:
    return run_graph(graph, inputs, out_dir, report=False, threads=threads).executed


def folder_names(paths: list[Path]) -> list[str]:
    """One folder name per input: its stem, numbered where stems repeat (never ``shared``)."""
    seen: dict[str, int] = {}
    names = []
    for p in paths:
        stem = p.stem if p.stem != "shared" else "shared_input"
        seen[stem] = seen.get(stem, 0) + 1
        names.append(stem if seen[stem] == 1 else f"{stem}-{seen[stem]}")
    return names


def run_batch(
    graph: Graph,
    paths: list[str | Path],
    out_dir: str | Path,
    *,
    vary: str | None = None,
    fixed: dict[str, str | Path] | None = None,
    workers: int = 2,
    scheduler: str | None = None,
    threads: int | None = None,
) -> BatchResult:
    """Run ``graph`` once per file in ``paths`` (see module doc).

    Args:
        vary: the graph input the files feed (default: the first declared input).
        fixed: the other inputs, shared by every run.
        workers: local worker processes (ignored with ``scheduler``).
        scheduler: address of a dask.distributed scheduler (e.g. ``tcp://host:8786``); None runs
            a local process pool.
        threads: CPU threads per task; None: :func:`fusereg.threads.choose` shares this
            machine's cores among the local workers, and a cluster's tasks take 1 each (a Dask
            worker runs one task per thread).
    """
    from fusereg.io import check_output_path

    out_dir = check_output_path(out_dir)
    threads = (threads or 1) if scheduler is not None else choose_threads(threads, workers)
    vary = batch_input_name(graph, vary)
    fixed = {k: str(v) for k, v in (fixed or {}).items()}
    if vary in fixed:
        raise ConfigError(f"input {vary!r} varies over the batch; do not also pass it with --input")
    paths = [Path(p) for p in paths]
    if not paths:
        raise ConfigError("batch: no input files matched")
    t0 = time.perf_counter()
    shared_dir = out_dir / "shared"
    shared_nodes = [n for n in graph.nodes if not graph.depends_on(n, vary)]
    shared_inputs = {k: v for k, v in fixed.items() if any(r.node is None and r.output == k for n in shared_nodes for r in graph.nodes[n].inputs.values())}
    names = folder_names(paths)
    jobs = [(graph, {**fixed, vary: str(p)}, str(out_dir / name), str(shared_dir), threads) for p, name in zip(paths, names)]

    if scheduler is not None:
        from distributed import Client

        with Client(scheduler) as client:
            if shared_nodes:
                client.submit(_run_shared, graph.subgraph(shared_nodes), shared_inputs, str(shared_dir), threads, pure=False).result()
            futures = [client.submit(_run_item, *job, pure=False) for job in jobs]
            outcomes = client.gather(futures)
    else:
        if shared_nodes:
            log.info("batch: %d shared node(s) first (%s)", len(shared_nodes), ", ".join(shared_nodes))
            _run_shared(graph.subgraph(shared_nodes), shared_inputs, str(shared_dir), threads)
        if workers <= 1:
            outcomes = [_run_item(*job) for job in jobs]
        else:
            import multiprocessing
            from concurrent.futures import ProcessPoolExecutor

            # spawn: a fresh interpreter per worker (torch and forked threads do not mix).
            with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn")) as pool:
                outcomes = list(pool.map(_run_item, *zip(*jobs)))

    items = tuple(
        BatchItem(p, out_dir / name, o["status"], o["seconds"], tuple(o["executed"]), o["error"]) for p, name, o in zip(paths, names, outcomes)
    )
    for item in items:
        if item.status == "ok":
            log.info("%-28s ok      %6.1f s", item.input.name, item.seconds)
        else:
            log.warning("%-28s FAILED  %s", item.input.name, item.error)
    summary = write_json(
        out_dir / "batch.json",
        {
            "graph": graph.name,
            "vary": vary,
            "fixed": fixed,
            "shared_nodes": shared_nodes,
            "items": [
                {"input": str(i.input), "out_dir": str(i.out_dir), "status": i.status, "seconds": i.seconds, "executed": list(i.executed), "error": i.error}
                for i in items
            ],
            "ok": sum(i.status == "ok" for i in items),
            "failed": sum(i.status != "ok" for i in items),
            "seconds": time.perf_counter() - t0,
        },
    )
    return BatchResult(items, shared_dir, summary, time.perf_counter() - t0)
