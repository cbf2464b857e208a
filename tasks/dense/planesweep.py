"""Dense stage ``densify=planesweep``: one depth map per reference view, by plane sweeping.

Reads
    * the :class:`~tasks.core.artifacts.ViewSelection` of ``views`` (planning only: which views are
      used, each reference view's source views, depth range and region of interest),
    * per reference view: its :class:`~tasks.core.artifacts.ImageArtifact`, those of its source
      views and the :class:`~tasks.core.artifacts.SparseModel` (poses and intrinsics, model frame).

Writes, per used reference view ``<name>``
    * ``densify.depth[<name>]``: a :class:`~tasks.core.artifacts.DepthMap` (z-depth in model units,
      "m" when the model is metric; NaN where unknown), its confidence in [0, 1] and normals in
      the camera frame;
    * ``densify.filter[<name>]``: the same after the geometric-consistency check against the
      depth maps of its source views (the input of ``fuse``).  A few of them export colour
      images of depth and confidence to ``depth/`` in the run folder.

The method (METHODS.md "Depth maps from plane sweeps" and "Depth optimisation by region
growing"), hand-written on numpy and OpenCV primitives:

1. Plane sweep: ``num_depths`` fronto-parallel planes uniform in inverse depth between the
   view's near and far; each source image is warped into the reference by the plane-induced
   homography ``H(d) = K_s (R + t n^T / d) K_r^-1`` (``cv2.warpPerspective``; ``R, t`` map the
   reference camera frame to the source's, ``n = (0, 0, 1)``); the cost of a source is
   ``1 - NCC`` over a ``window`` x ``window`` box (``cv2.boxFilter`` on grey images); the
   per-pixel costs of the sources are aggregated by the mean of the ``best_k`` lowest (robust
   to occlusion in some sources).
2. Sub-plane depth by a parabola through the best hypothesis and its two neighbours (in
   inverse depth); confidence = probability mass within one hypothesis of the chosen depth
   under ``softmax(-cost / temperature)`` along the sweep.
3. Refinement (PatchMatch-like propagation and local optimisation of depth *and* slant, all
   vectorised over the image): the depth map is held as inverse depth ``rho`` with its image
   gradients (``rho`` is affine in the pixel coordinates on any plane, so ``(rho, d rho/du,
   d rho/dv)`` is a per-pixel plane, fitted by least squares over a small window with
   ``cv2.filter2D``).  Each iteration evaluates whole candidate fields: the current one, the
   planes of the neighbours at distance ``s`` in four directions extrapolated to the pixel
   (``rho(q) + (p - q) . grad rho(q)``: slanted-plane propagation, as in region growing from
   confident pixels), and the current field moved by ``+-h`` (``h`` halves every iteration).
   A candidate field is scored like the sweep, but every pixel of the NCC window is warped
   with its own depth from the field (``cv2.remap``), so windows follow the slanted surface
   instead of a fronto-parallel plane.  Every pixel keeps its best candidate; a final parabola
   over ``+-h`` gives the sub-step depth.
4. Depths whose reference window has no texture (grey-level std < ``min_texture_std``), whose
   final NCC is below ``min_ncc``, outside ``[near, far]`` or whose 3D point is outside the
   region of interest are NaN.
5. Filter (``densify.filter``): each depth is reprojected into every source view's depth map,
   that view's depth at the hit pixel is reprojected back (forward-backward check) and
   compared: consistent when the reprojection error is below ``max_reproj_px`` and the
   relative depth difference below ``max_rel_depth``.  Pixels consistent with at least
   ``min_consistent`` views (and of confidence >= ``min_confidence``) are kept; optionally
   their depth becomes the mean of the consistent depths.

Frames and pixels follow :mod:`tasks.core.geometry` (OpenCV pixel centres, ``cam_from_world``,
z-depth).  Images with lens distortion (SIMPLE_RADIAL and similar SfM cameras) are undistorted
to the pinhole K first (``cv2.undistort``), so depth maps live on a pinhole grid with the
model's K.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from pipeline.artifacts import Progress
from pipeline.taskdef import schema, task
from tasks.core.artifacts import DepthMap, ImageArtifact, InputError, SparseModel, ViewSelection
from tasks.core.geometry import backproject_map
from tasks.core.image import colourise, to_gray, undistort_rgb
from tasks.core.outputs import DensifyOutput
from tasks.core.roi import points_in_box, roi_from_params, roi_params
from tasks.core.selection import source_names

log = logging.getLogger(__name__)

DEFAULT_PARAMS: dict = {
    # --- sweep ----------------------------------------------------------------------------
    "num_depths": 64,  # fronto-parallel hypotheses, uniform in inverse depth
    "window": 7,  # NCC window side, pixels (odd)
    "best_k": 2,  # cost = mean of the best_k source costs (occlusion robustness)
    "temperature": 0.1,  # softmax(-cost / temperature) along the sweep, for the confidence
    "min_texture_std": 0.004,  # reference window grey std (0..1) below this: no depth
    # --- refinement (propagation + local optimisation of depth and slant) ---------------
    "refine_iterations": 6,  # 0: sweep only
    "refine_window": 7,  # NCC window of the refinement, pixels (odd)
    "propagation_distances": [1, 4, 16],  # neighbour distances tried, cycled per iteration
    "gradient_window": 5,  # window of the least-squares slant fit, pixels (odd)
    "refine_step": 1.0,  # first +-h in sweep steps (inverse depth); halves per iteration
    "refine_min_step": 0.125,  # ... down to this, in sweep steps
    "min_ncc": 0.5,  # final best_k mean NCC below this: no depth
    # --- geometric consistency filter ----------------------------------------------------
    "min_consistent": 1,  # views (besides the reference) that must agree
    "max_reproj_px": 1.0,  # forward-backward reprojection error, pixels
    "max_rel_depth": 0.01,  # |z' - z| / z
    "min_confidence": 0.0,  # drop depths of lower sweep confidence
    "average_consistent": True,  # filtered depth = mean of the consistent depths
    # --- misc -----------------------------------------------------------------------------
    "export_views": 3,  # colour images of depth / confidence of this many views in depth/
}


# ------------------------------------------------------------------------------------------
# Images
# ------------------------------------------------------------------------------------------


def _box(img: np.ndarray, w: int) -> np.ndarray:
    return cv2.boxFilter(img, -1, (w, w), normalize=True, borderType=cv2.BORDER_REFLECT)


# Added to window variances (grey levels in [0, 1]): about the 8-bit quantisation noise, so
# that NCC of nearly flat windows goes to 0 instead of amplifying noise.
_VAR_EPS = 2e-6


class _RefStats:
    """Box-filtered mean and variance of the reference image for one window size."""

    def __init__(self, gray: np.ndarray, w: int):
        self.w = int(w)
        self.img = gray
        self.mean = _box(gray, w)
        self.var = np.maximum(
            cv2.sqrBoxFilter(gray, -1, (w, w), borderType=cv2.BORDER_REFLECT) - self.mean**2, 0.0
        )
        self.inv_std = (1.0 / np.sqrt(self.var + _VAR_EPS)).astype(np.float32)

    def cost(self, warped: np.ndarray, valid: np.ndarray | None) -> np.ndarray:
        """(H, W) float32 ``1 - NCC`` of a warped source; 1 where ``valid`` is False."""
        w = self.w
        bt = cv2.BORDER_REFLECT
        mu = _box(warped, w)
        var = cv2.sqrBoxFilter(warped, -1, (w, w), borderType=bt)
        var -= mu * mu
        np.maximum(var, 0.0, out=var)
        var += _VAR_EPS  # a flat source window correlates with nothing
        cov = _box(self.img * warped, w)
        cov -= self.mean * mu
        cov *= self.inv_std
        np.sqrt(var, out=var)
        cov /= var
        np.clip(cov, -1.0, 1.0, out=cov)
        cost = np.subtract(1.0, cov, out=cov)
        if valid is not None:
            cost[~valid] = 1.0
        return cost


class _BestK:
    """Running mean of the k lowest of several (H, W) cost maps (a small sorting network)."""

    def __init__(self, k: int):
        self.k = max(1, int(k))
        self.low: list[np.ndarray] = []  # ascending

    def add(self, c: np.ndarray) -> None:
        if len(self.low) < self.k:
            c = c.copy()
            for i in range(len(self.low)):  # insert keeping the list sorted per pixel
                lo = np.minimum(self.low[i], c)
                np.maximum(self.low[i], c, out=c)
                self.low[i] = lo
            self.low.append(c)
            return
        c = c.copy()
        for i in range(self.k):
            lo = np.minimum(self.low[i], c)
            np.maximum(self.low[i], c, out=c)
            self.low[i] = lo

    def mean(self) -> np.ndarray:
        out = self.low[0].copy()
        for a in self.low[1:]:
            out += a
        out /= len(self.low)
        return out


# ------------------------------------------------------------------------------------------
# Geometry of a reference / source pair
# ------------------------------------------------------------------------------------------


class _Pair:
    """Reference -> source mapping: ``X_s = R X_r + t`` (camera frames)."""

    def __init__(self, K_ref, pose_ref, K_src, pose_src, gray_src):
        Rr, tr = pose_ref[:, :3], pose_ref[:, 3]
        Rs, ts = pose_src[:, :3], pose_src[:, 3]
        self.R = Rs @ Rr.T
        self.t = ts - self.R @ tr
        self.K_ref = np.asarray(K_ref, np.float64)
        self.K_src = np.asarray(K_src, np.float64)
        self.K_ref_inv = np.linalg.inv(self.K_ref)
        self.gray = gray_src
        self.h, self.w = gray_src.shape
        self._A = None

    def homography(self, depth: float) -> np.ndarray:
        """Ref pixel -> source pixel for the fronto-parallel plane z = depth (ref frame)."""
        n = np.array([0.0, 0.0, 1.0])
        return self.K_src @ (self.R + np.outer(self.t, n) / depth) @ self.K_ref_inv

    def warp_plane(self, depth: float, out_size) -> tuple[np.ndarray, np.ndarray]:
        """Source image warped onto the reference grid by ``homography(depth)``, and validity.

        Samples that fall outside the source image are invalid (and set to 0).
        """
        warped = cv2.warpPerspective(
            self.gray,
            self.homography(depth),
            tuple(out_size),
            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=float("nan"),
        )
        invalid = np.isnan(warped)
        np.copyto(warped, 0.0, where=invalid)
        return warped, ~invalid

    def rays(self, width: int, height: int) -> np.ndarray:
        """(3, H, W) float32 ``K_s R K_r^-1 [u, v, 1]`` (source pixel direction of a ref pixel)."""
        if self._A is None:
            u, v = np.meshgrid(
                np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64)
            )
            M = self.K_src @ self.R @ self.K_ref_inv
            self._A = np.stack([M[r, 0] * u + M[r, 1] * v + M[r, 2] for r in range(3)]).astype(
                np.float32
            )
            self._b = (self.K_src @ self.t).astype(np.float32)
        return self._A

    def warp_field(self, depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Source image sampled at every ref pixel's own depth (H, W) float32, and validity."""
        h, w = depth.shape
        A = self.rays(w, h)
        b = self._b
        zs = depth * A[2]
        zs += b[2]
        mx = depth * A[0]
        mx += b[0]
        mx /= zs
        my = depth * A[1]
        my += b[1]
        my /= zs
        mx[zs <= 0] = -1e6  # behind the source camera: outside
        warped = cv2.remap(
            self.gray,
            mx,
            my,
            interpolation=cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=float("nan"),
        )
        invalid = np.isnan(warped)
        np.copyto(warped, 0.0, where=invalid)
        return warped, ~invalid


