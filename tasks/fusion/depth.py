"""Fusion stage ``fuse=depth``: depth maps into one point cloud, and its evaluation.

Reads
    * the filtered :class:`~tasks.core.artifacts.DepthMap` of every used view (``densify``),
    * their :class:`~tasks.core.artifacts.ImageArtifact` (colours), the
      :class:`~tasks.core.artifacts.SparseModel` (lens distortion of the images) and the
      :class:`~tasks.core.artifacts.ViewSelection` (region of interest in the model frame),
    * for the evaluation: the ingest :class:`~tasks.core.artifacts.DatasetMeta` (ground-truth mesh,
      objects, known poses, region of interest) and, for the built-in scene, the renders'
      ground-truth depth.

Writes
    * ``fuse.points``: a :class:`~tasks.core.artifacts.PointCloud` (model frame) with normals,
      colours, score (number of agreeing depth maps) and visibility; export ``dense.ply``
      (binary PLY with normals and colours);
    * ``dense.metrics``: :class:`~tasks.core.artifacts.Metrics` ``dense.*`` (see
      :func:`dense_metrics`).

Fusion (hand-written numpy; ``method: numpy``): every valid depth pixel of view i becomes a
point with the normal of its depth map; it is projected into every other depth map j and
counts as agreeing with j when j's depth at that pixel is within ``max_rel_depth`` (relative)
and j's normal within ``max_normal_deg``.  Points that ``min_views`` maps (itself included)
agree on are kept, and, with ``min_share`` > 0, that at least that share of the maps that see
them agree on: the agreeing maps and those whose depth at the point's pixel lies beyond it (the
point would float in their free space), not those that see a nearer surface there (it may be
hidden from them).  A fixed ``min_views`` cannot tell a surface that many maps see from a
shared error of a few neighbouring views (a camera array's neighbours, matched against
overlapping neighbours, err alike near occluding edges): on the built-in array, all 25 views
at ``min_views=2`` kept fragments floating in front of the background that most views see
through; the share drops those and keeps what only a few views can see.  Kept points are then
merged per voxel (mean position, normal and colour); the voxel side is
``voxel_px`` times the median pixel footprint (z / f) of the points, or ``voxel_size`` in model
units when given.  ``method: colmap`` runs pycolmap's ``stereo_fusion`` (COLMAP's
StereoFusion, CPU) on the same depth and normal maps instead, written with
``pycolmap.DepthMap.from_array`` / ``NormalMap`` into a temporary COLMAP workspace, and applies
the same voxel merge.  Both drop points outside the region of interest.  A fusion of 0
points stops the run with a message saying why (no depth in the maps, none agreed on, none
in the region of interest): no later stage has anything to work on.
"""

from __future__ import annotations

import logging
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.artifacts import Progress, export_metrics
from pipeline.graph import Node, PlanError
from pipeline.taskdef import schema, task
from tasks.core.artifacts import (
    DatasetMeta,
    DepthMap,
    InputError,
    Metrics,
    PointCloud,
    SparseModel,
    ViewSelection,
)
from tasks.core.geometry import backproject_map, project
from tasks.core.image import undistort_rgb
from tasks.core.outputs import FuseOutput
from tasks.core.roi import points_in_box, roi_of
from tasks.io.ply import write_ply

log = logging.getLogger(__name__)

DEFAULT_PARAMS: dict = {
    "method": "numpy",  # numpy (our fusion) | colmap (pycolmap.stereo_fusion)
    "min_views": 2,  # depth maps (the point's own included) that must agree
    # ... and this share of the maps that see the point (agree, or hold a depth beyond it:
    # it would float in their free space); 0: min_views alone
    "min_share": 0.0,
    "max_rel_depth": 0.01,  # |z_j - z| / z for agreement
    "max_normal_deg": 30.0,  # angle between the two maps' normals for agreement
    "voxel_px": 1.0,  # voxel side in median pixel footprints (z / f) of the points
    "voxel_size": None,  # or a voxel side in model units (overrides voxel_px)
    "max_reproj_px": 2.0,  # colmap: StereoFusion max_reproj_error
    # --- evaluation (dense.metrics; ground truth in metres) -------------------------------
    "tau_m": 0.005,  # distance threshold of precision / completeness / F-score
    "eval_spacing_m": 0.0025,  # spacing of the ground-truth surface samples
    "eval_max_angle_deg": 80.0,  # a sample counts as seen within this viewing angle
    "eval_min_views": 2,  # ... by at least this many views (the reconstructable surface)
}

