"""Atomic file output: write to a temporary file beside the target, then rename.

A run killed midway leaves either the old file or the new one, never half of one; a write that
fails (a full or read-only disk) names the target, not the temporary file.

A run owns its output folder (:func:`claim_output_folder`): the names it writes are listed in
:data:`OUTPUTS_MARKER` there, and a rerun first removes the ones the previous run listed, so
that a failed or partial rerun never leaves an earlier run's results beside its own.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from pathlib import Path

import numpy as np

__all__ = [
    "atomic_path",
    "write_json",
    "write_text",
    "write_npz",
    "read_json",
    "check_output_path",
    "claim_output_folder",
    "release_output_folder",
    "require_file",
    "OUTPUTS_MARKER",
]

#: The file in an output folder naming the command that owns it and the outputs it writes.
OUTPUTS_MARKER = ".fusereg-outputs.json"

_UMASK = os.umask(0)
os.umask(_UMASK)


@contextlib.contextmanager
def atomic_path(path: str | Path):
    """Yield a temporary path in the target's folder; on success rename it onto ``path``.

    An OSError of the write itself (on the temporary file, or on an open file, which names no
    file) becomes an :class:`~fusereg.errors.OutputError` naming ``path``."""
    path = Path(path)
    tmp = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp" + path.suffix, dir=path.parent)
        os.close(fd)
        yield tmp
        # mkstemp makes 0600 (and some writers recreate the file); outputs read like any file.
        os.chmod(tmp, 0o666 & ~_UMASK)
        os.replace(tmp, path)
    except BaseException as exc:
        if tmp is not None:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
        if isinstance(exc, OSError) and not hasattr(exc, "fusereg_path") and exc.filename in (None, tmp, str(path.parent), str(path)):
            raise _write_error(path, exc) from None
        raise


def _write_error(path: Path, exc: OSError):
    from fusereg.errors import OutputError

    error = OutputError(f"{path}: cannot write it ({exc.strerror or exc}); check the disk's free space and permissions, or choose another folder")
    error.errno, error.fusereg_path = exc.errno, str(path)
    return error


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


def write_text(path: str | Path, text: str) -> Path:
    """Write ``text`` to ``path`` atomically (a report: never half-written)."""
    with atomic_path(path) as tmp:
        Path(tmp).write_text(text)
    return Path(path)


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


def claim_output_folder(path: str | Path, command: str, outputs, what: str = "--out", overwrite: bool = False) -> Path | None:
    """Make ``path`` the output folder of this run of ``fusereg command``, before any work.

    ``outputs``: the names (relative paths) the command may write there. Refused with a
    FuseregError naming ``what`` and the folder, unless ``overwrite``: a folder holding another
    command's results, or files of those names that no marker lists (an older fusereg's, or
    the user's). Then the outputs the previous run listed (and, with ``overwrite``, files of
    this command's names) are removed and the marker is rewritten; nothing else is touched (the
    user's files, the caches such as run/). The folder is made and written to once (a probe
    file), so that a read-only or full disk is said before the work. Returns the folder made
    for this run (the top one of those made), for :func:`release_output_folder`, or None.
    """
    from fusereg.errors import FuseregError

    path = check_output_path(path, what, folder=True)
    previous = _read_marker(path / OUTPUTS_MARKER)
    names = sorted(set(outputs))
    if previous is None:
        stale = [n for n in names if (path / n).is_file()]
        if stale and not overwrite:
            listed = ", ".join(stale[:3]) + (", ..." if len(stale) > 3 else "")
            raise FuseregError(f"{what} {path} holds results no fusereg run recorded writing ({listed}); choose another folder, or pass --overwrite to replace them")
    else:
        if previous["command"] != command and not overwrite:
            raise FuseregError(f"{what} {path} holds the results of fusereg {previous['command']}; choose another folder, or pass --overwrite to replace them")
        stale = previous["outputs"] + (names if overwrite else [])
    made = next((p for p in reversed([path, *path.parents]) if not p.exists()), None)
    try:
        path.mkdir(parents=True, exist_ok=True)
        _probe(path)
    except OSError as exc:
        raise FuseregError(f"{what} {path}: cannot write there ({exc.strerror or exc}); choose a writable folder") from None
    for name in stale:
        _remove_output(path, name)
    write_json(path / OUTPUTS_MARKER, {"command": command, "outputs": names})
    return made


def release_output_folder(path: str | Path, made: Path | None) -> None:
    """Remove the folders :func:`claim_output_folder` made when the run wrote nothing in them
    but the marker (it failed before any result), so that a refused input leaves no folder."""
    path = Path(path)
    if made is None or not path.is_dir() or [p.name for p in path.iterdir()] != [OUTPUTS_MARKER]:
        return
    (path / OUTPUTS_MARKER).unlink()
    for folder in [path, *path.parents]:
        with contextlib.suppress(OSError):
            folder.rmdir()  # only while empty
        if folder == made:
            break


def _read_marker(path: Path) -> dict | None:
    # A marker that is not fusereg's shape is no marker: the folder's files are then not known
    # to be a run's, and are refused rather than removed.
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    ok = isinstance(data, dict) and isinstance(data.get("command"), str) and isinstance(data.get("outputs"), list)
    return data if ok and all(isinstance(n, str) for n in data["outputs"]) else None


def _remove_output(folder: Path, name: str) -> None:
    # Only a file of a listed name, inside the folder: a marker is a file anyone could edit.
    relative = Path(name)
    if relative.is_absolute() or ".." in relative.parts or name == OUTPUTS_MARKER:
        return
    target = folder / relative
    if target.is_symlink() or target.is_file():
        target.unlink()


def _probe(folder: Path) -> None:
    """Create, write, sync and remove a small file in ``folder``: OSError when it cannot be written."""
    fd, probe = tempfile.mkstemp(prefix=".fusereg-probe-", dir=folder)
    try:
        os.write(fd, b"fusereg write probe\n")
        os.fsync(fd)
    finally:
        os.close(fd)
        os.unlink(probe)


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
