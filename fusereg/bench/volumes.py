"""``fusereg bench volumes``: FUSE inside tetrahedral bodies, scored against known truth.

Dataset (:func:`generate_volume_dataset`): seeded Anny bodies as independent tet meshes whose
every vertex has a true position inside every other body.

1. A reference solid R: the mean Anny body in its rest pose, filled with tets once (fTetWild).
2. R carried to each body k: every vertex p of R gets skinning weights w(p) (J,) and the
   rest-shape offset o_k(p) (3,) (body k's rest surface minus the mean one), both extended from
   the surface into the interior *harmonically* (the tet cotangent Laplacian solved with Dirichlet
   values on R's boundary vertices, one sparse factorization of the interior block for all
   J + 3K columns). A boundary vertex takes the values of its closest point on the mean Anny
   surface (triangle and barycentric weights), so it moves exactly as that surface point does.
   Harmonic, not nearest-surface, extension: it is smooth across the medial axis, where
   nearest-surface weights jump (a vertex deep in the torso would flip between arm and chest
   bones), and it costs seconds (one LU of ~10k interior unknowns). Harmonic weights are
   clipped at 0 and renormalized (the cotangent Laplacian of a tet mesh is not an M-matrix, so
   the discrete maximum principle may fail by a little; ``meta.json`` records by how much).
   Then ``x_k = skin(p + o_k(p), w(p), transforms_k)`` (:func:`fusereg.body.lbs.skin`): R_k.
3. Each body k's posed Anny surface is filled with tets again, independently, so the meshes
   share no vertices. Each of its vertices is located in R_k (``TetMesh(x_k, R.tets).locate``):
   four R vertices and barycentric weights, its canonical place in R. Vertices outside R_k (the
   two tet boundaries each stray up to fTetWild's epsilon from the surface) take the nearest tet
   with clamped weights; ``meta.json`` counts them and says how far they moved.
4. Truth of the ordered pair (i, j): the canonical weights of body i's vertices applied to R_j's
   positions, ``(N_i, 3)`` float true positions inside body j. A pair (i, i) gives body i's own
   vertices back (exactly where inside R_i, moved by the snap where outside).

Folder layout::

    DIR/
      anny_0000.vtu ...           the bodies (save_tetmesh); point data: reference_vertices (N, 4)
                                  R vertex ids, reference_weights (N, 4), inside_reference (N,) 0/1,
                                  snap_distance (N,) metres moved by the clamp (0 inside)
      landmarks.json              {"shapes": {name: {"landmarks": {...}, "order": [...]}}}: per body,
                                  the boundary vertex nearest each of Anny's 5 landmark vertices
      gt/SRC__TGT.npy             (N_SRC, 3) float64 true positions in TGT of SRC's vertices, for
                                  every ordered pair (identity pairs included). The other truth
                                  form, (N_SRC,) int target vertex indices, is accepted in the same
                                  file name; :meth:`VolumeDataset.truth_index` derives it from
                                  positions (the nearest target vertex).
      reference/reference.vtu     R in the rest pose; point data ``x_<name>`` (N_R, 3), R_k
      meta.json                   seed, phenotypes, poses, counts, timings, how the truth was made

Benchmark (:func:`run_volume_benchmark`): every shape embedded once (:func:`fusereg.fuse.embed_shape`:
volume geodesics, GFE with orientation and depth channels, a flow), then both directions of each
unordered pair matched by each method. Error of a source vertex: distance from its matched target
vertex to its true position, over the target's largest pairwise distance (lower is better),
averaged over interior, boundary and all source vertices.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import time
from pathlib import Path

import numpy as np

from fusereg.errors import FuseregError
from fusereg.io import atomic_path, read_json, write_json
from fusereg.landmarks.format import HUMAN_LANDMARKS, Landmarks
from fusereg.progress import progress
from fusereg.shapes import TriangleMesh, blend
from fusereg.volume.tetmesh import TetMesh, save_tetmesh, signed_volumes
from fusereg.volume.tetrahedralize import TetrahedralizeConfig, tetrahedralize

__all__ = [
    "VOLUME_TET_CONFIG",
    "CanonicalPlaces",
    "VolumeDataset",
    "harmonic_extension",
    "canonical_places",
    "write_volume_dataset",
    "SkinnedBody",
    "build_volume_dataset",
    "anny_bodies",
    "generate_volume_dataset",
    "load_volume_dataset",
    "run_volume_benchmark",
    "format_volume_table",
    "SUMMARY_KEYS",
]

log = logging.getLogger(__name__)

#: fTetWild settings of the bodies: 0.009 puts posed Anny bodies in the 15-30k vertex range
#: (measured, seed 0, six bodies: 14.7k-23.6k vertices, 69k-117k tets; the mean body at rest
#: 18.2k / 87k), at 170-250 s each with one thread on a loaded 2-core machine. At 0.01 a body
#: had 11.7k vertices (137 s, two threads); at 0.03, 2k (22 s).
VOLUME_TET_CONFIG = TetrahedralizeConfig(edge_length_fac=0.009, epsilon=3e-3, num_threads=0, stop_energy=10.0, num_opt_iter=80)

#: Keys of the benchmark's ``summary`` (errors: means of per-map means, lower is better).
SUMMARY_KEYS = (
    "fuse_eucl",
    "knn_eucl",
    "fuse_interior_eucl",
    "knn_interior_eucl",
    "fuse_boundary_eucl",
    "knn_boundary_eucl",
    "pair_total_s",
    "tets_per_shape",
    "vertices_per_shape",
    "pairs",
)

# Point-data names in each body's .vtu.
_CANON_IDS, _CANON_W, _CANON_IN, _CANON_SNAP = "reference_vertices", "reference_weights", "inside_reference", "snap_distance"


# --- truth construction ------------------------------------------------------------------------


def harmonic_extension(mesh: TetMesh, boundary_ids: np.ndarray, boundary_values: np.ndarray) -> np.ndarray:
    """(N, C) the harmonic field with ``boundary_values`` (B, C) at vertices ``boundary_ids`` (B,).

    Solves ``L[I, I] u_I = -L[I, B] u_B`` for the other vertices I, with L the cotangent
    Laplacian (:func:`fusereg.volume.geodesics.cotan_laplacian`), by one sparse LU for all C
    columns. Constants (and, on a tet mesh, linear fields) are reproduced exactly.
    """
    from scipy.sparse.linalg import splu

    from fusereg.volume.geodesics import cotan_laplacian

    n = len(mesh.vertices)
    boundary_ids = np.asarray(boundary_ids, dtype=np.int64)
    values = np.asarray(boundary_values, dtype=np.float64).reshape(len(boundary_ids), -1)
    inner = np.setdiff1d(np.arange(n), boundary_ids)
    out = np.zeros((n, values.shape[1]))
    out[boundary_ids] = values
    if len(inner):
        lap = cotan_laplacian(mesh.vertices, mesh.tets).tocsr()
        lu = splu((-lap[inner][:, inner]).tocsc())  # -L is positive definite on the interior block
        out[inner] = lu.solve(np.ascontiguousarray(lap[inner][:, boundary_ids] @ values))
    return out


@dataclasses.dataclass(frozen=True, eq=False)
class CanonicalPlaces:
    """Where a shape's vertices sit in the reference solid R.

    Attributes:
        vertex_ids: (N, 4) R vertices of the tet holding each vertex (in deformed R_k).
        weights: (N, 4) barycentric weights there (rows sum to 1, all >= 0).
        inside: (N,) True where the vertex lay inside R_k, False where it was clamped.
        snap_distance: (N,) metres between the vertex and its clamped place (0 inside).
    """

    vertex_ids: np.ndarray
    weights: np.ndarray
    inside: np.ndarray
    snap_distance: np.ndarray

    def positions(self, reference_positions: np.ndarray) -> np.ndarray:
        """(N, 3) these places in a deformation of R, given R's vertex positions (N_R, 3)."""
        return blend(reference_positions, self.vertex_ids, self.weights)


