"""Segmentation of the scene mesh (``measure``): plane candidates by sequential RANSAC (open3d
``segment_plane``), each kept as a support plane, a bounding plane or rejected as an object's
face, then the objects as the connected parts standing on a kept plane (the method:
:mod:`tasks.analysis.measure`).  Distances are in model units; ``dist`` is a plane's inlier
distance.
"""

from __future__ import annotations

import logging

import numpy as np

from pipeline.artifacts import Progress
from tasks.analysis.meshops import components, face_normals_areas, plane_frame
from tasks.core.o3d import import_open3d

log = logging.getLogger(__name__)

# A plane is its connected inlier patches of at least this share of its largest patch
PATCH_MIN_SHARE = 0.1
# A part touches a plane where its vertices come within this many inlier distances of it
TOUCH_DISTS = 3.0
# Cell side of a plane's occupancy grids (its outline, the footprints on it), inlier distances
CELL_DISTS = 2.0
# ... and of the coarser grid that finds parts under a plane (a table's legs)
UNDER_CELL_DISTS = 4.0
# Grids of more cells than this are not drawn (a plane far larger than its inlier distance)
MAX_GRID_CELLS = 5e7
# Standing on a plane: at most this share of the part's vertices more than one inlier
# distance behind it ...
MAX_BEHIND_SHARE = 0.01
# ... at least this share of them inside the plane's outline (also: "under a plane") ...
MIN_WITHIN_SHARE = 0.5
# ... and a top: faces whose normal is within 60 degrees of the plane's (cosine above this)
TOP_COS = 0.5
# ... making up at least this share of the part's area
MIN_TOP_SHARE = 0.03
# Robust spread: the median absolute deviation times this is a normal distribution's sigma
MAD_TO_SIGMA = 1.4826


def _fit_plane(P: np.ndarray) -> tuple[np.ndarray, float]:
    c = P.mean(0)
    _, _, vt = np.linalg.svd(P - c, full_matrices=False)
    n = vt[2]
    return n, -float(n @ c)


def _footprint_cells(xy: np.ndarray, lo: np.ndarray, cell: float, shape) -> np.ndarray:
    ij = np.floor((xy - lo) / cell).astype(np.int64)
    ok = (ij >= 0).all(1) & (ij[:, 0] < shape[0]) & (ij[:, 1] < shape[1])
    m = np.zeros(shape, bool)
    m[ij[ok, 0], ij[ok, 1]] = True
    return m


def _hull_mask(xy: np.ndarray, lo: np.ndarray, cell: float, shape) -> np.ndarray:
    import cv2

    m = np.zeros(shape, np.uint8)
    ij = np.floor((xy - lo) / cell).astype(np.int32)
    if len(ij) >= 3:
        hull = cv2.convexHull(ij[:, ::-1].reshape(-1, 1, 2))  # cv2 points are (col, row)
        cv2.fillConvexPoly(m, hull, 1)
    return m.astype(bool)


def _in_mask(xy: np.ndarray, lo: np.ndarray, cell: float, mask: np.ndarray) -> np.ndarray:
    """Per 2-D point: True when it falls in a True cell of ``mask`` (outside: False)."""
    ij = np.floor((xy - lo) / cell).astype(np.int64)
    ok = (ij >= 0).all(1) & (ij[:, 0] < mask.shape[0]) & (ij[:, 1] < mask.shape[1])
    out = np.zeros(len(ij), bool)
    out[ok] = mask[ij[ok, 0], ij[ok, 1]]
    return out


