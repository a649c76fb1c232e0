"""Run a graph: nodes in dependency order, each result kept on disk and reused while it is valid.

Layout of an output folder::

    DIR/
      nodes/NODE/OUTPUT.SUFFIX     each output in its kind's format (fusereg.pipeline.kinds)
      nodes/NODE/manifest.json     stage, parameters, the hash of every input, output hashes,
                                   package version, timings
      run.json                     the last run: inputs, every node's status and time
      report.md                    metrics tables and pictures of the last run

A node's **key** hashes its stage (name and version), its resolved parameters, the hashes of its
inputs (file contents for graph inputs, output hashes for node inputs) and the fusereg version.
A node whose manifest holds the same key, with its output files intact, is reused without being
loaded; otherwise it runs. So changing one parameter reruns that node and, when its outputs
change, what depends on them. Each node is written into a hidden temporary folder that is renamed
into place only when complete: a run killed midway leaves finished nodes and no half-written one.
One run at a time per folder (a lock file guards it).
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import logging
import os
import shutil
import time
from pathlib import Path

from fusereg.errors import ConfigError, FuseregError
from fusereg.io import atomic_path, read_json, require_file, write_json
from fusereg.pipeline.graph import Graph, Node, Ref
from fusereg.pipeline.kinds import KINDS, file_hash
from fusereg.threads import use as use_threads

__all__ = ["NodeResult", "RunResult", "NodeError", "NodeBug", "run_graph", "node_key", "MANIFEST_FORMAT"]

log = logging.getLogger(__name__)

MANIFEST_FORMAT = "fusereg.node/1"


class NodeError(FuseregError):
    """A stage refused its input (or a file it reads or writes); the message names the node and
    its stage, ``__cause__`` is the stage's own error."""


class NodeBug(RuntimeError):
    """A stage raised an unexpected exception: a bug, not bad input, so not a FuseregError (the
    command line shows its traceback). The message names the node, its stage and the exception;
    ``__cause__`` is the exception with the stage's traceback."""


@dataclasses.dataclass(frozen=True)
class NodeResult:
    """What became of one node in a run.

    Attributes:
        name, stage: the node and its stage.
        status: "ran" (computed now), "cached" (valid result in this folder) or "reused" (valid
            result in a shared folder, e.g. a batch's nodes that do not depend on the input).
        seconds: time the stage took when it was computed (for cached nodes: back then).
        directory: the folder holding its outputs and manifest.
        outputs: output name -> file.
        hashes: output name -> SHA-256 of the file.
        key: the node's cache key.
        kinds: output name -> the kind its file was written as (a name in
            :data:`fusereg.pipeline.kinds.KINDS`), which says how to read it.
    """

    name: str
    stage: str
    status: str
    seconds: float
    directory: Path
    outputs: dict[str, Path]
    hashes: dict[str, str]
    key: str
    kinds: dict[str, str] = dataclasses.field(default_factory=dict)


@dataclasses.dataclass(frozen=True)
class RunResult:
    """One run of a graph: every node's result, in dependency order.

    A job reads a node's results with :meth:`value` (the Python value) and :meth:`export` (its
    file under a name of the job's choosing); how outputs are kept on disk stays in this package.
    """

    graph: str
    out_dir: Path
    nodes: dict[str, NodeResult]
    seconds: float
    _values: dict = dataclasses.field(default_factory=dict, init=False, repr=False, compare=False)

    @property
    def executed(self) -> list[str]:
        """Names of the nodes computed in this run."""
        return [n for n, r in self.nodes.items() if r.status == "ran"]

    def output(self, node: str, name: str | None = None) -> Path:
        """The file of a node's output (its first output when ``name`` is None)."""
        outs = self.nodes[node].outputs
        return outs[name] if name is not None else next(iter(outs.values()))

    def _port(self, node: str, output: str | None) -> tuple[NodeResult, str]:
        """(the node's result, the output's name); ValueError naming what there is."""
        if node not in self.nodes:
            raise ValueError(f"run of {self.graph}: no node {node!r}; nodes: {list(self.nodes)}")
        res = self.nodes[node]
        if output is None:
            if len(res.outputs) != 1:
                raise ValueError(f"run of {self.graph}: node {node!r} has outputs {list(res.outputs)}; name one")
            return res, next(iter(res.outputs))
        if output not in res.outputs:
            raise ValueError(f"run of {self.graph}: node {node!r} has no output {output!r}; outputs: {list(res.outputs)}")
        return res, output

    def value(self, node: str, output: str | None = None):
        """A node's output as its Python value (a BodyFit, a shape, a dict, ...), read from its file
        with the output's kind; ``output`` may be left out for a node with one output.

        The value is the stored one, whether the node ran now or was cached (a ``colored`` PLY,
        for one, keeps 8-bit colours), so a folder gives the same values on every rerun. It is read
        once per result and the same object is returned to every call: do not modify it.

        Raises ValueError for an unknown node or output, or an output left out of a node with several.
        """
        res, name = self._port(node, output)
        if (node, name) not in self._values:
            self._values[(node, name)] = KINDS[res.kinds[name]].load(res.outputs[name])
        return self._values[(node, name)]

    def export(self, node: str, path: str | Path, output: str | None = None) -> Path:
        """Copy a node's output file (in its kind's format, see :mod:`fusereg.pipeline.kinds`) to
        ``path``, atomically; ``output`` as for :meth:`value`. Returns ``path``."""
        res, name = self._port(node, output)
        path = Path(path)
        with atomic_path(path) as tmp:
            shutil.copyfile(res.outputs[name], tmp)
        return path


