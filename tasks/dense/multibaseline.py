"""Dense stage ``densify=multibaseline``: depth maps of a rectified camera array.

Reads
    * the :class:`~tasks.core.artifacts.ViewSelection` of ``views`` (planning only: the used
      views, each view's depth range and the region of interest) and, also while planning,
      the :class:`~tasks.core.artifacts.SparseModel` of ``sfm`` (the poses, to find each view's
      neighbours in the array);
    * per reference view: its :class:`~tasks.core.artifacts.ImageArtifact`, those of its
      neighbours and the SparseModel (poses and intrinsics, model frame).

Writes, per used reference view ``<name>`` with neighbours
    * ``densify.multibaseline[<name>]``: a :class:`~tasks.core.artifacts.DepthMap` (z-depth
      ``depth_z_m`` in model units, "m" when the model is metric, NaN where unknown or
      unreliable; confidence in [0, 1]; normals in the camera frame);
    * ``densify.lrcheck[<name>]``: the same after the left-right check against the nearest
      neighbour on each side (the input of ``fuse``, like ``densify=planesweep``'s filtered
      maps); a few export pictures to ``depth/``;
    * with ground truth (the built-in scenes), ``densify.metrics``: ``densify.absrel``,
      ``densify.bad1``, ``densify.coverage`` (and ``densify.raw.*`` before the check, per view
      ``densify.<view>.*``) over the ground-truth pixels inside the region of interest, the
      disparity of bad1 taken with the baseline of one grid step.

The method: Okutomi and Kanade's multiple-baseline stereo (1993), the sum of matching costs
over several baselines in inverse depth, for a 2D array (METHODS.md "Adaptive view selection
for array cameras"):

1. The array.  Every used view must have the rotation of every other within
   ``max_rotation_deg`` (else InputError: the views are not rectified relative to each other;
   ``densify=planesweep``'s general homographies are the option for those, no fallback is
   taken silently).  A reference view's neighbours are the used views whose centre, in the
   reference camera frame, lies along its image rows (``left`` / ``right``: |b_y| <=
   ``max_off_axis`` |b|) or columns (``up`` / ``down``) within ``max_steps`` grid steps (the
   grid step: the median distance of a view to its nearest other view).
2. Hypotheses: inverse depths rho uniform between 1 / far and 1 / near of the view's range,
   spaced so that the largest neighbour baseline moves ``disparity_step_px`` per step.  For
   neighbour n with centre ``b`` (reference frame) and a fronto-parallel plane at inverse
   depth rho, a reference pixel p maps to ``K_n R_n R_r^T (I - rho K_r b e3^T) K_r^-1 p``
   in n's image; for an exactly rectified array (one R, one K, b_z = 0) that is the shift
   ``d = (fx b_x rho, fy b_y rho)`` = f b / z: rows shift horizontally, columns vertically,
   each by its own baseline.  Small residual rotations (an SfM pose) and off-plane offsets
   are thus warped exactly (``cv2.warpAffine``, ``cv2.warpPerspective`` when rotated), in
   one interpolation.
3. Cost of a neighbour: per pixel ``min(|dI|, truncate) + gradient_weight * (min(|dIx|,
   truncate) + min(|dIy|, truncate))`` (grey level I in [0, 1] and its Sobel gradients:
   METHODS.md's window cost D = sum_W |I_L - I_R| with the horizontal gradient it names, and
   the vertical one for the columns' vertical shifts), summed over a ``window`` x ``window``
   box (``cv2.boxFilter``; 0: :func:`auto_window`, 13 px at 640 x 480).  Samples outside a
   neighbour's image cost the truncation maximum.
4. Occlusion (``occlusion``).  A point near an occluding edge is hidden from the views on one
   side of it (a whole half-line of the array), while the views on the other side see it, so
   a sum over all neighbours mixes in wrong costs there.  Options:
   * ``best_half`` (the default): per pixel and hypothesis, the mean of the lowest half of
     the neighbours' window costs (Kang, Szeliski and Chai 2001's view selection);
   * ``sides``: the mean cost of each side's views (left, right, up, down), the better side
     of each axis, min(left, right) and min(up, down), averaged over the axes present;
   * ``all``: the plain SSSD-in-inverse-depth mean over all neighbours (no occlusion
     handling; Okutomi and Kanade's sum).
   Measured by ``benchmarks/array_depth.py`` on the built-in array at 640 x 480 (20
   reference views; bad1 / AbsRel after the left-right check, every pixel with ground
   truth): best_half 2.5 % / 0.0114, sides 3.2 % / 0.0120, all 3.7 % / 0.0148.  best_half
   wins because it keeps every unoccluded view: where only the right-hand views are
   occluded it uses the left and both vertical sides, where ``sides`` drops a vertical side
   for nothing.
5. Winner-take-all over the hypotheses, sub-step position by the equiangular (V) fit that
   suits absolute-difference costs (Shimizu and Okutomi 2001) or a parabola (``subpixel``).
6. Confidence and validity: uniqueness ``(c2 - c1) / c2`` of the best cost c1 against the
   best c2 at least two hypotheses away; NaN where it is below ``min_uniqueness``, where the
   reference window's mean gradient magnitude is below ``min_texture`` (0, off, by default:
   the faces of the built-in "textureless" block still match by their smooth shading, and
   any threshold that removes them removes more good depths elsewhere), at the ends of the
   range, or outside the region of interest.
7. Left-right check (``densify.lrcheck``): the nearest neighbour on each side (up to four)
   holds its own map; a pixel's 3D point is projected into it, and its disparity (in pixels
   of that pair's baseline, ``f |b| |1/z_n - 1/D_n|``) must agree with the neighbour's map
   there within ``lr_max_diff_px``, for at least ``min_consistent`` of them (one: a point
   occluded in the right view is still seen, and checked, by the left one).
8. Normals: the least-squares plane of the valid inverse depths in a ``normal_window`` box
   (masked window sums with ``cv2.filter2D``), to camera-frame normals by
   :func:`tasks.dense.planesweep.normals_from_inverse_depth`.

Hand-written here (numpy / OpenCV primitives): the neighbour search, the hypotheses and
warps, the cost and its aggregation, the sub-step fit, the checks and the plane fit.  Reused:
image inputs and depth pictures from :mod:`tasks.dense.planesweep`, the scores of
:func:`tasks.core.evaluation.depth_errors` and :func:`tasks.dense.stereo.disparity_metrics`.
Frames and pixels: :mod:`tasks.core.geometry` (``cam_from_world`` (3, 4), x right y down z
forward, OpenCV pixel centres, z-depth).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Sequence

import cv2
import numpy as np

from pipeline.artifacts import Progress, export_metrics
from pipeline.taskdef import schema, task
from tasks.core.artifacts import (
    DepthMap,
    ImageArtifact,
    InputError,
    Metrics,
    SparseModel,
    ViewSelection,
)
from tasks.core.evaluation import depth_errors, model_to_world_similarity
from tasks.core.geometry import backproject_map, camera_center, rotation_angle_deg
from tasks.core.image import to_gray
from tasks.core.outputs import DensifyOutput
from tasks.core.roi import points_in_box, roi_params
from tasks.dense.planesweep import export_depth_images, normals_from_inverse_depth, view_inputs
from tasks.dense.stereo import disparity_metrics

log = logging.getLogger(__name__)

DEFAULT_PARAMS: dict = {
    # --- the array ------------------------------------------------------------------------
    "max_steps": 2,  # neighbours along the rows and columns up to this many grid steps away
    "max_rotation_deg": 0.5,  # views rotated more than this relative to each other: InputError
    "max_off_axis": 0.1,  # a neighbour is on a row (column) when |b_y| (|b_x|) <= this * |b|
    # --- matching -------------------------------------------------------------------------
    "window": 0,  # side of the box of the window cost, pixels (odd); 0: auto_window (13 at 640)
    "gradient_weight": 0.15,  # weight of the gradient terms of the pixel cost
    "truncate": 0.05,  # each term of the pixel cost is clipped at this (grey levels 0..1)
    "occlusion": "best_half",  # best_half | sides | all (module docstring, step 4)
    "disparity_step_px": 1.0,  # hypothesis spacing in pixels of the largest baseline
    "max_hypotheses": 256,  # more would be needed: the spacing is widened to this many
    "subpixel": "equiangular",  # equiangular | parabola
    # --- validity -------------------------------------------------------------------------
    "min_uniqueness": 0.01,  # (c2 - c1) / c2 below this: no depth
    "min_texture": 0.0,  # window mean gradient magnitude (grey levels / px) below: no depth
    # --- left-right check (densify.lrcheck) -----------------------------------------------
    "lr_max_diff_px": 1.0,  # disparity disagreement allowed, pixels of the pair's baseline
    "min_consistent": 1,  # neighbours (nearest per side) that must agree
    # --- normals --------------------------------------------------------------------------
    "normal_window": 7,  # box of the inverse-depth plane fit, pixels (odd)
    # --- misc -----------------------------------------------------------------------------
    "export_views": 3,  # colour pictures of depth / confidence of this many views in depth/
}

OCCLUSION_MODES = ("best_half", "sides", "all")
SIDES = ("left", "right", "up", "down")


# ------------------------------------------------------------------------------------------
# The array: rotations, baselines, neighbours
# ------------------------------------------------------------------------------------------


def check_rectified(names: Sequence[str], poses: np.ndarray, max_rotation_deg: float) -> float:
    """The largest rotation (degrees) between two of ``poses`` (N, 3, 4); InputError naming the
    two views when it exceeds ``max_rotation_deg`` (the views are not one rectified array)."""
    poses = np.asarray(poses, np.float64)
    R = poses[:, :, :3]
    worst, pair = 0.0, None
    for i in range(len(R)):
        for j in range(i + 1, len(R)):
            a = rotation_angle_deg(R[j] @ R[i].T)
            if a > worst:
                worst, pair = a, (i, j)
    if pair is not None and worst > float(max_rotation_deg):
        i, j = pair
        raise InputError(
            f"densify=multibaseline needs a rectified camera array (one rotation for all "
            f"views): {names[i]} and {names[j]} differ by {worst:.3g} deg of rotation, more than "
            f"densify.max_rotation_deg={max_rotation_deg}; for views at different orientations "
            "use densify=planesweep"
        )
    return worst


def baseline_in_ref(pose_ref: np.ndarray, pose_src: np.ndarray) -> np.ndarray:
    """(3,) the source camera's centre in the reference camera frame (model units)."""
    pose_ref = np.asarray(pose_ref, np.float64)
    return pose_ref[:, :3] @ camera_center(pose_src) + pose_ref[:, 3]


