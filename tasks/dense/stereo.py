"""``stereo``: depth from rectified stereo pairs by semi-global matching, then post-processing.

Reads: rectified stereo pairs, left and right (H, W, 3) uint8 images of one size whose
epipolar lines are the image rows (a scene point at column u in the left image is at column
u - d in the right one, d >= 0), the left camera's K and the baseline in metres.  In the
pipeline (:func:`plan_sgbm`) the pairs are ``dataset=stereo``'s
:class:`~tasks.core.artifacts.StereoPair` artifacts (a folder of pairs; depth only where
the focal length and baseline are known, else the disparity alone) or the built-in indoor
scene's renders (``RenderedView.rgb``, ``stereo_baseline_m``) with their rectified partners
(the dataset's ``stereo_partners``, planned when a run configures stereo).  Writes: one
:class:`StereoDepth` per pair (left-view disparity in pixels, z-depth in metres, a confidence
map), ``stereo.metrics`` comparing them with the ground-truth disparity
(``stereo.<pair>.bad1`` ...) and, for the built-in scene, ``stereo.cloud_metrics``: the
maps' points against the ground-truth mesh, split by object (``stereo.cloud.<object>.*``,
:func:`tasks.core.evaluation.cloud_metrics`); :func:`read_middlebury_pair` reads the Middlebury
2001 / 2003 pairs of ``../shared/data/middlebury_stereo`` and :func:`disparity_metrics`
scores a disparity map.

From OpenCV: the matching itself, ``cv2.StereoSGBM`` (Birchfield-Tomasi pixel cost on the
clipped x-derivative and the intensities, summed over a ``block_size`` window, semi-global
aggregation along 3, 5 or 8 paths, winner-take-all with a parabola fit to 1/16 px,
uniqueness test, speckle filter ``cv2.filterSpeckles``), box filters (``cv2.boxFilter``).

Hand-written here (numpy): the disparity range (from a depth range or the image width),
padding so that the left border keeps its full disparity range, the right-view disparity
(matching the mirrored pair), the left-right consistency check (Hirschmüller 2008: reject
``|d_L(x) - d_R(x - d_L(x))| > lr_max_diff_px``) and its classification of rejected pixels
into occlusions and mismatches, hole filling (occlusions from the background, i.e. the lower
disparity of the nearest valid neighbours on the scanline; mismatches from the median of the
nearest valid neighbours in 8 directions; the band at the left border that the right camera
does not see by a line fitted along each row), an edge-aware weighted median filter guided
by the left colour image (the constant-time weighted median of Ma et al. 2013: the weighted
histogram of disparities is the guided filter (He et al. 2010) of one indicator map per
disparity level; cv2.ximgproc is not part of opencv-python-headless), a guided-filter mean
against SGBM's sub-pixel "pixel locking", the confidence map (left-right agreement x texture
x agreement with the filtered map; filled pixels get at most 0.1) and z = b * fx / d.

Defaults measured on the four Middlebury pairs (``benchmarks/stereo_middlebury.py``, bad1
tsukuba / venus / teddy / cones with everything else at its default): ``hh`` 3.6 / 1.1 /
10.7 / 10.1 %, ``sgbm_3way`` 3.9 / 1.0 / 9.9 / 9.8 % (3x faster matching, but tsukuba
closer to its 4 % target), ``sgbm`` 5.0 / 1.6 / 11.2 / 10.0 %; colour matching 3.8 / 1.2 /
12.4 / 10.2 %; P1 = 8 cn bs^2 4.1 / 1.2 / 10.4 / 10.2 %; a left-right tolerance of 1 px with
uniqueness 5: 4.0 / 1.3 / 11.2 / 10.4 %.  Without filling: 7.0 / 5.0 / 19.5 / 17.3 %.

Conventions: :mod:`tasks.core.geometry` (OpenCV pixel centres, ``cam_from_world``, z-depth);
disparities are in pixels of the left image, NaN where invalid; depth is metres.
"""

from __future__ import annotations

import logging
import math
import time
import warnings
from pathlib import Path

import cv2
import numpy as np

from pipeline.artifacts import export_metrics
from pipeline.taskdef import schema, task
from tasks.core.artifacts import DepthMap, InputError, Metrics, StereoDepth
from tasks.core.depth import frame_points, gt_cloud_metrics
from tasks.core.outputs import StereoOutput
from tasks.io.middlebury import _read_gt, find_middlebury_files, read_stereo_pair

log = logging.getLogger(__name__)

# Every option of the stage with its default (the config schema is generated from this).
DEFAULT_PARAMS: dict = {
    # --- disparity range ---------------------------------------------------------------
    "num_disparities": 0,  # searched disparities (multiple of 16); 0: derived, see below
    "min_disparity": 0,  # px, smallest disparity searched (when num_disparities > 0)
    "depth_range_m": None,  # [z_near, z_far] metres: range fx*b/z_far .. fx*b/z_near; None:
    #                         the indoor planner uses the scene's depth range, else the width
    "max_disparity_fraction": 0.125,  # no depth range: search 0 .. this * image width
    "disparity_margin": 0.1,  # depth range: widen the disparity range by this fraction
    # --- matching (OpenCV StereoSGBM) ----------------------------------------------------
    "block_size": 0,  # odd window of the pixel cost; 0: 3 up to 800 px, 5 to 1600, then 7
    "use_color": False,  # True: match all three channels (cn = 3); grey measured better
    "mode": "hh",  # "sgbm" (5 paths), "hh" (8 paths), "sgbm_3way" (3 paths, fast), "hh4"
    "p1_factor": 16.0,  # P1 = p1_factor * cn * block_size^2 (small disparity changes)
    "p2_factor": 32.0,  # P2 = p2_factor * cn * block_size^2 (disparity jumps)
    "pre_filter_cap": 63,  # clip of the x-derivative OpenCV matches on (1 .. 63)
    "uniqueness_ratio": 10,  # % margin of the best cost over the second best
    "speckle_window_px": 0,  # speckles smaller than this are removed; 0: image area / 2000
    "speckle_range_px": 2,  # max disparity step inside one speckle region
    # --- post-processing (hand-written) -------------------------------------------------
    "lr_check": True,  # left-right consistency check (a right-view match is computed)
    "lr_max_diff_px": 0.5,  # reject |d_L(x) - d_R(x - d_L(x))| above this
    "fill_holes": True,  # fill rejected pixels (occlusions: background; mismatches: median)
    "weighted_median": True,  # edge-aware weighted median guided by the left image
    "wm_radius": 0,  # window radius of the weighted median (px); 0: max(W, H) / 40
    "wm_eps": 0.0001,  # guided-filter regulariser (intensities in [0, 1]; smaller: sharper)
    "wm_step_px": 1.0,  # disparity histogram bin of the weighted median
    "smooth_radius": 2,  # sub-pixel smoothing: edge-aware mean over this radius (px); 0: off
    "smooth_max_diff_px": 0.5,  # ... replacing a disparity only where it moves less than this
    # --- evaluation of the stereo clouds (stereo.cloud_metrics, built-in scene) ------------
    "tau_m": 0.005,  # distance threshold of precision / completeness / F-score
    "eval_spacing_m": 0.0025,  # spacing of the ground-truth surface samples
    "eval_stride": 2,  # use every n-th pixel (both directions) of each depth map
    "eval_min_confidence": 0.0,  # evaluate pixels with at least this confidence (filled: <= 0.1)
}

