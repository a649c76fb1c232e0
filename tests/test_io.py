"""fusereg.io: atomic outputs and JSON / NPZ helpers."""

import json
import os
import stat
from pathlib import Path

import numpy as np
import pytest

from fusereg.errors import FuseregError
from fusereg.io import atomic_path, read_json, write_json, write_npz


def test_atomic_path_renames_onto_the_target(tmp_path):
    target = tmp_path / "deep" / "er" / "out.txt"
    with atomic_path(target) as tmp:
        assert Path(tmp).parent == target.parent and not target.exists()
        Path(tmp).write_text("done")
    assert target.read_text() == "done"
    assert os.listdir(target.parent) == ["out.txt"]


def test_an_exception_leaves_no_partial_file(tmp_path):
    target = tmp_path / "out.bin"
    with pytest.raises(RuntimeError, match="disk on fire"):
        with atomic_path(target) as tmp:
            Path(tmp).write_bytes(b"half of it")
            raise RuntimeError("disk on fire")
    assert os.listdir(tmp_path) == []


def test_an_exception_keeps_the_old_file(tmp_path):
    target = tmp_path / "out.json"
    target.write_text("old")
    with pytest.raises(KeyboardInterrupt):
        with atomic_path(target) as tmp:
            Path(tmp).write_text("new, but cut short")
            raise KeyboardInterrupt
    assert target.read_text() == "old"
    assert os.listdir(tmp_path) == ["out.json"]


def test_the_body_may_remove_the_temporary_file(tmp_path):
    target = tmp_path / "x.txt"
    with pytest.raises(ValueError):
        with atomic_path(target) as tmp:
            os.unlink(tmp)
            raise ValueError("gone")
    assert os.listdir(tmp_path) == []


def test_outputs_get_ordinary_permissions(tmp_path):
    umask = os.umask(0)
    os.umask(umask)
    path = write_json(tmp_path / "a.json", {})
    assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~umask


def test_write_json_handles_numpy_and_paths(tmp_path):
    path = write_json(tmp_path / "r.json", {"a": np.float32(1.5), "b": np.arange(3), "c": Path("/x/y"), "d": np.int64(7)})
    assert json.loads(path.read_text()) == {"a": 1.5, "b": [0, 1, 2], "c": "/x/y", "d": 7}
    assert read_json(path)["d"] == 7


def test_write_json_refuses_unknown_objects_and_writes_nothing(tmp_path):
    with pytest.raises(TypeError, match="object"):
        write_json(tmp_path / "r.json", {"a": object()})
    assert os.listdir(tmp_path) == []


def test_read_json_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing.json"):
        read_json(tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{")
    with pytest.raises(FuseregError, match="bad.json: not valid JSON"):
        read_json(bad)


def test_write_npz(tmp_path):
    a, b = np.arange(10), np.random.default_rng(0).normal(size=(3, 4))
    path = write_npz(tmp_path / "arrays.npz", a=a, b=b)
    with np.load(path) as z:
        np.testing.assert_array_equal(z["a"], a)
        np.testing.assert_array_equal(z["b"], b)


def test_read_json_refuses_duplicate_keys(tmp_path):
    # json keeps the last of two equal keys without a word; a doubled landmark or setting is a mistake.
    path = tmp_path / "dup.json"
    path.write_text('{"a": 1, "inner": {"x": 1, "x": 2}}')
    with pytest.raises(FuseregError, match="dup.json: duplicate key 'x'"):
        read_json(path)
    path.write_text('{"a": 1, "inner": {"x": 1, "y": 2}}')
    assert read_json(path) == {"a": 1, "inner": {"x": 1, "y": 2}}


def test_require_file_tells_what_the_path_is(tmp_path):
    from fusereg.io import require_file

    (tmp_path / "x.json").write_text("{}")
    assert require_file(str(tmp_path / "x.json")) == tmp_path / "x.json"
    with pytest.raises(FileNotFoundError) as exc:
        require_file(tmp_path / "missing.json", "landmarks file")
    assert str(exc.value) == f"{tmp_path / 'missing.json'}: no such landmarks file"
    with pytest.raises(FuseregError) as exc:
        require_file(tmp_path)
    assert str(exc.value) == f"{tmp_path}: is a directory, not a file"
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    for path in (fifo, Path("/dev/zero")):
        with pytest.raises(FuseregError) as exc:
            require_file(path)
        assert str(exc.value) == f"{path}: is not a regular file (a device, pipe or socket); give a file"


def test_a_claim_removes_only_listed_files_inside_the_folder(tmp_path):
    from fusereg.io import OUTPUTS_MARKER, claim_output_folder

    out = tmp_path / "out"
    assert claim_output_folder(out, "match", ["a.npz", "sub/b.ply"]) == out
    (out / "sub").mkdir()
    for name in ("a.npz", "sub/b.ply", "mine.txt"):
        (out / name).write_text("x")
    (tmp_path / "outside.txt").write_text("keep")
    # A marker is a file anyone can edit: names outside the folder are never removed.
    (out / OUTPUTS_MARKER).write_text(json.dumps({"command": "match", "outputs": ["a.npz", "sub/b.ply", "../outside.txt", str(tmp_path / "outside.txt")]}))
    assert claim_output_folder(out, "match", ["a.npz"]) is None
    assert sorted(p.name for p in out.rglob("*")) == [OUTPUTS_MARKER, "mine.txt", "sub"]
    assert (tmp_path / "outside.txt").read_text() == "keep"
    assert json.loads((out / OUTPUTS_MARKER).read_text()) == {"command": "match", "outputs": ["a.npz"]}