def side_of(b: np.ndarray) -> str:
    """``left`` / ``right`` / ``up`` / ``down``: where a neighbour at ``b`` (reference frame)
    lies, by the larger of its lateral components (image x right, y down)."""
    if abs(b[0]) >= abs(b[1]):
        return "right" if b[0] > 0 else "left"
    return "down" if b[1] > 0 else "up"


def grid_step(centres: np.ndarray) -> float:
    """The array's grid step: the median over views of the distance to the nearest other."""
    C = np.asarray(centres, np.float64)
    if len(C) < 2:
        return float("nan")
    d = np.linalg.norm(C[:, None] - C[None], axis=-1)
    np.fill_diagonal(d, np.inf)
    return float(np.median(d.min(axis=1)))


def array_neighbours(
    names: Sequence[str], poses: np.ndarray, used: np.ndarray, params
) -> dict[str, list[tuple[str, str, float]]]:
    """Each used view's neighbours ``[(name, side, steps), ...]``, nearest first.

    ``poses`` (N, 3, 4) of ``names``; ``used`` (N,) bool.  A neighbour lies along the
    reference's image rows or columns (within ``max_off_axis``) at most ``max_steps`` grid
    steps away.  InputError when the used views are not rectified (:func:`check_rectified`).
    """
    idx = np.flatnonzero(np.asarray(used, bool))
    poses = np.asarray(poses, np.float64)
    check_rectified([names[i] for i in idx], poses[idx], float(params["max_rotation_deg"]))
    step = grid_step(camera_center(poses[idx]))
    off = float(params["max_off_axis"])
    max_steps = float(params["max_steps"])
    out: dict[str, list] = {}
    for i in idx:
        found = []
        for j in idx:
            if j == i:
                continue
            b = baseline_in_ref(poses[i], poses[j])
            lat = math.hypot(b[0], b[1])
            if lat <= 1e-9 * max(step, 1e-300):
                continue
            if min(abs(b[0]), abs(b[1])) > off * np.linalg.norm(b):
                continue  # diagonal
            steps = lat / step
            if steps <= max_steps * (1 + 1e-6):
                found.append((str(names[j]), side_of(b), float(steps)))
        out[str(names[i])] = sorted(found, key=lambda x: (x[2], SIDES.index(x[1])))
    return out