MODES = {
    "sgbm": cv2.STEREO_SGBM_MODE_SGBM,
    "hh": cv2.STEREO_SGBM_MODE_HH,
    "sgbm_3way": cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    "hh4": cv2.STEREO_SGBM_MODE_HH4,
}


# ----------------------------------------------------------------------------- params


def check_mode(mode: str) -> None:
    """ValueError unless ``mode`` is one of :data:`MODES`."""
    if mode not in MODES:
        raise ValueError(f"stereo mode {mode!r} is not one of {sorted(MODES)}")


def auto_block_size(width: int, height: int) -> int:
    """Default SGBM window: 3 px up to 800 px, 5 px up to 1600 px, 7 px above."""
    side = max(width, height)
    return 3 if side <= 800 else 5 if side <= 1600 else 7


def disparity_range(
    width: int, params: dict, fx: float | None = None, baseline_m: float | None = None
) -> tuple[int, int]:
    """``(min_disparity, num_disparities)`` for SGBM; ``num_disparities`` is a multiple of 16.

    In order: ``params["num_disparities"]`` (> 0, with ``min_disparity``); a depth range
    ``params["depth_range_m"]`` = [z_near, z_far] with ``fx`` (px) and ``baseline_m`` gives
    ``fx b / z_far .. fx b / z_near`` widened by ``disparity_margin``; else 0 .. width *
    ``max_disparity_fraction``.
    """
    num = int(params["num_disparities"] or 0)
    if num > 0:
        return int(params["min_disparity"] or 0), 16 * math.ceil(num / 16)
    zr = params["depth_range_m"]
    if zr is not None and fx is not None and baseline_m is not None:
        z_near, z_far = float(zr[0]), float(zr[1])
        if not (0 < z_near < z_far):
            raise InputError(f"stereo depth_range_m={list(zr)} must be 0 < z_near < z_far")
        margin = float(params["disparity_margin"])
        d_lo = fx * baseline_m / z_far * (1 - margin)
        d_hi = fx * baseline_m / z_near * (1 + margin)
        lo = max(0, int(math.floor(d_lo)))
        return lo, 16 * max(1, math.ceil((d_hi - lo + 1) / 16))
    frac = float(params["max_disparity_fraction"])
    return 0, 16 * max(1, math.ceil(width * frac / 16))


# ----------------------------------------------------------------------------- helpers


def _check_pair(left: np.ndarray, right: np.ndarray, names=("left", "right")) -> None:
    for img, nm in zip((left, right), names):
        if not isinstance(img, np.ndarray) or img.ndim not in (2, 3) or img.size == 0:
            shape = getattr(img, "shape", None)
            raise InputError(f"{nm}: not an image (shape {shape})")
    if left.shape[:2] != right.shape[:2]:
        raise InputError(
            f"stereo pair of different sizes: {names[0]} is {left.shape[1]}x{left.shape[0]}, "
            f"{names[1]} is {right.shape[1]}x{right.shape[0]} (a rectified pair has one size)"
        )


def _as_uint8(img: np.ndarray, color: bool) -> np.ndarray:
    """(H, W, 3) uint8 RGB, or (H, W) grey when not ``color``; floats <= 1 are taken as [0, 1]."""
    img = np.asarray(img)
    if img.dtype != np.uint8:
        f = img.astype(np.float64)
        if img.dtype.kind == "f" and np.nanmax(f) <= 1.0:
            f = f * 255.0
        img = np.clip(np.nan_to_num(f) + 0.5, 0, 255).astype(np.uint8)
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    if img.shape[2] == 4:
        img = img[:, :, :3]
    if not color:
        return cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2GRAY)
    return np.ascontiguousarray(img)


def _sgbm_matcher(params: dict, min_d: int, num_d: int, bs: int, cn: int, speckle: int):
    check_mode(params["mode"])
    return cv2.StereoSGBM_create(
        minDisparity=int(min_d),
        numDisparities=int(num_d),
        blockSize=int(bs),
        P1=int(round(params["p1_factor"] * cn * bs * bs)),
        P2=int(round(params["p2_factor"] * cn * bs * bs)),
        disp12MaxDiff=-1,  # our own left-right check
        preFilterCap=int(params["pre_filter_cap"]),
        uniquenessRatio=int(params["uniqueness_ratio"]),
        speckleWindowSize=int(speckle),
        speckleRange=int(params["speckle_range_px"]),
        mode=MODES[params["mode"]],
    )


def _match(matcher, left: np.ndarray, right: np.ndarray, pad: int) -> np.ndarray:
    """(H, W) float32 left-view disparity (NaN invalid); images padded left by ``pad`` px.

    OpenCV leaves the ``min + num`` leftmost columns without a disparity (their range would
    leave the right image); replicating the border keeps the full range for every real pixel.
    """
    if pad > 0:
        left = cv2.copyMakeBorder(left, 0, 0, pad, 0, cv2.BORDER_REPLICATE)
        right = cv2.copyMakeBorder(right, 0, 0, pad, 0, cv2.BORDER_REPLICATE)
    raw = matcher.compute(left, right)[:, pad:]
    disp = raw.astype(np.float32) / 16.0
    disp[raw < (matcher.getMinDisparity() * 16)] = np.nan
    return disp


