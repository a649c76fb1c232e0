"""Kinds of values that travel between pipeline nodes, and how each is kept on disk.

A kind ties Python types to one file format. Every node output is written in its kind's format
(exact: float64 stays float64, so a node reloaded from disk gives its consumers the very values a
fresh run would) and read back only when a consumer has to run, or when a job asks a run for it
(:meth:`fusereg.pipeline.runner.RunResult.value`: jobs read node outputs through it, never from
the files themselves).

    kind            Python type(s)                       file
    file            pathlib.Path (graph inputs only)     the user's file, hashed by content
    shape           TriangleMesh, PointCloud, TetMesh    .npz  (points, faces, normals or tets, name;
                    SignedDistanceField                        a field: its grid, the samples recomputed)
    landmarks       Landmarks                            .json (the landmarks file format)
    gfe             GeodesicEmbedding                    .npz  (values, scale, spec as JSON)
    flow            ShapeFlow                            .safetensors (see fusereg.flow)
    correspondence  Correspondence                       .npz  (target_index, distance, method, seconds)
    template_map    TemplateCorrespondence               .npz  (triangle, barycentric, points, vertex, ...)
    body_fit        BodyFit                              .npz  (parameters as JSON, fitted vertices, residuals, ...)
    colored         ColoredShape                         .ply  (points or mesh with per-point colours; for viewing)
    volume_fields   TetMeshFile                          .vtu  (tets with named per-vertex and per-tet arrays)
    metrics         dict (JSON data)                     .json
    picture         Picture                              .png
    array           numpy.ndarray                        .npy
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import types
import typing
from collections.abc import Callable
from pathlib import Path

import numpy as np

from fusereg.body.fit import BodyFit
from fusereg.body.model import BodyParams
from fusereg.correspondence.maps import Correspondence
from fusereg.correspondence.template import TemplateCorrespondence
from fusereg.embedding import EmbeddingSpec, GeodesicEmbedding
from fusereg.errors import FuseregError
from fusereg.flow.shape_flow import ShapeFlow
from fusereg.io import atomic_path, read_json, write_json, write_npz
from fusereg.landmarks.format import Landmarks, parse_landmarks
from fusereg.sdf import SignedDistanceField
from fusereg.shapes import ColoredShape, PointCloud, TriangleMesh
from fusereg.viz import Picture
from fusereg.volume.tetmesh import TetMesh, TetMeshFile, read_tetmesh, save_tetmesh

__all__ = ["Kind", "KINDS", "kind_of", "port_types", "file_hash"]


@dataclasses.dataclass(frozen=True)
class Kind:
    """One kind of value: the types it covers and its file format.

    Attributes:
        name: the kind's name (shown by ``fusereg stages``).
        types: Python classes of this kind.
        suffix: file suffix of its outputs.
        save: ``save(value, path)`` writes the file (atomically).
        load: ``load(path) -> value``.
    """

    name: str
    types: tuple[type, ...]
    suffix: str
    save: Callable[[object, Path], None]
    load: Callable[[Path], object]


def file_hash(path: str | Path) -> str:
    """SHA-256 of a file's bytes (hex)."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _npz(path: Path) -> dict:
    with np.load(path, allow_pickle=False) as data:
        return {k: data[k] for k in data.files}


def _save_shape(shape, path: Path) -> None:
    if isinstance(shape, TetMesh):
        write_npz(path, kind=np.array("volume"), points=shape.vertices, tets=shape.tets, name=np.array(shape.name))
    elif isinstance(shape, TriangleMesh):
        write_npz(path, kind=np.array("mesh"), points=shape.vertices, faces=shape.faces, name=np.array(shape.name))
    elif isinstance(shape, SignedDistanceField):
        # The grid, not only its samples: they are recomputed on load (deterministic), and the
        # node's consumers get the field they would get from a fresh run.
        write_npz(path, kind=np.array("sdf"), sdf=shape.values, origin=shape.origin, spacing=shape.spacing, n_points=np.int64(shape.n_points), name=np.array(shape.name))
    else:
        extra = {} if shape.normals is None else {"normals": shape.normals}
        write_npz(path, kind=np.array("cloud"), points=shape.points, name=np.array(shape.name), **extra)


def _load_shape(path: Path):
    d = _npz(path)
    if str(d["kind"]) == "volume":
        return TetMesh(d["points"], d["tets"], name=str(d["name"]))
    if str(d["kind"]) == "mesh":
        return TriangleMesh(d["points"], d["faces"], name=str(d["name"]))
    if str(d["kind"]) == "sdf":
        return SignedDistanceField(values=d["sdf"], origin=d["origin"], spacing=d["spacing"], n_points=int(d["n_points"]), name=str(d["name"]))
    return PointCloud(d["points"], d.get("normals"), name=str(d["name"]))


def _save_gfe(gfe: GeodesicEmbedding, path: Path) -> None:
    write_npz(path, values=gfe.values, scale=np.float64(gfe.scale), spec=np.array(json.dumps(gfe.spec.to_dict(), sort_keys=True)))


def _load_gfe(path: Path) -> GeodesicEmbedding:
    d = _npz(path)
    return GeodesicEmbedding(d["values"], float(d["scale"]), EmbeddingSpec.from_dict(json.loads(str(d["spec"]))))


