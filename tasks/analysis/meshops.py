"""Numpy helpers on the triangle meshes the measure stage cuts and closes: areas and volumes,
boundary loops, vertex components, cutting at a height, Taubin smoothing, plane frames.

Vertices (V, 3) float64, faces (F, 3) int, counter-clockwise seen from outside; heights are
signed distances along a plane's normal.
"""

from __future__ import annotations

import numpy as np

from tasks.core.mesh_topology import topology
from tasks.core.o3d import import_open3d


def face_normals_areas(V: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit face normals (F, 3) by the right-hand rule and face areas (F,)."""
    cr = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    a2 = np.linalg.norm(cr, axis=1)
    return cr / np.maximum(a2, 1e-300)[:, None], 0.5 * a2


def area_volume(V: np.ndarray, F: np.ndarray) -> tuple[float, float]:
    """Surface area (sum of triangle areas) and signed volume (divergence theorem)."""
    if len(F) == 0:
        return 0.0, 0.0
    v0, v1, v2 = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(v1 - v0, v2 - v0), axis=1).sum()
    vol = np.einsum("ij,ij->i", v0, np.cross(v1, v2)).sum() / 6.0
    return float(area), float(vol)


def volume_centroid(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Centroid of the solid a closed, outward-oriented mesh encloses."""
    o = V.mean(0)
    v0, v1, v2 = V[F[:, 0]] - o, V[F[:, 1]] - o, V[F[:, 2]] - o
    w = np.einsum("ij,ij->i", v0, np.cross(v1, v2)) / 6.0
    c = (v0 + v1 + v2) / 4.0
    return o + (w[:, None] * c).sum(0) / w.sum()


def _edge_keys(F: np.ndarray, nv: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Directed edges (3F, 2) of the faces and their undirected int64 keys."""
    e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]).astype(np.int64)
    lo, hi = np.minimum(e[:, 0], e[:, 1]), np.maximum(e[:, 0], e[:, 1])
    return e, lo * nv + hi, e[:, 0] * nv + e[:, 1]


def boundary_loops(F: np.ndarray, nv: int) -> list[np.ndarray]:
    """Boundary loops as vertex index arrays, in the direction the faces traverse them.

    A boundary edge is one that a single face uses; the loop follows that face's direction
    (a->b), so the face closing the hole must use b->a.  Non-manifold junctions are walked
    greedily; a walk that comes back to a vertex it already passed (a boundary pinched at
    one vertex, a figure eight) is split there into simple loops, so that each loop visits a
    vertex once (a fan over a loop that visits a vertex twice would put that vertex's spoke
    in four faces: a non-manifold edge); open chains (a broken boundary) are returned as they
    are.
    """
    if len(F) == 0:
        return []
    e, und, _ = _edge_keys(F, nv)
    _, inv, counts = np.unique(und, return_inverse=True, return_counts=True)
    b = e[counts[inv.reshape(-1)] == 1]
    nxt: dict[int, list[int]] = {}
    for a, c in b.tolist():
        nxt.setdefault(a, []).append(c)
    loops = []
    while nxt:
        start = next(iter(nxt))
        loop = [start]
        where = {start: 0}
        cur = start
        while True:
            outs = nxt.get(cur)
            if not outs:
                break
            nb = outs.pop()
            if not outs:
                del nxt[cur]
            if nb == start:
                break
            if nb in where:  # a pinch: the part since nb's last visit is a loop of its own
                k = where[nb]
                loops.append(np.asarray(loop[k:], np.int64))
                for x in loop[k + 1 :]:
                    del where[x]
                del loop[k + 1 :]
                cur = nb
                continue
            where[nb] = len(loop)
            loop.append(nb)
            cur = nb
        loops.append(np.asarray(loop, np.int64))
    return loops


def components(F: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """Connected-component label per vertex over the edges of ``F`` among ``keep`` vertices.

    Returns (V,) int labels, -1 where not kept; labels ordered by decreasing size.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    nv = len(keep)
    e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    e = e[keep[e[:, 0]] & keep[e[:, 1]]]
    A = coo_matrix((np.ones(len(e), np.int8), (e[:, 0], e[:, 1])), shape=(nv, nv))
    _, lab = connected_components(A, directed=False)
    lab = np.where(keep, lab, -1)
    ids, counts = np.unique(lab[keep], return_counts=True)
    order = ids[np.argsort(-counts, kind="stable")]
    remap = np.full(lab.max() + 2 if len(lab) else 1, -1, np.int64)
    remap[order] = np.arange(len(order))
    return np.where(keep, remap[np.maximum(lab, 0)], -1)


def submesh(V: np.ndarray, F: np.ndarray, vmask: np.ndarray):
    """Faces with all three vertices in ``vmask``, reindexed: ``(V', F', old index of V')``."""
    fsel = vmask[F].all(1)
    Fs = F[fsel]
    used = np.unique(Fs)
    remap = np.full(len(V), -1, np.int64)
    remap[used] = np.arange(len(used))
    return V[used], remap[Fs], used


def cut_above(V: np.ndarray, F: np.ndarray, h: np.ndarray, level: float):
    """The part of the mesh with height ``h >= level``; triangles crossing it are split.

    Returns ``(V', F', h')``; new vertices lie on the cut (h' == level), shared by the two
    triangles of each cut edge so the mesh stays connected, and the faces keep their
    orientation.
    """
    h = np.asarray(h, np.float64)
    span = max(float(np.ptp(h)) if len(h) else 1.0, 1e-12)
    near = np.abs(h - level) < 1e-9 * span
    if near.any():  # nothing exactly on the cut: no zero-length pieces
        level = level - 2e-9 * span
    above = h >= level
    na = above[F].sum(1)
    keep = F[na == 3]
    cross = F[(na == 1) | (na == 2)]
    if len(cross) == 0:
        Vn, Fn, used = submesh(V, keep, above) if len(keep) else (V[:0], keep, None)
        return (Vn, Fn, h[used]) if used is not None else (Vn, Fn, h[:0])
    ab = above[cross]
    # rotate each crossing triangle so that its odd vertex (alone on its side) comes first
    odd = np.where(ab.sum(1) == 1, np.argmax(ab, 1), np.argmin(ab, 1))
    idx = (odd[:, None] + np.arange(3)[None, :]) % 3
    tri = np.take_along_axis(cross, idx, 1)
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    nv = len(V)
    ekeys = np.concatenate(
        [np.minimum(a, b) * nv + np.maximum(a, b), np.minimum(c, a) * nv + np.maximum(c, a)]
    ).astype(np.int64)
    uk, inv = np.unique(ekeys, return_inverse=True)
    i, j = uk // nv, uk % nv
    t = (level - h[i]) / (h[j] - h[i])
    P = V[i] + t[:, None] * (V[j] - V[i])
    new = nv + inv.reshape(-1)
    pab, pca = new[: len(a)], new[len(a) :]
    a_up = above[a]
    t1 = np.stack([a, pab, pca], 1)[a_up]
    q = ~a_up
    t2 = np.stack([pab, b, c], 1)[q]
    t3 = np.stack([pab, c, pca], 1)[q]
    Vall = np.concatenate([V, P])
    hall = np.concatenate([h, np.full(len(P), level)])
    Fall = np.concatenate([keep, t1, t2, t3]).astype(np.int64)
    vmask = np.concatenate([above, np.ones(len(P), bool)])
    Vn, Fn, used = submesh(Vall, Fall, vmask)
    return Vn, Fn, hall[used]


def smoothing_iterations(V: np.ndarray, F: np.ndarray, length: float, cap: int = 50) -> int:
    """Taubin iterations that smooth over about ``length``: (length / median edge)^2.

    Diffusion spreads over sqrt(iterations) edges, so a fine mesh gets more iterations than
    a coarse one and a coarse mesh (edges longer than ``length``) is left as it is.
    """
    if length <= 0 or len(F) == 0:
        return 0
    e = np.linalg.norm(V[F[:, 1]] - V[F[:, 0]], axis=1)
    edge = float(np.median(e))
    if not edge > 0:
        return 0
    return int(min(cap, round((length / edge) ** 2)))


def taubin_smooth(V: np.ndarray, F: np.ndarray, iterations: int) -> np.ndarray:
    """Taubin's lambda|mu smoothing (open3d ``filter_smooth_taubin``, lambda 0.5, mu -0.53).

    Removes high-frequency roughness (which inflates the area) without the shrinkage of
    Laplacian smoothing.
    """
    o3d = import_open3d()
    m = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(V), o3d.utility.Vector3iVector(F.astype(np.int32))
    )
    m = m.filter_smooth_taubin(number_of_iterations=int(iterations))
    return np.asarray(m.vertices, np.float64)


def plane_frame(n: np.ndarray, x_hint: np.ndarray | None = None) -> np.ndarray:
    """(3, 3) rows e_x, e_y, e_z with e_z = n (unit) and e_x along ``x_hint`` in the plane."""
    n = n / np.linalg.norm(n)
    if x_hint is None:
        x_hint = np.eye(3)[int(np.argmin(np.abs(n)))]
    ex = x_hint - (x_hint @ n) * n
    if np.linalg.norm(ex) < 1e-9:
        ex = np.eye(3)[int(np.argmin(np.abs(n)))] - n * n[int(np.argmin(np.abs(n)))]
    ex /= np.linalg.norm(ex)
    return np.stack([ex, np.cross(n, ex), n])


def signed_area(xy: np.ndarray) -> float:
    """Signed area of a 2-D polygon (N, 2) (positive counter-clockwise)."""
    x, y = xy[:, 0], xy[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def min_area_rect(xy: np.ndarray) -> tuple[float, float, np.ndarray]:
    """Minimum-area rectangle of 2-D points: ``(long side, short side, unit long axis (2,))``."""
    import cv2

    c = xy.mean(0)
    (_, _), (w, h), ang = cv2.minAreaRect(np.ascontiguousarray(xy - c, np.float32))
    t = np.radians(ang)
    ax = np.array([np.cos(t), np.sin(t)])
    if w >= h:
        return float(w), float(h), ax
    return float(h), float(w), np.array([-ax[1], ax[0]])


def closure_topology(F: np.ndarray, nv: int) -> dict:
    """The edge counts of a closed object's mesh as ``measurements.json`` names them:
    ``boundary_edges``, ``nonmanifold_edges`` and ``inconsistent_edges`` (directed edges used
    by more than one face), from :func:`tasks.core.mesh_topology.topology`."""
    t = topology(F, nv)
    return {
        "boundary_edges": t["boundary_edges"],
        "nonmanifold_edges": t["non_manifold_edges"],
        "inconsistent_edges": t["repeated_directed_edges"],
    }