# the values each task reads (fuse=hybrid's schema has them too: the same MVS cloud task)
FUSE_READS = (
    "method",
    "min_views",
    "min_share",
    "max_rel_depth",
    "max_normal_deg",
    "voxel_px",
    "voxel_size",
    "max_reproj_px",
)
EVAL_READS = ("tau_m", "eval_spacing_m", "eval_max_angle_deg", "eval_min_views")


# ------------------------------------------------------------------------------------------
# Fusion
# ------------------------------------------------------------------------------------------


def _view_points(dm: DepthMap, rgb: np.ndarray | None):
    """Valid pixels of a depth map: world points, world normals, colours, footprints."""
    depth = np.asarray(dm.depth_z_m, np.float64)
    K = np.asarray(dm.K, np.float64)
    pose = np.asarray(dm.cam_from_world, np.float64)
    vv, uu = np.nonzero(np.isfinite(depth))
    X = backproject_map(depth, K, pose)[vv, uu]
    nc = np.asarray(dm.normals_cam, np.float64)
    if nc.shape[:2] == depth.shape:
        n = nc[vv, uu] @ np.ascontiguousarray(pose[:, :3])  # R^T n_cam
    else:
        n = np.zeros((len(vv), 3))
    if rgb is not None and rgb.shape[:2] == depth.shape:
        col = np.asarray(rgb)[vv, uu]
    else:
        col = np.full((len(vv), 3), 128, np.uint8)
    foot = depth[vv, uu] / (0.5 * (K[0, 0] + K[1, 1]))
    return X, n, col, foot


class VoxelMerge:
    """Points merged per voxel of side ``voxel`` as they come, view by view, in bounded memory.

    A voxel's point is the mean position, the normalised sum of normals and the mean colour of
    the points that fall in it; its score the largest of theirs; its visibility the views that
    contributed.  Voxel ``q = floor((X - lo) / voxel)`` with ``lo`` the lower corner of every
    point to come (the caller knows it: :func:`fuse_depth_maps` finds it in its first pass),
    so the result does not depend on how the points were split into calls of :meth:`add`.
    Each call is reduced to one row per voxel at once; the rows are reduced again whenever
    they pass ``max_rows``, so memory follows the number of voxels, not the number of points.
    """

    def __init__(self, lo: np.ndarray, hi: np.ndarray, voxel: float, max_rows: int = 4_000_000):
        self.lo = np.asarray(lo, np.float64)
        self.voxel = float(voxel)
        dims = np.floor((np.asarray(hi, np.float64) - self.lo) / self.voxel).astype(np.int64) + 1
        if float(np.prod(dims.astype(np.float64))) >= 2.0**62:
            raise InputError(f"fuse: voxel {voxel:g} is too small for the cloud's extent")
        self.dims = dims
        self.max_rows = int(max_rows)
        self._rows: list[tuple] = []  # (keys, count, sum xyz, sum normal, sum colour, max score)
        self._n_rows = 0
        self._pairs: list[tuple[np.ndarray, int]] = []  # (voxel keys, view) per call

    def _keys(self, points: np.ndarray) -> np.ndarray:
        q = np.floor((points - self.lo) / self.voxel).astype(np.int64)
        q = np.clip(q, 0, self.dims - 1)  # a point on the upper face stays in the last voxel
        return (q[:, 0] * self.dims[1] + q[:, 1]) * self.dims[2] + q[:, 2]

    @staticmethod
    def _reduce(keys, count, sx, sn, sc, smax):
        order = np.argsort(keys, kind="stable")
        ks = keys[order]
        starts = np.flatnonzero(np.r_[True, ks[1:] != ks[:-1]]) if len(ks) else np.zeros(0, int)
        return (
            ks[starts],
            np.add.reduceat(count[order], starts),
            np.add.reduceat(sx[order], starts, axis=0),
            np.add.reduceat(sn[order], starts, axis=0),
            np.add.reduceat(sc[order], starts, axis=0),
            np.maximum.reduceat(smax[order], starts),
        )

    def add(self, points, normals, colors, score, view: int) -> None:
        """Points (P, 3) model frame, normals (P, 3), colours (P, 3) uint8 and scores (P,) of
        one view (index ``view`` in the names the visibility refers to; -1: none)."""
        points = np.asarray(points, np.float64).reshape(-1, 3)
        if len(points) == 0:
            return
        row = self._reduce(
            self._keys(points),
            np.ones(len(points), np.int64),
            points,
            np.asarray(normals, np.float64).reshape(-1, 3),
            np.asarray(colors, np.float64).reshape(-1, 3),
            np.asarray(score, np.float32).reshape(-1),
        )
        self._rows.append(row)
        self._pairs.append((row[0], int(view)))
        self._n_rows += len(row[0])
        if self._n_rows > self.max_rows and len(self._rows) > 1:
            self._compact()

    def _compact(self) -> None:
        parts = list(zip(*self._rows))
        self._rows = [self._reduce(*(np.concatenate(p) for p in parts))]
        self._n_rows = len(self._rows[0][0])

    def result(self):
        """``(points, normals, colors, score, vis_offsets, vis_views)`` as
        :class:`~tasks.core.artifacts.PointCloud` stores them, voxels in key order."""
        if not self._rows:
            return (
                np.zeros((0, 3), np.float32),
                np.zeros((0, 3), np.float32),
                np.zeros((0, 3), np.uint8),
                np.zeros(0, np.float32),
                np.zeros(1, np.int64),
                np.zeros(0, np.int32),
            )
        if len(self._rows) > 1:
            self._compact()
        keys, counts, sx, sn, sc, smax = self._rows[0]
        self._rows = []
        m = len(keys)
        pts = sx / counts[:, None]
        nrm = sn / np.maximum(np.linalg.norm(sn, axis=1, keepdims=True), 1e-300)
        col = np.clip(np.rint(sc / counts[:, None]), 0, 255).astype(np.uint8)
        nviews = max(v for _, v in self._pairs) + 2
        pair_key = np.concatenate(
            [np.searchsorted(keys, k).astype(np.int64) * nviews + (v + 1) for k, v in self._pairs]
        )
        self._pairs = []
        pair_key.sort()
        pair_key = pair_key[np.r_[True, pair_key[1:] != pair_key[:-1]]]
        pair_voxel, pair_view = pair_key // nviews, pair_key % nviews - 1
        offsets = np.searchsorted(pair_voxel, np.arange(m + 1)).astype(np.int64)
        return (
            pts.astype(np.float32),
            nrm.astype(np.float32),
            col,
            smax.astype(np.float32),
            offsets,
            pair_view.astype(np.int32),
        )