def _pairs(K_ref, pose_ref: np.ndarray, sources) -> list[_Pair]:
    """A :class:`_Pair` per source ``(rgb, K, cam_from_world)`` of the reference camera."""
    return [
        _Pair(K_ref, pose_ref, K_s, np.asarray(pose_s, np.float64), to_gray(rgb_s))
        for rgb_s, K_s, pose_s in sources
    ]


# ------------------------------------------------------------------------------------------
# Sweep, refinement
# ------------------------------------------------------------------------------------------


def inverse_depth_hypotheses(near: float, far: float, n: int) -> np.ndarray:
    """(n,) float64 inverse depths from 1/near down to 1/far, uniform."""
    if not (np.isfinite(near) and np.isfinite(far)) or near <= 0 or far <= near:
        raise InputError(f"empty or invalid depth range [{near}, {far}]")
    if n < 3:
        raise InputError(f"num_depths={n}: at least 3 hypotheses are needed")
    return np.linspace(1.0 / near, 1.0 / far, int(n))


def plane_sweep(
    ref: _RefStats,
    pairs: Sequence[_Pair],
    rho: np.ndarray,
    best_k: int,
    progress: Progress = None,
) -> np.ndarray:
    """(D, H, W) float32 aggregated cost volume over inverse depths ``rho`` (D,)."""
    h, w = ref.img.shape
    volume = np.empty((len(rho), h, w), np.float32)
    for k, r in enumerate(rho):
        agg = _BestK(min(best_k, len(pairs)))
        for pair in pairs:
            warped, valid = pair.warp_plane(1.0 / r, (w, h))
            agg.add(ref.cost(warped, valid))
        volume[k] = agg.mean()
        if progress is not None:
            progress(f"sweep {k + 1}/{len(rho)}")
    return volume


