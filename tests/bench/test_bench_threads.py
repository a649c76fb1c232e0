"""fusereg.bench.threads (``fusereg bench threads``): flows timed alone and side by side."""

from __future__ import annotations

import json

import pytest

from fusereg.bench.threads import run_threads_benchmark
from fusereg.cli import main
from fusereg.errors import ConfigError


def test_flows_are_timed_alone_and_side_by_side(tmp_path, capsys):
    out = tmp_path / "threads.json"
    assert main(["bench", "threads", "--steps", "20", "--points", "500", "--repeats", "1", "--policies", "fusereg", "--out", str(out), "-q"]) == 0
    assert "slowdown" in capsys.readouterr().out
    row = json.loads(out.read_text())["policies"]["fusereg"]
    assert len(row["runs_alone"]) == 1 and len(row["runs_beside"]) == 2
    assert row["alone_s"] > 0 and row["slowdown"] == pytest.approx(row["beside_s"] / row["alone_s"])


def test_bad_options_are_refused():
    with pytest.raises(ConfigError, match="thread policies"):
        run_threads_benchmark(policies=("spin",))
    with pytest.raises(ConfigError, match="processes must be >= 1"):
        run_threads_benchmark(processes=0)
