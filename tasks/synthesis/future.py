"""``future=mpi | dibr``: the next frame of an RGB-D sequence predicted before it arrives.

Frame-rate upsampling for teleoperation (``../shared/METHODS.md``, "Novel and future views"):
from frames f(n - gap) and f(n) with their depth and camera poses, and the next camera pose
T(n + 1), predict f(n + 1):

0. where the poses are evidently off (an estimated trajectory's error: the whole static scene
   seems to move between the frames), f(n - gap)'s camera re-estimated from f(n)'s points
   and their optical flow (``align``, :func:`tasks.core.motion.align_earlier`);
1. what moved between f(n - gap) and f(n): moving segments of f(n) and a rigid motion each,
   from depth and dense optical flow (:func:`tasks.core.motion.estimate_motions`; per
   *segment*, the stage knows no object identities);
2. each motion extrapolated to n + 1 at constant velocity: the segment's centroid moves on at
   its velocity and the segment turns on about it (``extrapolation=centroid``,
   :func:`tasks.core.motion.extrapolate_about`), or a constant screw motion
   (``twist``, :func:`tasks.core.motion.extrapolate`; worse for a rolling ball);
3. f(n) split into layers: its static pixels, and each moving segment; f(n - gap)'s static
   pixels as a third kind of layer, which fills what f(n) does not see (the background an
   object uncovers as it moves on, and what the camera's motion reveals);
4. every layer warped to T(n + 1): ``mpi`` builds the layer's multi-plane image (``n_planes``
   planes uniform in inverse depth between its nearest and farthest depth, each pixel on its
   nearest plane with alpha 1) and warps each plane by its homography, compositing back to
   front with "over" (:func:`tasks.core.warp.render_mpi`); ``dibr`` forward-warps the layer's
   depth with a z-buffer and fetches its colours backwards
   (:func:`tasks.core.warp.forward_warp_depth`, :func:`~tasks.core.warp.backward_colour`).
   A segment's motion M is applied by warping its layer from the virtual camera
   T(n) M^-1: the moved points seen from there are where T(n) saw them before;
5. the layers composited per pixel by depth (the nearest layer of f(n) that covers the pixel;
   f(n - gap)'s layer only where none does), the holes that remain filled from their
   surroundings (push-pull, :func:`tasks.core.warp.fill_holes`);
6. where f(n)'s static layer and f(n - gap)'s both see a pixel, at depths within
   ``depth_tol`` of each other, f(n - gap)'s colour mixed in with the weight ``blend``
   exp(-(d / ``blend_sigma``)^2), d the two colours' mean absolute difference (grey levels):
   two observations of one surface, whose resampling (an MPI's plane quantisation, the
   bilinear fetch) and sensor errors are independent, averaged where they agree, f(n) alone
   where they do not (a pose error, a reflection that moved, what moved).  On
   livingroom1_micro (its 208 predicted frames) this took the prediction from level with the
   static warp to ahead of it (README, "Moving scenes"); ``blend=0``: f(n - gap) fills holes
   only.

Baselines in the same task: ``hold`` repeats f(n) (what a teleoperation link shows until the
next frame arrives), ``static`` warps the whole of f(n) to T(n + 1) as if nothing moved (the
same renderer, one layer, holes filled).

Scores (``future.score[<frame>]``, against the real f(n + 1)): PSNR, SSIM (skimage, RGB,
``ssim_window``) and RMSE (8-bit sRGB levels) over the whole frame and over the moving
objects' pixels (where the built-in scene's ground-truth object ids of the real f(n + 1) are
a moving object; SSIM: the map over the whole frame averaged over those pixels), for the
prediction and both baselines.  Metrics (names in ``../shared/DESIGN.md``): ``future.psnr_db``,
``future.ssim``, ``future.rmse``, ``future.moving.*``, ``future.hold.*``,
``future.hold.moving.*``, ``future.static.*``, ``future.static.moving.*`` (means over the
predicted frames), per frame ``future.<frame>.*``, and ``future.frames``,
``future.segments`` (mean moving segments found per frame), ``future.aligned`` (the share of
frames whose f(n - gap) camera was corrected, ``align``), ``future.seconds`` (mean
prediction time per frame).  Pictures: ``future/<frame>.png`` (predicted | real | error, and
below: static warp | hold | its error) and ``future/psnr.png`` (PSNR over the sequence).

Depth (``depth``): ``ground_truth`` (the built-in scenes' rendered depth), ``depth_camera``
(the simulated depth camera of the renders, or the RGB-D folder's frames, resampled onto the
colour grid), ``densify`` (the densify stage's depth maps, e.g. the plane sweep over
neighbouring frames), ``depth_align`` (relative depth made metric by the depth_align stage).
Cameras: the dataset's poses (renders, or the RGB-D trajectory).  Unknown depth (a filtered
plane sweep's textureless walls, a depth camera's dropouts) is filled first
(``fill_depth``, :func:`fill_depth`: push-pull in inverse depth), as every layer warped from
a map with holes would have the same holes: the plane sweep's prediction on the built-in
scene went from 13.5 to 26.7 dB with it.

The prediction task reads the target frame's camera only (its K and pose; never its
pixels); the score task compares.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.artifacts import Artifact, Metrics
from pipeline.artifacts import empty as _empty
from pipeline.graph import PlanError
from pipeline.taskdef import schema, task
from tasks.core.evaluation import side_by_side
from tasks.core.geometry import backproject_map, check_pose, project_uvz, rotation_angle_deg
from tasks.core.image import write_picture
from tasks.core.motion import (
    Frame,
    align_earlier,
    dense_flow,
    estimate_motions,
    extrapolate,
    extrapolate_about,
    to_matrix,
)
from tasks.core.outputs import FutureOutput
from tasks.core.warp import (
    Source,
    backward_colour,
    build_mpi,
    depth_on_image_grid,
    fill_holes,
    forward_warp_depth,
    mpi_plane_depths,
    push_pull,
    render_mpi,
)

log = logging.getLogger(__name__)

DEFAULT_PARAMS: dict = {
    # ground_truth (renders) | depth_camera (renders' simulated camera, RGB-D frames) |
    # densify (the densify stage's depth maps) | depth_align (the depth_align stage's maps)
    "depth": "ground_truth",
    "gap": 2,  # f(n + 1) is predicted from f(n - gap) and f(n)
    "fill_depth": True,  # unknown depth filled from its surroundings (push-pull) first
    "motion": True,  # false: no motion estimated (the prediction is the static warp + fill)
    # f(n - gap)'s camera re-estimated from f(n)'s points and the flow where the poses are evidently
    # off (an estimated trajectory's error), so that a static scene does not seem to move
    "align": True,
    # constant velocity of: centroid (each segment's centroid moves at constant velocity, the
    # segment turns at constant angular velocity about it) | twist (a constant screw motion)
    "extrapolation": "centroid",
    "n_planes": 32,  # mpi: planes per layer, uniform in inverse depth
    "min_alpha": 0.5,  # mpi: a layer covers a target pixel where its alpha reaches this
    # relative depth agreement: dibr's backward colour fetch, and the blend (step 6)
    "depth_tol": 0.02,
    # step 6: the largest weight of f(n - gap)'s colour where it and f(n)'s see one surface and
    # agree (0: f(n - gap) only fills what f(n) does not see), and the colour difference
    # (mean absolute, grey levels 0..255) at which that weight has fallen to 1/e of it
    "blend": 0.35,
    "blend_sigma": 12.0,
    "flow_preset": "medium",  # OpenCV DIS optical flow preset: ultrafast | fast | medium
    "min_motion_m": 0.005,  # a pixel moved: 3D displacement > this + rel_motion * depth
    "rel_motion": 0.005,
    "min_pixels": 150,  # smallest moving segment (pixels at the frame's size)
    "ransac_threshold_m": 0.005,  # rigid fit inliers (metres)
    "band_px": 6,  # pixels around a segment re-labelled by the motion that explains them
    "ssim_window": 7,  # skimage structural_similarity win_size (odd, >= 3)
    "error_gain": 4.0,  # the error picture shows |predicted - real| times this
    "max_frames": 0,  # predict at most this many frames (the first ones); 0: all
}
PREDICT_KEYS = (
    "depth", "gap", "fill_depth", "motion", "align", "extrapolation", "n_planes", "min_alpha",
    "depth_tol", "blend", "blend_sigma", "flow_preset", "min_motion_m", "rel_motion", "min_pixels",
    "ransac_threshold_m", "band_px",
)  # fmt: skip
SCORE_KEYS = ("ssim_window", "error_gain")
DEPTHS = ("ground_truth", "depth_camera", "densify", "depth_align")
VERSION = {"predict": "4", "score": "2", "metrics": "1"}


# ------------------------------------------------------------------------------------------
# Prediction (pure functions)
# ------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Layer:
    """Pixels of one frame warped together: ``depth_z_m`` NaN outside the layer; ``pose`` the
    (3, 4) camera the layer is warped from (the frame's, or T M^-1 for a moving segment)."""

    rgb: np.ndarray
    depth_z_m: np.ndarray
    K: np.ndarray
    pose: np.ndarray


def _compose(pose: np.ndarray, M: np.ndarray) -> np.ndarray:
    """(3, 4) ``pose`` @ ``M`` ((4, 4))."""
    return (to_matrix(pose) @ to_matrix(M))[:3]


def render_layer(layer: Layer, K, pose, width: int, height: int, method: str, p: dict):
    """One layer at the target camera: ``(rgb (H, W, 3) float32, covered (H, W) bool,
    depth (H, W) float32)``."""
    d = np.asarray(layer.depth_z_m, np.float32)
    finite = d[np.isfinite(d) & (d > 0)]
    empty = (np.zeros((height, width, 3), np.float32), np.zeros((height, width), bool),
             np.full((height, width), np.nan, np.float32))  # fmt: skip
    if finite.size < 16:
        return empty
    if method == "mpi":
        near, far = np.percentile(finite, [0.5, 99.5])
        far = max(float(far), float(near) * 1.001)
        planes = mpi_plane_depths(float(near), far, int(p["n_planes"]))
        idx = build_mpi(d, planes)
        acc, a, z = render_mpi(layer.rgb, idx, planes, layer.K, layer.pose, K, pose, width,
                               height)  # fmt: skip
        covered = a >= float(p["min_alpha"])
        with np.errstate(invalid="ignore", divide="ignore"):
            col = np.where(covered[..., None], acc / np.maximum(a, 1e-6)[..., None], 0.0)
        return col.astype(np.float32), covered, np.where(covered, z, np.nan).astype(np.float32)
    zt = forward_warp_depth(d, layer.K, layer.pose, K, pose, width, height)
    src = Source("layer", layer.rgb, layer.K, d, layer.K, layer.pose)
    col, vis = backward_colour(src, zt, K, pose, float(p["depth_tol"]))
    return col.astype(np.float32), vis, np.where(vis, zt, np.nan).astype(np.float32)


def composite(rendered: list, groups: list[int], blend: tuple | None = None):
    """Per pixel the nearest covering layer of the lowest group that covers it.

    ``rendered``: [(rgb, covered, depth)] as :func:`render_layer` gives; ``groups``: the
    priority of each (0 first); ``blend``: None, or ``(source, into, weight, sigma,
    depth_tol)``: where layer ``into`` wins and layer ``source`` covers the pixel at a depth
    within ``depth_tol`` (relative) of it, ``source``'s colour is mixed in with the weight
    ``weight`` exp(-(d / sigma)^2), d the mean absolute difference of the two colours (grey
    levels; step 6 of the module doc).  Returns ``(rgb (H, W, 3) uint8 holes filled,
    covered)``."""
    h, w = rendered[0][1].shape
    best = np.full((h, w), np.inf, np.float32)
    best_group = np.full((h, w), np.iinfo(np.int32).max, np.int32)
    winner = np.full((h, w), -1, np.int32)
    out = np.zeros((h, w, 3), np.float32)
    for i, ((col, cov, z), grp) in enumerate(zip(rendered, groups, strict=True)):
        zz = np.where(cov, np.nan_to_num(z, nan=np.inf), np.inf)
        take = cov & ((grp < best_group) | ((grp == best_group) & (zz < best)))
        out[take] = col[take]
        best[take] = zz[take]
        best_group[take] = grp
        winner[take] = i
    if blend is not None and float(blend[2]) > 0:
        source, into, weight, sigma, tol = blend
        col_s, cov_s, z_s = rendered[source]
        with np.errstate(invalid="ignore"):
            both = (winner == into) & cov_s & (np.abs(z_s - best) <= float(tol) * best)
        d = np.abs(col_s - out).mean(axis=2)
        wt = np.where(both, float(weight) * np.exp(-((d / float(sigma)) ** 2)), 0.0)
        out += wt[..., None].astype(np.float32) * (col_s - out)
    covered = best_group < np.iinfo(np.int32).max
    rgb = np.clip(np.rint(out), 0, 255).astype(np.uint8)
    return fill_holes(rgb, covered), covered


@dataclass
class Prediction:
    """``rgb`` predicted f(n + 1), ``covered`` pixels some layer saw; ``static_rgb`` the static
    warp baseline; ``segments`` [{pixels, inliers, median_error_m, angle_deg, translation_m}] the
    motions found (per frame of time)."""

    rgb: np.ndarray
    covered: np.ndarray
    static_rgb: np.ndarray
    static_covered: np.ndarray
    segments: list = field(default_factory=list)
    moving_mask: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), bool))
    aligned: bool = False  # f(n - gap)'s camera corrected (:func:`tasks.core.motion.align_earlier`)


