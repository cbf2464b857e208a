"""Dense stage ``densify=pmvs``: patch-based multi-view stereo after Furukawa & Ponce (PMVS).

Reads
    * the :class:`~tasks.core.artifacts.ViewSelection` of ``views`` (planning only: used views, each
      reference view's source views, region of interest in the model frame).  When no ``views``
      stage is configured, the planner declares ``densify.views`` itself with
      :func:`tasks.core.view_selection.select_views` and the views defaults;
    * per reference view: its :class:`~tasks.core.artifacts.ImageArtifact` and those of its source
      views, the :class:`~tasks.core.artifacts.SparseModel` (poses, intrinsics, SfM points), the
      SfM ``Features`` of the reference and sources and the ``Matches``.

Writes
    * ``densify.patches[<name>]`` (one per used reference view): a
      :class:`~tasks.core.artifacts.PointCloud` of the patches grown from that view; for every patch
      its visibility list starts with the reference view, followed by the photo-consistent
      source views V'(p) \\ {R(p)};
    * ``densify.metrics``: ``densify.points``, ``densify.patches_before_filter``,
      ``densify.mean_ncc``, ``densify.mean_views`` (into ``metrics.json``);
    * ``densify.pmvs``: the merged, globally filtered :class:`~tasks.core.artifacts.PointCloud`
      (points, unit normals, colours, score = mean NCC over V'(p) \\ {R(p)}, visibility
      lists), model frame, exported as ``patches.ply`` (binary PLY with normals and colours).

The method (METHODS.md "PMVS-style patch densification"), hand-written on numpy, OpenCV
(``cv2.remap`` bilinear sampling, ``cv2.triangulatePoints``, ``cv2.undistort``) and scipy
(``cKDTree``); everything is vectorised over many patches at once:

* A patch p has a centre c(p) on the ray of a reference pixel u0 (z-depth d in R(p)), a unit
  normal n(p) (reference camera frame, facing the camera), a reference image R(p) and the
  source views V(p) where it is visible (in front, angle between n(p) and the viewing ray
  under ``max_angle_deg``, its whole sample grid inside the image).  Its photometric samples
  are a ``patch_size`` x ``patch_size`` grid of reference pixels around u0 (spacing
  ``patch_step_px``); in source s the grid maps through the plane-induced homography
  ``H_s = K_s (R_rs + t_rs n^T / (n . c)) K_r^-1`` (``R_rs, t_rs``: reference camera to source
  camera).  Agreement is the NCC of the grey samples; the reference samples do not change
  while c and n move, so only the sources are resampled.
* Seeds: the SfM points seen by R and the feature matches between R and its sources (inliers
  of ``Matches``) triangulated with the known poses and kept when both reprojections are
  within ``max_epipolar_px`` (matches along the epipolar line).  They start fronto-parallel;
  V*(p) = visible sources with NCC >= ``ncc_init``; patches with fewer than ``min_views`` - 1
  such sources are dropped before optimisation.
* Optimisation: a vectorised local search over (depth, two normal angles) maximising the
  mean NCC over V*(p) (an invisible source counts as NCC -1): every iteration scores the
  current patch and its six neighbours in parameter space (depth +-step, normal tilted
  +-step about two tangent axes) in one batch, fits a parabola per axis and scores the
  combined parabola step too; the patch moves to the best of the eight, and halves its steps
  when it stays or the parabola step is under half a step.  The depth step starts at
  ``depth_step_px`` pixels of motion in the most sensitive source.  Then V'(p) = visible
  sources with NCC >= ``ncc_threshold``; the patch is kept when 1 + |V'(p)| >= ``min_views``.
  Patches whose reference samples have a grey standard deviation < ``min_texture_std`` are
  not matched (textureless).
* Cells: each reference image is cut into ``cell_size`` x ``cell_size`` pixel cells holding at
  most one patch.  Seeds are inserted by increasing distance to the reference camera (a cell's
  first accepted seed wins).
* Expansion (waves, all frontier patches at once): from every patch of the frontier, each
  4-neighbour cell that is empty and not yet tried this round gets a candidate: the cell
  centre's ray intersected with p's plane, p's normal, then optimised
  (``expand_iterations``) and accepted as above.  Accepted patches form the next frontier.
* Filtering, after every expansion round (``rounds`` rounds, PMVS uses 3), in the reference
  cell grid: a patch's neighbours are the patches in the surrounding cells (``support_cells``
  rings); q agrees with p when ``|(c_q - c_p) . n_p| + |(c_q - c_p) . n_q| < 2 rho``,
  ``rho = plane_tolerance_cells`` cell footprints at p (cell side times z / f).  p is an
  outlier when fewer than ``min_support_fraction`` of its neighbours (or fewer than
  ``min_support``) agree.  Removed patches free their cells for the next round.
* Global filter (``densify.pmvs``): visibility consistency over all views: every patch is
  entered into the cells (``global_cells`` x ``cell_size`` px) of its reference and V'(p)
  views; p conflicts with the patches q of the same cells that are not on its plane (z-depth
  within ``depth_tolerance`` relative plus the depth span of p's plane across the cell); p is
  dropped when ``|V'(p)| * score(p) < sum of score(q)`` over its conflicts (PMVS filter 1,
  with score = 1 - g*).  Then neighbourhood support in 3D (the ``support_neighbours`` nearest
  patches within ``support_radius_cells`` cell footprints; agreement as above).  Patches
  outside the region of interest are dropped in both tasks.

Parallelism: the per-view tasks are independent (one engine task per reference view); the
global filter is one task.  Frames and pixels follow :mod:`tasks.core.geometry` (OpenCV pixel
centres, ``cam_from_world``, z-depth).  Images with lens distortion are undistorted to the
pinhole K of the model first; feature positions are undistorted with ``cv2.undistortPoints``.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import cv2
import numpy as np

from pipeline.artifacts import Progress, export_metrics
from pipeline.taskdef import schema, task
from tasks.core.artifacts import (
    ImageArtifact,
    InputError,
    Metrics,
    PointCloud,
    SparseModel,
    ViewSelection,
)
from tasks.core.geometry import camera_center
from tasks.core.image import to_gray, undistort_rgb
from tasks.core.outputs import DensifyOutput
from tasks.core.roi import roi_from_params, roi_params
from tasks.core.selection import source_names
from tasks.core.view_selection import select_views
from tasks.io.ply import write_ply

log = logging.getLogger(__name__)

DEFAULT_PARAMS: dict = {
    # --- seeds ----------------------------------------------------------------------------
    "use_sfm_points": True,  # SfM points seen by the reference view are seeds
    "use_matches": True,  # feature matches reference-source triangulated are seeds
    "max_epipolar_px": 2.0,  # a matched seed must reproject within this in both views, px
    "num_sources": 0,  # 0: every source view of the view selection; n: at most the best n
    # --- patches --------------------------------------------------------------------------
    "patch_size": 5,  # mu: samples per side of a patch (odd)
    "patch_step_px": 1.0,  # spacing of the samples in the reference image, px
    "cell_size": 2,  # image cells of cell_size x cell_size px, at most one patch each
    "max_angle_deg": 60.0,  # a view sees p when n(p) vs the viewing ray is below this
    "ncc_init": 0.4,  # V*(p): sources with NCC >= this before optimisation
    "ncc_threshold": 0.65,  # V'(p): sources with NCC >= this after optimisation
    "min_views": 3,  # keep p when 1 + |V'(p)| (reference included) >= this
    "min_texture_std": 0.004,  # grey std (0..1) of the reference samples below this: no patch
    "seed_iterations": 8,  # local-search iterations for seeds
    "expand_iterations": 3,  # local-search iterations for expanded patches
    "depth_step_px": 1.0,  # first depth step: projection motion in the most sensitive source
    "angle_step_deg": 10.0,  # first normal tilt step
    "rounds": 3,  # expansion + filtering rounds
    "max_waves": 2000,  # expansion waves per round at most
    # --- filtering ------------------------------------------------------------------------
    "support_cells": 1,  # per-view neighbourhood: rings of cells around a patch's cell
    "plane_tolerance_cells": 1.0,  # rho: agreement distance, in cell footprints at p
    "min_support_fraction": 0.25,  # fewer agreeing neighbours than this fraction: outlier
    "min_support": 1,  # ... or fewer than this many
    "visibility_filter": True,  # global visibility-consistency filter (PMVS filter 1)
    "global_cells": 2,  # global visibility filter cells: this many cell_size cells a side
    "depth_tolerance": 0.01,  # relative z-depth within which patches in a cell agree
    "support_neighbours": 16,  # global neighbourhood support: nearest patches looked at
    "support_radius_cells": 3.0,  # ... within this many cell footprints
}


def check_params(p) -> None:
    """InputError for values of ``p`` no task can work with (those of them ``p`` holds)."""
    if "patch_size" in p and (int(p["patch_size"]) < 3 or int(p["patch_size"]) % 2 == 0):
        raise InputError(f"densify.patch_size={p['patch_size']}: must be odd and >= 3")
    if "cell_size" in p and int(p["cell_size"]) < 1:
        raise InputError(f"densify.cell_size={p['cell_size']}: must be >= 1")
    if "min_views" in p and int(p["min_views"]) < 2:
        raise InputError(f"densify.min_views={p['min_views']}: must be >= 2")


# ------------------------------------------------------------------------------------------
# Views and sampling
# ------------------------------------------------------------------------------------------


class View:
    """One calibrated grey image: ``gray`` (H, W) float32 in [0, 1], K (3, 3), pose (3, 4)."""

    def __init__(self, gray, K, cam_from_world, index: int = 0, rgb=None, name: str = ""):
        self.gray = np.ascontiguousarray(gray, np.float32)
        self.K = np.asarray(K, np.float64)
        self.pose = np.asarray(cam_from_world, np.float64)
        self.index = int(index)
        self.rgb = rgb
        self.name = name
        self.h, self.w = self.gray.shape
        self.center = camera_center(self.pose)


def sample(img: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Bilinear samples of (H, W) float32 ``img`` at pixel coordinates u, v (any equal shape).

    ``cv2.remap`` in our pixel convention (pixel centres at integers); borders replicate.
    """
    shape = u.shape
    n = u.size
    if n == 0:
        return np.zeros(shape, np.float32)
    if u.ndim >= 2 and n // shape[-1] < 32767 and shape[-1] < 32767:  # one remap, no copy
        mu = np.asarray(u, np.float32).reshape(-1, shape[-1])
        mv = np.asarray(v, np.float32).reshape(-1, shape[-1])
        out = cv2.remap(img, mu, mv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        return out.reshape(shape)
    width = 1024
    rows = -(-n // width)
    pad = rows * width - n
    mu = np.concatenate([u.reshape(-1).astype(np.float32), np.zeros(pad, np.float32)])
    mv = np.concatenate([v.reshape(-1).astype(np.float32), np.zeros(pad, np.float32)])
    mu, mv = mu.reshape(rows, width), mv.reshape(rows, width)
    out = np.empty((rows, width), np.float32)
    step = 32000
    for r0 in range(0, rows, step):
        out[r0 : r0 + step] = cv2.remap(
            img,
            mu[r0 : r0 + step],
            mv[r0 : r0 + step],
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_REPLICATE,
        )
    return out.reshape(-1)[:n].reshape(shape)


def _normalise(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Zero-mean, unit-norm along the last axis; also returns the standard deviation."""
    x = x - x.mean(axis=-1, keepdims=True)
    norm = np.sqrt((x * x).sum(axis=-1, keepdims=True))
    std = norm[..., 0] / np.sqrt(x.shape[-1])
    return x / np.maximum(norm, 1e-12), std


def ncc(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Normalised cross-correlation of (..., S) sample vectors along the last axis."""
    an, _ = _normalise(np.asarray(a, np.float64))
    bn, _ = _normalise(np.asarray(b, np.float64))
    return (an * bn).sum(axis=-1)


# ------------------------------------------------------------------------------------------
# Patch geometry and photo-consistency (vectorised over patches)
# ------------------------------------------------------------------------------------------


class PatchScorer:
    """Scores patches of one reference view against its sources.

    Patches are ``(u0, d, n)``: (M, 2) reference pixel, (M,) z-depth, (M, 3) unit normal in the
    reference camera frame.  Everything is batched over M (and candidates).
    """

    def __init__(self, ref: View, sources: list[View], p: dict):
        self.ref, self.sources, self.p = ref, sources, p
        mu = int(p["patch_size"])
        h = (mu - 1) / 2.0
        o = (np.arange(mu) - h) * float(p["patch_step_px"])
        ou, ov = np.meshgrid(o, o)
        self.offsets = np.stack([ou.ravel(), ov.ravel()], axis=1)  # (S, 2)
        self.Kinv = np.linalg.inv(ref.K)
        Rr, tr = ref.pose[:, :3], ref.pose[:, 3]
        self.world_from_ref_R = Rr.T
        self.world_from_ref_t = -Rr.T @ tr
        self.rel = []  # per source: (A = K_s R_rs, b = K_s t_rs, centre of s in ref frame)
        for s in sources:
            Rs, ts = s.pose[:, :3], s.pose[:, 3]
            R_rs = Rs @ Rr.T
            t_rs = ts - R_rs @ tr
            c_ref = -R_rs.T @ t_rs
            self.rel.append((s.K @ R_rs, s.K @ t_rs, c_ref))
        self.cos_max = float(np.cos(np.radians(float(p["max_angle_deg"]))))
        self.margin = h * float(p["patch_step_px"]) + 1.0

    # -- geometry ----------------------------------------------------------------------
    def rays(self, u0: np.ndarray) -> np.ndarray:
        """(M, 3) rays K^-1 [u, 1] (z = 1) in the reference camera frame."""
        return np.hstack([u0, np.ones((len(u0), 1))]) @ self.Kinv.T

    def centres_ref(self, u0, d) -> np.ndarray:
        return self.rays(u0) * d[..., None]

    def to_world(self, X_ref: np.ndarray) -> np.ndarray:
        return X_ref @ self.world_from_ref_R.T + self.world_from_ref_t

    def normals_world(self, n_ref: np.ndarray) -> np.ndarray:
        return n_ref @ self.world_from_ref_R.T

    def ref_samples(self, u0: np.ndarray):
        """(M, S) grey reference samples (zero-mean, unit norm) and (M,) their std."""
        pts = u0[:, None, :] + self.offsets[None]
        vals = sample(self.ref.gray, pts[..., 0], pts[..., 1])
        return _normalise(vals.astype(np.float32))

    def inside_ref(self, u0: np.ndarray) -> np.ndarray:
        m = self.margin
        return (
            (u0[:, 0] >= m)
            & (u0[:, 0] <= self.ref.w - 1 - m)
            & (u0[:, 1] >= m)
            & (u0[:, 1] <= self.ref.h - 1 - m)
        )

    def evaluate(self, u0, d, n, ref_norm, chunk: int = 2048):
        """:meth:`evaluate_batch` in chunks of ``chunk`` patches (bounded memory)."""
        if len(d) <= chunk:
            return self.evaluate_batch(u0, d, n, ref_norm)
        parts = [
            self.evaluate_batch(
                u0[i : i + chunk], d[i : i + chunk], n[i : i + chunk], ref_norm[i : i + chunk]
            )
            for i in range(0, len(d), chunk)
        ]
        return np.concatenate([a for a, _ in parts]), np.concatenate([b for _, b in parts])

    def evaluate_batch(self, u0, d, n, ref_norm) -> tuple[np.ndarray, np.ndarray]:
        """NCC per source of patches with candidates.

        ``u0`` (M, 2), ``ref_norm`` (M, S); ``d`` (M, C), ``n`` (M, C, 3).  Returns
        ``(ncc, visible)``, each (M, C, k): NCC in [-1, 1] (-1 where not visible) and the
        visibility mask (in front, facing, grid inside the image).

        With ``r_k = K_r^-1 [u0 + o_k, 1] = r_0 + K_r^-1[:, :2] o_k`` and the plane
        ``n . X = rho`` (``rho = n . d r_0``), a sample's homogeneous source pixel is
        ``A r_k + b (n . r_k) / rho`` (``A = K_s R_rs``, ``b = K_s t_rs``), up to the positive
        factor ``rho / (n . r_k)``; the grid is a projective image of a square, so the image
        and in-front tests need its four corners only.
        """
        M, C = d.shape
        k = len(self.sources)
        out = np.full((M, C, k), -1.0, np.float32)
        vis = np.zeros((M, C, k), bool)
        if M == 0 or k == 0:
            return out, vis
        r0 = self.rays(u0)  # (M, 3)
        X = r0[:, None, :] * d[..., None]  # (M, C, 3) centres, ref frame
        rho = np.einsum("mcj,mcj->mc", n, X)  # rho < 0: facing the reference
        Xn = np.linalg.norm(X, axis=2)
        ok_ref = (d > 0) & (-rho / np.maximum(Xn, 1e-300) > self.cos_max)
        with np.errstate(divide="ignore", invalid="ignore"):
            inv_rho = np.where(ok_ref, 1.0 / rho, 0.0)
        off_r = self.offsets @ self.Kinv[:, :2].T  # (S, 3) ray offsets of the samples
        n_r0 = np.einsum("mcj,mj->mc", n, r0) * inv_rho  # (M, C)
        # t_k = (n . r_k) / rho, the same for every source: (M, C, S) float32
        t = (np.einsum("mcj,sj->mcs", n, off_r) * inv_rho[..., None] + n_r0[..., None]).astype(
            np.float32
        )
        mu = int(round(np.sqrt(len(self.offsets))))
        corners = np.array([0, mu - 1, mu * (mu - 1), mu * mu - 1])
        tc = t[..., corners]
        for j, (A, b, c_ref) in enumerate(self.rel):
            src = self.sources[j]
            v = c_ref - X  # towards the source camera
            cosang = np.einsum("mcj,mcj->mc", n, v) / np.maximum(np.linalg.norm(v, axis=2), 1e-300)
            ok = ok_ref & (cosang > self.cos_max)
            x0 = (r0 @ A.T).astype(np.float32)  # (M, 3)
            Aoff = (off_r @ A.T).astype(np.float32)  # (S, 3)
            b32 = b.astype(np.float32)
            # corners: in front and inside the image
            xc = x0[:, None, None, :] + Aoff[corners][None, None] + b32 * tc[..., None]
            w = xc[..., 2]
            with np.errstate(divide="ignore", invalid="ignore"):
                uc, vc = xc[..., 0] / w, xc[..., 1] / w
            ok &= np.all(w > 0, axis=2)
            ok &= (uc.min(axis=2) >= 0) & (uc.max(axis=2) <= src.w - 1)
            ok &= (vc.min(axis=2) >= 0) & (vc.max(axis=2) <= src.h - 1)
            if not ok.any():
                continue
            # every sample (invalid ones are sampled too, at clamped places, and masked)
            wk = x0[:, None, None, 2] + Aoff[None, None, :, 2] + b32[2] * t
            wk = np.where(wk > 1e-12, wk, np.float32(1e-12))
            uk = (x0[:, None, None, 0] + Aoff[None, None, :, 0] + b32[0] * t) / wk
            vk = (x0[:, None, None, 1] + Aoff[None, None, :, 1] + b32[1] * t) / wk
            np.clip(uk, -1.0, src.w, out=uk)
            np.clip(vk, -1.0, src.h, out=vk)
            vals = sample(src.gray, uk, vk)
            vn, _ = _normalise(vals)
            score = np.einsum("mcs,ms->mc", vn, ref_norm)
            out[..., j] = np.where(ok, score, -1.0)
            vis[..., j] = ok
        return out, vis

    def depth_unit(self, u0, d) -> np.ndarray:
        """(M,) z-depth change that moves the projection by 1 px in the most sensitive source."""
        r = self.rays(u0)
        best = np.full(len(u0), 1e-12)
        for A, b, _ in self.rel:
            x0 = (r * d[:, None]) @ A.T + b
            dx = r @ A.T  # derivative of the homogeneous projection w.r.t. d
            with np.errstate(divide="ignore", invalid="ignore"):
                du = (dx[:, 0] * x0[:, 2] - x0[:, 0] * dx[:, 2]) / x0[:, 2] ** 2
                dv = (dx[:, 1] * x0[:, 2] - x0[:, 1] * dx[:, 2]) / x0[:, 2] ** 2
            g = np.sqrt(du**2 + dv**2)
            best = np.fmax(best, np.where(x0[:, 2] > 0, g, 0.0))
        return 1.0 / best


def _tangent_axes(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(M, 3) x2: orthonormal axes perpendicular to the unit normals (M, 3)."""
    helper = np.where(np.abs(n[:, 1:2]) < 0.9, [[0.0, 1.0, 0.0]], [[1.0, 0.0, 0.0]])
    e1 = np.cross(n, helper)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(n, e1)
    return e1, e2


def optimise(scorer: PatchScorer, u0, d, n, ref_norm, vstar, iterations: int, p: dict):
    """Local search of (d, n) maximising the mean NCC over ``vstar`` (M, k) sources.

    Returns optimised ``(d, n)``.  Every iteration scores the current patch and a stencil of
    six neighbours in parameter space (depth +-step, normal tilted +-step about two tangent
    axes), fits a parabola per axis and scores the combined parabola step too; the patch moves
    to the best of these eight.  When the current state stays best or the parabola step is
    under half a step on every axis, the steps halve.  First steps: depth
    ``depth_step_px`` pixels of motion in the most sensitive source, normal
    ``angle_step_deg``.
    """
    M = len(d)
    if M == 0 or iterations <= 0:
        return d, n
    d = d.copy()
    n = n.copy()
    step_d = scorer.depth_unit(u0, d) * float(p["depth_step_px"])
    step_a = np.full(M, np.tan(np.radians(float(p["angle_step_deg"]))))
    w = vstar.astype(np.float32)
    wsum = np.maximum(w.sum(axis=1), 1.0)
    rows = np.arange(M)

    def objective(dc, nc):
        score, _ = scorer.evaluate(u0, dc, nc, ref_norm)
        return (score * w[:, None, :]).sum(axis=2) / wsum[:, None]

    for _ in range(int(iterations)):
        e1, e2 = _tangent_axes(n)
        ta = step_a[:, None]
        dc = np.stack([d, d + step_d, d - step_d, d, d, d, d], axis=1)  # (M, 7)
        nc = np.stack([n, n, n, n + ta * e1, n - ta * e1, n + ta * e2, n - ta * e2], axis=1)
        nc /= np.linalg.norm(nc, axis=2, keepdims=True)
        obj = objective(dc, nc)  # (M, 7)
        f0 = obj[:, 0]
        moves = []
        for ax in range(3):
            fp, fm = obj[:, 1 + 2 * ax], obj[:, 2 + 2 * ax]
            curv = fp - 2 * f0 + fm
            with np.errstate(divide="ignore", invalid="ignore"):
                x = np.where(curv < -1e-9, 0.5 * (fm - fp) / curv, np.sign(fp - fm))
            moves.append(np.clip(np.nan_to_num(x), -1.0, 1.0))
        moves = np.stack(moves, axis=1)  # (M, 3) in units of the steps
        d_new = d + moves[:, 0] * step_d
        n_new = n + (moves[:, 1:2] * e1 + moves[:, 2:3] * e2) * ta
        n_new /= np.linalg.norm(n_new, axis=1, keepdims=True)
        f_new = objective(d_new[:, None], n_new[:, None, :])[:, 0]
        allc = np.concatenate([obj, f_new[:, None]], axis=1)
        best = np.argmax(allc, axis=1)
        dc = np.concatenate([dc, d_new[:, None]], axis=1)
        nc = np.concatenate([nc, n_new[:, None, :]], axis=1)
        d = dc[rows, best]
        n = nc[rows, best]
        shrink = (best == 0) | ((best == 7) & (np.abs(moves).max(axis=1) < 0.5))
        step_d = np.where(shrink, 0.5 * step_d, step_d)
        step_a = np.where(shrink, 0.5 * step_a, step_a)
    return d, n


def make_patches(scorer: PatchScorer, u0, d, n, iterations: int, p: dict):
    """Initial V*, optimisation, final V'.  Returns a dict of accepted patches' arrays.

    Keys: ``idx`` (indices into the inputs), ``d``, ``n``, ``score`` (mean NCC over V'),
    ``vis`` (A, k) bool V' \\ {R}.
    """
    min_src = int(p["min_views"]) - 1
    keep = scorer.inside_ref(u0) & np.isfinite(d) & (d > 0)
    idx = np.flatnonzero(keep)
    u0, d, n = u0[idx], d[idx], n[idx]
    ref_norm, std = scorer.ref_samples(u0)
    tex = std >= float(p["min_texture_std"])
    idx, u0, d, n, ref_norm = idx[tex], u0[tex], d[tex], n[tex], ref_norm[tex]
    s0, _ = scorer.evaluate(u0, d[:, None], n[:, None, :], ref_norm)
    vstar = s0[:, 0, :] >= float(p["ncc_init"])
    ok = vstar.sum(axis=1) >= min_src
    idx, u0, d, n, ref_norm, vstar = idx[ok], u0[ok], d[ok], n[ok], ref_norm[ok], vstar[ok]
    d, n = optimise(scorer, u0, d, n, ref_norm, vstar, iterations, p)
    s1, _ = scorer.evaluate(u0, d[:, None], n[:, None, :], ref_norm)
    s1 = s1[:, 0, :]
    vprime = s1 >= float(p["ncc_threshold"])
    cnt = vprime.sum(axis=1)
    ok = cnt >= min_src
    score = np.where(cnt > 0, (s1 * vprime).sum(axis=1) / np.maximum(cnt, 1), 0.0)
    return {
        "idx": idx[ok],
        "d": d[ok],
        "n": n[ok],
        "score": score[ok].astype(np.float32),
        "vis": vprime[ok],
    }


# ------------------------------------------------------------------------------------------
# One reference view: seeds, expansion, filtering
# ------------------------------------------------------------------------------------------


def _roi_mask(X_world: np.ndarray, roi) -> np.ndarray:
    if roi is None:
        return np.ones(len(X_world), bool)
    A, lo, hi = roi
    q = X_world @ np.asarray(A)[:, :3].T + np.asarray(A)[:, 3]
    return np.all((q >= lo) & (q <= hi), axis=1)


class _Grid:
    """Patch store of one reference view with its cell grid."""

    def __init__(self, ref: View, k: int, cs: int):
        self.cs = cs
        self.gh, self.gw = -(-ref.h // cs), -(-ref.w // cs)
        self.cell = np.full((self.gh, self.gw), -1, np.int64)
        self.u0 = np.zeros((0, 2))
        self.d = np.zeros(0)
        self.n = np.zeros((0, 3))
        self.score = np.zeros(0, np.float32)
        self.vis = np.zeros((0, k), bool)
        self.alive = np.zeros(0, bool)

    def cell_of(self, u0):
        cx = np.clip(np.floor((u0[:, 0] + 0.5) / self.cs).astype(np.int64), 0, self.gw - 1)
        cy = np.clip(np.floor((u0[:, 1] + 0.5) / self.cs).astype(np.int64), 0, self.gh - 1)
        return cy, cx

    def add(self, u0, d, n, score, vis) -> np.ndarray:
        """Append patches (their cells must be empty and distinct); returns their ids."""
        base = len(self.d)
        ids = np.arange(base, base + len(d))
        self.u0 = np.vstack([self.u0, u0])
        self.d = np.concatenate([self.d, d])
        self.n = np.vstack([self.n, n])
        self.score = np.concatenate([self.score, score])
        self.vis = np.vstack([self.vis, vis])
        self.alive = np.concatenate([self.alive, np.ones(len(d), bool)])
        cy, cx = self.cell_of(u0)
        self.cell[cy, cx] = ids
        return ids

    def remove(self, ids: np.ndarray) -> None:
        self.alive[ids] = False
        cy, cx = self.cell_of(self.u0[ids])
        self.cell[cy, cx] = -1


def _first_per_cell(cy, cx, order_key, gw) -> np.ndarray:
    """Indices of the first element (smallest order_key) of each distinct cell."""
    flat = cy * gw + cx
    order = np.lexsort((order_key, flat))
    fs = flat[order]
    first = np.ones(len(fs), bool)
    first[1:] = fs[1:] != fs[:-1]
    return order[first]


def seed_points(ref: View, sources: list[View], sfm_xyz, matched_xyz, p: dict) -> np.ndarray:
    """(Q, 3) world seed points in front of the reference camera (both kinds concatenated)."""
    parts = []
    if p["use_sfm_points"] and sfm_xyz is not None and len(sfm_xyz):
        parts.append(np.asarray(sfm_xyz, np.float64).reshape(-1, 3))
    if p["use_matches"] and matched_xyz is not None and len(matched_xyz):
        parts.append(np.asarray(matched_xyz, np.float64).reshape(-1, 3))
    if not parts:
        return np.zeros((0, 3))
    return np.vstack(parts)


def neighbourhood_filter(grid: _Grid, scorer: PatchScorer, p: dict) -> int:
    """Per-view neighbourhood support in the cell grid; removes outliers, returns how many."""
    ids = np.flatnonzero(grid.alive)
    if len(ids) == 0:
        return 0
    X = scorer.centres_ref(grid.u0[ids], grid.d[ids])
    N = grid.n[ids]
    cy, cx = grid.cell_of(grid.u0[ids])
    pos = np.full(len(grid.d), -1, np.int64)
    pos[ids] = np.arange(len(ids))
    r = int(p["support_cells"])
    fx = float(scorer.ref.K[0, 0])
    rho = float(p["plane_tolerance_cells"]) * grid.cs * grid.d[ids] / fx
    total = np.zeros(len(ids), np.int64)
    agree = np.zeros(len(ids), np.int64)
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            if dy == 0 and dx == 0:
                continue
            yy, xx = cy + dy, cx + dx
            okc = (yy >= 0) & (yy < grid.gh) & (xx >= 0) & (xx < grid.gw)
            q = np.full(len(ids), -1, np.int64)
            q[okc] = grid.cell[yy[okc], xx[okc]]
            has = q >= 0
            qi = pos[q[has]]
            diff = X[qi] - X[has]
            dist = np.abs(np.einsum("ij,ij->i", diff, N[has]))
            dist += np.abs(np.einsum("ij,ij->i", diff, N[qi]))
            total[has] += 1
            agree[has] += dist < 2 * rho[has]
    bad = (agree < float(p["min_support_fraction"]) * total) | (agree < int(p["min_support"]))
    grid.remove(ids[bad])
    return int(bad.sum())


def densify_view(
    ref: View,
    sources: list[View],
    seeds_world: np.ndarray,
    p: dict,
    roi=None,
    progress: Progress = None,
) -> dict:
    """Seeds, expansion and per-view filtering for one reference view.

    ``seeds_world``: (Q, 3) world points.  ``roi``: None or ``(roi_from_model, lo, hi)``.
    Returns arrays of the surviving patches: ``xyz`` (P, 3) world, ``normals`` (P, 3) world,
    ``u0`` (P, 2), ``depth`` (P,), ``score`` (P,), ``vis`` (P, k) bool over ``sources``, and
    ``stats`` (counts).  ``p``: the per-view values of :data:`DEFAULT_PARAMS`.
    """
    check_params(p)
    t0 = time.perf_counter()
    scorer = PatchScorer(ref, sources, p)
    grid = _Grid(ref, len(sources), int(p["cell_size"]))
    stats = {"seeds": int(len(seeds_world)), "evaluated": 0}
    # -- seeds -------------------------------------------------------------------------
    seeds = np.asarray(seeds_world, np.float64).reshape(-1, 3)
    seeds = seeds[_roi_mask(seeds, roi)] if len(seeds) else seeds
    Xc = seeds @ ref.pose[:, :3].T + ref.pose[:, 3]
    front = Xc[:, 2] > 0
    Xc = Xc[front]
    uvw = Xc @ ref.K.T
    u0 = uvw[:, :2] / uvw[:, 2:3] if len(Xc) else np.zeros((0, 2))
    d0 = Xc[:, 2]
    dist = np.linalg.norm(Xc, axis=1)
    n0 = -Xc / np.maximum(dist[:, None], 1e-300)  # fronto-parallel: facing the camera
    res = make_patches(scorer, u0, d0, n0, int(p["seed_iterations"]), p)
    stats["evaluated"] += len(u0)
    if len(res["idx"]):
        u_acc = u0[res["idx"]]
        X_acc = scorer.to_world(scorer.centres_ref(u_acc, res["d"]))
        inroi = _roi_mask(X_acc, roi)
        cy, cx = grid.cell_of(u_acc)
        keep = _first_per_cell(cy[inroi], cx[inroi], dist[res["idx"]][inroi], grid.gw)
        sel = np.flatnonzero(inroi)[keep]
        grid.add(u_acc[sel], res["d"][sel], res["n"][sel], res["score"][sel], res["vis"][sel])
    stats["seed_patches"] = int(grid.alive.sum())
    # -- expansion and filtering rounds ------------------------------------------------
    cs = grid.cs
    removed = 0
    for rnd in range(int(p["rounds"])):
        tried = grid.cell >= 0
        frontier = np.flatnonzero(grid.alive)
        waves = 0
        while len(frontier) and waves < int(p["max_waves"]):
            waves += 1
            cy, cx = grid.cell_of(grid.u0[frontier])
            cand_y, cand_x, parent = [], [], []
            for dy, dx in ((0, 1), (0, -1), (1, 0), (-1, 0)):
                yy, xx = cy + dy, cx + dx
                okc = (yy >= 0) & (yy < grid.gh) & (xx >= 0) & (xx < grid.gw)
                okc[okc] &= ~tried[yy[okc], xx[okc]]
                cand_y.append(yy[okc])
                cand_x.append(xx[okc])
                parent.append(frontier[okc])
            cand_y = np.concatenate(cand_y)
            cand_x = np.concatenate(cand_x)
            parent = np.concatenate(parent)
            if len(parent) == 0:
                break
            first = _first_per_cell(cand_y, cand_x, -grid.score[parent], grid.gw)
            cand_y, cand_x, parent = cand_y[first], cand_x[first], parent[first]
            tried[cand_y, cand_x] = True
            uc = np.stack([cand_x * cs + (cs - 1) / 2.0, cand_y * cs + (cs - 1) / 2.0], axis=1)
            # intersect the cell centre's ray with the parent's plane
            npar = grid.n[parent]
            Xp = scorer.centres_ref(grid.u0[parent], grid.d[parent])
            rays = scorer.rays(uc)
            with np.errstate(divide="ignore", invalid="ignore"):
                dc = np.einsum("ij,ij->i", npar, Xp) / np.einsum("ij,ij->i", npar, rays)
            good = np.isfinite(dc) & (dc > 0)
            uc, dc, npar = uc[good], dc[good], npar[good]
            res = make_patches(scorer, uc, dc, npar, int(p["expand_iterations"]), p)
            stats["evaluated"] += len(uc)
            if len(res["idx"]) == 0:
                break
            u_acc = uc[res["idx"]]
            X_acc = scorer.to_world(scorer.centres_ref(u_acc, res["d"]))
            inroi = _roi_mask(X_acc, roi)
            # u0 stays the cell centre during optimisation: one candidate per (empty) cell
            cyn, cxn = grid.cell_of(u_acc)
            okcell = inroi & (grid.cell[cyn, cxn] < 0)
            sel = np.flatnonzero(okcell)
            new = grid.add(
                u_acc[sel], res["d"][sel], res["n"][sel], res["score"][sel], res["vis"][sel]
            )
            frontier = new
        removed += neighbourhood_filter(grid, scorer, p)
        if progress is not None:
            progress(
                f"round {rnd + 1}: {int(grid.alive.sum())} patches after {waves} waves "
                f"({removed} filtered so far)"
            )
    ids = np.flatnonzero(grid.alive)
    Xr = scorer.centres_ref(grid.u0[ids], grid.d[ids])
    stats.update(
        patches=int(len(ids)),
        filtered=int(removed),
        seconds=round(time.perf_counter() - t0, 3),
    )
    return {
        "xyz": scorer.to_world(Xr),
        "normals": scorer.normals_world(grid.n[ids]),
        "u0": grid.u0[ids],
        "depth": grid.d[ids],
        "score": grid.score[ids],
        "vis": grid.vis[ids],
        "stats": stats,
    }


# ------------------------------------------------------------------------------------------
# Global filtering and merging
# ------------------------------------------------------------------------------------------


def _vis_lists(cloud: PointCloud) -> tuple[np.ndarray, np.ndarray]:
    """Flattened (patch index, view index) pairs of a cloud's visibility lists."""
    off = np.asarray(cloud.vis_offsets, np.int64)
    counts = np.diff(off)
    return np.repeat(np.arange(len(counts)), counts), np.asarray(cloud.vis_views, np.int64)


def visibility_filter(
    xyz: np.ndarray,
    normals: np.ndarray,
    score: np.ndarray,
    pid: np.ndarray,
    vid: np.ndarray,
    model,
    p: dict,
) -> np.ndarray:
    """(P,) bool keep mask of PMVS filter 1 (visibility consistency), see module doc.

    ``xyz`` (P, 3) and unit ``normals`` (P, 3) world; ``score`` (P,); visibility pairs
    ``pid`` / ``vid`` (patch, view).  In view j, q is consistent with p when its z-depth is
    within ``depth_tolerance * z + cell * tan(theta)`` of p's (``cell``: the footprint of a
    global cell at p, ``theta``: angle of p's normal to the viewing ray, capped at
    ``max_angle_deg``), i.e. on p's plane within the cell.
    """
    P = len(xyz)
    conflict = np.zeros(P)
    nvis = np.bincount(pid, minlength=P).astype(np.float64)
    gcs = float(p["global_cells"]) * float(p["cell_size"])  # px
    tol = float(p["depth_tolerance"])
    for j in np.unique(vid):
        sel = vid == j
        ids = pid[sel]
        K = np.asarray(model.K[j], np.float64)
        pose = np.asarray(model.cam_from_world[j], np.float64)
        Xc = xyz[ids] @ pose[:, :3].T + pose[:, 3]
        z = Xc[:, 2]
        ok = z > 0
        ids, Xc, z = ids[ok], Xc[ok], z[ok]
        uv = (Xc @ K.T)[:, :2] / z[:, None]
        gw = int(np.ceil(int(model.width[j]) / gcs)) + 2
        cx = np.floor((uv[:, 0] + 0.5) / gcs).astype(np.int64) + 1
        cy = np.floor((uv[:, 1] + 0.5) / gcs).astype(np.int64) + 1
        cell = cy * gw + cx
        C = camera_center(pose)
        ray = C - xyz[ids]
        cos = np.einsum("ij,ij->i", normals[ids], ray) / np.linalg.norm(ray, axis=1)
        cos = np.clip(cos, np.cos(np.radians(float(p["max_angle_deg"]))), 1.0)
        tan = np.sqrt(1.0 - cos**2) / cos
        band = np.log1p(tol + gcs / float(K[0, 0]) * tan)
        lz = np.log(z)
        span = float(lz.max() - lz.min()) + 10.0
        key = cell * span + (lz - lz.min())
        order = np.argsort(key)
        ks = key[order]
        cum = np.concatenate([[0.0], np.cumsum(score[ids][order].astype(np.float64))])
        lo_all = np.searchsorted(ks, cell * span - 1e-9, "left")
        hi_all = np.searchsorted(ks, cell * span + (span - 5.0), "right")
        lo = np.searchsorted(ks, key - band, "left")
        hi = np.searchsorted(ks, key + band, "right")
        lo, hi = np.maximum(lo, lo_all), np.minimum(hi, hi_all)
        total = cum[hi_all] - cum[lo_all]
        near = cum[hi] - cum[lo]
        np.add.at(conflict, ids, total - near)
    return nvis * score >= conflict


def support_filter(xyz, normals, footprint, p: dict) -> np.ndarray:
    """(P,) bool keep mask of 3D neighbourhood support (see module doc)."""
    from scipy.spatial import cKDTree

    P = len(xyz)
    if P == 0:
        return np.zeros(0, bool)
    k = min(int(p["support_neighbours"]) + 1, P)
    tree = cKDTree(xyz)
    cell = float(p["cell_size"]) * footprint
    radius = float(p["support_radius_cells"]) * cell
    dist, nb = tree.query(xyz, k=k, distance_upper_bound=float(radius.max()))
    dist, nb = dist[:, 1:], nb[:, 1:]
    valid = (nb < P) & (dist <= radius[:, None])
    nbc = np.where(valid, nb, 0)
    diff = xyz[nbc] - xyz[:, None, :]
    dplane = np.abs(np.einsum("pkj,pj->pk", diff, normals))
    dplane += np.abs(np.einsum("pkj,pkj->pk", diff, normals[nbc]))
    rho = float(p["plane_tolerance_cells"]) * cell
    agree = valid & (dplane < 2 * rho[:, None])
    total = valid.sum(axis=1)
    na = agree.sum(axis=1)
    return (na >= float(p["min_support_fraction"]) * total) & (na >= int(p["min_support"]))


def merge_and_filter(clouds: list[PointCloud], model: SparseModel, p: dict, roi=None):
    """Concatenate per-view patch clouds and apply the global filters; returns a PointCloud.

    ``p``: the global-filter values of :data:`DEFAULT_PARAMS`."""
    check_params(p)
    names = list(model.names)
    xyz = [np.asarray(c.points_xyz, np.float64) for c in clouds]
    offs = np.cumsum([0] + [len(x) for x in xyz])
    pid_l, vid_l = [], []
    for c, o in zip(clouds, offs[:-1], strict=True):
        a, b = _vis_lists(c)
        pid_l.append(a + o)
        vid_l.append(b)
    xyz = np.vstack(xyz) if xyz else np.zeros((0, 3))
    normals = np.vstack([np.asarray(c.normals, np.float64) for c in clouds]) if clouds else xyz
    colors = np.vstack([np.asarray(c.colors) for c in clouds]) if clouds else xyz.astype(np.uint8)
    score = np.concatenate([np.asarray(c.score, np.float64) for c in clouds]) if clouds else []
    score = np.asarray(score, np.float64)
    pid = np.concatenate(pid_l) if pid_l else np.zeros(0, np.int64)
    vid = np.concatenate(vid_l) if vid_l else np.zeros(0, np.int64)
    P = len(xyz)
    keep = _roi_mask(xyz, roi) if P else np.zeros(0, bool)
    n_in = P
    if P and p["visibility_filter"]:
        keep &= visibility_filter(xyz, normals, score, pid, vid, model, p)
    n_vis = int(keep.sum())
    # reference view of each patch = first visibility entry
    first = np.zeros(P, np.int64)
    if P:
        starts = np.searchsorted(pid, np.arange(P), "left")
        first = vid[np.minimum(starts, len(vid) - 1)]
    if keep.any():
        idx = np.flatnonzero(keep)
        C = camera_center(np.asarray(model.cam_from_world, np.float64)[first[idx]])
        f = np.asarray(model.K, np.float64)[first[idx], 0, 0]
        footprint = np.linalg.norm(xyz[idx] - C, axis=1) / f
        ok = support_filter(xyz[idx], normals[idx], footprint, p)
        keep[idx[~ok]] = False
    idx = np.flatnonzero(keep)
    sel = keep[pid]
    remap = np.full(P, -1, np.int64)
    remap[idx] = np.arange(len(idx))
    new_pid = remap[pid[sel]]
    counts = np.bincount(new_pid, minlength=len(idx))
    log.info(
        "densify.pmvs: %d patches from %d views, %d after visibility, %d after support",
        n_in,
        len(clouds),
        n_vis,
        len(idx),
    )
    return PointCloud(
        points_xyz=xyz[idx].astype(np.float32),
        normals=normals[idx].astype(np.float32),
        colors=np.asarray(colors)[idx].astype(np.uint8),
        score=score[idx].astype(np.float32),
        source=np.zeros(len(idx), np.int8),
        vis_offsets=np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
        vis_views=vid[sel].astype(np.int32),
        names=names,
        units="m" if model.metric else "model",
    )


# ------------------------------------------------------------------------------------------
# Inputs from artifacts
# ------------------------------------------------------------------------------------------


def view_from_model(model: SparseModel, image: ImageArtifact) -> View:
    """A :class:`View` of ``image`` with the model's camera; raises InputError on mismatch."""
    try:
        i = list(model.names).index(image.name)
    except ValueError:
        raise InputError(f"view {image.name} is not in the SfM model") from None
    if not image.ok:
        raise InputError(f"view {image.name} was not usable at ingest: {image.problem}")
    if not model.registered[i]:
        raise InputError(f"view {image.name} is not registered by sfm")
    w, h = int(model.width[i]), int(model.height[i])
    if image.rgb.shape[:2] != (h, w):
        raise InputError(
            f"view {image.name}: image is {image.size[0]}x{image.size[1]} but the SfM model "
            f"says {w}x{h}"
        )
    K = np.asarray(model.K[i], np.float64)
    rgb = undistort_rgb(image.rgb, K, model.dist[i] if len(model.dist) else None)
    return View(to_gray(rgb), K, model.cam_from_world[i], index=i, rgb=rgb, name=image.name)


def _undistort_uv(uv: np.ndarray, K: np.ndarray, dist) -> np.ndarray:
    if dist is None or not np.any(np.asarray(dist) != 0) or len(uv) == 0:
        return uv
    out = cv2.undistortPoints(
        uv.reshape(-1, 1, 2).astype(np.float64), K, np.asarray(dist, np.float64), P=K
    )
    return out.reshape(-1, 2)


def matched_seeds(
    model: SparseModel, ref: View, sources: list[View], features: dict, matches, max_px: float
) -> np.ndarray:
    """(Q, 3) world points triangulated from the verified matches between ref and each source.

    A match is kept when it reprojects within ``max_px`` in both images (i.e. lies within
    ``max_px`` of the epipolar line of the known poses) and is in front of both cameras.
    """
    if matches is None or ref.name not in features:
        return np.zeros((0, 3))
    fnames = list(matches.names)
    pos = {n: i for i, n in enumerate(fnames)}
    out = []
    if ref.name not in pos:
        return np.zeros((0, 3))
    a = pos[ref.name]
    pairs = np.asarray(matches.pair_ids, np.int64)
    offs = np.asarray(matches.offsets, np.int64)
    inl = np.asarray(matches.inliers, np.int64)
    for s in sources:
        if s.name not in pos or s.name not in features:
            continue
        b = pos[s.name]
        lo_, hi_ = min(a, b), max(a, b)
        hit = np.flatnonzero((pairs[:, 0] == lo_) & (pairs[:, 1] == hi_))
        if len(hit) == 0:
            continue
        m = inl[offs[hit[0]] : offs[hit[0] + 1]]
        if len(m) == 0:
            continue
        ia, ib = (m[:, 0], m[:, 1]) if a < b else (m[:, 1], m[:, 0])
        uva = features[ref.name].uv[ia]
        uvb = features[s.name].uv[ib]
        uva = _undistort_uv(uva, ref.K, model.dist[ref.index] if len(model.dist) else None)
        uvb = _undistort_uv(uvb, s.K, model.dist[s.index] if len(model.dist) else None)
        Pa, Pb = ref.K @ ref.pose, s.K @ s.pose
        Xh = cv2.triangulatePoints(Pa, Pb, uva.T.astype(np.float64), uvb.T.astype(np.float64))
        with np.errstate(divide="ignore", invalid="ignore"):
            X = (Xh[:3] / Xh[3]).T
        ok = np.isfinite(X).all(axis=1)
        for P_, uv in ((Pa, uva), (Pb, uvb)):
            x = np.hstack([X, np.ones((len(X), 1))]) @ P_.T
            with np.errstate(divide="ignore", invalid="ignore"):
                err = np.linalg.norm(x[:, :2] / x[:, 2:3] - uv, axis=1)
            ok &= (x[:, 2] > 0) & (err <= max_px)
        out.append(X[ok])
    return np.vstack(out) if out else np.zeros((0, 3))


def cloud_from_view(result: dict, ref: View, sources: list[View], model: SparseModel):
    """Per-view result of :func:`densify_view` as a PointCloud (reference first in vis)."""
    P = len(result["depth"])
    src_idx = np.array([s.index for s in sources], np.int64)
    vis = result["vis"]
    counts = 1 + vis.sum(axis=1)
    views = []
    if P:
        full = np.hstack([np.ones((P, 1), bool), vis])
        ids = np.concatenate([[ref.index], src_idx])
        views = np.broadcast_to(ids, full.shape)[full]
    rgb = ref.rgb if ref.rgb is not None else np.zeros((ref.h, ref.w, 3), np.uint8)
    uv = np.rint(result["u0"]).astype(np.int64) if P else np.zeros((0, 2), np.int64)
    colors = (
        rgb[np.clip(uv[:, 1], 0, ref.h - 1), np.clip(uv[:, 0], 0, ref.w - 1)]
        if P
        else np.zeros((0, 3), np.uint8)
    )
    return PointCloud(
        points_xyz=np.asarray(result["xyz"], np.float32).reshape(-1, 3),
        normals=np.asarray(result["normals"], np.float32).reshape(-1, 3),
        colors=np.asarray(colors, np.uint8).reshape(-1, 3),
        score=np.asarray(result["score"], np.float32),
        source=np.zeros(P, np.int8),
        vis_offsets=np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
        vis_views=np.asarray(views, np.int32),
        names=list(model.names),
        units="m" if model.metric else "model",
    )


# ------------------------------------------------------------------------------------------
# Stage wiring
# ------------------------------------------------------------------------------------------

VERSION = {"patches": "1", "pmvs": "1", "views": "1", "metrics": "1"}

PmvsDensifyConfig = schema("PmvsDensifyConfig", "tasks.dense.pmvs:plan_pmvs", DEFAULT_PARAMS)
CONFIGS = {("densify", "pmvs"): PmvsDensifyConfig}


@task(
    "densify.patches",
    version=VERSION["patches"],
    reads=(
        "use_sfm_points",
        "use_matches",
        "max_epipolar_px",
        "num_sources",
        "patch_size",
        "patch_step_px",
        "cell_size",
        "max_angle_deg",
        "ncc_init",
        "ncc_threshold",
        "min_views",
        "min_texture_std",
        "seed_iterations",
        "expand_iterations",
        "depth_step_px",
        "angle_step_deg",
        "rounds",
        "max_waves",
        "support_cells",
        "plane_tolerance_cells",
        "min_support_fraction",
        "min_support",
    ),
)
def _patches_task(
    params,
    ref: ImageArtifact,
    sources: list,
    model: SparseModel,
    features: list,
    matches,
    progress=None,
) -> PointCloud:
    """Patches grown from one reference view; planner data: ``ref``, ``sources`` (names, best
    first) and the selection's roi, if any.  ``num_sources`` > 0 uses the best that many."""
    p = params
    k = int(p["num_sources"])
    if k > 0:
        sources = sources[:k]
    rv = view_from_model(model, ref)
    svs = [view_from_model(model, im) for im in sources]
    sfm_xyz = None
    if p["use_sfm_points"]:
        ids = np.unique(np.asarray(model.obs_point)[np.asarray(model.obs_view) == rv.index])
        sfm_xyz = np.asarray(model.points_xyz, np.float64)[ids]
    feats = {f.name: f for f in features}
    mseeds = None
    if p["use_matches"]:
        mseeds = matched_seeds(model, rv, svs, feats, matches, float(p["max_epipolar_px"]))
    seeds = seed_points(rv, svs, sfm_xyz, mseeds, p)
    res = densify_view(rv, svs, seeds, p, roi_from_params(params), progress)
    log.info("densify.patches[%s]: %s", rv.name, res["stats"])
    return cloud_from_view(res, rv, svs, model)


@task(
    "densify.pmvs",
    version=VERSION["pmvs"],
    reads=(
        "max_angle_deg",
        "visibility_filter",
        "cell_size",
        "global_cells",
        "depth_tolerance",
        "support_neighbours",
        "support_radius_cells",
        "plane_tolerance_cells",
        "min_support_fraction",
        "min_support",
    ),
)
def _pmvs_task(params, patches: list, model: SparseModel) -> PointCloud:
    """The merged, globally filtered cloud; planner data: the selection's roi, if any."""
    return merge_and_filter(patches, model, params, roi_from_params(params))


@task("densify.views", version=VERSION["views"])
def _views_task(params, model: SparseModel, meta) -> ViewSelection:
    """The view selection with the ``views`` stage's defaults (no ``views`` stage configured)."""
    return select_views(model, None, meta)


@task("densify.metrics", version=VERSION["metrics"])
def _metrics_task(params, cloud: PointCloud, patches: list) -> Metrics:
    n_vis = np.diff(np.asarray(cloud.vis_offsets))
    return Metrics(
        values={
            "densify.points": int(len(cloud.points_xyz)),
            "densify.patches_before_filter": int(sum(len(c.points_xyz) for c in patches)),
            "densify.mean_ncc": float(np.mean(cloud.score)) if len(cloud.score) else 0.0,
            "densify.mean_views": float(np.mean(n_vis)) if len(n_vis) else 0.0,
        }
    )


def export_patches(cloud: PointCloud, run_dir: Path) -> dict:
    """``patches.ply``: binary little-endian PLY, float32 x y z, nx ny nz (0 where the cloud has
    no normals), uchar red green blue and float32 ``quality`` (the patch score)."""
    write_ply(
        Path(run_dir) / "patches.ply",
        cloud.points_xyz,
        normals=cloud.normals,
        colors=cloud.colors,
        extra={"quality": np.asarray(cloud.score, np.float32)},
    )
    return {"patches_ply": "patches.ply"}


def plan_pmvs(cfg: dict, g) -> DensifyOutput:
    """One ``densify.patches[<view>]`` task per used reference view, then ``densify.pmvs``."""
    check_params(cfg)
    sfm = g.stage("sfm")
    model = sfm.model
    ing = g.stage("ingest")
    images = ing.images
    if g.configured("views"):
        sel_node = g.stage("views").selection
    else:
        sel_node = g.task(
            _views_task,
            inputs={"model": model, "meta": ing.meta},
            describes="SfM model (views defaults: no views stage configured)",
        )
    sel: ViewSelection = g.value(sel_node)
    features = sfm.features
    per_view: dict[str, dict] = {}
    k = int(cfg["num_sources"])
    for i in np.flatnonzero(np.asarray(sel.used, bool)):
        name = sel.names[i]
        srcs = source_names(sel, int(i))
        if k > 0:
            srcs = srcs[:k]  # the inputs the task uses (it applies num_sources itself)
        if len(srcs) < int(cfg["min_views"]) - 1:
            log.warning("densify: view %s has %d source views: skipped", name, len(srcs))
            continue
        per_view[name] = {
            "params": {"ref": name, "sources": srcs},
            "inputs": {
                "ref": images[name],
                "sources": [images[s] for s in srcs],
                "model": model,
                "features": [features[n] for n in [name, *srcs] if n in features],
                "matches": sfm.matches,
            },
            "describes": f"view {name} with sources {', '.join(srcs)}",
        }
    if len(per_view) < 2:
        raise InputError(
            f"densify: {len(per_view)} view(s) with enough source views; at least 2 registered "
            "views with neighbours are needed (check the SfM result and views.subset)"
        )
    roi = roi_params(sel)
    nodes = g.map(_patches_task, per_view, params=roi)
    cloud = g.task(
        _pmvs_task,
        params=roi,
        inputs={"patches": list(nodes.values()), "model": model},
        exports=export_patches,
        describes=f"patches of {len(nodes)} views",
    )
    metrics = g.task(
        _metrics_task,
        inputs={"cloud": cloud, "patches": list(nodes.values())},
        exports=export_metrics,
    )
    return DensifyOutput(selection=sel_node, patches=nodes, cloud=cloud, metrics=metrics)