def _parabola_offset(c_minus, c0, c_plus) -> np.ndarray:
    """Sub-sample offset in [-0.5, 0.5] of a parabola's minimum through three costs."""
    denom = c_minus - 2.0 * c0 + c_plus
    with np.errstate(divide="ignore", invalid="ignore"):
        off = 0.5 * (c_minus - c_plus) / denom
    off = np.where(denom > 1e-9, off, 0.0)
    return np.clip(off, -0.5, 0.5)


def winner_and_confidence(volume: np.ndarray, rho: np.ndarray, temperature: float):
    """Sub-plane inverse depth (H, W) float64, its fractional index, confidence, probabilities.

    ``volume`` (D, H, W) is turned into the probability volume ``softmax(-cost / T)`` along
    depth *in place* (returned as the fourth value) to spare a second D x H x W buffer.
    """
    D = volume.shape[0]
    best = np.argmin(volume, axis=0)
    i0 = np.clip(best, 1, D - 2)
    take = lambda i: np.take_along_axis(volume, i[None], axis=0)[0]  # noqa: E731
    c_m, c_0, c_p = take(i0 - 1), take(i0), take(i0 + 1)
    off = np.where((best == i0), _parabola_offset(c_m, c_0, c_p), 0.0)
    frac = best + off
    step = rho[1] - rho[0]
    rho_best = rho[0] + frac * step
    # softmax(-cost / T) along depth, in place; confidence = mass of 3 bins around the winner
    prob = volume
    lowest = prob.min(axis=0)
    prob -= lowest[None]
    prob *= -1.0 / float(temperature)
    np.exp(prob, out=prob)
    prob /= prob.sum(axis=0, keepdims=True)
    conf = take_mass(prob, frac)
    return rho_best.astype(np.float64), frac, conf, prob


