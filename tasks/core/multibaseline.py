"""Multi-baseline matching for a rectified camera array: the part two stages share.

``densify=multibaseline`` (:mod:`tasks.dense.multibaseline`, whose docstring gives the method
step by step and its measured figures) computes every used view's depth map with it;
``views=array`` (:mod:`tasks.sparse.array_views`) runs it on a coarse pass of every grid view
to choose the views that predict the others.  This module holds the array geometry (rotations,
baselines, grid step, row and column neighbours), the hypotheses and warps, the window cost
and its aggregation against occlusion, the winner-take-all with its sub-step fit and
uniqueness: :func:`array_inverse_depth`.  The normals, the left-right check and the scores are
the densify stage's.

Hand-written (numpy / OpenCV primitives): no library matches a 2D array in inverse depth.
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

from pipeline.artifacts import Progress
from tasks.core.artifacts import InputError
from tasks.core.geometry import backproject_map, camera_center, rotation_angle_deg
from tasks.core.image import to_gray
from tasks.core.roi import points_in_box
from tasks.core.warp import lowest_sorted

log = logging.getLogger(__name__)

# The matching and validity values every caller passes (their meaning: the densify stage's
# DEFAULT_PARAMS, which includes these).
MATCHING_DEFAULTS: dict = {
    "window": 0,  # side of the box of the window cost, pixels (odd); 0: auto_window (7 at 640)
    "gradient_weight": 0.15,  # weight of the gradient terms of the pixel cost
    "truncate": 0.05,  # each term of the pixel cost is clipped at this (grey levels 0..1)
    "occlusion": "best_half",  # best_half | sides | all
    # hypothesis spacing, pixels of disparity at one step of the array's grid (so that every
    # subset of one array samples the same inverse depths: 1 px at the full 5 x 5 grid's
    # largest baseline of 2 steps, 2 px at the 4 corners' 4 steps)
    "hypothesis_step_px": 0.5,
    "max_hypotheses": 256,  # more would be needed: the spacing is widened to this many
    "subpixel": "equiangular",  # equiangular | parabola
    "min_uniqueness": 0.01,  # (c2 - c1) / c2 below this: no depth
    "min_texture": 0.0,  # window mean gradient magnitude (grey levels / px) below: no depth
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
    steps away; of those, the nearest ``neighbours_per_side`` on each side (left, right, up,
    down) are kept (0 or absent: all).  A view with fewer than ``min_neighbours`` (absent: 0)
    such neighbours (a sparse subset of the grid, as ``views=array`` chooses, puts views on
    no other's row or column) takes the nearest other views in any direction within
    ``max_steps`` until it has that many: the matching warps along any baseline, the rows and
    columns are only the published method's choice.  InputError when the used views are not
    rectified (:func:`check_rectified`).
    """
    idx = np.flatnonzero(np.asarray(used, bool))
    poses = np.asarray(poses, np.float64)
    check_rectified([names[i] for i in idx], poses[idx], float(params["max_rotation_deg"]))
    step = grid_step(camera_center(poses[idx]))
    off = float(params["max_off_axis"])
    max_steps = float(params["max_steps"])
    per_side = int(params.get("neighbours_per_side", 0))
    at_least = int(params.get("min_neighbours", 0))
    out: dict[str, list] = {}
    for i in idx:
        found, diagonal = [], []
        for j in idx:
            if j == i:
                continue
            b = baseline_in_ref(poses[i], poses[j])
            lat = math.hypot(b[0], b[1])
            if lat <= 1e-9 * max(step, 1e-300):
                continue
            steps = lat / step
            if steps > max_steps * (1 + 1e-6):
                continue
            nb = (str(names[j]), side_of(b), float(steps))
            (diagonal if min(abs(b[0]), abs(b[1])) > off * np.linalg.norm(b) else found).append(nb)
        found.sort(key=lambda x: (x[2], SIDES.index(x[1])))
        diagonal.sort(key=lambda x: (x[2], SIDES.index(x[1])))
        if per_side > 0:  # the nearest per_side on each side
            count: dict[str, int] = {}
            kept = []
            for nb in found:
                count[nb[1]] = count.get(nb[1], 0) + 1
                if count[nb[1]] <= per_side:
                    kept.append(nb)
            found = kept
        if len(found) < at_least:
            found = sorted(found + diagonal[: at_least - len(found)],
                           key=lambda x: (x[2], SIDES.index(x[1])))  # fmt: skip
        out[str(names[i])] = found
    return out


