"""One progress helper for all long work, so bars look alike and obey --quiet."""

from __future__ import annotations

import os
import sys

from tqdm.auto import tqdm

__all__ = ["progress", "set_quiet", "is_quiet"]

_QUIET = [os.environ.get("FUSEREG_QUIET", "") not in ("", "0")]


def set_quiet(quiet: bool) -> None:
    """Silence (or restore) every progress bar of this process."""
    _QUIET[0] = bool(quiet)


def is_quiet() -> bool:
    """Whether bars are silenced (handed on to worker processes)."""
    return _QUIET[0]


def progress(iterable=None, desc: str = "", total: int | None = None, disable: bool = False, **kw):
    """A tqdm bar on stderr; hidden when quiet. Shown on a terminal by default; FUSEREG_PROGRESS=1
    forces bars on, FUSEREG_PROGRESS=0 off (keeps logs and CI output clean)."""
    forced = os.environ.get("FUSEREG_PROGRESS")
    shown = sys.stderr.isatty() if forced is None else forced not in ("", "0")
    hidden = disable or _QUIET[0] or not shown
    return tqdm(iterable, desc=desc, total=total, disable=hidden, leave=False, dynamic_ncols=True, **kw)
