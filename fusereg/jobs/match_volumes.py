"""``fusereg match-volumes``: a FUSE map between two volumes, and the target's fields carried over.

The job runs the shipped ``match_volumes`` graph (tet files as they are, closed surfaces filled
with tets first; boundary landmarks; geodesics inside the volumes with the depth channel; one
flow per volume; the composed map) into ``out/run`` and writes, each atomically:

    map.npz              target_vertex (N_source,) int64, distance (N_source,) in the target's embedding
    source_mapped.vtu    the source volume with target_vertex, correspondence_rgb, map_distance and
                         the target's fields pulled back (default example: target_position)
    source.vtu, target.vtu  both volumes as matched (the filled ones when surfaces were given)
    correspondence.png   both volumes cut through the middle, coloured by the map
    summary.json         counts, timings, the metrics (errors when a truth file is given), and
                         the verdict: ``status`` "ok" or "failed" and its ``reasons``
    report.md            the verdict, then the pipeline's report

The verdict (:mod:`fusereg.correspondence.verdict`) needs no truth: a map that turns much of the
source inside out (landmarks mislabelled on one volume), or whose landmarks land far from their
namesakes, fails. A failed map writes no map.npz and no source_mapped.vtu (nothing that looks
like a result), only summary.json, report.md and the picture to look at; the CLI exits with
code 3. Without landmarks, they are detected on each volume's boundary.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from fusereg.pipeline.graph import shipped_graph

__all__ = ["VolumeMatch", "match_volumes", "GRAPH", "FAILED_EXIT_CODE"]

#: Exit code of ``fusereg match-volumes`` for an implausible map (as ``fusereg register``'s).
FAILED_EXIT_CODE = 3

#: The graph this job runs.
GRAPH = shipped_graph("match_volumes")


@dataclasses.dataclass(frozen=True)
class VolumeMatch:
    """What :func:`match_volumes` wrote.

    Attributes:
        out_dir: the output folder.
        files: output name -> path.
        summary: the contents of summary.json.
    """

    out_dir: Path
    files: dict[str, Path]
    summary: dict

    @property
    def ok(self) -> bool:
        return self.summary.get("status") == "ok"

    @property
    def reasons(self) -> list[str]:
        return list(self.summary.get("reasons", []))


def match_volumes(
    source: str | Path,
    target: str | Path,
    landmarks: str | Path | None,
    out_dir: str | Path,
    *,
    target_landmarks: str | Path | None = None,
    fields: str | Path | None = None,
    truth: str | Path | None = None,
    method: str = "fuse",
    config: str | Path | dict | None = None,
    overrides: tuple = (),
    threads: int | None = None,
    branches: int | None = 1,
    render: bool = True,
) -> VolumeMatch:
    """Map the volume ``source`` onto ``target`` (module doc).

    Args:
        source, target: tet files (.vtu, .msh, .vtk, .mesh, .node/.ele) or closed surface meshes.
        landmarks: landmarks JSON for both (one table, or per-shape tables by file stem), or for
            the source only when ``target_landmarks`` is given. On the boundary: indices must be
            boundary vertices (of a surface input: its own vertices), positions snap to the
            boundary. None: detected on each volume's boundary.
        fields: a tet file over the target's vertices and tets whose arrays are carried over.
        truth: (N_source,) target vertices or (N_source, 3) true positions (.npy): adds errors.
        method: a matcher of :data:`fusereg.correspondence.maps.MATCHERS`.
        config, overrides: settings for the graph's nodes, as for ``fusereg run``.
        threads: torch CPU threads.
        branches: processes the source's and the target's branches (fill, geodesics, flow) run
            in, side by side (1: one after the other, here); None or 0: 2 where there are 2
            threads or more, else 1 (the command line's default). Worker processes are spawned:
            a script that asks for them needs the ``if __name__ == "__main__":`` guard.
        render: draw correspondence.png.
    """
    from fusereg.io import check_output_path, write_json, write_npz
    from fusereg.pipeline import load_graph, run_graph

    out_dir = check_output_path(out_dir)
    inputs = {"source": source, "target": target}
    inputs.update({k: v for k, v in (("landmarks", landmarks), ("fields", fields), ("truth", truth)) if v is not None})
    sets = [{"map": {"method": method}}, *overrides]
    graph = load_graph(GRAPH, config, sets)
    if target_landmarks is not None:
        if landmarks is None:
            from fusereg.errors import ConfigError

            raise ConfigError("target landmarks given without the source's: give both files, or neither to detect them")
        # Each volume reads its own file, so that an error names the user's file.
        inputs["target_landmarks"] = target_landmarks
    if not render:
        graph = graph.subgraph([n for n in graph.nodes if n != "picture"])
    if not branches:
        from fusereg.threads import current

        branches = min(2, threads or current())
    run = run_graph(graph, inputs, out_dir / "run", threads=threads, branches=branches)
    corr, verdict = run.value("map"), run.value("verdict")
    ok = verdict["status"] == "ok"
    files = {}
    if ok:
        files["map.npz"] = write_npz(out_dir / "map.npz", target_vertex=corr.target_index, distance=corr.distance)
        files["source_mapped.vtu"] = _export_volume(run, "transferred", out_dir / "source_mapped.vtu")
    for name, node in (("source.vtu", "source_volume"), ("target.vtu", "target_volume")):
        files[name] = _export_volume(run, node, out_dir / name)
    if render:
        files["correspondence.png"] = run.export("picture", out_dir / "correspondence.png")
    summary = {"method": method, **verdict, **run.value("metrics"), "seconds": round(run.seconds, 2), "nodes_computed": len(run.executed)}
    files["summary.json"] = write_json(out_dir / "summary.json", summary)
    if (out_dir / "run" / "report.md").is_file():
        files["report.md"] = _moved_report(out_dir / "run" / "report.md", out_dir / "report.md", verdict)
    return VolumeMatch(out_dir, files, summary)


def _export_volume(run, node: str, path: Path) -> Path:
    """A node's volume as a .vtu file (its arrays too, for the transferred one)."""
    from fusereg.volume.tetmesh import TetMeshFile, save_tetmesh

    value = run.value(node)
    if isinstance(value, TetMeshFile):
        return save_tetmesh(value.mesh, path, value.point_data, value.cell_data)
    return save_tetmesh(value, path)


def _moved_report(src: Path, dst: Path, verdict: dict) -> Path:
    """The run's report one folder up, the verdict first, its links to the nodes' pictures
    pointed into run/."""
    from fusereg.io import atomic_path

    if verdict["status"] == "ok":
        head = f"**Verdict: plausible** (orientation reversed in {verdict['flipped_share']:.0%} of the neighbourhoods).\n\n"
    else:
        head = "**Verdict: FAILED** (no map.npz or source_mapped.vtu written):\n\n" + "".join(f"- {r}\n" for r in verdict["reasons"]) + "\n"
    with atomic_path(dst) as tmp:
        Path(tmp).write_text(head + src.read_text().replace("](nodes/", "](run/nodes/"))
    return dst


def summary_line(result: VolumeMatch) -> str:
    """One line for the terminal: counts, time, and the errors when known."""
    s = result.summary
    if not result.ok:
        return "match-volumes: FAILED: " + "; ".join(result.reasons) + f"\nno map written; see {result.out_dir / 'report.md'}"
    line = f"match-volumes: {s['source_vertices']} -> {s['target_vertices']} vertices ({s['method']}), {s['seconds']:.1f} s, coverage {s['coverage']:.2f}"
    if "eucl" in s:
        line += f"; error {s['eucl']:.4f} (interior {s['interior_eucl']:.4f}, boundary {s['boundary_eucl']:.4f})"
    return line + f"\nresults: {result.out_dir}"

