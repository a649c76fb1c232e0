"""Real-captures benchmark: ``fusereg register`` on every capture in a folder, as a user would.

Real sensor captures (a fused Kinect scan, a depth view in a camera's frame, a T-pose booth scan)
come with no registration, so what is measured is what a user meets: whether each capture
registers or is refused with its reasons, by which route, in how many seconds, and never a crash
(status "error", exit code 1). A capture ``NAME.EXT`` with a joints file ``NAME_joints.*`` beside
it (:func:`fusereg.landmarks.joints.load_joints`: Kinect v2 CSV or JSON, OpenPose, COCO) is registered
twice, without and with ``--joints``, and the fitted body is compared with those joints (the only
reference such a capture has): each hand and foot to the capture's hand and foot of the same side,
the fitted head top to the capture's head (for a failed registration, its best attempt's body).
"""

from __future__ import annotations

import dataclasses
import logging
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from fusereg.errors import ConfigError, FuseregError

__all__ = ["CapturesBenchOptions", "run_captures_benchmark", "format_captures_table", "SCAN_SUFFIXES"]

log = logging.getLogger(__name__)

#: Files taken as captures.
SCAN_SUFFIXES = (".ply", ".pcd", ".xyz", ".npy", ".obj", ".off", ".stl")
#: The issue's reading of joints: hands and feet of the same side within 10 cm, the head within 20.
LIMB_LIMIT = 0.10
HEAD_LIMIT = 0.20


@dataclasses.dataclass(frozen=True)
class CapturesBenchOptions:
    """What the captures benchmark runs.

    Attributes:
        with_joints: also register each capture that has a joints file with ``--joints``.
        time_budget: ``fusereg register``'s time budget (s).
    """

    with_joints: bool = True
    time_budget: float = 150.0

    def __post_init__(self):
        if not self.time_budget > 0:
            raise ConfigError(f"time_budget must be > 0 seconds, got {self.time_budget!r}")


def _captures(folder: Path) -> list[tuple[Path, Path | None]]:
    """(capture, its joints file or None), by name."""
    out = []
    for path in sorted(folder.iterdir()):
        if path.suffix.lower() in SCAN_SUFFIXES and "_joints" not in path.stem:
            joints = sorted(folder.glob(f"{path.stem}_joints.*"))
            out.append((path, joints[0] if joints else None))
    return out


def joint_distances(fit, body, joints_file: Path, scale: float) -> dict:
    """Distances (mm) from the fitted body to the capture's joints (module doc): hands and feet
    of the same side, and the fitted head top to the capture's head; ``within`` by the limits."""
    from fusereg.body.joints import model_joints
    from fusereg.landmarks.joints import load_joints

    captured = load_joints(joints_file).scaled(scale)
    fitted = model_joints(body, body.forward(fit.params))
    out = {}
    for name in ("left_hand", "right_hand", "left_foot", "right_foot"):
        if name in captured.names and name in fitted.names:
            out[name] = round(1000 * float(np.linalg.norm(captured.position(name) - fitted.position(name))), 1)
    if "head" in captured.names:
        top = fit.vertices[body.landmark_indices["head_top"]]
        out["head_top"] = round(1000 * float(np.linalg.norm(captured.position("head") - top)), 1)
    limbs = [v for k, v in out.items() if k != "head_top"]
    within = bool(limbs) and max(limbs) <= 1000 * LIMB_LIMIT and out.get("head_top", 0.0) <= 1000 * HEAD_LIMIT
    return {"distance_mm": out, "within": within}


