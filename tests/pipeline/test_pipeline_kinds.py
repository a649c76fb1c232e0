"""fusereg.pipeline.kinds: every kind's file round-trips its value exactly, and equal values give equal files.

The one lossy kind is ``colored``, a PLY for viewers: coordinates as float32, colours as bytes.
"""

import io
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from fusereg.body.fit import BodyFit
from fusereg.body.model import BodyParams
from fusereg.correspondence.maps import Correspondence
from fusereg.correspondence.template import TemplateCorrespondence
from fusereg.embedding import EmbeddingSpec, GeodesicEmbedding, compute_gfe
from fusereg.errors import FuseregError
from fusereg.flow.cache import load_or_train_flow
from fusereg.flow.shape_flow import ShapeFlow
from fusereg.landmarks.format import Landmarks
from fusereg.pipeline.kinds import KINDS, file_hash, kind_of, port_types
from fusereg.shapes import ColoredShape, PointCloud, TriangleMesh
from fusereg.viz import Picture
from fusereg.volume.tetmesh import TetMesh, TetMeshFile


def _png() -> bytes:
    buf = io.BytesIO()
    Image.fromarray(np.arange(48, dtype=np.uint8).reshape(4, 4, 3)).save(buf, format="PNG")
    return buf.getvalue()


def _template_map(rng, template: TriangleMesh, n: int = 300) -> TemplateCorrespondence:
    """A TemplateCorrespondence of ``n`` random scan points on ``template`` (consistent fields)."""
    triangle = rng.integers(0, len(template.faces), n)
    bary = rng.dirichlet(np.ones(3), n) if n else np.zeros((0, 3))
    corners = template.faces[triangle]
    points = np.einsum("nk,nkd->nd", bary, template.vertices[corners])
    vertex = corners[np.arange(n), np.argmax(bary, axis=1)] if n else np.zeros(0, dtype=np.int64)
    distance = rng.random(n)
    return TemplateCorrespondence(triangle, bary, points, vertex, distance, np.exp(-distance), "fuse", 0.1 + 0.2)


def _body_fit(rng, n: int = 50) -> BodyFit:
    """A BodyFit of consistent shapes (values random; the kind stores, it does not check fits)."""
    params = BodyParams("anny", rng.random(6), rng.normal(size=(104, 3)), rng.normal(size=3), rng.normal(size=3), 1.0 + 1e-12)
    vertices, faces, residual, distance = rng.normal(size=(30, 3)), rng.integers(0, 30, (40, 3)), rng.random(n), rng.random(n)
    triangle, barycentric = rng.integers(0, 40, n), rng.dirichlet(np.ones(3), n)
    return BodyFit(params, vertices, faces, residual, distance, triangle, barycentric, rng.random(n), {"global": 0.1 + 0.2, "pose": 1e-300}, 7.25)


@pytest.fixture(scope="module")
def capsule(make_capsule) -> TriangleMesh:
    return make_capsule(0)


@pytest.fixture(scope="module")
def gfe(capsule, capsule_landmarks) -> GeodesicEmbedding:
    return compute_gfe(capsule, capsule_landmarks, EmbeddingSpec())


@pytest.fixture(scope="module")
def flow(capsule, gfe, tiny_arch, tiny_train) -> ShapeFlow:
    return load_or_train_flow(capsule, gfe, tiny_arch, tiny_train, show_progress=False)[0]


@pytest.fixture(scope="module")
def values(capsule, capsule_landmarks, gfe, flow) -> dict:
    """kind -> [(label, value)], the values each kind's test round-trips."""
    rng = np.random.default_rng(0)
    pts = capsule.vertices
    return {
        "shape": [
            ("mesh", capsule),
            ("cloud", PointCloud(pts[:100], name="cloud")),
            ("cloud_normals", PointCloud(pts[:100], rng.normal(size=(100, 3)), name="with_normals")),
            ("volume", _box()),
        ],
        "volume_fields": [("fields", TetMeshFile(_box(), {"target_vertex": np.arange(8, dtype=np.int64), "rgb": rng.random((8, 3))}, {"material": rng.random(6)}))],
        "landmarks": [("capsule", capsule_landmarks)],
        "gfe": [("capsule", gfe), ("float32", GeodesicEmbedding(gfe.values.astype(np.float32), 0.1 + 1e-17, EmbeddingSpec(orientation_weight=0.0)))],
        "flow": [("tiny", flow)],
        "correspondence": [("map", Correspondence(rng.integers(0, 578, 578), rng.random(578), "knn", 0.123456789012345))],
        "template_map": [("fuse", _template_map(rng, capsule)), ("empty", _template_map(rng, capsule, n=0))],
        "body_fit": [("fit", _body_fit(rng))],
        "colored": [
            ("mesh", ColoredShape(capsule, rng.random((len(pts), 3)))),
            ("cloud", ColoredShape(PointCloud(pts[:100], name="cloud"), rng.random((100, 3)))),
            ("extremes", ColoredShape(PointCloud(pts[:4], name="extremes"), np.array([[0, 0, 0], [1, 1, 1], [1, 0, 0.5], [0.999, 0.001, 0.2]]))),
        ],
        "metrics": [("dict", {"method": "fuse", "coverage": 0.1 + 0.2, "n": 578, "nested": {"a": [1, 2.5, None]}, "ok": True})],
        "picture": [("png", Picture(_png()))],
        "array": [
            ("float64", rng.normal(size=(7, 3))),
            ("int64", np.arange(10, dtype=np.int64)),
            ("float32", rng.normal(size=5).astype(np.float32)),
            ("empty", np.zeros((0, 3))),
        ],
    }