def check_neighbours(
    ref: str,
    pose_ref: np.ndarray,
    neighbours: Sequence[tuple[str, np.ndarray]],
    step: float,
    params,
) -> None:
    """InputError unless every ``(name, cam_from_world)`` of ``neighbours`` lies on the
    reference's image rows or columns (``max_off_axis``) within ``max_steps`` grid steps of
    ``step`` (model units): the neighbours :func:`array_neighbours` chooses."""
    off, max_steps = float(params["max_off_axis"]), float(params["max_steps"])
    for name, pose in neighbours:
        b = baseline_in_ref(pose_ref, pose)
        if min(abs(b[0]), abs(b[1])) > off * np.linalg.norm(b):
            raise InputError(
                f"multibaseline: {name} is not on a row or column of {ref} in the array "
                f"(densify.max_off_axis={off})"
            )
        steps = math.hypot(b[0], b[1]) / step
        if steps > max_steps * (1 + 1e-6):
            raise InputError(
                f"multibaseline: {name} is {steps:.3g} grid steps from {ref}, more than "
                f"densify.max_steps={params['max_steps']}"
            )


def nearest_per_side(neighbours: Sequence[tuple[str, str, float]]) -> list[str]:
    """The nearest neighbour on each side (the left-right check's partners)."""
    best: dict[str, tuple[float, str]] = {}
    for name, side, steps in neighbours:
        if side not in best or steps < best[side][0]:
            best[side] = (steps, name)
    return [best[s][1] for s in SIDES if s in best]


# ------------------------------------------------------------------------------------------
# Matching
# ------------------------------------------------------------------------------------------


def _features(gray: np.ndarray) -> np.ndarray:
    """(H, W, 3) float32: grey level and its Sobel x / y gradients (grey levels per pixel)."""
    gx = cv2.Sobel(gray, cv2.CV_32F, 1, 0, ksize=3, borderType=cv2.BORDER_REPLICATE) / 8.0
    gy = cv2.Sobel(gray, cv2.CV_32F, 0, 1, ksize=3, borderType=cv2.BORDER_REPLICATE) / 8.0
    return np.ascontiguousarray(np.dstack([gray, gx, gy]).astype(np.float32))


def auto_window(width: int, height: int) -> int:
    """The default window side: ``2 round(max(W, H) / 100) + 1``, at least 5 (13 px at 640 x
    480, 7 at 320 x 240: about the same part of the scene at any image size)."""
    return max(5, 2 * int(round(max(width, height) / 100)) + 1)


def window_of(params, width: int, height: int) -> int:
    """``params["window"]`` checked (odd, >= 1), or :func:`auto_window` for 0."""
    w = int(params["window"])
    if w == 0:
        return auto_window(width, height)
    if w < 1 or w % 2 != 1:
        raise InputError(f"densify.window={w}: expected an odd size >= 1, or 0 (auto)")
    return w


def _box(img: np.ndarray, w: int) -> np.ndarray:
    return cv2.boxFilter(img, -1, (w, w), normalize=True, borderType=cv2.BORDER_REFLECT)