def voxel_merge(
    points: np.ndarray,
    normals: np.ndarray,
    colors: np.ndarray,
    score: np.ndarray,
    view: np.ndarray,
    voxel: float,
):
    """Merge points per voxel of side ``voxel`` (:class:`VoxelMerge` over the points' own box;
    ``view``: (P,) view index of each point, -1 for none).

    Returns ``(points, normals, colors, score, vis_offsets, vis_views)``.
    """
    points = np.asarray(points, np.float64).reshape(-1, 3)
    if len(points) == 0:
        return VoxelMerge(np.zeros(3), np.zeros(3), 1.0).result()
    merge = VoxelMerge(points.min(axis=0), points.max(axis=0), voxel)
    view = np.asarray(view, np.int64).reshape(-1)
    for v in np.unique(view):
        sel = view == v
        merge.add(points[sel], normals[sel], colors[sel], score[sel], int(v))
    return merge.result()


def _voxel_side(p, footprints: np.ndarray) -> float:
    """``voxel_size``, or ``voxel_px`` times the median footprint (z / f) of the points."""
    if p["voxel_size"] is not None:
        voxel = float(p["voxel_size"])
    elif len(footprints):
        voxel = float(p["voxel_px"]) * float(np.median(footprints))
    else:
        voxel = 1.0
    if not voxel > 0:
        raise InputError(f"fuse: voxel size {voxel} must be > 0")
    return voxel


