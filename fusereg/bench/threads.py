"""Threads that never fight: one flow's training alone and beside other fusereg processes.

Each run is a fresh interpreter training one flow at the default settings (or ``steps``) on a
FAUST-size embedding (``points`` points in 5 dimensions: the timing does not depend on the
values, so they are drawn, seeded). ``processes`` of them start at once; each reports its own
training time. Under policy ``fusereg`` each sets its threads as the ``fusereg`` command does
(:mod:`fusereg.threads`: the cores, or ``$FUSEREG_THREADS``; waiting threads sleep); under
``torch`` it keeps torch's own defaults (a thread per core, spinning while waiting), the
behaviour before :mod:`fusereg.threads`. The figure: the median time beside others over the
median time alone, per policy.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import time

from fusereg.errors import ConfigError
from fusereg.threads import ENV

__all__ = ["POLICIES", "run_threads_benchmark", "format_threads_table", "train_one"]

POLICIES = ("fusereg", "torch")


def train_one(steps: int, points: int, policy: str) -> dict:
    """Train one flow in this (fresh) process under ``policy``; its seconds and threads."""
    import numpy as np

    from fusereg import threads

    if policy == "fusereg":
        threads.sleep_when_idle()
        threads.use(threads.choose())
    import torch

    from fusereg.flow.config import TrainConfig
    from fusereg.flow.train import train_velocity

    data = np.random.default_rng(0).standard_normal((points, 5)).astype(np.float32)
    t0 = time.perf_counter()
    train_velocity(data, cfg=TrainConfig(steps=steps), show_progress=False)
    return {"seconds": time.perf_counter() - t0, "threads": torch.get_num_threads()}


def _launch(n: int, steps: int, points: int, policy: str) -> list[dict]:
    code = f"import json; from fusereg.bench.threads import train_one; print(json.dumps(train_one({steps}, {points}, {policy!r})))"
    # As a fresh shell starts it: without the thread settings this process made for itself.
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "OMP_WAIT_POLICY") and not (policy == "torch" and k == ENV)}
    procs = [subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, env=env) for _ in range(n)]
    out = []
    for p in procs:
        stdout, _ = p.communicate()
        if p.returncode != 0:
            raise RuntimeError(f"a timed flow process exited with code {p.returncode}")
        out.append(json.loads(stdout.strip().splitlines()[-1]))
    return out


def run_threads_benchmark(steps: int = 3000, points: int = 20000, processes: int = 2, repeats: int = 3, policies=POLICIES) -> dict:
    """Alone and ``processes`` at once, ``repeats`` times each, per policy (module doc)."""
    unknown = [p for p in policies if p not in POLICIES]
    if unknown or not policies:
        raise ConfigError(f"thread policies {unknown or '(none)'}: choose from {', '.join(POLICIES)}")
    for name, value in (("steps", steps), ("points", points), ("processes", processes), ("repeats", repeats)):
        if value < 1:
            raise ConfigError(f"{name} must be >= 1, got {value}")
    rows = {}
    for policy in policies:
        alone = [_launch(1, steps, points, policy)[0] for _ in range(repeats)]
        shared = [r for _ in range(repeats) for r in _launch(processes, steps, points, policy)]
        a, s = statistics.median(r["seconds"] for r in alone), statistics.median(r["seconds"] for r in shared)
        rows[policy] = {"alone_s": a, "beside_s": s, "slowdown": s / a, "threads": alone[0]["threads"], "runs_alone": alone, "runs_beside": shared}
    return {"steps": steps, "points": points, "processes": processes, "repeats": repeats, "policies": rows}


def format_threads_table(result: dict) -> str:
    n = result["processes"]
    lines = [f"one flow ({result['steps']} steps): alone and with {n - 1} other fusereg process(es) at once, medians of {result['repeats']}"]
    lines.append(f"{'policy':10s} {'threads':>7s} {'alone s':>8s} {'beside s':>9s} {'slowdown':>9s}")
    for policy, r in result["policies"].items():
        lines.append(f"{policy:10s} {r['threads']:7d} {r['alone_s']:8.1f} {r['beside_s']:9.1f} {r['slowdown']:8.2f}x")
    return "\n".join(lines)