def check_neighbours(
    ref: str,
    pose_ref: np.ndarray,
    neighbours: Sequence[tuple[str, np.ndarray]],
    step: float,
    params,
) -> None:
    """InputError unless every ``(name, cam_from_world)`` of ``neighbours`` lies within
    ``max_steps`` grid steps of ``step`` (model units), on the reference's image rows or
    columns (``max_off_axis``) unless fewer than ``min_neighbours`` do: the neighbours
    :func:`array_neighbours` chooses."""
    off, max_steps = float(params["max_off_axis"]), float(params["max_steps"])
    baselines = [baseline_in_ref(pose_ref, pose) for _, pose in neighbours]
    on_axis = [min(abs(b[0]), abs(b[1])) <= off * np.linalg.norm(b) for b in baselines]
    for (name, _), b, axial in zip(neighbours, baselines, on_axis):
        if not axial and sum(on_axis) >= int(params.get("min_neighbours", 0)):
            raise InputError(
                f"multibaseline: {name} is not on a row or column of {ref} in the array "
                f"(densify.max_off_axis={off}) and {ref} has {sum(on_axis)} that are "
                f"(densify.min_neighbours={params.get('min_neighbours', 0)})"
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
    """The default window side: ``2 round(max(W, H) / 200) + 1``, at least 5 (7 px at 640 x
    480, 5 at 320 x 240 and below: about the same part of the scene at any image size).

    Measured on the built-in array at 640 x 480 (README "Camera arrays"; window 13, 9, 7, 5):
    all 25 views' textured mesh at the held-out cameras 28.83, 30.01, 30.94, 31.56 dB, the
    adaptive 5 views' 29.47, 30.64, 31.34, 31.65 dB; ``benchmarks/array_depth.py``'s bad1
    2.52, 2.74, 3.13, 3.92 % and AbsRel 0.0114, 0.0093, 0.0085, 0.0080.  A smaller box follows the
    surfaces' detail and depth edges more closely and errs more often by a pixel; 7 is
    between (it was 13, sized for bad1 alone)."""
    return max(5, 2 * int(round(max(width, height) / 200)) + 1)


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

    def matrix(self, rho: float) -> np.ndarray:
        """(3, 3) reference pixel -> source pixel for the plane z = 1 / rho (reference frame)."""
        A = np.eye(3)
        A[:, 2] -= rho * self.Kb  # (I - rho K b e3^T) in pixels: K (I - rho b e3^T) K^-1
        return self.H_rot @ A

    def warp(self, rho: float, size: tuple[int, int], dst: np.ndarray | None = None):
        """(H, W, 3) source features sampled at the reference pixels; NaN outside.  ``dst``:
        an (H, W, 3) float32 buffer to write them into (returned)."""
        M = self.matrix(rho)
        flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
        if abs(M[2, 0]) < 1e-12 and abs(M[2, 1]) < 1e-12:
            return cv2.warpAffine(
                self.feat,
                M[:2] / M[2, 2],
                size,
                dst=dst,
                flags=flags,
                borderMode=cv2.BORDER_CONSTANT,
                borderValue=(np.nan, np.nan, np.nan),
            )
        return cv2.warpPerspective(
            self.feat,
            M,
            size,
            dst=dst,
            flags=flags,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=(np.nan, np.nan, np.nan),
        )


def pixel_cost(ref: np.ndarray, warped: np.ndarray, gradient_weight: float, trunc: float,
               out: np.ndarray | None = None, in_place: bool = False):  # fmt: skip
    """(H, W) float32 truncated absolute differences of grey level and gradients; the maximum
    where the warped sample is outside the source image (NaN).  ``out``: an (H, W) float32
    buffer for it; ``in_place``: ``warped`` may be overwritten (no temporary)."""
    d = cv2.absdiff(warped, ref, dst=warped if in_place else None)  # NaN stays NaN
    t = float(trunc)
    cv2.min(d, (t, t, t, t), dst=d)  # this build's min takes trunc for NaN: the maximum cost
    g = float(gradient_weight)
    # the channels' weighted sum
    cost = cv2.transform(d, np.array([[1.0, g, g]], np.float32), dst=out)
    cv2.patchNaNs(cost, t * (1.0 + 2.0 * g))  # a build whose min keeps NaN: the same
    return cost


def inverse_depths(near: float, far: float, px_per_rho: float, params) -> np.ndarray:
    """(D,) inverse depths from 1/far up to 1/near, ``hypothesis_step_px`` apart in the
    disparity of ``px_per_rho`` (pixels per unit inverse depth: focal length x one grid step;
    at most ``max_hypotheses``, at least 5), and one step beyond each end."""
    if not (np.isfinite(near) and np.isfinite(far)) or near <= 0 or far <= near:
        raise InputError(f"multibaseline: empty or invalid depth range [{near}, {far}]")
    step_px = float(params["hypothesis_step_px"])
    if not step_px > 0:
        raise InputError(f"densify.hypothesis_step_px={step_px}: expected > 0")
    lo, hi = 1.0 / far, 1.0 / near
    n = int(math.ceil((hi - lo) * px_per_rho / step_px)) + 1
    n = max(min(n, int(params["max_hypotheses"]) - 2), 3)
    rho = np.linspace(lo, hi, n)
    step = rho[1] - rho[0]
    # one more on either side: a minimum at an end of the range is no minimum (rejected), and
    # the range's own ends stay measurable
    return np.concatenate([[max(lo - step, 0.5 * lo)], rho, [hi + step]])


def _aggregate(costs: dict[str, list[np.ndarray]], mode: str, w: int) -> np.ndarray:
    """(H, W) window cost of one hypothesis from the neighbours' pixel costs by side, for the
    modes ``all`` and ``sides`` (``best_half``: :func:`cost_volume` itself)."""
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
    if mode == "best_half":
        # the window costs of every neighbour, then the mean of the best half; into buffers
        # allocated once (alone, one neighbour's step took 3.6-4.8 ms so against 4.4-5.2 ms
        # with fresh 1-4 MB arrays)
        every = np.empty((len(neighbours), h, w), np.float32)
        warped = np.empty((h, w, 3), np.float32)
        cost = np.empty((h, w), np.float32)
        half = max(1, (len(neighbours) + 1) // 2)
        for k, r in enumerate(rho):
            for i, nb in enumerate(neighbours):
                nb.warp(float(r), (w, h), dst=warped)
                pixel_cost(ref_feat, warped, gw, tr, out=cost, in_place=True)
                cv2.boxFilter(cost, -1, (win, win), dst=every[i], normalize=True,
                              borderType=cv2.BORDER_REFLECT)  # fmt: skip
            if half == 1:  # one or two neighbours (each corner of the 4 corners has two):
                # the better one; the mean of one sorted plane took 0.14 of such a view's time
                np.minimum(every[0], every[-1], out=volume[k])
            else:  # sorting networks: np.partition strides across planes
                np.mean(lowest_sorted(every, half), axis=0, out=volume[k])
            if progress is not None:
                progress(f"hypothesis {k + 1}/{len(rho)}")
        return volume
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
    """``(index (H, W) int, fractional index (H, W) float64, uniqueness (H, W) float32)`` of
    a finite cost volume (D, H, W): the first minimum along D (as ``argmin``), its sub-step
    offset, and ``(c2 - c1) / c2`` with c2 the least cost at least 2 steps from it.

    Reductions over the leading axis only: ``np.argmin(volume, axis=0)`` copies the volume
    to put D last (0.8 s of a corner view's 3.6 s, measured); ``min`` along it does not.
    ``volume`` is changed while c2 is found and given back as it was."""
    D = volume.shape[0]
    c1 = volume.min(axis=0)
    best = np.zeros(c1.shape, np.intp)
    for k in range(D - 1, -1, -1):  # downwards: the first of equal minima wins, as argmin
        np.copyto(best, k, where=volume[k] == c1)
    take = lambda i: np.take_along_axis(volume, i[None], axis=0)[0]  # noqa: E731
    i0 = np.clip(best, 1, D - 2)
    off = subpixel_offset(take(i0 - 1), take(i0), take(i0 + 1), kind)
    frac = best + np.where(best == i0, off, 0.0)
    # c2: the three hypotheses around the winner set to inf, the minimum, then put back
    around = [np.clip(best + o, 0, D - 1)[None] for o in (-1, 0, 1)]
    kept = [np.take_along_axis(volume, i, axis=0) for i in around]
    for i in around:
        np.put_along_axis(volume, i, np.inf, axis=0)
    c2 = volume.min(axis=0)
    for i, v in zip(around[::-1], kept[::-1]):
        np.put_along_axis(volume, i, v, axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        uniq = np.where(np.isfinite(c2) & (c2 > 0), (c2 - c1) / c2, 0.0)
    return best, frac, np.clip(uniq, 0.0, 1.0).astype(np.float32)


def array_inverse_depth(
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
    array_step: float | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Multi-baseline depth of one reference view of a rectified array (no normals).

    Arguments as :func:`tasks.dense.multibaseline.multibaseline_depth`; ``params`` needs
    ``max_rotation_deg`` and the :data:`MATCHING_DEFAULTS` keys; ``array_step``: the grid
    step of the whole array (model units, :func:`grid_step` of all its views, those not
    used included), the baseline that ``hypothesis_step_px`` is measured at (None: the
    nearest neighbour's lateral baseline, one step on a full grid).  Returns ``(depth_z (H, W)
    float32, NaN unknown; confidence (H, W) float32 in [0, 1]; inverse depth of the winner
    (H, W) float64; valid (H, W) bool)``.
    """
    p = params
    if not neighbours:
        raise InputError("multibaseline: no neighbour views")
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
    if array_step is None:
        array_step = min(math.hypot(nb.b[0], nb.b[1]) for nb in nbs)
    if not (np.isfinite(array_step) and array_step > 0):
        raise InputError(f"multibaseline: array grid step {array_step}: expected > 0")
    K_ref = np.asarray(K_ref, np.float64)
    rho = inverse_depths(
        float(near), float(far), max(K_ref[0, 0], K_ref[1, 1]) * float(array_step), p
    )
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
    log.debug(
        "multibaseline %dx%d, %d neighbours, %d hypotheses: %.2f s, %.0f%% valid",
        w,
        h,
        len(nbs),
        len(rho),
        time.perf_counter() - t0,
        100 * np.isfinite(depth).mean(),
    )
    return depth, conf, rho_best, ~bad


def _inside_roi(depth, K, pose, roi) -> np.ndarray:
    pts = backproject_map(depth, np.asarray(K, np.float64), pose).reshape(-1, 3)
    ok = np.isfinite(pts).all(axis=1)
    inside = np.zeros(len(pts), bool)
    inside[ok] = points_in_box(pts[ok], *roi)
    return inside.reshape(depth.shape)
