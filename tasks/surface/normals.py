"""Normals of a point cloud for meshing: estimated where missing, oriented towards the
cameras that saw each point (see the mesh stage's docstring, :mod:`tasks.surface.mesh`).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from pipeline.artifacts import InputError, Progress
from tasks.core.artifacts import PointCloud, SparseModel
from tasks.core.geometry import camera_center, project
from tasks.core.o3d import import_open3d


def orient_normals(
    points: np.ndarray,
    normals: np.ndarray,
    cam_centres: np.ndarray | None = None,
    vis_offsets: np.ndarray | None = None,
    vis_views: np.ndarray | None = None,
    cameras: Sequence | None = None,
) -> tuple[np.ndarray, int]:
    """Flip (P, 3) normals to face the cameras that saw each point; returns (normals, flipped).

    ``cam_centres``: (N, 3) camera centres (model frame, NaN for unregistered views) indexed by
    ``vis_views``; a point is oriented by the sign of ``sum_v n . (c_v - x) / |c_v - x|`` over
    its views.  Points without (usable) visibility use ``cameras`` =
    ``[(K, cam_from_world, width, height)]``: the nearest camera they project into (in front).
    Points that no camera sees keep their normal.
    """
    P = np.asarray(points, np.float64).reshape(-1, 3)
    N = np.array(normals, np.float64).reshape(-1, 3)
    score = np.zeros(len(P))
    if cam_centres is not None and vis_offsets is not None and vis_views is not None:
        off = np.asarray(vis_offsets, np.int64)
        views = np.asarray(vis_views, np.int64)
        C = np.asarray(cam_centres, np.float64).reshape(-1, 3)
        if len(off) == len(P) + 1 and len(views) and views.max() < len(C):
            owner = np.repeat(np.arange(len(P)), np.diff(off))
            ok = views >= 0
            owner, views = owner[ok], views[ok]
            d = C[views] - P[owner]
            good = np.isfinite(d).all(1)
            d, owner = d[good], owner[good]
            d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-300)
            score = np.bincount(owner, np.einsum("ij,ij->i", N[owner], d), len(P))
    rest = np.flatnonzero(score == 0)
    if len(rest) and cameras:
        # without occlusion tests every camera "sees" both sides of an object: use the
        # nearest camera the point projects into
        s2 = np.zeros(len(rest))
        best = np.full(len(rest), np.inf)
        X = P[rest]
        for K, pose, w, h in cameras:
            pose = np.asarray(pose, np.float64)
            if not np.isfinite(pose).all():
                continue
            uv, z = project(K, pose, X)
            u, v = uv[:, 0], uv[:, 1]
            inside = (z > 0) & (u >= -0.5) & (u < w - 0.5) & (v >= -0.5) & (v < h - 0.5)
            d = camera_center(pose) - X
            dist = np.linalg.norm(d, axis=1)
            nearer = inside & (dist < best)
            best[nearer] = dist[nearer]
            s2[nearer] = np.einsum("ij,ij->i", N[rest][nearer], d[nearer])
        score[rest] = s2
    flip = score < 0
    N[flip] *= -1.0
    return N, int(flip.sum())


def _cloud_cameras(model: SparseModel | None):
    if model is None:
        return None, None
    reg = np.asarray(model.registered, bool)
    poses = np.asarray(model.cam_from_world, np.float64)
    centres = np.full((len(model.names), 3), np.nan)
    cams = []
    for i in np.flatnonzero(reg):
        centres[i] = camera_center(poses[i])
        cams.append((model.K[i], poses[i], int(model.width[i]), int(model.height[i])))
    return centres, cams


def oriented_normals(
    cloud: PointCloud,
    model: SparseModel | None,
    mode: str,
    knn: int,
    progress: Progress = None,
) -> tuple[np.ndarray, list[str]]:
    """(P, 3) unit normals of ``cloud`` oriented towards its cameras, and notes."""
    if mode not in ("auto", "visibility", "keep"):
        raise InputError(f"mesh.orient_normals={mode!r}: use auto, visibility or keep")
    P = np.asarray(cloud.points_xyz, np.float64).reshape(-1, 3)
    N = np.asarray(cloud.normals, np.float64).reshape(-1, 3)
    notes = []
    lengths = np.linalg.norm(N, axis=1) if len(N) == len(P) else np.zeros(len(P))
    missing = ~(lengths > 0.5)
    if missing.any():
        o3d = import_open3d()
        if progress:
            progress(f"estimating {int(missing.sum())} missing normals")
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P))
        pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(int(knn)))
        est = np.asarray(pcd.normals, np.float64)
        N = np.where(missing[:, None], est, N if len(N) == len(P) else est)
        notes.append(f"normals estimated for {int(missing.sum())} points ({knn} neighbours)")
        if mode == "keep":
            mode = "auto"  # estimated normals have no sign: they must be oriented
    N = N / np.maximum(np.linalg.norm(N, axis=1, keepdims=True), 1e-300)
    if mode == "keep":
        return N, notes
    centres, cams = _cloud_cameras(model)
    if centres is None:
        if mode == "visibility":
            raise InputError("mesh.orient_normals=visibility needs the SfM cameras (sfm=...)")
        if missing.any():
            o3d = import_open3d()
            pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P))
            pcd.normals = o3d.utility.Vector3dVector(N)
            pcd.orient_normals_consistent_tangent_plane(int(knn))
            N = np.asarray(pcd.normals, np.float64)
            notes.append("no cameras: normals oriented by tangent-plane propagation")
        return N, notes
    N, flipped = orient_normals(P, N, centres, cloud.vis_offsets, cloud.vis_views, cams)
    notes.append(f"normals oriented towards the cameras ({flipped} flipped)")
    return N, notes