def canonical_places(deformed_reference: TetMesh, points: np.ndarray) -> CanonicalPlaces:
    """Locate ``points`` (N, 3) in ``deformed_reference`` (R's tets over R_k's positions)."""
    loc = deformed_reference.locate(points)
    landed = loc.interpolate(deformed_reference.vertices)
    snap = np.where(loc.inside, 0.0, np.linalg.norm(landed - points, axis=1))
    return CanonicalPlaces(loc.vertex_ids, loc.weights, loc.inside, snap)


def write_volume_dataset(
    root: str | Path,
    reference: TetMesh,
    deformed: dict[str, np.ndarray],
    shapes: dict[str, TetMesh],
    landmarks: dict[str, Landmarks],
    meta: dict,
    show_progress: bool = True,
) -> Path:
    """Locate every shape in its deformed reference and write the folder of the module doc.

    Args:
        root: the dataset folder (created).
        reference: R, in its rest positions.
        deformed: name -> (N_R, 3) R's vertex positions carried to that shape (R_k).
        shapes: name -> the shape's own tet mesh (independent of R), same names as ``deformed``.
        landmarks: name -> landmarks on the shape's boundary vertices.
        meta: written to ``meta.json`` after ``names``, per-shape counts and ``outside`` stats are
            added (``meta["shapes"][name]`` is kept and extended when present).
    Returns: ``root``.
    """
    root = Path(root)
    names = sorted(shapes)
    if sorted(deformed) != names or sorted(landmarks) != names:
        raise FuseregError(f"{root}: shapes, deformed references and landmarks must name the same shapes")
    for name in names:
        if deformed[name].shape != reference.vertices.shape:
            raise FuseregError(f"{root}: deformed reference of {name!r} has shape {deformed[name].shape}, expected {reference.vertices.shape}")
    root.mkdir(parents=True, exist_ok=True)
    meta = dict(meta)
    per_shape = {name: dict(meta.get("shapes", {}).get(name, {})) for name in names}
    places: dict[str, CanonicalPlaces] = {}
    for name in progress(names, desc="locating", disable=not show_progress):
        mesh = shapes[name]
        inverted = int((signed_volumes(deformed[name], reference.tets) < 0).sum())
        place = canonical_places(TetMesh(deformed[name], reference.tets, name=f"reference_{name}"), mesh.vertices)
        places[name] = place
        outside = ~place.inside
        per_shape[name] |= {
            "vertices": len(mesh.vertices),
            "tets": len(mesh.tets),
            "boundary_vertices": len(mesh.boundary_vertices),
            "reference_inverted_tets": inverted,
            "outside": int(outside.sum()),
            "outside_boundary": int(outside[mesh.boundary_vertices].sum()),
            "outside_max_m": float(place.snap_distance.max(initial=0.0)),
            "outside_mean_m": float(place.snap_distance[outside].mean()) if outside.any() else 0.0,
        }
        save_tetmesh(
            mesh,
            root / f"{name}.vtu",
            point_data={
                _CANON_IDS: place.vertex_ids.astype(np.int64),
                _CANON_W: place.weights,
                _CANON_IN: place.inside.astype(np.uint8),
                _CANON_SNAP: place.snap_distance,
            },
        )
    (root / "gt").mkdir(exist_ok=True)
    for a in names:
        for b in names:
            with atomic_path(root / "gt" / f"{a}__{b}.npy") as tmp:
                np.save(tmp, places[a].positions(deformed[b]), allow_pickle=False)
    save_tetmesh(reference, root / "reference" / "reference.vtu", point_data={f"x_{n}": deformed[n] for n in names})
    write_json(root / "landmarks.json", {"shapes": {n: landmarks[n].to_json() for n in names}})
    meta |= {"names": names, "shapes": per_shape, "reference": meta.get("reference", {}) | {"vertices": len(reference.vertices), "tets": len(reference.tets)}}
    write_json(root / "meta.json", meta)
    return root