def predict_frame(a: Frame, b: Frame, K, pose, time_c: float, width: int, height: int,
                  method: str, p: dict) -> Prediction:  # fmt: skip
    """f at time ``time_c`` from frames ``a`` and ``b`` (module doc, steps 0 to 5)."""
    pose = check_pose(pose)
    motions, aligned, preset = [], False, str(p["flow_preset"])
    # the flow from f(n) to f(n - gap) serves both the alignment and the motion step
    flow_ba = dense_flow(b.rgb, a.rgb, preset) if p["align"] or p["motion"] else None
    if p["align"]:
        fit = align_earlier(a, b, flow_ba)
        a, aligned = fit.frame, fit.applied
    if p["motion"]:
        motions = estimate_motions(
            a, b, float(p["min_motion_m"]), float(p["rel_motion"]), int(p["min_pixels"]),
            float(p["ransac_threshold_m"]), int(p["band_px"]), preset,
            flows=(flow_ba, dense_flow(a.rgb, b.rgb, preset)),
        )  # fmt: skip
    dt_ab, dt = float(b.time - a.time), float(time_c - b.time)
    moving = np.zeros(b.depth_z_m.shape, bool)
    layers, groups, segs = [], [], []
    X_b = backproject_map(b.depth_z_m, b.K, b.cam_from_world) if motions else None
    for s in motions:
        if p["extrapolation"] == "centroid":  # the segment's centroid as the body point
            centre = np.nanmedian(X_b[s.mask], axis=0)
            step = extrapolate_about(s.motion, centre, dt_ab, dt)  # world motion, b to c
        else:
            step = extrapolate(s.motion, dt_ab, dt)
        moving |= s.mask
        layers.append(Layer(b.rgb, np.where(s.mask, b.depth_z_m, np.nan), b.K,
                            _compose(b.cam_from_world, np.linalg.inv(step))))  # fmt: skip
        groups.append(0)
        per_frame = extrapolate(s.motion, dt_ab, 1.0)
        segs.append({
            "pixels": s.n_pixels, "inliers": s.inliers, "median_error_m": s.median_error_m,
            "angle_deg": rotation_angle_deg(per_frame[:3, :3]),
            "translation_m": [float(x) for x in per_frame[:3, 3]],
        })  # fmt: skip
    layers.insert(0, Layer(b.rgb, np.where(moving, np.nan, b.depth_z_m), b.K, b.cam_from_world))
    groups.insert(0, 0)
    # f(n - gap), without what moved (f(n)'s moving pixels moved back into it by their motions)
    a_moving = _moved_in_a(a, b, motions)
    layers.append(Layer(a.rgb, np.where(a_moving, np.nan, a.depth_z_m), a.K, a.cam_from_world))
    groups.append(1)
    rendered = [render_layer(lay, K, pose, width, height, method, p) for lay in layers]
    # f(n - gap)'s colour mixed into f(n)'s static layer where both see one surface (step 6)
    mix = (len(layers) - 1, 0, float(p["blend"]), float(p["blend_sigma"]), float(p["depth_tol"]))
    rgb, covered = composite(rendered, groups, mix)
    if motions:
        whole = Layer(b.rgb, b.depth_z_m, b.K, b.cam_from_world)
        static_rgb, static_cov = composite([render_layer(whole, K, pose, width, height, method,
                                                         p)], [0])  # fmt: skip
    else:  # nothing moved: the static warp is the first layer alone
        static_rgb, static_cov = composite([rendered[0]], [0])
    return Prediction(rgb, covered, static_rgb, static_cov, segs, moving, aligned)