def fuse_depth_maps(
    depth_maps: Sequence[DepthMap],
    colours: Sequence[np.ndarray | None],
    params: dict,
    roi=None,
    view_index: Sequence[int] | None = None,
    progress: Progress = None,
) -> PointCloud:
    """Our numpy fusion (see the module docstring).

    ``params``: ``min_views``, ``max_rel_depth``, ``max_normal_deg`` and ``voxel_size`` (None:
    ``voxel_px`` is read instead), as the schema's values; ``colours``: per depth map an
    (H, W, 3) uint8 image on the depth map's grid (or None); ``roi``: None or
    ``(roi_from_model (3, 4), lo, hi)``; ``view_index``: the index of each depth map's view in
    the names the cloud's visibility refers to (default 0..n-1).

    Two passes over the views, so that memory stays near the size of the maps themselves
    plus the merged cloud (not every pixel's point at once): the first projects each view's
    points into the other maps and keeps, per view, which points passed (a bit and a count
    per pixel), with their footprints and bounding box; the second lifts each view's points
    again and merges the kept ones into voxels as it goes (:class:`VoxelMerge`).
    """
    p = params
    n = len(depth_maps)
    if n < 1:
        raise InputError("fuse: no depth maps")
    view_index = list(range(n)) if view_index is None else list(view_index)
    rel_tol = float(p["max_rel_depth"])
    cos_max = np.cos(np.radians(float(p["max_normal_deg"])))
    min_views = int(p["min_views"])
    min_share = float(p["min_share"])
    if not 0.0 <= min_share <= 1.0:
        raise InputError(f"fuse.min_share={min_share}: a share of the seeing maps, in [0, 1]")
    # the maps as stored (float32): gathered values are promoted exactly where they are used
    cams = [
        (
            np.asarray(dm.K, np.float64),
            np.asarray(dm.cam_from_world, np.float64),
            np.asarray(dm.depth_z_m),
            np.asarray(dm.normals_cam),
        )
        for dm in depth_maps
    ]
    axes = [c[1][2, :3] for c in cams]
    kept: list[tuple[np.ndarray, np.ndarray]] = []  # per view: (selected, count of selected)
    footprints: list[np.ndarray] = []
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for i, dm in enumerate(depth_maps):
        X_all, nrm_all, _, foot = _view_points(dm, None)
        # only what the region of interest keeps is worth projecting into the other maps
        inside = points_in_box(X_all, *roi) if roi is not None else np.ones(len(X_all), bool)
        X, nrm = X_all[inside], nrm_all[inside]
        has_normals = bool(np.any(nrm))
        count = np.ones(len(X), np.int32)
        seeing = np.ones(len(X), np.int32)
        for j, (K, pose, D, N) in enumerate(cams):
            if j == i or len(X) == 0:
                continue
            if float(axes[i] @ axes[j]) < 0.0:  # opposite viewing directions share nothing
                continue
            uv, z = project(K, pose, X)
            h, w = D.shape
            ui, vi = np.rint(uv[:, 0]), np.rint(uv[:, 1])
            ok = (z > 0) & (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h)
            ui = np.where(ok, ui, 0).astype(np.int64)
            vi = np.where(ok, vi, 0).astype(np.int64)
            d = D[vi, ui].astype(np.float64)
            with np.errstate(invalid="ignore"):
                agree = ok & (np.abs(d - z) <= rel_tol * z)
                if min_share > 0.0:  # j sees the point: not hidden behind j's nearer surface
                    seeing += ok & (d >= (1.0 - rel_tol) * z)
            if N.shape[:2] == D.shape and has_normals:
                nj = N[vi, ui].astype(np.float64) @ np.ascontiguousarray(pose[:, :3])
                agree &= np.einsum("ij,ij->i", nj, nrm) >= cos_max
            count += agree
        agreed = count >= min_views
        if min_share > 0.0:
            agreed &= count >= min_share * seeing
        sel = np.zeros(len(X_all), bool)
        sel[inside] = agreed
        kept.append((sel, count[agreed].astype(np.float32)))
        footprints.append(foot[sel].astype(np.float32))
        if agreed.any():
            lo = np.minimum(lo, X[agreed].min(axis=0))
            hi = np.maximum(hi, X[agreed].max(axis=0))
        if progress is not None:
            progress(f"view {i + 1}/{n}")
    raw = sum(int(s.sum()) for s, _ in kept)
    voxel = _voxel_side(p, np.concatenate(footprints))
    del footprints
    if raw == 0:
        return _cloud_of(VoxelMerge(np.zeros(3), np.zeros(3), voxel).result(), depth_maps)
    merge = VoxelMerge(lo, hi, voxel)
    for i, (dm, rgb) in enumerate(zip(depth_maps, colours)):
        sel, score = kept[i]
        if not sel.any():
            continue
        X, nrm, col, _ = _view_points(dm, rgb)
        merge.add(X[sel], nrm[sel], col[sel], score, view_index[i])
        kept[i] = None
    cloud = _cloud_of(merge.result(), depth_maps)
    log.info(
        "fuse: %d consistent depth pixels -> %d points (voxel %.3g)",
        raw,
        len(cloud.points_xyz),
        voxel,
    )
    return cloud


def _cloud_of(merged, depth_maps) -> PointCloud:
    pts, nrm, col, score, offsets, vis = merged
    units = depth_maps[0].units if depth_maps else "model"
    return PointCloud(
        points_xyz=pts,
        normals=nrm,
        colors=col,
        score=score,
        source=np.zeros(len(pts), np.int8),
        vis_offsets=offsets,
        vis_views=vis,
        units=units,
    )


def _merged_cloud(X, N, C, S, V, footprints, p, depth_maps) -> PointCloud:
    voxel = _voxel_side(p, footprints)
    cloud = _cloud_of(voxel_merge(X, N, C, S, V, voxel), depth_maps)
    log.info(
        "fuse: %d consistent depth pixels -> %d points (voxel %.3g)",
        len(X),
        len(cloud.points_xyz),
        voxel,
    )
    return cloud


