"""fusereg.jobs.register_many (``fusereg register --each``): many scans, each registered on its
own, with one table of ok / refused / failed, the template prepared once, and the exit code."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from fusereg.cli import main
from fusereg.errors import FAILED_EXIT_CODE, ConfigError
from fusereg.jobs.register_many import ManyRegistrations, ScanOutcome, expand_scans, register_many


def _outcome(status: str) -> ScanOutcome:
    return ScanOutcome(scan=Path(f"{status}.ply"), out_dir=Path("."), status=status, reasons=(), seconds=1.0)


def test_globs_expand_sorted_and_a_pattern_matching_nothing_is_named(tmp_path):
    for name in ("b.ply", "a.ply", "c.txt"):
        (tmp_path / name).write_text("x")
    assert expand_scans([str(tmp_path / "*.ply")]) == [tmp_path / "a.ply", tmp_path / "b.ply"]
    # Files stay as given; a file given twice is registered once.
    assert expand_scans([tmp_path / "c.txt", str(tmp_path / "*.ply"), tmp_path / "c.txt"]) == [tmp_path / "c.txt", tmp_path / "a.ply", tmp_path / "b.ply"]
    with pytest.raises(ConfigError, match=r"nothing\*\.ply: no scan file matches"):
        expand_scans([str(tmp_path / "nothing*.ply")])


def test_the_exit_code_says_the_worst_outcome():
    many = lambda *s: ManyRegistrations(tuple(map(_outcome, s)), None, None, None, 0.0)
    assert many("ok", "ok").exit_code == 0
    assert many("ok", "refused").exit_code == FAILED_EXIT_CODE
    assert many("refused", "failed", "ok").exit_code == 2


def test_options_of_one_scan_are_refused_with_each(tmp_path, capsys):
    scan = tmp_path / "a.ply"
    scan.write_text("x")
    assert main(["register", "--each", str(scan), "--out", str(tmp_path / "out"), "--landmarks", str(scan)]) == 2
    assert "--landmarks: for one scan" in capsys.readouterr().err
    assert main(["register", str(scan), "--out", str(tmp_path / "out2"), "--workers", "2"]) == 2
    assert "--workers and --scheduler are for --each" in capsys.readouterr().err
    with pytest.raises(ConfigError, match="landmarks and joints belong to one scan"):
        register_many([scan], tmp_path / "out3", landmarks=scan)


def test_each_scan_gets_its_row_the_template_is_made_once_and_a_broken_scan_does_not_stop_the_others(fast, anny_scan, tmp_path, capsys):
    scans = tmp_path / "scans"
    scans.mkdir()
    shutil.copy(anny_scan(1)["scan"], scans / "anny_1.ply")
    (scans / "broken.ply").write_text("ply\nformat ascii 1.0\nelement vertex 3\n")  # truncated header
    out = tmp_path / "out"
    sets = [a for o in fast for a in ("--set", o)]
    code = main(["register", "--each", str(scans / "*.ply"), "--out", str(out), "--workers", "1", *sets])
    assert code == 2  # a scan failed with an error
    printed = capsys.readouterr().out
    assert "| anny_1.ply | ok |" in printed and "| broken.ply | failed |" in printed
    table = json.loads((out / "registrations.json").read_text())
    assert (table["ok"], table["refused"], table["failed"]) == (1, 0, 1)
    rows = {row["scan"].split("/")[-1]: row for row in table["scans"]}
    assert "broken.ply" in rows["broken.ply"]["reasons"][0]
    assert rows["anny_1.ply"]["scan_to_surface_mm"] < 30 and rows["anny_1.ply"]["route"] == "fuse"
    # The scan's results are in its own folder; its template flow was read from shared/, not trained.
    assert (out / "anny_1" / "fitted_body.ply").is_file() and not (out / "broken" / "fitted_body.ply").exists()
    run = json.loads((out / "anny_1" / "run" / "run.json").read_text())
    assert run["nodes"]["template_flow"]["status"] == "reused"
    assert (out / "shared" / "nodes" / "template_flow").is_dir()
    assert "1 ok, 0 refused, 1 failed" in (out / "report.md").read_text()


@pytest.mark.slow
def test_scans_on_a_dask_local_cluster(fast, anny_scan, tmp_path):
    distributed = pytest.importorskip("distributed")
    scans = [anny_scan(1)["scan"], anny_scan(2)["scan"]]
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        many = register_many(scans, tmp_path / "out", scheduler=cluster.scheduler_address, overrides=fast, show_progress=False)
    assert [o.status for o in many.outcomes] == ["ok", "ok"] and many.exit_code == 0
    assert [o.scan for o in many.outcomes] == scans  # in the order given, whatever order they finished in
    assert all((o.out_dir / "fitted_body.ply").is_file() for o in many.outcomes)