def _moved_in_a(a: Frame, b: Frame, motions: list) -> np.ndarray:
    """(H, W) bool pixels of ``a`` on what moved: b's segment pixels moved back by their
    motion's inverse into ``a``'s camera, splatted and dilated by 2 pixels."""
    import cv2

    h, w = a.depth_z_m.shape
    out = np.zeros((h, w), np.uint8)
    if not motions:
        return out.astype(bool)
    X = backproject_map(b.depth_z_m, b.K, b.cam_from_world)
    pa = check_pose(a.cam_from_world)
    K = np.asarray(a.K, np.float64)
    for s in motions:
        Minv = np.linalg.inv(s.motion)
        P = X[s.mask]
        P = P[np.isfinite(P).all(axis=1)] @ Minv[:3, :3].T + Minv[:3, 3]
        u, v, z = project_uvz(K, pa, P)
        ok = z > 1e-6
        u, v = np.rint(u[ok]).astype(int), np.rint(v[ok]).astype(int)
        inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
        out[v[inside], u[inside]] = 1
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5))
    return cv2.dilate(cv2.morphologyEx(out, cv2.MORPH_CLOSE, k), k).astype(bool)


# ------------------------------------------------------------------------------------------
# Scores (pure functions)
# ------------------------------------------------------------------------------------------


