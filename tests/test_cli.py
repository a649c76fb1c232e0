"""The ``fusereg`` command line, end to end on data made here."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fusereg import __version__
from fusereg.cli import build_parser, main
from fusereg.shapes import load_shape

TINY = ["--set", "train.steps=50", "--set", "train.pool_size=20000"]
BENCH_KEYS = (
    "fuse_eucl",
    "fuse_geod",
    "fuse_coverage",
    "fuse_anchor_eucl",
    "knn_eucl",
    "knn_coverage",
    "ot_eucl",
    "train_s_per_shape",
    "map_s_per_pair",
)


@pytest.fixture(scope="module")
def bench_run(capsule_dataset, tmp_path_factory):
    """Run ``fusereg bench match`` twice on the capsule dataset with one flow cache."""
    out = tmp_path_factory.mktemp("bench")
    cache = out / "cache"
    args = ["bench", "match", "--dataset", str(capsule_dataset), "--methods", "fuse,fuse_anchor,knn,ot", "--cache", str(cache), "-q", *TINY]
    codes = [main([*args, "--out", str(out / f"run{k}.json")]) for k in (1, 2)]
    return codes, [json.loads((out / f"run{k}.json").read_text()) for k in (1, 2)], cache


def test_bench_match_writes_the_summary(bench_run, capsule_dataset):
    codes, (first, _), _ = bench_run
    assert codes[0] == 0
    s = first["summary"]
    for key in BENCH_KEYS:
        assert key in s and s[key] is not None, key
    for m in ("fuse", "fuse_anchor", "knn", "ot"):
        assert 0 <= s[f"{m}_eucl"] < 0.2
    assert 0 < s["fuse_coverage"] <= 1 and 0 < s["knn_coverage"] <= 1
    assert s["train_s_per_shape"] > 0 and s["map_s_per_pair"] > 0
    assert s["pairs"] == 3 and s["shapes"] == 3 and s["flows_cached"] == 0
    assert first["config"]["train"]["steps"] == 50  # the override reached the run
    assert first["dataset"] == str(capsule_dataset) and first["wall_s"] > 0


def test_bench_match_reuses_its_flow_cache(bench_run):
    codes, (first, second), cache = bench_run
    assert codes[1] == 0
    assert second["summary"]["flows_cached"] == 3
    assert len(list(cache.glob("*.safetensors"))) == 3
    assert second["summary"]["fuse_eucl"] == first["summary"]["fuse_eucl"]


def test_bench_match_prints_the_table(capsule_dataset, tmp_path, capsys):
    args = ["bench", "match", "--dataset", str(capsule_dataset), "--methods", "knn", "--no-cache", "--no-geodesic", "--pairs", "1"]
    code = main([*args, "-q", *TINY])
    assert code == 0
    out = capsys.readouterr().out
    assert out.splitlines()[0].split() == ["method", "eucl", "geod", "coverage", "dirichlet", "map_s", "pass_share"]
    assert out.splitlines()[1].startswith("knn")
    assert "pairs 1, shapes 2" in out


def test_missing_dataset_is_a_clean_error(tmp_path, capsys):
    missing = tmp_path / "no_such_dataset"
    assert main(["bench", "match", "--dataset", str(missing), "-q"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("fusereg: error:") and str(missing) in err and "Traceback" not in err


def test_console_script_exit_code(tmp_path):
    missing = tmp_path / "nothing_here"
    exe = os.path.join(os.path.dirname(sys.executable), "fusereg")
    cmd = [exe] if os.path.exists(exe) else [sys.executable, "-m", "fusereg.cli"]
    proc = subprocess.run([*cmd, "bench", "match", "--dataset", str(missing)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert "fusereg: error:" in proc.stderr and str(missing) in proc.stderr


def test_bad_override_names_the_key(capsule_dataset, capsys):
    assert main(["bench", "match", "--dataset", str(capsule_dataset), "--set", "train.stepz=5", "-q"]) == 2
    err = capsys.readouterr().err
    assert "train: unknown key(s) ['stepz']" in err


def test_bad_config_value_names_the_key(capsule_dataset, capsys):
    assert main(["bench", "match", "--dataset", str(capsule_dataset), "--set", "ode.method=verlet", "-q"]) == 2
    assert "ode.method = 'verlet'" in capsys.readouterr().err


def test_unknown_method_is_a_clean_error(capsule_dataset, capsys):
    assert main(["bench", "match", "--dataset", str(capsule_dataset), "--methods", "fuse,fmaps", "-q"]) == 2
    assert "fmaps" in capsys.readouterr().err


def test_config_file(capsule_dataset, tmp_path, capsys):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("train:\n  steps: 5\n  pool_size: 2000\narch:\n  width: 8\n  depth: 1\n")
    out = tmp_path / "r.json"
    args = ["bench", "match", "--dataset", str(capsule_dataset), "--config", str(cfg), "--set", "train.steps=7"]
    assert main([*args, "--methods", "fuse", "--no-cache", "--no-geodesic", "--pairs", "1", "--out", str(out), "-q"]) == 0
    config = json.loads(out.read_text())["config"]
    assert config["train"]["steps"] == 7 and config["train"]["pool_size"] == 2000 and config["arch"]["width"] == 8


def test_a_settings_file_with_a_key_given_twice_is_refused(capsule_dataset, tmp_path, capsys):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("train:\n  steps: 10\n  steps: 20\n")
    argv = ["match", str(capsule_dataset / "capsule_0.off"), str(capsule_dataset / "capsule_1.off"), "--landmarks", str(capsule_dataset / "landmarks.json")]
    assert main([*argv, "--config", str(cfg), "--out", str(tmp_path / "o"), "-q"]) == 2
    assert capsys.readouterr().err == f"fusereg: error: {cfg}: line 3: key 'steps' given twice in one mapping (only the last would count); remove one\n"


@pytest.mark.parametrize("command", ["match", "register"])
def test_an_int_setting_out_of_range_is_refused_before_any_work(command, capsule_dataset, tmp_path, capsys):
    src, tgt, lm = (str(capsule_dataset / n) for n in ("capsule_0.off", "capsule_1.off", "landmarks.json"))
    argv = ["match", src, tgt, "--landmarks", lm] if command == "match" else ["register", src]
    assert main([*argv, "--set", "train.steps=99999999999999999999", "--out", str(tmp_path / "o"), "-q"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("fusereg: error: ") and err.count("\n") == 1 and "Traceback" not in err
    assert "train.steps: 99999999999999999999 is out of range; integers in settings lie within ±4294967295" in err


def _match_argv(ds, source=None, landmarks=None):
    source = source or ds / "capsule_0.off"
    return ["match", str(source), str(ds / "capsule_1.off"), "--landmarks", str(landmarks or ds / "landmarks.json")]


@pytest.mark.parametrize("what", ["directory", "fifo", "device"])
@pytest.mark.parametrize("role", ["source", "landmarks"])
def test_an_input_that_is_not_a_regular_file_says_what_it_is(what, role, capsule_dataset, tmp_path, capsys):
    if what == "fifo":
        os.mkfifo(tmp_path / "fifo")  # reading it would block until a writer came
    path = {"directory": tmp_path, "fifo": tmp_path / "fifo", "device": Path("/dev/zero")}[what]
    argv = _match_argv(capsule_dataset, **{role: path})
    assert main([*argv, "--out", str(tmp_path / "o"), "-q"]) == 2
    said = "is a directory, not a file" if what == "directory" else "is not a regular file (a device, pipe or socket); give a file"
    assert capsys.readouterr().err == f"fusereg: error: {path}: {said}\n"


@pytest.mark.parametrize(
    "content, said",
    [
        ('{"landmarks": {"head": [NaN, 0, 0]}}', "landmark 'head' is not a position of three finite numbers: [nan, 0, 0]"),
        (bytes(range(256)), "not a JSON text file (it does not read as UTF-8 text); give a JSON file"),
    ],
)
def test_landmarks_that_are_nan_or_binary_are_one_line_errors(content, said, capsule_dataset, tmp_path, capsys):
    path = tmp_path / "lm.json"
    path.write_bytes(content if isinstance(content, bytes) else content.encode())
    assert main([*_match_argv(capsule_dataset, landmarks=path), "--out", str(tmp_path / "o"), "-q"]) == 2
    assert capsys.readouterr().err == f"fusereg: error: {path}: {said}\n"


@pytest.mark.parametrize("command", ["match-volumes", "register", "run", "batch"])
@pytest.mark.parametrize("value", ["-3", "two"])
def test_a_negative_thread_count_is_refused_by_the_parser(command, value, tmp_path, capsys):
    argv = {"match-volumes": ["match-volumes", "a.vtu", "b.vtu"], "register": ["register", "s.ply"], "run": ["run", "match_meshes"]}
    argv["batch"] = ["batch", "match_meshes", "--inputs", "*.ply"]
    with pytest.raises(SystemExit) as exc:
        main([*argv[command], "--threads", value, "--out", str(tmp_path / "o")])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.splitlines()[-1].endswith(f"error: argument --threads: {value!r} is not a thread count: give 1 or more (0: fusereg's choice)")
    assert "Traceback" not in err and not (tmp_path / "o").exists()


def test_zero_threads_means_torchs_choice():
    args = build_parser().parse_args(["register", "s.ply", "--threads", "0", "--out", "o"])
    assert args.threads == 0


@pytest.mark.parametrize("key", ["verdict.max_flipped", "verdict.verdict.max_flipped"])
def test_the_readmes_verdict_key_sets_match_volumes_verdict(key, capsys):
    # The README writes verdict.max_flipped; the node 'verdict' holds it in its section 'verdict'.
    assert main(["graph", "match_volumes", "--set", f"{key}=0.3", "-v"]) == 0
    assert "verdict = VerdictConfig(max_flipped=0.3, max_landmark_error=0.1" in capsys.readouterr().out
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    assert "`--set verdict.max_flipped=0.3`" in readme and "verdict.verdict." not in readme


# --- fusereg match -----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def match_run(capsule_dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("match")
    src, tgt = capsule_dataset / "capsule_0.off", capsule_dataset / "capsule_2.off"
    args = ["match", str(src), str(tgt), "--landmarks", str(capsule_dataset / "landmarks.json"), "--cache", str(out / "cache"), "-q", *TINY]
    first = main([*args, "--out", str(out / "first")])
    second = main([*args, "--out", str(out / "second"), "--no-render"])
    return out, (first, second), (src, tgt)


def test_match_writes_its_outputs(match_run):
    out, (code, _), (src, tgt) = match_run
    assert code == 0
    d = out / "first"
    assert sorted(p.name for p in d.iterdir()) == [".fusereg-outputs.json", "correspondence.npz", "correspondence.png", "report.md", "source_colored.ply", "summary.json"]
    with np.load(d / "correspondence.npz") as z:
        idx, dist = z["target_index"], z["distance"]
    assert idx.shape == (578,) and idx.dtype == np.int64 and dist.shape == (578,)
    assert idx.min() >= 0 and idx.max() < 578
    colored = load_shape(d / "source_colored.ply")
    np.testing.assert_allclose(colored.points, load_shape(src).points, atol=1e-6)
    assert (d / "correspondence.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    summary = json.loads((d / "summary.json").read_text())
    assert summary["source"] == str(src) and summary["target"] == str(tgt)
    assert summary["method"] == "fuse_shells" and summary["n_source"] == summary["n_target"] == 578
    assert summary["refinement"]["method"] == "shells" and summary["timings_s"]["refine"] > 0
    assert summary["source_kind"] == summary["target_kind"] == "TriangleMesh"
    assert 0 < summary["coverage"] <= 1
    assert summary["flows_cached"] == {"source": False, "target": False}
    assert summary["config"]["train"]["steps"] == 50
    assert summary["versions"]["fusereg"] == __version__
    assert set(summary["outputs"]) == {"correspondence", "source_colored", "picture", "report", "summary"}
    assert summary["status"] == "ok" and (d / "report.md").read_text().splitlines()[2].startswith("**Verdict: plausible**")
    assert summary["timings_s"]["render"] > 0


def test_match_maps_the_deformed_copy_well(match_run):
    out, _, (src, tgt) = match_run
    from fusereg.correspondence.metrics import euclidean_errors

    with np.load(out / "first" / "correspondence.npz") as z:
        idx = z["target_index"]
    assert euclidean_errors(idx, np.arange(578), load_shape(tgt).points).mean() < 0.1


def test_match_reuses_cached_flows(match_run):
    out, (_, code), _ = match_run
    assert code == 0
    summary = json.loads((out / "second" / "summary.json").read_text())
    assert summary["flows_cached"] == {"source": True, "target": True}
    assert summary["timings_s"]["train_source"] == 0 and summary["timings_s"]["render"] == 0
    assert not (out / "second" / "correspondence.png").exists()
    with np.load(out / "first" / "correspondence.npz") as a, np.load(out / "second" / "correspondence.npz") as b:
        np.testing.assert_array_equal(a["target_index"], b["target_index"])


def test_match_with_a_missing_source(capsule_dataset, tmp_path, capsys):
    missing = tmp_path / "ghost.ply"
    target, landmarks = capsule_dataset / "capsule_0.off", capsule_dataset / "landmarks.json"
    code = main(["match", str(missing), str(target), "--landmarks", str(landmarks), "--out", str(tmp_path / "o"), "-q"])
    assert code == 2
    assert str(missing) in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_parser():
    parser = build_parser()
    with pytest.raises(SystemExit):
        parser.parse_args(["match", "a.ply", "b.ply", "--out", "x"])  # --landmarks is required
    args = parser.parse_args(["bench", "match", "--dataset", "d"])
    assert args.methods is None and args.pairs == 0 and not args.no_cache


def _commands(parser, path=()):
    """(command words, its parser) for every command, nested ones (bench match) included."""
    import argparse

    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _commands(sub, (*path, name))
    if path:
        yield path, parser


def test_config_and_set_mean_the_same_everywhere():
    helps = {"--config": set(), "--set": set()}
    for words, p in _commands(build_parser()):
        for action in p._actions:
            for flag in helps.keys() & set(action.option_strings):
                helps[flag].add((action.help, action.metavar, action.nargs, type(action).__name__))
    assert all(len(h) == 1 for h in helps.values()), helps
    args = build_parser().parse_args(["run", "match_meshes", "--out", "o", "--set", "a=1", "--set", "b.c=2"])
    assert args.set == ["a=1", "b.c=2"] and args.config is None


def test_version(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.strip() == f"fusereg {__version__}"


# --- output paths are checked before any work --------------------------------------------------


def _out_cases(ds, tmp):
    """case -> (argv, the flag, its value, the existing path in the way)."""
    lm, src, tgt = str(ds / "landmarks.json"), str(ds / "capsule_0.off"), str(ds / "capsule_1.off")
    graph_inputs = ["--input", f"source={src}", "--input", f"target={tgt}", "--input", f"landmarks={lm}"]
    folder, file = tmp / "a_folder", tmp / "a_file.txt"
    cases = {
        "match": (["match", src, tgt, "--landmarks", lm, "--cache", str(tmp / "cache")], "--out", file, file),
        "match_below_a_file": (["match", src, tgt, "--landmarks", lm, "--cache", str(tmp / "cache")], "--out", file / "sub", file),
        "run": (["run", "match_meshes", *graph_inputs], "--out", file, file),
        "batch": (["batch", "match_meshes", "--inputs", src, *graph_inputs[2:]], "--out", file, file),
        "demo": (["demo"], "--out", file, file),
        "demo_match": (["demo", "--match"], "--out", file, file),
        "register": (["register", src], "--out", file, file),
        "bench_match": (["bench", "match", "--dataset", str(ds)], "--out", folder, folder),
        "bench_body_work": (["bench", "body", "--anny", "0"], "--work", file, file),
        "bench_pipeline_run_dir": (["bench", "pipeline", "--dataset", str(ds)], "--run-dir", file, file),
    }
    return {k: ([*argv, flag, str(value)], flag, value, culprit) for k, (argv, flag, value, culprit) in cases.items()}


@pytest.mark.parametrize("case", list(_out_cases(Path("d"), Path("t"))))
def test_an_unusable_output_path_is_refused_before_any_work(case, capsule_dataset, tmp_path, capsys):
    (tmp_path / "a_folder").mkdir()
    (tmp_path / "a_file.txt").write_text("keep me")
    argv, flag, value, culprit = _out_cases(capsule_dataset, tmp_path)[case]
    assert main(argv) == 2
    err = capsys.readouterr().err
    expected = "is an existing folder, not a file" if culprit.is_dir() else "is an existing file, not a folder"
    assert err.startswith(f"fusereg: error: {flag} {value}") and f"{culprit} {expected}" in err
    assert "Traceback" not in err
    assert not (tmp_path / "cache").exists()  # no flow was trained
    assert (tmp_path / "a_file.txt").read_text() == "keep me"


# --- a run owns its output folder ---------------------------------------------------------------


@pytest.fixture()
def matched(capsule_dataset, tmp_path):
    """argv of a tiny match (flows cached), and its output folder after a first, rendered run."""
    argv = [*_match_argv(capsule_dataset), "--cache", str(tmp_path / "cache"), "-q", *TINY]
    out = tmp_path / "o"
    assert main([*argv, "--out", str(out)]) == 0
    (out / "notes.txt").write_text("mine")  # the user's own file: never touched
    return argv, out


def _names(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


def test_a_failed_rerun_leaves_none_of_the_earlier_runs_files(matched, capsule_dataset, tmp_path, capsys):
    argv, out = matched
    assert _names(out) == [".fusereg-outputs.json", "correspondence.npz", "correspondence.png", "notes.txt", "report.md", "source_colored.ply", "summary.json"]
    bad = tmp_path / "bad.json"
    bad.write_text('{"landmarks": {"head": [NaN, 0, 0]}}')
    argv = [*_match_argv(capsule_dataset, landmarks=bad), *argv[5:]]
    assert main([*argv, "--out", str(out)]) == 2
    assert _names(out) == [".fusereg-outputs.json", "notes.txt"]
    assert (out / "notes.txt").read_text() == "mine"


def test_an_unrendered_rerun_keeps_no_old_picture(matched):
    argv, out = matched
    assert main([*argv, "--out", str(out), "--no-render"]) == 0
    assert _names(out) == [".fusereg-outputs.json", "correspondence.npz", "notes.txt", "report.md", "source_colored.ply", "summary.json"]


def test_a_folder_of_another_commands_results_is_refused_unless_overwrite(matched, capsule_dataset, capsys):
    _, out = matched
    argv = ["register", str(capsule_dataset / "capsule_0.off"), "--out", str(out), "-q", "--set", "train.steps=x"]
    assert main(argv) == 2
    assert capsys.readouterr().err == f"fusereg: error: --out {out} holds the results of fusereg match; choose another folder, or pass --overwrite to replace them\n"
    assert "summary.json" in _names(out)  # refused before anything was removed
    assert main([*argv, "--overwrite"]) == 2  # past the folder: the bad setting
    assert "train.steps" in capsys.readouterr().err
    assert _names(out) == [".fusereg-outputs.json", "notes.txt"]


def test_results_no_run_recorded_are_refused_unless_overwrite(capsule_dataset, tmp_path, capsys):
    out = tmp_path / "o"
    out.mkdir()
    (out / "summary.json").write_text("{}")  # an older fusereg's, or the user's: not known to be a run's
    argv = [*_match_argv(capsule_dataset), "--set", "train.steps=x", "--out", str(out), "-q"]
    assert main(argv) == 2
    assert capsys.readouterr().err == (
        f"fusereg: error: --out {out} holds results no fusereg run recorded writing (summary.json); choose another folder, "
        "or pass --overwrite to replace them\n"
    )
    assert main([*argv, "--overwrite"]) == 2 and not (out / "summary.json").exists()


def test_a_failed_run_into_a_new_folder_leaves_no_folder(capsule_dataset, tmp_path):
    assert main([*_match_argv(capsule_dataset), "--set", "train.steps=x", "--out", str(tmp_path / "new" / "o"), "-q"]) == 2
    assert not (tmp_path / "new").exists()


def _unwritable(tmp_path) -> Path:
    # root writes into a 0555 folder; /sys refuses everyone.
    if os.geteuid() == 0:
        return Path("/sys/kernel")
    folder = tmp_path / "ro"
    folder.mkdir(mode=0o555)
    return folder


def test_an_unwritable_out_folder_is_refused_before_any_work(capsule_dataset, tmp_path, capsys):
    out = _unwritable(tmp_path)
    assert main([*_match_argv(capsule_dataset), "--cache", str(tmp_path / "cache"), "--out", str(out), "-q"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"fusereg: error: --out {out}: cannot write there (") and err.endswith("); choose a writable folder\n")
    assert not (tmp_path / "cache").exists()


def test_a_failed_write_names_the_users_file_not_a_temporary_one(capsule_dataset, tmp_path):
    # A file-size limit fails the writes as a full disk does (EFBIG instead of ENOSPC).
    import resource
    import signal

    def limit():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (20_000, 20_000))

    out = tmp_path / "o"
    code = "import sys; from fusereg.cli import main; sys.exit(main())"
    cmd = [sys.executable, "-c", code, *_match_argv(capsule_dataset), "--no-cache", "--out", str(out), "-q", *TINY]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600, preexec_fn=limit, cwd=Path(__file__).resolve().parents[1])
    assert proc.returncode == 2, proc.stderr
    line = proc.stderr.strip()
    assert line.startswith(f"fusereg: error: {out}/") and ": cannot write it (File too large)" in line, line
    assert ".tmp" not in line and "\n" not in line
    assert not [p for p in out.iterdir() if p.name.endswith(".tmp") or ".tmp." in p.name]