def _landmarks_near(mesh: TetMesh, targets: np.ndarray, names=HUMAN_LANDMARKS) -> Landmarks:
    """The boundary vertex of ``mesh`` nearest to each of ``targets`` (L, 3)."""
    from scipy.spatial import cKDTree

    ids = mesh.boundary_vertices
    _, nearest = cKDTree(mesh.vertices[ids]).query(targets)
    return Landmarks(tuple(names), ids[nearest]).check(len(mesh.vertices), mesh.name)


@dataclasses.dataclass(frozen=True, eq=False)
class SkinnedBody:
    """One body of a skinned model, as :func:`build_volume_dataset` takes it.

    Attributes:
        name: the shape's name (file stem).
        rest_vertices: (Ns, 3) its shaped surface in the model's rest pose, metres.
        vertices: (Ns, 3) its posed surface, ``skin(rest_vertices, weights, transforms)``.
        transforms: (J, 4, 4) rest-pose point of bone j -> posed point.
        info: plain data for its ``meta.json`` entry (phenotype, pose, seed).
    """

    name: str
    rest_vertices: np.ndarray
    vertices: np.ndarray
    transforms: np.ndarray
    info: dict = dataclasses.field(default_factory=dict)


def build_volume_dataset(
    root: str | Path,
    rest: TriangleMesh,
    weights: np.ndarray,
    bodies: list[SkinnedBody],
    landmark_ids: np.ndarray,
    landmark_names: tuple[str, ...] = HUMAN_LANDMARKS,
    config: TetrahedralizeConfig | None = None,
    show_progress: bool = True,
    meta: dict | None = None,
) -> Path:
    """Steps 1-4 of the module doc for any skinned model of one topology.

    Args:
        root: the folder to write.
        rest: the reference surface R is filled from (the model's mean body at rest), (Ns, 3)
            vertices of the bodies' topology.
        weights: (Ns, J) skinning weights of the surface vertices (rows sum to 1).
        bodies: the bodies, each with its rest and posed surface on ``rest.faces``.
        landmark_ids: (L,) surface vertices whose nearest boundary vertex is each body's landmark.
        landmark_names: their names.
        config: fTetWild settings (default :data:`VOLUME_TET_CONFIG`).
        show_progress: progress bars.
        meta: extra ``meta.json`` entries.
    Returns: ``root``.
    """
    from fusereg.body.fit import closest_surface
    from fusereg.body.lbs import skin

    config = config or VOLUME_TET_CONFIG
    if len(bodies) < 2:
        raise FuseregError(f"a volume dataset needs at least 2 bodies (it is scored on pairs), got {len(bodies)}")
    names = [b.name for b in bodies]
    if len(set(names)) != len(names):
        raise FuseregError(f"body names must be distinct, got {names}")
    start = time.perf_counter()

    # Reference R: filled once.
    t0 = time.perf_counter()
    ref = tetrahedralize(TriangleMesh(rest.vertices, rest.faces, name="reference"), config)
    ref_tet_s = time.perf_counter() - t0

    # Dirichlet values on R's boundary: those of each boundary vertex's closest surface point.
    t0 = time.perf_counter()
    bnd = ref.boundary_vertices
    tri, bary, gap = closest_surface(rest.vertices, rest.faces, ref.vertices[bnd])
    corners = rest.faces[tri]
    fields = [np.asarray(weights, dtype=np.float64)] + [b.rest_vertices - rest.vertices for b in bodies]
    ext = harmonic_extension(ref, bnd, np.hstack([blend(f, corners, bary) for f in fields]))
    j = fields[0].shape[1]
    raw_weights = ext[:, :j]
    # Clipped: harmonic weights can undershoot 0 a little where tets are obtuse (see module doc).
    w = np.clip(raw_weights, 0.0, None)
    w /= w.sum(axis=1, keepdims=True)
    offsets = ext[:, j:].reshape(len(ref.vertices), len(bodies), 3)
    deformed = {b.name: skin(ref.vertices + offsets[:, k], w, b.transforms) for k, b in enumerate(bodies)}
    extend_s = time.perf_counter() - t0

    shapes, landmarks, per_shape = {}, {}, {}
    for b in progress(bodies, desc="tetrahedralizing", disable=not show_progress):
        t0 = time.perf_counter()
        mesh = tetrahedralize(TriangleMesh(b.vertices, rest.faces, name=b.name), config)
        per_shape[b.name] = dict(b.info) | {"tetrahedralize_s": time.perf_counter() - t0}
        shapes[b.name] = mesh
        landmarks[b.name] = _landmarks_near(mesh, b.vertices[np.asarray(landmark_ids)], landmark_names)
    out = {
        "kind": "fusereg volume correspondence dataset",
        "tetrahedralize": dataclasses.asdict(config),
        "truth": (
            "reference R = the rest surface tetrahedralized once; R carried to each body by "
            "x_k = skin(p + offset_k(p), w(p), transforms_k) with skinning weights and rest-shape offsets "
            "extended harmonically (tet cotangent Laplacian, Dirichlet values from each boundary vertex's closest "
            "point on the rest surface); each body's posed surface tetrahedralized independently and its "
            "vertices located in R_k (nearest tet, clamped weights outside); gt/SRC__TGT.npy = SRC's canonical "
            "barycentric weights applied to R_TGT: (N_SRC, 3) float true positions in TGT"
        ),
        "extension": "harmonic",
        "reference": {
            "tetrahedralize_s": ref_tet_s,
            "boundary_gap_max_m": float(gap.max()),
            "weights_min_before_clip": float(raw_weights.min()),
            "weights_max_before_clip": float(raw_weights.max()),
        },
        "extend_s": extend_s,
    }
    extra = dict(meta or {})
    out["reference"] |= extra.pop("reference", {})
    out |= extra
    out["shapes"] = per_shape
    write_volume_dataset(root, ref, deformed, shapes, landmarks, out, show_progress)
    written = read_json(Path(root) / "meta.json")
    written["build_s"] = time.perf_counter() - start
    write_json(Path(root) / "meta.json", written)
    return Path(root)


