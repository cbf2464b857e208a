"""Numpy helpers on triangle-mesh arrays and on the clouds meshes are built from.

Vertices (V, 3) float, faces (F, 3) int, counter-clockwise seen from outside (right-hand
normals); points (P, 3).  Used by every mesh option and by the texture stage.
"""

from __future__ import annotations

import numpy as np

from pipeline.artifacts import InputError
from tasks.core.artifacts import PointCloud

# Colour of mesh vertices that no input colour reaches (every mesh option; kept at 160 so that
# meshes stay as they were: files written without colours use tasks.io.ply.DEFAULT_GREY).
MESH_GREY = 160


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F, 3) unnormalised face normals ``(b - a) x (c - a)`` (twice the area, right-hand)."""
    V = np.asarray(vertices, np.float64)
    F = np.asarray(faces, np.int64).reshape(-1, 3)
    return np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V, 3) float32 unit area-weighted vertex normals (zeros for unreferenced vertices)."""
    V = np.asarray(vertices, np.float64)
    F = np.asarray(faces, np.int64).reshape(-1, 3)
    fn = face_normals(V, F)
    out = np.zeros_like(V)
    for k in range(3):
        np.add.at(out, F[:, k], fn)
    n = np.linalg.norm(out, axis=1, keepdims=True)
    return (out / np.maximum(n, 1e-300)).astype(np.float32)