def scores(pred: np.ndarray, real: np.ndarray, mask: np.ndarray | None, ssim_window: int) -> dict:
    """``{psnr_db, ssim, rmse}`` of (H, W, 3) uint8 ``pred`` against ``real`` over ``mask``
    (all pixels: None).  RMSE in 8-bit levels over the RGB values; SSIM: skimage's map over
    the whole frame (RGB, data range 255) averaged over the mask."""
    from skimage.metrics import structural_similarity

    p, r = np.asarray(pred, np.float64), np.asarray(real, np.float64)
    m = np.ones(p.shape[:2], bool) if mask is None else np.asarray(mask, bool)
    if not m.any():
        return {"psnr_db": float("nan"), "ssim": float("nan"), "rmse": float("nan")}
    mse = float(np.mean((p[m] - r[m]) ** 2))
    _, smap = structural_similarity(r, p, channel_axis=2, data_range=255.0,
                                    win_size=int(ssim_window), full=True)  # fmt: skip
    return {
        "psnr_db": float("inf") if mse == 0 else float(10.0 * np.log10(255.0**2 / mse)),
        "ssim": float(smap.mean(axis=2)[m].mean()),
        "rmse": float(np.sqrt(mse)),
    }


# ------------------------------------------------------------------------------------------
# Artifacts and tasks
# ------------------------------------------------------------------------------------------


