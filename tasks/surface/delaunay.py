"""Per-view 2.5D Delaunay meshes (``mesh=delaunay``) merged by ownership: a triangle stays
only in the view that samples its surface most finely (the method: :mod:`tasks.surface.mesh`).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from pipeline.artifacts import InputError, Progress
from tasks.core.artifacts import DepthMap, TriangleMesh
from tasks.core.geometry import backproject, camera_center, project
from tasks.surface.clean import finish_mesh, reference_from_cloud, roi_keep
from tasks.surface.meshops import MESH_GREY, compact, face_normals, keep_vertices, vertex_normals


def view_triangles(dm: DepthMap, params) -> dict:
    """One depth map's 2.5D Delaunay triangles (before merging).

    Returns ``{"vertices" (n, 3) model frame, "faces" (m, 3) (CCW seen from the camera),
    "centroids" (m, 3), "normals" (m, 3) unit, "quality" (m,) footprint z / f / cos(angle)}``.
    """
    from scipy.spatial import Delaunay

    depth = np.asarray(dm.depth_z_m, np.float64)
    K = np.asarray(dm.K, np.float64)
    pose = np.asarray(dm.cam_from_world, np.float64)
    empty = {
        "vertices": np.zeros((0, 3)),
        "faces": np.zeros((0, 3), np.int64),
        "centroids": np.zeros((0, 3)),
        "normals": np.zeros((0, 3)),
        "quality": np.zeros(0),
    }
    if depth.ndim != 2 or depth.size == 0 or not np.isfinite(pose).all():
        return empty
    s = max(1, int(params["stride_px"]))
    vv, uu = np.mgrid[0 : depth.shape[0] : s, 0 : depth.shape[1] : s]
    z = depth[vv, uu]
    ok = np.isfinite(z) & (z > 0)
    conf = np.asarray(dm.confidence)
    if float(params["min_confidence"]) > 0 and conf.shape == depth.shape:
        ok &= conf[vv, uu] >= float(params["min_confidence"])
    uv = np.stack([uu[ok], vv[ok]], 1).astype(np.float64)
    z = z[ok]
    if len(uv) < 3:
        return empty
    try:
        tri = Delaunay(uv).simplices.astype(np.int64)
    except Exception:  # scipy.spatial.QhullError: collinear samples
        return empty
    X = backproject(K, pose, uv, z)
    # image-space edge lengths (bridging holes) and relative depth jumps (discontinuities)
    e = uv[tri[:, [1, 2, 0]]] - uv[tri]
    longest = np.linalg.norm(e, axis=2).max(1)
    zt = z[tri]
    jump = (zt.max(1) - zt.min(1)) / zt.mean(1)
    keep = (longest <= float(params["max_edge_strides"]) * s) & (
        jump <= float(params["max_depth_jump"])
    )
    tri = tri[keep]
    fn = face_normals(X, tri)
    area2 = np.linalg.norm(fn, axis=1)
    cent = X[tri].mean(1)
    to_cam = camera_center(pose) - cent
    dist = np.linalg.norm(to_cam, axis=1)
    good = area2 > 0
    n = fn / np.maximum(area2, 1e-300)[:, None]
    cosang = np.einsum("ij,ij->i", n, to_cam) / np.maximum(dist, 1e-300)
    flip = cosang < 0  # wind every face counter-clockwise seen from this camera
    tri[flip] = tri[flip][:, [0, 2, 1]]
    n[flip] *= -1
    cosang = np.abs(cosang)
    good &= cosang >= np.cos(np.radians(float(params["max_angle_deg"])))
    tri, n, cent, cosang = tri[good], n[good], cent[good], cosang[good]
    zc = project(K, pose, cent)[1]
    quality = zc / (0.5 * (K[0, 0] + K[1, 1])) / np.maximum(cosang, 1e-6)
    return {"vertices": X, "faces": tri, "centroids": cent, "normals": n, "quality": quality}


def _sees(dm: DepthMap, X: np.ndarray, n: np.ndarray, params):
    """For (m, 3) points with normals: does ``dm`` see them (its depth agrees), and its quality."""
    depth = np.asarray(dm.depth_z_m, np.float64)
    K = np.asarray(dm.K, np.float64)
    pose = np.asarray(dm.cam_from_world, np.float64)
    uv, z = project(K, pose, X)
    u, v = uv[:, 0], uv[:, 1]
    h, w = depth.shape
    ui, vi = np.rint(u), np.rint(v)
    ok = (z > 0) & (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h)
    ui = np.where(ok, ui, 0).astype(np.int64)
    vi = np.where(ok, vi, 0).astype(np.int64)
    d = depth[vi, ui]
    with np.errstate(invalid="ignore"):
        ok &= np.abs(d - z) <= float(params["agree_rel_depth"]) * z
    to_cam = camera_center(pose) - X
    cosang = np.einsum("ij,ij->i", n, to_cam) / np.maximum(np.linalg.norm(to_cam, axis=1), 1e-300)
    ok &= cosang >= np.cos(np.radians(float(params["max_angle_deg"])))
    quality = z / (0.5 * (K[0, 0] + K[1, 1])) / np.maximum(cosang, 1e-6)
    return ok, quality


def delaunay_mesh(
    depth_maps: Sequence[DepthMap],
    colours: Sequence[tuple | None],
    params,
    roi=None,
    progress: Progress = None,
) -> TriangleMesh:
    """Per-view 2.5D Delaunay meshes merged by ownership (see the module docstring).

    ``colours``: per depth map None or ``(rgb (H, W, 3) uint8, K (3, 3), cam_from_world
    (3, 4))`` of its colour image (vertices are projected into it); ``roi``: as for
    :func:`tasks.surface.poisson.poisson_mesh`; ``params``: the values of
    :data:`tasks.surface.mesh.DELAUNAY_KEYS`.
    """
    p = params
    maps = list(depth_maps)
    if not maps:
        raise InputError("mesh=delaunay: no depth maps to triangulate")
    if not any(np.isfinite(np.asarray(d.depth_z_m, np.float64)).any() for d in maps):
        raise InputError(
            f"mesh=delaunay: all {len(maps)} depth maps are empty (no finite depth): "
            "nothing to mesh"
        )
    colours = list(colours) + [None] * (len(maps) - len(colours))
    per_view = [view_triangles(dm, p) for dm in maps]
    Vs, Fs, Cs = [], [], []
    offset, dropped, raw = 0, 0, 0
    for i, tv in enumerate(per_view):
        tri = tv["faces"]
        raw += len(tri)
        if len(tri) == 0:
            continue
        own = np.ones(len(tri), bool)
        for j, other in enumerate(maps):
            if j == i:
                continue
            sees, qj = _sees(other, tv["centroids"], tv["normals"], p)
            better = sees & ((qj < tv["quality"] * (1 - 1e-9)) | ((qj <= tv["quality"]) & (j < i)))
            own &= ~better
        dropped += int((~own).sum())
        tri = tri[own]
        X = tv["vertices"]
        X, tri = compact(X, tri)[:2]
        col = None
        if colours[i] is not None:
            rgb, Kc, pc = colours[i]
            uv, _ = project(np.asarray(Kc, np.float64), np.asarray(pc, np.float64), X)
            u, v = uv[:, 0], uv[:, 1]
            h, w = rgb.shape[:2]
            ui = np.clip(np.rint(np.nan_to_num(u)), 0, w - 1).astype(np.int64)
            vi = np.clip(np.rint(np.nan_to_num(v)), 0, h - 1).astype(np.int64)
            col = np.asarray(rgb)[vi, ui]
        Vs.append(X)
        Fs.append(np.asarray(tri, np.int64) + offset)
        Cs.append(col if col is not None else np.full((len(X), 3), MESH_GREY, np.uint8))
        offset += len(X)
        if progress:
            progress(f"view {i + 1}/{len(maps)}: {len(tri)} triangles kept")
    notes = [
        f"delaunay: {raw} triangles in {len(maps)} views, {dropped} owned by a finer view",
    ]
    V = np.concatenate(Vs) if Vs else np.zeros((0, 3))
    F = np.concatenate(Fs) if Fs else np.zeros((0, 3), np.int64)
    C = np.concatenate(Cs) if Cs else np.zeros((0, 3), np.uint8)
    inside = roi_keep(V, roi, p)
    if not inside.all():
        F = keep_vertices(F, inside)
        notes.append(f"cropped {int((~inside).sum())} vertices outside the region of interest")
        V, F, C = compact(V, F, C)
    units = maps[0].units
    # every face faces its camera: the pre-cleaning vertex normals are the outward reference
    ref = reference_from_cloud(V, vertex_normals(V, F)) if len(F) else None
    return finish_mesh(V, F, C, p, notes, "delaunay", units, ref, progress)
