"""Per-point differential quantities: outward normals and gradients of scalar fields.

Meshes use the piecewise-linear gradient of each triangle, area-averaged to vertices. Point clouds
use a least-squares linear fit over each point's k nearest neighbours in its tangent plane.
"""

from __future__ import annotations

import numpy as np

from fusereg.shapes import PointCloud, TriangleMesh
from fusereg.tolerances import AREA, TINY

__all__ = ["outward_normals", "field_gradients"]

#: neighbours used for point-cloud normals and gradients
CLOUD_K = 16


def _flip_outward(points: np.ndarray, normals: np.ndarray) -> np.ndarray:
    # Most of a body's surface faces away from its centroid; flip the whole field if it does not.
    if np.einsum("ij,ij->", normals, points - points.mean(axis=0)) < 0:
        return -normals
    return normals


def unit(v: np.ndarray) -> np.ndarray:
    """``v`` scaled to unit length along its last axis; vectors shorter than ``TINY`` stay ~0."""
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), TINY)


def face_normals(vertices: np.ndarray, faces: np.ndarray, unit_length: bool = True) -> np.ndarray:
    """(M, 3) normals of triangles ``faces`` (M, 3) by the right-hand rule: unit, or of length
    twice the area (``unit_length=False``)."""
    n = np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]], vertices[faces[:, 2]] - vertices[faces[:, 0]])
    return unit(n) if unit_length else n


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(N, 3) unit area-weighted vertex normals, as the faces wind (not re-oriented)."""
    fn = face_normals(vertices, faces, unit_length=False)
    n = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(n, faces[:, k], fn)
    return unit(n)


def _mesh_normals(mesh: TriangleMesh) -> np.ndarray:
    v, f = mesh.vertices, mesh.faces
    n = vertex_normals(v, f)
    # Signed volume decides on closed meshes; it is meaningless on open ones.
    signed_volume = np.einsum("ij,ij->", v[f[:, 0]], np.cross(v[f[:, 1]], v[f[:, 2]])) / 6.0
    from fusereg.geometry.topology import edge_face_counts

    if np.all(edge_face_counts(f)[1] == 2):
        return -n if signed_volume < 0 else n
    return _flip_outward(v, n)


def _cloud_frames(cloud: PointCloud):
    from scipy.spatial import cKDTree

    p = cloud.points
    k = min(CLOUD_K, len(p))
    _, nn = cKDTree(p).query(p, k=k, workers=-1)
    nbr = p[nn] - p[:, None, :]  # (N, k, 3)
    if cloud.normals is not None:
        n = unit(cloud.normals)
    else:
        cov = np.einsum("nki,nkj->nij", nbr, nbr)
        n = np.linalg.eigh(cov)[1][:, :, 0]  # smallest eigenvector
        n = _orient_cloud_normals(p, n, nn)
    return nn, nbr, n


def _orient_cloud_normals(points: np.ndarray, normals: np.ndarray, nn: np.ndarray) -> np.ndarray:
    """Propagate a consistent orientation over the k-NN graph (Open3D), then face outward."""
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    pcd.normals = o3d.utility.Vector3dVector(normals)
    try:
        pcd.orient_normals_consistent_tangent_plane(nn.shape[1])
    except RuntimeError:  # degenerate neighbourhoods: keep the unoriented field
        pass
    return _flip_outward(points, np.asarray(pcd.normals))


def outward_normals(shape) -> np.ndarray:
    """(N, 3) unit normals, consistently oriented and pointing outward."""
    if isinstance(shape, TriangleMesh):
        return _mesh_normals(shape)
    return _cloud_frames(shape)[2]


def volume_outward(mesh, depth: np.ndarray) -> np.ndarray:
    """(N, 3) unit directions out of a tetrahedral volume: away from the nearest boundary inside
    (down the depth field ``depth`` (N,)), the boundary surface's outward normal on it."""
    n = unit(-field_gradients(mesh, np.asarray(depth, dtype=np.float64)[:, None])[:, 0])
    surface, ids = mesh.boundary_mesh()
    n[ids] = vertex_normals(surface.vertices, surface.faces)  # boundary faces wind outward
    return n


def field_gradients(shape, fields: np.ndarray) -> np.ndarray:
    """(N, k, 3) tangent gradients of k scalar fields given at the points, fields (N, k)."""
    fields = np.asarray(fields, dtype=np.float64)
    if hasattr(shape, "tets"):
        return _tet_gradients(shape, fields)
    if isinstance(shape, TriangleMesh):
        v, f = shape.vertices, shape.faces
        a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
        n = np.cross(b - a, c - a)
        area2 = np.linalg.norm(n, axis=1, keepdims=True) + AREA
        n = n / area2
        # grad of the linear interpolant: sum_i f_i (n x e_i) / (2A), e_i the edge opposite vertex i
        basis = [np.cross(n, c - b), np.cross(n, a - c), np.cross(n, b - a)]
        g = sum(fields[f[:, i]][:, :, None] * (basis[i] / area2)[:, None, :] for i in range(3))  # (M, k, 3)
        out = np.zeros((len(v), fields.shape[1], 3))
        w = (0.5 * area2)[:, :, None]
        for i in range(3):
            np.add.at(out, f[:, i], g * w)
        acc = np.zeros(len(v))
        for i in range(3):
            np.add.at(acc, f[:, i], 0.5 * area2[:, 0])
        return out / (acc[:, None, None] + AREA)
    nn, nbr, n = _cloud_frames(shape)
    # Tangent frame (t1, t2) per point; least squares of df ~ g . dx over the neighbours.
    helper = np.where(np.abs(n[:, :1]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]])
    t1 = np.cross(n, helper)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    t2 = np.cross(n, t1)
    x = np.stack([np.einsum("nkj,nj->nk", nbr, t1), np.einsum("nkj,nj->nk", nbr, t2)], axis=-1)  # (N, k, 2)
    df = fields[nn] - fields[:, None, :]  # (N, k, F)
    ata = np.einsum("nki,nkj->nij", x, x) + TINY * np.eye(2)
    atb = np.einsum("nki,nkf->nif", x, df)
    coef = np.linalg.solve(ata, atb)  # (N, 2, F)
    return np.einsum("nif,nij->nfj", coef, np.stack([t1, t2], axis=1))


def _tet_gradients(mesh, fields: np.ndarray) -> np.ndarray:
    """(N, k, 3): each tet's constant gradient of the linear fields, averaged at the vertices by
    tet volume."""
    from fusereg.volume.geodesics import tet_gradient

    t = len(mesh.tets)
    g = (tet_gradient(mesh.vertices, mesh.tets) @ fields).reshape(t, 3, -1).transpose(0, 2, 1)  # (T, k, 3)
    w = mesh.tet_volumes()
    out = np.zeros((len(mesh.vertices), fields.shape[1], 3))
    acc = np.zeros(len(mesh.vertices))
    for c in range(4):
        np.add.at(out, mesh.tets[:, c], g * w[:, None, None])
        np.add.at(acc, mesh.tets[:, c], w)
    return out / (acc[:, None, None] + AREA)
