"""Match two shape files with FUSE and write the map, a coloured source, a picture and a summary.

:func:`match_shapes` runs FUSE on shapes already in memory; :func:`match_files` loads two files
and their landmarks, calls it, and writes into one folder (every file atomically):

    correspondence.npz   target_index (N_source,) int64, distance (N_source,) float64 (the final
                         map, refined unless ``refine.method: none``), initial_target_index (the
                         FUSE map before refinement)
    source_colored.ply   the source painted with its matched target colours
    correspondence.png   source and target side by side (see fusereg.viz)
    report.md            the verdict first, then the figures
    summary.json         ``status`` ("ok" or "failed") and ``reasons``, the verdict's figures,
                         counts, timings, the resolved config and the versions

Every map is judged without truth (:func:`fusereg.correspondence.verdict.judge_map`: orientation
kept, embedding residual, landmarks carried); a failed map writes no correspondence.npz or
source_colored.ply unless ``keep_failed``, and ``fusereg match`` exits with
:data:`fusereg.errors.FAILED_EXIT_CODE`. Two shapes whose sizes differ by more than
:data:`MAX_SCALE_RATIO` are refused before any work: they are in different units.
"""

from __future__ import annotations

import dataclasses
import logging
import platform
import time
from pathlib import Path

import numpy as np

from fusereg.correspondence.maps import Correspondence, match
from fusereg.correspondence.refine import refine_between
from fusereg.correspondence.spectral import SpectralCache
from fusereg.correspondence.verdict import MapVerdict, judge_map
from fusereg.errors import ShapeError
from fusereg.flow.cache import FlowCache
from fusereg.fuse import FuseConfig, PreparedShape, embed_shape
from fusereg.landmarks.format import Landmarks, load_landmarks

__all__ = ["MatchResult", "match_shapes", "match_files", "software_versions", "check_same_scale", "MAX_SCALE_RATIO"]

log = logging.getLogger(__name__)

#: Largest ratio of two shapes' sizes that ``match`` takes as one unit: a child and an adult
#: differ by 2, centimetres and millimetres by 10.
MAX_SCALE_RATIO = 4.0

_VERSIONED = ("numpy", "scipy", "torch", "potpourri3d", "trimesh", "pyvista", "anny")


def software_versions() -> dict[str, str]:
    """Versions of Python, fusereg and the packages that shape a result (absent ones left out)."""
    from importlib.metadata import PackageNotFoundError, version

    from fusereg import __version__

    out = {"fusereg": __version__, "python": platform.python_version(), "platform": platform.platform()}
    for name in _VERSIONED:
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            pass
    return out


@dataclasses.dataclass(frozen=True, eq=False)
class MatchResult:
    """One FUSE map with the prepared shapes it came from.

    Attributes:
        source, target: the shapes with their embeddings and flows (see :class:`PreparedShape`).
        correspondence: the map source -> target (refined unless the config says ``none``).
        initial: the FUSE map before refinement (``correspondence`` itself when not refined).
        refinement: what the refinement did (refiner, bases' seconds; ``{"method": "none"}``).
        verdict: whether the map is plausible, judged without truth (None when not judged).
    """

    source: PreparedShape
    target: PreparedShape
    correspondence: Correspondence
    initial: Correspondence | None = None
    refinement: dict = dataclasses.field(default_factory=lambda: {"method": "none"})
    verdict: MapVerdict | None = None

    @property
    def ok(self) -> bool:
        return self.verdict is None or self.verdict.plausible


def match_shapes(
    source,
    source_landmarks: Landmarks,
    target,
    target_landmarks: Landmarks,
    config: FuseConfig = FuseConfig(),
    cache: FlowCache | None = None,
    show_progress: bool = True,
    spectral_cache: SpectralCache | None = None,
) -> MatchResult:
    """Embed both shapes (flows trained or taken from ``cache``), map source -> target by FUSE and
    refine the map as ``config.refine`` says (eigenfunctions from ``spectral_cache``; None: the
    default folder beside the flows when ``cache`` is given, else computed and not stored).

    The flows are those of the ``match_meshes`` graph and ``bench match`` for the same shapes and
    settings (one cache key, :func:`fusereg.flow.cache.flow_key`)."""
    prepared = []
    for shape, lm in ((source, source_landmarks), (target, target_landmarks)):
        log.info("%s: %d points, embedding and flow", getattr(shape, "name", "shape"), len(shape.points))
        prepared.append(embed_shape(shape, lm, config, cache, show_progress))
    src, tgt = prepared
    corr = match(src.embedded, tgt.embedded, config.ode)
    log.info("FUSE map %s -> %s in %.2fs", src.embedded.name, tgt.embedded.name, corr.seconds)
    if spectral_cache is None and cache is not None:
        spectral_cache = SpectralCache()
    refined, info = refine_between(corr, src.shape, tgt.shape, config.refine, source_gfe=src.gfe.values, target_gfe=tgt.gfe.values, cache=spectral_cache)
    if config.refine.enabled:
        log.info("refined by %s in %.2fs (bases %.1fs + %.1fs)", info["method"], info["refine_s"], info["basis_source_s"], info["basis_target_s"])
    verdict = judge_map(src.shape, tgt.shape, refined.target_index, src.gfe, tgt.gfe, src.landmarks, tgt.landmarks, config.verdict)
    log.info("verdict: %s", verdict.status if verdict.plausible else "failed: " + "; ".join(verdict.reasons))
    return MatchResult(src, tgt, refined, corr, info, verdict)


