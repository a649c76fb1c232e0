"""fusereg.jobs.register (``fusereg register``): a saved virtual scan of a known Anny body -> the files
the module doc promises, a body near the truth, a cached rerun, and clear refusals.

One end-to-end run (about 25 s on one CPU thread), shared by the module: flows of 300 steps, a
low-resolution scanner (about 18k raw points with floor and outliers) cleaned down to about 3000,
one nearest-surface round in the fit.
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import trimesh
from PIL import Image

from fusereg.body import BodyParams
from fusereg.body.fit import closest_surface
from fusereg.body.repose import target_params
from fusereg.cli import main
from fusereg.errors import ConfigError, FuseregError
from fusereg.jobs.register import FAILED_EXIT_CODE, input_summary, register_scan, write_report
from fusereg.landmarks.format import load_landmarks
from fusereg.scan.scanner import load_scan_truth
from fusereg.shapes import load_shape


# Every file of the fusereg.jobs.register module doc.
FILES = (
    "params.json",
    "params.npz",
    "fitted_body.ply",
    "scan_cleaned.ply",
    "reposed_lbs.ply",
    "reposed_offsets.ply",
    "correspondence.npz",
    "correspondence_fuse.npz",
    "landmarks.json",
    "residuals.npy",
    "correspondence.png",
    "fit.png",
    "residuals.png",
    "reposed.png",
    "summary.json",
    "report.md",
)


@pytest.fixture(scope="module")
def truth(anny_scan):
    """A seeded Anny body and its saved virtual scan (floor and 2 % outliers, as a real booth gives)."""
    return anny_scan(1)


@pytest.fixture(scope="module")
def registered(fast, truth, tmp_path_factory):
    out = tmp_path_factory.mktemp("registered")
    return register_scan(truth["scan"], out, overrides=fast)


def test_register_writes_every_documented_file(anny_body, registered):
    out = registered.out_dir
    assert sorted(registered.files) == sorted(FILES)
    for name in FILES:
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
        assert registered.files[name] == out / name

    fit = registered.run.value("body_fit")
    params = BodyParams.from_dict(json.loads((out / "params.json").read_text()), what="params.json")
    anny_body.check_params(params)
    for field in ("shape", "pose", "rotation", "translation"):
        np.testing.assert_array_equal(getattr(params, field), getattr(fit.params, field), err_msg=field)
    with np.load(out / "params.npz") as npz:
        np.testing.assert_array_equal(npz["shape"], params.shape)
        np.testing.assert_array_equal(npz["pose"], params.pose)
        assert str(npz["model"]) == "anny" and float(npz["scale"]) == params.scale

    body = load_shape(out / "fitted_body.ply", kind="mesh")
    assert body.vertices.shape == (anny_body.n_vertices, 3)
    np.testing.assert_array_equal(body.faces, anny_body.faces)
    np.testing.assert_allclose(body.vertices, anny_body.forward(params).vertices, atol=1e-5)

    cleaned = registered.run.value("cleaned", "scan")
    n = len(cleaned.points)
    assert 1000 < n < 5000
    for name in ("scan_cleaned.ply", "reposed_lbs.ply", "reposed_offsets.ply"):
        assert len(trimesh.load(out / name, process=False).vertices) == n, name
    for name in ("correspondence.npz", "correspondence_fuse.npz"):
        with np.load(out / name) as npz:
            assert len(npz["triangle"]) == len(npz["barycentric"]) == len(npz["confidence"]) == len(npz["points"]) == n, name
    residuals = np.load(out / "residuals.npy")
    np.testing.assert_array_equal(residuals, fit.surface_distance)
    assert residuals.shape == (n,)
    # The results are the graph's outputs under readable names: nothing is computed outside it.
    for node, name in (("colored_scan", "scan_cleaned.ply"), ("residuals", "residuals.npy"), ("final_correspondence", "correspondence.npz")):
        assert (out / name).read_bytes() == registered.run.output(node).read_bytes(), name

    for name in ("correspondence.png", "fit.png", "residuals.png", "reposed.png"):
        with Image.open(out / name) as image:
            assert image.format == "PNG" and min(image.size) > 50, name

    summary = json.loads((out / "summary.json").read_text())
    assert summary == registered.summary and summary["points"] == n and summary["model"] == "anny"
    report = (out / "report.md").read_text()
    s = summary["scan_to_surface_mm"]
    assert f"{s['mean']:.1f} / {s['median']:.1f} / {s['p95']:.1f}" in report
    assert f"| scan points | {n} |" in report
    for picture in ("fit.png", "residuals.png", "correspondence.png", "reposed.png"):
        assert f"({picture})" in report
    assert summary["input"]["units"] == "m" and summary["input"]["dropped_non_finite"] == 0
    assert "Input: units m (detected)" in report


def test_the_report_says_when_the_scan_was_not_in_metres(tmp_path):
    cleanup = {"units": "mm", "units_how": "auto", "scale": 0.001, "representation": "cloud", "note": "", "input_points": 9000, "final_points": 5000}
    summary = {"status": "ok", "input": input_summary(cleanup)}
    report = write_report(tmp_path / "report.md", summary, None).read_text()
    assert "units mm (detected), scaled by 0.001: every output is in metres, except landmarks.json" in report


def test_registered_body_is_near_the_truth(anny_body, truth, registered):
    fit = registered.run.value("body_fit")
    v2v = 1000 * np.linalg.norm(fit.vertices - truth["vertices"], axis=1).mean()
    to_true_surface = 1000 * closest_surface(truth["vertices"], anny_body.faces, fit.vertices)[2].mean()
    # Measured with these settings on seeds 0, 1, 2, 5: 38-44 mm mean vertex error, 7.7-8.3 mm to the true surface.
    assert v2v < 60.0
    assert to_true_surface < 15.0
    assert registered.summary["scan_to_surface_mm"]["mean"] < 15.0  # measured 7.8
    # The re-posed scan lies on the true body in the T-pose (measured 9 mm skinning, 10 mm offsets).
    t_body = anny_body.forward(target_params(truth["params"], anny_body.named_pose("T")))
    for method in ("lbs", "offsets"):
        points = registered.run.value(f"reposed_{method}").shape.points
        assert 1000 * closest_surface(t_body.vertices, anny_body.faces, points)[2].mean() < 20.0, method


def test_the_registration_is_judged_and_says_so(registered):
    s = registered.summary
    assert registered.ok and s["status"] == "ok" and s["reasons"] == [] and registered.reasons == []
    assert s["attempts"][0]["hypothesis"] == 0 and s["chosen_hypothesis"] in [a["hypothesis"] for a in s["attempts"]]
    assert all(a["status"] in ("ok", "failed") for a in s["attempts"])
    assert set(s["checks"]) == {
        "mean_distance_mm",
        "far_share",
        "misplaced_share",
        "part_distance_mm",
        "uncovered_share",
        "one_side_share",
        "one_view",
        "unseen_share",
        "penetration",
        "thickness_mm",
        "limits_mm",
        "twist_deg",
        "bend_deg",
    }
    assert all(abs(s["checks"]["twist_deg"][f"{j}.{side}"]) < 45 for j in ("hip", "knee") for side in "LR")  # a right fit's legs are not turned round
    assert all(abs(s["checks"]["bend_deg"][f"knee.{side}"][1]) < 20 for side in "LR")  # nor its knees bent sideways
    # A clean body scanner's surface is millimetres thick (this low-resolution one too sparse to
    # measure at 2 cm): its limits are the documented ones.
    assert s["noise"]["thickness_p90"] is None or s["noise"]["thickness_p90"] < 0.01
    assert s["checks"]["limits_mm"] == {"mean_distance": 15.0, "far": 30.0, "misplaced": 100.0, "part_distance": 25.0}
    assert s["checks"]["misplaced_share"] == 0  # a right fit leaves no scan point 10 cm away
    assert s["checks"]["one_side_share"] < 0.7 and s["one_view"] is False  # a body scanner sees all round
    assert s["unseen_share"] < 0.1 and "One view" not in (registered.out_dir / "report.md").read_text()
    assert s["landmarks"]["source"] == "detected" and 0 <= s["landmarks"]["confidence"] <= 1
    assert "**Status: ok**" in (registered.out_dir / "report.md").read_text()


def _true_template_points(anny_body, truth, cleaned_points) -> np.ndarray:
    """Each cleaned scan point's true template point: the scanner's hit (triangle, barycentric)
    on the true body is the same on the template (one topology), taken from the nearest raw hit."""
    from scipy.spatial import cKDTree

    raw = load_scan_truth(truth["scan"])
    body = np.flatnonzero(raw.is_body)
    hit = body[cKDTree(raw.points[body]).query(cleaned_points)[1]]
    template = anny_body.template()
    return np.einsum("nk,nkd->nd", raw.barycentric[hit], template.vertices[template.faces[raw.triangle[hit]]])


def test_the_correspondence_comes_from_the_fit_and_beats_fuse(anny_body, truth, registered):
    out = registered.out_dir
    cleaned = registered.run.value("cleaned", "scan")
    expected = _true_template_points(anny_body, truth, cleaned.points)
    fit = registered.run.value("body_fit")
    with np.load(out / "correspondence.npz") as final, np.load(out / "correspondence_fuse.npz") as fuse:
        assert str(final["method"]) == "fit" and str(fuse["method"]) == "fuse"
        err = {k: 1000 * np.linalg.norm(m["points"] - expected, axis=1) for k, m in (("fit", final), ("fuse", fuse))}
        np.testing.assert_allclose(final["distance"], fit.surface_distance, atol=1e-6)  # each point's distance to the fitted body
    # With these fast settings (seeds 1, 2: FUSE 45-50 mm, the fit 16-19 mm mean; with the map
    # refined by zoomout_gfe, seed 1: 16 and 7 mm): README's figure is the full setting's.
    assert np.mean(err["fit"]) < 30.0 and np.mean(err["fit"]) < 0.6 * np.mean(err["fuse"])


def test_landmarks_json_holds_the_fitted_landmarks_and_reads_back(anny_body, truth, registered):
    out = registered.out_dir
    data = json.loads((out / "landmarks.json").read_text())
    assert data["order"] == list(anny_body.landmarks().names) and data["units"] == "m"
    fit = registered.run.value("body_fit")
    at = np.array([data["landmarks"][n] for n in data["order"]])
    np.testing.assert_allclose(at, fit.vertices[anny_body.landmarks().indices], atol=1e-5)
    # Near the true landmarks (fast settings: measured 12-40 mm), and usable as --landmarks.
    assert np.linalg.norm(at - truth["vertices"][anny_body.landmarks().indices], axis=1).max() < 0.08
    cleaned = registered.run.value("cleaned", "scan")
    lm = load_landmarks(out / "landmarks.json", cleaned.points)
    assert lm.names == anny_body.landmarks().names and list(lm.indices) == [data["scan_cleaned_indices"][n] for n in lm.names]


@pytest.mark.slow
def test_without_landmarks_the_body_stood_up_in_the_scan_is_fitted(fast, anny_body, truth, registered, tmp_path):
    # As on fused captures, whose extremities the detector cannot find: the registration starts
    # from the canonical poses (fusereg.body.start), the fuse route off here.
    out = tmp_path / "canonical"
    shutil.copytree(registered.out_dir / "run", out / "run")
    reg = register_scan(truth["scan"], out, overrides=(*fast, "start.max_coarse=2", "start.sample_points=1500"), routes=("start",))
    assert reg.ok and reg.summary["route"] == "canonical", reg.reasons
    assert reg.summary["landmarks"]["source"] == "body start (canonical)"
    assert {a["route"] for a in reg.summary["attempts"]} == {"canonical"}
    assert (out / "correspondence_start.npz").is_file() and not (out / "correspondence_fuse.npz").exists()
    fit = reg.run.value("body_fit")
    assert 1000 * closest_surface(truth["vertices"], anny_body.faces, fit.vertices)[2].mean() < 15.0  # as FUSE's route above
    assert "Route: canonical" in (out / "report.md").read_text()


def test_a_time_budget_and_routes_are_checked(truth, tmp_path):
    with pytest.raises(ConfigError, match="time budget"):
        register_scan(truth["scan"], tmp_path / "never", time_budget=0)
    with pytest.raises(ConfigError, match="routes"):
        register_scan(truth["scan"], tmp_path / "never", routes=("guess",))


def test_no_fit_is_begun_that_would_end_past_the_budget(tmp_path):
    """A budget of 150 s with 100 s spent: a second fit as long as a 60 s first would end past
    it, so the best verdict so far is reported instead; after a 30 s fit there is room."""
    import time

    from fusereg.jobs.register import _Attempts

    attempts = _Attempts(None, {}, tmp_path, 1, 3, 0.1, False, None, time_budget=150.0, t0=time.perf_counter() - 100.0)
    assert attempts.room()  # no full fit yet: the first is always made
    attempts.fit_seconds.append(60.0)
    assert not attempts.room()
    attempts.fit_seconds[:] = [30.0]
    assert attempts.room()


@pytest.mark.slow
def test_an_implausible_fit_fails_loudly_and_writes_no_results(fast, truth, registered, tmp_path, capsys):
    out = tmp_path / "strict"
    shutil.copytree(registered.out_dir / "run", out / "run")  # the nodes before the verdict are reused
    sets = [a for o in fast for a in ("--set", o)] + ["--set", "verdict.checks.max_mean_distance=0.0005"]
    assert main(["register", str(truth["scan"]), "--out", str(out), "-q", *sets]) == FAILED_EXIT_CODE
    err = capsys.readouterr().err
    assert "FAILED" in err and "from the fitted surface on average" in err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "failed" and any("no plausible fit" in r for r in summary["reasons"])
    assert len(summary["attempts"]) > 1 and all(a["status"] == "failed" for a in summary["attempts"])  # the runner-ups were tried too
    report = (out / "report.md").read_text()
    assert "**Status: failed**" in report and "not to be used" in report
    for name in ("params.json", "params.npz", "fitted_body.ply", "correspondence.npz", "landmarks.json", "reposed_lbs.ply"):
        assert not (out / name).exists(), name
    assert (out / "fit.png").is_file()  # the best attempt, to see why


def test_rerun_reuses_every_node(fast, truth, registered):
    before = (registered.out_dir / "params.json").read_bytes()
    again = register_scan(truth["scan"], registered.out_dir, overrides=fast)
    assert again.run.executed == []
    assert {r.status for r in again.run.nodes.values()} == {"cached"}
    assert (registered.out_dir / "params.json").read_bytes() == before
    timeless = lambda s: {k: v for k, v in s.items() if k != "seconds"}  # the wall time of each run
    assert timeless(again.summary) == timeless(registered.summary)


def test_another_target_pose_reruns_only_the_reposing(fast, truth, registered, tmp_path):
    out = tmp_path / "copy"
    shutil.copytree(registered.out_dir, out)
    again = register_scan(truth["scan"], out, pose="A", overrides=fast)
    assert sorted(again.run.executed) == ["reposed_lbs", "reposed_offsets", "reposed_picture"]
    first = trimesh.load(registered.out_dir / "reposed_lbs.ply", process=False).vertices
    assert np.abs(trimesh.load(out / "reposed_lbs.ply", process=False).vertices - first).max() > 0.05


@pytest.mark.parametrize(
    "name, content",
    [
        ("scan_with_nan.xyz", "0 0 0\n1 0 0\nnan 1 0\n0 0 1\n"),
        ("empty_scan.ply", ""),
    ],
)
def test_a_broken_scan_file_is_refused_naming_it(fast, tmp_path, name, content):
    path = tmp_path / name
    path.write_text(content)
    out = tmp_path / "out"
    with pytest.raises(FuseregError) as info:
        register_scan(path, out, overrides=fast)
    assert not (out / "params.json").exists()
    assert name in str(info.value)


def test_a_scan_mostly_nan_is_refused_before_any_result(fast, tmp_path):
    # NaN points are dropped (scanners write them for missed pixels); too few left is refused.
    rng = np.random.default_rng(0)
    points = rng.normal(size=(40, 3))
    points[:30] = np.nan
    path = tmp_path / "scan.xyz"
    path.write_text("".join(f"{x} {y} {z}\n" for x, y, z in points))
    with pytest.raises(FuseregError, match=r"scan\.xyz: only 10 points, fewer than the 31"):
        register_scan(path, tmp_path / "out", overrides=fast)
    assert not list((tmp_path / "out").glob("*.json")) and not list((tmp_path / "out").glob("*.ply"))


def test_bad_settings_are_refused(truth, tmp_path):
    with pytest.raises(ConfigError, match="'nonexistent': neither a named pose"):
        register_scan(truth["scan"], tmp_path / "a", pose="nonexistent")
    with pytest.raises(ConfigError, match="model-path is for --body smplx"):
        register_scan(truth["scan"], tmp_path / "b", body="anny", model_path="x")
    with pytest.raises(ConfigError, match=r"smpl-x\.is\.tue\.mpg\.de"):
        register_scan(truth["scan"], tmp_path / "c", body="smplx")
    for d in "abc":
        assert not (tmp_path / d / "params.json").exists()


def test_cli_register(tmp_path, capsys):
    with pytest.raises(SystemExit) as info:
        main(["register", "--help"])
    assert info.value.code == 0
    help_text = capsys.readouterr().out
    for option in ("--out", "--body", "--model-path", "--pose", "--set"):
        assert option in help_text
    assert main(["register", str(tmp_path / "missing.ply"), "--out", str(tmp_path / "D")]) == 2
    captured = capsys.readouterr()
    assert "missing.ply" in captured.err and "error" in captured.err
    assert not (tmp_path / "D" / "params.json").exists()