def _nearest_valid(d: np.ndarray, valid: np.ndarray, direction: str) -> np.ndarray:
    """(H, W): the value of the nearest valid pixel of ``d`` in ``direction`` (itself included).

    ``direction``: "l", "r", "u", "d" or a diagonal "ul", "ur", "dl", "dr"; NaN where that
    direction has no valid pixel.
    """
    mirrored = {"r": ("l", 1), "d": ("u", 0), "ur": ("ul", 1), "dl": ("ul", 0)}
    if direction in mirrored:
        base, axis = mirrored[direction]
        return np.flip(_nearest_valid(np.flip(d, axis), np.flip(valid, axis), base), axis)
    if direction == "dr":
        return _nearest_valid(d[::-1, ::-1], valid[::-1, ::-1], "ul")[::-1, ::-1]
    if direction == "u":
        return _nearest_valid(d.T, valid.T, "l").T
    H, W = d.shape
    if direction == "l":  # index of the last valid column so far, per row
        idx = np.maximum.accumulate(np.where(valid, np.arange(W)[None, :], -1), axis=1)
        out = np.take_along_axis(d, np.maximum(idx, 0), axis=1)
        out[idx < 0] = np.nan
        return out
    if direction == "ul":  # row by row: carry the previous row's result one column right
        out = np.empty(d.shape, dtype=np.float32)
        carried = np.full(W, np.nan, dtype=np.float32)
        for y in range(H):
            out[y] = np.where(valid[y], d[y], carried)
            carried[1:] = out[y, :-1]
            carried[0] = np.nan
        return out
    raise ValueError(f"direction {direction!r} is not one of l, r, u, d, ul, ur, dl, dr")


class _GuidedFilter:
    """He et al.'s guided filter with a colour (or grey) guide, radius ``r``, regulariser eps.

    :meth:`filter` takes (H, W) or (H, W, C) float32 inputs (C filtered independently, in
    one box-filter call per term).
    """

    def __init__(self, guide: np.ndarray, r: int, eps: float):
        guide = np.asarray(guide, dtype=np.float32)
        if guide.ndim == 2:
            guide = guide[:, :, None]
        self.I = guide
        self.r = int(r)
        n = guide.shape[2]
        self.mean_I = self._box(guide).reshape(guide.shape)
        cov = np.empty(guide.shape[:2] + (n, n), dtype=np.float32)
        for i in range(n):
            for j in range(i, n):
                c = (
                    self._box(guide[:, :, i] * guide[:, :, j])
                    - self.mean_I[:, :, i] * (self.mean_I[:, :, j])
                )
                cov[:, :, i, j] = cov[:, :, j, i] = c
        cov += eps * np.eye(n, dtype=np.float32)
        self.inv = np.linalg.inv(cov.astype(np.float64)).astype(np.float32)

    def _box(self, x: np.ndarray) -> np.ndarray:
        k = 2 * self.r + 1
        return cv2.boxFilter(x, -1, (k, k), normalize=True, borderType=cv2.BORDER_REFLECT)

    def _box_n(self, x: np.ndarray) -> np.ndarray:
        """Box filter of an (H, W, C) array, C up to any size (OpenCV takes <= 512)."""
        if x.ndim == 2:
            return self._box(x)
        out = np.empty_like(x)
        for c0 in range(0, x.shape[2], 256):
            part = np.ascontiguousarray(x[:, :, c0 : c0 + 256])
            out[:, :, c0 : c0 + 256] = self._box(part).reshape(part.shape)
        return out

    def filter(self, p: np.ndarray) -> np.ndarray:
        p = np.asarray(p, dtype=np.float32)
        squeeze = p.ndim == 2
        if squeeze:
            p = p[:, :, None]
        n = self.I.shape[2]
        mean_p = self._box_n(p)  # (H, W, C)
        cov_Ip = np.stack(
            [
                self._box_n(self.I[:, :, i : i + 1] * p) - self.mean_I[:, :, i : i + 1] * mean_p
                for i in range(n)
            ],
            axis=2,
        )  # (H, W, n, C)
        a = np.einsum("hwij,hwjc->hwic", self.inv, cov_Ip)  # (H, W, n, C)
        b = mean_p - np.einsum("hwic,hwi->hwc", a, self.mean_I)
        q = self._box_n(b)
        for i in range(n):
            q += self._box_n(np.ascontiguousarray(a[:, :, i])) * self.I[:, :, i : i + 1]
        return q[:, :, 0] if squeeze else q


def weighted_median(
    disp: np.ndarray,
    valid: np.ndarray,
    guide: np.ndarray,
    radius: int,
    eps: float,
    step: float = 1.0,
    chunk: int = 16,
) -> np.ndarray:
    """Edge-aware weighted median of ``disp`` over ``valid`` pixels, guided by ``guide``.

    ``disp`` (H, W) px, ``valid`` (H, W) bool, ``guide`` (H, W, 3) or (H, W) in [0, 1].  The
    weights are those of the guided filter (radius, eps), so pixels of similar colour in the
    window count most.  Disparities are binned to ``lo + k * step`` (lo: the smallest valid
    one); the weighted cumulative histogram up to bin k is the guided filter of
    ``valid & (bin <= k)`` divided by that of ``valid`` (Ma et al. 2013), and the median is
    interpolated linearly inside the bin where it crosses one half.  NaN where it never does.
    """
    gf = _GuidedFilter(guide, radius, eps)
    d = np.where(valid, disp, np.nan).astype(np.float32)
    if not np.isfinite(d).any():
        return d
    lo, hi = float(np.nanmin(d)), float(np.nanmax(d))
    n_levels = int(round((hi - lo) / step)) + 1
    # bin k holds the disparities nearest to lo + k * step; invalid pixels are in no bin
    q = np.where(valid, np.round((np.nan_to_num(d, nan=lo) - lo) / step), n_levels + 1)
    q = q.astype(np.float32)
    total = np.maximum(gf.filter(valid.astype(np.float32)), 1e-6)
    H, W = d.shape
    out = np.full((H, W), np.nan, dtype=np.float32)
    prev = np.zeros((H, W), dtype=np.float32)  # normalised cumulative weight below bin k
    done = np.zeros((H, W), dtype=bool)
    for k0 in range(0, n_levels, chunk):
        ks = np.arange(k0, min(n_levels, k0 + chunk), dtype=np.float32)
        ind = (q[:, :, None] <= ks[None, None, :]).astype(np.float32)
        cum = gf.filter(ind) / total[:, :, None]  # (H, W, C) weighted share of bins <= k
        for j, k in enumerate(ks):
            ck = np.maximum(cum[:, :, j], prev)  # monotone despite the filter's negative lobes
            hit = (~done) & (ck >= 0.5)
            if hit.any():  # spread bin k's weight over [k - 1/2, k + 1/2] to interpolate
                frac = np.clip((0.5 - prev[hit]) / np.maximum(ck[hit] - prev[hit], 1e-6), 0, 1)
                out[hit] = lo + step * (k - 0.5 + frac)
                done |= hit
            prev = ck
        if done.all():
            break
    return np.clip(out, lo, hi)