def _overlap_tracks(depth_maps: Sequence[DepthMap], per_view: int = 400, rel_tol: float = 0.01):
    """Sparse points with tracks from the depth maps themselves, for COLMAP's view overlap.

    COLMAP's fusion checks, for every image, the images that share most sparse points with
    it; our workspace has no SfM points, so a grid of depth pixels of each map, confirmed in
    the other maps, stands in.  Returns ``(points (P, 3), keypoints [per map (k, 2) ours],
    tracks [P lists of (map, keypoint index)])``.
    """
    kps: list[list] = [[] for _ in depth_maps]
    points, tracks = [], []
    cams = [
        (np.asarray(d.K, np.float64), np.asarray(d.cam_from_world, np.float64), d.depth_z_m)
        for d in depth_maps
    ]
    for i, dm in enumerate(depth_maps):
        depth = np.asarray(dm.depth_z_m, np.float64)
        vv, uu = np.nonzero(np.isfinite(depth))
        if len(vv) == 0:
            continue
        pick = np.linspace(0, len(vv) - 1, min(per_view, len(vv))).astype(int)
        vv, uu = vv[pick], uu[pick]
        X = backproject_map(depth, *cams[i][:2])[vv, uu]
        obs = [[(i, u, v)] for u, v in zip(uu.astype(float), vv.astype(float))]
        for j, (K, pose, D) in enumerate(cams):
            if j == i:
                continue
            uv, z = project(K, pose, X)
            u, v = uv[:, 0], uv[:, 1]
            h, w = D.shape
            ui, vi = np.rint(u), np.rint(v)
            ok = (z > 0) & (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h)
            d = np.asarray(D, np.float64)[
                np.where(ok, vi, 0).astype(int), np.where(ok, ui, 0).astype(int)
            ]
            with np.errstate(invalid="ignore"):
                ok &= np.abs(d - z) <= rel_tol * z
            for k in np.flatnonzero(ok):
                obs[k].append((j, u[k], v[k]))
        for k, o in enumerate(obs):
            if len(o) < 2:
                continue
            track = []
            for j, u, v in o:
                track.append((j, len(kps[j])))
                kps[j].append((u, v))
            points.append(X[k])
            tracks.append(track)
    keypoints = [np.asarray(k, np.float64).reshape(-1, 2) for k in kps]
    return np.asarray(points, np.float64).reshape(-1, 3), keypoints, tracks