def anny_bodies(bodies: int, seed: int = 0, body=None) -> tuple[object, list[SkinnedBody]]:
    """(the model, ``bodies`` seeded Anny bodies): body k has the phenotype and pose of
    :func:`fusereg.body.random_body` ``(seed + k)`` and is named ``anny_{seed + k:04d}``."""
    from fusereg.body import AnnyBody, random_body

    body = body or AnnyBody()
    out = []
    for k in range(bodies):
        phenotype, pose = random_body(seed + k, body)
        o = body.forward(body.params_of(phenotype, pose))
        info = {
            "seed": seed + k,
            "phenotype": phenotype,
            "pose": {bone: np.asarray(r).tolist() for bone, r in pose.items()},
            "pose_degrees": {bone: float(np.rad2deg(np.linalg.norm(r))) for bone, r in pose.items()},
        }
        out.append(SkinnedBody(f"anny_{seed + k:04d}", o.rest_vertices, o.vertices, o.transforms, info))
    return body, out


def generate_volume_dataset(
    root: str | Path,
    bodies: int = 6,
    seed: int = 0,
    config: TetrahedralizeConfig | None = None,
    show_progress: bool = True,
    body=None,
) -> Path:
    """Write a volume dataset with known truth from ``bodies`` seeded Anny bodies (module doc).

    Bodies: :func:`anny_bodies`; the reference R is the mean Anny body in its rest pose. With
    :data:`VOLUME_TET_CONFIG` and six bodies (seed 0) this took 1577 s on a loaded 2-core machine
    (one fTetWild thread): seven fTetWild runs of 170-257 s; the harmonic extension 3 s, the
    location and files the rest. About 70 % of each body's boundary vertices fell just outside
    R_k (mean 1 mm, at most 7.5 mm: the two envelopes of fTetWild's epsilon); 0-4 of R's 87k tets
    inverted under skinning.

    Reproducible up to fTetWild: the phenotypes, poses, surfaces and, given the tet meshes, the
    truth are functions of ``seed``, but fTetWild seeds its own random choices from the system
    (``std::random_device``), so two runs give different tet meshes (counts within a few %).

    Args:
        root: the folder to write (created; existing files of the same names are replaced).
        bodies: how many bodies (>= 2); all ordered pairs get truth.
        seed: seeds the bodies.
        config: fTetWild settings for the reference and every body (default :data:`VOLUME_TET_CONFIG`).
        show_progress: progress bars.
        body: an :class:`~fusereg.body.AnnyBody` to use (default: a new one).
    Returns: ``root``.
    """
    from fusereg.jobs.match import software_versions

    start = time.perf_counter()
    if bodies < 2:
        raise FuseregError(f"bodies must be >= 2 (a dataset of pairs), got {bodies}")
    body, drawn = anny_bodies(bodies, seed, body)
    mean = body.forward(body.params())
    meta = {"seed": seed, "bodies": bodies, "model": "anny", "reference": {"surface": "mean Anny body, rest pose"}, "versions": software_versions()}
    build_volume_dataset(
        root, mean.mesh("reference"), body.weights, drawn, body.landmarks().indices, HUMAN_LANDMARKS, config, show_progress, meta
    )
    written = read_json(Path(root) / "meta.json")
    written["generate_s"] = time.perf_counter() - start
    write_json(Path(root) / "meta.json", written)
    log.info("wrote %s: %d bodies in %.0f s", root, bodies, written["generate_s"])
    return Path(root)