@dataclass
class FuturePrediction(Artifact, stored_as="future_prediction"):
    """Frame ``name`` predicted from ``inputs`` [f(n - gap), f(n)]: ``rgb`` (H, W, 3) uint8,
    ``covered`` (H, W) bool (before hole filling), ``static_rgb`` the static-warp baseline,
    ``hold_rgb`` f(n), ``segments`` the motions found (per frame of time, world frame)."""

    name: str
    inputs: list = field(default_factory=list)
    rgb: np.ndarray = _empty(0, 0, 3, dtype=np.uint8)
    covered: np.ndarray = _empty(0, 0, dtype=bool)
    static_rgb: np.ndarray = _empty(0, 0, 3, dtype=np.uint8)
    hold_rgb: np.ndarray = _empty(0, 0, 3, dtype=np.uint8)
    moving_mask: np.ndarray = _empty(0, 0, dtype=bool)  # f(n)'s pixels found moving
    segments: list = field(default_factory=list)
    seconds: float = 0.0  # the prediction itself (motion, layers, warps), not the reads
    aligned: bool = False  # f(n - gap)'s camera re-estimated (tasks.core.motion.align_earlier)


@dataclass
class FutureScore(Artifact, stored_as="future_score"):
    """Scores of one predicted frame (``values``: metric name without the ``future.<frame>.``
    prefix -> number) and its picture ``panel``."""

    name: str
    values: dict = field(default_factory=dict)
    panel: np.ndarray = _empty(0, 0, 3, dtype=np.uint8)


def _camera(node_value) -> tuple[np.ndarray, np.ndarray]:
    """(K, cam_from_world) of a RenderedView, DepthFrame or DepthMap."""
    return np.asarray(node_value.K, np.float64), check_pose(node_value.cam_from_world)