def smooth_subpixel(
    disp: np.ndarray, guide: np.ndarray, radius: int, max_diff: float, eps: float = 1e-3
) -> np.ndarray:
    """Edge-aware local mean of ``disp`` (H, W) px guided by ``guide`` (H, W, 3) in [0, 1].

    SGBM's parabola fit pulls sub-pixel disparities towards integers ("pixel locking", up to
    0.15 px on a slanted plane); a guided-filter mean over ``radius`` (exact for planes
    inside the window) removes most of it.  Pixels keep their value where the mean moves it
    by ``max_diff`` px or more (depth edges, thin structures).
    """
    valid = np.isfinite(disp)
    gf = _GuidedFilter(guide, radius, eps)
    v = valid.astype(np.float32)
    num_den = gf.filter(np.stack([np.where(valid, disp, 0.0).astype(np.float32), v], axis=2))
    mean = num_den[:, :, 0] / np.maximum(num_den[:, :, 1], 1e-6)
    with np.errstate(invalid="ignore"):
        ok = valid & (np.abs(mean - disp) < max_diff) & (num_den[:, :, 1] > 0.5)
    return np.where(ok, mean, disp).astype(np.float32)


def lr_check(
    disp_left: np.ndarray,
    disp_right: np.ndarray,
    max_diff: float,
    disparities: range | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Left-right consistency of a left-view and a right-view disparity map (H, W) px.

    Returns ``consistent`` (H, W) bool (``|d_L(x) - d_R(x - d_L(x))| <= max_diff``), the
    difference (H, W) float32 (NaN where it cannot be formed) and ``occluded`` (H, W) bool:
    inconsistent pixels whose scanline in the right view meets the right disparity function
    at no searched disparity (Hirschmüller 2008), i.e. pixels hidden in the right view; the
    other inconsistent ones are mismatches.  ``disparities``: the searched integers.
    """
    H, W = disp_left.shape
    xs = np.arange(W, dtype=np.float32)[None, :]
    xr = np.rint(xs - disp_left)
    inside = np.isfinite(xr) & (xr >= 0) & (xr < W)
    xi = np.where(inside, xr, 0).astype(np.intp)
    d_at = np.take_along_axis(disp_right, xi, axis=1)
    diff = np.where(inside, np.abs(disp_left - d_at), np.nan).astype(np.float32)
    consistent = np.isfinite(diff) & (diff <= max_diff)
    if disparities is None:
        finite = disp_left[np.isfinite(disp_left)]
        top = int(np.ceil(finite.max())) + 1 if finite.size else 1
        disparities = range(0, top)
    meets = np.zeros((H, W), dtype=bool)
    cols = np.arange(W)
    for d in disparities:
        x2 = cols - d
        ok = (x2 >= 0) & (x2 < W)
        if not ok.any():
            continue
        hit = np.zeros((H, W), dtype=bool)
        hit[:, ok] = np.abs(disp_right[:, x2[ok]] - d) <= max_diff
        meets |= hit
    occluded = ~consistent & ~meets
    return consistent, diff, occluded


def _extrapolate_rows(d: np.ndarray, valid: np.ndarray, n_fit: int, max_slope: float) -> np.ndarray:
    """(H, W) per-row line fitted to the first ``n_fit`` valid pixels of each row, NaN if none.

    For the left image border, where a surface runs out of the right view: its disparity
    continues the nearest matched part of the row, slope (px / px) clipped to ``max_slope``.
    """
    H, W = d.shape
    out = np.full((H, W), np.nan, dtype=np.float32)
    xs = np.arange(W, dtype=np.float64)
    for y in range(H):
        cols = np.flatnonzero(valid[y])[:n_fit]
        if cols.size == 0:
            continue
        vals = d[y, cols].astype(np.float64)
        slope = 0.0
        if cols.size >= 4 and cols[-1] - cols[0] >= n_fit // 2:
            slope = float(
                np.clip(np.polyfit(cols.astype(np.float64), vals, 1)[0], -max_slope, max_slope)
            )
        x0 = cols[0]
        out[y] = np.median(vals[:4]) + slope * (xs - x0)
    return out


def fill_holes(disp: np.ndarray, valid: np.ndarray, occluded: np.ndarray) -> np.ndarray:
    """Fill the pixels of ``disp`` (H, W) px that are not ``valid``.

    Occluded pixels take the background, the lower of the nearest valid disparities to the
    left and to the right on the scanline; others (mismatches) the median of the nearest
    valid disparities in 8 directions.  NaN where no direction has a valid pixel.
    """
    d = np.where(valid, disp, np.nan).astype(np.float32)
    left = _nearest_valid(d, valid, "l")
    right = _nearest_valid(d, valid, "r")
    background = np.fmin(left, right)
    out = d.copy()
    holes = ~valid
    occ = holes & occluded
    out[occ] = background[occ]
    mis = holes & ~occluded
    if mis.any():
        dirs = [left, right] + [
            _nearest_valid(d, valid, k) for k in ("u", "d", "ul", "ur", "dl", "dr")
        ]
        stack = np.stack([a[mis] for a in dirs])
        with warnings.catch_warnings():  # all-NaN columns: no valid pixel in any direction
            warnings.simplefilter("ignore", RuntimeWarning)
            out[mis] = np.nanmedian(stack, axis=0)
    # the left image border: a surface running out of the right view continues its row
    border = holes & ~np.isfinite(left)
    if border.any():
        W = d.shape[1]
        ext = _extrapolate_rows(d, valid, max(8, W // 15), 0.5)
        out[border] = ext[border]
    return out


def _texture(gray: np.ndarray, block: int) -> np.ndarray:
    """(H, W) mean absolute x-gradient (grey levels per px) over a ``block`` window."""
    gx = cv2.Sobel(gray.astype(np.float32), cv2.CV_32F, 1, 0, ksize=3) / 8.0
    return cv2.blur(np.abs(gx), (block, block))


def _match_pair(left: np.ndarray, right: np.ndarray, params: dict, min_d: int, num_d: int):
    """Raw SGBM on the pair and, for the left-right check, on the mirrored pair."""
    H, W = left.shape[:2]
    color = bool(params["use_color"])
    L, R = _as_uint8(left, color), _as_uint8(right, color)
    cn = 3 if color else 1
    bs = int(params["block_size"]) or auto_block_size(W, H)
    if bs % 2 == 0 or bs < 1:
        raise InputError(f"stereo block_size={bs} must be odd and >= 1")
    speckle = int(params["speckle_window_px"])
    speckle = speckle if speckle > 0 else int(round(H * W / 2000))
    matcher = _sgbm_matcher(params, min_d, num_d, bs, cn, speckle)
    pad = max(0, min_d + num_d)
    dl = _match(matcher, L, R, pad)
    dr = None
    if params["lr_check"]:
        dr = _match(
            matcher, np.ascontiguousarray(R[:, ::-1]), np.ascontiguousarray(L[:, ::-1]), pad
        )
        dr = np.ascontiguousarray(dr[:, ::-1])
    return L, dl, dr, bs


def _disparity(left, right, params, min_d, num_d) -> dict:
    """Everything :func:`compute_disparity` computes, as a dict of (H, W) arrays."""
    t0 = time.perf_counter()
    H, W = left.shape[:2]
    L, dl, dr, bs = _match_pair(left, right, params, min_d, num_d)
    raw_valid = np.isfinite(dl)
    if dr is not None:
        consistent, diff, occluded = lr_check(
            dl, dr, float(params["lr_max_diff_px"]), range(min_d, min_d + num_d)
        )
        consistent &= raw_valid
    else:
        consistent, diff, occluded = raw_valid, np.zeros((H, W), np.float32), ~raw_valid
    disp = np.where(consistent, dl, np.nan).astype(np.float32)
    filled = np.zeros((H, W), dtype=bool)
    if params["fill_holes"] and consistent.any():
        disp = fill_holes(dl, consistent, occluded)
        filled = ~consistent & np.isfinite(disp)
    if params["weighted_median"] and np.isfinite(disp).any():
        rgb = _as_uint8(left, True).astype(np.float32) / 255.0
        radius = int(params["wm_radius"]) or max(2, int(round(max(W, H) / 40)))
        wm = weighted_median(
            disp,
            np.isfinite(disp),
            rgb,
            radius,
            float(params["wm_eps"]),
            float(params["wm_step_px"]),
        )
        # keep the matched (or filled) sub-pixel value where the median agrees with it
        with np.errstate(invalid="ignore"):
            agree = np.abs(wm - disp) <= float(params["wm_step_px"])
        disp = np.where(agree, disp, wm).astype(np.float32)
        if not params["fill_holes"]:  # the median only filters, it fills nothing
            disp[~consistent] = np.nan
    if int(params["smooth_radius"]) > 0 and np.isfinite(disp).any():
        disp = smooth_subpixel(
            disp,
            _as_uint8(left, True).astype(np.float32) / 255.0,
            int(params["smooth_radius"]),
            float(params["smooth_max_diff_px"]),
        )
    # confidence: left-right agreement x texture x agreement with the filtered map
    gray = L if L.ndim == 2 else cv2.cvtColor(L, cv2.COLOR_RGB2GRAY)
    tex = _texture(gray, bs)
    c_tex = tex / (tex + 2.0)
    tol = max(float(params["lr_max_diff_px"]), 1e-3)
    c_lr = np.where(consistent, 1.0 - 0.5 * np.nan_to_num(diff, nan=tol) / tol, 0.1)
    with np.errstate(invalid="ignore"):
        c_agree = np.where(consistent, np.exp(-np.abs(np.nan_to_num(disp - dl))), 1.0)
    conf = (c_lr * c_tex * c_agree).astype(np.float32)
    conf[~np.isfinite(disp)] = 0.0
    return {
        "disparity_px": disp.astype(np.float32),
        "confidence": np.clip(conf, 0, 1),
        "filled": filled,
        "raw_px": dl,
        "right_px": dr,
        "consistent": consistent,
        "occluded": occluded & ~consistent,
        "block_size": bs,
        "seconds": time.perf_counter() - t0,
    }


def compute_disparity(
    left_rgb: np.ndarray,
    right_rgb: np.ndarray,
    params,
    min_disparity: int = 0,
    num_disparities: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Left-view disparity and confidence of a rectified pair.

    ``left_rgb``, ``right_rgb``: (H, W, 3) uint8 (or (H, W) grey) images of one size;
    ``params``: the matching values of :data:`DEFAULT_PARAMS` (all of them, e.g.
    ``pipeline.taskdef.defaults(SgbmStereoConfig, block_size=5)``); the searched range is
    ``[min_disparity, min_disparity + num_disparities)`` px (``num_disparities`` rounded up to
    a multiple of 16), or from :func:`disparity_range` when ``num_disparities`` is None.
    Returns ``disparity_px`` (H, W) float32 px (NaN invalid) and ``confidence`` (H, W)
    float32 in [0, 1].
    """
    out = _compute(left_rgb, right_rgb, params, min_disparity, num_disparities)
    return out["disparity_px"], out["confidence"]


def _compute(left_rgb, right_rgb, params, min_disparity=0, num_disparities=None, fx=None, b=None):
    left, right = np.asarray(left_rgb), np.asarray(right_rgb)
    _check_pair(left, right)
    if num_disparities is None:
        min_d, num_d = disparity_range(left.shape[1], params, fx, b)
    else:
        min_d, num_d = int(min_disparity), 16 * max(1, math.ceil(int(num_disparities) / 16))
    out = _disparity(left, right, params, min_d, num_d)
    out.update(min_disparity=min_d, num_disparities=num_d)
    return out


def stereo_depth(
    left_rgb: np.ndarray,
    right_rgb: np.ndarray,
    K: np.ndarray,
    baseline_m: float,
    params,
    name: str = "",
    cam_from_world: np.ndarray | None = None,
) -> StereoDepth:
    """Disparity, z-depth and confidence of a rectified pair.

    ``K`` (3, 3) is the left camera's (our convention; the right camera has the same K),
    ``baseline_m`` the distance of the two centres in metres (the right camera sits at
    +baseline along the left camera's x axis).  Depth ``z = baseline_m * fx / d`` metres.
    InputError (naming ``name``) for a non-positive baseline, a bad K or a bad pair.
    """
    label = name or "stereo pair"
    try:
        b = float(baseline_m)
    except (TypeError, ValueError):
        raise InputError(f"{label}: stereo baseline_m={baseline_m!r} is not a number") from None
    if not (math.isfinite(b) and b > 0):
        raise InputError(f"{label}: stereo baseline_m={baseline_m!r} must be > 0 (metres)")
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.isfinite(K).all() or K[0, 0] <= 0:
        raise InputError(f"{label}: left camera K must be a finite (3, 3) with fx > 0, got {K}")
    left, right = np.asarray(left_rgb), np.asarray(right_rgb)
    _check_pair(left, right, (f"{label} left", f"{label} right"))
    fx = float(K[0, 0])
    out = _compute(left, right, params, fx=fx, b=b)
    disp = out["disparity_px"]
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = np.where(disp > 0, b * fx / disp, np.nan).astype(np.float32)
    pose = np.full((3, 4), np.nan) if cam_from_world is None else np.asarray(cam_from_world, float)
    log.info(
        "stereo %s: %dx%d, disparities %d..%d, %.1f %% matched, %.1f %% filled, %.2f s",
        label,
        left.shape[1],
        left.shape[0],
        out["min_disparity"],
        out["min_disparity"] + out["num_disparities"] - 1,
        100 * out["consistent"].mean(),
        100 * out["filled"].mean(),
        out["seconds"],
    )
    return StereoDepth(
        name=name,
        disparity_px=disp,
        depth_z_m=depth,
        confidence=out["confidence"],
        K=K,
        cam_from_world=pose,
        baseline_m=b,
        filled=out["filled"],
        min_disparity=int(out["min_disparity"]),
        num_disparities=int(out["num_disparities"]),
        seconds=float(out["seconds"]),
    )


# ----------------------------------------------------------------------------- evaluation


def disparity_metrics(
    disparity: np.ndarray, gt_disparity: np.ndarray, mask: np.ndarray | None = None
) -> dict:
    """Scores of a disparity map (H, W) px against ground truth (H, W) px (NaN: unknown).

    Over the pixels with known ground truth (and ``mask``, if given): ``bad1`` / ``bad2``,
    the share with ``|d - d_gt| > 1`` / ``> 2`` px where an invalid (NaN) output counts as
    bad; ``coverage``, the share with a valid output; ``mae_px``, the mean absolute error
    over the valid ones; ``n_known``, the number of pixels scored.  Shares are in [0, 1].
    """
    d = np.asarray(disparity, dtype=np.float64)
    gt = np.asarray(gt_disparity, dtype=np.float64)
    if d.shape != gt.shape:
        raise ValueError(f"disparity {d.shape} and ground truth {gt.shape} differ in shape")
    known = np.isfinite(gt)
    if mask is not None:
        known &= np.asarray(mask, dtype=bool)
    n = int(known.sum())
    if n == 0:
        nan = float("nan")
        return {"bad1": nan, "bad2": nan, "coverage": nan, "mae_px": nan, "n_known": 0}
    err = np.abs(d[known] - gt[known])
    valid = np.isfinite(err)
    err_bad = np.where(valid, err, np.inf)
    return {
        "bad1": float((err_bad > 1.0).mean()),
        "bad2": float((err_bad > 2.0).mean()),
        "coverage": float(valid.mean()),
        "mae_px": float(err[valid].mean()) if valid.any() else float("nan"),
        "n_known": n,
    }


def depth_metrics(depth_z_m: np.ndarray, gt_depth_z_m: np.ndarray) -> dict:
    """``absrel``: mean ``|z - z_gt| / z_gt`` over pixels where both are valid (H, W) metres;
    ``coverage``: share of the pixels with known ``z_gt`` that have a valid ``z``."""
    z = np.asarray(depth_z_m, dtype=np.float64)
    gt = np.asarray(gt_depth_z_m, dtype=np.float64)
    known = np.isfinite(gt) & (gt > 0)
    both = known & np.isfinite(z)
    if not known.any():
        return {"absrel": float("nan"), "coverage": float("nan")}
    absrel = float(np.mean(np.abs(z[both] - gt[both]) / gt[both])) if both.any() else float("nan")
    return {"absrel": absrel, "coverage": float(both.sum() / known.sum())}


# ----------------------------------------------------------------------------- Middlebury


def read_middlebury_pair(folder: str | Path):
    """A Middlebury 2001 / 2003 pair: ``(left, right, gt_disparity, meta)``.

    ``left`` / ``right``: (H, W, 3) uint8 RGB; ``gt_disparity``: (H, W) float32 px of the
    left view, NaN where unknown (0 in the file), or None when the folder has none; ``meta``:
    {"name", "left", "right", "gt", "scale"} (file paths and the ground-truth scale, stored
    values per pixel of disparity).  Layouts: :data:`MIDDLEBURY_LAYOUTS`.
    """
    folder = Path(folder)
    lp, rp, gp, scale = find_middlebury_files(folder)
    left, right = read_stereo_pair(lp, rp)
    gt = None
    if gp is not None:
        gt = _read_gt(gp, scale)
        if gt.shape != left.shape[:2]:
            raise InputError(
                f"{gp}: ground truth is {gt.shape[1]}x{gt.shape[0]} but {lp} is "
                f"{left.shape[1]}x{left.shape[0]}"
            )
    meta = {
        "name": folder.name,
        "left": str(lp),
        "right": str(rp),
        "gt": str(gp) if gp is not None else None,
        "scale": scale,
    }
    return left, right, gt, meta


def colorize_disparity(disp: np.ndarray, d_max: float | None = None) -> np.ndarray:
    """(H, W, 3) uint8 RGB picture of a disparity map (turbo colour map, black: invalid)."""
    d = np.asarray(disp, dtype=np.float32)
    finite = np.isfinite(d)
    top = d_max if d_max else (float(np.nanpercentile(d, 99.5)) if finite.any() else 1.0)
    v = np.clip(np.nan_to_num(d, nan=0.0) / max(top, 1e-6) * 255.0, 0, 255).astype(np.uint8)
    bgr = cv2.applyColorMap(v, cv2.COLORMAP_TURBO)
    bgr[~finite] = 0
    return np.ascontiguousarray(bgr[:, :, ::-1])


# ------------------------------------------------------------------------------------------
# Stage wiring: config schemas and planners (declarative; the engine runs the tasks)
# ------------------------------------------------------------------------------------------

# sgbm 2: the right image comes from the dataset's stereo_partners
VERSION = {"sgbm": "2", "metrics": "1", "pair_metrics": "1", "cloud_metrics": "1"}
N_EXPORTED = 4  # disparity pictures written under stereo/ (the first views)

SgbmStereoConfig = schema("SgbmStereoConfig", "tasks.dense.stereo:plan_sgbm", DEFAULT_PARAMS)
CONFIGS = {("stereo", "sgbm"): SgbmStereoConfig}

# What the matching reads (both kinds of pair): every value but the evaluation's.
_SGBM_READS = (
    "num_disparities",
    "min_disparity",
    "depth_range_m",
    "max_disparity_fraction",
    "disparity_margin",
    "block_size",
    "use_color",
    "mode",
    "p1_factor",
    "p2_factor",
    "pre_filter_cap",
    "uniqueness_ratio",
    "speckle_window_px",
    "speckle_range_px",
    "lr_check",
    "lr_max_diff_px",
    "fill_holes",
    "weighted_median",
    "wm_radius",
    "wm_eps",
    "wm_step_px",
    "smooth_radius",
    "smooth_max_diff_px",
)


def scene_depth_range(depth_z_m: np.ndarray) -> list | None:
    """[z_near, z_far] metres of a ground-truth depth map, None where it has no depth."""
    z = np.asarray(depth_z_m, dtype=np.float64)
    z = z[np.isfinite(z) & (z > 0)]
    return [float(z.min()), float(z.max())] if z.size else None


@task("stereo.sgbm", version=VERSION["sgbm"], reads=_SGBM_READS)
def _stereo_task(params, view, right) -> StereoDepth:
    """A rendered view of the built-in scene (``view.rgb``, true pose) and its stereo partner
    (``right``: an ImageArtifact, the dataset's ``stereo_partners``)."""
    p = dict(params)
    if p["depth_range_m"] is None and not p["num_disparities"]:
        # the built-in scene: the rig's working range is the scene's depth range
        p["depth_range_m"] = scene_depth_range(view.depth_z_m)
    return stereo_depth(
        view.rgb,
        right.rgb,
        view.K,
        view.stereo_baseline_m,
        p,
        name=view.name,
        cam_from_world=view.cam_from_world,
    )


def gt_disparity(view) -> np.ndarray:
    """(H, W) float32 ground-truth disparity fx * b / z of a rendered view, NaN where none."""
    z = np.asarray(view.depth_z_m, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        d = np.where(z > 0, float(view.K[0, 0]) * float(view.stereo_baseline_m) / z, np.nan)
    return d.astype(np.float32)


@task("stereo.metrics", version=VERSION["metrics"])
def _metrics_task(params, depths: list, views: list) -> Metrics:
    values: dict = {}
    rows = []
    for sd, view in zip(depths, views):
        m = disparity_metrics(sd.disparity_px, gt_disparity(view))
        dm = depth_metrics(sd.depth_z_m, view.depth_z_m)
        row = {
            "bad1": m["bad1"],
            "bad2": m["bad2"],
            "coverage": m["coverage"],
            "mae_px": m["mae_px"],
            "absrel": dm["absrel"],
        }
        rows.append(row)
        for k, v in row.items():
            values[f"stereo.{sd.name}.{k}"] = v
    for k in ("bad1", "bad2", "coverage", "mae_px", "absrel"):
        vals = [r[k] for r in rows if np.isfinite(r[k])]
        values[f"stereo.{k}"] = float(np.mean(vals)) if vals else float("nan")
    values["stereo.views"] = len(rows)
    log.info(
        "stereo: %d views, bad1 %.2f %%, coverage %.1f %%, AbsRel %.4f",
        len(rows),
        100 * values["stereo.bad1"],
        100 * values["stereo.coverage"],
        values["stereo.absrel"],
    )
    return Metrics(values=values)


def export_disparity(sd: StereoDepth, run_dir: Path) -> dict:
    """stereo/<view>_disparity.png (colour picture) and stereo/<view>_depth_mm.png (16 bit)."""
    out = Path(run_dir) / "stereo"
    out.mkdir(parents=True, exist_ok=True)
    d_max = float(sd.min_disparity + sd.num_disparities)
    pic = colorize_disparity(sd.disparity_px, d_max)
    cv2.imwrite(str(out / f"{sd.name}_disparity.png"), np.ascontiguousarray(pic[:, :, ::-1]))
    mm = np.nan_to_num(sd.depth_z_m * 1000.0, nan=0.0, posinf=0.0)
    cv2.imwrite(str(out / f"{sd.name}_depth_mm.png"), np.clip(mm + 0.5, 0, 65535).astype(np.uint16))
    return {
        f"stereo_{sd.name}_disparity": f"stereo/{sd.name}_disparity.png",
        f"stereo_{sd.name}_depth_mm": f"stereo/{sd.name}_depth_mm.png",
    }


@task("stereo.sgbm", version=VERSION["sgbm"], reads=_SGBM_READS)
def _pair_task(params, pair) -> StereoDepth:
    """A generic pair (``dataset=stereo``'s StereoPair): depth where focal and baseline are
    known, else the disparity alone (depth NaN)."""
    K = np.asarray(pair.K, np.float64)
    if np.isfinite(K).all() and np.isfinite(pair.baseline_m):
        return stereo_depth(pair.left, pair.right, K, pair.baseline_m, params, name=pair.name)
    out = _compute(pair.left, pair.right, params)
    h, w = out["disparity_px"].shape
    log.info(
        "stereo %s: %dx%d, disparities %d..%d, %.1f %% matched, %.1f %% filled, %.2f s "
        "(no focal length / baseline: disparity only)",
        pair.name,
        w,
        h,
        out["min_disparity"],
        out["min_disparity"] + out["num_disparities"] - 1,
        100 * out["consistent"].mean(),
        100 * out["filled"].mean(),
        out["seconds"],
    )
    return StereoDepth(
        name=pair.name,
        disparity_px=out["disparity_px"],
        depth_z_m=np.full((h, w), np.nan, np.float32),
        confidence=out["confidence"],
        K=K,
        cam_from_world=np.full((3, 4), np.nan),
        baseline_m=float("nan"),
        filled=out["filled"],
        min_disparity=int(out["min_disparity"]),
        num_disparities=int(out["num_disparities"]),
        seconds=float(out["seconds"]),
    )


@task("stereo.metrics", version=VERSION["pair_metrics"])
def _pair_metrics_task(params, depths: list, pairs: list) -> Metrics:
    """``stereo.<pair>.bad1`` / ``bad2`` / ``coverage`` / ``mae_px`` where a pair has ground
    truth, ``stereo.<pair>.valid_share`` for every pair, means over the pairs with GT."""
    values: dict = {}
    rows = []
    for sd, pair in zip(depths, pairs):
        values[f"stereo.{sd.name}.valid_share"] = float(np.isfinite(sd.disparity_px).mean())
        gt = np.asarray(pair.gt_disparity_px)
        if gt.size == 0:
            continue
        m = disparity_metrics(sd.disparity_px, gt)
        row = {k: m[k] for k in ("bad1", "bad2", "coverage", "mae_px")}
        rows.append(row)
        for k, v in row.items():
            values[f"stereo.{sd.name}.{k}"] = v
    for k in ("bad1", "bad2", "coverage", "mae_px"):
        vals = [r[k] for r in rows if np.isfinite(r[k])]
        values[f"stereo.{k}"] = float(np.mean(vals)) if vals else float("nan")
    values["stereo.views"] = len(rows)
    log.info(
        "stereo: %d pairs, %d with ground truth, bad1 %.2f %%",
        len(depths),
        len(rows),
        100 * values["stereo.bad1"],
    )
    return Metrics(values=values)


def stereo_cloud_points(sd: StereoDepth, stride: int = 1, min_confidence: float = 0.0):
    """(N, 3) world points (frame of ``sd.cam_from_world``, metres) of a stereo depth map,
    every ``stride``-th pixel with confidence >= ``min_confidence``."""
    z = np.asarray(sd.depth_z_m, np.float32)
    if min_confidence > 0:
        z = np.where(np.asarray(sd.confidence) >= min_confidence, z, np.nan).astype(np.float32)
    dm = DepthMap(name=sd.name, depth_z_m=z, K=sd.K, cam_from_world=sd.cam_from_world, units="m")
    return frame_points(dm, int(stride))


@task(
    "stereo.cloud_metrics",
    version=VERSION["cloud_metrics"],
    reads=("tau_m", "eval_spacing_m", "eval_stride", "eval_min_confidence"),
)
def _cloud_metrics_task(params, depths: list, meta) -> Metrics:
    """``stereo.cloud.*``: the stereo maps' points against the ground-truth mesh, per object.

    The built-in scene's stereo maps are posed by the true cameras (metres, ground-truth
    frame), so no alignment is needed: :func:`tasks.core.depth.gt_cloud_metrics`
    (``tasks.core.evaluation.cloud_metrics``: accuracy, completeness, F-score at ``tau_m``, overall,
    per object and for the textured objects).
    """
    stride, conf = int(params["eval_stride"]), float(params["eval_min_confidence"])
    pts = [stereo_cloud_points(sd, stride, conf) for sd in depths]
    pts = np.concatenate(pts) if pts else np.zeros((0, 3))
    m = gt_cloud_metrics(pts, meta, None, params["tau_m"], params["eval_spacing_m"])
    log.info(
        "stereo cloud: %d points, F %.3f, completeness %.3f, median accuracy %.2f mm",
        len(pts),
        m["fscore"],
        m["completeness"],
        1000 * m["accuracy_median_m"],
    )
    return Metrics(values={f"stereo.cloud.{k}": v for k, v in m.items()})


def plan_sgbm(cfg: dict, g) -> StereoOutput:
    """One SGBM task per stereo pair of the dataset, then metrics against ground truth.

    The pairs: ``dataset=stereo``'s ``stereo_pairs`` (:class:`tasks.core.artifacts.StereoPair`)
    or the built-in scene's ``renders`` with their ``stereo_partners``.  ``depths`` are
    :class:`StereoDepth` (metres, left camera; for the built-in scene posed by the true
    cameras); ``cloud_metrics`` where the dataset has ground truth and ``ingest`` is configured.
    """
    check_mode(cfg["mode"])
    ds = g.stage("dataset")
    if ds.stereo_pairs:  # dataset=stereo
        pairs, fn, metrics_fn, what = ds.stereo_pairs, _pair_task, _pair_metrics_task, "pair"
    elif ds.renders and ds.stereo_partners:  # the built-in scenes: a partner per render
        pairs, fn, metrics_fn, what = ds.renders, _stereo_task, _metrics_task, "view"
    else:
        raise InputError(
            "stereo needs stereo pairs: the dataset has no rectified stereo views; use "
            "dataset=stereo (a folder of pairs) or the built-in scene (dataset=indoor)"
        )
    depths = g.map(
        fn,
        {
            name: {
                "inputs": {what: node}
                | ({"right": ds.stereo_partners[name]} if what == "view" else {}),
                "describes": f"stereo pair {name}",
            }
            for name, node in pairs.items()
        },
        exports=export_disparity,
        export_views=N_EXPORTED,
    )
    metrics = g.task(
        metrics_fn,
        inputs={"depths": list(depths.values()), f"{what}s": list(pairs.values())},
        exports=export_metrics,
        describes=f"{len(depths)} stereo pairs",
    )
    if ds.stereo_pairs:
        return StereoOutput(depths=depths, metrics=metrics)
    cloud_metrics = None
    if ds.ground_truth and g.configured("ingest"):  # the ground-truth mesh, per object
        cloud_metrics = g.task(
            _cloud_metrics_task,
            inputs={"depths": list(depths.values()), "meta": g.stage("ingest").meta},
            exports=export_metrics,
            describes=f"{len(depths)} stereo depth maps vs the ground-truth mesh",
        )
    return StereoOutput(depths=depths, metrics=metrics, cloud_metrics=cloud_metrics)