def check_same_scale(source, target, source_name: str = "source", target_name: str = "target") -> None:
    """Refuse two shapes whose sizes (largest side of the bounding box) differ by more than
    :data:`MAX_SCALE_RATIO`: the GFE is scale-free, so the map would look fine, but the
    refinement and every figure in the target's units would not."""
    sizes = [float(np.ptp(s.points, axis=0).max()) for s in (source, target)]
    ratio = max(sizes) / min(sizes)
    if ratio > MAX_SCALE_RATIO:
        raise ShapeError(
            f"{source_name} is {sizes[0]:.4g} units across and {target_name} {sizes[1]:.4g} ({ratio:.3g} times the size): "
            "the two are likely in different units (millimetres and metres?); convert one so both are in the same units"
        )


def _landmarks(spec, shape, stem: str) -> Landmarks:
    if isinstance(spec, Landmarks):
        return spec.check(len(shape.points), stem)
    return load_landmarks(spec, shape.points, shape_name=stem)


def _write_map(out_dir: Path, source, target, corr: Correspondence, initial: Correspondence | None = None) -> dict[str, Path]:
    """Write correspondence.npz (with ``initial``'s map when given) and source_colored.ply into
    ``out_dir`` (created if missing); their paths by output name."""
    from fusereg.io import write_npz
    from fusereg.shapes import save_shape
    from fusereg.viz import pulled_back_colors

    out_dir.mkdir(parents=True, exist_ok=True)
    extra = {} if initial is None else {"initial_target_index": initial.target_index}
    outputs = {"correspondence": write_npz(out_dir / "correspondence.npz", target_index=corr.target_index, distance=corr.distance, **extra)}
    colors = pulled_back_colors(target.points, corr.target_index)
    outputs["source_colored"] = save_shape(source, out_dir / "source_colored.ply", colors=colors)
    return outputs


def _picture(path: Path, source, target, corr: Correspondence, source_landmarks: Landmarks, target_landmarks: Landmarks, title: str) -> Path:
    """Draw the map source -> target, with both shapes' landmarks, into ``path``."""
    from fusereg.viz import render_correspondence

    return render_correspondence(
        source.points,
        getattr(source, "faces", None),
        target.points,
        getattr(target, "faces", None),
        corr.target_index,
        path,
        source_landmarks,
        target_landmarks,
        title=title,
    )