class _Neighbour:
    """One neighbour's image and the map reference pixel -> its pixel per inverse depth."""

    def __init__(self, K_ref, pose_ref, K_src, pose_src, gray_src, name: str = ""):
        self.name = name
        self.b = baseline_in_ref(pose_ref, pose_src)
        Rr, Rs = np.asarray(pose_ref, np.float64)[:, :3], np.asarray(pose_src, np.float64)[:, :3]
        K_ref = np.asarray(K_ref, np.float64)
        # virtual camera (reference rotation and K, source centre) -> real source pixels
        self.H_rot = np.asarray(K_src, np.float64) @ Rs @ Rr.T @ np.linalg.inv(K_ref)
        self.Kb = K_ref @ self.b
        self.K_ref_inv = np.linalg.inv(K_ref)
        self.feat = _features(gray_src)
        self.side = side_of(self.b)
        # pixels moved per unit of inverse depth (the lateral baseline in pixels x depth)
        self.px_per_rho = float(math.hypot(K_ref[0, 0] * self.b[0], K_ref[1, 1] * self.b[1]))

    def matrix(self, rho: float) -> np.ndarray:
        """(3, 3) reference pixel -> source pixel for the plane z = 1 / rho (reference frame)."""
        A = np.eye(3)
        A[:, 2] -= rho * self.Kb  # (I - rho K b e3^T) in pixels: K (I - rho b e3^T) K^-1
        return self.H_rot @ A

    def warp(self, rho: float, size: tuple[int, int]) -> np.ndarray:
        """(H, W, 3) source features sampled at the reference pixels; NaN outside."""
        M = self.matrix(rho)
        flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
        if abs(M[2, 0]) < 1e-12 and abs(M[2, 1]) < 1e-12:
            return cv2.warpAffine(
                self.feat,
                M[:2] / M[2, 2],
                size,
                flags=flags,
                borderMode=cv2.BORDER_CONSTANT,
                borderValue=(np.nan, np.nan, np.nan),
            )
        return cv2.warpPerspective(
            self.feat,
            M,
            size,
            flags=flags,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=(np.nan, np.nan, np.nan),
        )


def pixel_cost(ref: np.ndarray, warped: np.ndarray, gradient_weight: float, trunc: float):
    """(H, W) float32 truncated absolute differences of grey level and gradients; the maximum
    where the warped sample is outside the source image (NaN)."""
    d = np.abs(warped - ref)
    np.minimum(d, trunc, out=d)
    cost = d[..., 0] + np.float32(gradient_weight) * (d[..., 1] + d[..., 2])
    cost[np.isnan(cost)] = np.float32(trunc * (1.0 + 2.0 * gradient_weight))
    return cost


def inverse_depths(near: float, far: float, px_per_rho_max: float, params) -> np.ndarray:
    """(D,) inverse depths from 1/far up to 1/near, ``disparity_step_px`` apart at the
    largest baseline (at most ``max_hypotheses``, at least 5), and one step beyond each end."""
    if not (np.isfinite(near) and np.isfinite(far)) or near <= 0 or far <= near:
        raise InputError(f"multibaseline: empty or invalid depth range [{near}, {far}]")
    step_px = float(params["disparity_step_px"])
    if not step_px > 0:
        raise InputError(f"densify.disparity_step_px={step_px}: expected > 0")
    lo, hi = 1.0 / far, 1.0 / near
    n = int(math.ceil((hi - lo) * px_per_rho_max / step_px)) + 1
    n = max(min(n, int(params["max_hypotheses"]) - 2), 3)
    rho = np.linspace(lo, hi, n)
    step = rho[1] - rho[0]
    # one more on either side: a minimum at an end of the range is no minimum (rejected), and
    # the range's own ends stay measurable
    return np.concatenate([[max(lo - step, 0.5 * lo)], rho, [hi + step]])