def _save_corr(c: Correspondence, path: Path) -> None:
    write_npz(path, target_index=c.target_index, distance=c.distance, method=np.array(c.method), seconds=np.float64(c.seconds))


def _load_corr(path: Path) -> Correspondence:
    d = _npz(path)
    return Correspondence(d["target_index"], d["distance"], str(d["method"]), float(d["seconds"]))


_TEMPLATE_ARRAYS = ("triangle", "barycentric", "points", "vertex", "distance", "confidence")


def _save_template_map(c: TemplateCorrespondence, path: Path) -> None:
    write_npz(path, **{k: getattr(c, k) for k in _TEMPLATE_ARRAYS}, method=np.array(c.method), seconds=np.float64(c.seconds))


def _load_template_map(path: Path) -> TemplateCorrespondence:
    d = _npz(path)
    return TemplateCorrespondence(*(d[k] for k in _TEMPLATE_ARRAYS), str(d["method"]), float(d["seconds"]))


_FIT_ARRAYS = ("vertices", "faces", "residual", "surface_distance", "surface_triangle", "surface_barycentric", "weight")


def _save_body_fit(f: BodyFit, path: Path) -> None:
    meta = {"params": f.params.to_dict(), "losses": f.losses, "seconds": f.seconds}
    write_npz(path, **{k: getattr(f, k) for k in _FIT_ARRAYS}, meta=np.array(json.dumps(meta, sort_keys=True)))


def _load_body_fit(path: Path) -> BodyFit:
    d = _npz(path)
    missing = [k for k in _FIT_ARRAYS if k not in d]
    if missing:  # a fit stored before fit_body's version 5; the graph reruns the node itself
        raise FuseregError(f"{path}: a body fit without {', '.join(missing)} (stored by an older fusereg): run its fit_body node again")
    meta = json.loads(str(d["meta"]))
    arrays = {k: d[k] for k in _FIT_ARRAYS}
    return BodyFit(BodyParams.from_dict(meta["params"], what=str(path)), losses=meta["losses"], seconds=meta["seconds"], **arrays)


def _save_colored(c: ColoredShape, path: Path) -> None:
    from fusereg.shapes import save_shape

    save_shape(c.shape, path, colors=c.colors)


def _load_colored(path: Path) -> ColoredShape:
    import trimesh

    raw = trimesh.load(path, process=False)
    faces = getattr(raw, "faces", None)
    if faces is not None and len(faces):
        shape, colors = TriangleMesh(raw.vertices, faces, name=Path(path).stem), raw.visual.vertex_colors
    else:
        shape, colors = PointCloud(raw.vertices, name=Path(path).stem), raw.colors
    return ColoredShape(shape, np.asarray(colors, dtype=np.float64)[:, :3] / 255.0)


def _save_array(a: np.ndarray, path: Path) -> None:
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.save(fh, np.asarray(a), allow_pickle=False)


def _no_save(value, path: Path) -> None:
    raise FuseregError("file values are graph inputs; a stage cannot produce one")


KINDS: dict[str, Kind] = {
    k.name: k
    for k in (
        Kind("file", (Path,), "", _no_save, Path),
        Kind("shape", (TriangleMesh, PointCloud, SignedDistanceField, TetMesh), ".npz", _save_shape, _load_shape),
        Kind("landmarks", (Landmarks,), ".json", lambda v, p: write_json(p, v.to_json()), lambda p: parse_landmarks(read_json(p), what=str(p))),
        Kind("gfe", (GeodesicEmbedding,), ".npz", _save_gfe, _load_gfe),
        Kind("flow", (ShapeFlow,), ".safetensors", lambda v, p: v.save(p), ShapeFlow.load),
        Kind("correspondence", (Correspondence,), ".npz", _save_corr, _load_corr),
        Kind("template_map", (TemplateCorrespondence,), ".npz", _save_template_map, _load_template_map),
        Kind("body_fit", (BodyFit,), ".npz", _save_body_fit, _load_body_fit),
        Kind("colored", (ColoredShape,), ".ply", _save_colored, _load_colored),
        Kind("volume_fields", (TetMeshFile,), ".vtu", lambda v, p: save_tetmesh(v.mesh, p, v.point_data, v.cell_data), read_tetmesh),
        Kind("metrics", (dict,), ".json", lambda v, p: write_json(p, v), read_json),
        Kind("picture", (Picture,), ".png", lambda v, p: v.save(p), lambda p: Picture(Path(p).read_bytes())),
        Kind("array", (np.ndarray,), ".npy", _save_array, lambda p: np.load(p, allow_pickle=False)),
    )
}


def port_types(annotation) -> tuple[tuple[type, ...], bool]:
    """(the classes an annotation allows, whether None is allowed)."""
    origin = typing.get_origin(annotation)
    if origin is typing.Union or origin is types.UnionType:
        members = typing.get_args(annotation)
    else:
        members = (annotation,)
    optional = type(None) in members
    classes = tuple(typing.get_origin(m) or m for m in members if m is not type(None))
    return classes, optional


def kind_of(classes: tuple[type, ...]) -> Kind | None:
    """The kind covering every class in ``classes`` (None when no single kind does)."""
    for kind in KINDS.values():
        if classes and all(issubclass(c, kind.types) for c in classes if isinstance(c, type)) and all(isinstance(c, type) for c in classes):
            return kind
    return None