def frame_from(view, depth, kind: str, time_index: float, fill: bool = True) -> Frame:
    """A :class:`Frame` from a colour artifact and a depth artifact (``kind`` of
    :data:`DEPTHS`): a RenderedView for both (ground_truth, depth_camera), or an
    ImageArtifact with a DepthFrame (RGB-D folders) or a DepthMap; ``fill``: unknown depth
    filled (:func:`fill_depth`)."""
    rgb = np.asarray(view.rgb)
    h, w = rgb.shape[:2]
    if kind == "ground_truth":
        K, pose = _camera(depth)
        d = np.asarray(depth.depth_z_m, np.float32)
    elif kind == "depth_camera" and hasattr(depth, "depth_camera_mm"):
        K, pose = _camera(depth)
        mm = np.asarray(depth.depth_camera_mm, np.float32)
        d = depth_on_image_grid(np.where(mm > 0, mm / 1000.0, np.nan), depth.K_depth, K, w, h)
    else:  # DepthFrame (depth_m, K of the depth grid) or DepthMap (depth_z_m, K)
        Kd, pose = _camera(depth)
        raw = depth.depth_m if hasattr(depth, "depth_m") else depth.depth_z_m
        # the colour camera: the render's, else the depth grid's K scaled to the image
        K = np.asarray(getattr(view, "K", None), np.float64) if hasattr(view, "K") else None
        if K is None or K.shape != (3, 3):
            sx, sy = w / raw.shape[1], h / raw.shape[0]
            K = np.diag([sx, sy, 1.0]) @ Kd
            K[0, 2], K[1, 2] = (Kd[0, 2] + 0.5) * sx - 0.5, (Kd[1, 2] + 0.5) * sy - 0.5
        d = depth_on_image_grid(np.asarray(raw, np.float32), Kd, K, w, h)
    if not np.isfinite(pose).all():
        raise ValueError(f"frame {getattr(view, 'name', '?')}: no camera pose (a trajectory "
                         "is needed to predict frames)")  # fmt: skip
    if fill:
        d = fill_depth(d)
    return Frame(str(view.name), rgb, d, K, pose, float(time_index))


def fill_depth(depth_z_m: np.ndarray) -> np.ndarray:
    """(H, W) float32 depth with its unknown pixels (NaN, <= 0) filled from their
    surroundings by push-pull in inverse depth (as :func:`tasks.core.warp.fill_holes` does
    for colour): a depth map with holes (a filtered plane sweep's textureless walls, a depth
    camera's dropouts) would otherwise leave holes in every layer warped from it.  Known
    pixels are kept; nothing known: returned as is."""
    d = np.asarray(depth_z_m, np.float32)
    known = np.isfinite(d) & (d > 0)
    if known.all() or not known.any():
        return d
    inv = np.where(known, 1.0 / np.where(known, d, 1.0), 0.0).astype(np.float32)
    fill = push_pull(inv, known)
    out = d.copy()
    with np.errstate(divide="ignore"):
        out[~known] = 1.0 / fill[~known]
    out[~np.isfinite(out) | (out <= 0)] = np.nan
    return out


@task("future.predict", version=VERSION["predict"], reads=PREDICT_KEYS)
def _predict_task(params, a_view, a_depth, b_view, b_depth, target) -> FuturePrediction:
    """f(n + 1) from f(n - gap) and f(n); ``target`` is read for its camera only."""
    p = dict(params)
    ta, tb, tc = (float(params[k]) for k in ("time_a", "time_b", "time_c"))
    a = frame_from(a_view, a_depth, p["depth"], ta, bool(p["fill_depth"]))
    b = frame_from(b_view, b_depth, p["depth"], tb, bool(p["fill_depth"]))
    if p["depth"] in ("ground_truth", "depth_camera") and hasattr(target, "depth_camera_mm"):
        K, pose = _camera(target)
    else:  # a DepthFrame or DepthMap: its pose; the colour camera is the sequence's
        _, pose = _camera(target)
        K = b.K
    h, w = b.rgb.shape[:2]
    t0 = time.perf_counter()
    pred = predict_frame(a, b, K, pose, tc, w, h, str(params["method"]), p)
    seconds = time.perf_counter() - t0
    return FuturePrediction(
        name=str(params["target"]), inputs=[a.name, b.name], rgb=pred.rgb, covered=pred.covered,
        static_rgb=pred.static_rgb, hold_rgb=np.asarray(b.rgb), moving_mask=pred.moving_mask,
        segments=pred.segments, seconds=float(seconds), aligned=bool(pred.aligned),
    )  # fmt: skip


def moving_pixels(real, moving_ids: list) -> np.ndarray | None:
    """(H, W) bool pixels of the real frame on a moving object (ground-truth object ids of a
    built-in scene's render); None when the frame has no ids or nothing moves."""
    ids = np.asarray(getattr(real, "object_id", np.zeros((0, 0))))
    if ids.size == 0 or not moving_ids:
        return None
    return np.isin(ids, np.asarray(moving_ids, ids.dtype))


