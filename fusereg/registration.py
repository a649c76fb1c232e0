"""``fusereg register``: a user's scan -> fitted body and re-posed scan, under readable names.

Runs ``pipelines/scan_to_body.yaml`` (cached node by node under ``OUT/run``, so a rerun with a
changed setting recomputes only what depends on it) and gathers its results into ``OUT``:

    params.json, params.npz      fitted body parameters (model, shape, pose, rotation, translation, scale)
    fitted_body.ply              the fitted body mesh
    scan_cleaned.ply             the scan after cleanup, coloured by its template points
    reposed_lbs.ply              the scan in the target pose, inverse-then-forward skinning
    reposed_offsets.ply          the same with the paper's per-point offsets
    correspondence.npz           each cleaned scan point's template triangle, barycentric, confidence
    residuals.npy                each cleaned scan point's distance to the fitted surface (m)
    correspondence.png, fit.png, residuals.png, reposed.png
    summary.json, report.md
"""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path

import numpy as np

from fusereg.body.model import NAMED_POSES
from fusereg.errors import ConfigError
from fusereg.io import atomic_path, read_json, write_json, write_npz

__all__ = ["Registration", "register_scan", "write_report", "GRAPH"]

#: The graph ``register`` runs.
GRAPH = Path(__file__).resolve().parents[1] / "pipelines" / "scan_to_body.yaml"

_PICTURES = {"correspondence_picture": "correspondence.png", "fit_picture": "fit.png", "residual_picture": "residuals.png", "reposed_picture": "reposed.png"}


@dataclasses.dataclass(frozen=True)
class Registration:
    """What :func:`register_scan` wrote.

    Attributes:
        out_dir: the output folder.
        files: short name -> path of each result (see module doc).
        summary: the fit's figures (``summary.json``).
        run: the pipeline run (:class:`fusereg.pipeline.runner.RunResult`).
    """

    out_dir: Path
    files: dict
    summary: dict
    run: object


def _copy(src: Path, dst: Path) -> Path:
    with atomic_path(dst) as tmp:
        shutil.copyfile(src, tmp)
    return dst


def register_scan(
    scan: str | Path,
    out_dir: str | Path,
    *,
    body: str = "anny",
    model_path: str | Path | None = None,
    gender: str = "neutral",
    pose: str | Path = "T",
    landmarks: str | Path | None = None,
    config: str | Path | dict | None = None,
    overrides: tuple[str, ...] = (),
    threads: int | None = None,
) -> Registration:
    """Register ``scan`` to a body model and re-pose it (module doc).

    Args:
        scan: the raw scan file.
        out_dir: where results go (``out_dir/run`` keeps the pipeline's nodes).
        body: "anny" (default, needs nothing) or "smplx" (needs ``model_path``).
        model_path: SMPL-X model folder or .npz file.
        gender: SMPL-X model gender.
        pose: target pose: "T", "A", "rest", or a pose JSON file (see :mod:`fusereg.body.model`).
        landmarks: the scan's landmarks JSON, instead of detecting them.
        config, overrides: settings for the graph's nodes, as for ``fusereg run``.
        threads: torch CPU threads.
    """
    from fusereg.pipeline import load_graph, run_graph

    out_dir = Path(out_dir)
    inputs: dict[str, str | Path] = {"scan": scan}
    sets = [f"body={body}", f"gender={gender}"]
    if body == "smplx":
        from fusereg.body.smplx_model import model_file

        inputs["body_model"] = model_file(model_path, gender)
    elif model_path is not None:
        raise ConfigError(f"--model-path is for --body smplx; the {body} model needs no files")
    if str(pose) in NAMED_POSES:
        sets.append(f"pose={pose}")
    elif Path(pose).is_file():
        inputs["pose_file"] = pose
    else:
        raise ConfigError(f"pose {str(pose)!r}: neither a named pose {list(NAMED_POSES)} nor a pose file")
    if landmarks is not None:
        inputs["scan_landmarks"] = landmarks
    graph = load_graph(GRAPH, config, sets + list(overrides))
    run = run_graph(graph, inputs, out_dir / "run", threads=threads)
    return _export(run, out_dir)


