"""fusereg.threads: one thread count for torch and BLAS, chosen by fusereg, shared among workers."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
import torch

from fusereg import threads
from fusereg.errors import ConfigError


def test_the_count_is_the_one_given_else_the_environment_else_the_cores_shared(monkeypatch):
    monkeypatch.delenv(threads.ENV, raising=False)
    monkeypatch.setattr(threads, "cores", lambda: 8)
    assert threads.choose(3) == 3
    assert threads.choose() == threads.choose(0) == 8
    assert threads.choose(workers=3) == 2 and threads.choose(workers=16) == 1
    monkeypatch.setenv(threads.ENV, "5")
    assert threads.choose() == 5 and threads.choose(2) == 2


@pytest.mark.parametrize("value", ["zero", "0", "-2"])
def test_a_bad_environment_value_is_named(monkeypatch, value):
    monkeypatch.setenv(threads.ENV, value)
    with pytest.raises(ConfigError, match=rf"\$FUSEREG_THREADS='{value}'"):
        threads.choose()


def test_bad_counts_are_refused():
    with pytest.raises(ConfigError, match="threads must be >= 1"):
        threads.choose(-1)
    with pytest.raises(ConfigError, match="workers must be >= 1"):
        threads.choose(workers=0)
    with pytest.raises(ConfigError, match="threads must be >= 1"):
        threads.use(0)


def test_use_sets_torch_blas_and_the_environment_of_later_workers(monkeypatch):
    from threadpoolctl import threadpool_info

    before = torch.get_num_threads()
    monkeypatch.setenv("OMP_NUM_THREADS", str(before))
    try:
        assert threads.use(2) == 2
        assert torch.get_num_threads() == 2 and os.environ["OMP_NUM_THREADS"] == "2"
        assert all(pool["num_threads"] <= 2 for pool in threadpool_info())
        assert threads.current() == 2  # what fTetWild is handed
    finally:
        threads.use(before)


def test_the_cli_lets_waiting_threads_sleep_and_uses_its_thread_count(tmp_path):
    # A fresh interpreter: OpenMP reads its wait policy once, when torch loads.
    code = (
        "import os, sys\n"
        "from fusereg.cli import main\n"
        "main(['stages', '-q'])\n"
        "import torch\n"
        "print(os.environ.get('OMP_WAIT_POLICY'), torch.get_num_threads())\n"
    )
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_WAIT_POLICY", "OMP_NUM_THREADS")} | {threads.ENV: "1"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True).stdout.split()
    assert out[-2:] == ["PASSIVE", "1"]

