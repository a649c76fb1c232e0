"""fusereg.sdf: signed distance fields as shapes (level-set samples, geodesics, files, refusals,
a FAUST body as a mesh and as its SDF)."""

import json

import numpy as np
import pytest
from scipy.spatial import cKDTree

from fusereg.errors import ShapeError
from fusereg.geodesics import HeatGeodesicSolver
from fusereg.sdf import DEFAULT_SPACING, SAMPLE_POINTS, SignedDistanceField, level_set_mesh, save_sdf, sdf_from_mesh
from fusereg.shapes import PointCloud, Shape, SurfaceSamples, load_shape, save_shape

H = 0.08  # sphere grid spacing (unit sphere)


def _sphere_grid(h: float = H, lim: float = 1.3):
    ax = np.arange(-lim, lim + 1e-9, h)
    x = np.stack(np.meshgrid(ax, ax, ax, indexing="ij"), axis=-1)
    return np.linalg.norm(x, axis=-1) - 1.0, np.full(3, ax[0]), h


@pytest.fixture(scope="module")
def sphere_sdf() -> SignedDistanceField:
    values, origin, h = _sphere_grid()
    return SignedDistanceField(values=values, origin=origin, spacing=h, n_points=1500, name="sphere")


def test_sphere_samples_lie_on_the_sphere_and_cover_it_evenly(sphere_sdf):
    p = sphere_sdf.points
    assert p.shape == (1500, 3) and isinstance(sphere_sdf, PointCloud) and isinstance(sphere_sdf, Shape)
    r = np.linalg.norm(p, axis=1)
    assert np.abs(r - 1).max() < 0.02 * H  # measured 0.011 spacings at most
    # even: nearest-neighbour spacing varies little and no part of the sphere is left bare
    nn = cKDTree(p).query(p, k=2)[0][:, 1]
    assert nn.std() / nn.mean() < 0.25 and nn.min() > 0.5 * nn.mean()
    probe = np.random.default_rng(0).normal(size=(5000, 3))
    probe /= np.linalg.norm(probe, axis=1, keepdims=True)
    assert cKDTree(p).query(probe)[0].max() < 1.5 * nn.mean()
    assert np.abs(p.mean(axis=0)).max() < 0.02  # balanced over the sphere


def test_sphere_normals_are_radial(sphere_sdf):
    p = sphere_sdf.points
    cos = np.einsum("ij,ij->i", sphere_sdf.normals, p / np.linalg.norm(p, axis=1, keepdims=True))
    assert np.degrees(np.arccos(np.clip(cos, -1, 1))).max() < 0.5


def test_sample_blends_level_set_samples(sphere_sdf):
    s = sphere_sdf.sample(200, np.random.default_rng(1))
    assert isinstance(s, SurfaceSamples) and s.vertex_ids.shape == (200, 1)
    np.testing.assert_array_equal(s.points, sphere_sdf.points[s.vertex_ids[:, 0]])


def test_heat_geodesics_on_the_sphere_follow_great_circles(sphere_sdf):
    p = sphere_sdf.points / np.linalg.norm(sphere_sdf.points, axis=1, keepdims=True)
    solver = HeatGeodesicSolver(sphere_sdf, cloud_normal_angle=90.0)  # the embedding's default filter
    assert solver.faces is not None  # the normal-filtered triangulation, as on clouds with normals
    errors = []
    for source in (0, 700, 1499):
        d = solver.distance(source)
        truth = np.arccos(np.clip(p @ p[source], -1, 1))
        far = truth > 0.2
        errors.append(np.mean(np.abs(d[far] - truth[far]) / truth[far]))
    assert np.mean(errors) < 0.03  # measured 0.014


def test_level_set_mesh_for_pictures(sphere_sdf):
    mesh = level_set_mesh(sphere_sdf)
    assert np.abs(np.linalg.norm(mesh.vertices, axis=1) - 1).max() < 0.05 * H
    assert mesh.face_areas().sum() == pytest.approx(4 * np.pi, rel=0.02)


def test_samples_are_deterministic(sphere_sdf):
    again = SignedDistanceField(values=sphere_sdf.values, origin=sphere_sdf.origin, spacing=sphere_sdf.spacing, n_points=1500)
    np.testing.assert_array_equal(again.points, sphere_sdf.points)