def match_files(
    source_path: str | Path,
    target_path: str | Path,
    out_dir: Path,
    config: FuseConfig = FuseConfig(),
    source_landmarks: str | Path | Landmarks | None = None,
    target_landmarks: str | Path | Landmarks | None = None,
    cache: FlowCache | None = None,
    render: bool = True,
    show_progress: bool = True,
    keep_failed: bool = False,
) -> dict:
    """FUSE map between two shape files, written into ``out_dir`` (see module doc).

    Args:
        source_path, target_path: meshes or point clouds (see :func:`fusereg.shapes.load_shape`).
        out_dir: output folder, created if missing (an existing file there is refused before
            any work).
        config: FUSE settings.
        source_landmarks: landmarks JSON of the source (a per-shape table is looked up by the
            file's stem; see :mod:`fusereg.landmarks.format`), or :class:`Landmarks`.
        target_landmarks: the same for the target (default: ``source_landmarks``).
        cache: flow cache (None: always train, store nothing).
        render: also write ``correspondence.png``.
        show_progress: show training progress bars.
        keep_failed: write the map files even when the verdict fails it.

    Returns:
        The summary also written to ``summary.json``.
    """
    from fusereg.correspondence.metrics import coverage
    from fusereg.io import check_output_path, write_json, write_text
    from fusereg.shapes import load_shape

    if source_landmarks is None:
        raise ValueError("source_landmarks is required: a landmarks JSON file or Landmarks")
    target_landmarks = source_landmarks if target_landmarks is None else target_landmarks
    source_path, target_path = Path(source_path), Path(target_path)
    out_dir = check_output_path(out_dir)
    t_start = time.perf_counter()

    source, target = load_shape(source_path), load_shape(target_path)
    src_lm = _landmarks(source_landmarks, source, source_path.stem)
    tgt_lm = _landmarks(target_landmarks, target, target_path.stem)
    check_same_scale(source, target, str(source_path), str(target_path))
    load_s = time.perf_counter() - t_start

    result = match_shapes(source, src_lm, target, tgt_lm, config, cache, show_progress)
    corr = result.correspondence

    t0 = time.perf_counter()
    outputs = _write_map(out_dir, source, target, corr, result.initial) if result.ok or keep_failed else {}
    out_dir.mkdir(parents=True, exist_ok=True)
    write_s = time.perf_counter() - t0

    render_s = 0.0
    if render:
        t0 = time.perf_counter()
        order = config.embedding.landmarks
        title = f"{'' if result.ok else 'FAILED: '}{corr.method}: {source_path.name} -> {target_path.name}"
        outputs["picture"] = _picture(out_dir / "correspondence.png", source, target, corr, src_lm.reorder(order), tgt_lm.reorder(order), title)
        render_s = time.perf_counter() - t0

    verdict = result.verdict.to_dict()
    summary = {
        "status": verdict.pop("status"),
        "reasons": verdict.pop("reasons"),
        "source": str(source_path),
        "target": str(target_path),
        "method": corr.method,
        "verdict": verdict,
        "n_source": len(source.points),
        "n_target": len(target.points),
        "source_kind": type(source).__name__,
        "target_kind": type(target).__name__,
        "landmarks": list(config.embedding.landmarks),
        "coverage": coverage(corr.target_index, len(target.points)),
        "initial_coverage": coverage(result.initial.target_index, len(target.points)),
        "mean_match_distance": float(np.mean(corr.distance)),
        "refinement": result.refinement,
        "flows_cached": {"source": result.source.cached, "target": result.target.cached},
        "timings_s": {
            "load": load_s,
            "geodesics_source": result.source.geodesics_s,
            "geodesics_target": result.target.geodesics_s,
            "train_source": result.source.train_s,
            "train_target": result.target.train_s,
            "match": result.initial.seconds,
            "refine": result.refinement.get("refine_s", 0.0),
            "bases": result.refinement.get("basis_source_s", 0.0) + result.refinement.get("basis_target_s", 0.0),
            "write": write_s,
            "render": render_s,
            "total": time.perf_counter() - t_start,
        },
        "outputs": {**{k: str(v) for k, v in outputs.items()}, "report": str(out_dir / "report.md"), "summary": str(out_dir / "summary.json")},
        "config": config.to_dict(),
        "versions": software_versions(),
    }
    write_text(out_dir / "report.md", match_report(summary))
    write_json(out_dir / "summary.json", summary)
    log.info("wrote %s", out_dir)
    return summary


def match_report(summary: dict) -> str:
    """report.md of a map: the verdict first (what failed and what to check), then the figures."""
    v = summary["verdict"]
    if summary["status"] == "ok":
        head = "**Verdict: plausible** (checked without truth: orientation kept, embedding residual, the labellings' handedness, landmarks carried).\n"
    else:
        kept = "" if "correspondence" in summary["outputs"] else " (no correspondence.npz written; --keep-failed writes it)"
        head = f"**Verdict: FAILED**{kept}:\n\n" + "".join(f"- {r}\n" for r in summary["reasons"])
    lines = [
        f"# {summary['method']}: {summary['source']} -> {summary['target']}",
        "",
        head,
        f"- points: {summary['n_source']} -> {summary['n_target']} ({summary['source_kind']} -> {summary['target_kind']})",
        f"- orientation reversed in {v['flipped_share']:.1%} of the surface neighbourhoods",
        f"- embedding residual {v['residual']:.3f}" if v.get("residual") is not None else "- embedding residual: not measured",
        f"- coverage of the target {summary['coverage']:.2f} (before refinement {summary['initial_coverage']:.2f})",
        "- handedness of the labellings (+1 a person's, -1 mirrored): " + (", ".join(f"{k} {c:+.2f}" for k, c in v["chirality"].items()) if v.get("chirality") else "not measured (no feet on legs)"),
        f"- landmarks carried (distance / target extent): " + ", ".join(f"{k} {e:.3f}" for k, e in v["landmark_errors"].items()),
        f"- total {summary['timings_s']['total']:.1f} s",
    ]
    return "\n".join(lines) + "\n"