def _aggregate(costs: dict[str, list[np.ndarray]], mode: str, w: int) -> np.ndarray:
    """(H, W) window cost of one hypothesis from the neighbours' pixel costs by side."""
    if mode == "best_half":
        every = np.stack([_box(c, w) for cs in costs.values() for c in cs])
        k = max(1, (len(every) + 1) // 2)
        if k < len(every):
            every = np.partition(every, k - 1, axis=0)[:k]
        return every.mean(axis=0)
    if mode == "all":
        every = [c for cs in costs.values() for c in cs]
        return _box(sum(every[1:], every[0].copy()) / np.float32(len(every)), w)
    # sides: the box filter is linear, so the mean of a side's window costs is the window of
    # its pixel costs' mean
    side_cost = {
        s: _box(sum(cs[1:], cs[0].copy()) / np.float32(len(cs)), w) for s, cs in costs.items()
    }
    axes = []
    for pair in (("left", "right"), ("up", "down")):
        present = [side_cost[s] for s in pair if s in side_cost]
        if present:
            axes.append(present[0] if len(present) == 1 else np.minimum(*present))
    return axes[0] if len(axes) == 1 else 0.5 * (axes[0] + axes[1])


def cost_volume(
    ref_feat: np.ndarray,
    neighbours: Sequence[_Neighbour],
    rho: np.ndarray,
    params,
    progress: Progress = None,
) -> np.ndarray:
    """(D, H, W) float32 aggregated window costs over the inverse depths ``rho`` (D,)."""
    h, w = ref_feat.shape[:2]
    mode = str(params["occlusion"])
    if mode not in OCCLUSION_MODES:
        raise InputError(f"densify.occlusion={mode!r}: use one of {', '.join(OCCLUSION_MODES)}")
    win = window_of(params, w, h)
    gw, tr = float(params["gradient_weight"]), float(params["truncate"])
    volume = np.empty((len(rho), h, w), np.float32)
    for k, r in enumerate(rho):
        costs: dict[str, list[np.ndarray]] = {}
        for nb in neighbours:
            costs.setdefault(nb.side, []).append(
                pixel_cost(ref_feat, nb.warp(float(r), (w, h)), gw, tr)
            )
        volume[k] = _aggregate(costs, mode, win)
        if progress is not None:
            progress(f"hypothesis {k + 1}/{len(rho)}")
    return volume


def subpixel_offset(c_m: np.ndarray, c_0: np.ndarray, c_p: np.ndarray, kind: str) -> np.ndarray:
    """Offset in [-0.5, 0.5] of the minimum through three costs at -1, 0, +1: the
    equiangular (V) fit or a parabola."""
    with np.errstate(divide="ignore", invalid="ignore"):
        if kind == "equiangular":
            denom = 2.0 * (np.maximum(c_m, c_p) - c_0)
        elif kind == "parabola":
            denom = 2.0 * (c_m - 2.0 * c_0 + c_p)
        else:
            raise InputError(f"densify.subpixel={kind!r}: use equiangular or parabola")
        off = (c_m - c_p) / denom
    return np.clip(np.where(denom > 1e-12, off, 0.0), -0.5, 0.5)


def winner(volume: np.ndarray, kind: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(index (H, W) int, fractional index (H, W) float64, uniqueness (H, W) float32)``."""
    D = volume.shape[0]
    best = np.argmin(volume, axis=0)
    take = lambda i: np.take_along_axis(volume, i[None], axis=0)[0]  # noqa: E731
    i0 = np.clip(best, 1, D - 2)
    off = subpixel_offset(take(i0 - 1), take(i0), take(i0 + 1), kind)
    frac = best + np.where(best == i0, off, 0.0)
    c1 = take(best)
    c2 = np.full(c1.shape, np.inf, np.float32)
    for k in range(D):
        far = np.abs(best - k) >= 2
        np.minimum(c2, np.where(far, volume[k], np.inf), out=c2)
    with np.errstate(divide="ignore", invalid="ignore"):
        uniq = np.where(np.isfinite(c2) & (c2 > 0), (c2 - c1) / c2, 0.0)
    return best, frac, np.clip(uniq, 0.0, 1.0).astype(np.float32)


def plane_gradients(rho: np.ndarray, valid: np.ndarray, w: int) -> tuple[np.ndarray, ...]:
    """Least-squares plane ``rho ~ a + gu du + gv dv`` of the valid pixels in a ``w`` x ``w``
    box around each pixel: ``(a, gu, gv)`` (H, W) float64 (NaN where fewer than 3 are valid)."""
    r = w // 2
    o = np.arange(-r, r + 1, dtype=np.float64)
    ku = np.tile(o, (w, 1))
    kv = ku.T.copy()

    def corr(img, k):
        return cv2.filter2D(img, cv2.CV_64F, k, borderType=cv2.BORDER_CONSTANT)

    m = valid.astype(np.float64)
    z = np.where(valid, rho, 0.0).astype(np.float64)
    one = np.ones((w, w))
    # sums over the window of m, m du, m dv, m du^2, m dv^2, m du dv, m z, m z du, m z dv
    # (filter2D correlates: the sum at p of img(p + d) k(d))
    s0, su, sv = corr(m, one), corr(m, ku), corr(m, kv)
    suu, svv, suv = corr(m, ku * ku), corr(m, kv * kv), corr(m, ku * kv)
    sz, szu, szv = corr(z, one), corr(z, ku), corr(z, kv)
    A = np.stack(
        [np.stack([s0, su, sv], -1), np.stack([su, suu, suv], -1), np.stack([sv, suv, svv], -1)],
        -2,
    )
    rhs = np.stack([sz, szu, szv], -1)
    det = np.linalg.det(A)
    ok = (s0 >= 3) & (np.abs(det) > 1e-9)
    sol = np.full(rhs.shape, np.nan)
    sol[ok] = np.linalg.solve(A[ok], rhs[ok][..., None])[..., 0]
    return sol[..., 0], sol[..., 1], sol[..., 2]


def multibaseline_depth(
    ref_rgb: np.ndarray,
    K_ref: np.ndarray,
    pose_ref: np.ndarray,
    neighbours: Sequence[tuple],
    near: float,
    far: float,
    params,
    roi=None,
    progress: Progress = None,
    names: Sequence[str] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Depth, confidence and normals of one reference view of a rectified array.

    ``ref_rgb``: (H, W, 3) uint8 (or (H, W) float grey in [0, 1]); ``K_ref`` (3, 3);
    ``pose_ref`` (3, 4) ``cam_from_world``; ``neighbours``: ``[(rgb, K, cam_from_world),
    ...]`` of the same size; ``near`` / ``far``: z-depth range (model units); ``roi``: None or
    ``(roi_from_model (3, 4), lo (3,), hi (3,))``; ``params``: the matching and validity
    values of :data:`DEFAULT_PARAMS` (all of them, e.g.
    ``pipeline.taskdef.defaults(MultibaselineDensifyConfig, window=9)``); ``names``: the
    reference's and the neighbours' names, for messages.  Returns ``(depth_z (H, W) float32,
    NaN unknown; confidence (H, W) float32 in [0, 1]; normals_cam (H, W, 3) float32)``.
    InputError for no neighbours, views that are not rectified, a bad range or option.
    """
    p = params
    if not neighbours:
        raise InputError("multibaseline: no neighbour views")
    if int(p["normal_window"]) % 2 != 1 or int(p["normal_window"]) < 3:
        raise InputError(f"densify.normal_window={p['normal_window']}: expected an odd size >= 3")
    t0 = time.perf_counter()
    gray = to_gray(ref_rgb)
    h, w = gray.shape
    pose_ref = np.asarray(pose_ref, np.float64)
    names = list(names) if names else ["reference"] + [f"neighbour {k}" for k in range(99)]
    all_poses = np.stack([pose_ref] + [np.asarray(nb[2], np.float64) for nb in neighbours])
    check_rectified(names[: len(all_poses)], all_poses, float(p["max_rotation_deg"]))
    nbs = []
    for k, (rgb, K_s, pose_s) in enumerate(neighbours):
        g = to_gray(rgb)
        if g.shape != gray.shape:
            raise InputError(
                f"multibaseline: {names[k + 1]} is {g.shape[1]}x{g.shape[0]} but the reference "
                f"{names[0]} is {w}x{h}"
            )
        nbs.append(_Neighbour(K_ref, pose_ref, K_s, pose_s, g, names[k + 1]))
    rho = inverse_depths(float(near), float(far), max(nb.px_per_rho for nb in nbs), p)
    ref_feat = _features(gray)
    volume = cost_volume(ref_feat, nbs, rho, p, progress)
    best, frac, uniq = winner(volume, str(p["subpixel"]))
    del volume
    rho_best = np.interp(frac, np.arange(len(rho)), rho)
    depth = (1.0 / rho_best).astype(np.float32)
    texture = _box(np.hypot(ref_feat[..., 1], ref_feat[..., 2]), window_of(p, w, h))
    bad = uniq < float(p["min_uniqueness"])
    bad |= texture < float(p["min_texture"])
    bad |= (best == 0) | (best == len(rho) - 1)
    bad |= ~np.isfinite(depth)
    if roi is not None:
        bad |= ~_inside_roi(np.where(bad, np.nan, depth), K_ref, pose_ref, roi)
    depth[bad] = np.nan
    conf = np.where(bad, 0.0, uniq).astype(np.float32)
    a, gu, gv = plane_gradients(rho_best, ~bad, int(p["normal_window"]))
    fit = np.isfinite(a)
    normals = normals_from_inverse_depth(
        np.asarray(K_ref, np.float64),
        np.where(fit, a, 1.0),
        np.where(fit, gu, 0.0),
        np.where(fit, gv, 0.0),
    )
    log.debug(
        "multibaseline %dx%d, %d neighbours, %d hypotheses: %.2f s, %.0f%% valid",
        w,
        h,
        len(nbs),
        len(rho),
        time.perf_counter() - t0,
        100 * np.isfinite(depth).mean(),
    )
    return depth, conf, normals


def _inside_roi(depth, K, pose, roi) -> np.ndarray:
    pts = backproject_map(depth, np.asarray(K, np.float64), pose).reshape(-1, 3)
    ok = np.isfinite(pts).all(axis=1)
    inside = np.zeros(len(pts), bool)
    inside[ok] = points_in_box(pts[ok], *roi)
    return inside.reshape(depth.shape)


# ------------------------------------------------------------------------------------------
# Left-right check
# ------------------------------------------------------------------------------------------


def lr_check(ref: DepthMap, partners: Sequence[DepthMap], params) -> DepthMap:
    """Keep the depths of ``ref`` that at least ``min_consistent`` of ``partners`` agree with.

    For a pixel at depth z: its point X is projected into partner n (pixel p', depth z_n),
    the partner's depth D_n at the nearest pixel to p' is read, and the disparity difference
    in pixels of that pair's baseline ``f_n |C_n - C_r| |1 / z_n - 1 / D_n|`` must be at most
    ``lr_max_diff_px`` (both maps in model units).  Returns a new DepthMap (method
    ``...+lrcheck``); without partners the map is returned unchanged.
    """
    p = params
    if not partners:
        return ref
    depth = np.asarray(ref.depth_z_m, np.float64)
    h, w = depth.shape
    K_r, pose_r = np.asarray(ref.K, np.float64), np.asarray(ref.cam_from_world, np.float64)
    vv, uu = np.nonzero(np.isfinite(depth))
    X = backproject_map(depth, K_r, pose_r)[vv, uu]
    count = np.zeros(len(vv), np.int32)
    tol = float(p["lr_max_diff_px"])
    C_r = camera_center(pose_r)
    for nb in partners:
        D = np.asarray(nb.depth_z_m, np.float64)
        K_n, pose_n = np.asarray(nb.K, np.float64), np.asarray(nb.cam_from_world, np.float64)
        Xc = X @ np.ascontiguousarray(pose_n[:, :3].T) + pose_n[:, 3]
        with np.errstate(divide="ignore", invalid="ignore"):
            uvw = Xc @ np.ascontiguousarray(K_n.T)
            ui = np.rint(uvw[:, 0] / uvw[:, 2])
            vi = np.rint(uvw[:, 1] / uvw[:, 2])
        hn, wn = D.shape
        ok = (Xc[:, 2] > 0) & (ui >= 0) & (ui < wn) & (vi >= 0) & (vi < hn)
        dn = D[np.where(ok, vi, 0).astype(np.int64), np.where(ok, ui, 0).astype(np.int64)]
        ok &= np.isfinite(dn) & (dn > 0)
        fb = 0.5 * (K_n[0, 0] + K_n[1, 1]) * float(np.linalg.norm(camera_center(pose_n) - C_r))
        with np.errstate(divide="ignore", invalid="ignore"):
            diff = fb * np.abs(1.0 / Xc[:, 2] - 1.0 / dn)
        count += ok & (diff <= tol)
    keep = count >= min(int(p["min_consistent"]), len(partners))
    out = np.full((h, w), np.nan, np.float32)
    out[vv[keep], uu[keep]] = depth[vv[keep], uu[keep]]
    conf = np.where(np.isfinite(out), ref.confidence, 0.0).astype(np.float32)
    return DepthMap(
        name=ref.name,
        depth_z_m=out,
        confidence=conf,
        normals_cam=ref.normals_cam,
        K=ref.K,
        cam_from_world=ref.cam_from_world,
        sources=list(ref.sources),
        units=ref.units,
        method=ref.method + "+lrcheck",
    )


# ------------------------------------------------------------------------------------------
# Scores against ground truth
# ------------------------------------------------------------------------------------------


def score_depth(
    depth_z: np.ndarray, gt_depth_z: np.ndarray, fx: float, baseline: float, mask=None
) -> dict:
    """``absrel`` (valid pixels), ``bad1`` / ``coverage`` / ``mae_px`` of the disparity
    ``fx * baseline / z`` (invalid counts as bad) over the pixels with ground truth (and
    ``mask``).  Depths in one unit (metres), ``fx`` in pixels."""
    z = np.asarray(depth_z, np.float64)
    gt = np.asarray(gt_depth_z, np.float64)
    known = np.isfinite(gt) & (gt > 0)
    if mask is not None:
        known &= np.asarray(mask, bool)
    zk = np.where(known, z, np.nan)
    with np.errstate(divide="ignore", invalid="ignore"):
        d = np.where(zk > 0, fx * baseline / zk, np.nan)
        d_gt = np.where(known, fx * baseline / gt, np.nan)
    dm = disparity_metrics(d, d_gt)
    return {
        "absrel": depth_errors(zk, np.where(known, gt, np.nan))["absrel"],
        "bad1": dm["bad1"],
        "coverage": dm["coverage"],
        "mae_px": dm["mae_px"],
        "pixels": int(known.sum()),
    }


def _gt_roi_mask(view, meta) -> np.ndarray | None:
    if meta.roi_min is None or meta.roi_max is None:
        return None
    X = backproject_map(
        np.asarray(view.depth_z_m, np.float64),
        np.asarray(view.K, np.float64),
        np.asarray(view.cam_from_world, np.float64),
    )
    ok = np.isfinite(X).all(axis=-1)
    lo, hi = np.asarray(meta.roi_min, np.float64), np.asarray(meta.roi_max, np.float64)
    return ok & np.all((X >= lo) & (X <= hi), axis=-1)


def depth_map_metrics(
    depth_maps: Sequence[DepthMap],
    raw_maps: Sequence[DepthMap],
    renders: Sequence,
    model: SparseModel,
    meta,
) -> dict:
    """``densify.*`` of the checked maps and ``densify.raw.*`` of the raw ones against the
    renders' ground-truth depth, within the region of interest; the disparity of ``bad1``
    with one grid step of the ground-truth cameras (:func:`grid_step`).  A model that is
    not metric is scaled to the ground truth by the similarity of the camera centres."""
    s = 1.0
    if not model.metric:
        s = model_to_world_similarity(model, meta)[0]
    by_name = {r.name: r for r in renders}
    step = grid_step(camera_center(np.stack([np.asarray(r.cam_from_world) for r in renders])))
    out: dict = {"densify.step_m": step, "densify.scale_to_gt": float(s)}
    for prefix, maps in (("densify", depth_maps), ("densify.raw", raw_maps)):
        rows = []
        for dm in maps:
            view = by_name.get(dm.name)
            if view is None:
                continue
            fx = float(np.asarray(view.K)[0, 0])
            m = score_depth(
                np.asarray(dm.depth_z_m, np.float64) * s,
                view.depth_z_m,
                fx,
                step,
                _gt_roi_mask(view, meta),
            )
            if prefix == "densify":
                for k in ("absrel", "bad1", "coverage"):
                    out[f"densify.{dm.name}.{k}"] = m[k]
            rows.append(m)
        for k in ("absrel", "bad1", "coverage", "mae_px"):
            vals = [r[k] for r in rows if np.isfinite(r[k])]
            out[f"{prefix}.{k}"] = float(np.mean(vals)) if vals else float("nan")
        out[f"{prefix}.views"] = len(rows)
    log.info(
        "densify=multibaseline: %d views, AbsRel %.4f, bad1 %.1f %%, coverage %.1f %% "
        "(before the left-right check: %.4f, %.1f %%, %.1f %%)",
        out["densify.views"],
        out["densify.absrel"],
        100 * out["densify.bad1"],
        100 * out["densify.coverage"],
        out["densify.raw.absrel"],
        100 * out["densify.raw.bad1"],
        100 * out["densify.raw.coverage"],
    )
    return out


# ------------------------------------------------------------------------------------------
# Stage wiring
# ------------------------------------------------------------------------------------------

VERSION = {"depth": "1", "lrcheck": "1", "metrics": "1"}

DEPTH_KEYS = (
    "max_steps",
    "max_off_axis",
    "max_rotation_deg",
    "window",
    "gradient_weight",
    "truncate",
    "occlusion",
    "disparity_step_px",
    "max_hypotheses",
    "subpixel",
    "min_uniqueness",
    "min_texture",
    "normal_window",
)

# ``export_views`` only chooses which views write pictures to depth/ (the graph's exports).
# ``max_steps`` and ``max_off_axis`` choose the neighbours (planner data) and the depth task
# checks its neighbours with them.
MultibaselineDensifyConfig = schema(
    "MultibaselineDensifyConfig",
    "tasks.dense.multibaseline:plan_multibaseline",
    DEFAULT_PARAMS,
    inert=("export_views",),
)
CONFIGS = {("densify", "multibaseline"): MultibaselineDensifyConfig}


@task("densify.multibaseline", version=VERSION["depth"], reads=DEPTH_KEYS)
def _depth_task(
    params, ref: ImageArtifact, neighbours: list, model: SparseModel, progress=None
) -> DepthMap:
    """One reference view's depth map; planner data: ``ref``, ``neighbours`` (names),
    ``grid_step`` (model units), ``depth_min`` / ``depth_max`` (the view's z range) and the
    selection's roi, if any."""
    rgb, K, pose = view_inputs(model, ref)
    nbs = [view_inputs(model, im) for im in neighbours]
    check_neighbours(
        ref.name,
        pose,
        [(im.name, nb[2]) for im, nb in zip(neighbours, nbs)],
        float(params["grid_step"]),
        params,
    )
    roi = None
    if "roi_from_model" in params:
        roi = (
            np.asarray(params["roi_from_model"], np.float64),
            np.asarray(params["roi_min"], np.float64),
            np.asarray(params["roi_max"], np.float64),
        )
    depth, conf, normals = multibaseline_depth(
        rgb,
        K,
        pose,
        nbs,
        params["depth_min"],
        params["depth_max"],
        params,
        roi,
        progress,
        names=[ref.name] + [im.name for im in neighbours],
    )
    return DepthMap(
        name=ref.name,
        depth_z_m=depth,
        confidence=conf,
        normals_cam=normals,
        K=K,
        cam_from_world=pose,
        sources=[im.name for im in neighbours],
        units="m" if model.metric else "model",
        method="multibaseline",
    )


@task("densify.lrcheck", version=VERSION["lrcheck"], reads=("lr_max_diff_px", "min_consistent"))
def _lrcheck_task(params, depth: DepthMap, partners: list) -> DepthMap:
    return lr_check(depth, partners, params)


@task("densify.metrics", version=VERSION["metrics"])
def _metrics_task(params, depth_maps: list, raw: list, renders: list, model, meta) -> Metrics:
    return Metrics(values=depth_map_metrics(depth_maps, raw, renders, model, meta))


def plan_multibaseline(cfg: dict, g) -> DensifyOutput:
    """One depth-map task and one left-right check per used view with array neighbours, and
    the scores against ground truth where the dataset has some."""
    sel_node = g.stage("views").selection
    model_node = g.stage("sfm").model
    images = g.stage("ingest").images
    sel: ViewSelection = g.value(sel_node)
    model: SparseModel = g.value(model_node)
    used = np.asarray(sel.used, bool) & np.asarray(model.registered, bool)
    poses = np.asarray(model.cam_from_world, np.float64)
    found = array_neighbours(list(model.names), poses, used, cfg)
    step = grid_step(camera_center(poses[used]))
    index = {n: i for i, n in enumerate(sel.names)}
    per_view: dict[str, dict] = {}
    for name, nbs in found.items():
        i = index[name]
        near, far = float(sel.depth_min_m[i]), float(sel.depth_max_m[i])
        if not nbs or not (np.isfinite(near) and np.isfinite(far)):
            log.warning(
                "densify: view %s has no neighbour along the array's rows or columns within "
                "densify.max_steps=%s, or no depth range: skipped",
                name,
                cfg["max_steps"],
            )
            continue
        names = [n for n, _, _ in nbs]
        per_view[name] = {
            "params": {
                "ref": name,
                "neighbours": names,
                "grid_step": step,
                "depth_min": near,
                "depth_max": far,
            },
            "inputs": {
                "ref": images[name],
                "neighbours": [images[n] for n in names],
                "model": model_node,
            },
            "describes": f"view {name} with neighbours {', '.join(names)}",
        }
    if len(per_view) < 2:
        raise InputError(
            f"densify=multibaseline: {len(per_view)} view(s) with array neighbours and a depth "
            "range; at least 2 are needed (check views.subset and densify.max_steps)"
        )
    depth_nodes = g.map(_depth_task, per_view, params=roi_params(sel))
    checked = g.map(
        _lrcheck_task,
        {
            name: {
                "inputs": {
                    "depth": node,
                    "partners": [
                        depth_nodes[n] for n in nearest_per_side(found[name]) if n in depth_nodes
                    ],
                },
                "describes": f"depth map of {name}",
            }
            for name, node in depth_nodes.items()
        },
        exports=export_depth_images,
        export_views=int(cfg["export_views"]),
    )
    metrics = None
    ds = g.stage("dataset")
    if ds.ground_truth and all(n in ds.renders for n in depth_nodes):
        metrics = g.task(
            _metrics_task,
            inputs={
                "depth_maps": list(checked.values()),
                "raw": list(depth_nodes.values()),
                "renders": [ds.renders[n] for n in depth_nodes],
                "model": model_node,
                "meta": g.stage("ingest").meta,
            },
            exports=export_metrics,
            describes=f"{len(checked)} depth maps against ground truth",
        )
    return DensifyOutput(
        selection=sel_node,
        depth_maps=checked,
        raw_depth_maps=depth_nodes,
        metrics=metrics,
    )