# --- loading -----------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, eq=False)
class VolumeDataset:
    """A volume dataset folder (module doc), checked on load; meshes are read on demand.

    Attributes:
        root: the folder.
        names: shape names, sorted.
        meta: the parsed ``meta.json``.
    """

    root: Path
    names: tuple[str, ...]
    meta: dict

    def path(self, name: str) -> Path:
        return self.root / f"{name}.vtu"

    def _check_name(self, name: str) -> None:
        if name not in self.names:
            raise FuseregError(f"{self.root}: no shape {name!r}; has {list(self.names)}")

    @functools.cache  # noqa: B019 - one dataset object lives as long as its benchmark
    def load(self, name: str) -> TetMesh:
        """The tet mesh of ``name`` (read once)."""
        from fusereg.volume.tetmesh import load_tetmesh

        self._check_name(name)
        mesh = load_tetmesh(self.path(name))
        want = self.meta["shapes"][name].get("vertices")
        if want is not None and len(mesh.vertices) != want:
            raise FuseregError(f"{self.path(name)}: {len(mesh.vertices)} vertices, but meta.json says {want}")
        return mesh

    def landmarks(self, name: str) -> Landmarks:
        """Landmarks of ``name``, on its boundary vertices."""
        from fusereg.landmarks.format import load_landmarks

        mesh = self.load(name)
        return load_landmarks(self.root / "landmarks.json", mesh.vertices, shape_name=name, allowed=mesh.boundary_vertices)

    def pairs(self) -> list[tuple[str, str]]:
        """All unordered pairs (a, b), a before b in name order."""
        return [(a, b) for i, a in enumerate(self.names) for b in self.names[i + 1 :]]

    def truth_path(self, source: str, target: str) -> Path:
        return self.root / "gt" / f"{source}__{target}.npy"

    def truth(self, source: str, target: str) -> np.ndarray:
        """(N_source, 3) true positions inside ``target`` of ``source``'s vertices (an index file
        gives the indexed target vertices' positions)."""
        path = self.truth_path(source, target)
        gt = np.load(path, allow_pickle=False)
        if gt.ndim == 1:
            return self.load(target).vertices[gt]
        if not np.isfinite(gt).all():
            raise FuseregError(f"{path}: true positions hold NaN or Inf")
        return gt.astype(np.float64)

    def truth_index(self, source: str, target: str) -> np.ndarray:
        """(N_source,) int64 target vertex nearest each true position (or the stored indices)."""
        from scipy.spatial import cKDTree

        gt = np.load(self.truth_path(source, target), allow_pickle=False)
        if gt.ndim == 1:
            return gt.astype(np.int64)
        return cKDTree(self.load(target).vertices).query(gt)[1].astype(np.int64)

    def tetrahedralize_s(self, name: str) -> float:
        """Seconds fTetWild took for ``name`` when the dataset was made (0 when unknown)."""
        return float(self.meta["shapes"][name].get("tetrahedralize_s", 0.0))