@task("future.score", version=VERSION["score"], reads=SCORE_KEYS)
def _score_task(params, prediction: FuturePrediction, real) -> FutureScore:
    truth = np.asarray(real.rgb)
    win = int(params["ssim_window"])
    mask = moving_pixels(real, list(params["moving_ids"]))
    values: dict = {}
    for prefix, img in (("", prediction.rgb), ("hold.", prediction.hold_rgb),
                        ("static.", prediction.static_rgb)):  # fmt: skip
        for k, v in scores(img, truth, None, win).items():
            values[f"{prefix}{k}"] = v
        if mask is not None and mask.any():
            for k, v in scores(img, truth, mask, win).items():
                values[f"{prefix}moving.{k}"] = v
    values["coverage"] = float(np.mean(prediction.covered))
    values["segments"] = len(prediction.segments)
    values["aligned"] = float(prediction.aligned)
    values["seconds"] = float(prediction.seconds)
    g, every = float(params["error_gain"]), np.ones(truth.shape[:2], bool)
    top = side_by_side(prediction.rgb, truth, every, g)  # predicted | real | error
    bottom = side_by_side(prediction.static_rgb, truth, every, g)
    bottom[:, truth.shape[1] : 2 * truth.shape[1]] = (
        prediction.hold_rgb
    )  # static | hold | its error
    return FutureScore(name=prediction.name, values=values, panel=np.vstack([top, bottom]))


def future_metrics(frames: list[FutureScore]) -> dict:
    """``future.*``: per-frame values and their means over the predicted frames."""
    out: dict = {}
    for f in frames:
        for k, v in f.values.items():
            out[f"future.{f.name}.{k}"] = v
    out["future.frames"] = len(frames)
    if not frames:
        return out
    names = sorted({k for f in frames for k in f.values})
    for k in names:
        vals = [f.values[k] for f in frames if k in f.values and np.isfinite(f.values[k])]
        if vals:
            out[f"future.{k}"] = float(np.mean(vals))
    return out


@dataclass
class FutureMetrics(Metrics, stored_as="future_metrics"):
    """``values`` as :class:`pipeline.artifacts.Metrics`, and the per-frame PSNR curves for
    the plot: ``frames`` names, ``curves`` {label: [dB per frame]}."""

    frames: list = field(default_factory=list)
    curves: dict = field(default_factory=dict)


@task("future.metrics", version=VERSION["metrics"], reads=("max_frames",))
def _metrics_task(params, frames: list) -> FutureMetrics:
    """The means over ``frames`` (the planner's first ``max_frames``, whose count it reads)."""
    curves = {
        "prediction": [f.values.get("psnr_db") for f in frames],
        "static warp": [f.values.get("static.psnr_db") for f in frames],
        "hold f(n)": [f.values.get("hold.psnr_db") for f in frames],
    }
    if any("moving.psnr_db" in f.values for f in frames):
        curves["prediction, moving pixels"] = [f.values.get("moving.psnr_db") for f in frames]
        curves["static warp, moving pixels"] = [f.values.get("static.moving.psnr_db")
                                                for f in frames]  # fmt: skip
    return FutureMetrics(values=future_metrics(frames), frames=[f.name for f in frames],
                         curves=curves)  # fmt: skip


def export_score(score: FutureScore, run_dir: Path) -> dict:
    if score.panel.size == 0:
        return {}
    return {f"future_{score.name}": write_picture(score.panel, run_dir,
                                                  f"future/{score.name}.png")}  # fmt: skip


