"""``report.md`` of a run: inputs, nodes with their status and time, metrics tables, pictures.

Metrics are every ``metrics``-kind output (scalar entries as a table); pictures every
``picture``-kind output, linked relative to the report so the folder can be moved or shared.
"""

from __future__ import annotations

import os
from pathlib import Path

from fusereg.io import read_json, write_text
from fusereg.pipeline.graph import Graph

__all__ = ["write_report"]


def _fmt(value) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def write_report(graph: Graph, result) -> Path:
    """Write ``result.out_dir / report.md`` for a :class:`~fusereg.pipeline.runner.RunResult`."""
    out_dir = result.out_dir
    lines = [f"# {graph.name}", ""]
    if graph.description:
        lines += [graph.description.strip(), ""]
    ran = len(result.executed)
    lines += [f"{len(result.nodes)} nodes: {ran} computed, {len(result.nodes) - ran} reused; {result.seconds:.1f} s.", ""]
    lines += ["| node | stage | status | seconds |", "|---|---|---|---:|"]
    lines += [f"| {n} | {r.stage} | {r.status} | {r.seconds:.2f} |" for n, r in result.nodes.items()]

    metrics, pictures = [], []
    for name, node in graph.nodes.items():
        for port in node.stage.outputs:
            path = result.nodes[name].outputs[port.name]
            if port.kind == "metrics":
                metrics.append((name, read_json(path)))
            elif port.kind == "picture":
                pictures.append((name, path))
    for name, data in metrics:
        scalars = {k: v for k, v in data.items() if isinstance(v, (int, float, str, bool))}
        lines += ["", f"## {name}", "", "| metric | value |", "|---|---:|"]
        lines += [f"| {k} | {_fmt(v)} |" for k, v in scalars.items()]
    if pictures:
        lines += ["", "## Pictures"]
        for name, path in pictures:
            rel = Path(os.path.relpath(path, out_dir)).as_posix()
            lines += ["", f"### {name}", "", f"![{name}]({rel})"]
    return write_text(out_dir / "report.md", "\n".join(lines) + "\n")