@pytest.mark.parametrize("suffix", [".npz", ".vti"])
def test_load_shape_round_trip(sphere_sdf, tmp_path, suffix):
    path = save_shape(sphere_sdf, tmp_path / f"ball{suffix}")
    loaded = load_shape(path)
    assert isinstance(loaded, SignedDistanceField) and loaded.name == "ball"
    np.testing.assert_array_equal(loaded.values, sphere_sdf.values)
    np.testing.assert_allclose(loaded.origin, sphere_sdf.origin, rtol=0, atol=1e-12)
    np.testing.assert_allclose(loaded.spacing, sphere_sdf.spacing, rtol=0, atol=1e-12)
    loaded = SignedDistanceField(values=loaded.values, origin=loaded.origin, spacing=loaded.spacing, n_points=1500)
    np.testing.assert_allclose(loaded.points, sphere_sdf.points, atol=1e-9)
    cloud = load_shape(path, kind="cloud")
    assert type(cloud) is PointCloud and cloud.normals is not None
    with pytest.raises(ShapeError, match="expected a mesh"):
        load_shape(path, kind="mesh")


def test_npz_with_scalar_spacing_and_npy_clouds_still_load(tmp_path):
    values, origin, h = _sphere_grid(0.1)
    np.savez(tmp_path / "s.npz", sdf=values.astype(np.float32), origin=origin, spacing=np.float64(h))
    sdf = load_shape(tmp_path / "s.npz")
    assert isinstance(sdf, SignedDistanceField) and sdf.spacing.tolist() == [h, h, h]
    np.save(tmp_path / "cloud.npy", sdf.points)
    assert type(load_shape(tmp_path / "cloud.npy")) is PointCloud


def test_pipeline_shape_kind_keeps_the_field(sphere_sdf, tmp_path):
    from fusereg.pipeline.kinds import KINDS

    kind = KINDS["shape"]
    kind.save(sphere_sdf, tmp_path / "s.npz")
    back = kind.load(tmp_path / "s.npz")
    assert isinstance(back, SignedDistanceField) and back.n_points == 1500
    np.testing.assert_array_equal(back.points, sphere_sdf.points)
    np.testing.assert_array_equal(back.normals, sphere_sdf.normals)


def _grid():
    values, origin, h = _sphere_grid(0.25)
    return {"sdf": values, "origin": origin, "spacing": np.float64(h)}


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda d: d.update(sdf=np.abs(d["sdf"]) + 0.1), "no zero crossing"),
        (lambda d: d["sdf"].__setitem__((3, 3, 3), np.nan), "NaN or Inf"),
        (lambda d: d["sdf"].__setitem__((0, 0, 0), np.inf), "NaN or Inf"),
        (lambda d: d.pop("spacing"), "no spacing"),
        (lambda d: d.pop("origin"), "no origin"),
        (lambda d: d.pop("sdf"), "no 'sdf' array"),
        (lambda d: d.update(sdf=d["sdf"][:, :, 5]), "must be 3-D"),
        (lambda d: d.update(spacing=np.float64(0.0)), "spacing must be positive"),
        (lambda d: d.update(spacing=np.array([0.25, -0.25, 0.25])), "spacing must be positive"),
        (lambda d: d.update(origin=np.zeros(2)), "origin must be 3 numbers"),
        (lambda d: d.update(sdf=d["sdf"][4:7, 4:7, 4:7]), "too small"),
        (lambda d: d.update(sdf=-d["sdf"]), "border is negative"),
    ],
)
def test_bad_grids_are_refused_naming_the_file(tmp_path, change, message):
    d = _grid()
    change(d)
    path = tmp_path / "bad.npz"
    np.savez(path, **d)
    with pytest.raises(ShapeError, match=message) as info:
        load_shape(path)
    assert str(path) in str(info.value)


def test_too_coarse_a_grid_and_a_3d_npy_are_refused(tmp_path):
    values, origin, h = _sphere_grid(0.25, lim=1.0)
    # a sphere of radius 0.2 in cells of 0.25: one node inside, 7 level-set points
    np.savez(tmp_path / "coarse.npz", sdf=values + 0.8, origin=origin, spacing=h)
    with pytest.raises(ShapeError, match="coarse.npz.*fewer than"):
        load_shape(tmp_path / "coarse.npz")
    np.save(tmp_path / "grid.npy", _grid()["sdf"])
    with pytest.raises(ShapeError, match="grid.npy.*origin and spacing"):
        load_shape(tmp_path / "grid.npy")


