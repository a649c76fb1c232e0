"""Atomic file output: write to a temporary file beside the target, then rename.

A run killed midway leaves either the old file or the new one, never half of one.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from pathlib import Path

import numpy as np

__all__ = ["atomic_path", "write_json", "write_npz", "read_json", "check_output_path", "require_file"]

_UMASK = os.umask(0)
os.umask(_UMASK)


@contextlib.contextmanager
def atomic_path(path: str | Path):
    """Yield a temporary path in the target's folder; on success rename it onto ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp" + path.suffix, dir=path.parent)
    os.close(fd)
    try:
        yield tmp
        # mkstemp makes 0600 (and some writers recreate the file); outputs read like any file.
        os.chmod(tmp, 0o666 & ~_UMASK)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def _default(obj):
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"cannot serialise {type(obj).__name__} to JSON")


def write_json(path: str | Path, data) -> Path:
    with atomic_path(path) as tmp:
        with open(tmp, "w") as fh:
            json.dump(data, fh, indent=2, default=_default)
            fh.write("\n")
    return Path(path)


class _DuplicateKey(Exception):
    pass


def _unique_keys(pairs: list) -> dict:
    # json keeps the last of two equal keys without a word; a doubled landmark or setting is a
    # mistake the user has to see.
    seen = set()
    for key, _ in pairs:
        if key in seen:
            raise _DuplicateKey(key)
        seen.add(key)
    return dict(pairs)


def check_output_path(path: str | Path, what: str = "output folder", folder: bool = True) -> Path:
    """``path`` as a Path, refused with a FuseregError naming it when it cannot be written: an
    existing file where a folder goes (``folder``) or the reverse, or a file in place of one of
    its parent folders. Called before any work, since writing fails only once results exist."""
    from fusereg.errors import FuseregError

    path = Path(path)
    if path.exists() and path.is_dir() != folder:
        found = "file, not a folder; choose another path or remove the file" if folder else "folder, not a file; choose another path"
        raise FuseregError(f"{what} {path} is an existing {found}")
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise FuseregError(f"{what} {path}: {parent} is an existing file, not a folder; choose another path")
            break
    return path


def require_file(path: str | Path, what: str = "file") -> Path:
    """``path`` as a Path when it is a regular file; FileNotFoundError ("no such ``what``") when
    nothing is there, FuseregError when it is a directory or not a regular file (a FIFO or a
    device such as /dev/zero, which a reader would block on or read without end)."""
    import stat

    from fusereg.errors import FuseregError

    path = Path(path)
    try:
        mode = path.stat().st_mode
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: no such {what}") from None
    if stat.S_ISDIR(mode):
        raise FuseregError(f"{path}: is a directory, not a file")
    if not stat.S_ISREG(mode):
        raise FuseregError(f"{path}: is not a regular file (a device, pipe or socket); give a file")
    return path


def read_json(path: str | Path):
    """Parse a JSON file; FuseregError naming the file on invalid JSON or a key given twice in
    one object."""
    from fusereg.errors import FuseregError

    path = require_file(path)
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise FuseregError(f"{path}: not a JSON text file (it does not read as UTF-8 text); give a JSON file") from None
    try:
        return json.loads(text, object_pairs_hook=_unique_keys)
    except json.JSONDecodeError as exc:
        raise FuseregError(f"{path}: not valid JSON ({exc})") from None
    except _DuplicateKey as exc:
        raise FuseregError(f"{path}: duplicate key {exc.args[0]!r} in one JSON object (only the last would count); remove one") from None


def write_npz(path: str | Path, **arrays) -> Path:
    """Compressed ``.npz`` that ``np.load`` reads; byte-identical for identical arrays.

    ``np.savez`` stamps each member with the current time, so equal results would hash
    differently; a fixed timestamp makes the file a function of its content (the pipeline's
    cache compares outputs by hash).
    """
    import zipfile

    with atomic_path(path) as tmp:
        with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED) as zf:
            for name, value in arrays.items():
                info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
                info.compress_type = zipfile.ZIP_DEFLATED
                with zf.open(info, "w", force_zip64=True) as fh:
                    np.lib.format.write_array(fh, np.asanyarray(value), allow_pickle=False)
    return Path(path)