def surface_area(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Sum of the triangle areas (units of the vertices, squared)."""
    return float(0.5 * np.linalg.norm(face_normals(vertices, faces), axis=1).sum())


def signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Divergence theorem ``sum v0 . (v1 x v2) / 6``: positive for a closed outward mesh."""
    V = np.asarray(vertices, np.float64)
    F = np.asarray(faces, np.int64).reshape(-1, 3)
    if len(F) == 0:
        return 0.0
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def keep_vertices(faces: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """(F', 3) the faces whose three vertices are all in the (V,) bool mask ``keep``."""
    F = np.asarray(faces, np.int64).reshape(-1, 3)
    return F[np.all(np.asarray(keep, bool)[F], axis=1)]


def compact(vertices: np.ndarray, faces: np.ndarray, *per_vertex: np.ndarray):
    """Drop unreferenced vertices; returns ``(vertices, faces, *per_vertex)`` re-indexed."""
    F = np.asarray(faces, np.int64).reshape(-1, 3)
    used = np.zeros(len(vertices), bool)
    used[F.reshape(-1)] = True
    remap = np.cumsum(used) - 1
    out = [np.asarray(vertices)[used], remap[F].astype(np.int32)]
    out += [np.asarray(a)[used] if a is not None and len(a) == len(used) else a for a in per_vertex]
    return tuple(out)


def median_spacing(points: np.ndarray, max_samples: int = 20000) -> float:
    """Median distance of (a deterministic subset of) the points to their nearest neighbour."""
    from scipy.spatial import cKDTree

    P = np.asarray(points, np.float64).reshape(-1, 3)
    if len(P) < 2:
        raise InputError(f"mesh: {len(P)} point(s): need at least 2 to measure their spacing")
    step = max(1, len(P) // max_samples)
    d, _ = cKDTree(P).query(P[::step], k=2, workers=1)
    s = float(np.median(d[:, 1]))
    if not s > 0:  # duplicated points: the median of the non-zero distances
        nz = d[:, 1][d[:, 1] > 0]
        s = float(np.median(nz)) if len(nz) else 0.0
    if not s > 0:
        raise InputError("mesh: all points coincide; no surface can be made")
    return s


def surface_noise(points: np.ndarray, knn: int = 64, max_samples: int = 20000) -> float:
    """Median scatter of (a deterministic subset of) the points off their local plane: the
    square root of the smallest eigenvalue of the covariance of each sample's ``knn`` nearest
    points.  0 for points on a plane; on a grid with Gaussian noise off it, 0.96 of the
    noise's sigma at a quarter of the spacing, 0.91 at one spacing, 0.76 at two (the
    neighbourhood is then too thin to hold the scatter); a sphere of 70 spacings' radius
    reads 0.04 spacings."""
    from scipy.spatial import cKDTree

    P = np.asarray(points, np.float64).reshape(-1, 3)
    k = min(max(4, int(knn)), len(P))
    if len(P) < 4:
        return 0.0
    step = max(1, len(P) // max_samples)
    _, idx = cKDTree(P).query(P[::step], k=k, workers=1)
    nb = P[idx]  # (S, k, 3)
    nb = nb - nb.mean(axis=1, keepdims=True)
    cov = np.einsum("ski,skj->sij", nb, nb) / k
    lam = np.linalg.eigvalsh(cov)[:, 0]
    return float(np.sqrt(max(float(np.median(lam)), 0.0)))


def local_spacing(points: np.ndarray, knn: int = 8, tree=None) -> np.ndarray:
    """(P,) each point's own spacing: the median nearest-neighbour distance of its ``knn``
    nearest points (itself included), so one isolated point does not set it."""
    from scipy.spatial import cKDTree

    P = np.asarray(points, np.float64).reshape(-1, 3)
    tree = tree if tree is not None else cKDTree(P)
    k = max(2, int(knn))
    _, idx = tree.query(P, k=min(k, len(P)), workers=1)
    d1, _ = tree.query(P, k=2, workers=1)
    return np.median(d1[:, 1][idx], axis=1)


def colours_from_points(
    query: np.ndarray, points: np.ndarray, colors: np.ndarray, k: int = 4
) -> np.ndarray:
    """(Q, 3) uint8: inverse-distance mean colour of the ``k`` nearest ``points``."""
    from scipy.spatial import cKDTree

    Q = np.asarray(query, np.float64).reshape(-1, 3)
    P = np.asarray(points, np.float64).reshape(-1, 3)
    C = np.asarray(colors, np.float64).reshape(-1, 3)
    if len(Q) == 0 or len(P) == 0 or len(C) != len(P):
        return np.full((len(Q), 3), MESH_GREY, np.uint8)
    k = max(1, min(int(k), len(P)))
    d, idx = cKDTree(P).query(Q, k=k, workers=1)
    if k == 1:
        d, idx = d[:, None], idx[:, None]
    w = 1.0 / np.maximum(d, 1e-12)
    col = np.einsum("qk,qkc->qc", w, C[idx]) / w.sum(1, keepdims=True)
    return np.clip(np.rint(col), 0, 255).astype(np.uint8)


def check_cloud(cloud: PointCloud, method: str, min_points: int = 20) -> np.ndarray:
    P = np.asarray(cloud.points_xyz, np.float64).reshape(-1, 3)
    if len(P) == 0:
        raise InputError(
            f"mesh={method}: the input point cloud is empty (0 points): nothing to mesh. "
            "Check the fuse / densify results (dense.points in metrics.json)"
        )
    if not np.isfinite(P).all():
        raise InputError(f"mesh={method}: the input cloud has non-finite coordinates")
    if len(P) < min_points:
        raise InputError(
            f"mesh={method}: the input cloud has {len(P)} points; at least {min_points} are needed"
        )
    return P


def split_long_faces(V: np.ndarray, F: np.ndarray, n_faces: int) -> tuple[np.ndarray, np.ndarray]:
    """Split the faces with the longest edges into 4 (edge midpoints shared between faces
    split in the same round) until the mesh has at least ``n_faces`` faces.  Where only one
    side of an edge is split this leaves a T-junction (no gap: the midpoint lies on the edge).
    For meshes with faces too large for the texture stage (a face must be seen whole, and
    atlas positions interpolated linearly over a face are exact only for faces small against
    their depth), e.g. synthetic ground truth.  Returns (V', 3) float64 and (F', 3) int64.
    """
    V = np.asarray(V, np.float64)
    F = np.asarray(F, np.int64)
    while len(F) < n_faces:
        e = np.stack([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]], 1)  # (F, 3, 2)
        length = np.linalg.norm(V[e[..., 0]] - V[e[..., 1]], axis=2).max(1)
        # a quarter of the faces per round, longest first: the edge lengths even out
        k = int(min(max(len(F) // 4, 1), max(1, (n_faces - len(F) + 2) // 3)))
        pick = np.argsort(-length)[:k]
        keep = np.setdiff1d(np.arange(len(F)), pick)
        es = np.sort(e[pick], axis=2).reshape(-1, 2)
        uniq, inv = np.unique(es, axis=0, return_inverse=True)
        mids = len(V) + inv.reshape(-1, 3)
        V = np.vstack([V, 0.5 * (V[uniq[:, 0]] + V[uniq[:, 1]])])
        a, b, c = F[pick, 0], F[pick, 1], F[pick, 2]
        ab, bc, ca = mids[:, 0], mids[:, 1], mids[:, 2]
        new = np.concatenate(
            [np.stack(t, 1) for t in ((a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca))]
        )
        F = np.vstack([F[keep], new])
    return V, F