def take_mass(prob: np.ndarray, frac: np.ndarray) -> np.ndarray:
    """(H, W) probability mass of the 3 hypotheses nearest the fractional index ``frac``."""
    D = prob.shape[0]
    c = np.clip(np.rint(frac).astype(np.int64), 0, D - 1)
    mass = np.zeros(frac.shape, np.float32)
    for d in (-1, 0, 1):
        i = c + d
        ok = (i >= 0) & (i < D)
        vals = np.take_along_axis(prob, np.clip(i, 0, D - 1)[None], axis=0)[0]
        mass += np.where(ok, vals, 0.0)
    return mass


def _grad_kernels(w: int) -> tuple[np.ndarray, np.ndarray]:
    r = w // 2
    o = np.arange(-r, r + 1, dtype=np.float32)
    ku = np.tile(o, (w, 1))
    ku /= (ku * ku).sum()
    return ku, ku.T.copy()


def field_cost(
    refs: _RefStats, pairs: Sequence[_Pair], inv_depth: np.ndarray, best_k: int
) -> np.ndarray:
    """(H, W) aggregated cost of an inverse-depth field, windows following the field."""
    depth = (1.0 / np.maximum(inv_depth, 1e-12)).astype(np.float32)
    agg = _BestK(min(best_k, len(pairs)))
    for pair in pairs:
        warped, valid = pair.warp_field(depth)
        agg.add(refs.cost(warped, valid))
    return agg.mean()


def _shift(a: np.ndarray, dy: int, dx: int) -> np.ndarray:
    """``out[y, x] = a[y + dy, x + dx]`` with edge replication."""
    h, w = a.shape
    ys = np.clip(np.arange(h) + dy, 0, h - 1)
    xs = np.clip(np.arange(w) + dx, 0, w - 1)
    return a[ys][:, xs]


def _smooth(rho: np.ndarray) -> np.ndarray:
    """5 x 5 median of an inverse-depth field: keeps planes (linear functions) and edges."""
    return cv2.medianBlur(rho.astype(np.float32), 5).astype(np.float64)