def fuse_with_colmap(
    depth_maps: Sequence[DepthMap],
    colours: Sequence[np.ndarray],
    params: dict,
    roi=None,
    view_index: Sequence[int] | None = None,
) -> PointCloud:
    """pycolmap ``stereo_fusion`` on our depth / normal maps (COLMAP workspace in a temp dir).

    ``params``: ``min_views``, ``max_reproj_px``, ``max_rel_depth``, ``max_normal_deg`` and the
    voxel of :func:`fuse_depth_maps`; ``min_share`` must be 0 (StereoFusion has no such test).
    """
    import cv2
    import pycolmap

    from tasks.core.geometry import k_to_colmap, pixels_to_colmap

    p = params
    if float(p["min_share"]) > 0.0:
        raise InputError(
            f"fuse.min_share={p['min_share']} with fuse.method=colmap: COLMAP's StereoFusion "
            "has no such test; use fuse.method=numpy or fuse.min_share=0"
        )
    view_index = list(range(len(depth_maps))) if view_index is None else list(view_index)
    with tempfile.TemporaryDirectory(prefix="fuse_colmap_") as tmp:
        ws = Path(tmp)
        for sub in ("images", "sparse", "stereo/depth_maps", "stereo/normal_maps"):
            (ws / sub).mkdir(parents=True, exist_ok=True)
        rec = pycolmap.Reconstruction()
        names = []
        tie_points, keypoints, tracks = _overlap_tracks(depth_maps)
        for k, (dm, rgb) in enumerate(zip(depth_maps, colours)):
            h, w = dm.depth_z_m.shape
            Kc = k_to_colmap(np.asarray(dm.K, np.float64))
            cam = pycolmap.Camera(
                model="PINHOLE",
                width=w,
                height=h,
                params=[Kc[0, 0], Kc[1, 1], Kc[0, 2], Kc[1, 2]],
                camera_id=k + 1,
            )
            rec.add_camera_with_trivial_rig(cam)
            name = f"{dm.name}.png"
            names.append(name)
            image = pycolmap.Image(
                name=name,
                keypoints=np.ascontiguousarray(pixels_to_colmap(keypoints[k])),
                camera_id=k + 1,
                image_id=k + 1,
            )
            rec.add_image_with_trivial_frame(
                image, pycolmap.Rigid3d(np.asarray(dm.cam_from_world, np.float64))
            )
            cv2.imwrite(str(ws / "images" / name), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
            depth = np.nan_to_num(np.asarray(dm.depth_z_m, np.float32), nan=0.0)
            ok = depth > 0
            dmin = float(depth[ok].min()) if ok.any() else 0.0
            dmax = float(depth[ok].max()) if ok.any() else 1.0
            pycolmap.DepthMap.from_array(depth, dmin, dmax).write(
                str(ws / "stereo/depth_maps" / f"{name}.geometric.bin")
            )
            nrm = np.asarray(dm.normals_cam, np.float32)
            if nrm.shape[:2] != depth.shape:
                nrm = np.zeros(depth.shape + (3,), np.float32)
                nrm[..., 2] = -1.0
            pycolmap.NormalMap.from_array(np.ascontiguousarray(nrm)).write(
                str(ws / "stereo/normal_maps" / f"{name}.geometric.bin")
            )
        for X, track in zip(tie_points, tracks):
            t = pycolmap.Track()
            for j, idx in track:
                t.add_element(j + 1, idx)
            rec.add_point3D(X, t)
        rec.write(str(ws / "sparse"))
        (ws / "stereo/fusion.cfg").write_text("\n".join(names) + "\n")
        opts = pycolmap.StereoFusionOptions()
        opts.min_num_pixels = int(p["min_views"])
        opts.max_reproj_error = float(p["max_reproj_px"])
        opts.max_depth_error = float(p["max_rel_depth"])
        opts.max_normal_error = float(p["max_normal_deg"])
        opts.num_threads = 1
        out = ws / "fused.ply"
        pycolmap.stereo_fusion(
            str(out), str(ws), input_type="geometric", options=opts, output_type="ply"
        )
        from tasks.core.o3d import import_open3d

        o3d = import_open3d()
        pc = o3d.io.read_point_cloud(str(out))
        X = np.asarray(pc.points, np.float64)
        N = np.asarray(pc.normals, np.float64) if pc.has_normals() else np.zeros_like(X)
        C = (np.asarray(pc.colors) * 255).round().astype(np.uint8) if pc.has_colors() else None
    if C is None:
        C = np.full((len(X), 3), 128, np.uint8)
    if roi is not None and len(X):
        sel = points_in_box(X, *roi)
        X, N, C = X[sel], N[sel], C[sel]
    foot = []
    for dm in depth_maps:
        d = np.asarray(dm.depth_z_m)
        K = np.asarray(dm.K)
        if np.isfinite(d).any():
            foot.append(np.nanmedian(d) / (0.5 * (K[0, 0] + K[1, 1])))
    footprints = np.asarray(foot) if foot else np.zeros(0)
    S = np.full(len(X), float(p["min_views"]), np.float32)
    V = np.full(len(X), -1, np.int32)
    cloud = _merged_cloud(X, N, C, S, V, footprints, p, depth_maps)
    cloud.vis_offsets = np.zeros(len(cloud.points_xyz) + 1, np.int64)
    cloud.vis_views = np.zeros(0, np.int32)
    return cloud


def write_cloud_ply(cloud: PointCloud, path: Path, **extra) -> Path:
    """``dense.ply``: binary little-endian PLY with float x y z, float nx ny nz (zeros when the
    cloud has none), uchar red green blue (grey when none) and ``extra`` properties / comments
    of :func:`tasks.io.ply.write_ply`."""
    return write_ply(path, cloud.points_xyz, normals=cloud.normals, colors=cloud.colors, **extra)


# ------------------------------------------------------------------------------------------
# Evaluation
# ------------------------------------------------------------------------------------------


def dense_metrics(
    cloud: PointCloud,
    model: SparseModel,
    meta: DatasetMeta,
    depth_maps: Sequence[DepthMap],
    gt_depths: dict | None,
    params: dict,
    selection: ViewSelection | None = None,
) -> dict:
    """``dense.*`` metrics (flat names); ``params``: the :data:`EVAL_READS` values.

    Always: ``dense.points``; with a region of interest (mapped into the model frame by
    ``selection``): ``dense.points_in_roi`` and ``dense.roi_share``.  With a ground-truth mesh
    (``meta.gt_vertices``, the built-in scene), after aligning the model to the ground-truth
    frame by a similarity of the camera centres (``meta.cam_from_world``): accuracy, precision,
    completeness and F-score at ``tau_m`` over the region of interest (the scene's roi: the
    table and the objects on it), overall, per object and for the textured surfaces (all but
    the textureless objects).  The reference surface is the part of the mesh in the roi seen
    by at least ``eval_min_views`` of the model's registered views within
    ``eval_max_angle_deg``.  ``gt_depths``: {view name: (H, W) ground-truth z-depth, metres}
    gives ``dense.depth_absrel``, ``dense.depth_within_1pct`` / ``_5pct`` (mean over views).
    """
    from tasks.core import evaluation as ev

    p = params
    pts = np.asarray(cloud.points_xyz, np.float64)
    out: dict = {"dense.points": int(len(pts))}
    roi = roi_of(selection) if selection is not None else None
    if roi is not None:
        inside = points_in_box(pts, *roi) if len(pts) else np.zeros(0, bool)
        out["dense.points_in_roi"] = int(inside.sum())
        out["dense.roi_share"] = float(inside.mean()) if len(pts) else float("nan")
    has_gt = len(np.asarray(meta.gt_vertices)) > 0 and len(np.asarray(meta.gt_faces)) > 0
    poses_ok = meta.poses_known and len(meta.cam_from_world) == len(model.names)
    if not (has_gt or gt_depths) or not poses_ok:
        return out
    s, R, t = ev.model_to_world_similarity(model, meta)
    if has_gt:
        m = ev.score_against_ground_truth(
            ev.apply_similarity(pts, s, R, t) if len(pts) else np.zeros((0, 3)),
            meta,
            ev.registered_cameras(model, meta),
            p,
        )
        for k, v in m.items():
            if k != "points":
                out[f"dense.{k}"] = v
        out["dense.scale_to_gt"] = float(s)
    if gt_depths:
        rows = []
        for dm in depth_maps:
            gt = gt_depths.get(dm.name)
            if gt is None:
                continue
            rows.append(ev.depth_errors(np.asarray(dm.depth_z_m, np.float64) * s, gt))
        rows = [r for r in rows if r["pixels"] > 0]
        if rows:
            out["dense.depth_absrel"] = float(np.mean([r["absrel"] for r in rows]))
            out["dense.depth_within_1pct"] = float(np.mean([r["within_1pct"] for r in rows]))
            out["dense.depth_within_5pct"] = float(np.mean([r["within_5pct"] for r in rows]))
            out["dense.depth_views"] = len(rows)
    return out


# ------------------------------------------------------------------------------------------
# Stage wiring
# ------------------------------------------------------------------------------------------

# points 2: a fusion of 0 points stops the run (require_points)
VERSION = {"points": "2", "metrics": "1"}

DepthFuseConfig = schema("DepthFuseConfig", "tasks.fusion.depth:plan_depth", DEFAULT_PARAMS)
CONFIGS = {("fuse", "depth"): DepthFuseConfig}


def colour_images(depth_maps, images, model) -> list:
    """Per depth map the undistorted colour image of its view (None where it has none)."""
    index = {n: i for i, n in enumerate(model.names)}
    by_name = {im.name: im for im in images}
    out = []
    for dm in depth_maps:
        im = by_name.get(dm.name)
        if im is None or not im.ok:
            out.append(None)
            continue
        i = index[dm.name]
        out.append(undistort_rgb(im.rgb, model.K[i], model.dist[i] if len(model.dist) else None))
    return out


def require_points(cloud: PointCloud, depth_maps: Sequence[DepthMap], params, roi) -> None:
    """InputError when the fused cloud is empty, saying why: no depth map holds depth, or
    no pixel passed the agreement test (``params``: :data:`FUSE_READS`), or none lies in the
    region of interest ``roi`` (as :func:`fuse_depth_maps`; None: no region)."""
    if len(np.asarray(cloud.points_xyz).reshape(-1, 3)):
        return
    n = len(depth_maps)
    with_depth = sum(bool(np.isfinite(np.asarray(dm.depth_z_m)).any()) for dm in depth_maps)
    if with_depth == 0:
        why = (
            f"none of the {n} depth maps holds any depth (densify found none: look at its "
            "depth pictures, and at the sparse model it started from)"
        )
    else:
        why = (
            f"no pixel of the {with_depth} of {n} depth maps that hold depth is agreed on by "
            f"fuse.min_views={params['min_views']} maps within fuse.max_rel_depth="
            f"{params['max_rel_depth']} and fuse.max_normal_deg={params['max_normal_deg']}"
        )
        if roi is not None:
            why += " inside the region of interest (dataset.roi_min / roi_max: is it right?)"
        why += "; lower fuse.min_views or raise fuse.max_rel_depth, or check densify's maps"
    raise InputError(f"fuse.points: the depth maps fused into 0 points: {why}")


@task("fuse.points", version=VERSION["points"], reads=FUSE_READS)
def points_task(
    params,
    depth_maps: list,
    images: list,
    model: SparseModel,
    selection: ViewSelection,
    progress=None,
) -> PointCloud:
    """Task ``fuse.points``: the depth maps fused into the model-frame cloud (``method``);
    InputError when it has no point (:func:`require_points`): nothing to mesh follows."""
    t0 = time.perf_counter()
    colours = colour_images(depth_maps, images, model)
    index = {n: i for i, n in enumerate(model.names)}
    view_index = [index[dm.name] for dm in depth_maps]
    roi = roi_of(selection)
    if params["method"] == "numpy":
        cloud = fuse_depth_maps(depth_maps, colours, params, roi, view_index, progress)
    elif params["method"] == "colmap":
        cloud = fuse_with_colmap(depth_maps, colours, params, roi, view_index)
    else:
        raise InputError(f"fuse.method={params['method']!r}: use numpy or colmap")
    cloud.names = list(model.names)
    log.info(
        "fuse (%s): %d points in %.1f s",
        params["method"],
        len(cloud.points_xyz),
        time.perf_counter() - t0,
    )
    require_points(cloud, depth_maps, params, roi)
    return cloud


@task("dense.metrics", version=VERSION["metrics"], reads=EVAL_READS)
def metrics_task(
    params,
    cloud: PointCloud,
    model: SparseModel,
    meta: DatasetMeta,
    selection: ViewSelection,
    depth_maps: list,
    renders: list | None = None,
) -> Metrics:
    """Task ``dense.metrics``: ``dense.*`` of the fused cloud (:func:`dense_metrics`), with the
    renders' ground-truth depth (built-in scene); fuse=hybrid scores its clouds with it too."""
    gt = {r.name: r.depth_z_m for r in renders} if renders else None
    return Metrics(values=dense_metrics(cloud, model, meta, depth_maps, gt, params, selection))


def export_cloud(cloud: PointCloud, run_dir: Path) -> dict:
    write_cloud_ply(cloud, Path(run_dir) / "dense.ply")
    return {"dense": "dense.ply"}


@dataclass(frozen=True)
class MvsInputs:
    """The densify stage's depth maps and what fusing them reads (:func:`plan_mvs_inputs`)."""

    depth_maps: dict[str, Node]  # filtered DepthMap by view (densify order)
    images: dict[str, Node]  # ImageArtifact of the same views
    model: Node  # SparseModel
    selection: Node  # ViewSelection (region of interest)
    meta: Node  # DatasetMeta (ingest)
    renders: dict[str, Node]  # RenderedView of the same views (built-in scene), else {}

    def points_inputs(self) -> dict:
        """Inputs of ``fuse.points``."""
        return {
            "depth_maps": list(self.depth_maps.values()),
            "images": list(self.images.values()),
            "model": self.model,
            "selection": self.selection,
        }

    def metrics_inputs(self) -> dict:
        """Inputs of ``dense.metrics`` besides the cloud."""
        out = {
            "model": self.model,
            "meta": self.meta,
            "selection": self.selection,
            "depth_maps": list(self.depth_maps.values()),
        }
        if self.renders:
            out["renders"] = list(self.renders.values())
        return out


def plan_mvs_inputs(g, option: str) -> MvsInputs:
    """The densify stage's depth maps and what fusing them reads, for ``fuse=<option>``."""
    dense = g.stage("densify")
    if not dense.depth_maps:
        raise PlanError(
            f"fuse={option} fuses MVS depth maps: it needs a densify option that makes them "
            "(densify=planesweep)"
        )
    ingest = g.stage("ingest")
    names = list(dense.depth_maps)
    renders = g.stage("dataset").renders
    return MvsInputs(
        depth_maps=dict(dense.depth_maps),
        images={n: ingest.images[n] for n in names},
        model=g.stage("sfm").model,
        selection=dense.selection,
        meta=ingest.meta,
        renders={n: renders[n] for n in names if n in renders},
    )


def plan_points(g, mvs: MvsInputs, exports=None) -> Node:
    """The ``fuse.points`` task over ``plan_mvs_inputs``'s maps (one key for every option)."""
    return g.task(
        points_task,
        inputs=mvs.points_inputs(),
        exports=exports,
        describes=f"{len(mvs.depth_maps)} depth maps",
    )


def plan_depth(cfg: dict, g) -> FuseOutput:
    """``fuse.points`` over the filtered depth maps, then ``dense.metrics``."""
    mvs = plan_mvs_inputs(g, "depth")
    cloud = plan_points(g, mvs, exports=export_cloud)
    metrics = g.task(
        metrics_task,
        inputs={"cloud": cloud, **mvs.metrics_inputs()},
        exports=export_metrics,
        describes="fused point cloud",
    )
    return FuseOutput(cloud=cloud, metrics=metrics)