def _check_truth_file(path: Path, n_source: int, n_target: int) -> None:
    """An error naming ``path`` unless it holds one of the truth forms (read from its header and
    data without loading the meshes; see :mod:`fusereg.volume.truth`)."""
    from fusereg.volume.truth import check_truth, read_truth

    if not path.is_file():
        raise FileNotFoundError(f"{path}: missing ground-truth file (every ordered pair of shapes has one)")
    check_truth(read_truth(path, mmap=True), n_source, n_target, path)


def load_volume_dataset(root: str | Path) -> VolumeDataset:
    """Open a volume dataset folder: ``meta.json``, ``landmarks.json``, every shape's ``.vtu`` and
    every ordered pair's ``gt`` file must be there, the truth files of the documented shapes
    (checked from their headers, before any work). Errors name the file and the problem."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: no such dataset folder")
    meta_path = root / "meta.json"
    meta = read_json(meta_path)
    names = meta.get("names") if isinstance(meta, dict) else None
    shapes = meta.get("shapes") if isinstance(meta, dict) else None
    if not isinstance(names, list) or len(names) < 2 or not isinstance(shapes, dict) or any(n not in shapes for n in names):
        raise FuseregError(f"{meta_path}: expected 'names' (at least 2 shapes) and a 'shapes' entry for each")
    counts = {}
    for name in names:
        n = shapes[name].get("vertices")
        if not isinstance(n, int) or n <= 0:
            raise FuseregError(f"{meta_path}: shapes[{name!r}]['vertices'] must be a positive vertex count, got {n!r}")
        counts[name] = n
        if not (root / f"{name}.vtu").is_file():
            raise FileNotFoundError(f"{root / f'{name}.vtu'}: missing shape named in {meta_path}")
    if not (root / "landmarks.json").is_file():
        raise FileNotFoundError(f"{root / 'landmarks.json'}: missing; it names each shape's landmarks")
    for a in names:
        for b in names:
            _check_truth_file(root / "gt" / f"{a}__{b}.npy", counts[a], counts[b])
    return VolumeDataset(root, tuple(sorted(names)), meta)


# --- benchmark ---------------------------------------------------------------------------------


def _mean(x) -> float:
    return float(np.mean(x)) if len(x) else float("nan")


def run_volume_benchmark(
    root: str | Path,
    config=None,
    methods: tuple[str, ...] = ("fuse", "knn"),
    max_pairs: int | None = None,
    cache=None,
    show_progress: bool = True,
    out: str | Path | None = None,
) -> dict:
    """FUSE and baselines on the volume dataset at ``root``; the result dict is also written to
    ``out`` (JSON) when given.

    Each shape of the chosen pairs (the first ``max_pairs`` unordered pairs in name order; None:
    all) is embedded once with ``config`` (default :class:`~fusereg.fuse.FuseConfig`) and its flow
    taken from ``cache`` when there. Both directions of every pair are matched by every method of
    ``methods`` (names of :data:`fusereg.correspondence.maps.MATCHERS`).

    Returns: ``{"pairs": [...], "shapes": {...}, "summary": {...}, "config", "versions", ...}``.
    Per directed map: ``{method}_eucl`` (all source vertices), ``{method}_interior_eucl``,
    ``{method}_boundary_eucl``: mean error over the target's largest pairwise distance
    (dimensionless, lower is better), ``{method}_s`` the map's seconds, ``{method}_flipped`` and
    ``{method}_plausible`` the verdict's figure and outcome (:mod:`fusereg.correspondence.verdict`;
    summarized as ``{method}_plausible_share`` and ``{method}_flipped_max``), and ``oracle_eucl`` the
    floor a map onto target vertices cannot beat (nearest target vertex to the true position).
    ``summary`` holds :data:`SUMMARY_KEYS` (errors: means over maps; ``pair_total_s``: median
    over unordered pairs of both shapes' tetrahedralization (meta.json) + geodesics + flow
    training + one fuse map, in seconds, with cached flows counting 0 training, see
    ``flows_cached``), plus ``{method}_over_knn`` ratios and ``oracle_eucl``.
    """
    from fusereg.correspondence.maps import EmbeddingIndex, matcher, needs_flows
    from fusereg.correspondence.metrics import max_pairwise_distance
    from fusereg.correspondence.verdict import judge_volume_map
    from fusereg.fuse import FuseConfig, embed_shape
    from fusereg.jobs.match import software_versions
    from fusereg.volume.truth import volume_errors

    config = config or FuseConfig()
    matchers = {m: matcher(m, "methods") for m in methods}
    dataset = load_volume_dataset(root)
    pairs = dataset.pairs()
    if max_pairs is not None:
        if max_pairs < 1:
            raise FuseregError(f"max_pairs must be >= 1 (or None: all {len(pairs)}), got {max_pairs}")
        pairs = pairs[:max_pairs]
    names = sorted({n for p in pairs for n in p})
    start = time.perf_counter()

    # Everything read (and landmarks checked) before the first flow trains.
    loaded = {n: (dataset.load(n), dataset.landmarks(n)) for n in names}
    prepared, shapes = {}, {}
    for name in progress(names, desc="shapes", disable=not show_progress):
        mesh, lm = loaded[name]
        p = embed_shape(mesh, lm, config, cache, show_progress, with_flow=needs_flows(methods))
        prepared[name] = p
        shapes[name] = {
            "vertices": len(mesh.vertices),
            "tets": len(mesh.tets),
            "tetrahedralize_s": dataset.tetrahedralize_s(name),
            "geodesics_s": p.geodesics_s,
            "train_s": p.train_s,
            "flow_cached": p.cached,
            "diameter": max_pairwise_distance(mesh.vertices),
        }

    rows = []
    bar = progress(total=2 * len(pairs), desc="maps", disable=not show_progress)
    for a, b in pairs:
        for src, tgt in ((a, b), (b, a)):
            s, t = prepared[src], prepared[tgt]
            y = t.shape.vertices
            truth = dataset.truth(src, tgt)
            norm = shapes[tgt]["diameter"]
            index = EmbeddingIndex(t.gfe.values)
            row = {"source": src, "target": tgt}
            nearest = dataset.truth_index(src, tgt)
            row["oracle_eucl"] = _mean(np.linalg.norm(y[nearest] - truth, axis=1) / norm)
            for m, fn in matchers.items():
                corr = fn(s.embedded, t.embedded, config.ode, index)
                errors = volume_errors(s.shape, t.shape, corr.target_index, truth, extent=norm)
                row |= {f"{m}_{k}": errors[k] for k in ("eucl", "interior_eucl", "boundary_eucl", "median_eucl")}
                row[f"{m}_s"] = corr.seconds
                verdict = judge_volume_map(s.shape, t.shape, corr.target_index, s.landmarks, t.landmarks, extent=norm)
                row[f"{m}_flipped"], row[f"{m}_plausible"] = verdict.flipped_share, verdict.plausible
            rows.append(row)
            bar.update()
            log.info("%s -> %s: %s", src, tgt, ", ".join(f"{m} {row[f'{m}_eucl']:.4f}" for m in matchers))
    bar.close()

    summary: dict = {}
    for m in methods:
        for part in ("", "_interior", "_boundary"):
            summary[f"{m}{part}_eucl"] = _mean([r[f"{m}{part}_eucl"] for r in rows])
        summary[f"{m}_plausible_share"] = _mean([r[f"{m}_plausible"] for r in rows])
        summary[f"{m}_flipped_max"] = float(max(r[f"{m}_flipped"] for r in rows))
    summary["oracle_eucl"] = _mean([r["oracle_eucl"] for r in rows])
    if "knn" in methods:
        for m in methods:
            if m != "knn":
                summary[f"{m}_over_knn"] = summary[f"{m}_eucl"] / summary["knn_eucl"]
    map_s = {(r["source"], r["target"]): r.get("fuse_s", r.get(f"{methods[0]}_s", 0.0)) for r in rows}
    totals = [
        sum(shapes[n]["tetrahedralize_s"] + shapes[n]["geodesics_s"] + shapes[n]["train_s"] for n in (a, b)) + map_s[(a, b)] for a, b in pairs
    ]
    summary |= {
        "pair_total_s": float(np.median(totals)),
        "tets_per_shape": float(np.median([shapes[n]["tets"] for n in names])),
        "vertices_per_shape": float(np.median([shapes[n]["vertices"] for n in names])),
        "pairs": len(pairs),
        "maps": len(rows),
        "directions": "both",
        "flows_cached": sum(shapes[n]["flow_cached"] for n in names),
        "tetrahedralize_s_median": float(np.median([shapes[n]["tetrahedralize_s"] for n in names])),
        "geodesics_s_median": float(np.median([shapes[n]["geodesics_s"] for n in names])),
        "train_s_median": float(np.median([shapes[n]["train_s"] for n in names])),
    }
    result = {
        "dataset": str(dataset.root),
        "methods": list(methods),
        "pairs": rows,
        "shapes": shapes,
        "summary": summary,
        "config": config.to_dict(),
        "dataset_meta": {k: dataset.meta.get(k) for k in ("seed", "bodies", "tetrahedralize", "extension", "generate_s")},
        "versions": software_versions(),
        "seconds": time.perf_counter() - start,
    }
    if out is not None:
        write_json(out, result)
    return result


def format_volume_table(result: dict) -> str:
    """The summary as a Markdown table: each method's mean error over all, interior and boundary
    vertices, then the pair time and the mesh sizes."""
    s = result["summary"]
    methods = result["methods"]
    lines = ["| method | all | interior | boundary |", "|---|---|---|---|"]
    for m in methods:
        lines.append(f"| {m} | {s[f'{m}_eucl']:.4f} | {s[f'{m}_interior_eucl']:.4f} | {s[f'{m}_boundary_eucl']:.4f} |")
    lines.append(f"| best a vertex map can do | {s['oracle_eucl']:.4f} | | |")
    ratios = ", ".join(f"{m}/knn {s[f'{m}_over_knn']:.2f}" for m in methods if f"{m}_over_knn" in s)
    lines.append("")
    lines.append(
        f"{s['pairs']} pairs ({s['maps']} maps), {s['vertices_per_shape']:.0f} vertices and {s['tets_per_shape']:.0f} tets per shape (medians); "
        f"a pair end to end {s['pair_total_s']:.0f} s (tetrahedralization {s['tetrahedralize_s_median']:.0f} s, geodesics "
        f"{s['geodesics_s_median']:.1f} s, a flow {s['train_s_median']:.0f} s per shape){'; ' + ratios if ratios else ''}"
    )
    verdicts = ", ".join(f"{m} {s[f'{m}_plausible_share']:.0%} (reversing at most {s[f'{m}_flipped_max']:.0%})" for m in methods if f"{m}_plausible_share" in s)
    if verdicts:
        lines.append(f"maps the verdict finds plausible: {verdicts}")
    return "\n".join(lines)