def _export(run, out_dir: Path) -> Registration:
    """Gather the run's results under readable names (module doc)."""
    from fusereg.pipeline.kinds import KINDS
    from fusereg.shapes import save_shape
    from fusereg.stages import color_by_template

    fit = KINDS["body_fit"].load(run.output("body_fit"))
    summary = read_json(run.output("summary"))
    files = {}
    params = fit.params
    # The summary's copy also names shape values and joints (the summary stage built the model).
    files["params.json"] = write_json(out_dir / "params.json", summary["params"])
    files["params.npz"] = write_npz(
        out_dir / "params.npz",
        shape=params.shape,
        pose=params.pose,
        rotation=params.rotation,
        translation=params.translation,
        scale=np.float64(params.scale),
        model=np.array(params.model),
    )
    files["fitted_body.ply"] = save_shape(fit.mesh(), out_dir / "fitted_body.ply")
    for node, name in (("reposed_lbs", "reposed_lbs.ply"), ("reposed_offsets", "reposed_offsets.ply")):
        files[name] = _copy(run.output(node), out_dir / name)
    cleaned = KINDS["shape"].load(run.output("cleaned", "scan"))
    corr = KINDS["template_map"].load(run.output("correspondence"))
    template = KINDS["shape"].load(run.output("template", "template"))
    colored = color_by_template(cleaned, template, corr)
    files["scan_cleaned.ply"] = save_shape(colored.shape, out_dir / "scan_cleaned.ply", colors=colored.colors)
    files["correspondence.npz"] = _copy(run.output("correspondence"), out_dir / "correspondence.npz")
    with atomic_path(out_dir / "residuals.npy") as tmp:
        with open(tmp, "wb") as fh:
            np.save(fh, fit.surface_distance, allow_pickle=False)
    files["residuals.npy"] = out_dir / "residuals.npy"
    for node, name in _PICTURES.items():
        files[name] = _copy(run.output(node), out_dir / name)
    files["summary.json"] = write_json(out_dir / "summary.json", summary)
    files["report.md"] = write_report(out_dir / "report.md", summary, run)
    return Registration(out_dir, files, summary, run)


def write_report(path: Path, summary: dict, run, extra: str = "") -> Path:
    s = summary["scan_to_surface_mm"]
    r = summary["correspondence_residual_mm"]
    times = "\n".join(f"| {name} | {res.status} | {res.seconds:.2f} |" for name, res in run.nodes.items())
    text = f"""# Scan registration: {summary["model"]} body

{extra}## Fit

| figure | value |
|---|---|
| scan points | {summary["points"]} |
| scan to fitted surface, mean / median / 95th percentile (mm) | {s["mean"]:.1f} / {s["median"]:.1f} / {s["p95"]:.1f} |
| scan point to its corresponding body point, mean / median (mm) | {r["mean"]:.1f} / {r["median"]:.1f} |
| share of correspondences the fit down-weighted as bad | {summary["share_downweighted"]:.2f} |
| fit time (s) | {summary["fit_seconds"]:.1f} |

![scan over the fitted body](fit.png)

![scan to fitted surface, mm](residuals.png)

## Correspondence with the template

![template colours on the scan](correspondence.png)

## The scan re-posed (inverse-then-forward skinning)

![re-posed scan](reposed.png)

## Pipeline nodes

| node | status | seconds |
|---|---|---|
{times}

Files: params.json / params.npz (fitted parameters), fitted_body.ply, scan_cleaned.ply,
reposed_lbs.ply, reposed_offsets.ply, correspondence.npz, residuals.npy, summary.json.
"""
    with atomic_path(path) as tmp:
        Path(tmp).write_text(text)
    return path