def _box() -> TetMesh:
    # The unit cube split into six tets round its diagonal.
    v = np.array([[x, y, z] for x in (0.0, 1.0) for y in (0.0, 1.0) for z in (0.0, 1.0)])
    return TetMesh(v, np.array([[0, 4, 6, 7], [0, 4, 5, 7], [0, 1, 5, 7], [0, 1, 3, 7], [0, 2, 3, 7], [0, 2, 6, 7]]), name="box")


def _same(kind: str, a, b) -> None:
    """Assert ``a`` and ``b`` are the same value of ``kind`` (arrays: same dtype and bits)."""

    def arrays(x, y):
        x, y = np.asarray(x), np.asarray(y)
        assert x.dtype == y.dtype and x.shape == y.shape
        np.testing.assert_array_equal(x, y)

    assert type(a) is type(b)
    if kind == "shape":
        assert a.name == b.name
        arrays(a.points, b.points)
        if isinstance(a, TriangleMesh):
            arrays(a.faces, b.faces)
        elif isinstance(a, TetMesh):
            arrays(a.tets, b.tets)
        elif a.normals is None:
            assert b.normals is None
        else:
            arrays(a.normals, b.normals)
    elif kind == "landmarks":
        assert a.names == b.names
        arrays(a.indices, b.indices)
    elif kind == "gfe":
        arrays(a.values, b.values)
        assert a.scale == b.scale and a.spec == b.spec
    elif kind == "flow":
        assert a.dim == b.dim and a.meta == b.meta
        z = np.random.default_rng(1).normal(size=(64, a.dim))
        arrays(a.forward(z), b.forward(z))
        arrays(a.inverse(z), b.inverse(z))
    elif kind == "correspondence":
        arrays(a.target_index, b.target_index)
        arrays(a.distance, b.distance)
        assert a.method == b.method and a.seconds == b.seconds
    elif kind == "template_map":
        for field in ("triangle", "barycentric", "points", "vertex", "distance", "confidence"):
            arrays(getattr(a, field), getattr(b, field))
        assert a.method == b.method and a.seconds == b.seconds
    elif kind == "body_fit":
        for field in ("vertices", "faces", "residual", "surface_distance", "surface_triangle", "surface_barycentric", "weight"):
            arrays(getattr(a, field), getattr(b, field))
        assert a.params.to_dict() == b.params.to_dict() and a.losses == b.losses and a.seconds == b.seconds
    elif kind == "colored":
        assert type(a.shape) is type(b.shape)
        # Coordinates are stored as float32 and come back as those values exactly.
        arrays(a.shape.points.astype(np.float32).astype(np.float64), b.shape.points)
        if isinstance(a.shape, TriangleMesh):
            arrays(a.shape.faces, b.shape.faces)
        assert b.colors.shape == a.colors.shape and b.colors.dtype == np.float64
        assert np.abs(b.colors - a.colors).max() <= 1 / 255
        assert b.colors.min() >= 0 and b.colors.max() <= 1
    elif kind == "volume_fields":
        arrays(a.mesh.vertices, b.mesh.vertices)
        arrays(a.mesh.tets, b.mesh.tets)
        for mine, theirs in ((a.point_data, b.point_data), (a.cell_data, b.cell_data)):
            assert sorted(mine) == sorted(theirs)
            for name in mine:
                arrays(mine[name], theirs[name])
    elif kind == "picture":
        assert a.png == b.png
    elif kind == "array":
        arrays(a, b)
    else:
        assert a == b


SAVED_KINDS = sorted(set(KINDS) - {"file"})


def test_every_kind_is_tested(values):
    assert sorted(values) == SAVED_KINDS


@pytest.mark.parametrize("kind", SAVED_KINDS)
def test_round_trip_is_exact(kind, values, tmp_path):
    k = KINDS[kind]
    for label, value in values[kind]:
        assert isinstance(value, k.types)
        path = tmp_path / f"{label}{k.suffix}"
        k.save(value, path)
        assert path.is_file()
        assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary left
        _same(kind, value, k.load(path))


