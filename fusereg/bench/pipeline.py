"""Overhead of the pipeline machinery, as a user meets it: whole ``fusereg run`` processes.

On the first two shapes of a dataset: one fresh run of ``match_meshes``, ``repeats`` unchanged
reruns (process start, validation, hashing and cache checks: the overhead), then a rerun after
changing one metric parameter (what ran, and how long it took).
"""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

from fusereg.dataset import load_dataset
from fusereg.pipeline.graph import shipped_graph

__all__ = ["run_pipeline_benchmark", "format_pipeline_table"]

_GRAPH = shipped_graph("match_meshes")


def _run(cmd: list[str]) -> float:
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    return time.perf_counter() - t0


def run_pipeline_benchmark(dataset_dir: str | Path, out_dir: str | Path, repeats: int = 5, config: str | Path | None = None) -> dict:
    """Figures of the module doc; ``out_dir`` receives the run (start it empty for a fresh run)."""
    ds = load_dataset(dataset_dir)
    out_dir = Path(out_dir)
    cmd = [sys.executable, "-m", "fusereg.cli", "run", str(_GRAPH), "--quiet", "--out", str(out_dir)]
    cmd += ["--input", f"source={ds.paths[0]}", "--input", f"target={ds.paths[1]}", "--input", f"landmarks={ds.root / 'landmarks.json'}"]
    if config:
        cmd += ["--config", str(config)]
    first = _run(cmd)
    reruns = [_run(cmd) for _ in range(repeats)]
    executed_unchanged = json.loads((out_dir / "run.json").read_text())["executed"]
    changed = _run(cmd + ["--set", "metrics.within=0.1"])
    executed_changed = json.loads((out_dir / "run.json").read_text())["executed"]
    return {
        "dataset": str(ds.root),
        "pair": [ds.names[0], ds.names[1]],
        "first_run_s": first,
        "rerun_s": reruns,
        "executed_unchanged": executed_unchanged,
        "changed_param_s": changed,
        "executed_changed": executed_changed,
        "summary": {
            "rerun_overhead_s": statistics.median(reruns),
            "first_run_s": first,
            "changed_metric_param_s": changed,
            "changed_metric_param_executed": len(executed_changed),
        },
    }


def format_pipeline_table(result: dict) -> str:
    s = result["summary"]
    return "\n".join(
        [
            f"pipeline overhead on {result['pair'][0]} -> {result['pair'][1]} (whole processes)",
            f"  first run                 {s['first_run_s']:8.2f} s",
            f"  unchanged rerun (median)  {s['rerun_overhead_s']:8.2f} s   of {len(result['rerun_s'])}; nodes run: {len(result['executed_unchanged'])}",
            f"  metric parameter changed  {s['changed_metric_param_s']:8.2f} s   nodes run: {result['executed_changed']}",
        ]
    )