def touching(F: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per vertex of set ``a``: True when a mesh edge joins it to a vertex of set ``b``."""
    e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    hit = (a[e[:, 0]] & b[e[:, 1]]) | (a[e[:, 1]] & b[e[:, 0]])
    out = np.zeros(len(a), bool)
    out[e[hit].ravel()] = True
    return out & a


def _rests_on(F, m, sd, inliers, dist) -> int:
    """How a part ``m`` meets a plane: its edges to the inliers, or 1 when it merely ends
    within ``TOUCH_DISTS`` inlier distances of the plane (meshes that are not connected
    there: BPA, trimmed)."""
    t = int(touching(F, m, inliers).sum())
    if t:
        return t
    near = np.abs(sd[m]) <= TOUCH_DISTS * dist
    return int(near.sum() > 0)


def _ransac_candidate(o3d, V, F, pool, dist, iterations: int, min_inliers: int, vn):
    """One plane of sequential RANSAC on the ``pool`` vertices, refitted by least squares
    to its band and reduced to its larger connected patches.

    Returns ``(n, d, sd, inliers)`` with ``n`` turned towards the side its surface faces
    (``vn``: area-weighted vertex normals) and ``sd`` the vertices' signed distances, or
    None when RANSAC finds fewer than ``min_inliers``.
    """
    idx = np.flatnonzero(pool)
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(V[idx]))
    _, inl = pc.segment_plane(dist, 3, iterations)
    inl = idx[np.asarray(inl, np.int64)]
    if len(inl) < min_inliers:
        return None
    n, d = _fit_plane(V[inl])
    sd = V @ n + d
    band = pool & (np.abs(sd) <= dist)
    n, d = _fit_plane(V[band])
    sd = V @ n + d
    inliers = np.abs(sd) <= dist
    # the plane is its connected patches of some size, not every coplanar scrap
    ilab = components(F, inliers)
    if ilab.max() >= 0:
        sizes = np.bincount(ilab[inliers])
        inliers &= np.isin(ilab, np.flatnonzero(sizes >= PATCH_MIN_SHARE * sizes.max()))
    if vn[inliers].sum(0) @ n < 0:
        n, d, sd = -n, -d, -sd
    return n, d, sd, inliers


def _standing_parts(V, F, fn, fa, n, sd, inliers, dist: float, min_obj: int):
    """The parts of the mesh standing on a plane (only this plane's inliers removed) and the
    plane's areas: ``(part labels, free area, footprint area)``.

    A part stands on the plane when it touches it, lies in front of it (at most
    ``MAX_BEHIND_SHARE`` behind), mostly within its outline and has a top; the free area is
    that of the plane's inlier cells outside the parts' footprints (NaN: grid too large).
    """
    rest = ~inliers
    lab = components(F, rest)
    touch = touching(F, rest, inliers) | (rest & (np.abs(sd) <= TOUCH_DISTS * dist))
    frame = plane_frame(n)
    xy = V @ frame[:2].T
    lo = xy[inliers].min(0)
    cell = CELL_DISTS * dist
    ext = xy[inliers].max(0) - lo
    shape = (int(ext[0] / cell) + 2, int(ext[1] / cell) + 2)
    if not shape[0] * shape[1] < MAX_GRID_CELLS:
        return [], float("nan"), float("nan")
    on_plane = []
    foot = np.zeros(shape, bool)
    hull = _hull_mask(xy[inliers], lo, cell, shape)
    for c in np.unique(lab[touch]):
        m = lab == c
        if m.sum() < min_obj:
            continue
        below = (sd[m] < -dist).mean()
        # what stands on a plane is above it and within its outline (not a sheet that
        # merely meets it, like a floor meeting a box's side)
        within = _in_mask(xy[m], lo, cell, hull).mean() >= MIN_WITHIN_SHARE
        # ... and has a top (a floor met by a wall's plane is all edge-on to it)
        fm = m[F].all(1)
        up_area = fa[fm][fn[fm] @ n > TOP_COS].sum()
        has_top = up_area >= MIN_TOP_SHARE * max(fa[fm].sum(), 1e-300)
        if np.median(sd[m]) > 0 and below <= MAX_BEHIND_SHARE and within and has_top:
            on_plane.append(int(c))
            foot |= _hull_mask(xy[m], lo, cell, shape)
    occ = _footprint_cells(xy[inliers], lo, cell, shape)
    free = float((occ & ~foot).sum()) * cell**2
    footprint = float(foot.sum()) * cell**2
    return on_plane, free, footprint


def find_planes(V: np.ndarray, F: np.ndarray, p, progress: Progress = None) -> list[dict]:
    """Sequential RANSAC plane candidates, each classified as support, bounding or rejected.

    Returns a list of dicts: ``normal`` (unit, towards the side the surface faces), ``d``
    (plane ``n . x + d = 0``), ``inliers`` (bool (V,)), ``sigma`` (robust inlier spread),
    ``kind`` ("support" | "bounding" | "object face"), ``front_share``, ``free_area``,
    ``footprint_area``.
    """
    o3d = import_open3d()
    nvert = len(V)
    diag = float(np.linalg.norm(V.max(0) - V.min(0)))
    dist = float(p["plane_dist"]) if p["plane_dist"] is not None else p["plane_dist_rel"] * diag
    fn, fa = face_normals_areas(V, F)
    vn = np.zeros_like(V)
    for k in range(3):
        np.add.at(vn, F[:, k], fn * fa[:, None])
    min_inliers = max(3, int(p["min_plane_share"] * nvert))
    o3d.utility.random.seed(int(p["seed"]))
    pool = np.ones(nvert, bool)
    min_obj = max(10, int(p["min_object_share"] * nvert))
    planes = []
    for _ in range(int(p["max_planes"])):
        if pool.sum() < min_inliers:
            break
        cand = _ransac_candidate(
            o3d, V, F, pool, dist, int(p["ransac_iterations"]), min_inliers, vn
        )
        if cand is None:
            break
        n, d, sd, inliers = cand
        pool &= ~inliers
        if inliers.sum() < min_inliers:
            continue
        res = sd[inliers]
        sigma = MAD_TO_SIGMA * float(np.median(np.abs(res - np.median(res))))
        rest = ~inliers
        front = float((sd[rest] > 0).mean()) if rest.any() else 1.0
        on_plane, free, footprint = _standing_parts(V, F, fn, fa, n, sd, inliers, dist, min_obj)
        support = bool(on_plane) and free >= float(p["support_area_ratio"]) * footprint
        bounding = front >= float(p["bounding_share"])
        kind = "support" if support else "bounding" if bounding else "object face"
        planes.append(
            {
                "normal": n,
                "d": float(d),
                "inliers": inliers,
                "sigma": sigma,
                "dist": dist,
                "kind": kind,
                "front_share": front,
                "free_area": free,
                "footprint_area": footprint,
                "n_inliers": int(inliers.sum()),
                "n_standing": len(on_plane),
            }
        )
        log.info(
            "measure: plane %d: %d inliers (%.1f %%), %s (front %.2f, free %.3g, footprint %.3g)",
            len(planes) - 1,
            int(inliers.sum()),
            100.0 * inliers.mean(),
            kind,
            front,
            free,
            footprint,
        )
        if progress is not None:
            progress(f"plane {len(planes)}: {kind}")
    return planes


def _under_a_plane(V, m, planes, kept, support) -> bool:
    """True when most of the part ``m`` lies behind a kept plane, under its inliers (a leg)."""
    for k in kept:
        if k == support:
            continue
        pl = planes[k]
        sd = V[m] @ pl["normal"] + pl["d"]
        if np.median(sd) >= 0:
            continue
        frame = plane_frame(pl["normal"])
        xy_in = V[pl["inliers"]] @ frame[:2].T
        cell = UNDER_CELL_DISTS * pl["dist"]
        lo = xy_in.min(0)
        ext = xy_in.max(0) - lo
        shape = (int(ext[0] / cell) + 2, int(ext[1] / cell) + 2)
        if shape[0] * shape[1] > MAX_GRID_CELLS:
            continue
        occ = _hull_mask(xy_in, lo, cell, shape)
        if _in_mask(V[m] @ frame[:2].T, lo, cell, occ).mean() >= MIN_WITHIN_SHARE:
            return True
    return False


def segment(V: np.ndarray, F: np.ndarray, planes: list[dict], p) -> tuple[np.ndarray, list]:
    """Objects: vertex labels (V,) (-1 none) and per object ``{"support": plane index | None}``.

    ``planes`` as returned by :func:`find_planes`; only "support" and "bounding" planes are
    removed from the mesh.
    """
    kept = [k for k, pl in enumerate(planes) if pl["kind"] in ("support", "bounding")]
    removed = np.zeros(len(V), bool)
    for k in kept:
        removed |= planes[k]["inliers"]
    lab = components(F, ~removed)
    min_obj = max(10, int(p["min_object_share"] * len(V)))
    labels = np.full(len(V), -1, np.int64)
    objects = []
    ids = np.unique(lab[lab >= 0])
    for c in ids:
        m = lab == c
        if m.sum() < min_obj:
            continue
        info = {"support": None, "n_vertices": int(m.sum())}
        if kept:
            best, best_touch, behind = None, 0, False
            for k in kept:
                pl = planes[k]
                sd_all = V @ pl["normal"] + pl["d"]
                t = _rests_on(F, m, sd_all, pl["inliers"], pl["dist"])
                if not t:
                    continue
                if np.median(sd_all[m]) <= 0:
                    behind = True
                    continue
                if t > best_touch:  # a support or a bounding plane (a floor) carries it
                    best, best_touch = k, t
            if best is None or behind or _under_a_plane(V, m, planes, kept, best):
                continue  # structure (under a table) or floating: not an object on a plane
            info["support"] = best
        labels[m] = len(objects)
        objects.append(info)
    return labels, objects