@pytest.mark.parametrize("kind", ["shape", "gfe", "correspondence", "template_map", "body_fit", "colored", "array", "flow", "landmarks", "metrics", "picture", "volume_fields"])
def test_equal_values_give_byte_identical_files(kind, values, tmp_path):
    # The pipeline's cache compares outputs by hash: saving a value twice, or saving what was loaded
    # back, must give the same bytes.
    k = KINDS[kind]
    for label, value in values[kind]:
        first, second, third = (tmp_path / f"{label}_{i}{k.suffix}" for i in range(3))
        k.save(value, first)
        k.save(value, second)
        k.save(k.load(first), third)
        assert file_hash(first) == file_hash(second) == file_hash(third), label


def test_saving_a_different_value_changes_the_hash(values, tmp_path):
    k = KINDS["shape"]
    mesh = values["shape"][0][1]
    moved = TriangleMesh(mesh.vertices + 1e-12, mesh.faces, name=mesh.name)
    k.save(mesh, tmp_path / "a.npz")
    k.save(moved, tmp_path / "b.npz")
    assert file_hash(tmp_path / "a.npz") != file_hash(tmp_path / "b.npz")


def test_colored_keeps_exact_byte_colours(tmp_path):
    # Colours that are whole bytes (what a loaded file holds) survive exactly, so a loaded
    # colored shape saves to the same file.
    rng = np.random.default_rng(2)
    cloud = PointCloud(rng.normal(size=(50, 3)), name="bytes")
    value = ColoredShape(cloud, rng.integers(0, 256, (50, 3)) / 255.0)
    k = KINDS["colored"]
    k.save(value, tmp_path / "c.ply")
    np.testing.assert_allclose(k.load(tmp_path / "c.ply").colors, value.colors, atol=1e-12)


def test_colored_shape_checks_its_colours(capsule):
    from fusereg.errors import ShapeError

    with pytest.raises(ShapeError, match="do not match"):
        ColoredShape(capsule, np.zeros((len(capsule.vertices) - 1, 3)))
    with pytest.raises(ShapeError, match="do not match"):
        ColoredShape(capsule, np.zeros((len(capsule.vertices), 4)))


def test_a_body_fit_stored_without_its_closest_surface_points_is_refused(tmp_path):
    # Fits stored before fit_body's version 5 lack them; the graph reruns such nodes (the version
    # is in the cache key), and loading one by hand says what is missing.
    k = KINDS["body_fit"]
    k.save(_body_fit(np.random.default_rng(3)), tmp_path / "fit.npz")
    with np.load(tmp_path / "fit.npz") as data:
        old = {name: data[name] for name in data.files if name not in ("surface_triangle", "surface_barycentric")}
    np.savez(tmp_path / "old.npz", **old)
    with pytest.raises(FuseregError, match="without surface_triangle, surface_barycentric"):
        k.load(tmp_path / "old.npz")


def test_file_hash_is_sha256_of_the_bytes(tmp_path):
    import hashlib

    path = tmp_path / "f.bin"
    data = bytes(range(256)) * 5000  # over one read block
    path.write_bytes(data)
    assert file_hash(path) == hashlib.sha256(data).hexdigest()
    assert file_hash(str(path)) == file_hash(path)


def test_file_kind_is_for_graph_inputs_only(tmp_path):
    k = KINDS["file"]
    assert k.load(str(tmp_path)) == Path(tmp_path)
    with pytest.raises(FuseregError, match="graph inputs"):
        k.save(tmp_path, tmp_path / "x")


def test_suffixes():
    assert {n: k.suffix for n, k in KINDS.items()} == {
        "file": "",
        "shape": ".npz",
        "landmarks": ".json",
        "gfe": ".npz",
        "flow": ".safetensors",
        "correspondence": ".npz",
        "template_map": ".npz",
        "body_fit": ".npz",
        "colored": ".ply",
        "volume_fields": ".vtu",
        "metrics": ".json",
        "picture": ".png",
        "array": ".npy",
    }


# --- kinds of annotations ------------------------------------------------------------------------------


def test_port_types():
    assert port_types(TriangleMesh) == ((TriangleMesh,), False)
    assert port_types(TriangleMesh | PointCloud) == ((TriangleMesh, PointCloud), False)
    assert port_types(ShapeFlow | None) == ((ShapeFlow,), True)
    assert port_types(dict[str, float]) == ((dict,), False)


def test_kind_of():
    assert kind_of((TriangleMesh,)).name == "shape"
    assert kind_of((TriangleMesh, PointCloud)).name == "shape"
    assert kind_of((Path,)).name == "file"
    assert kind_of((Landmarks,)).name == "landmarks"
    assert kind_of((dict,)).name == "metrics"
    assert kind_of((np.ndarray,)).name == "array"
    assert kind_of((TemplateCorrespondence,)).name == "template_map"
    assert kind_of((ColoredShape,)).name == "colored"
    assert kind_of((TriangleMesh, Landmarks)) is None  # no single kind covers both
    assert kind_of((int,)) is None
    assert kind_of(()) is None
    assert kind_of((None,)) is None
