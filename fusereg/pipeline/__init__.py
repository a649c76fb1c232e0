"""Pipeline graphs: stages bound by data, cached and resumable, run locally or on a Dask cluster.

- :mod:`~fusereg.pipeline.registry`: stages (plain functions) by name, ports read from signatures.
- :mod:`~fusereg.pipeline.kinds`: the kinds of values between nodes and their file formats.
- :mod:`~fusereg.pipeline.graph`: graph files and settings, validated before any work.
- :mod:`~fusereg.pipeline.runner`: running a graph with per-node caching and atomic outputs.
- :mod:`~fusereg.pipeline.batch`: one graph over many inputs, in processes or on Dask.
- :mod:`~fusereg.pipeline.report`: the run's ``report.md``.
"""

from fusereg.pipeline.batch import BatchItem, BatchResult, run_batch
from fusereg.pipeline.graph import Graph, Node, Ref, load_graph, parse_graph
from fusereg.pipeline.registry import StageSpec, get_stage, register_stage, stage_names
from fusereg.pipeline.runner import NodeBug, NodeError, NodeResult, RunResult, run_graph

__all__ = [
    "BatchItem",
    "BatchResult",
    "Graph",
    "Node",
    "NodeBug",
    "NodeError",
    "NodeResult",
    "Ref",
    "RunResult",
    "StageSpec",
    "get_stage",
    "load_graph",
    "parse_graph",
    "register_stage",
    "run_batch",
    "run_graph",
    "stage_names",
]