def refine(
    refs: _RefStats,
    pairs: Sequence[_Pair],
    rho: np.ndarray,
    rho_min: float,
    rho_max: float,
    step0: float,
    p: dict,
    progress: Progress = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Propagate and optimise the inverse-depth field ``rho`` (H, W) with its slant.

    Each iteration starts from the guide ``G``: the 5 x 5 median of the current field (planes
    and depth edges survive it, per-pixel noise does not), so that the NCC windows, which
    follow the candidate field, see a clean local surface.  Candidates: ``G``, the neighbours'
    planes at distance ``s`` in four directions extrapolated to the pixel, and ``G +- h``.
    Where ``G`` wins, a parabola through ``G - h, G, G + h`` gives the sub-step optimum.
    Returns ``(rho, cost, grad_u, grad_v)``: refined inverse depth, its aggregated cost and the
    inverse-depth gradients (per pixel) of the local planes.
    """
    best_k = int(p["best_k"])
    ku, kv = _grad_kernels(int(p["gradient_window"]))
    ku, kv = ku.astype(np.float64), kv.astype(np.float64)
    dists = [int(d) for d in p["propagation_distances"]] or [1]
    rho = np.clip(rho, rho_min, rho_max).astype(np.float64)
    cost = None
    h_step = float(p["refine_step"]) * step0
    iters = int(p["refine_iterations"])
    clip = lambda a: np.clip(a, rho_min, rho_max)  # noqa: E731
    for it in range(iters):
        guide = _smooth(rho)
        gu = cv2.filter2D(guide, -1, ku, borderType=cv2.BORDER_REPLICATE)
        gv = cv2.filter2D(guide, -1, kv, borderType=cv2.BORDER_REPLICATE)
        c_g = field_cost(refs, pairs, clip(guide), best_k)
        c_m = field_cost(refs, pairs, clip(guide - h_step), best_k)
        c_p = field_cost(refs, pairs, clip(guide + h_step), best_k)
        new = guide + h_step * _parabola_offset(c_m, c_g, c_p)
        new_cost = c_g
        for cand, c in ((guide - h_step, c_m), (guide + h_step, c_p)):
            better = c < new_cost
            new = np.where(better, cand, new)
            new_cost = np.where(better, c, new_cost)
        s = dists[it % len(dists)]
        for dy, dx in ((0, s), (0, -s), (s, 0), (-s, 0)):
            # plane of the neighbour q = p + (dx, dy), extrapolated back to p
            cand = clip(_shift(guide, dy, dx) - dx * _shift(gu, dy, dx) - dy * _shift(gv, dy, dx))
            c = field_cost(refs, pairs, cand, best_k)
            better = c < new_cost
            new = np.where(better, cand, new)
            new_cost = np.where(better, c, new_cost)
        if cost is not None:  # the previous field stays where it was better still
            keep = cost < new_cost
            new = np.where(keep, rho, new)
            new_cost = np.where(keep, cost, new_cost)
        rho, cost = clip(new), new_cost
        h_step = max(0.5 * h_step, float(p["refine_min_step"]) * step0)
        if progress is not None:
            progress(f"refine {it + 1}/{iters}")
    if cost is None:
        cost = field_cost(refs, pairs, rho, best_k)
    guide = _smooth(rho)
    gu = cv2.filter2D(guide, -1, ku, borderType=cv2.BORDER_REPLICATE)
    gv = cv2.filter2D(guide, -1, kv, borderType=cv2.BORDER_REPLICATE)
    return rho, cost, gu, gv


# the values :func:`refine_depth_map` reads and what the result is trusted by (a task that
# refines another method's depth reads them all)
REFINE_READS = (
    "refine_iterations",
    "refine_window",
    "propagation_distances",
    "gradient_window",
    "refine_step",
    "refine_min_step",
    "best_k",
    "min_ncc",
    "min_texture_std",
)


def refine_depth_map(
    ref_rgb: np.ndarray,
    K_ref: np.ndarray,
    pose_ref: np.ndarray,
    sources: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]],
    depth_z: np.ndarray,
    near: float,
    far: float,
    step: float,
    params,
    progress: Progress = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """This module's photometric refinement (:func:`refine`) of a depth map from elsewhere
    (a learned network's), instead of the sweep's winners.

    ``depth_z`` (H, W) z-depth, NaN unknown (started from the median of the known ones);
    ``step``: the first ``+- h`` in inverse depth (the other method's plane spacing), halved per
    iteration down to ``refine_min_step`` of it.  ``params``: ``refine_iterations``,
    ``refine_window``, ``propagation_distances``, ``gradient_window``, ``refine_step``,
    ``refine_min_step`` and ``best_k``, as in :data:`DEFAULT_PARAMS`.  Returns ``(depth_z
    (H, W) float32, ncc (H, W) float32: the best_k mean NCC of the result, texture_std (H, W):
    the reference window's grey standard deviation)``: what to trust is the caller's choice.
    """
    if not sources:
        raise InputError("refinement: no source views")
    if int(params["refine_window"]) % 2 != 1:
        raise ValueError("window sizes must be odd")
    gray_ref = to_gray(ref_rgb)
    pose_ref = np.asarray(pose_ref, np.float64)
    pairs = _pairs(K_ref, pose_ref, sources)
    refs = _RefStats(gray_ref, int(params["refine_window"]))
    known = np.isfinite(depth_z) & (depth_z > 0)
    start = np.median(1.0 / depth_z[known]) if known.any() else 2.0 / (near + far)
    rho0 = np.full(depth_z.shape, start)
    rho0[known] = 1.0 / depth_z[known]
    rho, cost, _, _ = refine(refs, pairs, rho0, 1 / far, 1 / near, float(step), params, progress)
    return (
        (1.0 / rho).astype(np.float32),
        (1.0 - cost).astype(np.float32),
        np.sqrt(refs.var).astype(np.float32),
    )


def normals_from_inverse_depth(
    K: np.ndarray, rho: np.ndarray, gu: np.ndarray, gv: np.ndarray
) -> np.ndarray:
    """(H, W, 3) float32 unit normals (camera frame, facing the camera) of local planes.

    On a plane, ``1 / z = m . [u, v, 1]`` with ``m = (rho_u, rho_v, rho - rho_u u - rho_v v)``,
    and the plane is ``m^T K X = 1``: its normal is ``K^T m``.
    """
    h, w = rho.shape
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    m = np.stack([gu, gv, rho - gu * u - gv * v], axis=-1)
    n = m @ np.asarray(K, np.float64)  # rows: (K^T m)^T = m^T K
    n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-300)
    # a plane m^T K X = 1 with 1/z > 0 has the camera on the side n . X < 0 ... orient to camera
    rays = np.stack([u, v, np.ones_like(u)], axis=-1) @ np.ascontiguousarray(np.linalg.inv(K).T)
    flip = np.einsum("hwc,hwc->hw", n, rays) > 0
    n[flip] *= -1.0
    return n.astype(np.float32)


def compute_depth_map(
    ref_rgb: np.ndarray,
    K_ref: np.ndarray,
    pose_ref: np.ndarray,
    sources: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]],
    near: float,
    far: float,
    params,
    roi=None,
    progress: Progress = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Depth, confidence and normals of one reference view.

    ``ref_rgb``: (H, W, 3) uint8 (or (H, W) float grey); ``K_ref`` (3, 3); ``pose_ref`` (3, 4)
    ``cam_from_world``; ``sources``: ``[(rgb, K, cam_from_world), ...]``; ``near`` / ``far``:
    z-depth range (model units); ``roi``: None or ``(roi_from_model (3, 4), lo (3,), hi (3,))``.
    ``params``: the sweep and refinement values of :data:`DEFAULT_PARAMS` (all of them, e.g.
    ``pipeline.taskdef.defaults(PlanesweepDensifyConfig, num_depths=48)``).
    Returns ``(depth_z (H, W) float32 NaN unknown, confidence (H, W) float32 in [0, 1],
    normals_cam (H, W, 3) float32)``.
    """
    p = params
    if not sources:
        raise InputError("plane sweep: no source views")
    if int(p["window"]) % 2 != 1 or int(p["refine_window"]) % 2 != 1:
        raise ValueError("window sizes must be odd")
    t0 = time.perf_counter()
    gray_ref = to_gray(ref_rgb)
    h, w = gray_ref.shape
    pose_ref = np.asarray(pose_ref, np.float64)
    pairs = _pairs(K_ref, pose_ref, sources)
    rho = inverse_depth_hypotheses(float(near), float(far), int(p["num_depths"]))
    ref = _RefStats(gray_ref, int(p["window"]))
    volume = plane_sweep(ref, pairs, rho, int(p["best_k"]), progress)
    rho_best, frac, _, prob = winner_and_confidence(volume, rho, float(p["temperature"]))
    del volume  # now the probability volume ``prob``
    t1 = time.perf_counter()
    step = abs(rho[1] - rho[0])
    rho_lo, rho_hi = 1.0 / far, 1.0 / near
    refs = ref if int(p["refine_window"]) == ref.w else _RefStats(gray_ref, int(p["refine_window"]))
    rho_ref, cost, gu, gv = refine(refs, pairs, rho_best, rho_lo, rho_hi, step, p, progress)
    # confidence of the final depth under the sweep's probability volume
    frac_final = (rho_ref - rho[0]) / (rho[1] - rho[0])
    conf = take_mass(prob, frac_final)
    del prob
    depth = (1.0 / rho_ref).astype(np.float32)
    bad = (1.0 - cost) < float(p["min_ncc"])
    bad |= np.sqrt(refs.var) < float(p["min_texture_std"])
    bad |= (rho_ref < rho_lo * (1 - 1e-9)) | (rho_ref > rho_hi * (1 + 1e-9))
    bad |= ~np.isfinite(depth)
    normals = normals_from_inverse_depth(K_ref, rho_ref, gu, gv)
    if roi is not None:
        bad |= ~_inside_roi(depth, K_ref, pose_ref, roi)
    depth[bad] = np.nan
    conf = np.where(bad, 0.0, conf).astype(np.float32)
    log.debug(
        "depth map %dx%d, %d sources: sweep %.2f s, refine %.2f s, %.0f%% valid",
        w,
        h,
        len(pairs),
        t1 - t0,
        time.perf_counter() - t1,
        100 * np.isfinite(depth).mean(),
    )
    return depth, conf, normals


def _inside_roi(depth, K, pose, roi) -> np.ndarray:
    pts = backproject_map(depth, K, pose).reshape(-1, 3)
    ok = np.isfinite(pts).all(axis=1)
    inside = np.zeros(len(pts), bool)
    inside[ok] = points_in_box(pts[ok], *roi)
    return inside.reshape(depth.shape)


# ------------------------------------------------------------------------------------------
# Geometric consistency
# ------------------------------------------------------------------------------------------


def consistency_filter(ref: DepthMap, neighbours: Sequence[DepthMap], params) -> DepthMap:
    """Keep the depths of ``ref`` that at least ``min_consistent`` neighbours agree with.

    For a ref pixel with depth z: its 3D point is projected into neighbour j, j's depth there
    (nearest pixel) is back-projected and projected into ref again, giving pixel (u', v') and
    depth z'; consistent when ``|(u', v') - (u, v)| <= max_reproj_px`` and
    ``|z' - z| / z <= max_rel_depth``.  ``params``: the filter values of
    :data:`DEFAULT_PARAMS` (all five).  Returns a new DepthMap (method ``...+filter``).
    """
    p = params
    depth = np.asarray(ref.depth_z_m, np.float64)
    h, w = depth.shape
    valid = np.isfinite(depth) & (np.asarray(ref.confidence) >= float(p["min_confidence"]))
    K_r, pose_r = np.asarray(ref.K, np.float64), np.asarray(ref.cam_from_world, np.float64)
    vv, uu = np.nonzero(valid)
    z = depth[vv, uu]
    X = backproject_map(depth, K_r, pose_r)[vv, uu]  # (M, 3) world
    count = np.zeros(len(z), np.int32)
    z_sum = z.copy()
    for nb in neighbours:
        D = np.asarray(nb.depth_z_m, np.float64)
        K_n, pose_n = np.asarray(nb.K, np.float64), np.asarray(nb.cam_from_world, np.float64)
        Xc = X @ np.ascontiguousarray(pose_n[:, :3].T) + pose_n[:, 3]
        with np.errstate(divide="ignore", invalid="ignore"):
            uvw = Xc @ np.ascontiguousarray(K_n.T)
            un = uvw[:, 0] / uvw[:, 2]
            vn = uvw[:, 1] / uvw[:, 2]
        hn, wn = D.shape
        ui, vi = np.rint(un), np.rint(vn)
        ok = (Xc[:, 2] > 0) & (ui >= 0) & (ui < wn) & (vi >= 0) & (vi < hn)
        ui = np.where(ok, ui, 0).astype(np.int64)
        vi = np.where(ok, vi, 0).astype(np.int64)
        dn = D[vi, ui]
        ok &= np.isfinite(dn)
        # back: the neighbour's point at its own pixel (ui, vi) and depth dn, into ref
        rays_n = np.stack([ui, vi, np.ones_like(ui)], axis=1).astype(np.float64)
        rays_n = rays_n @ np.ascontiguousarray(np.linalg.inv(K_n).T)
        Xn = (rays_n * np.where(ok, dn, 1.0)[:, None] - pose_n[:, 3]) @ np.ascontiguousarray(
            pose_n[:, :3]
        )
        Xr = Xn @ np.ascontiguousarray(pose_r[:, :3].T) + pose_r[:, 3]
        with np.errstate(divide="ignore", invalid="ignore"):
            uvw_r = Xr @ np.ascontiguousarray(K_r.T)
            ur = uvw_r[:, 0] / uvw_r[:, 2]
            vr = uvw_r[:, 1] / uvw_r[:, 2]
            err = np.hypot(ur - uu, vr - vv)
            rel = np.abs(Xr[:, 2] - z) / z
        good = ok & (err <= float(p["max_reproj_px"])) & (rel <= float(p["max_rel_depth"]))
        count += good
        z_sum += np.where(good, Xr[:, 2], 0.0)
    keep = count >= int(p["min_consistent"])
    out_depth = np.full((h, w), np.nan, np.float32)
    zk = (z_sum / (count + 1)) if p["average_consistent"] else z
    out_depth[vv[keep], uu[keep]] = zk[keep]
    conf = np.where(np.isfinite(out_depth), ref.confidence, 0.0).astype(np.float32)
    return DepthMap(
        name=ref.name,
        depth_z_m=out_depth,
        confidence=conf,
        normals_cam=ref.normals_cam,
        K=ref.K,
        cam_from_world=ref.cam_from_world,
        sources=list(ref.sources),
        units=ref.units,
        method=ref.method + "+filter",
    )


# ------------------------------------------------------------------------------------------
# Visualisation
# ------------------------------------------------------------------------------------------


def export_depth_images(dm: DepthMap, run_dir: Path) -> dict:
    """Write ``depth/<name>_depth.png`` and ``depth/<name>_confidence.png``."""
    out = Path(run_dir) / "depth"
    out.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out / f"{dm.name}_depth.png"), colourise(dm.depth_z_m))
    conf = np.where(np.asarray(dm.confidence) > 0, dm.confidence, np.nan)
    cv2.imwrite(str(out / f"{dm.name}_confidence.png"), colourise(conf, 0.0, 1.0))
    return {
        f"depth_{dm.name}": f"depth/{dm.name}_depth.png",
        f"confidence_{dm.name}": f"depth/{dm.name}_confidence.png",
    }


# ------------------------------------------------------------------------------------------
# Stage wiring
# ------------------------------------------------------------------------------------------

VERSION = {"depth": "2", "filter": "1"}

# ``export_views`` only chooses which views write pictures to depth/ (the graph's exports).
PlanesweepDensifyConfig = schema(
    "PlanesweepDensifyConfig",
    "tasks.dense.planesweep:plan_planesweep",
    DEFAULT_PARAMS,
    inert=("export_views",),
)
CONFIGS = {("densify", "planesweep"): PlanesweepDensifyConfig}


def view_inputs(model: SparseModel, image: ImageArtifact):
    try:
        i = list(model.names).index(image.name)
    except ValueError:
        raise InputError(f"view {image.name} is not in the SfM model") from None
    if not model.registered[i]:
        raise InputError(f"view {image.name} is not registered by sfm")
    K = np.asarray(model.K[i], np.float64)
    w, h = int(model.width[i]), int(model.height[i])
    if image.rgb.shape[:2] != (h, w):
        raise InputError(
            f"view {image.name}: image is {image.size[0]}x{image.size[1]} but the SfM model "
            f"says {w}x{h}"
        )
    rgb = undistort_rgb(image.rgb, K, model.dist[i] if len(model.dist) else None)
    return rgb, K, np.asarray(model.cam_from_world[i], np.float64)


@task(
    "densify.depth",
    version=VERSION["depth"],
    reads=("num_depths", "window", "temperature", *REFINE_READS),
)
def _depth_task(
    params, ref: ImageArtifact, sources: list, model: SparseModel, progress=None
) -> DepthMap:
    """One reference view's depth map; planner data: ``ref``, ``sources`` (names),
    ``depth_min`` / ``depth_max`` (the view's z range) and the selection's roi, if any."""
    rgb, K, pose = view_inputs(model, ref)
    srcs = [view_inputs(model, im) for im in sources]
    roi = roi_from_params(params)
    depth, conf, normals = compute_depth_map(
        rgb, K, pose, srcs, params["depth_min"], params["depth_max"], params, roi, progress
    )
    return DepthMap(
        name=ref.name,
        depth_z_m=depth,
        confidence=conf,
        normals_cam=normals,
        K=K,
        cam_from_world=pose,
        sources=[im.name for im in sources],
        units="m" if model.metric else "model",
        method="planesweep",
    )


@task(
    "densify.filter",
    version=VERSION["filter"],
    reads=(
        "min_consistent",
        "max_reproj_px",
        "max_rel_depth",
        "min_confidence",
        "average_consistent",
    ),
)
def _filter_task(params, depth: DepthMap, neighbours: list) -> DepthMap:
    return consistency_filter(depth, neighbours, params)


def plan_planesweep(cfg: dict, g) -> DensifyOutput:
    """One depth-map task and one filter task per used reference view with sources."""
    return plan_depth_maps(cfg, g, _depth_task)


def plan_depth_maps(
    cfg: dict, g, depth_task, files: dict | None = None, max_sources: int | None = None
) -> DensifyOutput:
    """``depth_task`` (one per used reference view with sources and a depth range; planner
    data ``ref``, ``sources``, ``depth_min``, ``depth_max`` and the roi) and this module's
    consistency filter of each against its sources' maps; shared by the densifiers of depth
    maps.  ``files``: input files of every depth task; ``max_sources``: the best k only."""
    sel_node = g.stage("views").selection
    model = g.stage("sfm").model
    images = g.stage("ingest").images
    sel: ViewSelection = g.value(sel_node)
    per_view: dict[str, dict] = {}
    for i in np.flatnonzero(np.asarray(sel.used, bool)):
        name = sel.names[i]
        srcs = source_names(sel, int(i))[:max_sources]
        near, far = float(sel.depth_min_m[i]), float(sel.depth_max_m[i])
        if not srcs or not (np.isfinite(near) and np.isfinite(far)):
            log.warning("densify: view %s has no source views or no depth range: skipped", name)
            continue
        per_view[name] = {
            "params": {"ref": name, "sources": srcs, "depth_min": near, "depth_max": far},
            "inputs": {"ref": images[name], "sources": [images[s] for s in srcs], "model": model},
            "files": files or {},
            "describes": f"view {name} with sources {', '.join(srcs)}",
        }
    if len(per_view) < 2:
        raise InputError(
            f"densify: {len(per_view)} view(s) with source views and a depth range; "
            "at least 2 are needed (check the SfM result and views.subset)"
        )
    depth_nodes = g.map(depth_task, per_view, params=roi_params(sel))
    filtered = g.map(
        _filter_task,
        {
            name: {
                "inputs": {
                    "depth": node,
                    "neighbours": [
                        depth_nodes[s]
                        for s in source_names(sel, sel.names.index(name))
                        if s in depth_nodes
                    ],
                },
                "describes": f"depth map of {name}",
            }
            for name, node in depth_nodes.items()
        },
        exports=export_depth_images,
        export_views=int(cfg["export_views"]),
    )
    return DensifyOutput(selection=sel_node, depth_maps=filtered, raw_depth_maps=depth_nodes)
