"""CPU threads: how many fusereg computes with, one setting, chosen once per process.

torch and the BLAS under numpy and scipy each start one thread per core, and torch's OpenMP
threads spin while they wait for work. Two such processes on one machine then take turns
holding the cores, and each waits on threads the other has descheduled. fusereg decides
instead:

- the count: ``--threads N`` (or :func:`use`), else ``$FUSEREG_THREADS``, else the cores this
  process may run on (its CPU affinity), divided among the workers of a batch
  (:func:`choose`); torch and the BLAS libraries get the same count;
- waiting threads sleep instead of spinning (``OMP_WAIT_POLICY=PASSIVE``) unless the
  environment says otherwise. OpenMP reads it once, when torch is loaded, so the CLI sets it
  first (:func:`sleep_when_idle`); a program importing fusereg sets it itself before torch.
"""

from __future__ import annotations

import logging
import os
import sys

from fusereg.errors import ConfigError

__all__ = ["ENV", "cores", "choose", "use", "current", "sleep_when_idle"]

log = logging.getLogger(__name__)

#: Environment variable with the default thread count (a whole number >= 1).
ENV = "FUSEREG_THREADS"

_current: int | None = None  # set by use()


def cores() -> int:
    """The CPU cores this process may run on (its affinity mask where the system has one)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def _from_env() -> int | None:
    text = os.environ.get(ENV, "").strip()
    if not text:
        return None
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise ConfigError(f"${ENV}={text!r}: give a whole number of threads >= 1")
    return value


def choose(threads: int | None = None, workers: int = 1) -> int:
    """The threads one task uses: ``threads`` when given (>= 1), else ``$FUSEREG_THREADS``, else
    this process's cores shared among ``workers`` tasks running at once (at least 1 each)."""
    if workers < 1:
        raise ConfigError(f"workers must be >= 1, got {workers}")
    if threads is not None and threads != 0:
        if threads < 0:
            raise ConfigError(f"threads must be >= 1 (0 or None: fusereg's choice), got {threads}")
        return int(threads)
    return _from_env() or max(1, cores() // workers)


def use(threads: int) -> int:
    """Compute with ``threads`` threads from now on: torch's intra-op pool (now if torch is
    loaded, else through ``OMP_NUM_THREADS`` when it loads, as in worker processes started
    later) and the BLAS/OpenMP pools numpy and scipy loaded (threadpoolctl). Returns it."""
    from threadpoolctl import threadpool_limits

    if threads < 1:
        raise ConfigError(f"threads must be >= 1, got {threads}")
    os.environ["OMP_NUM_THREADS"] = str(threads)
    torch = sys.modules.get("torch")
    if torch is not None and torch.get_num_threads() != threads:
        torch.set_num_threads(threads)
    threadpool_limits(threads)
    global _current
    _current = int(threads)
    log.debug("compute threads: %d (of %d cores)", threads, cores())
    return threads


def current() -> int:
    """The thread count this process computes with: the last :func:`use`, else :func:`choose`'s
    (for libraries that take a count per call, such as fTetWild)."""
    return _current or choose()


def sleep_when_idle() -> None:
    """Let OpenMP threads sleep, not spin, while they wait (module doc): sets
    ``OMP_WAIT_POLICY=PASSIVE`` unless it is set; only effective before torch is imported."""
    if "torch" in sys.modules:
        log.debug("OMP_WAIT_POLICY not set: torch is already loaded")
        return
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