def export_metrics_plot(m: FutureMetrics, run_dir: Path) -> dict:
    """``future/psnr.png``: PSNR over the sequence, prediction against the baselines (the
    values themselves go into metrics.json through the engine)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not m.frames:
        return {}
    out = Path(run_dir) / "future" / "psnr.png"
    out.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(8, 4.6), dpi=110)
    x = np.arange(len(m.frames))
    for label, ys in m.curves.items():
        y = np.array([np.nan if v is None else v for v in ys], np.float64)
        style = "--" if "moving" in label else "-"
        ax.plot(x, y, style, marker="o", ms=3, label=label)
    ax.set_xticks(x, m.frames, rotation=60, fontsize=7)
    ax.set_ylabel("PSNR (dB) against the real frame")
    ax.set_title("next-frame prediction over the sequence")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.28), ncol=3)
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
    return {"future_psnr": "future/psnr.png"}


# ------------------------------------------------------------------------------------------
# Planning
# ------------------------------------------------------------------------------------------


def _frames(cfg: dict, g) -> tuple[list[str], dict, dict, dict]:
    """Frame names in time order and, by name: the colour node, the depth node, the camera
    node (whose K and pose a prediction reads)."""
    ds = g.stage("dataset")
    names = list(ds.views)
    kind = cfg["depth"]
    if kind in ("ground_truth", "depth_camera") and ds.renders:
        if kind == "ground_truth" and not ds.ground_truth:
            raise PlanError("future.depth=ground_truth needs a built-in scene's renders")
        return names, dict(ds.renders), dict(ds.renders), dict(ds.renders)
    images = g.stage("ingest").images
    if kind == "ground_truth":
        raise PlanError("future.depth=ground_truth needs a built-in scene (dataset=dynamic); "
                        "use future.depth=depth_camera for an RGB-D folder")  # fmt: skip
    if kind == "depth_camera":
        if not ds.depth_frames:
            raise PlanError("future.depth=depth_camera needs depth frames (dataset=rgbd or a "
                            "built-in scene)")  # fmt: skip
        depth = dict(ds.depth_frames)
    elif kind == "densify":
        depth = dict(g.stage("densify").depth_maps)
    else:
        depth = dict(g.stage("depth_align").depth_maps)
    if not depth:
        raise PlanError(f"future.depth={kind}: the stage gave no depth maps")
    colour = {n: ds.renders[n] for n in names} if ds.renders else images
    return names, colour, depth, depth


def _plan(cfg: dict, g, method: str) -> FutureOutput:
    if cfg["depth"] not in DEPTHS:
        raise PlanError(f"future.depth={cfg['depth']!r}: one of {', '.join(DEPTHS)}")
    gap = int(cfg["gap"])
    if gap < 1:
        raise PlanError(f"future.gap={gap}: must be >= 1 (f(n + 1) from f(n - gap) and f(n))")
    if method == "mpi" and int(cfg["n_planes"]) < 2:
        raise PlanError(f"future.n_planes={cfg['n_planes']}: must be >= 2")
    if int(cfg["ssim_window"]) < 3 or int(cfg["ssim_window"]) % 2 == 0:
        raise PlanError(f"future.ssim_window={cfg['ssim_window']}: must be odd and >= 3")
    names, colour, depth, camera = _frames(cfg, g)
    ds = g.stage("dataset")
    moving_ids = []
    if ds.ground_truth:
        meta = g.value(ds.meta)
        moving_ids = [int(o["index"]) for o in getattr(meta, "gt_objects", []) if o.get("moving")]
    per_frame = {}
    for c in range(gap + 1, len(names)):
        a, b, t = names[c - 1 - gap], names[c - 1], names[c]
        if not all(n in colour and n in depth for n in (a, b)) or t not in camera:
            log.warning("future: frame %s skipped (a frame it needs has no colour or depth)", t)
            continue
        per_frame[t] = {
            "params": {"target": t, "time_a": c - 1 - gap, "time_b": c - 1, "time_c": c},
            "inputs": {
                "a_view": colour[a],
                "a_depth": depth[a],
                "b_view": colour[b],
                "b_depth": depth[b],
                "target": camera[t],
            },  # fmt: skip
            "describes": f"{t} predicted from {a} and {b}",
        }
    if int(cfg["max_frames"]) > 0:
        per_frame = dict(list(per_frame.items())[: int(cfg["max_frames"])])
    if not per_frame:
        raise PlanError(f"future: {len(names)} frames give nothing to predict with gap {gap} "
                        f"(need at least {gap + 2})")  # fmt: skip
    preds = g.map(_predict_task, per_frame, params={"method": method})
    real = {t: (colour[t] if t in colour else None) for t in per_frame}
    score_spec = {
        t: {
            "inputs": {"prediction": preds[t], "real": real[t]},
            "describes": f"{t}: prediction against the real frame",
        }  # fmt: skip
        for t in per_frame
    }
    scored = g.map(_score_task, score_spec, params={"moving_ids": moving_ids},
                   exports=export_score)  # fmt: skip
    metrics = g.task(_metrics_task, inputs={"frames": list(scored.values())},
                     exports=_export_all, describes=f"{len(scored)} predicted frames")  # fmt: skip
    return FutureOutput(predictions=preds, scores=scored, metrics=metrics)


def _export_all(m: FutureMetrics, run_dir: Path) -> dict:
    return export_metrics_plot(m, run_dir)


def plan_mpi(cfg: dict, g) -> FutureOutput:
    """One ``future.predict`` and one ``future.score`` task per predicted frame (layers
    warped by multi-plane images), then ``future.metrics``."""
    return _plan(cfg, g, "mpi")


def plan_dibr(cfg: dict, g) -> FutureOutput:
    """As :func:`plan_mpi`, the layers warped by DIBR (forward depth, backward colour)."""
    return _plan(cfg, g, "dibr")


FutureMpiConfig = schema("FutureMpiConfig", "tasks.synthesis.future:plan_mpi", DEFAULT_PARAMS)
FutureDibrConfig = schema("FutureDibrConfig", "tasks.synthesis.future:plan_dibr", DEFAULT_PARAMS)
CONFIGS = {("future", "mpi"): FutureMpiConfig, ("future", "dibr"): FutureDibrConfig}