def test_distances_and_spacing_in_different_units_are_refused(tmp_path):
    # Distances in metres on a grid whose origin and spacing were written in millimetres: the
    # field's slope is 1/1000, no sample converges, and the message says why.
    values, origin, h = _sphere_grid(0.1)
    np.savez(tmp_path / "mm.npz", sdf=values, origin=origin * 1000, spacing=h * 1000)
    with pytest.raises(ShapeError, match="mm.npz.*different units.*gradient is 1, this one's 0.00099"):
        load_shape(tmp_path / "mm.npz")


@pytest.mark.parametrize("where", [(0.0, 0.0, 1.2), (0.5, -0.6, 0.0), (1.25, 0.0, 0.0)])
def test_an_isolated_sign_flip_leaves_no_samples_off_the_surface(caplog, where):
    # One ray grazing an edge flips a node's sign when a field is made: a bubble of zero level
    # set around it (outside the unit sphere, inside it, at the grid's border), which must not
    # become samples.
    values, origin, h = _sphere_grid()
    i = tuple(np.round((np.array(where) - origin) / h).astype(int))
    assert abs(values[i]) > 1.5 * h
    given = values.copy()
    values[i] = -values[i]
    with caplog.at_level("WARNING", logger="fusereg.sdf"):
        field = SignedDistanceField(values=values, origin=origin, spacing=h, n_points=1500, name="flipped")
    assert np.abs(np.linalg.norm(field.points, axis=1) - 1).max() < 0.02 * H
    assert "flipped: 1 isolated grid node(s) with the wrong sign" in caplog.text
    assert np.array_equal(field.values, given) and values[i] != given[i]  # repaired, the caller's array untouched


def test_an_open_mesh_gets_no_signed_distance_field(sphere):
    from fusereg.shapes import TriangleMesh

    holed = TriangleMesh(sphere.vertices, sphere.faces[1:], name="holed")
    with pytest.raises(ShapeError, match=r"holed: not closed \(3 open edge\(s\).*needs a closed mesh"):
        sdf_from_mesh(holed, spacing=0.1)


def test_vti_without_the_sdf_array_is_refused(tmp_path):
    import pyvista as pv

    image = pv.ImageData(dimensions=(6, 6, 6))
    image.point_data["a"] = np.zeros(216)
    image.point_data["b"] = np.zeros(216)
    image.save(tmp_path / "two.vti")
    with pytest.raises(ShapeError, match="two.vti.*no point array named 'sdf'"):
        load_shape(tmp_path / "two.vti")


def _huge_npz(path, shape=(2000, 2000, 2000)):
    """An .npz whose sdf header declares ``shape`` (float64) but holds a few bytes of it."""
    import io
    import zipfile

    head = io.BytesIO()
    np.lib.format.write_array_header_1_0(head, {"descr": "<f8", "fortran_order": False, "shape": shape})
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("sdf.npy", head.getvalue() + bytes(64))
        for key, value in (("origin", np.zeros(3)), ("spacing", np.ones(3))):
            member = io.BytesIO()
            np.save(member, value)
            zf.writestr(f"{key}.npy", member.getvalue())
    return path


_HUGE_VTI = """<?xml version="1.0"?>
<VTKFile type="ImageData" version="0.1" byte_order="LittleEndian">
  <ImageData WholeExtent="0 1999 0 1999 0 1999" Origin="0 0 0" Spacing="1 1 1">
    <Piece Extent="0 1999 0 1999 0 1999">
      <PointData Scalars="sdf"><DataArray type="Float64" Name="sdf" format="ascii">0 1 2</DataArray></PointData>
    </Piece>
  </ImageData>
</VTKFile>
"""


@pytest.mark.parametrize("suffix", [".npz", ".vti"])
def test_a_grid_too_large_is_refused_from_its_header_before_reading(tmp_path, capsys, faust_dir, suffix):
    # A 2000^3 header made numpy raise MemoryError (64 GB) and VTK abort the process (bad_alloc).
    from fusereg.cli import main

    path = tmp_path / f"huge{suffix}"
    _huge_npz(path) if suffix == ".npz" else path.write_text(_HUGE_VTI)
    argv = ["match", str(path), str(faust_dir / "tr_reg_003.off"), "--landmarks", str(faust_dir / "landmarks.json")]
    assert main([*argv, "--out", str(tmp_path / "o"), "-q"]) == 2
    assert capsys.readouterr().err == (
        f"fusereg: error: {path}: the grid declares 2000 x 2000 x 2000 = 8,000,000,000 nodes, more than the 134,217,728 (512³) "
        "fusereg reads; resample it with a coarser spacing\n"
    )


