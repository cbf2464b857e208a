"""Fusion stage ``fuse=hybrid``: MVS points where MVS is confident, depth-camera / stereo points
where MVS has no support, each point tagged with its source; and the evaluation.

Reads
    * everything ``fuse=depth`` reads (:mod:`tasks.fusion.depth`): the filtered densify
      :class:`~tasks.core.artifacts.DepthMap` of every used view, the colour images, the
      :class:`~tasks.core.artifacts.SparseModel` and :class:`~tasks.core.artifacts.ViewSelection`;
    * with ``depth_camera`` configured (``use_depth_camera``): its ``depth_camera.frame[<name>]``
      DepthMaps (model frame, model units) and ``depth_camera.scale``;
    * with ``stereo`` configured (``use_stereo``): its ``stereo.sgbm[<name>]``
      :class:`~tasks.core.artifacts.StereoDepth` maps (metric z-depth in the left camera of view
      ``<name>``, which must be a view of the SfM model: its pose in the model frame is the
      model's).

Writes
    * ``fuse.points``: the MVS cloud, exactly ``fuse=depth``'s task (same name, version,
      params and inputs, hence the same cache key: a run of ``fuse=depth`` with the same
      values already computed it); not exported here.  An MVS cloud of 0 points stops the
      run there, as with ``fuse=depth``: MVS is the base the other points fill in;
    * ``fuse.stereo_scale`` (with stereo): :class:`~tasks.core.artifacts.Metrics`
      ``dense.stereo.model_per_m`` (model units per metre the stereo depths are multiplied by)
      and ``dense.stereo.scale_source``: 0 the model is metric (1), 1 the depth camera's
      ``scale.model_to_m``, 2 estimated in this run: per view the median of
      ``z_MVS / z_stereo`` over the pixels where both maps have depth, combined over views
      by a weighted median then Huber IRLS on the log (``tasks.core.depth.combine_scales``);
      ``dense.stereo.scale_views`` and ``dense.stereo.scale_spread`` then say how well
      the views agree;
    * ``fuse.hybrid``: the :class:`~tasks.core.artifacts.PointCloud` with ``source`` 0 (MVS), 1
      (depth camera), 2 (stereo); export ``dense.ply`` (binary PLY: position, normal, colour,
      ``uchar source``); a cloud of 0 points stops the run with a message;
    * ``dense.metrics``: ``dense.*`` of :func:`tasks.fusion.depth.dense_metrics` for the hybrid
      cloud, ``dense.source.<mvs|depth_camera|stereo>`` (share of the points) and ``..._points``
      (counts), and with ``compare_mvs`` the MVS cloud's own ``dense.*`` as
      ``dense.mvs_only.*`` (``fuse=depth``'s ``dense.metrics`` task, same key, usually cached).

Method (hand-written numpy / scipy; the MVS cloud and the consistency test are
:func:`tasks.fusion.depth.fuse_depth_maps`):

1. MVS cloud: ``fuse=depth`` on the densify depth maps (``min_views``, ``max_rel_depth``, ...).
2. Auxiliary maps in the model frame, only those of the views in ``selection.used``
   (:func:`used_view_maps`: a held-out view's depth-camera frame or stereo map would leak
   the geometry it is later evaluated against into the cloud and the mesh; the depth-camera
   *scale* task may still use every frame, since SfM registers the held-out views and the
   scale is no geometry of the scene): depth-camera frames as they are; stereo maps with the
   model pose of their view, depth times ``model_per_m``, pixels below
   ``stereo_min_confidence`` dropped (hole-filled pixels have confidence <= 0.1), every
   ``stereo_stride``-th pixel, normals from the depth (``tasks.core.depth.depth_normals``).
3. MVS points the depth camera contradicts (:func:`contradicted_by_depth_camera`): an MVS
   point lying in front of the depth-camera surface (the 3 x 3 pixel minimum of the frame's
   depth, so a silhouette point is judged against the nearer surface) by more than
   ``mvs_contradict_rel`` of the depth, in at least ``mvs_contradict_min_views`` frames and
   in at least half of the frames that see it, lies in space the depth camera saw through:
   dropped before the support test (so the depth-camera points there are not dropped as
   "supported" by it).  On the built-in scene (``+experiment=indoor``) 9046 of 613683 MVS
   points (6882 with ``mvs_contradict_rel=0.003``), mostly a lip of MVS points 5-8 mm above
   the edges of the textureless block's top that Poisson had turned into a fold (block area
   +3.5 %, no volume: a pinched hole).  The depth camera's own noise (sigma 0.5 mm +
   0.0015 z^2 per pixel before the bilateral filter, 2.7 mm at 1.2 m; 1.8 mm is the default
   threshold there) is why a majority of the frames must agree: the removed share is 1.5 %
   and the textured objects' F-score and accuracy do not drop (below).
4. Consistency: :func:`tasks.fusion.depth.fuse_depth_maps` over all auxiliary maps together: a
   pixel is kept when ``aux_min_views`` maps (itself included) agree on its depth within
   ``aux_max_rel_depth`` and normal within ``aux_max_normal_deg``; merged per voxel of
   ``aux_voxel_px`` median auxiliary pixel footprints.  A merged point's source is 1 when a
   depth-camera frame contributed to its voxel, else 2.
5. Support: an auxiliary point with an MVS point within ``support_voxels`` auxiliary voxels
   (scipy k-d tree) is where MVS already has the surface: dropped; with
   ``prefer_depth_camera`` a stereo point within that radius of a depth-camera point too
   (the depth camera is the more accurate source where both see: on the built-in scene
   median 0.47 mm against stereo's 0.78 mm on the textured objects).
6. Visibility (free space): an auxiliary point X that projects, in ``free_space_min_views`` or
   more MVS depth maps j, in front of the MVS surface j saw there
   (``z_j(X) < (1 - free_space_rel) D_j``) lies in space camera j saw through: dropped.
7. The cloud is the MVS cloud (less the contradicted points) followed by the kept auxiliary
   points; visibility lists refer to the model's views (an auxiliary map's view is the view
   of the same name).

Measured on ``+experiment=indoor`` (4 views held out, their 4 depth-camera frames left out;
20 frames fused): 623504 points, 97.0 % MVS, 3.0 % depth camera; block completeness@5mm
0.942 (MVS alone 0.384), block precision 0.995 (0.906 without the contradiction test);
textured objects' F-score 0.950 (MVS alone 0.887), accuracy mean 0.80 mm, median 0.509 mm
(MVS alone 0.91 / 0.511 mm).  ``+experiment=indoor_hybrid`` (all 24 views): 11214 of
694634 MVS points contradicted, block completeness 0.939, textured F-score 0.973 (0.919),
median accuracy 0.53 mm (0.53 mm).

Shapes: points (P, 3) float32 model frame, normals (P, 3), colours (P, 3) uint8, source (P,)
int8; depth maps (H, W) z-depth in model units.  Conventions: :mod:`tasks.core.geometry`.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from pipeline.artifacts import Progress, export_metrics
from pipeline.graph import PlanError
from pipeline.taskdef import schema, task
from tasks.core.artifacts import (
    DatasetMeta,
    DepthMap,
    InputError,
    Metrics,
    PointCloud,
    SparseModel,
)
from tasks.core.depth import combine_scales, depth_normals
from tasks.core.geometry import backproject_map, project
from tasks.core.image import undistort_rgb
from tasks.core.outputs import FuseOutput
from tasks.core.roi import points_in_box, roi_of
from tasks.fusion import depth as fuse

log = logging.getLogger(__name__)

SOURCE_MVS, SOURCE_DEPTH_CAMERA, SOURCE_STEREO = 0, 1, 2
SOURCE_NAMES = {SOURCE_MVS: "mvs", SOURCE_DEPTH_CAMERA: "depth_camera", SOURCE_STEREO: "stereo"}

DEFAULT_PARAMS: dict = {
    # --- MVS cloud: the values of fuse=depth (tasks/fusion/depth.py), same meaning, defaults ---
    **{k: fuse.DEFAULT_PARAMS[k] for k in fuse.FUSE_READS},
    # --- which auxiliary sources --------------------------------------------------------
    "use_depth_camera": "auto",  # auto: when depth_camera is configured | true | false
    "use_stereo": "auto",  # auto: when stereo is configured | true | false
    # --- auxiliary points ---------------------------------------------------------------
    "aux_min_views": 2,  # auxiliary maps (the point's own included) that must agree
    "aux_max_rel_depth": 0.01,  # |z_j - z| / z for agreement between auxiliary maps
    "aux_max_normal_deg": 45.0,  # normal angle for agreement (depth-camera normals are noisy)
    "aux_voxel_px": 1.0,  # voxel side in median auxiliary pixel footprints (z / f)
    "stereo_min_confidence": 0.3,  # stereo pixels below this are not used (filled: <= 0.1)
    "stereo_stride": 2,  # use every n-th stereo pixel in both directions (1: all)
    "prefer_depth_camera": True,  # stereo points only where depth-camera points are not either
    "support_voxels": 1.5,  # an MVS point within this many auxiliary voxels: supported
    "free_space_rel": 0.02,  # in front of an MVS depth D by more than this share of D ...
    "free_space_min_views": 1,  # ... in this many MVS depth maps: a free-space violation
    # MVS points the depth camera contradicts: in front of the depth-camera surface (3 x 3
    # pixel minimum) by more than this share of its depth ...
    "mvs_contradict_rel": 0.0015,
    # ... in at least this many depth-camera frames and in at least half of the frames that
    # see the point there (0: off; MVS is kept unchanged)
    "mvs_contradict_min_views": 2,
    "compare_mvs": True,  # also report the MVS cloud's own dense.* as dense.mvs_only.*
    # --- evaluation (dense.metrics), as fuse=depth ---------------------------------------
    **{k: fuse.DEFAULT_PARAMS[k] for k in fuse.EVAL_READS},
}

# the values hybrid_fusion reads
FUSION_READS = (
    "aux_min_views",
    "aux_max_rel_depth",
    "aux_max_normal_deg",
    "aux_voxel_px",
    "prefer_depth_camera",
    "support_voxels",
    "free_space_rel",
    "free_space_min_views",
    "mvs_contradict_rel",
    "mvs_contradict_min_views",
)
# fuse.hybrid: the stereo maps' conversion, the fusion, and the two source choices (they pick
# the task's inputs: the depth camera's frames, the stereo maps)
HYBRID_READS = (
    "use_depth_camera",
    "use_stereo",
    "stereo_min_confidence",
    "stereo_stride",
    *FUSION_READS,
)
# dense.metrics: fuse=depth's values, and whether to add the MVS cloud's own dense.*
METRICS_READS = (*fuse.EVAL_READS, "compare_mvs")


# hybrid 3: a cloud of 0 points stops the run
VERSION = {"hybrid": "3", "stereo_scale": "1", "metrics": "1"}

HybridFuseConfig = schema("HybridFuseConfig", "tasks.fusion.hybrid:plan_hybrid", DEFAULT_PARAMS)
CONFIGS = {("fuse", "hybrid"): HybridFuseConfig}


def _use_flag(value, key: str) -> str:
    """``auto`` | ``true`` | ``false`` of ``fuse.<key>`` (booleans and any case accepted)."""
    v = str(value).lower()
    if v not in ("auto", "true", "false"):
        raise InputError(f"fuse.{key}={value!r}: use auto, true or false")
    return v


def _check_support(value) -> None:
    if not float(value) >= 0:
        raise InputError(f"fuse.support_voxels={value} must be >= 0")


# ------------------------------------------------------------------------------------------
# Auxiliary maps
# ------------------------------------------------------------------------------------------


def resample_colour(rgb: np.ndarray, K_colour: np.ndarray, K_grid: np.ndarray, shape) -> np.ndarray:
    """(h, w, 3) uint8 colour on another pixel grid of the same camera centre and orientation.

    A grid pixel x sees colour pixel ``K_colour K_grid^-1 x`` (bilinear); ``shape`` = (h, w).
    """
    import cv2

    H = np.asarray(K_colour, np.float64) @ np.linalg.inv(np.asarray(K_grid, np.float64))
    h, w = int(shape[0]), int(shape[1])
    return cv2.warpPerspective(
        np.ascontiguousarray(rgb),
        H,
        (w, h),
        flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
        borderMode=cv2.BORDER_REPLICATE,
    )


def stereo_to_model(
    sd,
    cam_from_world: np.ndarray,
    model_per_m: float,
    min_confidence: float,
    units: str,
    stride: int = 1,
) -> DepthMap:
    """A :class:`~tasks.core.artifacts.StereoDepth` (metres, left camera) as a model-frame DepthMap.

    ``cam_from_world`` (3, 4): the left camera in the model frame; depth in model units
    ``z_m * model_per_m``; pixels with ``confidence < min_confidence`` become NaN; ``stride``
    keeps every n-th pixel (pixel (u, v) of the result is (n u, n v) of the map: K scaled by
    1 / n, pixel centres stay where they are).
    """
    n = max(1, int(stride))
    z = np.asarray(sd.depth_z_m, np.float32)[::n, ::n] * np.float32(model_per_m)
    conf = np.asarray(sd.confidence, np.float32)[::n, ::n]
    z = np.where(np.isfinite(z) & (z > 0) & (conf >= min_confidence), z, np.nan).astype(np.float32)
    K = np.diag([1.0 / n, 1.0 / n, 1.0]) @ np.asarray(sd.K, np.float64)
    return DepthMap(
        name=sd.name,
        depth_z_m=z,
        confidence=np.where(np.isfinite(z), conf, 0.0).astype(np.float32),
        normals_cam=depth_normals(z, K),
        K=K,
        cam_from_world=np.asarray(cam_from_world, np.float64),
        sources=[sd.name],
        units=units,
        method="stereo",
    )


def estimate_stereo_scale(
    stereo: Sequence, mvs_maps: Sequence[DepthMap]
) -> tuple[float, float, int]:
    """Model units per metre of stereo depths from the MVS depth of the same views.

    Per view (a stereo map and an MVS map of the same name and grid) the median of
    ``z_MVS / z_stereo_m`` over the pixels where both have depth (at least 100 of them);
    combined by :func:`tasks.core.depth.combine_scales` weighted by the pixel counts.
    Returns ``(model_per_m, spread (MAD of log ratios), views used)``.
    """
    by_name = {dm.name: dm for dm in mvs_maps}
    ratios, weights = [], []
    for sd in stereo:
        dm = by_name.get(sd.name)
        if dm is None:
            continue
        a = np.asarray(dm.depth_z_m, np.float64)
        b = np.asarray(sd.depth_z_m, np.float64)
        if a.shape != b.shape:
            continue
        ok = np.isfinite(a) & np.isfinite(b) & (a > 0) & (b > 0)
        if ok.sum() < 100:
            continue
        ratios.append(float(np.median(a[ok] / b[ok])))
        weights.append(int(ok.sum()))
    if not ratios:
        raise InputError(
            "fuse=hybrid: cannot scale the stereo depths: the model is not metric, no "
            "depth_camera gives the scale and no stereo view shares depth with an MVS map"
        )
    s, spread = combine_scales(ratios, weights, 0.01)
    return float(s), float(spread), len(ratios)


@task("fuse.stereo_scale", version=VERSION["stereo_scale"], reads=("use_depth_camera",))
def stereo_scale_task(
    params,
    stereo: list,
    model: SparseModel,
    depth_maps: list,
    scale: Metrics | None = None,
) -> Metrics:
    """Task ``fuse.stereo_scale``: model units per metre for the stereo depths (see above).

    ``scale``: the depth camera's, given when ``use_depth_camera`` puts the depth camera in use
    (so the value is declared: it chooses this task's inputs).
    """
    if model.metric:
        values = {"dense.stereo.model_per_m": 1.0, "dense.stereo.scale_source": 0}
        how = "the model is metric"
    elif scale is not None:
        s = 1.0 / float(scale.values["scale.model_to_m"])
        values = {"dense.stereo.model_per_m": s, "dense.stereo.scale_source": 1}
        how = "the depth camera's scale"
    else:
        s, spread, n = estimate_stereo_scale(stereo, depth_maps)
        values = {
            "dense.stereo.model_per_m": s,
            "dense.stereo.scale_source": 2,
            "dense.stereo.scale_views": n,
            "dense.stereo.scale_spread": spread,
        }
        how = f"estimated against the MVS depth of {n} views (spread {spread:.2g})"
    log.info(
        "fuse=hybrid: stereo depth x %.6g model units per metre (%s)",
        values["dense.stereo.model_per_m"],
        how,
    )
    return Metrics(values=values)


# ------------------------------------------------------------------------------------------
# Hybrid fusion
# ------------------------------------------------------------------------------------------


def free_space_violations(
    points: np.ndarray,
    depth_maps: Sequence[DepthMap],
    rel: float,
    window: int = 1,
    return_seen: bool = False,
):
    """(N,) int: in how many maps the (N, 3) model-frame points lie in front of the surface.

    A point projecting into map j at a pixel with depth D, at z-depth ``0 < z < (1 - rel) D``,
    lies in the free space between camera j and what it saw.  ``D`` is the nearest pixel's
    depth (``window`` 1) or the smallest valid depth of the ``window`` x ``window`` pixels
    around it (3: at a depth edge the nearer surface counts, so a point on a silhouette is
    not judged against the background just beside it).  With ``return_seen`` also (N,) int:
    in how many maps the point projects onto a valid pixel.
    """
    count = np.zeros(len(points), np.int32)
    seen = np.zeros(len(points), np.int32)
    if len(points) == 0:
        return (count, seen) if return_seen else count
    for dm in depth_maps:
        D = np.asarray(dm.depth_z_m, np.float64)
        if D.size == 0:
            continue
        if int(window) > 1:
            from scipy.ndimage import minimum_filter

            D = minimum_filter(np.where(np.isfinite(D), D, np.inf), size=int(window))
            D = np.where(np.isfinite(D), D, np.nan)
        uv, z = project(np.asarray(dm.K, np.float64), np.asarray(dm.cam_from_world), points)
        h, w = D.shape
        ui, vi = np.rint(uv[:, 0]), np.rint(uv[:, 1])
        ok = (z > 0) & (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h)
        d = D[np.where(ok, vi, 0).astype(np.int64), np.where(ok, ui, 0).astype(np.int64)]
        ok &= np.isfinite(d)
        seen += ok
        with np.errstate(invalid="ignore"):
            count += ok & (z < (1.0 - rel) * d)
    return (count, seen) if return_seen else count


def contradicted_by_depth_camera(
    points: np.ndarray, frames: Sequence[DepthMap], rel: float, min_views: int
) -> np.ndarray:
    """(N,) bool: MVS points that the depth-camera frames see through.

    A point is contradicted when it lies in front of the depth-camera surface (the 3 x 3
    pixel minimum of :func:`free_space_violations`) by more than ``rel`` of its depth in at
    least ``min_views`` frames and in at least half of the frames that see it there (a
    majority, so the depth camera's own per-pixel noise does not remove good points).
    """
    if min_views <= 0 or not len(frames) or not len(points):
        return np.zeros(len(points), bool)
    count, seen = free_space_violations(points, frames, rel, window=3, return_seen=True)
    return (count >= int(min_views)) & (2 * count >= seen)


def _subset_cloud(cloud: PointCloud, keep: np.ndarray) -> PointCloud:
    """The points of ``cloud`` where ``keep`` (P,) is True, visibility lists included."""
    n = len(cloud.points_xyz)
    idx = np.flatnonzero(keep)

    def sub(a):
        a = np.asarray(a)
        return a[idx] if len(a) == n else a

    off = np.asarray(cloud.vis_offsets, np.int64)
    if len(off) == n + 1:
        views = np.asarray(cloud.vis_views, np.int32)
        counts = np.diff(off)
        new_off = np.concatenate([[0], np.cumsum(counts[idx])]).astype(np.int64)
        owner = np.repeat(np.arange(n), counts)
        vis = views[: off[-1]][np.asarray(keep, bool)[owner]]
    else:
        new_off, vis = cloud.vis_offsets, cloud.vis_views
    return PointCloud(
        points_xyz=sub(cloud.points_xyz),
        normals=sub(cloud.normals),
        colors=sub(cloud.colors),
        score=sub(cloud.score),
        source=sub(cloud.source),
        vis_offsets=new_off,
        vis_views=vis,
        names=list(cloud.names),
        units=cloud.units,
    )


def _median_footprint(maps: Sequence[DepthMap], roi=None) -> float:
    """Median pixel footprint z / f (model units) of the maps' valid pixels (inside ``roi``)."""
    feet = []
    for dm in maps:
        z = np.asarray(dm.depth_z_m, np.float64)
        vv, uu = np.nonzero(np.isfinite(z))
        step = max(1, len(vv) // 5000)
        vv, uu = vv[::step], uu[::step]
        K = np.asarray(dm.K, np.float64)
        zz = z[vv, uu]
        if roi is not None and len(zz):
            X = backproject_map(z, K, np.asarray(dm.cam_from_world, np.float64))[vv, uu]
            zz = zz[points_in_box(X, *roi)]
        if zz.size:
            feet.append(zz / (0.5 * (K[0, 0] + K[1, 1])))
    return float(np.median(np.concatenate(feet))) if feet else float("nan")


def hybrid_fusion(
    mvs: PointCloud,
    mvs_maps: Sequence[DepthMap],
    aux_maps: Sequence[DepthMap],
    aux_colours: Sequence[np.ndarray | None],
    aux_sources: Sequence[int],
    params: dict,
    roi=None,
    aux_view_index: Sequence[int] | None = None,
    progress: Progress = None,
) -> PointCloud:
    """The MVS cloud plus the auxiliary points where MVS has no support (module docstring).

    ``mvs``: the MVS PointCloud (model frame); ``mvs_maps``: the MVS depth maps (free-space
    test); ``aux_maps``: model-frame DepthMaps of the depth camera / stereo with their
    colours (each (H, W, 3) uint8 on the map's grid, or None) and ``aux_sources`` (1 or 2
    each); ``aux_view_index``: per auxiliary map the index of its view in ``mvs.names``
    (-1: none); ``roi`` as :func:`tasks.fusion.depth.fuse_depth_maps`; ``params``: the
    :data:`FUSION_READS` values.
    """
    from scipy.spatial import cKDTree

    p = params
    _check_support(p["support_voxels"])
    n_aux = len(aux_maps)
    aux_sources = np.asarray(aux_sources, np.int8)
    if len(aux_sources) != n_aux or len(aux_colours) != n_aux:
        raise ValueError(f"{n_aux} auxiliary maps but {len(aux_sources)} sources / colours")
    aux_view_index = np.full(n_aux, -1) if aux_view_index is None else np.asarray(aux_view_index)
    usable = [k for k, dm in enumerate(aux_maps) if np.isfinite(dm.depth_z_m).any()]
    dc_frames = [aux_maps[k] for k in usable if aux_sources[k] == SOURCE_DEPTH_CAMERA]
    bad = contradicted_by_depth_camera(
        np.asarray(mvs.points_xyz, np.float64).reshape(-1, 3),
        dc_frames,
        float(p["mvs_contradict_rel"]),
        int(p["mvs_contradict_min_views"]),
    )
    if bad.any():
        log.info(
            "fuse=hybrid: %d of %d MVS points lie where the depth camera sees through them: "
            "dropped",
            int(bad.sum()),
            len(bad),
        )
        mvs = _subset_cloud(mvs, ~bad)
    foot = _median_footprint([aux_maps[k] for k in usable], roi)
    empty = PointCloud(points_xyz=np.zeros((0, 3), np.float32))
    if not usable or not np.isfinite(foot):
        log.warning("fuse=hybrid: no auxiliary depth: the cloud is the MVS cloud")
        aux = empty
    else:
        voxel = float(p["aux_voxel_px"]) * foot
        aux_params = {
            "min_views": int(p["aux_min_views"]),
            "min_share": 0.0,  # the MVS maps' free space is step 6's test
            "max_rel_depth": float(p["aux_max_rel_depth"]),
            "max_normal_deg": float(p["aux_max_normal_deg"]),
            "voxel_size": voxel,
        }
        aux = fuse.fuse_depth_maps(
            [aux_maps[k] for k in usable],
            [aux_colours[k] for k in usable],
            aux_params,
            roi,
            view_index=usable,
            progress=progress,
        )
    X = np.asarray(aux.points_xyz, np.float64).reshape(-1, 3)
    n_consistent = len(X)
    # source of a merged point: 1 when a depth-camera frame contributed, else 2
    offsets = np.asarray(aux.vis_offsets, np.int64)
    frames = np.asarray(aux.vis_views, np.int64)
    if len(X):
        owner = np.repeat(np.arange(len(X)), np.diff(offsets))
        is_dc = np.zeros(len(X), bool)
        np.logical_or.at(is_dc, owner, aux_sources[frames] == SOURCE_DEPTH_CAMERA)
        src = np.where(is_dc, SOURCE_DEPTH_CAMERA, SOURCE_STEREO).astype(np.int8)
        keep = np.ones(len(X), bool)
        mvs_pts = np.asarray(mvs.points_xyz, np.float64).reshape(-1, 3)
        if len(mvs_pts) and float(p["support_voxels"]) > 0:
            r = float(p["support_voxels"]) * voxel
            d, _ = cKDTree(mvs_pts).query(X, k=1, distance_upper_bound=r)
            keep &= ~np.isfinite(d)  # no MVS point within r
        is_st = src == SOURCE_STEREO
        if p["prefer_depth_camera"] and is_st.any() and (keep & ~is_st).any():
            # stereo only where the (more accurate) depth camera has no point either
            r = float(p["support_voxels"]) * voxel
            d, _ = cKDTree(X[keep & ~is_st]).query(X[is_st], k=1, distance_upper_bound=r)
            keep[np.flatnonzero(is_st)[np.isfinite(d)]] = False
        n_unsupported = int(keep.sum())
        viol = free_space_violations(X[keep], mvs_maps, float(p["free_space_rel"]))
        keep[np.flatnonzero(keep)[viol >= int(p["free_space_min_views"])]] = False
        n_visible = int(keep.sum())
    else:
        src = np.zeros(0, np.int8)
        keep = np.zeros(0, bool)
        n_unsupported = n_visible = 0
    log.info(
        "fuse=hybrid: %d consistent auxiliary points, %d without MVS support, %d kept after "
        "the free-space test; MVS %d points",
        n_consistent,
        n_unsupported,
        n_visible,
        len(mvs.points_xyz),
    )
    # visibility of the kept auxiliary points in model view indices
    sel = np.flatnonzero(keep)
    vis_lists = []
    for i in sel:
        views = aux_view_index[frames[offsets[i] : offsets[i + 1]]]
        vis_lists.append(np.unique(views[views >= 0]).astype(np.int32))
    aux_counts = np.array([len(v) for v in vis_lists], np.int64)
    mvs_off = np.asarray(mvs.vis_offsets, np.int64)
    if len(mvs_off) != len(mvs.points_xyz) + 1:
        mvs_off = np.zeros(len(mvs.points_xyz) + 1, np.int64)
    vis_offsets = np.concatenate([mvs_off, mvs_off[-1] + np.cumsum(aux_counts)])
    vis_views = np.concatenate(
        [np.asarray(mvs.vis_views, np.int32)[: mvs_off[-1]], *vis_lists]
        if vis_lists
        else [np.asarray(mvs.vis_views, np.int32)[: mvs_off[-1]]]
    )
    n_mvs = len(mvs.points_xyz)

    def cat(a, b, dtype, width=None):
        a = np.asarray(a, dtype)
        b = np.asarray(b, dtype)
        if width is not None:
            a = a.reshape(-1, width) if len(a) == n_mvs else np.zeros((n_mvs, width), dtype)
            b = b.reshape(-1, width)
        return np.concatenate([a, b])

    return PointCloud(
        points_xyz=cat(mvs.points_xyz, X[sel], np.float32, 3),
        normals=cat(mvs.normals, np.asarray(aux.normals).reshape(-1, 3)[sel], np.float32, 3),
        colors=cat(mvs.colors, np.asarray(aux.colors).reshape(-1, 3)[sel], np.uint8, 3),
        score=cat(
            mvs.score if len(mvs.score) == n_mvs else np.zeros(n_mvs),
            np.asarray(aux.score)[sel],
            np.float32,
        ),
        source=np.concatenate([np.zeros(n_mvs, np.int8), src[sel]]),
        vis_offsets=vis_offsets,
        vis_views=vis_views.astype(np.int32),
        names=list(mvs.names),
        units=mvs.units,
    )


def write_cloud_ply_with_source(cloud: PointCloud, path: Path) -> Path:
    """``dense.ply`` of fuse=depth (:func:`tasks.fusion.depth.write_cloud_ply`) plus
    ``uchar source`` (0 MVS, 1 depth camera, 2 stereo; 0 when the cloud has none)."""
    n = len(np.asarray(cloud.points_xyz).reshape(-1, 3))
    src = np.asarray(cloud.source, np.uint8).reshape(-1)
    src = src if len(src) == n else np.zeros(n, np.uint8)
    return fuse.write_cloud_ply(
        cloud,
        path,
        extra={"source": src},
        comments=["source: 0 MVS, 1 depth camera, 2 stereo"],
    )


def source_shares(cloud: PointCloud) -> dict:
    """``dense.source.<name>`` (share of the points) and ``dense.source.<name>_points``."""
    src = np.asarray(cloud.source).reshape(-1)
    n = len(src)
    out = {}
    for code, name in SOURCE_NAMES.items():
        k = int((src == code).sum())
        out[f"dense.source.{name}_points"] = k
        out[f"dense.source.{name}"] = k / n if n else float("nan")
    return out


# ------------------------------------------------------------------------------------------
# Stage wiring
# ------------------------------------------------------------------------------------------


def used_view_maps(maps: Sequence, selection) -> tuple[list, int]:
    """The auxiliary maps (depth-camera frames, stereo maps) of the views the run uses.

    A map belongs to the view of its ``name``; it is kept when that view is in
    ``selection.used`` (:class:`~tasks.core.artifacts.ViewSelection`) and not ``held_out``, so no
    held-out view contributes geometry to the cloud (and through it to the mesh the held-out
    views are then compared against).  A map whose name is no view of the selection is left
    out too.  With no selection, or an empty ``used``, every map is kept.  Returns
    ``(kept maps, number left out)``.
    """
    maps = list(maps)
    if selection is None:
        return maps, 0
    used = np.asarray(getattr(selection, "used", np.zeros(0, bool)), bool).reshape(-1)
    names = list(getattr(selection, "names", []) or [])
    if used.size == 0 or len(names) != used.size:
        return maps, 0
    held = np.asarray(getattr(selection, "held_out", np.zeros(0, bool)), bool).reshape(-1)
    if held.size == used.size:
        used = used & ~held
    ok = {n for n, u in zip(names, used) if u}
    kept = [m for m in maps if m.name in ok]
    return kept, len(maps) - len(kept)


@task("fuse.hybrid", version=VERSION["hybrid"], reads=HYBRID_READS)
def hybrid_task(
    params,
    mvs: PointCloud,
    depth_maps: list,
    images: list,
    model: SparseModel,
    selection,
    frames: list | None = None,
    stereo: list | None = None,
    stereo_scale: Metrics | None = None,
    progress=None,
) -> PointCloud:
    """Task ``fuse.hybrid``: the auxiliary maps of the views in use into the MVS cloud;
    InputError when the result has no point.

    ``frames`` (depth camera) and ``stereo`` / ``stereo_scale`` are given when
    ``use_depth_camera`` / ``use_stereo`` put them in use (the planner's choice).
    """
    t0 = time.perf_counter()
    index = {n: i for i, n in enumerate(model.names)}
    by_name = {im.name: im for im in images}
    aux_maps, aux_cols, aux_src, aux_view = [], [], [], []

    def colour(name: str, K_grid, shape):
        im, i = by_name.get(name), index.get(name)
        if im is None or not im.ok or i is None:
            return None
        K = np.asarray(model.K[i], np.float64)
        rgb = undistort_rgb(im.rgb, K, model.dist[i] if len(model.dist) else None)
        return resample_colour(rgb, K, K_grid, shape)

    frames, dropped = used_view_maps(frames or [], selection)
    stereo, dropped_st = used_view_maps(stereo or [], selection)
    if dropped or dropped_st:
        log.info(
            "fuse=hybrid: %d depth-camera frames and %d stereo maps of views not in use "
            "(held out or outside views.subset) left out",
            dropped,
            dropped_st,
        )
    for dm in frames:
        z = np.asarray(dm.depth_z_m)
        if z.size == 0 or not np.isfinite(np.asarray(dm.cam_from_world)).all():
            continue  # a frame the depth camera stage could not register
        aux_maps.append(dm)
        aux_cols.append(colour(dm.name, dm.K, z.shape))
        aux_src.append(SOURCE_DEPTH_CAMERA)
        aux_view.append(index.get(dm.name, -1))
    if stereo:
        s = float(stereo_scale.values["dense.stereo.model_per_m"])
        units = "m" if model.metric else "model"
        for sd in stereo:
            i = index.get(sd.name)
            if i is None or not model.registered[i]:
                log.warning("fuse=hybrid: stereo view %s is not in the SfM model: skipped", sd.name)
                continue
            dm = stereo_to_model(
                sd,
                model.cam_from_world[i],
                s,
                float(params["stereo_min_confidence"]),
                units,
                int(params["stereo_stride"]),
            )
            aux_maps.append(dm)
            aux_cols.append(colour(sd.name, dm.K, dm.depth_z_m.shape))
            aux_src.append(SOURCE_STEREO)
            aux_view.append(i)
    cloud = hybrid_fusion(
        mvs,
        depth_maps,
        aux_maps,
        aux_cols,
        aux_src,
        params,
        roi_of(selection),
        aux_view,
        progress,
    )
    if not len(cloud.points_xyz):
        n_mvs = len(mvs.points_xyz)
        mvs_part = (
            f"all {n_mvs} MVS points lie where the depth camera sees through them "
            "(fuse.mvs_contradict_rel)"
            if n_mvs
            else "the MVS cloud is empty"
        )
        raise InputError(
            f"fuse.hybrid: the fused cloud has 0 points: {mvs_part}, and none of the "
            f"{len(aux_maps)} depth-camera / stereo maps in use gave a consistent point "
            f"(fuse.aux_min_views={params['aux_min_views']} must agree; are the maps "
            "registered to the model?)"
        )
    shares = source_shares(cloud)
    log.info(
        "fuse=hybrid: %d points (MVS %.1f %%, depth camera %.1f %%, stereo %.1f %%) in %.1f s",
        len(cloud.points_xyz),
        100 * shares["dense.source.mvs"],
        100 * shares["dense.source.depth_camera"],
        100 * shares["dense.source.stereo"],
        time.perf_counter() - t0,
    )
    return cloud


@task("dense.metrics", version="hybrid-" + VERSION["metrics"], reads=METRICS_READS)
def metrics_task(
    params,
    cloud: PointCloud,
    model: SparseModel,
    meta: DatasetMeta,
    selection,
    depth_maps: list,
    renders: list | None = None,
    mvs_metrics: Metrics | None = None,
) -> Metrics:
    """Task ``dense.metrics`` of fuse=hybrid: ``dense.*`` of the hybrid cloud, the source
    shares and, with ``compare_mvs``, the MVS cloud's own ``dense.*`` as ``dense.mvs_only.*``
    (``mvs_metrics``: fuse=depth's ``dense.metrics`` task)."""
    values = fuse.metrics_task(params, cloud, model, meta, selection, depth_maps, renders).values
    values.update(source_shares(cloud))
    if params["compare_mvs"] and mvs_metrics is not None:
        for k, v in mvs_metrics.values.items():
            if k.startswith("dense."):
                values["dense.mvs_only." + k[len("dense.") :]] = v
    return Metrics(values=values)


def export_cloud(cloud: PointCloud, run_dir: Path) -> dict:
    write_cloud_ply_with_source(cloud, Path(run_dir) / "dense.ply")
    return {"dense": "dense.ply"}


def _use(cfg: dict, key: str, g, stage: str, option: str) -> bool:
    flag = _use_flag(cfg[key], key)
    if flag == "false":
        return False
    if flag == "true" and not g.configured(stage):
        raise PlanError(f"fuse.{key}=true but no {stage} stage is configured (add {option})")
    return g.configured(stage)


def plan_hybrid(cfg: dict, g) -> FuseOutput:
    """``fuse.points`` (MVS, as fuse=depth), ``fuse.hybrid``, then ``dense.metrics``."""
    for key in ("use_depth_camera", "use_stereo"):
        _use_flag(cfg[key], key)
    _check_support(cfg["support_voxels"])
    use_dc = _use(cfg, "use_depth_camera", g, "depth_camera", "depth_camera=default")
    use_st = _use(cfg, "use_stereo", g, "stereo", "stereo=sgbm")
    if not (use_dc or use_st):
        raise PlanError(
            "fuse=hybrid adds depth-camera or stereo points where MVS has none, but neither "
            "is in use: add depth_camera=default and/or stereo=sgbm (and leave "
            "fuse.use_depth_camera / fuse.use_stereo at auto or true)"
        )
    mvs_plan = fuse.plan_mvs_inputs(g, "hybrid")
    depth_maps = list(mvs_plan.depth_maps.values())
    ingest = g.stage("ingest")
    # fuse=depth's own task: the same key, so the MVS cloud is shared with fuse=depth runs
    mvs = fuse.plan_points(g, mvs_plan)
    inputs = {
        "mvs": mvs,
        "depth_maps": depth_maps,
        "images": list(ingest.images.values()),
        "model": mvs_plan.model,
        "selection": mvs_plan.selection,
    }
    described = []
    if use_dc:
        dc = g.stage("depth_camera")
        inputs["frames"] = list(dc.frames.values())
        described.append(f"{len(dc.frames)} depth-camera frames")
    if use_st:
        st = g.stage("stereo")
        if not st.depths:
            raise PlanError("fuse=hybrid: the stereo stage gives no depth maps ('depths')")
        stereo = list(st.depths.values())
        scale_inputs = {"stereo": stereo, "model": mvs_plan.model, "depth_maps": depth_maps}
        if use_dc:
            scale_inputs["scale"] = g.stage("depth_camera").scale
        inputs["stereo"] = stereo
        inputs["stereo_scale"] = g.task(
            stereo_scale_task,
            inputs=scale_inputs,
            exports=export_metrics,
            describes=f"{len(stereo)} stereo maps",
        )
        described.append(f"{len(stereo)} stereo maps")
    cloud = g.task(
        hybrid_task,
        inputs=inputs,
        exports=export_cloud,
        describes=f"MVS cloud of {len(depth_maps)} depth maps + " + ", ".join(described),
    )
    m_inputs = mvs_plan.metrics_inputs()
    if cfg["compare_mvs"]:
        # fuse=depth's dense.metrics (same key): the MVS-only figures beside the hybrid ones
        m_inputs["mvs_metrics"] = g.task(
            fuse.metrics_task,
            inputs={"cloud": mvs, **m_inputs},
            label="dense.metrics[mvs_only]",
            describes="MVS cloud",
        )
    metrics = g.task(
        metrics_task,
        inputs={"cloud": cloud, **m_inputs},
        exports=export_metrics,
        describes="hybrid point cloud",
    )
    return FuseOutput(cloud=cloud, metrics=metrics, mvs_cloud=mvs)