def _jsonable(value):
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {k: _jsonable(v) for k, v in dataclasses.asdict(value).items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    return value


def node_key(node: Node, input_hashes: dict[str, str | None]) -> str:
    """The cache key of ``node`` given the hashes of its inputs (see module doc)."""
    from fusereg import __version__

    blob = {
        "stage": node.stage.name,
        "stage_version": node.stage.version,
        "params": _jsonable(node.params),
        "inputs": input_hashes,
        "fusereg": __version__,
    }
    return hashlib.sha256(json.dumps(blob, sort_keys=True).encode()).hexdigest()


def _valid(directory: Path, key: str) -> dict | None:
    """The manifest in ``directory`` when it has ``key`` and intact outputs, else None."""
    path = directory / "manifest.json"
    if not path.is_file():
        return None
    try:
        manifest = read_json(path)
    except FuseregError:
        return None
    if not isinstance(manifest, dict) or manifest.get("format") != MANIFEST_FORMAT or manifest.get("key") != key:
        return None
    for out in manifest.get("outputs", {}).values():
        f = directory / out["file"]
        if not f.is_file() or file_hash(f) != out["hash"]:
            log.warning("%s: %s is missing or changed since it was written; recomputing", directory.name, out["file"])
            return None
    return manifest


def _from_manifest(node: Node, directory: Path, manifest: dict, status: str) -> NodeResult:
    outs = manifest["outputs"]
    return NodeResult(
        node.name,
        node.stage.name,
        status,
        float(manifest.get("seconds", 0.0)),
        directory,
        {k: directory / v["file"] for k, v in outs.items()},
        {k: v["hash"] for k, v in outs.items()},
        manifest["key"],
        {k: v["kind"] for k, v in outs.items()},
    )


@contextlib.contextmanager
def _locked(out_dir: Path):
    import fcntl

    out_dir.mkdir(parents=True, exist_ok=True)
    with open(out_dir / ".lock", "w") as fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise FuseregError(f"{out_dir}: another fusereg run is using this folder") from None
        yield


def _clean_partial(nodes_dir: Path) -> None:
    # Left by a run that was killed; no run holds them (we own the folder's lock).
    if nodes_dir.is_dir():
        for p in nodes_dir.iterdir():
            if p.name.startswith((".tmp-", ".old-")):
                log.debug("removing unfinished %s", p)
                shutil.rmtree(p, ignore_errors=True)


def _check_inputs(graph: Graph, inputs: dict[str, str | Path]) -> dict[str, Path]:
    unknown = sorted(set(inputs) - set(graph.inputs))
    if unknown:
        raise ConfigError(f"{graph.source}: unknown input(s) {unknown}; the graph takes: {sorted(graph.inputs)}")
    missing = [n for n, d in graph.inputs.items() if not d.optional and n not in inputs]
    if missing:
        needed = ", ".join(f"--input {n}=PATH" for n in missing)
        raise ConfigError(f"{graph.source}: missing input(s) {missing} ({needed})")
    paths = {}
    for name, value in inputs.items():
        try:
            paths[name] = require_file(value)
        except (FileNotFoundError, FuseregError) as exc:
            raise type(exc)(f"input {name}: {exc}") from None
    return paths


def run_graph(
    graph: Graph,
    inputs: dict[str, str | Path],
    out_dir: str | Path,
    *,
    reuse: tuple[str | Path, ...] = (),
    report: bool = True,
    threads: int | None = None,
    branches: int = 1,
) -> RunResult:
    """Run ``graph`` on ``inputs`` (graph input name -> file) into ``out_dir`` (see module doc).

    Args:
        reuse: other output folders whose valid node results are read instead of recomputed
            (not copied), e.g. a batch's shared folder.
        report: write ``report.md`` (and its pictures' references) at the end.
        threads: CPU threads for the stages that compute (:func:`fusereg.threads.use`; None: as set).
        branches: how many nodes may run at once. With more than 1, whenever two or more nodes
            that do not depend on each other are due (a source's and a target's branch), they
            run in that many worker processes, which share this process's threads; a node due
            alone runs here with all of them.

    Raises:
        ConfigError / FileNotFoundError / FuseregError for bad inputs or an ``out_dir`` that
        cannot be a folder (before any work); NodeError when a stage refuses its input, NodeBug
        when it raises anything else (the nodes finished before it stay valid for the next run).
    """
    from fusereg.io import check_output_path

    out_dir = check_output_path(out_dir)
    t_start = time.perf_counter()
    paths = _check_inputs(graph, inputs)
    input_hashes = {name: file_hash(p) for name, p in paths.items()}
    nodes_dir = out_dir / "nodes"
    results: dict[str, NodeResult] = {}
    values: dict[tuple[str, str], object] = {}  # values computed or loaded in this run

    def value_of(ref: Ref):
        if ref.node is None:
            return paths.get(ref.output)
        key = (ref.node, ref.output)
        if key not in values:
            res = results[ref.node]
            kind = KINDS[graph.nodes[ref.node].stage.output(ref.output).kind]
            values[key] = kind.load(res.outputs[ref.output])
        return values[key]

    def due(name: str) -> tuple[str, dict, NodeResult | None]:
        """The node's key, its inputs' hashes, and its valid earlier result if there is one."""
        node = graph.nodes[name]
        hashes = {port: (input_hashes.get(ref.output) if ref.node is None else results[ref.node].hashes[ref.output]) for port, ref in node.inputs.items()}
        key = node_key(node, hashes)
        for status, directory in [("cached", nodes_dir / name)] + [("reused", Path(r) / "nodes" / name) for r in reuse]:
            manifest = _valid(directory, key)
            if manifest is not None:
                return key, hashes, _from_manifest(node, directory, manifest, status)
        return key, hashes, None

    def done(name: str, found: NodeResult) -> None:
        results[name] = found
        when = f"{found.seconds:.2f} s" if found.status == "ran" else f"(took {found.seconds:.2f} s when computed)"
        log.info("[%d/%d] %-24s %-7s %s", len(results), len(graph.nodes), name, found.status, when)

    with _locked(out_dir):
        _clean_partial(nodes_dir)
        if threads:
            use_threads(threads)
        if branches > 1:
            _run_branches(graph, branches, due, done, results, paths, nodes_dir, values, value_of)
        else:
            for name, node in graph.nodes.items():
                key, hashes, found = due(name)
                if found is None:
                    found = _execute(node, key, hashes, {p: value_of(r) for p, r in node.inputs.items()}, nodes_dir, values)
                done(name, found)
        result = RunResult(graph.name, out_dir, results, time.perf_counter() - t_start)
        _write_run(graph, paths, input_hashes, result)
        if report:
            from fusereg.pipeline.report import write_report

            write_report(graph, result)
    return result


def _run_branches(graph: Graph, branches: int, due, done, results: dict, paths: dict, nodes_dir: Path, values: dict, value_of) -> None:
    """Run the nodes as their inputs become ready: a node due alone here, nodes due together in
    ``branches`` worker processes (spawned, so no OpenMP state is forked), each with this
    process's threads divided among them. A worker reads its inputs from their files."""
    import multiprocessing
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    from fusereg.progress import is_quiet
    from fusereg.threads import current

    pending = list(graph.nodes)
    running: dict = {}  # future -> node name
    pool = None
    try:
        while pending or running:
            ready = [n for n in pending if all(r.node is None or r.node in results for r in graph.nodes[n].inputs.values())]
            to_run = []
            for name in ready:
                pending.remove(name)
                key, hashes, found = due(name)
                if found is None:
                    to_run.append((name, key, hashes))
                else:
                    done(name, found)
            if len(to_run) == 1 and not running:
                name, key, hashes = to_run[0]
                node = graph.nodes[name]
                done(name, _execute(node, key, hashes, {p: value_of(r) for p, r in node.inputs.items()}, nodes_dir, values))
                continue
            if to_run and pool is None:
                worker_threads = max(1, current() // branches)
                context = multiprocessing.get_context("spawn")
                pool = ProcessPoolExecutor(branches, mp_context=context, initializer=_branch_worker, initargs=(worker_threads, logging.getLogger().level, is_quiet()))
            for name, key, hashes in to_run:
                node = graph.nodes[name]
                files = {p: (None, paths.get(r.output)) if r.node is None else (results[r.node].kinds[r.output], results[r.node].outputs[r.output]) for p, r in node.inputs.items()}
                running[pool.submit(_execute_from_files, node, key, hashes, files, nodes_dir)] = name
            if running:
                finished, _ = wait(running, return_when=FIRST_COMPLETED)
                for future in finished:
                    done(running.pop(future), future.result())
            elif not ready:
                raise FuseregError(f"{graph.source}: nodes {pending} wait on nodes that never ran")  # a bug of the graph's order
    finally:
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
    ordered = {name: results[name] for name in graph.nodes}  # dependency order, as a sequential run
    results.clear()
    results.update(ordered)


def _branch_worker(threads: int, level: int, quiet: bool) -> None:
    from fusereg.progress import set_quiet
    from fusereg.threads import sleep_when_idle, use

    sleep_when_idle()
    use(threads)
    set_quiet(quiet)
    logging.basicConfig(level=level, format="%(message)s")


def _execute_from_files(node: Node, key: str, input_hashes: dict, files: dict, nodes_dir: Path) -> NodeResult:
    """:func:`_execute` in a worker process: ``files`` maps each input port to (kind, file), kind
    None for a graph input (the path itself is the value)."""
    kwargs = {port: path if kind is None else KINDS[kind].load(path) for port, (kind, path) in files.items()}
    return _execute(node, key, input_hashes, kwargs, nodes_dir, {})


def _execute(node: Node, key: str, input_hashes: dict, kwargs: dict, nodes_dir: Path, values: dict) -> NodeResult:
    from fusereg import __version__

    log.debug("%s: running stage %s (key %s)", node.name, node.stage.name, key[:12])
    for port in node.stage.inputs:
        value = kwargs.get(port.name)
        if not (value is None and port.optional) and not isinstance(value, port.classes):
            raise NodeError(f"node {node.name!r}: input {port.name!r} is a {type(value).__name__}, but stage {node.stage.name} takes {port.type_name}")
    t0 = time.perf_counter()
    try:
        produced = node.stage.function(**kwargs, **node.params)
    except (FuseregError, OSError) as exc:  # bad input, or a file that cannot be read or written
        raise NodeError(f"node {node.name!r} (stage {node.stage.name}): {exc}") from exc
    except Exception as exc:  # anything else is a bug: kept apart so that its traceback is shown
        raise NodeBug(f"node {node.name!r} (stage {node.stage.name}) raised {type(exc).__name__}: {exc}") from exc
    seconds = time.perf_counter() - t0
    outputs = node.stage.outputs
    produced = produced if len(outputs) > 1 else (produced,)
    if len(produced) != len(outputs):
        raise NodeError(f"node {node.name!r}: stage {node.stage.name} returned {len(produced)} values for outputs {[o.name for o in outputs]}")

    nodes_dir.mkdir(parents=True, exist_ok=True)
    tmp = nodes_dir / f".tmp-{node.name}-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    try:
        files = {}
        for port, value in zip(outputs, produced):
            if not isinstance(value, port.classes):
                raise NodeError(f"node {node.name!r}: output {port.name!r} is a {type(value).__name__}, expected {port.type_name}")
            kind = KINDS[port.kind]
            fname = f"{port.name}{kind.suffix}"
            kind.save(value, tmp / fname)
            files[port.name] = {"file": fname, "kind": kind.name, "hash": file_hash(tmp / fname)}
            values[(node.name, port.name)] = value
        manifest = {
            "format": MANIFEST_FORMAT,
            "node": node.name,
            "stage": node.stage.name,
            "stage_version": node.stage.version,
            "key": key,
            "params": _jsonable(node.params),
            "inputs": {p: {"from": str(r), "hash": input_hashes[p]} for p, r in node.inputs.items()},
            "outputs": files,
            "fusereg": __version__,
            "seconds": seconds,
            "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        }
        write_json(tmp / "manifest.json", manifest)
        final = nodes_dir / node.name
        old = nodes_dir / f".old-{node.name}-{os.getpid()}"
        if final.exists():
            final.rename(old)
        tmp.rename(final)
        shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return _from_manifest(node, final, manifest, "ran")


def _write_run(graph: Graph, paths: dict[str, Path], hashes: dict[str, str], result: RunResult) -> None:
    from fusereg.jobs.match import software_versions

    write_json(
        result.out_dir / "run.json",
        {
            "graph": graph.name,
            "graph_file": graph.source,
            "inputs": {n: {"path": str(p), "hash": hashes[n]} for n, p in paths.items()},
            "nodes": {
                n: {"stage": r.stage, "status": r.status, "seconds": r.seconds, "directory": str(r.directory), "outputs": {k: str(v) for k, v in r.outputs.items()}}
                for n, r in result.nodes.items()
            },
            "executed": result.executed,
            "seconds": result.seconds,
            "versions": software_versions(),
        },
    )