def test_the_grid_limit_still_reads_an_ordinary_grid(tmp_path):
    from fusereg.sdf import MAX_GRID_NODES, _declared_npz_shape, _declared_vti_dims

    assert MAX_GRID_NODES == 512**3
    assert _declared_npz_shape(_huge_npz(tmp_path / "h.npz", (7, 8, 9))) == (7, 8, 9)
    (tmp_path / "h.vti").write_text(_HUGE_VTI)
    assert _declared_vti_dims(tmp_path / "h.vti") == (2000, 2000, 2000)


@pytest.mark.parametrize("content", ["polydata", "text", "binary"])
def test_a_vti_that_is_not_a_vtk_image_says_so(tmp_path, content):
    import pyvista as pv

    path = tmp_path / "not_an_image.vti"
    if content == "polydata":
        pv.Sphere().save(tmp_path / "sphere.vtp")
        (tmp_path / "sphere.vtp").rename(path)
    else:
        path.write_bytes(b"hello, world\n" if content == "text" else bytes(range(256)) * 4)
    with pytest.raises(ShapeError) as info:
        load_shape(path)
    found = {"polydata": "a VTK PolyData file", "text": "not a VTK XML file", "binary": "not a VTK XML file"}[content]
    assert str(info.value) == f"{path}: not a VTK ImageData file ({found}); a .vti signed distance field is a VTK XML ImageData with a point array 'sdf'"


def test_save_refuses_a_grid_format_for_a_cloud(sphere_sdf, tmp_path):
    with pytest.raises(ShapeError, match="hold signed distance fields"):
        save_shape(sphere_sdf.surface, tmp_path / "c.npz")
    with pytest.raises(ShapeError, match="saved as"):
        save_sdf(sphere_sdf, tmp_path / "c.npy")


# --- a FAUST body as a mesh and as its SDF ----------------------------------------------------------


@pytest.fixture(scope="module")
def faust_pair(faust_dir):
    mesh = load_shape(faust_dir / "tr_reg_000.off")
    table = json.loads((faust_dir / "landmarks.json").read_text())
    return mesh, sdf_from_mesh(mesh), table


def test_faust_sdf_samples_lie_on_the_mesh(faust_pair):
    import open3d as o3d

    mesh, sdf, _ = faust_pair
    assert len(sdf.points) == SAMPLE_POINTS and sdf.spacing.tolist() == [DEFAULT_SPACING] * 3
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)), o3d.core.Tensor(mesh.faces.astype(np.uint32)))
    d = scene.compute_distance(o3d.core.Tensor(sdf.points.astype(np.float32))).numpy() / DEFAULT_SPACING
    assert d.mean() < 0.03 and np.percentile(d, 95) < 0.1 and d.max() < 0.6  # measured 0.011, 0.046, 0.34
    # and the body is all there: every vertex near a sample (fingertips are the farthest)
    gap = cKDTree(sdf.points).query(mesh.vertices)[0]
    assert np.percentile(gap, 99) < 0.015 and gap.max() < 0.04  # measured 10 mm, 28 mm


def test_faust_mesh_to_its_sdf_is_near_the_identity_in_embedding_space(faust_pair):
    from fusereg.embedding import EmbeddingSpec, compute_gfe
    from fusereg.landmarks.format import Landmarks

    mesh, sdf, table = faust_pair
    names = tuple(table["order"])
    idx = np.array([table["landmarks"][n] for n in names])
    spec = EmbeddingSpec()
    g_mesh = compute_gfe(mesh, Landmarks(names, idx), spec)
    g_sdf = compute_gfe(sdf, Landmarks(names, sdf.nearest_samples(mesh.vertices[idx])), spec)
    assert g_sdf.scale == pytest.approx(g_mesh.scale, rel=0.03)  # measured 0.05 %
    match = cKDTree(g_sdf.values).query(g_mesh.values)[1]
    error = np.linalg.norm(sdf.points[match] - mesh.vertices, axis=1) / np.ptp(mesh.vertices, axis=0).max()
    assert error.mean() < 0.025  # measured 0.0138 (15k mesh samples as a cloud: 0.0173)