def run_captures_benchmark(dataset_dir: str | Path, opts: CapturesBenchOptions = CapturesBenchOptions(), work_dir: str | Path | None = None, overrides: tuple[str, ...] = ()) -> dict:
    """Register every capture of ``dataset_dir`` (module doc); ``{"cases", "summary", "options"}``."""
    from fusereg.body import create_body
    from fusereg.jobs.register import register_scan
    from fusereg.pipeline.runner import NodeBug
    from fusereg.progress import progress

    folder = Path(dataset_dir)
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: no such folder of captures")
    plan = [(p, j, use) for p, j in _captures(folder) for use in ((False, True) if j is not None and opts.with_joints else (False,))]
    if not plan:
        raise FuseregError(f"{folder}: no capture files ({', '.join(SCAN_SUFFIXES)})")
    tmp = tempfile.TemporaryDirectory(prefix="fusereg-bench-captures-") if work_dir is None else None
    work = Path(tmp.name if tmp else work_dir)
    body = create_body("anny")
    cases = []
    for path, joints, use in progress(plan, desc="captures"):
        rec = {"name": path.stem, "file": path.name, "with_joints": use}
        t0 = time.perf_counter()
        try:
            reg = register_scan(path, work / (path.stem + ("_joints" if use else "")), joints=joints if use else None, time_budget=opts.time_budget, overrides=overrides)
            s = reg.summary
            rec.update(status=s["status"], route=s.get("route"), reasons=reg.reasons, attempts=len(s.get("attempts", [])))
            rec["scan_to_fit_mm"] = s.get("scan_to_surface_mm", {}).get("mean")
            rec["thickness_mm"] = s.get("checks", {}).get("thickness_mm")
            if joints is not None and reg.run is not None:
                scale = float(reg.run.value("cleaned", "report")["scale"])
                rec["joints"] = joint_distances(reg.run.value("body_fit"), body, joints, scale)
        except (FuseregError, NodeBug) as exc:  # a bug in one capture is recorded, not the end of the bench
            rec.update(status="error", reasons=[str(exc).splitlines()[0]])
            log.warning("captures bench: %s raised: %s", path.name, rec["reasons"][0], exc_info=isinstance(exc, NodeBug))
        rec["seconds"] = round(time.perf_counter() - t0, 1)
        cases.append(rec)
    if tmp is not None:
        tmp.cleanup()
    return {"cases": cases, "summary": _summary(cases), "options": dataclasses.asdict(opts)}


def _summary(cases: list[dict]) -> dict:
    seconds = [c["seconds"] for c in cases]
    with_joints = [c for c in cases if "joints" in c]
    return {
        "captures": len({c["name"] for c in cases}),
        "cases": len(cases),
        "registered": sum(c["status"] == "ok" for c in cases),
        "refused": sum(c["status"] == "failed" for c in cases),
        "errors": sum(c["status"] == "error" for c in cases),
        "seconds_median": statistics.median(seconds),
        "seconds_max": max(seconds),
        "joints_within": sum(c["joints"]["within"] for c in with_joints),
        "joints_cases": len(with_joints),
    }


def format_captures_table(result: dict) -> str:
    """The cases and the summary as text."""
    lines = [f"{'capture':18s} {'joints':6s} {'status':7s} {'route':9s} {'s':>6s} {'fit mm':>7s}  reasons / joints (mm)"]
    for c in result["cases"]:
        fit = c.get("scan_to_fit_mm")
        what = ", ".join(f"{k} {v:.0f}" for k, v in c["joints"]["distance_mm"].items()) if "joints" in c else ""
        if c["status"] != "ok" and c.get("reasons"):
            what = (c["reasons"][1] if len(c["reasons"]) > 1 else c["reasons"][0])[:90] + ("; " + what if what else "")
        fit_text = f"{fit:7.1f}" if isinstance(fit, (int, float)) else f"{'-':>7s}"
        lines.append(f"{c['name']:18s} {'yes' if c['with_joints'] else 'no':6s} {c['status']:7s} {str(c.get('route') or '-'):9s} {c['seconds']:6.0f} {fit_text}  {what}")
    lines.append("summary:")
    lines += [f"  {k:16s} {v:.1f}" if isinstance(v, float) else f"  {k:16s} {v}" for k, v in result["summary"].items()]
    return "\n".join(lines)
